#!/usr/bin/env bash
# The planner benchmarks in one command (meant for one GPU; runs on a CPU too, slowly):
# the paper's solve with each line search and with jaxopt, samples / particles /
# horizon / L-BFGS-steps sweeps, and a batch of 1024 scenes. Every run writes one
# JSON into OUT_DIR as soon as it finishes, so a run cut short keeps what it made;
# afterwards: python benchmarks/bench_planner.py --from-json OUT_DIR/*.json
#             python benchmarks/plot_scaling.py OUT_DIR/*.json
# Usage: bash benchmarks/run_planner_suite.sh OUT_DIR [REPEATS]
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${1:?usage: run_planner_suite.sh OUT_DIR [REPEATS]}
R=${2:-20}
mkdir -p "$OUT"
B="python3 benchmarks/bench_planner.py --no-write --repeats $R"
run() { local name=$1; shift; [ -s "$OUT/$name.json" ] && return; timeout 240 $B --json "$OUT/$name.json" "$@" || echo "failed: $name"; }
run paper_backtracking --linesearch backtracking
run paper_none --linesearch none
run paper_zoom --linesearch zoom
run paper_jaxopt --optimizer jaxopt --linesearch backtracking
for s in 64 1024 4096 16384; do run samples_$s --linesearch none --samples $s; done
for p in 32 64 256; do run particles_$p --linesearch none --particles $p; done
for t in 2 4 10; do run horizon_$t --linesearch none --horizon $t; done
for k in 0 5 20; do run lbfgs_$k --linesearch none --lbfgs-steps $k; done
run batch_1024 --linesearch none --batch 1024 --repeats 5
