#!/usr/bin/env bash
# Creates training/.venv and installs the training side (torch, SUMO, onnx, ...) and its dev tools
# (pytest, ruff) from training/requirements.lock: exact versions, every file checked against its
# sha256 (pip --require-hashes). scripts/lock-python.sh rewrites the lock.
# Idempotent: re-running only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x training/.venv/bin/python ]; then
  "$PY" -m venv training/.venv
fi
training/.venv/bin/python -m pip install -q --upgrade pip
# no wheel cache: torch and its CUDA wheels are ~3 GB, and a cache would hold them twice on disk
training/.venv/bin/python -m pip install -q --no-cache-dir --require-hashes -r training/requirements.lock
# the project itself, without resolving anything more
training/.venv/bin/python -m pip install -q --no-deps -e training
echo "venv ready: training/.venv ($(training/.venv/bin/python -c 'import torch; print("torch", torch.__version__)'))"
