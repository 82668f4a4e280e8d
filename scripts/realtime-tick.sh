#!/usr/bin/env bash
# Issue 23's real-time criterion: the release daemon pinned to one core (CORE, default 1) serving a
# synthetic scene of VEHICLES (default 200) at 10 Hz on LANES (default 5: about 9 occupied neighbour
# slots a vehicle), sent from another core (LOAD_CORE, default 0) by examples/load over the ingest
# WebSocket for RUN_SECONDS (default 20; not SECONDS, bash's own counter). The tick, inference and
# stage means come from the daemon's own histograms (deeptrack_tick_duration_seconds,
# deeptrack_inference_duration_seconds, deeptrack_tick_stage_duration_seconds) between a scrape after
# a 5 s warm-up and one RUN_SECONDS later, while the load still runs: every tick between them
# predicts (predicted_ticks = ticks; until 2026-12-25 the second scrape came after the load ended,
# and the few empty ticks of its last second lowered the tick mean by about 3 %); learn_mean_ms is what each tick leaves to do after its
# publication (deeptrack_learning_duration_seconds; 0 from a build that learns inside the tick), and
# busy_over_inference the tick and that together over the model stage. Builds before e665492 time the
# model and the whole pipeline as "inference" and have no stages.
#   scripts/realtime-tick.sh
#   BASE=/work/base BASE_BIN=/work/base/target/release/deeptrack scripts/realtime-tick.sh
# BASE: a checkout of another commit (its models/ and default config) and BASE_BIN its release daemon,
# run alternately with this one for ROUNDS rounds (default 3), so that both see the same machine.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-rust.sh
CORE=${CORE:-1}; LOAD_CORE=${LOAD_CORE:-0}; PORT=${PORT:-18099}
VEHICLES=${VEHICLES:-200}; LANES=${LANES:-5}; SECONDS_RUN=${RUN_SECONDS:-20}; ROUNDS=${ROUNDS:-3}
cargo build --release --locked --bin deeptrack --example load
HERE=$(pwd)
# sum and count of a histogram in one scrape
scrape() { curl -sf "http://127.0.0.1:$PORT/metrics" | awk -v n="$1" '$1 == n"_sum" {s=$2} $1 == n"_count" {c=$2} END {print s, c}'; }
# per stage: sum and count of deeptrack_tick_stage_duration_seconds (none from a build without it)
stages() { curl -sf "http://127.0.0.1:$PORT/metrics" | sed -n 's/^deeptrack_tick_stage_duration_seconds_\(sum\|count\){stage="\([a-z]*\)"} /\2 \1 /p'; }
# the stages' mean milliseconds between two `stages` outputs, as a JSON object
stage_means() {
  awk 'FNR == NR {a[$1" "$2] = $3; next} {b[$1" "$2] = $3; if ($2 == "sum") order[++n] = $1}
    END {printf "{"; for (i = 1; i <= n; i++) {s = order[i]; c = b[s" count"] - a[s" count"];
      printf "%s\"%s\": %.3f", (i > 1 ? ", " : ""), s, (c > 0 ? 1e3 * (b[s" sum"] - a[s" sum"]) / c : 0)}; printf "}"}' "$1" "$2"
}
one() { # one() LABEL DIR BIN: start, warm up, measure, stop
  (cd "$2" && exec taskset -c "$CORE" "$3" serve --listen "127.0.0.1:$PORT" 2>/tmp/realtime-tick.log) &
  local pid=$!
  for _ in $(seq 300); do curl -sf "http://127.0.0.1:$PORT/healthz" >/dev/null && break; sleep 0.1; done
  taskset -c "$LOAD_CORE" target/release/examples/load --url "ws://127.0.0.1:$PORT" \
    --vehicles "$VEHICLES" --lanes "$LANES" --seconds $((SECONDS_RUN + 8)) > /tmp/realtime-load.txt &
  local load=$!
  sleep 5
  read -r t0 n0 < <(scrape deeptrack_tick_duration_seconds)
  read -r i0 m0 < <(scrape deeptrack_inference_duration_seconds)
  read -r l0 k0 < <(scrape deeptrack_learning_duration_seconds)
  stages > /tmp/realtime-stages0.txt
  sleep "$SECONDS_RUN"
  read -r t1 n1 < <(scrape deeptrack_tick_duration_seconds)
  read -r i1 m1 < <(scrape deeptrack_inference_duration_seconds)
  read -r l1 k1 < <(scrape deeptrack_learning_duration_seconds)
  stages > /tmp/realtime-stages1.txt
  wait $load
  kill $pid; wait $pid 2>/dev/null || true
  awk -v l="$1" -v st="$(stage_means /tmp/realtime-stages0.txt /tmp/realtime-stages1.txt)" -v t0="$t0" -v t1="$t1" -v n0="$n0" -v n1="$n1" -v i0="$i0" -v i1="$i1" -v m0="$m0" -v m1="$m1" \
    -v l0="${l0:-0}" -v l1="${l1:-0}" -v k0="${k0:-0}" -v k1="${k1:-0}" \
    'BEGIN {tick = (t1 - t0) / (n1 - n0); inf = (i1 - i0) / (m1 - m0); learn = (k1 > k0 ? (l1 - l0) / (k1 - k0) : 0);
      printf "{\"daemon\": \"%s\", \"ticks\": %d, \"predicted_ticks\": %d, \"tick_mean_ms\": %.2f, \"inference_mean_ms\": %.2f, \"tick_over_inference\": %.3f, \"learn_mean_ms\": %.3f, \"busy_over_inference\": %.3f, \"stages_ms\": %s}\n",
      l, n1 - n0, m1 - m0, 1e3 * tick, 1e3 * inf, tick / inf, 1e3 * learn, (tick + learn) / inf, st}'
  sed 's/^/  load: /' /tmp/realtime-load.txt
}
for r in $(seq "$ROUNDS"); do
  one this "$HERE" "$HERE/target/release/deeptrack"
  if [ -n "${BASE:-}" ]; then one base "$BASE" "$BASE_BIN"; fi
done
