#!/usr/bin/env bash
# The planner benchmarks in one command (meant for one GPU; runs on a CPU too, slowly):
# the paper's solve with each line search and with jaxopt, the compiled-program
# variants (rolled loops, ott's Sinkhorn), samples / particles / horizon /
# L-BFGS-steps sweeps, and a batch of 1024 scenes. Every run writes one JSON into
# RESULTS_DIR (the first argument) as soon as it finishes and is skipped when its JSON
# exists, so a run cut short resumes where it stopped; afterwards:
#   python benchmarks/bench_planner.py --from-json RESULTS_DIR/*.json
#   python benchmarks/plot_scaling.py RESULTS_DIR/*.json
# Usage: [PRESET=demo] [PYTHON=.venv/bin/python] bash benchmarks/run_planner_suite.sh RESULTS_DIR [REPEATS] [GROUP...]
#   GROUP: paper variants shooting samples sweeps batch (default: all, in that order), or one run:
#   paper_none paper_none_graphs paper_bf16 paper_none_notriton paper_backtracking paper_parallel paper_onehot lbfgs_0
# More than 1024 samples (or scenes) are evaluated in chunks (--planner.shooting_batch / --scene-batch):
# the paper's GNN holds about 1.8 MB of edge activations per sample and step in float32, and
# 4096 samples at once failed on an H200.
# A run's JSON name says its program; XLA_FLAGS from the environment go into the JSON.
# PRECOMPILE=N (with JAX_COMPILATION_CACHE_DIR set) first compiles every run of the groups in
# N parallel processes (bench_planner.py --compile-only, into RESULTS_DIR/compile/), then times
# them one after another from the persistent cache: on a 16-core GPU host a sweep costs
# about one compile instead of one per point. The compile times reported are those of the
# parallel processes, so they are upper bounds (marked * in RESULTS.md).
set -uo pipefail
cd "$(dirname "$0")/.."
RESULTS_DIR=${1:?usage: run_planner_suite.sh RESULTS_DIR [REPEATS] [GROUP...]}
R=${2:-20}
shift $(( $# < 2 ? $# : 2 ))
GROUPS_=${*:-paper variants shooting samples sweeps batch}
mkdir -p "$RESULTS_DIR"
PY=${PYTHON:-python3}
B="$PY benchmarks/bench_planner.py --no-write --repeats $R --preset ${PRESET:-paper}"
PAR=${PRECOMPILE:-0}
PHASE=time
run() {
  local name=$1; shift; [ -s "$RESULTS_DIR/$name.json" ] && return
  if [ $PHASE = compile ]; then
    [ -s "$RESULTS_DIR/compile/$name.json" ] && return
    while [ "$(jobs -rp | wc -l)" -ge "$PAR" ]; do wait -n; done
    echo "compiling $name"
    XLA_PYTHON_CLIENT_PREALLOCATE=false timeout ${COMPILE_TIMEOUT:-400} $B --compile-only \
      --json "$RESULTS_DIR/compile/$name.json" "$@" > "$RESULTS_DIR/compile/$name.log" 2>&1 &
    return
  fi
  timeout 240 $B --json "$RESULTS_DIR/$name.json" --compile-from "$RESULTS_DIR/compile/$name.json" "$@" || echo "failed: $name"
}
suite() { for g in $GROUPS_; do case $g in
paper)
  run paper_none --planner.linesearch none
  run paper_backtracking --planner.linesearch backtracking
  run paper_none_bf16 --planner.linesearch none --compute-dtype bfloat16 ;;
paper_none) run paper_none --planner.linesearch none ;;
paper_none_graphs) run paper_none_graphs --planner.linesearch none ;;  # meant for XLA_FLAGS=<whole-loop CUDA graphs>
paper_bf16) run paper_none_bf16 --planner.linesearch none --compute-dtype bfloat16 ;;
paper_none_notriton)  # XLA's Triton GEMM autotuning off: cuBLAS for every product (compile time and speed)
  XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_triton_gemm=false" run paper_none_notriton --planner.linesearch none ;;
paper_backtracking) run paper_backtracking --planner.linesearch backtracking ;;
paper_parallel) run paper_parallel --planner.linesearch parallel ;;  # the line search's trials in one batched pass
paper_onehot) run paper_none_onehot --planner.linesearch none --gather onehot ;;  # no scatter in the backward pass
lbfgs_0) run lbfgs_0 --planner.linesearch none --planner.lbfgs_steps 0 ;;
variants)
  run paper_none_rolled_sinkhorn --planner.linesearch none --sinkhorn-unroll 0
  run paper_none_rolled_horizon --planner.linesearch none --planner.unroll_horizon false
  run paper_none_unrolled_lbfgs --planner.linesearch none --planner.unroll_lbfgs true
  run paper_none_ott --planner.linesearch none --sinkhorn-solver ott --sinkhorn-unroll 0
  run paper_zoom --planner.linesearch zoom
  run paper_jaxopt --planner.optimizer jaxopt --planner.linesearch backtracking ;;
shooting)  # random shooting alone (0 L-BFGS steps): what the samples cost
  for s in 64 1024 4096; do run shooting_$s --planner.linesearch none --planner.lbfgs_steps 0 --planner.samples $s --planner.shooting_batch 1024; done ;;
samples)
  for s in 1024 4096; do run samples_$s --planner.linesearch none --planner.samples $s --planner.shooting_batch 1024; done
  for s in 8192 16384; do run samples_$s --planner.linesearch none --planner.samples $s --planner.shooting_batch 1024 --repeats 5; done ;;
sweeps)
  run samples_64 --planner.linesearch none --planner.samples 64
  for p in 32 64 256; do run particles_$p --planner.linesearch none --particles $p; done
  for t in 2 4 10; do run horizon_$t --planner.linesearch none --planner.horizon $t; done
  for k in 0 5 20; do run lbfgs_$k --planner.linesearch none --planner.lbfgs_steps $k; done ;;
batch)
  run batch_1024 --planner.linesearch none --batch 1024 --scene-batch 16 --repeats 2 ;;  # ~30 s a call on a GPU
esac; done; }
if [ "$PAR" -gt 0 ]; then
  [ -n "${JAX_COMPILATION_CACHE_DIR:-}" ] || { echo "PRECOMPILE needs JAX_COMPILATION_CACHE_DIR"; exit 2; }
  mkdir -p "$RESULTS_DIR/compile"; t=$SECONDS; PHASE=compile suite; wait
  echo "precompiled in $((SECONDS - t)) s: $(grep -h '^compiled' "$RESULTS_DIR"/compile/*.log 2>/dev/null | wc -l) programs"
  grep -L '^compiled' "$RESULTS_DIR"/compile/*.log 2>/dev/null | sed 's/^/  no program: /'
fi
PHASE=time suite
