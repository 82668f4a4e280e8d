#!/usr/bin/env bash
# Issue 22, part 5, a trial not shipped (models/README.md, "A range of noise levels"): the shipped
# 0.3.1 (its graphs in git at commit 3374867, read back by `recover.py`) fine-tuned with a range of
# tracker noise levels on the SUMO batches, clean inputs included, then its sigma head and
# calibration refitted as for 0.3.1, exported, and evaluated beside 0.3.1 on the same samples.
#   BASE=<checkpoint>  start from another checkpoint
# About 12 minutes on 2 cores once the SUMO sample cache exists (scripts/sumo-cache.sh builds it).
# Everything under training/runs/noise_range (ignored by git): the graphs in onnx/ (serve them with
# `deeptrack serve --model training/runs/noise_range/onnx/deeptrack.onnx`), the figures in eval/.
#   NOISE_INPUT=1  the second trial: the same fine-tuning, the network also given its history's noise
#                  level (`finetune --add-noise-input`, `model.noise_channels`); Python only (neither
#                  the exporter nor the daemon reads that input), so it stops at the offline figures
#                  of its MSE stage beside 0.3.1 and the first trial's (which must have run before),
#                  under training/runs/noise_input, and how far the decoder's weights on the level
#                  moved against its other inputs; about 12 minutes
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-python.sh
bash scripts/sumo-cache.sh
PY=training/.venv/bin/python
R=training/runs/noise_range
VERSION=${VERSION:-deeptrack-sumo-0.4.0-trial}
mkdir -p $R
BASE=${BASE:-}
if [ -z "$BASE" ]; then
  old=$R/v0.3.1
  mkdir -p $old
  for f in deeptrack.onnx deeptrack.ego_encoder.onnx deeptrack.nbr_encoder.onnx deeptrack.head.onnx test_vectors.json; do
    git show "3374867:models/$f" > "$old/$f"
  done
  $PY -m deeptrack_train.recover $old/deeptrack.onnx $R/v0.3.1.pt
  BASE=$R/v0.3.1.pt
fi
NOISE="--sumo-share 0.5 --clean-share 0.35 --noise-spread 2.0"
FT="$PY -m deeptrack_train.finetune --threads 2 $NOISE"
if [ -n "${NOISE_INPUT:-}" ]; then
  N=training/runs/noise_input
  $FT --add-noise-input true --base "$BASE" --out $N/ft --steps 3000 --eval-every 250 --lr 1e-4
  $PY -c "import sys, torch; w = torch.load(sys.argv[1], weights_only=False)['state_dict']['dec.lstm.weight_ih_l0']
print(f'decoder input weights, mean |w|: noise level {w[:, -2:].abs().mean():.4f}, other inputs {w[:, :-2].abs().mean():.4f}')" $N/ft/best.pt
  exec $PY -m deeptrack_train.evaluate --deeptrack $N/ft/best.pt --extra "v0.3.1=$BASE" "noise_range=$R/ft/best.pt" \
    --out $N/eval --max-sumo 50000
fi
$FT --base "$BASE" --out $R/ft --steps 3000 --eval-every 250 --lr 1e-4
$FT --base $R/ft/best.pt --out $R/ft_head --steps 3000 --eval-every 500 --lr 1e-3 --loss nll_head
$FT --base $R/ft_head/best.pt --out $R/ft_head2 --steps 8000 --eval-every 1000 --lr 5e-4 --loss nll_head
$PY -m deeptrack_train.calibrate $R/ft_head2/best.pt $R/final.pt
mkdir -p $R/onnx
$PY -m deeptrack_train.export --ckpt $R/final.pt --out $R/onnx/deeptrack.onnx --version "$VERSION"
$PY -m deeptrack_train.evaluate --deeptrack $R/final.pt --extra "v0.3.1=$BASE" --out $R/eval --max-sumo 100000
