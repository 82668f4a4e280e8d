#!/usr/bin/env bash
# Writes training/requirements.lock: every Python package of the training side and its dev extra
# (pytest, ruff), pinned with the sha256 of each distribution, for every platform (uv's universal
# resolution). scripts/setup-python.sh installs from it with --require-hashes.
#   scripts/lock-python.sh                                   # newest versions pyproject allows
#   scripts/lock-python.sh -c <(training/.venv/bin/pip freeze --exclude-editable)   # keep the venv's
set -euo pipefail
cd "$(dirname "$0")/.."
UV_VENV=${UV_VENV:-/tmp/deeptrack-uv}
[ -x "$UV_VENV/bin/uv" ] || { python3 -m venv "$UV_VENV" && "$UV_VENV/bin/pip" install -q uv; }
"$UV_VENV/bin/uv" pip compile training/pyproject.toml --extra dev --generate-hashes --universal \
  --python-version 3.11 --no-annotate --custom-compile-command scripts/lock-python.sh \
  -o training/requirements.lock "$@"
