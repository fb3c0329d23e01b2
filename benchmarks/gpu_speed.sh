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
R=$(realpath -m "${1:?usage: gpu_speed.sh RESULTS_DIR [BASE]}"); BASE=${2:-.base}
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/soijax_jc} PRECOMPILE=${PRECOMPILE:-8}
mkdir -p "$R/warm/new" "$R/warm/base" "$R/new" "$R/base"
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader 2>/dev/null
GROUPS_NEW=${GROUPS_NEW:-paper_none paper_backtracking paper_parallel lbfgs_0}
GROUPS_BASE=${GROUPS_BASE:-paper_none paper_backtracking}
NEW_PATH=$PWD${PYTHONPATH:+:$PYTHONPATH}; BASE_PATH=$(realpath "$BASE")${PYTHONPATH:+:$PYTHONPATH}
t=$SECONDS
# compile both trees' programs at once into the cache (each suite then times its own once, in warm/)
(PYTHONPATH=$NEW_PATH bash benchmarks/run_planner_suite.sh "$R/warm/new" 1 $GROUPS_NEW > "$R/compile_new.log" 2>&1; true) &
(cd "$BASE" && PYTHONPATH=$BASE_PATH PRECOMPILE=4 bash benchmarks/run_planner_suite.sh "$R/warm/base" 1 $GROUPS_BASE \
  > "$R/compile_base.log" 2>&1; true) &
wait; echo "compiled in $((SECONDS - t)) s"
ln -sfn "$R/warm/new/compile" "$R/new/compile"; ln -sfn "$R/warm/base/compile" "$R/base/compile"
# timed one after another on the quiet GPU, before and after alternating, from the cache
for g in $GROUPS_BASE; do
  (cd "$BASE" && PYTHONPATH=$BASE_PATH PRECOMPILE=0 bash benchmarks/run_planner_suite.sh "$R/base" 20 $g)
  PYTHONPATH=$NEW_PATH PRECOMPILE=0 bash benchmarks/run_planner_suite.sh "$R/new" 20 $g
done
for g in $GROUPS_NEW; do PYTHONPATH=$NEW_PATH PRECOMPILE=0 bash benchmarks/run_planner_suite.sh "$R/new" 20 $g; done
for f in "$R"/base/*.json "$R"/new/*.json; do
  python3 -c "import json; r=json.load(open('$f')); print('$f'.split('/')[-2], '$f'.split('/')[-1], round(r['median_ms'], 2), 'ms median,', round(r['compile_s'], 1), 's compile')"
done
# kernels per solve (the same program, from the cache); each tree's trace_planner.py takes the
# line search in its own spelling (--planner.linesearch, or an older tree's --linesearch)
ls_flag() { if grep -qs -- 'add_options(ap, "planner"' "$1/soijax/tasks/planner_setup.py" "$1/benchmarks/_common.py"; then echo --planner.linesearch; else echo --linesearch; fi; }
(cd benchmarks && PYTHONPATH=$NEW_PATH timeout 150 python3 trace_planner.py --preset ${PRESET:-paper} $(ls_flag ..) none --json "$R/new/trace_none.json" 2>&1 | tail -8)
(cd "$BASE/benchmarks" && PYTHONPATH=$BASE_PATH timeout 150 python3 trace_planner.py --preset ${PRESET:-paper} $(ls_flag ..) none --json "$R/base/trace_none.json" 2>&1 | tail -8)
echo "all in $((SECONDS - t)) s"
