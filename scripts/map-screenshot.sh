#!/usr/bin/env bash
# Writes docs/map-page.png: the live map page (GET /) in headless Chromium, after 8 s of 120
# synthetic vehicles (examples/load, the traffic the tick benchmarks use) sent to a release daemon
# on the shipped model and default config. (The real US-101 fragments in ../shared hold only a few
# vehicles at a time.) Needs chromium (scripts/setup-system.sh installs it). The scene is held
# still afterwards (no quiet-clock ticks), so the picture shows one whole tick.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-rust.sh
bash scripts/setup-system.sh
cargo build --release --locked --bin deeptrack --example load
PORT=${PORT:-18090}
OUT=${1:-docs/map-page.png}
DEEPTRACK_LISTEN=127.0.0.1:$PORT DEEPTRACK_SCENE_QUIET_FALLBACK_S=3600 \
  target/release/deeptrack serve >/tmp/deeptrack-screenshot.log 2>&1 &
DAEMON=$!
trap 'kill $DAEMON 2>/dev/null || true' EXIT
for _ in $(seq 100); do
  curl -sf "http://127.0.0.1:$PORT/readyz" >/dev/null && break
  sleep 0.2
done
target/release/examples/load --url "ws://127.0.0.1:$PORT" --vehicles 120 --seconds 8 | tail -2
PROFILE=$(mktemp -d)
chromium --headless --no-sandbox --disable-gpu --hide-scrollbars --window-size=1400,700 \
  --virtual-time-budget=5000 --user-data-dir="$PROFILE" --screenshot="$OUT" "http://127.0.0.1:$PORT/" 2>/dev/null
rm -rf "$PROFILE"
echo "wrote $OUT ($(stat -c %s "$OUT") bytes)"
