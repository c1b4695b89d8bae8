#!/usr/bin/env bash
# One device-machine session: install, record the environment, run the GPU tests, run the benchmark,
# split one eager step into host and device time.
# Usage (repository root, CUDA machine): OUT=/some/dir bash bench/device_run.sh
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-bench_out}
mkdir -p "$OUT"
python -m pip install -q -e . --no-deps --no-build-isolation 2>&1 | tail -2
# Without the editable install, map kernels/ to polarbev.kernels by a link (as pyproject does).
python -c "import polarbev.kernels" 2>/dev/null || ln -s ../kernels polarbev/kernels
nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv | tee "$OUT/env.txt"
python -c "import torch, triton; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'triton', triton.__version__)" | tee -a "$OUT/env.txt"
timeout ${TEST_TIMEOUT:-300} python -m pytest -q -m gpu tests/test_kernels_gpu.py -k "${TEST_FILTER:-not nothing}" -p no:cacheprovider -W ignore 2>&1 | tee "$OUT/gpu_tests.log" | tail -25
timeout ${BENCH_TIMEOUT:-240} python bench/bench_ops.py --json "$OUT/bench_ops.json" --markdown "$OUT/bench_ops.md" 2>&1 | tee "$OUT/bench.log" | tail -30
timeout ${PROFILE_TIMEOUT:-120} python bench/profile_host.py > "$OUT/profile_host.txt" 2>&1
head -24 "$OUT/profile_host.txt"
