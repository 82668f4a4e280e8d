//! Daemon configuration: TOML file, then `DEEPTRACK_*` environment variables, then CLI flags.
//!
//! Every key is documented in `config/default.toml`. Environment variables use the key path in upper
//! case with `_` between levels, e.g. `DEEPTRACK_SCENE_TICK_DELAY_S=0.5` or `DEEPTRACK_LISTEN=...`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

/// How the scene clock follows the updates (`scene.clock`; the rule is `scene::clock`'s). It
/// lives here, not beside the clock, so that the configuration imports nothing of the daemon.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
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
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum FallbackModel {
    Cv,
    Decay,
    /// The one with the lower windowed error.
    Best,
}

/// Where the fallback decides: the whole scene, or each lane band on its own.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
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

impl Default for Config {
    fn default() -> Self {
        Config {
            listen: "0.0.0.0:8080".into(),
            model: PathBuf::from("models/deeptrack.onnx"),
            log_format: "text".into(),
            scene: SceneConfig::default(),
            lanes: LaneConfig::default(),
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

    /// Checks values that would make the daemon misbehave: every number finite and in its range.
    /// Each section checks its own values; what ties two sections together is checked here.
    pub fn validate(&self) -> Result<()> {
        self.scene.check()?;
        self.lanes.check()?;
        self.limits.check()?;
        self.inference.check()?;
        self.server.check()?;
        self.validate_client_costs()?;
        self.tracker.check()?;
        self.kinematic.check()?;
        self.plausibility.check()?;
        self.quality.check()?;
        self.fallback.check(&self.quality)?;
        range(
            "auth.reload_interval_s",
            self.auth.reload_interval_s,
            0.1,
            3600.0,
        )?;
        if self.tls.cert_file.is_empty() != self.tls.key_file.is_empty() {
            bail!("tls.cert_file and tls.key_file go together");
        }
        let v = &self.server;
        if v.stream_max_lag_ticks > self.limits.ws_client_queue {
            bail!("server.stream_max_lag_ticks must not exceed limits.ws_client_queue");
        }
        if !(self.tracker.coast_s < self.scene.stale_timeout_s) {
            bail!("tracker.coast_s must be below scene.stale_timeout_s (a coasted track must still be tracked)");
        }
        Ok(())
    }
}

impl SceneConfig {
    fn check(&self) -> Result<()> {
        let s = self;
        range("scene.tick_period_s", s.tick_period_s, 0.01, 10.0)?;
        range("scene.history_s", s.history_s, 0.01, 600.0)?;
        range("scene.tick_delay_s", s.tick_delay_s, 0.0, 5.0)?;
        range("scene.stale_timeout_s", s.stale_timeout_s, 0.05, 3600.0)?;
        range("scene.quiet_fallback_s", s.quiet_fallback_s, 0.1, 3600.0)?;
        range("scene.max_lead_s", s.max_lead_s, 0.0, 3600.0)?;
        count("scene.max_vehicles", s.max_vehicles, 1, 1_000_000)?;
        count(
            "scene.max_samples_per_vehicle",
            s.max_samples_per_vehicle,
            4,
            100_000,
        )?;
        Ok(())
    }
}

impl LaneConfig {
    fn check(&self) -> Result<()> {
        let e = &self.edges_m;
        if e.len() < 2 || e.len() > 65 || e.iter().any(|x| !x.is_finite()) {
            bail!("lanes.edges_m must hold 2..=65 finite values");
        }
        if e.windows(2).any(|w| !(w[1] > w[0])) {
            bail!("lanes.edges_m must be increasing");
        }
        Ok(())
    }
}

impl Limits {
    fn check(&self) -> Result<()> {
        let l = self;
        for (n, v) in [
            ("limits.x_min_m", l.x_min_m),
            ("limits.x_max_m", l.x_max_m),
            ("limits.y_min_m", l.y_min_m),
            ("limits.y_max_m", l.y_max_m),
        ] {
            range(n, v, -1e7, 1e7)?;
        }
        if !(l.x_max_m > l.x_min_m) || !(l.y_max_m > l.y_min_m) {
            bail!("limits: min must be below max");
        }
        // above 4e9 s an f64 no longer resolves the model's time tolerance (1e-6 s)
        range("limits.t_min_s", l.t_min_s, -4.0e9, 4.0e9)?;
        range("limits.t_max_s", l.t_max_s, -4.0e9, 4.0e9)?;
        if !(l.t_max_s > l.t_min_s) {
            bail!("limits.t_min_s must be below limits.t_max_s");
        }
        range("limits.max_speed_mps", l.max_speed_mps, 1.0, 1000.0)?;
        range("limits.jump_tolerance_m", l.jump_tolerance_m, 0.0, 1000.0)?;
        count("limits.max_id_len", l.max_id_len, 1, 1024)?;
        count("limits.max_batch", l.max_batch, 1, 1_000_000)?;
        count("limits.max_body_bytes", l.max_body_bytes, 1024, 1 << 30)?;
        count("limits.ws_client_queue", l.ws_client_queue, 1, 4096)?;
        count("limits.max_json_depth", l.max_json_depth, 2, 128)?;
        count(
            "limits.max_vehicles_per_source",
            l.max_vehicles_per_source,
            1,
            1_000_000,
        )?;
        range(
            "limits.updates_per_s_per_source",
            l.updates_per_s_per_source,
            1.0,
            1e9,
        )?;
        range(
            "limits.update_burst_per_source",
            l.update_burst_per_source,
            1.0,
            1e9,
        )?;
        Ok(())
    }
}

impl InferenceConfig {
    fn check(&self) -> Result<()> {
        let b = &self.batch_buckets;
        if b.is_empty() || b.iter().any(|&x| x == 0 || x > 4096) {
            bail!("inference.batch_buckets must be 1..=4096");
        }
        Ok(())
    }
}

impl ServerConfig {
    fn check(&self) -> Result<()> {
        let v = self;
        count("server.max_connections", v.max_connections, 16, 1_000_000)?;
        count("server.max_ws_clients", v.max_ws_clients, 1, 100_000)?;
        count(
            "server.stream_max_lag_ticks",
            v.stream_max_lag_ticks,
            1,
            4096,
        )?;
        for (n, x) in [
            ("server.header_read_timeout_s", v.header_read_timeout_s),
            ("server.body_read_timeout_s", v.body_read_timeout_s),
            ("server.tls_handshake_timeout_s", v.tls_handshake_timeout_s),
            ("server.ws_ping_interval_s", v.ws_ping_interval_s),
            ("server.ws_pong_timeout_s", v.ws_pong_timeout_s),
            ("server.ws_send_timeout_s", v.ws_send_timeout_s),
            ("server.shutdown_drain_s", v.shutdown_drain_s),
            ("server.worker_stall_s", v.worker_stall_s),
            ("server.unhealthy_after_s", v.unhealthy_after_s),
        ] {
            range(n, x, 0.05, 86_400.0)?;
        }
        if !(v.ws_pong_timeout_s > v.ws_ping_interval_s) {
            bail!("server.ws_pong_timeout_s must exceed server.ws_ping_interval_s");
        }
        Ok(())
    }
}

impl TrackerConfig {
    fn check(&self) -> Result<()> {
        let t = self;
        range("tracker.coast_s", t.coast_s, 0.0, 10.0)?;
        range("tracker.coast_sigma_mps", t.coast_sigma_mps, 0.0, 100.0)?;
        range(
            "tracker.restitch_max_gap_s",
            t.restitch_max_gap_s,
            0.0,
            60.0,
        )?;
        range("tracker.gate_lon_m", t.gate_lon_m, 0.01, 100.0)?;
        range("tracker.gate_lat_m", t.gate_lat_m, 0.01, 100.0)?;
        range("tracker.gate_growth_mps", t.gate_growth_mps, 0.0, 100.0)?;
        Ok(())
    }
}

impl KinematicConfig {
    fn check(&self) -> Result<()> {
        let k = self;
        range("kinematic.fit_s", k.fit_s, 0.2, 60.0)?;
        range("kinematic.decay_tau_s", k.decay_tau_s, 0.01, 1000.0)?;
        range("kinematic.lateral_tau_s", k.lateral_tau_s, 0.01, 1000.0)?;
        range("kinematic.max_accel_mps2", k.max_accel_mps2, 0.0, 100.0)?;
        range("kinematic.max_decel_mps2", k.max_decel_mps2, 0.0, 100.0)?;
        range("kinematic.sigma_floor_m", k.sigma_floor_m, 0.001, 100.0)?;
        for (n, tab) in [
            ("kinematic.sigma_lon_m", &k.sigma_lon_m),
            ("kinematic.sigma_lat_m", &k.sigma_lat_m),
        ] {
            if tab.is_empty()
                || tab.len() > 60
                || tab.iter().any(|x| !(*x >= 0.001 && *x <= 1000.0))
            {
                bail!("{n} must hold 1..=60 sigmas (m, at 1, 2, ... s) in [0.001, 1000]");
            }
        }
        Ok(())
    }
}

impl PlausibilityConfig {
    fn check(&self) -> Result<()> {
        let p = self;
        range("plausibility.max_speed_mps", p.max_speed_mps, 1.0, 1000.0)?;
        range(
            "plausibility.max_lateral_speed_mps",
            p.max_lateral_speed_mps,
            0.1,
            1000.0,
        )?;
        range("plausibility.max_accel_mps2", p.max_accel_mps2, 0.1, 1000.0)?;
        range("plausibility.max_decel_mps2", p.max_decel_mps2, 0.1, 1000.0)?;
        range("plausibility.min_sigma_m", p.min_sigma_m, 1e-4, 100.0)?;
        range("plausibility.max_abs_rho", p.max_abs_rho, 0.0, 0.999_999)?;
        range(
            "plausibility.reverse_threshold_m",
            p.reverse_threshold_m,
            0.0,
            1000.0,
        )?;
        Ok(())
    }
}

impl QualityConfig {
    fn check(&self) -> Result<()> {
        let q = self;
        range("quality.bucket_s", q.bucket_s, 0.2, 3600.0)?;
        range("quality.window_s", q.window_s, q.bucket_s, 86_400.0)?;
        range("quality.miss_radius_m", q.miss_radius_m, 0.01, 1000.0)?;
        let sb = &q.speed_bands_mps;
        if sb.len() > 8
            || sb.iter().any(|x| !(*x > 0.0 && *x < 1000.0))
            || sb.windows(2).any(|w| !(w[1] > w[0]))
        {
            bail!("quality.speed_bands_mps must hold up to 8 increasing speeds in (0, 1000)");
        }
        Ok(())
    }
}

impl FallbackConfig {
    fn check(&self, q: &QualityConfig) -> Result<()> {
        let f = self;
        range("fallback.window_s", f.window_s, q.bucket_s, q.window_s)?;
        count("fallback.min_samples", f.min_samples, 1, 100_000_000)?;
        if f.horizons_s.is_empty() || f.horizons_s.iter().any(|h| !(1..=5).contains(h)) {
            bail!("fallback.horizons_s must name horizons among 1..=5 s");
        }
        range("fallback.enter_margin", f.enter_margin, 0.0, 10.0)?;
        range("fallback.exit_margin", f.exit_margin, 0.0, 0.99)?;
        range("fallback.min_hold_s", f.min_hold_s, 0.0, 86_400.0)?;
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

fn range(name: &str, v: f64, lo: f64, hi: f64) -> Result<()> {
    if !(v >= lo && v <= hi) {
        bail!("{name} = {v} must be a finite number in [{lo}, {hi}]");
    }
    Ok(())
}

fn count(name: &str, v: usize, lo: usize, hi: usize) -> Result<()> {
    if !(lo..=hi).contains(&v) {
        bail!("{name} = {v} must be in {lo}..={hi}");
    }
    Ok(())
}

impl Config {
    /// The `[server]` keys that bound what one client may cost (second hardening ring).
    fn validate_client_costs(&self) -> Result<()> {
        let v = &self.server;
        range(
            "server.response_timeout_s",
            v.response_timeout_s,
            1.0,
            3600.0,
        )?;
        if !(v.response_timeout_s > v.body_read_timeout_s) {
            bail!("server.response_timeout_s must exceed server.body_read_timeout_s");
        }
        count("server.h2_max_streams", v.h2_max_streams as usize, 1, 1000)?;
        count("server.ws_per_source", v.ws_per_source, 1, 100_000)?;
        count(
            "server.ws_reserved_ingest",
            v.ws_reserved_ingest,
            0,
            100_000,
        )?;
        range(
            "server.ws_max_control_per_s",
            v.ws_max_control_per_s,
            0.1,
            10_000.0,
        )?;
        count(
            "server.ws_max_write_buffer_bytes",
            v.ws_max_write_buffer_bytes,
            128 * 1024, // two frames of http::ws::FRAME_BYTES
            1 << 30,
        )?;
        count("server.max_stream_formats", v.max_stream_formats, 0, 1024)?;
        range(
            "server.stream_bytes_per_s",
            v.stream_bytes_per_s,
            1024.0,
            1e12,
        )?;
        range(
            "server.stream_bytes_per_s_per_source",
            v.stream_bytes_per_s_per_source,
            1024.0,
            1e12,
        )?;
        if v.socket_send_buffer_bytes != 0 {
            count(
                "server.socket_send_buffer_bytes",
                v.socket_send_buffer_bytes,
                4096,
                1 << 30,
            )?;
        }
        for h in &self.auth.allowed_hosts {
            if h.is_empty() || h.contains(['/', ' ', ':']) {
                bail!("auth.allowed_hosts: {h:?} is not a host name (no scheme, port or path)");
            }
        }
        Ok(())
    }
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

    #[test]
    fn unknown_toml_keys_are_errors() {
        assert!(toml::from_str::<Config>("lisen = \"x\"").is_err());
    }
}
