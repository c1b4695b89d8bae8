#!/usr/bin/env bash
# The GPU run: the GPU tests of the kernels and the engine, then `polarbev bench`, whose rows go to
# $OUT/store.jsonl (back in the repository: `polarbev bench --merge <that file> --render`).
# Usage (repository root, CUDA machine):
#   OUT=/some/dir COMMIT=$(git rev-parse --short=12 HEAD) [SUITES="end-to-end ops"] [BENCH_ARGS=--quick] \
#   [SUITE_TIMEOUT=300] [TESTS=0] [GPU_TESTS="tests/x.py"] [GPU_TEST_ARGS="-n 8"] bash bench/device_bench.sh
# Each suite is its own `polarbev bench` call with its own time limit (SUITE_TIMEOUT seconds), so a slow
# one does not starve the rest; their output goes to $OUT/bench.log. COMMIT names the code the rows come from
# (a copied working tree has no git to say it; commit first): the rows also carry a hash of the sources.
# Give the GPU tests no per-test timeout: the first Triton compiles of each pytest-xdist worker are slow.
# Wheels of packages the machine lacks may lie in .whl/ (bench/install_wheels.sh).
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-bench_out}
mkdir -p "$OUT"
source bench/install_wheels.sh
[ -e polarbev/kernels ] || ln -s ../kernels polarbev/kernels  # pyproject maps kernels/ to polarbev.kernels
export PYTHONPATH="$(pwd):${PYTHONPATH:-}" POLARBEV_CACHE=${POLARBEV_CACHE:-/tmp/polarbev-cache}
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT/env.txt"
python -c "import torch, triton; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'triton', triton.__version__)" | tee -a "$OUT/env.txt"
if [ "${TESTS:-1}" = 1 ]; then
  # shellcheck disable=SC2086
  timeout "${TEST_TIMEOUT:-300}" python -m pytest -q -m gpu -p no:cacheprovider ${GPU_TEST_ARGS:-} \
    ${GPU_TESTS:-tests/test_kernels_gpu.py tests/test_tolerance.py tests/test_inference.py tests/test_depth_splat.py tests/test_deployment_gpu.py} \
    2>&1 | tee "$OUT/gpu_tests.log" | tail -8
fi
: "${COMMIT:?COMMIT=<sha> names the code the rows come from}"
for suite in ${SUITES:-$(python -c "from polarbev.benchmark.registry import SUITES; print(*SUITES)")}; do
  echo "== $suite" >> "$OUT/bench.log"
  # shellcheck disable=SC2086
  timeout "${SUITE_TIMEOUT:-300}" python -m polarbev bench "$suite" ${BENCH_ARGS:-} --commit "$COMMIT" \
    --store "$OUT/store.jsonl" >> "$OUT/bench.log" 2>&1
  echo "$suite: exit $?"
done
