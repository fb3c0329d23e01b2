#!/usr/bin/env bash
# The ladder of issue 29 on one GPU, in one command of under 10 minutes: each rung's planner
# setting off and on, timed in one process one solve of each in turn (bench_planner.py
# --alternate), then each program traced for its kernels and their phases (trace_planner.py).
#   bash benchmarks/gpu_ladder.sh RESULTS_DIR
# Rungs (RUNGS, default "hoist"): a PlannerConfig field, timed at false then true.
# XLA rungs (XLA_RUNGS, default none): XLA flags, timed on the planner with every RUNGS field
# true (and XLA_EXTRA's options), without then with the flags, each in a process of its own, one
# after the other: XLA reads XLA_FLAGS once, when its backend starts, so one process cannot
# alternate them (they are in the compile cache's key: each compiles its own program), and the two
# timings are apart in time (on a busy CPU they differ by 2x for one program; a GPU host has one job). A rung is
# a name below or NAME=FLAGS (no spaces):
#   cmdbuf    XLA's default command buffers (CUDA graphs) plus loops (WHILE) and conditionals;
#             incremental (+), so it names no command type a newer XLA may have renamed
#   nocmdbuf  no command buffers at all: what the default ones give
# Every timing runs first, then the traces (rungs false and true, XLA rungs with their flags)
# while DEADLINE (s from the start, default 540) leaves a TRACE_TIMEOUT for each; SKIP_TRACES
# names traces to leave out (e.g. unrolled_lbfgs_false, the program hoist_true traced).
# PRESET (paper), LINESEARCH (none), REPEATS (20 solves of each), EXTRA (more options for every
# command, e.g. tiny sizes to try the script on a CPU:
#   EXTRA="--hidden 16 --particles 16 --sinkhorn 5 --planner.samples 8 --planner.refine 2
#          --planner.lbfgs_steps 2 --planner.horizon 2" PRESET=demo REPEATS=3 bash benchmarks/gpu_ladder.sh /tmp/l
# ). The traces load their programs from the persistent cache the timing filled.
# Then, here: python benchmarks/bench_planner.py --from-json RESULTS_DIR/ladder_*.json RESULTS_DIR/xla_*.json
set -uo pipefail
cd "$(dirname "$0")/.."
R=$(realpath -m "${1:?usage: gpu_ladder.sh RESULTS_DIR}"); mkdir -p "$R"
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/soijax_jc}
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
PY=${PYTHON:-python3}; [[ $PY == */* ]] && PY=$(cd "$(dirname "$PY")" && pwd)/$(basename "$PY")  # absolute: the traces run in benchmarks/
ARGS="--preset ${PRESET:-paper} --planner.linesearch ${LINESEARCH:-none} ${EXTRA:-}"
RUNGS=${RUNGS:-hoist}
declare -A XLA_FLAGS_OF=(
  [cmdbuf]="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
  [nocmdbuf]="--xla_gpu_enable_command_buffer="
)
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader 2>/dev/null
t=$SECONDS
for rung in $RUNGS; do
  # compiles both programs (one after the other: the compile times are uncontended), then times them in turn
  timeout ${TIME_TIMEOUT:-420} $PY benchmarks/bench_planner.py $ARGS --no-write --repeats "${REPEATS:-20}" \
    --alternate "$rung=false,true" --json "$R/ladder_$rung.json" 2>&1 | tail -4 || echo "failed: timing $rung"
done
ON=""; for rung in $RUNGS; do ON="$ON --planner.$rung true"; done
ON="$ON ${XLA_EXTRA:-}"
flags_of() { local e=$1; if [[ $e == *=* ]]; then echo "${e#*=}"; else echo "${XLA_FLAGS_OF[$e]:-}"; fi; }
for entry in ${XLA_RUNGS:-}; do
  xr=${entry%%=*}; flags=$(flags_of "$entry")
  [[ -n $flags ]] || { echo "failed: XLA rung $xr has no flags (NAME=FLAGS)"; continue; }
  for v in off on; do
    f=${XLA_FLAGS:-}; [[ $v == on ]] && f="$f $flags"
    XLA_FLAGS=$f timeout ${TIME_TIMEOUT:-420} $PY benchmarks/bench_planner.py $ARGS $ON --no-write \
      --repeats "${REPEATS:-20}" --json "$R/xla_${xr}_$v.json" 2>&1 | tail -2 || echo "failed: timing $xr $v"
  done
done
echo "timings in $((SECONDS - t)) s"
trace() {  # trace NAME OPTIONS...: one program traced, with the XLA_FLAGS of the caller's environment
  local name=$1; shift
  [[ " ${SKIP_TRACES:-} " == *" $name "* ]] && { echo "trace $name: skipped (SKIP_TRACES)"; return; }
  if (( SECONDS - t + ${TRACE_TIMEOUT:-200} > ${DEADLINE:-540} )); then
    echo "trace $name: skipped, $((SECONDS - t)) s gone of DEADLINE ${DEADLINE:-540}"; return
  fi
  (cd benchmarks && timeout ${TRACE_TIMEOUT:-200} $PY trace_planner.py $ARGS "$@" \
    --json "$R/trace_$name.json" --raw "$R/raw_$name" 2>&1 | tail -40) || echo "failed: trace $name (went on)"
}
for rung in $RUNGS; do
  for v in false true; do trace "${rung}_$v" --planner.$rung $v; done
done
if [[ ${XLA_TRACE:-1} == 1 ]]; then
  for entry in ${XLA_RUNGS:-}; do  # a program that did not run (a flag XLA refused) is not traced
    [[ -f $R/xla_${entry%%=*}_on.json ]] && XLA_FLAGS="${XLA_FLAGS:-} $(flags_of "$entry")" trace "xla_${entry%%=*}_on" $ON
  done
fi
# one line per program: latency, compile, kernels, GPU busy time
$PY - "$R" "$RUNGS" "${XLA_RUNGS:-}" <<'PYEOF'
import json, sys
from pathlib import Path
r, rungs, xla_rungs = Path(sys.argv[1]), sys.argv[2].split(), [e.split("=")[0] for e in sys.argv[3].split()]
load = lambda name: json.loads((r / name).read_text()) if (r / name).exists() else None  # noqa: E731
def traced(name):
    t = load(f"trace_{name}.json")
    if t is None:
        return "not traced"
    return f"{t.get('kernels_per_solve', float('nan')):.0f} kernels, busy {t.get('gpu_busy_ms_per_solve', float('nan')):.2f} ms"
for rung in rungs:
    for res in load(f"ladder_{rung}.json") or []:
        v = str(res["alternated"]["value"]).lower()
        print(f"{rung}={v}: median {res['median_ms']:.2f} ms (p90 {res['p90_ms']:.2f}), {res['ratio_to_first']:.3f} of "
              f"{rung}=false, compile {res['compile_s']:.1f} s, {traced(f'{rung}_{v}')} on {res['device']}")
        for stage, row in (load(f"trace_{rung}_{v}.json") or {}).get("by_stage", {}).items():
            print(f"    {stage:14s} {row['kernels']:8.0f} kernels {row['ms']:9.3f} ms")
for xr in xla_rungs:
    res = {v: load(f"xla_{xr}_{v}.json") for v in ("off", "on")}
    for v, x in res.items():
        if x is None:
            print(f"{xr} {v}: not timed")
            continue
        ratio = f", {x['median_ms'] / res['off']['median_ms']:.3f} of off" if res["off"] else ""
        tr = f", {traced(f'xla_{xr}_on')}" if v == "on" else ""
        print(f"{xr} {v} (XLA_FLAGS '{x.get('xla_flags', '').strip()}'): median {x['median_ms']:.2f} ms "
              f"(p90 {x['p90_ms']:.2f}){ratio}, compile {x['compile_s']:.1f} s{tr} on {x['device']}")
PYEOF
echo "all in $((SECONDS - t)) s"
