#!/usr/bin/env bash
# Runs every test of the project: Rust (fmt, clippy, unit + integration) and Python (lint + pytest).
# Installs the Debian servers the tests use (scripts/setup-system.sh: Prometheus, Mosquitto, Chromium),
# makes sure of the pinned Rust toolchain (scripts/setup-rust.sh) and creates training/.venv
# (scripts/setup-python.sh) on first use. The Rust checks come before the long Python install, so a
# format or lint failure shows in the first minutes.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-system.sh
bash scripts/setup-rust.sh
echo "== rust: fmt + clippy"
cargo fmt --all -- --check
cargo clippy --all-targets --locked -- -D warnings
bash scripts/setup-python.sh
echo "== python: ruff"
training/.venv/bin/ruff check training
echo "== python: pytest"
(cd training && .venv/bin/python -m pytest -q -p no:cacheprovider)
echo "== rust: tests (disk before: $(df -h --output=avail . | tail -1 | tr -d ' ') free)"
# Incremental caches help an edit-compile loop, not one full run; they were 2.3 GB of a CI target.
CARGO_INCREMENTAL=${CARGO_INCREMENTAL:-0} cargo test --locked
echo "== disk after: $(du -sh target 2>/dev/null | cut -f1) in target, $(df -h --output=avail . | tail -1 | tr -d ' ') free"
