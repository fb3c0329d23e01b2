#!/usr/bin/env bash
# The demo preset's solve on this machine's CPU, before and after, alternating in one run:
#   bash benchmarks/cpu_speed.sh RESULTS_DIR [BASE] [ROUNDS]
# BASE (default .base) is a copy of the earlier code's soijax/ and benchmarks/ (see
# gpu_speed.sh). Each round times both trees (each tree's own run_planner_suite.sh, group
# paper_$LINESEARCH at PRESET=demo: the default backtracking line search, 5 solves each) from
# the persistent cache after the first, so that each tree's script passes its own options.
set -uo pipefail
cd "$(dirname "$0")/.."
R=$(realpath -m "${1:?usage: cpu_speed.sh RESULTS_DIR [BASE] [ROUNDS]}"); BASE=$(realpath "${2:-.base}")
ROUNDS=${3:-2}; PY=${PYTHON:-python3}
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/soijax_jc}
mkdir -p "$R"
for ((k = 1; k <= ROUNDS; k++)); do
  for side in base new; do
    if [ $side = base ]; then dir=$BASE; else dir=$PWD; fi
    (cd "$dir" && PRESET=demo PYTHON=$PY PYTHONPATH=$dir PRECOMPILE=0 \
      bash benchmarks/run_planner_suite.sh "$R/${side}_$k" 5 paper_${LINESEARCH:-backtracking} > /dev/null 2>&1)
    $PY -c "import json; r=json.load(open('$R/${side}_$k/paper_${LINESEARCH:-backtracking}.json')); print('round $k $side', round(r['median_ms']), 'ms median,', round(r['compile_s'], 1), 's first call')"
  done
done
