#!/usr/bin/env bash
# Every GPU number of benchmarks/RESULTS.md, most important first, each written to
# OUT_DIR as it finishes (a call cut short keeps what it made). One call of the
# device tool runs at most 10 minutes, so the work comes in parts:
#   bash benchmarks/gpu_session.sh OUT_DIR 1    # profile + paper solve + GNN + generation
#   bash benchmarks/gpu_session.sh OUT_DIR 2    # samples sweep + variants
#   bash benchmarks/gpu_session.sh OUT_DIR 3    # other sweeps + batch of 1024 scenes
# then, here: python benchmarks/bench_planner.py --from-json OUT_DIR/paper_*.json ... (see README)
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${1:?usage: gpu_session.sh OUT_DIR PART}
PART=${2:-1}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader 2>/dev/null
case $PART in
1)
  (cd benchmarks && timeout 120 python3 trace_planner.py --linesearch none --json "$OUT/trace_none.json" 2>&1 | tail -20)
  timeout 230 bash benchmarks/run_planner_suite.sh "$OUT" 20 paper
  timeout 60 python3 benchmarks/bench_gnn.py --no-write --json "$OUT/gnn.json" 2>&1 | tail -2
  timeout 180 python3 benchmarks/bench_generate.py --backend mjx --episodes 600 --batch 600 --frames-per-action 6 \
    --no-write --json "$OUT/gen_600x120.json" 2>&1 | tail -2 ;;
2) timeout 570 bash benchmarks/run_planner_suite.sh "$OUT" 20 samples variants ;;
3) timeout 570 bash benchmarks/run_planner_suite.sh "$OUT" 20 sweeps batch ;;
esac
ls "$OUT"
