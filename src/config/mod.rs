//! Daemon configuration: TOML file, then `DEEPTRACK_*` environment variables, then CLI flags.
//!
//! Every key is documented in `config/default.toml`. Environment variables use the key path in upper
//! case with `_` between levels, e.g. `DEEPTRACK_SCENE_TICK_DELAY_S=0.5` or `DEEPTRACK_LISTEN=...`.

mod check;

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

/// How the scene clock follows the updates (`scene.clock`; the rule is `scene::clock`'s). It
/// lives here, not beside the clock, so that the configuration imports nothing of the daemon.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ClockMode {
    /// The lower median of the fresh vehicles' latest times (robust to a minority).
    Live,
    /// The latest time accepted (trusted replays at any speed).
    Replay,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub listen: String,
    pub model: PathBuf,
    pub log_format: String,
    pub scene: SceneConfig,
    pub lanes: LaneConfig,
    pub site: SiteConfig,
    pub limits: Limits,
    pub inference: InferenceConfig,
    pub server: ServerConfig,
    pub auth: AuthConfig,
    pub tls: TlsConfig,
    pub tracker: TrackerConfig,
    pub kinematic: KinematicConfig,
    pub plausibility: PlausibilityConfig,
    pub quality: QualityConfig,
    pub fallback: FallbackConfig,
    pub mixture: MixtureConfig,
    pub mqtt: MqttConfig,
    pub alerts: AlertsConfig,
}

/// Tracker faults: dropouts coasted, id switches and split tracks re-stitched (`scene`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TrackerConfig {
    pub coast_s: f64,
    pub coast_sigma_mps: f64,
    pub restitch: bool,
    pub restitch_max_gap_s: f64,
    pub gate_lon_m: f64,
    pub gate_lat_m: f64,
    pub gate_growth_mps: f64,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        TrackerConfig {
            coast_s: 1.0,
            coast_sigma_mps: 1.5,
            restitch: true,
            restitch_max_gap_s: 1.5,
            gate_lon_m: 2.0,
            gate_lat_m: 1.0,
            gate_growth_mps: 2.0,
        }
    }
}

/// The kinematic baselines and fallback (`kinematic`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct KinematicConfig {
    pub fit_s: f64,
    pub decay_tau_s: f64,
    pub lateral_tau_s: f64,
    pub max_accel_mps2: f64,
    pub max_decel_mps2: f64,
    pub sigma_floor_m: f64,
    pub sigma_lon_m: Vec<f64>,
    pub sigma_lat_m: Vec<f64>,
}

impl Default for KinematicConfig {
    fn default() -> Self {
        KinematicConfig {
            fit_s: 1.0,
            decay_tau_s: 1.0,
            lateral_tau_s: 2.0,
            max_accel_mps2: 4.0,
            max_decel_mps2: 8.0,
            sigma_floor_m: 0.1,
            sigma_lon_m: vec![0.56, 1.51, 2.93, 4.74, 6.93],
            sigma_lat_m: vec![0.28, 0.58, 0.88, 1.18, 1.43],
        }
    }
}

/// Limits every served trajectory is clamped to (`plausible`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PlausibilityConfig {
    pub max_speed_mps: f64,
    pub max_lateral_speed_mps: f64,
    pub max_accel_mps2: f64,
    pub max_decel_mps2: f64,
    pub min_sigma_m: f64,
    pub max_abs_rho: f64,
    pub reverse_threshold_m: f64,
}

impl Default for PlausibilityConfig {
    fn default() -> Self {
        PlausibilityConfig {
            max_speed_mps: 70.0,
            max_lateral_speed_mps: 4.0,
            max_accel_mps2: 5.0,
            max_decel_mps2: 10.0,
            min_sigma_m: 0.01,
            max_abs_rho: 0.99,
            reverse_threshold_m: 2.0,
        }
    }
}

/// Live self-scoring (`quality`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct QualityConfig {
    pub window_s: f64,
    pub bucket_s: f64,
    pub miss_radius_m: f64,
    pub speed_bands_mps: Vec<f64>,
}

impl Default for QualityConfig {
    fn default() -> Self {
        QualityConfig {
            window_s: 300.0,
            bucket_s: 5.0,
            miss_radius_m: 2.0,
            speed_bands_mps: vec![5.0, 15.0, 25.0],
        }
    }
}

/// Which kinematic model the fallback serves.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum FallbackModel {
    Cv,
    Decay,
    /// The one with the lower windowed error.
    Best,
}

/// Where the fallback decides: the whole scene, or each lane band on its own.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum FallbackScope {
    Scene,
    LaneBand,
}

/// The kinematic fallback with hysteresis (`quality::fallback`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct FallbackConfig {
    pub enabled: bool,
    pub model: FallbackModel,
    pub scope: FallbackScope,
    pub window_s: f64,
    pub min_samples: usize,
    pub horizons_s: Vec<usize>,
    pub enter_margin: f64,
    pub exit_margin: f64,
    pub min_hold_s: f64,
}

impl Default for FallbackConfig {
    fn default() -> Self {
        FallbackConfig {
            enabled: true,
            model: FallbackModel::Cv,
            scope: FallbackScope::Scene,
            window_s: 120.0,
            min_samples: 1000,
            horizons_s: vec![1, 2, 3, 4, 5],
            enter_margin: 0.10,
            exit_margin: 0.0,
            min_hold_s: 10.0,
        }
    }
}

/// The served mixture of the experts and its live calibration (`quality::mixture`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct MixtureConfig {
    /// Serve the mixture (else the network, or the fallback's kinematic model).
    pub enabled: bool,
    /// Learning rate of the exponentiated-gradient step, per tick.
    pub eta: f64,
    /// Fixed share: each tick this share of the weight is spread evenly (no weight dies).
    pub share: f64,
    /// A regime serves `n / (n + prior_points)` of its own weights, `n` its recent scored points,
    /// and the rest of the weights pooled over all regimes (0: its own alone).
    pub prior_points: f64,
    /// The largest normalized gradient one scored point contributes (the poisoning bound).
    pub max_gradient: f64,
    /// Scale the served covariance per horizon so that 95 % of the live points fall inside.
    pub calibrate: bool,
    /// Largest change of log(scale) per tick (that of 10 points outside the ellipse).
    pub calibration_rate: f64,
    pub min_scale: f64,
    pub max_scale: f64,
    /// Where the learned state is kept across restarts (empty: not kept).
    pub state_file: String,
    pub save_interval_s: f64,
}

impl Default for MixtureConfig {
    fn default() -> Self {
        MixtureConfig {
            enabled: true,
            eta: 0.05,
            share: 0.0005,
            prior_points: 200.0,
            max_gradient: 4.0,
            calibrate: true,
            calibration_rate: 0.05,
            min_scale: 0.25,
            max_scale: 4.0,
            state_file: String::new(),
            save_interval_s: 30.0,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SceneConfig {
    pub tick_period_s: f64,
    pub history_s: f64,
    pub tick_delay_s: f64,
    pub stale_timeout_s: f64,
    pub max_vehicles: usize,
    pub max_samples_per_vehicle: usize,
    pub quiet_fallback_s: f64,
    pub clock: ClockMode,
    pub max_lead_s: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LaneConfig {
    pub edges_m: Vec<f64>,
}

/// The site map and its frames (the site layer, `src/site`); no map: road-frame updates only.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SiteConfig {
    /// A GeoJSON FeatureCollection, one LineString (a carriageway's left edge) a feature.
    pub map_file: String,
    /// The map's coordinates: `wgs84` (lon/lat) or `local` (metres in the site frame).
    pub map_frame: String,
    /// The site frame's origin on the earth; both absent: not georeferenced (no lat/lon).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub origin_lat_deg: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub origin_lon_deg: Option<f64>,
    /// Angle from east to the site frame's `e` axis, counter-clockwise.
    pub rotation_deg: f64,
    /// How far outside a carriageway's lanes a position still matches it.
    pub max_offset_m: f64,
    /// A heading further than this from the carriageway's direction is implausible.
    pub max_heading_deviation_deg: f64,
    /// An OpenDRIVE map's carriageways (a GeoJSON map names its own in its features).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub carriageways: Vec<RoadChain>,
}

/// One carriageway of an OpenDRIVE map: its roads in the direction of travel, each `-<road id>`
/// for the road's lanes that run along its reference line or `<road id>` for those against it
/// (SUMO's names for an imported road's two edges). The junction roads between two listed roads
/// are found from the lane links.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RoadChain {
    pub name: String,
    pub roads: Vec<String>,
}

impl Default for SiteConfig {
    fn default() -> Self {
        SiteConfig {
            map_file: String::new(),
            map_frame: "local".into(),
            origin_lat_deg: None,
            origin_lon_deg: None,
            rotation_deg: 0.0,
            max_offset_m: 2.0,
            max_heading_deviation_deg: 60.0,
            carriageways: Vec::new(),
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Limits {
    pub x_min_m: f64,
    pub x_max_m: f64,
    pub y_min_m: f64,
    pub y_max_m: f64,
    pub max_id_len: usize,
    pub max_batch: usize,
    pub max_body_bytes: usize,
    pub ws_client_queue: usize,
    pub t_min_s: f64,
    pub t_max_s: f64,
    pub max_speed_mps: f64,
    pub jump_tolerance_m: f64,
    pub max_json_depth: usize,
    pub max_vehicles_per_source: usize,
    pub updates_per_s_per_source: f64,
    pub update_burst_per_source: f64,
}

/// Connections: caps and timeouts (the accept loop in `http::conn`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ServerConfig {
    pub max_connections: usize,
    pub header_read_timeout_s: f64,
    pub body_read_timeout_s: f64,
    pub tls_handshake_timeout_s: f64,
    pub max_ws_clients: usize,
    pub ws_ping_interval_s: f64,
    pub ws_pong_timeout_s: f64,
    pub ws_send_timeout_s: f64,
    pub stream_max_lag_ticks: usize,
    pub shutdown_drain_s: f64,
    pub worker_stall_s: f64,
    pub unhealthy_after_s: f64,
    /// A response must be fully written this long after its request started (slow readers).
    pub response_timeout_s: f64,
    /// Concurrent streams one HTTP/2 connection may open.
    pub h2_max_streams: u32,
    /// WebSocket sockets one source (token name, or peer address without tokens) may hold.
    pub ws_per_source: usize,
    /// WebSocket slots only `ingest` upgrades may take (at most half of `max_ws_clients`).
    pub ws_reserved_ingest: usize,
    /// Pings and pongs a WebSocket client may send per second (bursts of twice that).
    pub ws_max_control_per_s: f64,
    /// Bytes tungstenite may buffer for one socket beyond what the kernel took.
    pub ws_max_write_buffer_bytes: usize,
    /// Distinct stream formats (`horizons` x `decimals`) served at once; the full one is free.
    pub max_stream_formats: usize,
    /// Stream bytes per second all stream clients together may be sent (bursts of 1 s).
    pub stream_bytes_per_s: f64,
    /// Stream bytes per second the clients of one source may be sent together (bursts of 2 s).
    pub stream_bytes_per_s_per_source: f64,
    /// Kernel send buffer of each connection, bytes (0: the kernel's autotuning, up to 4 MB each).
    pub socket_send_buffer_bytes: usize,
}

/// Bearer tokens and browser origins (`http::auth`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct AuthConfig {
    pub tokens_file: String,
    pub tokens: String,
    pub allowed_origins: Vec<String>,
    /// Host names the daemon is reached at besides IP literals and `localhost` (DNS rebinding).
    pub allowed_hosts: Vec<String>,
    pub reload_interval_s: f64,
    /// Refuse to start without a token instead of serving loopback only. The container image sets
    /// it: inside a container loopback is unreachable, so a tokenless daemon would answer no one.
    pub require_tokens: bool,
}

/// Publishing each tick to an MQTT broker (`mqtt`); `host` empty: off.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct MqttConfig {
    pub host: String,
    pub port: u16,
    pub client_id: String,
    /// Topics are `<topic_prefix>/<site>/<carriageway>/predictions` (`road` without a site map).
    pub topic_prefix: String,
    pub site: String,
    pub qos: u8,
    pub retain: bool,
    pub keep_alive_s: f64,
    /// Messages waiting for the broker; a tick that finds the queue full is dropped and counted.
    pub queue: usize,
    pub reconnect_min_s: f64,
    pub reconnect_max_s: f64,
    /// A larger message (a huge tick) is dropped and counted rather than sent.
    pub max_message_bytes: usize,
    pub username: String,
    pub password: String,
    /// Trackers that publish their updates to the broker (`[[mqtt.ingest]]`, `mqtt::ingest`).
    pub ingest: Vec<MqttIngest>,
    /// Ingest messages waiting to be applied; one that finds the queue full is dropped and counted.
    pub ingest_queue: usize,
    /// Largest message the daemon accepts from the broker (ingest); a larger packet ends the
    /// connection (rumqttc), which is then re-opened with backoff.
    pub max_ingest_bytes: usize,
}

/// One tracker publishing to the broker: every message on `topic` is read as a POST /v1/tracks body
/// (the same parsing, checks, rate budget and counters) from the source `source`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MqttIngest {
    /// An exact topic, no wildcards: the broker's ACL decides who may publish there.
    pub topic: String,
    /// The source its vehicles belong to (ids published as `<source>/<id>`).
    pub source: String,
    /// Its vehicles drive the scene clock (the `clock` role of a token).
    #[serde(default)]
    pub clock: bool,
    /// How a message is encoded.
    #[serde(default)]
    pub format: IngestFormat,
}

/// The bodies POST /v1/tracks takes, by media type.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Default)]
#[serde(rename_all = "lowercase")]
pub enum IngestFormat {
    /// An array of updates, one update, or SDSM objects (`application/json`).
    #[default]
    Json,
    /// One update a line (`application/x-ndjson`).
    Ndjson,
    /// An ETSI CPM in UPER (`application/octet-stream`).
    Cpm,
}

impl Default for MqttConfig {
    fn default() -> Self {
        MqttConfig {
            host: String::new(),
            port: 1883,
            client_id: "deeptrack".into(),
            topic_prefix: "deeptrack".into(),
            site: "default".into(),
            qos: 1,
            retain: false,
            keep_alive_s: 30.0,
            queue: 8,
            reconnect_min_s: 0.5,
            reconnect_max_s: 30.0,
            max_message_bytes: 16 << 20,
            username: String::new(),
            password: String::new(),
            ingest: Vec::new(),
            ingest_queue: 64,
            max_ingest_bytes: 1 << 20,
        }
    }
}

/// Certificate and key (PEM); both empty: plain HTTP.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct TlsConfig {
    pub cert_file: String,
    pub key_file: String,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct InferenceConfig {
    pub batch_buckets: Vec<usize>,
    pub occupied_slots_only: bool,
}

/// Alerts from the served predictions (`alerts`): conflicts, hard braking and braking waves, zone
/// intrusions, wrong-way motion, each raised and cleared with hysteresis.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct AlertsConfig {
    pub enabled: bool,
    /// The trajectories alerts read: the served ones, or constant velocity's (the baseline the
    /// served alerts are scored against, `scripts/alerts-check.sh`).
    pub predictor: AlertPredictor,
    /// An alert is raised at this probability of its event within its horizon ...
    pub raise_probability: f64,
    /// ... and cleared after `clear_ticks` ticks in a row below this one.
    pub clear_probability: f64,
    pub clear_ticks: u32,
    /// At most this many alerts are active; beyond, new ones are dropped and counted.
    pub max_active: usize,
    /// Conflicts: a time to collision of at most `conflict_ttc_s` within `conflict_horizon_s`.
    pub conflict_ttc_s: f64,
    pub conflict_horizon_s: f64,
    /// Pairs evaluated: same or adjacent lane, at most this far apart along the road at t0.
    pub conflict_range_m: f64,
    /// At most this many pairs a tick (the nearest first in the road's order); beyond, counted.
    pub max_pairs: usize,
    /// Footprint of a vehicle whose tracker gives no length, and every vehicle's width.
    pub default_length_m: f64,
    pub width_m: f64,
    /// Hard braking: a predicted (or measured) deceleration of at least this much over one second,
    /// within `braking_horizon_s`, at a speed of at least `braking_min_speed_mps`.
    pub hard_braking_mps2: f64,
    pub braking_horizon_s: f64,
    pub braking_min_speed_mps: f64,
    /// A braking wave: at least this many consecutive vehicles of one lane braking at
    /// `wave_braking_mps2` or more.
    pub wave_min_vehicles: usize,
    pub wave_braking_mps2: f64,
    /// Wrong way: moving against the direction of travel faster than this.
    pub wrong_way_mps: f64,
    /// Zones: the probability that a vehicle's front enters one within this horizon.
    pub zone_horizon_s: f64,
    pub zones: Vec<ZoneConfig>,
}

/// Which trajectories the alerts read.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum AlertPredictor {
    Served,
    Cv,
}

/// A zone vehicles must not enter (a closed lane, a work zone, a shoulder with responders): a
/// polygon in the road frame (x lateral, y along the road, metres) of one carriageway.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ZoneConfig {
    pub name: String,
    /// `closed_lane`, `work_zone`, `shoulder` or any word the operator chooses (published as is).
    #[serde(default = "zone_kind")]
    pub kind: String,
    /// The carriageway's name on the site map; empty: the road frame without a map.
    #[serde(default)]
    pub carriageway: String,
    /// Corners `[x, y]`, at least 3, in order.
    pub polygon: Vec<[f64; 2]>,
}

fn zone_kind() -> String {
    "work_zone".into()
}

impl Default for AlertsConfig {
    fn default() -> Self {
        AlertsConfig {
            enabled: true,
            predictor: AlertPredictor::Served,
            raise_probability: 0.6,
            clear_probability: 0.3,
            clear_ticks: 5,
            max_active: 2000,
            conflict_ttc_s: 1.5,
            conflict_horizon_s: 4.0,
            conflict_range_m: 120.0,
            max_pairs: 20_000,
            default_length_m: 4.5,
            width_m: 1.8,
            hard_braking_mps2: 4.0,
            braking_horizon_s: 3.0,
            braking_min_speed_mps: 5.0,
            wave_min_vehicles: 3,
            wave_braking_mps2: 2.0,
            wrong_way_mps: 3.0,
            zone_horizon_s: 5.0,
            zones: Vec::new(),
        }
    }
}

impl Default for Config {
    fn default() -> Self {
        Config {
            listen: "0.0.0.0:8080".into(),
            model: PathBuf::from("models/deeptrack.onnx"),
            log_format: "text".into(),
            scene: SceneConfig::default(),
            lanes: LaneConfig::default(),
            site: SiteConfig::default(),
            limits: Limits::default(),
            inference: InferenceConfig::default(),
            server: ServerConfig::default(),
            auth: AuthConfig {
                reload_interval_s: 2.0,
                ..Default::default()
            },
            tls: TlsConfig::default(),
            tracker: TrackerConfig::default(),
            kinematic: KinematicConfig::default(),
            plausibility: PlausibilityConfig::default(),
            quality: QualityConfig::default(),
            fallback: FallbackConfig::default(),
            mixture: MixtureConfig::default(),
            mqtt: MqttConfig::default(),
            alerts: AlertsConfig::default(),
        }
    }
}

impl Default for SceneConfig {
    fn default() -> Self {
        SceneConfig {
            tick_period_s: 0.2,
            history_s: 3.0,
            tick_delay_s: 0.1,
            stale_timeout_s: 2.0,
            max_vehicles: 1000,
            max_samples_per_vehicle: 128,
            quiet_fallback_s: 1.0,
            clock: ClockMode::Live,
            max_lead_s: 5.0,
        }
    }
}

/// NGSIM's lane width (US-101 and I-80: 12 ft).
pub const NGSIM_LANE_W_M: f64 = 3.66;
/// NGSIM's Lane_ID range: US-101 has lanes 1-5, an auxiliary lane 6, an on-ramp 7 and an off-ramp 8.
pub const NGSIM_LANES: usize = 8;

/// The lane edges of NGSIM's road frame: [`NGSIM_LANES`] lanes of [`NGSIM_LANE_W_M`] from the left
/// edge. The default `lanes.edges_m`, and the lanes of a recording without Lane_ID
/// ([`crate::recording`] through [`crate::ingest::lane_from_x`]; `ngsim.py`'s `lane_from_x` is the same rule, pinned by
/// `tests/fixtures/lanes.json`).
pub fn ngsim_lane_edges() -> Vec<f64> {
    (0..=NGSIM_LANES)
        .map(|k| k as f64 * NGSIM_LANE_W_M)
        .collect()
}

impl Default for LaneConfig {
    fn default() -> Self {
        LaneConfig {
            edges_m: ngsim_lane_edges(),
        }
    }
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            x_min_m: -10.0,
            x_max_m: 60.0,
            y_min_m: -1000.0,
            y_max_m: 10000.0,
            max_id_len: 64,
            max_batch: 5000,
            max_body_bytes: 2 * 1024 * 1024,
            ws_client_queue: 16,
            t_min_s: 0.0,
            t_max_s: 4.0e9,
            max_speed_mps: 90.0,
            jump_tolerance_m: 3.0,
            max_json_depth: 8,
            max_vehicles_per_source: 1000,
            updates_per_s_per_source: 20000.0,
            update_burst_per_source: 20000.0,
        }
    }
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            max_connections: 4096,
            header_read_timeout_s: 10.0,
            body_read_timeout_s: 10.0,
            tls_handshake_timeout_s: 10.0,
            max_ws_clients: 256,
            ws_ping_interval_s: 10.0,
            ws_pong_timeout_s: 30.0,
            ws_send_timeout_s: 5.0,
            stream_max_lag_ticks: 16,
            shutdown_drain_s: 5.0,
            worker_stall_s: 10.0,
            unhealthy_after_s: 30.0,
            response_timeout_s: 20.0,
            h2_max_streams: 32,
            ws_per_source: 32,
            ws_reserved_ingest: 16,
            ws_max_control_per_s: 10.0,
            ws_max_write_buffer_bytes: 256 * 1024,
            max_stream_formats: 8,
            stream_bytes_per_s: 48.0 * 1024.0 * 1024.0,
            stream_bytes_per_s_per_source: 24.0 * 1024.0 * 1024.0,
            socket_send_buffer_bytes: 256 * 1024,
        }
    }
}

impl Default for InferenceConfig {
    fn default() -> Self {
        InferenceConfig {
            batch_buckets: vec![1, 8, 32, 64],
            occupied_slots_only: true,
        }
    }
}

impl Config {
    /// Reads a TOML file (missing keys take their defaults).
    pub fn from_file(path: &Path) -> Result<Config> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("parsing config {}", path.display()))
    }

    /// Applies `DEEPTRACK_*` overrides from an environment (a list of (key, value) pairs).
    pub fn apply_env<I: IntoIterator<Item = (String, String)>>(&mut self, vars: I) -> Result<()> {
        // Round-trip through a TOML value so that every key is overridable without a list here.
        let mut value = toml::Value::try_from(&*self)?;
        for (k, v) in vars {
            let Some(rest) = k.strip_prefix("DEEPTRACK_") else {
                continue;
            };
            let path = rest.to_ascii_lowercase();
            if matches!(path.as_str(), "config") {
                continue; // the config file path itself, handled by the CLI
            }
            set_path(&mut value, &path, &v).with_context(|| format!("environment variable {k}"))?;
        }
        *self = value.try_into().context("environment overrides")?;
        Ok(())
    }
}

/// Sets `a_b_c` (underscore-separated, matched greedily against existing keys) to a parsed value.
fn set_path(root: &mut toml::Value, path: &str, raw: &str) -> Result<()> {
    let table = root.as_table_mut().context("config is not a table")?;
    // a nested key: the first segment names a table if one exists by that name
    if let Some((head, tail)) = path.split_once('_') {
        if let Some(sub) = table.get_mut(head) {
            if sub.is_table() {
                return set_path(sub, tail, raw);
            }
        }
    }
    let Some(old) = table.get(path) else {
        bail!("unknown config key {path:?}")
    };
    let new = match old {
        toml::Value::String(_) => toml::Value::String(raw.to_string()),
        toml::Value::Integer(_) => toml::Value::Integer(raw.trim().parse().context("integer")?),
        toml::Value::Float(_) => toml::Value::Float(raw.trim().parse().context("number")?),
        toml::Value::Boolean(_) => toml::Value::Boolean(raw.trim().parse().context("bool")?),
        toml::Value::Array(_) => {
            toml::from_str::<toml::Table>(&format!("v = {raw}")).context("array")?["v"].clone()
        }
        _ => bail!("key {path:?} cannot be set from the environment"),
    };
    table.insert(path.to_string(), new);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_default_file_equals_builtin_defaults() {
        let f = Config::from_file(Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/config/default.toml"
        )))
        .unwrap();
        assert_eq!(f, Config::default());
        f.validate().unwrap();
    }

    #[test]
    fn env_overrides_nested_and_top_level_keys() {
        let mut c = Config::default();
        c.apply_env(vec![
            ("DEEPTRACK_LISTEN".into(), "127.0.0.1:9".into()),
            ("DEEPTRACK_SCENE_TICK_DELAY_S".into(), "0.5".into()),
            ("DEEPTRACK_SCENE_MAX_VEHICLES".into(), "7".into()),
            ("DEEPTRACK_INFERENCE_BATCH_BUCKETS".into(), "[1, 16]".into()),
            ("OTHER".into(), "x".into()),
        ])
        .unwrap();
        assert_eq!(c.listen, "127.0.0.1:9");
        assert_eq!(c.scene.tick_delay_s, 0.5);
        assert_eq!(c.scene.max_vehicles, 7);
        assert_eq!(c.inference.batch_buckets, vec![1, 16]);
    }

    #[test]
    fn env_rejects_unknown_keys_and_bad_values() {
        let mut c = Config::default();
        assert!(c
            .apply_env(vec![("DEEPTRACK_NOPE".into(), "1".into())])
            .is_err());
        assert!(c
            .apply_env(vec![("DEEPTRACK_SCENE_MAX_VEHICLES".into(), "many".into())])
            .is_err());
    }

    #[test]
    fn validate_catches_bad_geometry() {
        let mut c = Config::default();
        c.lanes.edges_m = vec![0.0, 3.0, 2.0];
        assert!(c.validate().is_err());
        let mut c = Config::default();
        c.scene.tick_period_s = 0.0;
        assert!(c.validate().is_err());
    }

    #[test]
    fn validate_refuses_non_finite_and_out_of_range_values() {
        type Mutate = Box<dyn Fn(&mut Config)>;
        let cases: Vec<Mutate> = vec![
            Box::new(|c| c.scene.quiet_fallback_s = f64::NAN),
            Box::new(|c| c.scene.stale_timeout_s = f64::INFINITY),
            Box::new(|c| c.scene.max_lead_s = -1.0),
            Box::new(|c| c.limits.t_max_s = 1e300),
            Box::new(|c| c.limits.x_min_m = f64::NEG_INFINITY),
            Box::new(|c| c.limits.max_speed_mps = 0.0),
            Box::new(|c| c.lanes.edges_m = vec![0.0, f64::NAN]),
            Box::new(|c| c.server.header_read_timeout_s = 0.0),
            Box::new(|c| c.server.ws_pong_timeout_s = 1.0),
            Box::new(|c| c.tls.cert_file = "cert.pem".into()),
            Box::new(|c| c.tracker.coast_s = 5.0), // beyond the stale timeout
            Box::new(|c| c.tracker.gate_lon_m = f64::NAN),
            Box::new(|c| c.kinematic.sigma_lon_m = vec![]),
            Box::new(|c| c.kinematic.sigma_lat_m = vec![0.3, f64::INFINITY]),
            Box::new(|c| c.plausibility.max_abs_rho = 1.0),
            Box::new(|c| c.plausibility.min_sigma_m = 0.0),
            Box::new(|c| c.quality.speed_bands_mps = vec![15.0, 5.0]),
            Box::new(|c| c.quality.bucket_s = 1e-9),
            Box::new(|c| c.fallback.horizons_s = vec![0, 9]),
            Box::new(|c| c.fallback.window_s = 1e6), // longer than quality.window_s
            Box::new(|c| c.fallback.min_samples = 0),
            Box::new(|c| (c.mqtt.host, c.mqtt.qos) = ("b".into(), 3)),
            Box::new(|c| (c.mqtt.host, c.mqtt.queue) = ("b".into(), 0)),
            Box::new(|c| (c.mqtt.host, c.mqtt.site) = ("b".into(), "a/b".into())),
            Box::new(|c| (c.mqtt.host, c.mqtt.topic_prefix) = ("b".into(), "dt/#".into())),
            Box::new(|c| (c.mqtt.host, c.mqtt.keep_alive_s) = ("b".into(), f64::NAN)),
            Box::new(|c| (c.mqtt.host, c.mqtt.reconnect_max_s) = ("b".into(), 0.1)),
            Box::new(|c| (c.mqtt.host, c.mqtt.max_message_bytes) = ("b".into(), usize::MAX)),
            Box::new(|c| c.mqtt.ingest = vec![ingest("t", "radar")]), // no broker
            Box::new(|c| (c.mqtt.host, c.mqtt.ingest) = ("b".into(), vec![ingest("t/#", "radar")])),
            Box::new(|c| {
                (c.mqtt.host, c.mqtt.ingest) = ("b".into(), vec![ingest("$SYS/x", "radar")])
            }),
            Box::new(|c| (c.mqtt.host, c.mqtt.ingest) = ("b".into(), vec![ingest("t", "a/b")])),
            Box::new(|c| (c.mqtt.host, c.mqtt.ingest) = ("b".into(), vec![ingest("t", "")])),
            Box::new(|c| {
                (c.mqtt.host, c.mqtt.ingest) =
                    ("b".into(), vec![ingest("t", "a"), ingest("t", "b")])
            }),
            Box::new(|c| (c.mqtt.host, c.mqtt.ingest_queue) = ("b".into(), 0)),
            Box::new(|c| (c.mqtt.host, c.mqtt.max_ingest_bytes) = ("b".into(), 1 << 30)),
        ];
        for (k, f) in cases.iter().enumerate() {
            let mut c = Config::default();
            f(&mut c);
            assert!(c.validate().is_err(), "case {k} passed validation");
        }
        // the same through the environment: parsed, then refused
        let mut c = Config::default();
        c.apply_env(vec![(
            "DEEPTRACK_SCENE_QUIET_FALLBACK_S".into(),
            "nan".into(),
        )])
        .unwrap();
        assert!(c.validate().is_err());
    }

    fn ingest(topic: &str, source: &str) -> MqttIngest {
        MqttIngest {
            topic: topic.into(),
            source: source.into(),
            clock: false,
            format: IngestFormat::Json,
        }
    }

    #[test]
    fn mqtt_ingest_tables_parse_with_their_defaults() {
        let c: Config = toml::from_str(
            "[mqtt]\nhost = \"b\"\n[[mqtt.ingest]]\ntopic = \"s/radar/tracks\"\nsource = \"radar\"\n\
             [[mqtt.ingest]]\ntopic = \"s/cam\"\nsource = \"cam\"\nclock = true\nformat = \"cpm\"\n",
        )
        .unwrap();
        c.validate().unwrap();
        assert_eq!(c.mqtt.ingest[0], ingest("s/radar/tracks", "radar"));
        assert!(c.mqtt.ingest[1].clock && c.mqtt.ingest[1].format == IngestFormat::Cpm);
        assert!(toml::from_str::<Config>(
            "[[mqtt.ingest]]\ntopic = \"t\"\nsource = \"a\"\nformat = \"xml\"\n"
        )
        .is_err());
    }

    #[test]
    fn an_opendrive_map_takes_its_carriageways_from_the_config() {
        let site = |toml_text: &str| {
            let c: Config = toml::from_str(toml_text).unwrap();
            c.validate()
                .map(|_| c.site.carriageways)
                .map_err(|e| e.to_string())
        };
        let chains = site(
            "[site]\nmap_file = \"m.xodr\"\n[[site.carriageways]]\nname = \"east\"\nroads = [\"-1\", \"-2\"]\n",
        )
        .unwrap();
        assert_eq!(chains[0].roads, vec!["-1", "-2"]);
        for (text, why) in [
            ("[site]\nmap_file = \"m.xodr\"\n", "needs site.carriageways"),
            (
                "[site]\nmap_file = \"m.geojson\"\n[[site.carriageways]]\nname = \"e\"\nroads = [\"1\"]\n",
                "names its carriageways in its features",
            ),
            (
                "[site]\nmap_file = \"m.xodr\"\nmap_frame = \"wgs84\"\n[[site.carriageways]]\nname = \"e\"\nroads = [\"1\"]\n",
                "must be \"local\"",
            ),
            (
                "[site]\nmap_file = \"m.xodr\"\n[[site.carriageways]]\nname = \"e\"\nroads = []\n",
                "1..=256 roads",
            ),
        ] {
            let e = site(text).unwrap_err();
            assert!(e.contains(why), "{text}: {e}");
        }
    }

    #[test]
    fn unknown_toml_keys_are_errors() {
        assert!(toml::from_str::<Config>("lisen = \"x\"").is_err());
    }
}
