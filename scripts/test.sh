#!/usr/bin/env bash
# Runs every test of the project: Python (lint + pytest) and Rust (fmt, clippy, unit + integration).
# Creates training/.venv on first use (scripts/setup-python.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-python.sh
echo "== python: ruff"
training/.venv/bin/ruff check training
echo "== python: pytest"
(cd training && .venv/bin/python -m pytest -q -p no:cacheprovider)
echo "== rust: fmt + clippy"
cargo fmt --all -- --check
cargo clippy --all-targets --locked -- -D warnings
echo "== rust: tests"
cargo test --locked
