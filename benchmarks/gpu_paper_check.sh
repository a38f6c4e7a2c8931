#!/usr/bin/env bash
# The paper preset on one GPU, in one command that fits a short device lease (estimated at 10 minutes on one H100):
#   1. one training step at 256 x 704, mono and with temporal stereo (both costs): time and peak memory side by side
#      (benchmarks/bench_stereo_step.py, ratios to the one-keyframe step);
#   2. STEPS steps of `langocc train --config paper` on a 4-scene synthetic world (oracle teacher at 256 x 704):
#      the trainer's own step times, loss and lr in RUN/metrics.jsonl.
# Every output goes under OUT (device.txt, stereo_step.txt / .json, world/, run/); rerunning resumes the world and
# the run. CONFIG, DEVICE, STEPS and IMAGE override the defaults, e.g. the CPU smoke run of the plumbing:
#   CONFIG=tiny DEVICE=cpu STEPS=2 IMAGE=64x112 bash benchmarks/gpu_paper_check.sh /tmp/check
# Usage: bash benchmarks/gpu_paper_check.sh OUT
set -euo pipefail
OUT=${1:?usage: bash benchmarks/gpu_paper_check.sh OUT}
CONFIG=${CONFIG:-paper}
DEVICE=${DEVICE:-cuda}
STEPS=${STEPS:-200}
IMAGE=${IMAGE:-256x704}
BIN=${BIN:-.venv/bin}
mkdir -p "$OUT"
{
  date -u
  git rev-parse --short HEAD 2>/dev/null || true
  if [ "$DEVICE" != cpu ]; then nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; fi
  "$BIN/python" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda)"
} > "$OUT/device.txt"
cat "$OUT/device.txt"

"$BIN/python" benchmarks/bench_stereo_step.py --config "$CONFIG" --device "$DEVICE" --repeats 3 \
  --json "$OUT/stereo_step.json" | tee "$OUT/stereo_step.txt"

W="$OUT/world"
[ -f "$W/dataroot/splits.json" ] || "$BIN/langocc" synth --out "$W/dataroot" --scenes 4 --frames 20 --seed 0 \
  --image-scale 0.5 --val-scenes 1 --test-scenes 0
[ -d "$W/mcap" ] || "$BIN/langocc" ingest --dataroot "$W/dataroot" --version v1.0-synth --occ3d "$W/dataroot/gts" \
  --out "$W/mcap"
[ -f "$W/cache/manifest.json" ] || "$BIN/langocc" extract-features --mcap "$W/mcap" --out "$W/cache" \
  --teacher oracle --image-size "$IMAGE" --device "$DEVICE"
"$BIN/langocc" train --cache "$W/cache" --config "$CONFIG" --out "$OUT/run" --device "$DEVICE" \
  --set train.max_steps="$STEPS" --resume
tail -n 3 "$OUT/run/metrics.jsonl"
