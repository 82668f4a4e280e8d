# promtool unit tests of rules.yml: `promtool test rules deploy/prometheus/rules_test.yml`.
# Each alert is shown firing on the series that should raise it and silent on healthy ones.
rule_files:
  - rules.yml
evaluation_interval: 15s
tests:
  # a healthy unit: scraped, ready, ticks of 30-50 ms, updates flowing, nothing refused or dropped
  - interval: 15s
    input_series:
      - series: 'up{job="deeptrack", instance="ru1"}'
        values: '1x40'
      - series: 'deeptrack_ready{job="deeptrack", instance="ru1"}'
        values: '1x40'
      - series: 'deeptrack_tick_duration_seconds_bucket{job="deeptrack", instance="ru1", le="0.05"}'
        values: '0+75x40'
      - series: 'deeptrack_tick_duration_seconds_bucket{job="deeptrack", instance="ru1", le="0.2"}'
        values: '0+75x40'
      - series: 'deeptrack_tick_duration_seconds_bucket{job="deeptrack", instance="ru1", le="+Inf"}'
        values: '0+75x40'
      - series: 'deeptrack_track_updates_total{job="deeptrack", instance="ru1", result="accepted"}'
        values: '0+1500x40'
      - series: 'deeptrack_track_updates_total{job="deeptrack", instance="ru1", result="malformed"}'
        values: '0+1x40'
      - series: 'deeptrack_ticks_skipped_total{job="deeptrack", instance="ru1"}'
        values: '0x40'
      - series: 'deeptrack_ws_dropped_messages_total{job="deeptrack", instance="ru1"}'
        values: '0x40'
      - series: 'deeptrack_mqtt_dropped_total{job="deeptrack", instance="ru1", reason="queue_full"}'
        values: '0x40'
      - series: 'process_resident_memory_bytes{job="deeptrack", instance="ru1"}'
        values: '100000000x40'
    promql_expr_test:
      - expr: instance:deeptrack_track_updates_rejected:ratio_5m
        eval_time: 10m
        exp_samples:
          - labels: 'instance:deeptrack_track_updates_rejected:ratio_5m{instance="ru1"}'
            value: 6.6622251832111925E-04
      - expr: instance:deeptrack_track_updates:rate1m{result="accepted"}
        eval_time: 10m
        exp_samples:
          - labels: 'instance:deeptrack_track_updates:rate1m{instance="ru1", result="accepted"}'
            value: 100
    alert_rule_test:
      - {eval_time: 10m, alertname: DeeptrackDown, exp_alerts: []}
      - {eval_time: 10m, alertname: DeeptrackNotReady, exp_alerts: []}
      - {eval_time: 10m, alertname: DeeptrackTickOverBudget, exp_alerts: []}
      - {eval_time: 10m, alertname: DeeptrackTicksSkipped, exp_alerts: []}
      - {eval_time: 10m, alertname: DeeptrackStreamDrops, exp_alerts: []}
      - {eval_time: 10m, alertname: DeeptrackIngestRejectionsRising, exp_alerts: []}
      - {eval_time: 10m, alertname: DeeptrackNoUpdates, exp_alerts: []}
      - {eval_time: 10m, alertname: DeeptrackMemoryHigh, exp_alerts: []}
      - {eval_time: 10m, alertname: DeeptrackMqttDropping, exp_alerts: []}

  # a unit in trouble: scrape lost at 5 min, worker stuck, ticks of 0.2-0.5 s, skipped ticks,
  # stream drops, a tenth of the updates refused, memory growing
  - interval: 15s
    input_series:
      - series: 'up{job="deeptrack", instance="ru2"}'
        values: '1x20 0x20'
      - series: 'deeptrack_ready{job="deeptrack", instance="ru2"}'
        values: '1x4 0x36'
      - series: 'deeptrack_tick_duration_seconds_bucket{job="deeptrack", instance="ru2", le="0.05"}'
        values: '0x40'
      - series: 'deeptrack_tick_duration_seconds_bucket{job="deeptrack", instance="ru2", le="0.2"}'
        values: '0x40'
      - series: 'deeptrack_tick_duration_seconds_bucket{job="deeptrack", instance="ru2", le="0.5"}'
        values: '0+40x40'
      - series: 'deeptrack_tick_duration_seconds_bucket{job="deeptrack", instance="ru2", le="+Inf"}'
        values: '0+40x40'
      - series: 'deeptrack_ticks_skipped_total{job="deeptrack", instance="ru2"}'
        values: '0+3x40'
      - series: 'deeptrack_ws_dropped_messages_total{job="deeptrack", instance="ru2"}'
        values: '0+20x40'
      - series: 'deeptrack_track_updates_total{job="deeptrack", instance="ru2", result="accepted"}'
        values: '0+900x40'
      - series: 'deeptrack_track_updates_total{job="deeptrack", instance="ru2", result="time_ahead"}'
        values: '0+100x40'
      - series: 'deeptrack_mqtt_dropped_total{job="deeptrack", instance="ru2", reason="queue_full"}'
        values: '0+5x40'
      - series: 'process_resident_memory_bytes{job="deeptrack", instance="ru2"}'
        values: '1000000000+50000000x40'
    alert_rule_test:
      - eval_time: 4m
        alertname: DeeptrackNotReady
        exp_alerts:
          - exp_labels: {severity: critical, job: deeptrack, instance: ru2}
            exp_annotations:
              summary: "deeptrack ru2 is not ready"
              description: "The inference worker is not running or is stuck on a tick (as /readyz). After server.unhealthy_after_s the daemon exits for its supervisor."
      - eval_time: 4m
        alertname: DeeptrackTickOverBudget
        exp_alerts:
          - exp_labels: {severity: warning, instance: ru2}
            exp_annotations:
              summary: "deeptrack ru2: p99 tick 497ms over the 0.2 s budget"
              description: "Ticks take longer than the sampling period, so predictions fall behind. Too many vehicles for this CPU, or a noisy neighbour on the box."
      - eval_time: 4m
        alertname: DeeptrackTicksSkipped
        exp_alerts:
          - exp_labels: {severity: warning, job: deeptrack, instance: ru2}
            exp_annotations:
              summary: "deeptrack ru2 skipped 48 ticks in 5 minutes"
              description: "The scene clock jumped ahead of the ticks (a tracker time jump or a worker that could not keep up)."
      - {eval_time: 4m, alertname: DeeptrackStreamDrops, exp_alerts: []}
      - eval_time: 6m
        alertname: DeeptrackStreamDrops
        exp_alerts:
          - exp_labels: {severity: warning, instance: ru2}
            exp_annotations:
              summary: "deeptrack ru2: stream clients lose 1.333 messages/s"
              description: "Prediction-stream clients are lagging or being disconnected; see deeptrack_ws_clients_dropped_total by reason."
      - eval_time: 6m
        alertname: DeeptrackIngestRejectionsRising
        exp_alerts:
          - exp_labels: {severity: warning, instance: ru2}
            exp_annotations:
              summary: "deeptrack ru2 refuses 10% of its track updates"
              description: "More than 5 % of updates are refused; deeptrack_track_updates_total by result says why (a tracker misconfigured, clock skew, or an attacker)."
      - {eval_time: 5m, alertname: DeeptrackDown, exp_alerts: []}
      - eval_time: 7m
        alertname: DeeptrackDown
        exp_alerts:
          - exp_labels: {severity: critical, job: deeptrack, instance: ru2}
            exp_annotations:
              summary: "deeptrack ru2 does not answer its scrape"
              description: "Prometheus has not scraped /metrics for 1 minute: the daemon is down, or the metrics token is wrong."
      - {eval_time: 10m, alertname: DeeptrackNoUpdates, exp_alerts: []}
      - {eval_time: 4m, alertname: DeeptrackMqttDropping, exp_alerts: []}
      - eval_time: 6m
        alertname: DeeptrackMqttDropping
        exp_alerts:
          - exp_labels: {severity: warning, instance: ru2}
            exp_annotations:
              summary: "deeptrack ru2 drops 333.3m MQTT messages/s"
              description: "The corridor broker is down, slow or unreachable (deeptrack_mqtt_connected), or ticks are over mqtt.max_message_bytes; predictions go on, the TMC misses them."
      - {eval_time: 4m, alertname: DeeptrackMemoryHigh, exp_alerts: []}
      - eval_time: 10m
        alertname: DeeptrackMemoryHigh
        exp_alerts:
          - exp_labels: {severity: warning, job: deeptrack, instance: ru2}
            exp_annotations:
              summary: "deeptrack ru2 holds 2.794GiB resident"
              description: "Over 1.5 GB resident for 5 minutes; 500 vehicles under every client attack of scripts/client-costs.sh peaked at 131 MiB (docs/hardening.md): look for what holds streams, connections or vehicles."

  # a tracker that falls silent after 3 minutes: the alert waits 2 minutes of no update plus 1
  - interval: 15s
    input_series:
      - series: 'deeptrack_track_updates_total{job="deeptrack", instance="ru3", result="accepted"}'
        values: '0+900x12 10800x28'
    alert_rule_test:
      - {eval_time: 5m, alertname: DeeptrackNoUpdates, exp_alerts: []}
      - eval_time: 7m
        alertname: DeeptrackNoUpdates
        exp_alerts:
          - exp_labels: {severity: critical, instance: ru3}
            exp_annotations:
              summary: "deeptrack ru3 has accepted no track update for 3 minutes"
              description: "The tracker feeding this unit is silent or every update is refused; there is nothing to predict."
