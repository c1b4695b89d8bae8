#!/usr/bin/env bash
# Trains the checkpoint `polarbev demo` ships (polarbev/assets/demo_tiny.pt): the tiny preset on a
# synthetic dataset of another seed than the demo's (10 scenes x 40 samples, 256x144 cameras, seed 1;
# 320 train / 80 val samples), so the demo's val samples are unseen. Then the demo scores it.
# Usage (repository root, CUDA machine): OUT=/some/dir STEPS=4000 bash bench/train_demo_checkpoint.sh
# Wheels of packages the machine lacks (nuscenes-devkit, efficientnet-pytorch, ...) may lie in .whl/.
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-demo_out}
STEPS=${STEPS:-4000}
DATA=${DATA:-/tmp/polarbev-demo-train}
RUN=${RUN:-/tmp/polarbev-demo-run}
mkdir -p "$OUT"
source bench/install_wheels.sh
python -m pip install -q -e . --no-deps --no-build-isolation 2>&1 | tail -2
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$OUT/env.txt"
python -c "import torch, triton, numpy; print('torch', torch.__version__, 'triton', triton.__version__, 'numpy', numpy.__version__)" | tee -a "$OUT/env.txt"
start=$(date +%s)
python -m polarbev synthetic "$DATA" --scenes 10 --samples-per-scene 40 --width 256 --height 144 --seed 1 --quiet
echo "dataset ready after $(( $(date +%s) - start )) s" | tee -a "$OUT/env.txt"
python -m polarbev train --dataroot "$DATA" --version v1.0-mini --output-dir "$RUN" --preset tiny \
  --batch-size 8 --global-batch 8 --steps "$STEPS" --max-lr 3e-3 --workers 12 --log-every 50 \
  --val-every 1000 --checkpoint-every 1000 --max-val-samples 80 --max-minutes "${MINUTES:-7}" --no-progress 2>&1 | tee "$OUT/train.log" | tail -30
echo "trained after $(( $(date +%s) - start )) s" | tee -a "$OUT/env.txt"
python bench/slim_checkpoint.py "$RUN/last.pt" "$OUT/demo_tiny.pt"
cp "$RUN/metrics.jsonl" "$RUN/training_curves.png" "$OUT/"
python -m polarbev demo --checkpoint "$OUT/demo_tiny.pt" --cache-dir /tmp/polarbev-cache --output "$OUT/demo_gpu.png" 2>&1 | tail -3 | tee -a "$OUT/env.txt"
