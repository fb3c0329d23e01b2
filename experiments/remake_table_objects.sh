#!/usr/bin/env bash
# Remake the datasets and every shipped model of the objects on a table (bag-table, collar-table,
# hem-table) in their presets as they are now: each episode's physics drawn from FABRIC_RANGES
# (`soijax generate --object OBJ` records the ranges and each episode's values), the hem on a table
# at its 1 ms step. For each object, one after the other:
#   1. a dataset made before in other settings (fixed physics, another step) moves to
#      DATA_ROOT/fixed-physics/OBJ (kept, not deleted);
#   2. the dataset and the small GNN: experiments/make_models.sh OBJ small (600 episodes x 20
#      actions x 6 frames, C MuJoCo on a CPU; hidden 64, 12 epochs);
#   3. the baselines on the same dataset: soijax fit DATA --kind msm | gdoom | fem, each kind's
#      own budget (TrainConfig.for_kind), into OUT_DIR/OBJ-KIND.msgpack beside its .history.json;
#   4. the small GNN one and ten steps ahead on the dataset's test windows, beside no motion
#      (experiments/evaluate_checkpoint.py, into DYN_DIR/small_OBJ.{md,json,_horizon.png}).
# Resumable: a model whose file records this dataset's fingerprint (and no .resume beside it) is
# not refitted, an evaluation newer than its model is not rerun; a killed generation or training
# resumes where it stopped. On the 2-core CPU, at low priority beside other work: about 15-30 min
# an object for the data and the small GNN, a few minutes a baseline.
#   nice -n 15 bash experiments/remake_table_objects.sh [OBJ ...]        (default: the three)
# A smoke run of the pipeline (not the shipped files), everything under /tmp/remake:
#   EPISODES=4 TRAIN_ARGS="--train.epochs 1" FIT_ARGS="--fit.epochs 1" ROOT=/tmp/remake bash experiments/remake_table_objects.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
SOIJAX=${SOIJAX:-.venv/bin/soijax}
if [ -n "${ROOT:-}" ]; then
  export DATA_ROOT=${DATA_ROOT:-$ROOT/data} OUT_DIR=${OUT_DIR:-$ROOT/models} CURVES_DIR=${CURVES_DIR:-$ROOT/curves}
  DYN_DIR=${DYN_DIR:-$ROOT/dynamics}
fi
export DATA_ROOT=${DATA_ROOT:-runs/data} OUT_DIR=${OUT_DIR:-soijax/assets/models}
export CURVES_DIR=${CURVES_DIR:-experiments/results/models}
DYN_DIR=${DYN_DIR:-experiments/results/dynamics/table}
OBJECTS=${*:-bag-table collar-table hem-table}
mkdir -p "$OUT_DIR" "$CURVES_DIR" "$DYN_DIR"

# "other" if DIR holds a dataset made in other settings than OBJ's preset now, "same" if in the same
same_scene() {
  $PY - "$1" "$2" <<'EOF'
import json, sys
from soijax.scene import SceneSpec
from soijax.sim.objects import preset
scene = SceneSpec.from_dict(json.load(open(f"{sys.argv[1]}/meta.json"))["scene"])
print("same" if scene == preset(sys.argv[2]).scene(scene.n_particles) else "other")
EOF
}

# exit 0 if model file $2 exists, finished (no .resume), and records dataset $1's fingerprint
fresh() {
  [ -f "$1/meta.json" ] && [ -f "$2" ] && [ ! -e "$2.resume" ] && [ -f "${2%.msgpack}.history.json" ] || return 1
  $PY - "$1" "$2" 2>/dev/null <<'EOF'
import sys
from soijax.data import load_dataset
from soijax.models import load_model
from soijax.models.training import fingerprint
p, g, a = load_dataset(sys.argv[1]).action_frames()
want = fingerprint({"particles": p, "grippers": g, "actions": a})
sys.exit(0 if load_model(sys.argv[2]).extra.get("dataset_fingerprint") == want else 1)
EOF
}

for OBJ in $OBJECTS; do
  DATA=$DATA_ROOT/$OBJ
  echo "== $OBJ ($(date -u +%H:%M:%S))"
  if [ -f "$DATA/meta.json" ] && [ "$(same_scene "$DATA" "$OBJ")" = other ]; then
    mkdir -p "$DATA_ROOT/fixed-physics"
    [ ! -e "$DATA_ROOT/fixed-physics/$OBJ" ] || { echo "$DATA_ROOT/fixed-physics/$OBJ exists" >&2; exit 1; }
    mv "$DATA" "$DATA_ROOT/fixed-physics/$OBJ"
    echo "moved the dataset of other settings to $DATA_ROOT/fixed-physics/$OBJ"
  fi
  if fresh "$DATA" "$OUT_DIR/$OBJ-small.msgpack"; then
    echo "$OBJ-small: done"
  else
    bash experiments/make_models.sh "$OBJ" small
  fi
  for kind in msm gdoom fem; do
    out=$OUT_DIR/$OBJ-$kind.msgpack
    if fresh "$DATA" "$out"; then
      echo "$OBJ-$kind: done"
      continue
    fi
    # shellcheck disable=SC2086  # FIT_ARGS is a list of options
    $SOIJAX --quiet fit "$DATA" --kind $kind --out "$out" ${FIT_ARGS:-}
    rm -f "$out.resume"
  done
  dyn=$DYN_DIR/small_$OBJ
  if [ -f "$dyn.json" ] && [ "$dyn.json" -nt "$OUT_DIR/$OBJ-small.msgpack" ]; then
    echo "$dyn: done"
  else
    $PY experiments/evaluate_checkpoint.py "$OUT_DIR/$OBJ-small.msgpack" "$DATA" --out "$dyn" \
      --label "$OBJ-small (physics drawn per episode)" >/dev/null
    echo "wrote $dyn.md"
  fi
done
echo "== done ($(date -u +%H:%M:%S))"
