#!/usr/bin/env bash
# Issue 22, part 5: does more real traffic make the shipped network better? (models/README.md, "More
# real traffic: first trials".) From the shipped model (its split graphs back to a checkpoint,
# recover.py), three MSE fine-tunings, then every one beside the shipped model on the same samples
# (compare.py: SUMO validation and unseen-layout test with the tracker noise model and clean, real
# US-101 both periods, the I-80 minute):
#   real_only              the US-101 08:05-08:20 fragments and the I-80 car-following pairs, as recorded
#   real_only_noisy_pairs  the same, the pairs (EMD-smoothed) with the tracker noise model
#   with_sumo              the same as real_only_noisy_pairs, half of the batches SUMO training scenes
# Model selection inside each run: the validation splits only (finetune.py). Needs the SUMO sample
# cache (scripts/rebuild-model.sh makes it; built here when missing: 52 min here). The trials: about
# 40 min on 2 cores shared with builds. Writes models/trials-real-data.{json,md}.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-python.sh
PY=training/.venv/bin/python
R=training/runs/trials
bash scripts/sumo-cache.sh
mkdir -p $R
[ -f $R/shipped.pt ] || $PY -m deeptrack_train.recover models/deeptrack.onnx $R/shipped.pt
FT="$PY -m deeptrack_train.finetune --base $R/shipped.pt --i80-pairs true --lr 1e-4 --eval-every 250"
$FT --out $R/real_only --threads 1 --sumo-share 0 --steps 1500
$FT --out $R/real_only_noisy_pairs --threads 1 --sumo-share 0 --steps 1500 --pairs-noise true
$FT --out $R/with_sumo --threads 2 --sumo-share 0.5 --steps 2000 --pairs-noise true
$PY -m deeptrack_train.compare --max-sumo 20000 --out models/trials-real-data shipped=$R/shipped.pt \
  real_only=$R/real_only/best.pt real_only_noisy_pairs=$R/real_only_noisy_pairs/best.pt \
  with_sumo=$R/with_sumo/best.pt
cat models/trials-real-data.md
