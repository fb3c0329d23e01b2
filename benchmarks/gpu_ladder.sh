#!/usr/bin/env bash
# The ladder of issue 29 on one GPU, in one command of under 10 minutes: each rung's planner
# setting off and on, timed in one process one solve of each in turn (bench_planner.py
# --alternate), then each program traced for its kernels and their phases (trace_planner.py).
#   bash benchmarks/gpu_ladder.sh RESULTS_DIR
# Rungs (RUNGS, default "hoist"): a PlannerConfig field, timed at false then true.
# PRESET (paper), LINESEARCH (none), REPEATS (20 solves of each), EXTRA (more options for every
# command, e.g. tiny sizes to try the script on a CPU:
#   EXTRA="--hidden 16 --particles 16 --sinkhorn 5 --planner.samples 8 --planner.refine 2
#          --planner.lbfgs_steps 2 --planner.horizon 2" PRESET=demo REPEATS=3 bash benchmarks/gpu_ladder.sh /tmp/l
# ). The traces load their programs from the persistent cache the timing filled.
# Then, here: python benchmarks/bench_planner.py --from-json RESULTS_DIR/ladder_*.json
set -uo pipefail
cd "$(dirname "$0")/.."
R=$(realpath -m "${1:?usage: gpu_ladder.sh RESULTS_DIR}"); mkdir -p "$R"
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/soijax_jc}
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
PY=${PYTHON:-python3}; [[ $PY == */* ]] && PY=$(cd "$(dirname "$PY")" && pwd)/$(basename "$PY")  # absolute: the traces run in benchmarks/
ARGS="--preset ${PRESET:-paper} --planner.linesearch ${LINESEARCH:-none} ${EXTRA:-}"
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader 2>/dev/null
t=$SECONDS
for rung in ${RUNGS:-hoist}; do
  # compiles both programs (one after the other: the compile times are uncontended), then times them in turn
  timeout ${TIME_TIMEOUT:-420} $PY benchmarks/bench_planner.py $ARGS --no-write --repeats "${REPEATS:-20}" \
    --alternate "$rung=false,true" --json "$R/ladder_$rung.json" 2>&1 | tail -4 || echo "failed: timing $rung"
  for v in false true; do
    (cd benchmarks && timeout ${TRACE_TIMEOUT:-200} $PY trace_planner.py $ARGS --planner.$rung $v \
      --json "$R/trace_${rung}_$v.json" --raw "$R/raw_${rung}_$v" 2>&1 | tail -40) || echo "failed: trace $rung=$v"
  done
done
# one line per program: latency, compile, kernels, GPU busy time
for rung in ${RUNGS:-hoist}; do
  $PY - "$R" "$rung" <<'EOF'
import json, sys
from pathlib import Path
r, rung = Path(sys.argv[1]), sys.argv[2]
timed = json.loads((r / f"ladder_{rung}.json").read_text()) if (r / f"ladder_{rung}.json").exists() else []
for res in timed:
    v = str(res["alternated"]["value"]).lower()
    tr = r / f"trace_{rung}_{v}.json"
    t = json.loads(tr.read_text()) if tr.exists() else {}
    print(f"{rung}={v}: median {res['median_ms']:.2f} ms (p90 {res['p90_ms']:.2f}), {res['ratio_to_first']:.3f} of "
          f"{rung}=false, compile {res['compile_s']:.1f} s, {t.get('kernels_per_solve', float('nan')):.0f} kernels, "
          f"busy {t.get('gpu_busy_ms_per_solve', float('nan')):.2f} ms on {res['device']}")
    for stage, row in t.get("by_stage", {}).items():
        print(f"    {stage:14s} {row['kernels']:8.0f} kernels {row['ms']:9.3f} ms")
EOF
done
echo "all in $((SECONDS - t)) s"
