#!/usr/bin/env bash
# Rebuild the model the demo ships with (soijax/assets/demo_model.msgpack):
# 320 random-policy episodes of 20 actions on the bag rim, then a small GNN
# (hidden 64, 3 message-passing steps) trained for 12 epochs. About 10 minutes on
# two CPU cores. Usage: bash experiments/make_demo_model.sh [OUT] [DATA_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
SOIJAX=${SOIJAX:-.venv/bin/soijax}
OUT=${1:-soijax/assets/demo_model.msgpack}
DATA=${2:-runs/demo_data}
$SOIJAX generate "$DATA" --data.n_episodes 320 --data.actions_per_episode 20 --data.batch_size 32 --data.seed 0
$SOIJAX train "$DATA" --out "$OUT" --model.hidden 64 --model.propagation_steps 3 \
  --train.epochs 12 --train.rollout_steps 1 --train.cost.sinkhorn_iterations 30
