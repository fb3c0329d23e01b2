#!/usr/bin/env bash
# The planner's speed before and after, on one GPU, in one command of under 10 minutes:
#   bash benchmarks/gpu_speed.sh RESULTS_DIR [BASE]
# BASE (default .base) is a copy of the earlier code's soijax/ and benchmarks/ (e.g.
# `git archive COMMIT soijax benchmarks | tar -x -C .base`); both trees' programs are
# compiled in parallel into the persistent cache, then timed one after another on the same
# GPU (before and after alternate), then the new solve is traced (kernels per solve).
# Then, here: python benchmarks/bench_planner.py --from-json RESULTS_DIR/new/*.json
set -uo pipefail
cd "$(dirname "$0")/.."
R=${1:?usage: gpu_speed.sh RESULTS_DIR [BASE]}; BASE=${2:-.base}
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/soijax_jc} PRECOMPILE=${PRECOMPILE:-8}
mkdir -p "$R/new" "$R/base"
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader 2>/dev/null
GROUPS_NEW=${GROUPS_NEW:-paper_none paper_backtracking lbfgs_0}
GROUPS_BASE=${GROUPS_BASE:-paper_none paper_backtracking}
t=$SECONDS
# compile both trees' programs at once (each suite waits for its own compiles only)
(PYTHONPATH=$PWD bash benchmarks/run_planner_suite.sh "$R/new" 1 $GROUPS_NEW > "$R/compile_new.log" 2>&1; true) &
(cd "$BASE" && PYTHONPATH=$PWD PRECOMPILE=4 bash benchmarks/run_planner_suite.sh "$R/base" 1 $GROUPS_BASE \
  > "$R/compile_base.log" 2>&1; true) &
wait; echo "compiled and timed once in $((SECONDS - t)) s"
# the timed runs above used 1 repeat while others compiled: time again, quietly, alternating
for g in $GROUPS_BASE; do
  for side in base new; do
    d=$PWD/$R/$side; mv "$d/$g.json" "$d/$g.warm.json" 2>/dev/null
    if [ $side = base ]; then (cd "$BASE" && PYTHONPATH=$PWD PRECOMPILE=0 bash benchmarks/run_planner_suite.sh "$d" 20 $g)
    else PYTHONPATH=$PWD PRECOMPILE=0 bash benchmarks/run_planner_suite.sh "$d" 20 $g; fi
    python3 -c "import json,sys; r=json.load(open('$d/$g.json')); print('$side', '$g', round(r['median_ms'],2), 'ms median')" 2>/dev/null
  done
done
for g in $GROUPS_NEW; do case " $GROUPS_BASE " in *" $g "*) ;; *)
  mv "$R/new/$g.json" "$R/new/$g.warm.json" 2>/dev/null
  PYTHONPATH=$PWD PRECOMPILE=0 bash benchmarks/run_planner_suite.sh "$R/new" 20 $g
  python3 -c "import json; r=json.load(open('$R/new/$g.json')); print('new', '$g', round(r['median_ms'],2), 'ms median')";; esac; done
# kernels per solve (the same program, from the cache)
(cd benchmarks && PYTHONPATH=.. timeout 150 python3 trace_planner.py --preset ${PRESET:-paper} --linesearch none --json "../$R/new/trace_none.json" 2>&1 | tail -8)
(cd "$BASE/benchmarks" && PYTHONPATH=.. timeout 150 python3 trace_planner.py --preset ${PRESET:-paper} --linesearch none --json "$OLDPWD/$R/base/trace_none.json" 2>&1 | tail -8)
echo "all in $((SECONDS - t)) s"
