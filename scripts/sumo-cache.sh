#!/usr/bin/env bash
# The SUMO sample cache (training/data/cache: train / val / test, split by scenario) from the
# scenario plans of sumo_scenes.PLANS, built only when it is missing (11 min on 2 cores here).
# Used by the scripts that train or compare models on it; rebuild-model.sh always builds its own.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=training/.venv/bin/python
[ -f training/data/cache/train.npz ] && exit 0
for plan in test val train; do
  $PY -m deeptrack_train.sumo_scenes --plan $plan --out training/data/sumo/$plan --jobs 2
done
$PY -m deeptrack_train.data --plans training/data/sumo --out training/data/cache --jobs 2
