#!/usr/bin/env bash
# Soak under attack (issue 10): a release daemon with tokens on loopback, then examples/soak.rs for
# SOAK_SECONDS (default 600): 200 vehicles at 10 Hz from the tracker, a second source attacking the clock
# and the parser, 50 stream clients that never read, 19,000 idle connections at 120 s, a slowloris
# wave at 300 s, and the second ring's attacks in turn (issue 18: ping flood, HTTP/2 with a shut
# window, readers that never read, 250 filtered streams, slot lockout). Prints RSS, tick p50/p99 and
# every loss; figures in docs/hardening.md.
#   scripts/soak.sh            SOAK_SECONDS=60 scripts/soak.sh --vehicles 500 --stuck 0 --flood 0
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-rust.sh
# not SECONDS: that is bash's own counter of seconds since the shell started (0 here)
SECONDS_RUN=${SOAK_SECONDS:-600}
PORT=${PORT:-18080}
cargo build --release --locked --bin deeptrack --example soak
gen() { head -c 18 /dev/urandom | od -An -tx1 | tr -d ' \n'; }
T_TRACKER=$(gen); T_EVIL=$(gen); T_READ=$(gen); T_PROM=$(gen)
TOKENS="radar:ingest+clock:$T_TRACKER;evil:ingest:$T_EVIL;tmc:read:$T_READ;prom:metrics:$T_PROM"
READ_ATTACKERS=""
for i in $(seq 8); do t=$(gen); TOKENS="$TOKENS;peek$i:read:$t"; READ_ATTACKERS="$READ_ATTACKERS${READ_ATTACKERS:+,}$t"; done
export DEEPTRACK_AUTH_TOKENS="$TOKENS"
DEEPTRACK_LISTEN=127.0.0.1:$PORT target/release/deeptrack serve 2>/tmp/deeptrack-soak.log &
PID=$!
trap 'kill $PID 2>/dev/null || true' EXIT
for _ in $(seq 100); do curl -sf "http://127.0.0.1:$PORT/healthz" >/dev/null && break; sleep 0.1; done
unset DEEPTRACK_AUTH_TOKENS
target/release/examples/soak --url "http://127.0.0.1:$PORT" --seconds "$SECONDS_RUN" --pid "$PID" \
  --tracker-token "$T_TRACKER" --attacker-token "$T_EVIL" --reader-token "$T_READ" --metrics-token "$T_PROM" \
  --read-attacker-tokens "$READ_ATTACKERS" \
  --every "${EVERY:-30}" "$@"
