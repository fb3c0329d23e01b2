#!/usr/bin/env bash
# Remake the models shipped in soijax/assets/models/ for one object preset (bag, collar, hem, or one
# on a table: bag-table, collar-table, hem-table; experiments/remake_table_objects.sh runs this for
# those and fits their baselines):
#   1. the paper's dataset: 600 random-policy episodes of 20 actions, 6 frames an action
#      (`soijax generate --object OBJ`, MJX on an accelerator, C MuJoCo on a CPU), each episode in
#      the preset's physics, or in its own drawn from the preset's ranges (the objects on a table);
#   2. OBJ-paper.msgpack: the paper's GNN (hidden 300, 3 message-passing steps, history 1) and
#      training (Adam 5e-4, batch 32, 120 epochs, 70/15/15 split, best-validation weights), every
#      `soijax train` default;
#   3. OBJ-small.msgpack: hidden 64, 12 epochs on the same dataset (the model a CPU plans with
#      quickly; bag-small is the demo's model).
# Each checkpoint records its scene, loss, dataset fingerprint and history; the full per-epoch
# history goes beside it (.history.json), the loss curve to experiments/results/models/.
# A killed run resumes (generation and training both do). On one GPU: a few minutes an object
# (paper-sized training about 90 s on an H200); on two CPU cores the small model alone takes
# about 10-15 minutes an object (a busy machine: 25) and the paper one hours.
#   bash experiments/make_models.sh OBJECT [paper|small ...]      (default: both)
# A smoke run of the recipe (not the shipped models): EPISODES=4 TRAIN_ARGS="--train.epochs 1" ...
set -euo pipefail
cd "$(dirname "$0")/.."
SOIJAX=${SOIJAX:-.venv/bin/soijax}
OBJ=${1:?usage: make_models.sh OBJECT [paper|small ...]}
shift
SIZES=${*:-paper small}
DATA=${DATA_ROOT:-runs/data}/$OBJ
OUT=${OUT_DIR:-soijax/assets/models}
CURVES=${CURVES_DIR:-experiments/results/models}
mkdir -p "$OUT" "$CURVES"
$SOIJAX --quiet generate "$DATA" --object "$OBJ" --data.n_episodes ${EPISODES:-600} --data.actions_per_episode 20 \
  --data.frames_per_action 6 --data.batch_size ${GEN_BATCH:-600} --data.seed 0
for size in $SIZES; do
  case $size in
    paper) args=() ;;
    small) args=(--model.hidden 64 --train.epochs 12) ;;
    *) echo "unknown size $size (paper or small)" >&2; exit 2 ;;
  esac
  $SOIJAX --quiet train "$DATA" --out "$OUT/$OBJ-$size.msgpack" "${args[@]}" ${TRAIN_ARGS:-}
  [ "$OUT" -ef "$CURVES" ] || mv -f "$OUT/$OBJ-$size.png" "$CURVES/$OBJ-$size.png"
  rm -f "$OUT/$OBJ-$size.msgpack.resume"
done
