#!/usr/bin/env bash
# What each attack of issue 18 costs (examples/client_costs.rs): a release daemon with tokens on
# loopback, 500 vehicles at 10 Hz, one phase per attack beside phases without one. Prints RSS, tick
# p50/p99, the slowest /healthz, ticks missed and what each attack got through; figures in
# docs/hardening.md.   scripts/client-costs.sh [--phase 30] [--attacks none,pingflood,none]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-rust.sh
PORT=${PORT:-18081}
cargo build --release --locked --bin deeptrack --example client_costs
gen() { head -c 18 /dev/urandom | od -An -tx1 | tr -d ' \n'; }
T_TRACKER=$(gen); T_READ=$(gen); T_PROM=$(gen)
TOKENS="radar:ingest+clock:$T_TRACKER;tmc:read:$T_READ;prom:metrics:$T_PROM"
ATTACKERS=""
for i in $(seq 8); do t=$(gen); TOKENS="$TOKENS;evil$i:read:$t"; ATTACKERS="$ATTACKERS${ATTACKERS:+,}$t"; done
DEEPTRACK_AUTH_TOKENS="$TOKENS" DEEPTRACK_LISTEN=127.0.0.1:$PORT target/release/deeptrack serve 2>/tmp/deeptrack-costs.log &
PID=$!
trap 'kill $PID 2>/dev/null || true' EXIT
for _ in $(seq 100); do curl -sf "http://127.0.0.1:$PORT/healthz" >/dev/null && break; sleep 0.1; done
target/release/examples/client_costs --url "http://127.0.0.1:$PORT" --pid "$PID" \
  --tracker-token "$T_TRACKER" --reader-token "$T_READ" --metrics-token "$T_PROM" \
  --attacker-tokens "$ATTACKERS" "$@"
