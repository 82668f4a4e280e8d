# deeptrack recording and alert rules. Checked by `promtool check rules` and unit-tested by
# `promtool test rules deploy/prometheus/rules_test.yml` (tests/monitoring.rs runs both, and loads
# this file into a real Prometheus scraping a live daemon).
#
# The tick budget is the model's sampling period, 0.2 s (5 Hz, docs/model-interface.md): a tick
# that takes longer than that delays the next one. `job="deeptrack"` is the scrape job of
# deploy/prometheus/prometheus.yml; every expression keeps the `instance` label, so one rule file
# serves a corridor of units.
groups:
  - name: deeptrack.recording
    rules:
      - record: instance:deeptrack_tick_duration_seconds:p50_1m
        expr: histogram_quantile(0.5, sum by (instance, le) (rate(deeptrack_tick_duration_seconds_bucket{job="deeptrack"}[1m])))
      - record: instance:deeptrack_tick_duration_seconds:p99_1m
        expr: histogram_quantile(0.99, sum by (instance, le) (rate(deeptrack_tick_duration_seconds_bucket{job="deeptrack"}[1m])))
      - record: instance:deeptrack_inference_duration_seconds:p99_1m
        expr: histogram_quantile(0.99, sum by (instance, le) (rate(deeptrack_inference_duration_seconds_bucket{job="deeptrack"}[1m])))
      - record: instance:deeptrack_update_to_prediction_seconds:p99_1m
        expr: histogram_quantile(0.99, sum by (instance, le) (rate(deeptrack_update_to_prediction_seconds_bucket{job="deeptrack"}[1m])))
      - record: instance:deeptrack_track_updates:rate1m
        expr: sum by (instance, result) (rate(deeptrack_track_updates_total{job="deeptrack"}[1m]))
      # the share of updates refused, over every update received (0 when none arrived)
      - record: instance:deeptrack_track_updates_rejected:ratio_5m
        expr: |
          sum by (instance) (rate(deeptrack_track_updates_total{job="deeptrack", result!="accepted"}[5m]))
            / clamp_min(sum by (instance) (rate(deeptrack_track_updates_total{job="deeptrack"}[5m])), 1e-9)
      - record: instance:deeptrack_predictions:rate1m
        expr: sum by (instance) (rate(deeptrack_predictions_total{job="deeptrack"}[1m]))
      - record: instance:deeptrack_ws_dropped_messages:rate5m
        expr: sum by (instance) (rate(deeptrack_ws_dropped_messages_total{job="deeptrack"}[5m]))
      - record: instance:deeptrack_http_refusals:rate5m
        expr: sum by (instance, code) (rate(deeptrack_http_refusals_total{job="deeptrack"}[5m]))

  - name: deeptrack.alerts
    rules:
      - alert: DeeptrackDown
        expr: up{job="deeptrack"} == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "deeptrack {{ $labels.instance }} does not answer its scrape"
          description: "Prometheus has not scraped /metrics for 1 minute: the daemon is down, or the metrics token is wrong."
      - alert: DeeptrackNotReady
        expr: deeptrack_ready{job="deeptrack"} == 0
        for: 30s
        labels: {severity: critical}
        annotations:
          summary: "deeptrack {{ $labels.instance }} is not ready"
          description: "The inference worker is not running or is stuck on a tick (as /readyz). After server.unhealthy_after_s the daemon exits for its supervisor."
      - alert: DeeptrackTickOverBudget
        expr: instance:deeptrack_tick_duration_seconds:p99_1m > 0.2
        for: 2m
        labels: {severity: warning}
        annotations:
          summary: "deeptrack {{ $labels.instance }}: p99 tick {{ $value | humanizeDuration }} over the 0.2 s budget"
          description: "Ticks take longer than the sampling period, so predictions fall behind. Too many vehicles for this CPU, or a noisy neighbour on the box."
      - alert: DeeptrackTicksSkipped
        expr: increase(deeptrack_ticks_skipped_total{job="deeptrack"}[5m]) > 0
        labels: {severity: warning}
        annotations:
          summary: "deeptrack {{ $labels.instance }} skipped {{ $value }} ticks in 5 minutes"
          description: "The scene clock jumped ahead of the ticks (a tracker time jump or a worker that could not keep up)."
      - alert: DeeptrackStreamDrops
        expr: instance:deeptrack_ws_dropped_messages:rate5m > 0
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "deeptrack {{ $labels.instance }}: stream clients lose {{ $value | humanize }} messages/s"
          description: "Prediction-stream clients are lagging or being disconnected; see deeptrack_ws_clients_dropped_total by reason."
      - alert: DeeptrackIngestRejectionsRising
        expr: instance:deeptrack_track_updates_rejected:ratio_5m > 0.05
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "deeptrack {{ $labels.instance }} refuses {{ $value | humanizePercentage }} of its track updates"
          description: "More than 5 % of updates are refused; deeptrack_track_updates_total by result says why (a tracker misconfigured, clock skew, or an attacker)."
      - alert: DeeptrackNoUpdates
        expr: sum by (instance) (increase(deeptrack_track_updates_total{job="deeptrack", result="accepted"}[2m])) == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "deeptrack {{ $labels.instance }} has accepted no track update for 3 minutes"
          description: "The tracker feeding this unit is silent or every update is refused; there is nothing to predict."
      - alert: DeeptrackMqttDropping
        expr: sum by (instance) (rate(deeptrack_mqtt_dropped_total{job="deeptrack"}[5m])) > 0
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "deeptrack {{ $labels.instance }} drops {{ $value | humanize }} MQTT messages/s"
          description: "The corridor broker is down, slow or unreachable (deeptrack_mqtt_connected), or ticks are over mqtt.max_message_bytes; predictions go on, the TMC misses them."
      - alert: DeeptrackMemoryHigh
        expr: process_resident_memory_bytes{job="deeptrack"} > 1.5e9
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "deeptrack {{ $labels.instance }} holds {{ $value | humanize1024 }}B resident"
          description: "Over 1.5 GB resident for 5 minutes; 500 vehicles under every client attack of scripts/client-costs.sh peaked at 131 MiB (docs/hardening.md): look for what holds streams, connections or vehicles."
