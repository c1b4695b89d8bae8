#!/usr/bin/env bash
# One device-machine session: record the environment, run the GPU tests, compare this checkout with
# an older one (BEFORE) in the same run, then benchmark the fused ops in full.
#   PART=compare: the fused ops' CUDA-graph times (bench_ops.py --graph-only), BEFORE and this checkout.
#   PART=bench:   bench_ops.py with eager and graph times (this checkout).
#   PART=all (default): both, after the GPU tests.
# BEFORE: a source tree of the older commit, e.g. `mkdir .before && git archive HEAD~1 | tar -x -C .before`
# (git-ignored; carry it to the device machine). Wheels the machine lacks (efficientnet-pytorch) go in .whl/.
# Usage (repository root, CUDA machine): OUT=/some/dir [BEFORE=.before] [PART=all] bash bench/device_run.sh
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-bench_out}
BEFORE=${BEFORE:-.before}
PART=${PART:-all}
mkdir -p "$OUT"
if [ -d .whl ]; then
  python -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl && export PYTHONPATH=/tmp/site
fi
# Both trees run from source: kernels/ becomes polarbev.kernels by a link, as pyproject maps it.
for tree in . "$BEFORE"; do
  [ -d "$tree/polarbev" ] && [ ! -e "$tree/polarbev/kernels" ] && ln -s ../kernels "$tree/polarbev/kernels"
done
after=$(pwd)
before=$(cd "$BEFORE" 2>/dev/null && pwd)
run_in() {  # $1 = tree, rest = command
  local tree=$1; shift
  PYTHONPATH="$tree:${PYTHONPATH:-}" "$@"
}
nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv | tee "$OUT/env.txt"
python -c "import torch, triton; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'triton', triton.__version__)" | tee -a "$OUT/env.txt"
if [ "$PART" != bench ]; then
  run_in "$after" timeout ${TEST_TIMEOUT:-300} python -m pytest -q -m gpu tests/test_kernels_gpu.py -p no:cacheprovider \
    -W ignore 2>&1 | tee "$OUT/gpu_tests.log" | tail -8
fi
if [ "$PART" != bench ] && [ -n "$before" ]; then
  for side in before after; do
    tree=$before; [ $side = after ] && tree=$after
    run_in "$tree" timeout 240 python "$after/bench/bench_ops.py" --graph-only \
        --json "$OUT/bench_ops_graph_${side}.json" --markdown "$OUT/bench_ops_graph_${side}.md" > "$OUT/graph_${side}.log" 2>&1
  done
  python "$after/bench/compare_runs.py" "$OUT" | tee "$OUT/compare.md"
fi
if [ "$PART" != compare ]; then
  run_in "$after" timeout ${BENCH_TIMEOUT:-300} python bench/bench_ops.py --json "$OUT/bench_ops.json" \
    --markdown "$OUT/bench_ops.md" 2>&1 | tee "$OUT/bench.log" | tail -22
fi
