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

pub struct Metrics {
    pub registry: Registry,
    pub tick_duration: Histogram,
    pub inference_duration: Histogram,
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
}

impl Metrics {
    pub fn new(model_version: &str) -> Metrics {
        let registry = Registry::new();
        let h = |name: &str, help: &str, buckets: Vec<f64>| {
            let m = Histogram::with_opts(HistogramOpts::new(name, help).buckets(buckets)).unwrap();
            registry.register(Box::new(m.clone())).unwrap();
            m
        };
        let tick_duration = h(
            "deeptrack_tick_duration_seconds",
            "Whole tick: resampling, grid, inference and publication",
            MS_BUCKETS.to_vec(),
        );
        let inference_duration = h(
            "deeptrack_inference_duration_seconds",
            "Model inference per tick",
            MS_BUCKETS.to_vec(),
        );
        let inference_batch_size = h(
            "deeptrack_inference_batch_size",
            "Vehicles predicted per tick",
            vec![1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0],
        );
        let update_to_prediction = h(
            "deeptrack_update_to_prediction_seconds",
            "From an update's arrival to the publication of the first prediction after it",
            MS_BUCKETS.to_vec(),
        );
        let c = |name: &str, help: &str| {
            let m = IntCounter::new(name, help).unwrap();
            registry.register(Box::new(m.clone())).unwrap();
            m
        };
        let cv = |name: &str, help: &str, label: &str| {
            let m = IntCounterVec::new(Opts::new(name, help), &[label]).unwrap();
            registry.register(Box::new(m.clone())).unwrap();
            m
        };
        let track_updates = cv(
            "deeptrack_track_updates_total",
            "Track updates by result (accepted or reason)",
            "result",
        );
        let evictions = cv(
            "deeptrack_evictions_total",
            "Tracks evicted, by reason",
            "reason",
        );
        let predictions = c(
            "deeptrack_predictions_total",
            "Vehicle predictions published",
        );
        let ws_dropped = c(
            "deeptrack_ws_dropped_messages_total",
            "Prediction-stream messages lost by clients (lagging, disconnected for lagging)",
        );
        let stream_budget_skips = c(
            "deeptrack_stream_budget_skips_total",
            "Stream messages not sent because the client's source was over server.stream_bytes_per_s_per_source",
        );
        let ticks_skipped = c(
            "deeptrack_ticks_skipped_total",
            "Ticks skipped because the scene clock jumped ahead",
        );
        let g = |name: &str, help: &str| {
            let m = IntGauge::new(name, help).unwrap();
            registry.register(Box::new(m.clone())).unwrap();
            m
        };
        let tracked_vehicles = g("deeptrack_tracked_vehicles", "Vehicles currently tracked");
        let ws_clients = g(
            "deeptrack_ws_clients",
            "Connected WebSocket clients (ingest and stream)",
        );
        let build_info = IntGaugeVec::new(
            Opts::new("deeptrack_build_info", "Build and model version"),
            &["version", "model"],
        )
        .unwrap();
        registry.register(Box::new(build_info.clone())).unwrap();
        build_info
            .with_label_values(&[env!("CARGO_PKG_VERSION"), model_version])
            .set(1);
        let connections = g(
            "deeptrack_connections",
            "Open HTTP connections (not counting upgraded WebSockets)",
        );
        let connections_closed = cv(
            "deeptrack_connections_closed_total",
            "Connections the daemon closed or refused, by reason",
            "reason",
        );
        let http_refusals = cv(
            "deeptrack_http_refusals_total",
            "Requests refused as a whole, by reason code",
            "code",
        );
        let ws_clients_dropped = cv(
            "deeptrack_ws_clients_dropped_total",
            "WebSocket clients the daemon disconnected, by reason",
            "reason",
        );
        let clock_reanchors = c(
            "deeptrack_clock_reanchors_total",
            "Times the scene clock moved to the timeline most vehicles agree on",
        );
        let track_restarts = c(
            "deeptrack_track_restarts_total",
            "Tracks restarted after an implausible jump confirmed by the next sample (id switch)",
        );
        let reloads = IntCounterVec::new(
            Opts::new(
                "deeptrack_reloads_total",
                "Reloads of tokens and TLS certificates, by what and result",
            ),
            &["what", "result"],
        )
        .unwrap();
        registry.register(Box::new(reloads.clone())).unwrap();
        let ws_message_bytes = h(
            "deeptrack_stream_message_bytes",
            "Size of each published prediction-stream message (unfiltered)",
            vec![1e3, 1e4, 1e5, 3e5, 1e6, 3e6, 1e7],
        );
        let plausibility_clamps = cv(
            "deeptrack_plausibility_clamps_total",
            "Predicted trajectories clamped to physical limits (or replaced when non-finite), by violation",
            "kind",
        );
        for k in crate::plausible::Violations::LABELS {
            plausibility_clamps.with_label_values(&[k]);
        }
        let served_predictions = cv(
            "deeptrack_served_predictions_total",
            "Predictions published, by the model that produced them (network, cv, decay)",
            "model",
        );
        for k in crate::kinematic::Kind::ALL {
            served_predictions.with_label_values(&[k.as_str()]);
        }
        let fallback_active = IntGaugeVec::new(
            Opts::new(
                "deeptrack_fallback_active",
                "1 while a scope is served by the kinematic fallback",
            ),
            &["scope"],
        )
        .unwrap();
        registry
            .register(Box::new(fallback_active.clone()))
            .unwrap();
        let fallback_switches = IntCounterVec::new(
            Opts::new(
                "deeptrack_fallback_switches_total",
                "Switches between the network and the kinematic fallback, by scope and target",
            ),
            &["scope", "to"],
        )
        .unwrap();
        registry
            .register(Box::new(fallback_switches.clone()))
            .unwrap();
        let coasted_predictions = c(
            "deeptrack_coasted_predictions_total",
            "Predictions of vehicles coasted through a tracker dropout",
        );
        let restitches = cv(
            "deeptrack_track_restitches_total",
            "Samples re-stitched onto the track they belong to, by kind (swap: ids exchanged; split: a new id continuing a track)",
            "kind",
        );
        for k in ["swap", "split"] {
            restitches.with_label_values(&[k]);
        }
        let late_samples = c(
            "deeptrack_late_samples_total",
            "Samples that arrived after the tick of their time was built (kept for later ticks)",
        );
        let sample_age = h(
            "deeptrack_sample_age_seconds",
            "Per predicted vehicle: scene clock minus the time of its latest sample when its tick was built",
            vec![0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0],
        );
        for r in [
            "evicted_idle",
            "evicted_slow",
            "refused_full",
            "accept_error",
            "tls_handshake",
            "response_timeout",
            "idle_timeout",
        ] {
            connections_closed.with_label_values(&[r]);
        }
        for r in [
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
        ] {
            http_refusals.with_label_values(&[r]);
        }
        for r in [
            "lagging",
            "send_timeout",
            "dead_peer",
            "shutdown",
            "control_flood",
            "too_big",
            "invalid_utf8",
            "protocol_error",
            "revoked",
        ] {
            ws_clients_dropped.with_label_values(&[r]);
        }
        for w in ["tokens", "tls"] {
            for r in ["ok", "error"] {
                reloads.with_label_values(&[w, r]);
            }
        }
        // pre-create the label values that exist from the start, so dashboards see zeros
        for r in [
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
        ] {
            track_updates.with_label_values(&[r]);
        }
        for r in ["stale", "cap", "reanchor"] {
            evictions.with_label_values(&[r]);
        }
        Metrics {
            registry,
            tick_duration,
            inference_duration,
            inference_batch_size,
            update_to_prediction,
            track_updates,
            predictions,
            ws_dropped,
            stream_budget_skips,
            evictions,
            ticks_skipped,
            tracked_vehicles,
            ws_clients,
            build_info,
            connections,
            connections_closed,
            http_refusals,
            ws_clients_dropped,
            clock_reanchors,
            track_restarts,
            reloads,
            ws_message_bytes,
            plausibility_clamps,
            served_predictions,
            fallback_active,
            fallback_switches,
            coasted_predictions,
            restitches,
            late_samples,
            sample_age,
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
