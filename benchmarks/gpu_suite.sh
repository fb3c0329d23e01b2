#!/usr/bin/env bash
# Every GPU number of benchmarks/RESULTS.md, most important first, each written to
# RESULTS_DIR (this script's first argument) as it finishes (a run cut short keeps what it
# made). The work comes in parts of under 10 minutes each, so that a host which limits a
# command's time can run them one at a time:
#   bash benchmarks/gpu_suite.sh RESULTS_DIR 1      # GNN inference; paper solve, bf16, shooting alone, sweeps
#   bash benchmarks/gpu_suite.sh RESULTS_DIR 2      # samples sweep with refinement, line searches, jaxopt, variants
#   bash benchmarks/gpu_suite.sh RESULTS_DIR batch  # a batch of 1024 scenes
#   bash benchmarks/gpu_suite.sh RESULTS_DIR 3      # profiler traces (paper solve, shooting alone)
#   bash benchmarks/gpu_suite.sh RESULTS_DIR 4      # whole-loop CUDA graphs
#   bash benchmarks/gpu_suite.sh RESULTS_DIR train  # paper-scale bag dataset, then the paper's 120 epochs
#   bash benchmarks/gpu_suite.sh RESULTS_DIR gen    # generation, 600 episodes x 121 frames (OBJECTS="bag hem-table ...")
#   bash benchmarks/gpu_suite.sh RESULTS_DIR scaling  # bench_scaling over every GPU of the machine (1 on one GPU)
#   bash benchmarks/gpu_suite.sh RESULTS_DIR ablation # the loss ablation at the paper's scale (resumable)
#   bash benchmarks/gpu_suite.sh RESULTS_DIR models OBJ        # OBJ's shipped models (experiments/make_models.sh)
#   bash benchmarks/gpu_suite.sh RESULTS_DIR eval [TABLE]      # experiments/manipulation_tables.py at 60 trials
#                                                              # with RESULTS_DIR/models/OBJ-paper (TABLE: all),
#                                                              # every method of the paper's rows (METHODS=...)
#   bash benchmarks/gpu_suite.sh RESULTS_DIR baselines         # one control step of each method, paper planner
# A paper-sized solve compiles for about 1.5 minutes, so parts 1 and 2 first compile all their
# programs in PRECOMPILE (default 8) parallel processes into the persistent compilation cache,
# then time them one by one from it (run_planner_suite.sh). On an offline GPU host,
# benchmarks/gpu_offline.sh installs the wheels in .whl/, runs parts and packs the results
# into one archive.
# then, here: python benchmarks/bench_planner.py --from-json RESULTS_DIR/paper_*.json ... (see README)
set -uo pipefail
cd "$(dirname "$0")/.."
RESULTS_DIR=${1:?usage: gpu_suite.sh RESULTS_DIR PART}
PART=${2:-1}
mkdir -p "$RESULTS_DIR"
export PYTHONUNBUFFERED=1 JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/soijax_jc}
export PRECOMPILE=${PRECOMPILE:-8}
# XLA puts runs of kernels into CUDA graphs by default; WHILE and CONDITIONAL put whole loops in them
CUDA_GRAPHS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader 2>/dev/null
case $PART in
1)
  [ -s "$RESULTS_DIR/gnn.json" ] || timeout 60 python3 benchmarks/bench_gnn.py --no-write --json "$RESULTS_DIR/gnn.json" 2>&1 | tail -2
  timeout 480 bash benchmarks/run_planner_suite.sh "$RESULTS_DIR" 20 paper_none paper_bf16 shooting sweeps paper_none_notriton ;;
2) timeout 540 bash benchmarks/run_planner_suite.sh "$RESULTS_DIR" 20 samples paper_backtracking variants ;;
batch) PRECOMPILE=0 timeout 400 bash benchmarks/run_planner_suite.sh "$RESULTS_DIR" 20 batch ;;  # measured 2026-12-13
3)
  (cd benchmarks && timeout 200 python3 trace_planner.py --planner.linesearch none --json "$RESULTS_DIR/trace_none.json" 2>&1 | tail -16)
  # the shooting alone: 28.6 ms on an H200 for 1.91 TFLOP, the larger of the two phases
  (cd benchmarks && timeout 120 python3 trace_planner.py --planner.linesearch none --planner.lbfgs_steps 0 \
    --json "$RESULTS_DIR/trace_shooting.json" 2>&1 | tail -14) ;;
4) XLA_FLAGS=$CUDA_GRAPHS PRECOMPILE=0 timeout 300 bash benchmarks/run_planner_suite.sh "$RESULTS_DIR" 20 paper_none_graphs ;;
scaling)  # the paper-sized workloads over 1, 2, ... devices (a one-GPU machine gives the baseline row)
  n=$(python3 -c "import jax; print(jax.device_count())"); d=""; for ((k = 1; k <= n; k *= 2)); do d="$d $k"; done
  timeout 570 python3 benchmarks/bench_scaling.py --devices $d \
    --gen-episodes 512 --gen-batch 512 --gen-actions 20 --hidden 300 --particles 128 --plan-batch 8 --planner.samples 256 \
    --train-steps 50 --no-write --json "$RESULTS_DIR/scaling.json" 2>&1 | tail -8 ;;
ablation)  # five trainings of 120 epochs (about 90 s each on an H200); a killed run resumes from RESULTS_DIR/ablation
  timeout 570 python3 experiments/dynamics_ablation.py --study loss --episodes 600 --epochs 120 --hidden 300 \
    --out "$RESULTS_DIR/ablation" --quiet 2>&1 | tail -12 ;;
models)
  OBJ=${3:?usage: gpu_suite.sh RESULTS_DIR models OBJECT}
  OUT_DIR="$RESULTS_DIR/models" CURVES_DIR="$RESULTS_DIR/models" DATA_ROOT=/tmp/soijax_data SOIJAX="python3 -m soijax.cli" \
    timeout ${MODELS_TIMEOUT:-560} bash experiments/make_models.sh "$OBJ" ${SIZES:-paper small} ;;
eval)  # the manipulation tables at 60 trials a case with RESULTS_DIR/models/OBJ-paper.msgpack (resumable), every
  # method of the paper's rows (METHODS=gnn for the GNN alone); run it again until every case is logged
  M=(); for m in ${METHODS:-paper}; do M+=(--method "$m"); done
  timeout ${EVAL_TIMEOUT:-560} python3 experiments/manipulation_tables.py --table ${3:-all} --trials ${TRIALS:-60} \
    "${M[@]}" --models "$RESULTS_DIR/models" --model-size paper --out "$RESULTS_DIR/manipulation" --quiet 2>&1 | grep -vi warp ;;
baselines)  # one control step of every method at the paper's planner, and the models' fitting times
  timeout 560 python3 benchmarks/bench_baselines.py --preset paper --no-write --json "$RESULTS_DIR/baselines.json" \
    2>&1 | grep -vi warp | tail -8 ;;
gen)  # OBJECTS (default bag): each one's generation, one after the other (the bag's file keeps its old name)
  for o in ${OBJECTS:-bag}; do
    f=gen_600x120.json; [[ $o == bag ]] || f=gen_600x120_$o.json
    timeout 150 python3 benchmarks/bench_generate.py --backend mjx --episodes 600 --batch 600 --frames-per-action 6 \
      --object "$o" --no-write --json "$RESULTS_DIR/$f" 2>&1 | tail -2
  done ;;
train)
  # the paper's bag dataset: 600 episodes of 20 actions, 6 frames an action (121 frames)
  D=/tmp/soijax_bag_600
  t=$SECONDS; timeout ${GEN_TIMEOUT:-150} python3 -m soijax.cli --quiet generate $D --object bag \
    --data.n_episodes 600 --data.actions_per_episode 20 --data.frames_per_action 6 --data.batch_size 600 \
    --data.backend mjx
  echo "generate wall $((SECONDS - t)) s"; t=$SECONDS
  # the paper's training (Adam 5e-4, batch 32, 120 epochs, 70/15/15); a run cut short leaves its
  # resumable state, whose history holds the seconds of every epoch done
  timeout ${TRAIN_TIMEOUT:-400} python3 -m soijax.cli --quiet train $D --out "$RESULTS_DIR/bag_paper.msgpack"
  echo "train wall $((SECONDS - t)) s"
  python3 benchmarks/train_summary.py "$RESULTS_DIR/bag_paper.msgpack" --no-write --json "$RESULTS_DIR/train_summary.json" \
    --dataset-note "bag, 600 MJX episodes x 20 actions (6 frames an action, trained on the 21 action frames), hidden 300, 3 message-passing steps, h=1"
  rm -f "$RESULTS_DIR/bag_paper.msgpack.resume" ;;
esac
ls "$RESULTS_DIR"
