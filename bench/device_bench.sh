#!/usr/bin/env bash
# The GPU run of the benchmarks: the GPU tests of the engine and the kernels (TESTS=0 skips them), then
# the parts switched on:
#   RING=1        the fused ring-conv benchmark (python -m polarbev.benchmark.ring_conv; RING_ARGS="--quick")
#   STEP=1        the trainer's bf16 step, eager and compiled, GPU-only and fed by its loader from 1600x900
#                 synthetic cameras (python -m polarbev.benchmark.training; STEP_ARGS="--case fast_224x480")
#   SPLAT=1       the depth-splat kernel against its index_add_ reference (python -m polarbev.benchmark.depth_splat)
#   TRANSFORMS=1  height- vs depth-based and polar vs rectangular FPS (python -m polarbev.benchmark.view_transforms;
#                 about 25 s per model and variant on an H100, 9 of them)
#   ABLATE=1      `polarbev ablate $ABLATE_TABLE` (default all) on a synthetic dataset (ABLATE_ARGS, e.g.
#                 "--minutes 1"); ABLATE_FROM=DIR resumes an earlier call's table: the finished rows of
#                 DIR/runs (their result.json and settings.json) are skipped
#   BENCH=1       `polarbev bench` (every case, stages, agreement, profile, training rate, CPU section; the default)
#   SUITE=1       the pytest-benchmark suite
# GPU_TEST_ARGS adds pytest options, e.g. "-n 8" with pytest-xdist's wheel in .whl/ (Triton's first compile of the
# kernels' specialisations then runs in 8 processes; they share its disk cache).
# Everything goes under $OUT. Usage (repository root, CUDA machine):
#   OUT=/some/dir [BENCH_ARGS="--compile"] [BENCH=0] [RING=1] ... [GPU_TESTS="tests/x.py tests/y.py::name"] \
#   bash bench/device_bench.sh        (each part has a *_TIMEOUT in seconds)
# PACK=1 writes the results under $WORK (default /tmp/polarbev-bench) instead and, after each part, packs its
# files but the checkpoints into the single file $OUT/results.tar.gz (for a runner that returns few files).
# Wheels of packages the machine lacks (efficientnet-pytorch, nuscenes-devkit, ...) may lie in .whl/.
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-bench_out}
if [ "${PACK:-0}" = 1 ]; then RESULTS=${WORK:-/tmp/polarbev-bench}; else RESULTS=$OUT; fi
mkdir -p "$OUT" "$RESULTS"
pack() {  # the results so far as $OUT/results.tar.gz (PACK=1 only), replaced whole so a kill leaves the last one
  [ "${PACK:-0}" = 1 ] || return 0
  tar -czf "$OUT/results.tar.gz.part" -C "$RESULTS" --exclude='*.pt' --exclude='.*.lock' . &&
    mv "$OUT/results.tar.gz.part" "$OUT/results.tar.gz"
}
source bench/install_wheels.sh
[ -e polarbev/kernels ] || ln -s ../kernels polarbev/kernels  # pyproject maps kernels/ to polarbev.kernels
export PYTHONPATH="$(pwd):${PYTHONPATH:-}" POLARBEV_CACHE=${POLARBEV_CACHE:-/tmp/polarbev-cache}
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$RESULTS/env.txt"
python -c "import torch, triton; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'triton', triton.__version__)" | tee -a "$RESULTS/env.txt"
if [ "${TESTS:-1}" = 1 ]; then
  # shellcheck disable=SC2086
  timeout "${TEST_TIMEOUT:-300}" python -m pytest -q -m gpu ${GPU_TESTS:-tests/test_inference.py tests/test_kernels_gpu.py} \
    -p no:cacheprovider ${GPU_TEST_ARGS:-} 2>&1 | tee "$RESULTS/gpu_tests.log" | tail -6
  pack
fi
if [ "${RING:-0}" = 1 ]; then
  # shellcheck disable=SC2086
  timeout "${RING_TIMEOUT:-240}" python -m polarbev.benchmark.ring_conv ${RING_ARGS:-} --json "$RESULTS/ring_conv.json" \
    --markdown "$RESULTS/ring_conv.md" 2>&1 | tee "$RESULTS/ring_conv.log" | tail -4
  pack
fi
if [ "${STEP:-0}" = 1 ]; then
  # shellcheck disable=SC2086
  timeout "${STEP_TIMEOUT:-480}" python -m polarbev.benchmark.training --camera-size 1600x900 ${STEP_ARGS:-} \
    --json "$RESULTS/train_step.json" 2>&1 | tee "$RESULTS/train_step.log" | grep -v "random init" | tail -8
  pack
fi
if [ "${SPLAT:-0}" = 1 ]; then
  timeout "${SPLAT_TIMEOUT:-180}" python -m polarbev.benchmark.depth_splat --json "$RESULTS/depth_splat.json" \
    --markdown "$RESULTS/depth_splat.md" 2>&1 | tee "$RESULTS/depth_splat.log" | tail -12
  pack
fi
if [ "${TRANSFORMS:-0}" = 1 ]; then
  timeout "${TRANSFORMS_TIMEOUT:-300}" python -m polarbev.benchmark.view_transforms --json "$RESULTS/view_transforms.json" \
    --markdown "$RESULTS/view_transforms.md" 2>&1 | tee "$RESULTS/view_transforms.log" | tail -12
  pack
fi
if [ "${ABLATE:-0}" = 1 ]; then
  if [ -n "${ABLATE_FROM:-}" ]; then
    for result in "$ABLATE_FROM"/runs/*/result.json; do
      [ -e "$result" ] || continue
      row="$RESULTS/ablation/runs/$(basename "$(dirname "$result")")"
      mkdir -p "$row" && cp "$result" "$(dirname "$result")/settings.json" "$row/"
    done
  fi
  python -m polarbev synthetic /tmp/ablation_data --scenes 10 --samples-per-scene 12 --workers "$(nproc)" --quiet
  # shellcheck disable=SC2086
  timeout "${ABLATE_TIMEOUT:-420}" python -m polarbev ablate "${ABLATE_TABLE:-all}" --dataroot /tmp/ablation_data \
    --output "$RESULTS/ablation" ${ABLATE_ARGS:-} 2>&1 | tee "$RESULTS/ablate.log" | tail -30
  pack
fi
if [ "${BENCH:-1}" = 1 ]; then
  # shellcheck disable=SC2086
  timeout "${BENCH_TIMEOUT:-420}" python -m polarbev bench --json "$RESULTS/bench.json" --markdown "$RESULTS/bench.md" \
    ${BENCH_ARGS:-} 2>&1 | tee "$RESULTS/bench.log" | grep -v "^|"
  pack
fi
if [ "${SUITE:-0}" = 1 ]; then
  timeout "${SUITE_TIMEOUT:-240}" python -m pytest -q bench/ -p no:cacheprovider --benchmark-json "$RESULTS/pytest_bench.json" \
    --benchmark-columns=median,mean,min,rounds 2>&1 | tee "$RESULTS/pytest_bench.log" | tail -45
  pack
fi
