//! Prometheus metrics. Names follow Prometheus conventions (base units, `_total` counters); there
//! are no per-vehicle labels, so the series count stays fixed however many vehicles pass.

use prometheus::{
    Encoder, Histogram, HistogramOpts, IntCounter, IntCounterVec, IntGauge, IntGaugeVec, Opts,
    Registry, TextEncoder,
};

/// Millisecond-scale buckets, in seconds.
/// Finer from 50 to 300 ms, around the 200 ms tick: a p99 read from 100 and 150 ms alone cannot
/// tell a tail 10 % longer from the same one.
const MS_BUCKETS: &[f64] = &[
    0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.035, 0.05, 0.06, 0.075, 0.09, 0.1, 0.11, 0.125,
    0.14, 0.15, 0.175, 0.2, 0.25, 0.3, 0.5, 1.0, 2.0,
];

/// The stages of a tick, in the order they run: what `deeptrack_tick_stage_duration_seconds`
/// splits a tick into (their sum is the tick, from snapshot to publication).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Resampling every track and building the model inputs (the scene's side).
    Snapshot,
    /// Waiting in the job channel for the inference worker.
    Queue,
    /// The network alone.
    Model,
    /// Each vehicle's kinematic state, the kinematic experts, plausibility clamps.
    Candidates,
    /// The served trajectories: the mixture's with the weights learned so far, or the fallback's
    /// choice (the learning is after the tick: `deeptrack_learning_duration_seconds`).
    Choose,
    Alerts,
    /// The published tick (not serialized: its first reader does that).
    Publication,
    /// The latest tick's index and its store (the tick ends there, before the broadcast to
    /// stream clients, whose first reader may run at once on this core to serialize it).
    Store,
}

impl Stage {
    pub const ALL: [Stage; 8] = [
        Stage::Snapshot,
        Stage::Queue,
        Stage::Model,
        Stage::Candidates,
        Stage::Choose,
        Stage::Alerts,
        Stage::Publication,
        Stage::Store,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Stage::Snapshot => "snapshot",
            Stage::Queue => "queue",
            Stage::Model => "model",
            Stage::Candidates => "candidates",
            Stage::Choose => "choose",
            Stage::Alerts => "alerts",
            Stage::Publication => "publication",
            Stage::Store => "store",
        }
    }
}

/// Sub-millisecond buckets too: most stages take 0.05-2 ms.
const STAGE_BUCKETS: &[f64] = &[
    0.00005, 0.0001, 0.0002, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0,
];

pub struct Metrics {
    pub registry: Registry,
    pub alerts: AlertMetrics,
    pub tick_duration: Histogram,
    /// Per [`Stage`], in [`Stage::ALL`]'s order.
    pub tick_stages: Vec<Histogram>,
    pub inference_duration: Histogram,
    /// After each published tick, off its latency: what the tick leaves to learn and count.
    pub learning_duration: Histogram,
    pub inference_batch_size: Histogram,
    pub update_to_prediction: Histogram,
    pub track_updates: IntCounterVec,
    pub predictions: IntCounter,
    pub ws_dropped: IntCounter,
    pub stream_budget_skips: IntCounter,
    pub evictions: IntCounterVec,
    pub ticks_skipped: IntCounter,
    pub tracked_vehicles: IntGauge,
    pub ws_clients: IntGauge,
    pub build_info: IntGaugeVec,
    pub connections: IntGauge,
    pub connections_closed: IntCounterVec,
    pub http_refusals: IntCounterVec,
    pub ws_clients_dropped: IntCounterVec,
    pub clock_reanchors: IntCounter,
    pub track_restarts: IntCounter,
    pub reloads: IntCounterVec,
    pub ws_message_bytes: Histogram,
    pub plausibility_clamps: IntCounterVec,
    pub served_predictions: IntCounterVec,
    pub fallback_active: IntGaugeVec,
    pub fallback_switches: IntCounterVec,
    pub coasted_predictions: IntCounter,
    pub restitches: IntCounterVec,
    pub late_samples: IntCounter,
    pub sample_age: Histogram,
    pub sender_clock_offset: prometheus::Gauge,
    pub ready: IntGauge,
    pub mqtt_published: IntCounter,
    pub mqtt_dropped: IntCounterVec,
    pub mqtt_connected: IntGauge,
    pub mqtt_connection_errors: IntCounter,
    pub mqtt_ingest: IntCounterVec,
}

/// A metric's name and help text.
struct Def(&'static str, &'static str);

const TICK_DURATION: Def = Def(
    "deeptrack_tick_duration_seconds",
    "Whole tick: resampling, grid, inference and publication",
);
const INFERENCE_DURATION: Def = Def(
    "deeptrack_inference_duration_seconds",
    "Model inference per tick (the network alone)",
);
const LEARNING_DURATION: Def = Def(
    "deeptrack_learning_duration_seconds",
    "After each published tick: live scoring, the mixture's and the fallback's learning, the tick's counters",
);
const TICK_STAGE_DURATION: Def = Def(
    "deeptrack_tick_stage_duration_seconds",
    "Each stage of a tick: snapshot, queue, model, candidates, choose, alerts, publication, store",
);
const INFERENCE_BATCH_SIZE: Def = Def(
    "deeptrack_inference_batch_size",
    "Vehicles predicted per tick",
);
const UPDATE_TO_PREDICTION: Def = Def(
    "deeptrack_update_to_prediction_seconds",
    "From an update's arrival to the publication of the first prediction after it",
);
const TRACK_UPDATES: Def = Def(
    "deeptrack_track_updates_total",
    "Track updates by result (accepted or reason)",
);
const EVICTIONS: Def = Def("deeptrack_evictions_total", "Tracks evicted, by reason");
const PREDICTIONS: Def = Def(
    "deeptrack_predictions_total",
    "Vehicle predictions published",
);
const WS_DROPPED: Def = Def(
    "deeptrack_ws_dropped_messages_total",
    "Prediction-stream messages lost by clients (lagging, disconnected for lagging)",
);
const STREAM_BUDGET_SKIPS: Def = Def(
    "deeptrack_stream_budget_skips_total",
    "Stream messages not sent because the client's source was over server.stream_bytes_per_s_per_source",
);
const TICKS_SKIPPED: Def = Def(
    "deeptrack_ticks_skipped_total",
    "Ticks skipped because the scene clock jumped ahead",
);
const READY: Def = Def(
    "deeptrack_ready",
    "1 while the daemon is ready (model loaded, inference worker running and not stuck), as /readyz",
);
const MQTT_PUBLISHED: Def = Def(
    "deeptrack_mqtt_published_total",
    "Prediction messages handed to the MQTT client for the broker (one a carriageway a tick)",
);
const MQTT_DROPPED: Def = Def(
    "deeptrack_mqtt_dropped_total",
    "Prediction messages not sent to the broker, by reason (queue_full: broker slow or down; lagging: the publisher fell behind the ticks; too_big: over mqtt.max_message_bytes)",
);
const MQTT_CONNECTED: Def = Def(
    "deeptrack_mqtt_connected",
    "1 while connected to the MQTT broker",
);
const MQTT_CONNECTION_ERRORS: Def = Def(
    "deeptrack_mqtt_connection_errors_total",
    "Failed or lost connections to the MQTT broker (each followed by a reconnect after the backoff)",
);
const MQTT_INGEST: Def = Def(
    "deeptrack_mqtt_ingest_messages_total",
    "Messages taken from the broker's ingest topics, by result (accepted: every update applied; rejected: some updates refused, counted with their reasons in deeptrack_track_updates_total{result}; refused: the body did not parse; rate_limited: over the source's budget; queue_full: the daemon fell behind the broker)",
);
const TRACKED_VEHICLES: Def = Def("deeptrack_tracked_vehicles", "Vehicles currently tracked");
const WS_CLIENTS: Def = Def(
    "deeptrack_ws_clients",
    "Connected WebSocket clients (ingest and stream)",
);
const BUILD_INFO: Def = Def("deeptrack_build_info", "Build and model version");
const CONNECTIONS: Def = Def(
    "deeptrack_connections",
    "Open HTTP connections (not counting upgraded WebSockets)",
);
const CONNECTIONS_CLOSED: Def = Def(
    "deeptrack_connections_closed_total",
    "Connections the daemon closed or refused, by reason",
);
const HTTP_REFUSALS: Def = Def(
    "deeptrack_http_refusals_total",
    "Requests refused as a whole, by reason code",
);
const WS_CLIENTS_DROPPED: Def = Def(
    "deeptrack_ws_clients_dropped_total",
    "WebSocket clients the daemon disconnected, by reason",
);
const CLOCK_REANCHORS: Def = Def(
    "deeptrack_clock_reanchors_total",
    "Times the scene clock moved to the timeline most vehicles agree on",
);
const TRACK_RESTARTS: Def = Def(
    "deeptrack_track_restarts_total",
    "Tracks restarted after an implausible jump confirmed by the next sample (id switch)",
);
const RELOADS: Def = Def(
    "deeptrack_reloads_total",
    "Reloads of tokens and TLS certificates, by what and result",
);
const STREAM_MESSAGE_BYTES: Def = Def(
    "deeptrack_stream_message_bytes",
    "Size of each published prediction-stream message (unfiltered)",
);
const PLAUSIBILITY_CLAMPS: Def = Def(
    "deeptrack_plausibility_clamps_total",
    "Predicted trajectories clamped to physical limits (or replaced when non-finite), by violation",
);
const SERVED_PREDICTIONS: Def = Def(
    "deeptrack_served_predictions_total",
    "Predictions published, by the model that produced them (network, cv, decay)",
);
const FALLBACK_ACTIVE: Def = Def(
    "deeptrack_fallback_active",
    "1 while a scope is served by the kinematic fallback",
);
const ALERTS_RAISED: Def = Def(
    "deeptrack_alerts_raised_total",
    "Alerts raised, by kind (conflict, hard_braking, braking_wave, zone_intrusion, wrong_way)",
);
const ALERTS_ACTIVE: Def = Def("deeptrack_alerts_active", "Alerts active now, by kind");
const ALERT_EVENTS: Def = Def(
    "deeptrack_alert_events_total",
    "Events observed (footprints overlapping, a zone entered, a hard deceleration measured), by kind and whether an alert was raised before",
);
const ALERT_LEAD_TIME: Def = Def(
    "deeptrack_alert_lead_time_seconds",
    "From an alert's raise to its event observed, by kind",
);
const ALERTS_DROPPED: Def = Def(
    "deeptrack_alerts_dropped_total",
    "Alerts not raised because alerts.max_active were held",
);
const ALERT_PAIRS_SKIPPED: Def = Def(
    "deeptrack_alert_pairs_skipped_total",
    "Vehicle pairs beyond alerts.max_pairs in a tick, not checked for conflicts",
);
const FALLBACK_SWITCHES: Def = Def(
    "deeptrack_fallback_switches_total",
    "Switches between the network and the kinematic fallback, by scope and target",
);
const COASTED_PREDICTIONS: Def = Def(
    "deeptrack_coasted_predictions_total",
    "Predictions of vehicles coasted through a tracker dropout",
);
const RESTITCHES: Def = Def(
    "deeptrack_track_restitches_total",
    "Samples re-stitched onto the track they belong to, by kind (swap: ids exchanged; split: a new id continuing a track)",
);
const LATE_SAMPLES: Def = Def(
    "deeptrack_late_samples_total",
    "Samples that arrived after the tick of their time was built (kept for later ticks)",
);
const SAMPLE_AGE: Def = Def(
    "deeptrack_sample_age_seconds",
    "Per predicted vehicle: scene clock minus the time of its latest sample when its tick was built",
);

const SENDER_CLOCK_OFFSET: Def = Def(
    "deeptrack_sender_clock_offset_seconds",
    "Receive time minus the time stamp of the latest standard message (SAE J3224 SDSM, ETSI CPM): the sender's clock offset plus the transport delay",
);

/// Label values that exist from the start, created at zero so that dashboards see them.
const CLOSE_REASONS: &[&str] = &[
    "evicted_idle",
    "evicted_slow",
    "refused_full",
    "accept_error",
    "tls_handshake",
    "response_timeout",
    "idle_timeout",
];
const REFUSAL_CODES: &[&str] = &[
    "unauthenticated",
    "forbidden",
    "origin_not_allowed",
    "malformed",
    "too_deep",
    "batch_too_large",
    "body_too_large",
    "body_timeout",
    "unsupported_media_type",
    "rate_limited",
    "too_many_ws_clients",
    "too_many_ws_per_source",
    "too_many_stream_formats",
    "unsupported_encoding",
    "not_found",
    "method_not_allowed",
    "host_not_allowed",
    "uri_too_long",
    "headers_too_large",
];
const WS_DROP_REASONS: &[&str] = &[
    "lagging",
    "send_timeout",
    "dead_peer",
    "shutdown",
    "control_flood",
    "too_big",
    "invalid_utf8",
    "protocol_error",
    "revoked",
];
const UPDATE_RESULTS: &[&str] = &[
    "accepted",
    "malformed",
    "unknown_field",
    "non_finite",
    "out_of_bounds",
    "bad_id",
    "not_newer",
    "time_ahead",
    "time_behind",
    "vehicle_cap",
    "source_cap",
    "no_clock",
    "implausible_motion",
    "too_deep",
];

/// Creates metrics in one registry (a name registered twice is a programming error: it panics at
/// start, never later).
struct Reg(Registry);

impl Reg {
    /// The registry, with the process collector (`process_resident_memory_bytes`,
    /// `process_cpu_seconds_total`, `process_open_fds`, ...) where the OS has one: what a client can
    /// make the daemon hold shows in its own memory and descriptors.
    fn with_process(self) -> Registry {
        #[cfg(target_os = "linux")]
        self.0
            .register(Box::new(
                prometheus::process_collector::ProcessCollector::for_self(),
            ))
            .expect("unique metric");
        self.0
    }
    fn add<M: prometheus::core::Collector + Clone + 'static>(&self, m: M) -> M {
        self.0.register(Box::new(m.clone())).expect("unique metric");
        m
    }
    fn hist(&self, d: Def, buckets: &[f64]) -> Histogram {
        let o = HistogramOpts::new(d.0, d.1).buckets(buckets.to_vec());
        self.add(Histogram::with_opts(o).expect("histogram"))
    }
    /// One histogram per [`Stage`], in [`Stage::ALL`]'s order.
    fn stages(&self) -> Vec<Histogram> {
        let d = TICK_STAGE_DURATION;
        let o = HistogramOpts::new(d.0, d.1).buckets(STAGE_BUCKETS.to_vec());
        let v = self.add(prometheus::HistogramVec::new(o, &["stage"]).expect("histograms"));
        Stage::ALL
            .iter()
            .map(|s| v.with_label_values(&[s.as_str()]))
            .collect()
    }
    fn counter(&self, d: Def) -> IntCounter {
        self.add(IntCounter::new(d.0, d.1).expect("counter"))
    }
    fn gauge(&self, d: Def) -> IntGauge {
        self.add(IntGauge::new(d.0, d.1).expect("gauge"))
    }
    fn counter_vec(&self, d: Def, labels: &[&str]) -> IntCounterVec {
        self.add(IntCounterVec::new(Opts::new(d.0, d.1), labels).expect("counters"))
    }
    /// A counter per value of `label`; the `preset` values are created at zero.
    fn counters(&self, d: Def, label: &str, preset: &[&str]) -> IntCounterVec {
        let m = self.counter_vec(d, &[label]);
        preset.iter().for_each(|v| drop(m.with_label_values(&[v])));
        m
    }
    /// The same with two labels.
    fn counters2(&self, d: Def, labels: [&str; 2], preset: &[[&str; 2]]) -> IntCounterVec {
        let m = self.counter_vec(d, &labels);
        preset.iter().for_each(|v| drop(m.with_label_values(v)));
        m
    }
    fn gauges(&self, d: Def, labels: &[&str]) -> IntGaugeVec {
        self.add(IntGaugeVec::new(Opts::new(d.0, d.1), labels).expect("gauges"))
    }
}

impl Metrics {
    /// Observes `seconds` of one tick's `stage`.
    pub fn stage(&self, stage: Stage, seconds: f64) {
        self.tick_stages[stage as usize].observe(seconds);
    }
}

/// The alerts' series ([`crate::alerts`]), every kind created at zero.
pub struct AlertMetrics {
    pub raised: IntCounterVec,
    pub active: IntGaugeVec,
    pub events: IntCounterVec,
    pub lead_time: prometheus::HistogramVec,
    pub dropped: IntCounter,
    pub pairs_skipped: IntCounter,
}

impl AlertMetrics {
    fn new(r: &Reg) -> AlertMetrics {
        let kinds = crate::alerts::Kind::ALL.map(|k| k.as_str());
        let events: Vec<[&str; 2]> = kinds
            .iter()
            .flat_map(|k| [[*k, "yes"], [*k, "no"]])
            .collect();
        let lead = HistogramOpts::new(ALERT_LEAD_TIME.0, ALERT_LEAD_TIME.1)
            .buckets(vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 7.5, 10.0]);
        let lead = r.add(prometheus::HistogramVec::new(lead, &["kind"]).expect("histograms"));
        let active = r.gauges(ALERTS_ACTIVE, &["kind"]);
        for k in kinds {
            drop(lead.with_label_values(&[k]));
            active.with_label_values(&[k]).set(0);
        }
        AlertMetrics {
            raised: r.counters(ALERTS_RAISED, "kind", &kinds),
            active,
            events: r.counters2(ALERT_EVENTS, ["kind", "alerted"], &events),
            lead_time: lead,
            dropped: r.counter(ALERTS_DROPPED),
            pairs_skipped: r.counter(ALERT_PAIRS_SKIPPED),
        }
    }
}

impl Metrics {
    pub fn new(model_version: &str) -> Metrics {
        let r = Reg(Registry::new());
        let build_info = r.gauges(BUILD_INFO, &["version", "model"]);
        build_info
            .with_label_values(&[env!("CARGO_PKG_VERSION"), model_version])
            .set(1);
        let models = ["network", "cv", "decay", "mixture"];
        let reloads = [
            ["tokens", "ok"],
            ["tokens", "error"],
            ["tls", "ok"],
            ["tls", "error"],
        ];
        let clamps = &crate::plausible::Violations::LABELS;
        let batch = [1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0];
        Metrics {
            alerts: AlertMetrics::new(&r),
            tick_duration: r.hist(TICK_DURATION, MS_BUCKETS),
            tick_stages: r.stages(),
            inference_duration: r.hist(INFERENCE_DURATION, MS_BUCKETS),
            learning_duration: r.hist(LEARNING_DURATION, STAGE_BUCKETS),
            inference_batch_size: r.hist(INFERENCE_BATCH_SIZE, &batch),
            update_to_prediction: r.hist(UPDATE_TO_PREDICTION, MS_BUCKETS),
            track_updates: r.counters(TRACK_UPDATES, "result", UPDATE_RESULTS),
            predictions: r.counter(PREDICTIONS),
            ws_dropped: r.counter(WS_DROPPED),
            stream_budget_skips: r.counter(STREAM_BUDGET_SKIPS),
            evictions: r.counters(EVICTIONS, "reason", &["stale", "cap", "reanchor"]),
            ticks_skipped: r.counter(TICKS_SKIPPED),
            tracked_vehicles: r.gauge(TRACKED_VEHICLES),
            ws_clients: r.gauge(WS_CLIENTS),
            build_info,
            connections: r.gauge(CONNECTIONS),
            connections_closed: r.counters(CONNECTIONS_CLOSED, "reason", CLOSE_REASONS),
            http_refusals: r.counters(HTTP_REFUSALS, "code", REFUSAL_CODES),
            ws_clients_dropped: r.counters(WS_CLIENTS_DROPPED, "reason", WS_DROP_REASONS),
            clock_reanchors: r.counter(CLOCK_REANCHORS),
            track_restarts: r.counter(TRACK_RESTARTS),
            reloads: r.counters2(RELOADS, ["what", "result"], &reloads),
            ws_message_bytes: r.hist(STREAM_MESSAGE_BYTES, &[1e3, 1e4, 1e5, 3e5, 1e6, 3e6, 1e7]),
            plausibility_clamps: r.counters(PLAUSIBILITY_CLAMPS, "kind", clamps),
            served_predictions: r.counters(SERVED_PREDICTIONS, "model", &models),
            fallback_active: r.gauges(FALLBACK_ACTIVE, &["scope"]),
            fallback_switches: r.counters2(FALLBACK_SWITCHES, ["scope", "to"], &[]),
            coasted_predictions: r.counter(COASTED_PREDICTIONS),
            restitches: r.counters(RESTITCHES, "kind", &["swap", "split"]),
            late_samples: r.counter(LATE_SAMPLES),
            sample_age: r.hist(
                SAMPLE_AGE,
                &[0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0],
            ),
            sender_clock_offset: r.add(
                prometheus::Gauge::new(SENDER_CLOCK_OFFSET.0, SENDER_CLOCK_OFFSET.1)
                    .expect("gauge"),
            ),
            ready: r.gauge(READY),
            mqtt_published: r.counter(MQTT_PUBLISHED),
            mqtt_dropped: r.counters(
                MQTT_DROPPED,
                "reason",
                &["queue_full", "lagging", "too_big"],
            ),
            mqtt_connected: r.gauge(MQTT_CONNECTED),
            mqtt_connection_errors: r.counter(MQTT_CONNECTION_ERRORS),
            mqtt_ingest: r.counters(
                MQTT_INGEST,
                "result",
                &[
                    "accepted",
                    "rejected",
                    "refused",
                    "rate_limited",
                    "queue_full",
                ],
            ),
            registry: r.with_process(),
        }
    }

    /// The Prometheus text exposition.
    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        TextEncoder::new()
            .encode(&self.registry.gather(), &mut buf)
            .expect("encoding metrics");
        String::from_utf8(buf).expect("metrics are UTF-8")
    }
}
