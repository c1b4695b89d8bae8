#!/usr/bin/env bash
# The GPU run of the benchmarks: the GPU tests of the engine and the kernels, then, with RING=1, the
# fused ring-conv benchmark (python -m polarbev.benchmark.ring_conv), then `polarbev bench` (every case,
# the stage breakdown, agreement, profile, training rate, CPU section), then, with SUITE=1, the
# pytest-benchmark suite. Everything goes under $OUT.
# Usage (repository root, CUDA machine):
#   OUT=/some/dir [BENCH_ARGS="--compile"] [BENCH=0] [RING=1] [SUITE=1] [GPU_TESTS="tests/x.py tests/y.py::name"] \
#   bash bench/device_bench.sh        (BENCH=0 skips `polarbev bench`; each part has a *_TIMEOUT in seconds)
# Wheels of packages the machine lacks (efficientnet-pytorch, nuscenes-devkit, ...) may lie in .whl/.
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-bench_out}
mkdir -p "$OUT"
source bench/install_wheels.sh
[ -e polarbev/kernels ] || ln -s ../kernels polarbev/kernels  # pyproject maps kernels/ to polarbev.kernels
export PYTHONPATH="$(pwd):${PYTHONPATH:-}" POLARBEV_CACHE=${POLARBEV_CACHE:-/tmp/polarbev-cache}
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT/env.txt"
python -c "import torch, triton; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'triton', triton.__version__)" | tee -a "$OUT/env.txt"
timeout "${TEST_TIMEOUT:-300}" python -m pytest -q -m gpu ${GPU_TESTS:-tests/test_inference.py tests/test_kernels_gpu.py} \
  -p no:cacheprovider 2>&1 | tee "$OUT/gpu_tests.log" | tail -6
if [ "${RING:-0}" = 1 ]; then
  timeout "${RING_TIMEOUT:-240}" python -m polarbev.benchmark.ring_conv --json "$OUT/ring_conv.json" \
    --markdown "$OUT/ring_conv.md" 2>&1 | tee "$OUT/ring_conv.log" | tail -4
fi
if [ "${BENCH:-1}" = 1 ]; then
  # shellcheck disable=SC2086
  timeout "${BENCH_TIMEOUT:-420}" python -m polarbev bench --json "$OUT/bench.json" --markdown "$OUT/bench.md" \
    ${BENCH_ARGS:-} 2>&1 | tee "$OUT/bench.log" | grep -v "^|"
fi
if [ "${SUITE:-0}" = 1 ]; then
  timeout "${SUITE_TIMEOUT:-240}" python -m pytest -q bench/ -p no:cacheprovider --benchmark-json "$OUT/pytest_bench.json" \
    --benchmark-columns=median,mean,min,rounds 2>&1 | tee "$OUT/pytest_bench.log" | tail -45
fi
