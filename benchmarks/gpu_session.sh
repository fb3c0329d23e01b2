#!/usr/bin/env bash
# Every GPU number of benchmarks/RESULTS.md, most important first, each written to
# OUT_DIR as it finishes (a call cut short keeps what it made). One call of the
# device tool runs at most 10 minutes, so the work comes in parts:
#   bash benchmarks/gpu_session.sh OUT_DIR 1    # profile + paper solve + GNN + generation
#   bash benchmarks/gpu_session.sh OUT_DIR 2    # samples sweep + variants
#   bash benchmarks/gpu_session.sh OUT_DIR 3    # other sweeps + batch of 1024 scenes
#   bash benchmarks/gpu_session.sh OUT_DIR train  # paper-scale bag dataset, then the paper's 120 epochs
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
  (cd benchmarks && timeout 100 python3 trace_planner.py --linesearch none --json "$OUT/trace_none.json" 2>&1 | tail -20)
  timeout 200 bash benchmarks/run_planner_suite.sh "$OUT" 20 paper
  timeout 45 python3 benchmarks/bench_gnn.py --no-write --json "$OUT/gnn.json" 2>&1 | tail -2
  timeout 150 python3 benchmarks/bench_generate.py --backend mjx --episodes 600 --batch 600 --frames-per-action 6 \
    --no-write --json "$OUT/gen_600x120.json" 2>&1 | tail -2 ;;
2) timeout 570 bash benchmarks/run_planner_suite.sh "$OUT" 20 samples variants ;;
3) timeout 570 bash benchmarks/run_planner_suite.sh "$OUT" 20 sweeps batch ;;
train)
  D=/tmp/soijax_bag_600
  t=$SECONDS; timeout 150 python3 -m soijax.cli --quiet generate $D --object bag \
    --data.n_episodes 600 --data.actions_per_episode 20 --data.batch_size 600 --data.backend mjx
  echo "generate wall $((SECONDS - t)) s"; t=$SECONDS
  # the paper's training (Adam 5e-4, batch 32, 120 epochs, 70/15/15); the checkpoint's history holds
  # the seconds of every epoch, so a run cut short still tells the time per epoch
  timeout 400 python3 -m soijax.cli --quiet train $D --out "$OUT/bag_paper.msgpack"
  echo "train wall $((SECONDS - t)) s"
  python3 -c "import json,sys; from soijax.dynamics import load_checkpoint as L; e=L(sys.argv[1]).extra; \
h=e['history']; print(json.dumps({'epochs_done': len(h), 'best_epoch': e['epoch'], 'val': e['val_loss'], \
'seconds': sum(x['seconds'] for x in h)}))" "$OUT/bag_paper.msgpack" | tee "$OUT/train_summary.json"
  rm -f "$OUT/bag_paper.msgpack.resume" ;;
esac
ls "$OUT"
