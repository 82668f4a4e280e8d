//! The reply bodies of the prediction routes (`GET /v1/predictions`, the stream, `GET /v1/vehicles`),
//! shared by the daemon, `deeptrack replay`, the examples and the tests.

use serde::{Deserialize, Serialize};

use crate::kinematic::Kind;

/// One predicted point in the road frame: `x` across and `y` along its carriageway (NGSIM's frame
/// on a straight road), the Gaussian's `sigma_x`, `sigma_y`, `rho` in those axes.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct Point {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub sigma_x: f64,
    pub sigma_y: f64,
    pub rho: f64,
    /// The same point on the site map (only with a site map).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map: Option<MapPoint>,
}

/// A predicted point in the site's local frame, its Gaussian rotated into (e, n), and in WGS84
/// when the site is georeferenced.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct MapPoint {
    pub e: f64,
    pub n: f64,
    pub sigma_e: f64,
    pub sigma_n: f64,
    pub rho: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lat: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lon: Option<f64>,
}

/// A vehicle's prediction at one tick.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct Prediction {
    pub id: String,
    pub t0: f64,
    /// Position at t0 (interpolated), road frame.
    pub x0: f64,
    pub y0: f64,
    /// Its carriageway's name on the site map (absent without a map).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub carriageway: Option<String>,
    /// The position at t0 on the site map (absent without a map).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map0: Option<MapPoint>,
    pub points: Vec<Point>,
    /// Which model produced it: `mixture` (the served mixture of the experts), or one predictor
    /// (`network`, or the kinematic fallback: `cv`, `decay`).
    #[serde(default = "network")]
    pub model: String,
    /// For the mixture: the expert with the most weight along the road at 5 s in the vehicle's regime.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expert: Option<String>,
    /// Seconds the vehicle has been coasted through a tracker dropout (absent: observed at t0).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub coasted_s: f64,
}

fn network() -> String {
    Kind::Network.as_str().into()
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

/// A vehicle tracked at a tick but not predicted, and why.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct NotPredicted {
    pub id: String,
    pub reason: String,
}

/// Everything published for one tick.
#[derive(Debug, Clone, Serialize, Deserialize, Default, utoipa::ToSchema)]
pub struct TickResult {
    pub tick: i64,
    pub t0: f64,
    pub model: String,
    pub tracked: usize,
    pub predictions: Vec<Prediction>,
    pub not_predicted: Vec<NotPredicted>,
    /// The alerts active at this tick and those cleared by it (`alerts`).
    #[serde(default)]
    pub alerts: Vec<Alert>,
}

/// The kinds of alert (`docs/alerts.md`).
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    Serialize,
    Deserialize,
    utoipa::ToSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum AlertKind {
    Conflict,
    HardBraking,
    BrakingWave,
    ZoneIntrusion,
    WrongWay,
}

impl AlertKind {
    pub const ALL: [AlertKind; 5] = [
        AlertKind::Conflict,
        AlertKind::HardBraking,
        AlertKind::BrakingWave,
        AlertKind::ZoneIntrusion,
        AlertKind::WrongWay,
    ];

    /// Its name on the wire and in metric labels.
    pub fn as_str(self) -> &'static str {
        match self {
            AlertKind::Conflict => "conflict",
            AlertKind::HardBraking => "hard_braking",
            AlertKind::BrakingWave => "braking_wave",
            AlertKind::ZoneIntrusion => "zone_intrusion",
            AlertKind::WrongWay => "wrong_way",
        }
    }
}

/// Where an alert is in its life: `raised` (its first tick), `active`, `cleared` (its last).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum AlertState {
    Raised,
    Active,
    Cleared,
}

/// How soon an alert's event is (`alerts::severity`): `critical` within 1.5 s or happening,
/// `warning` within 3 s, `info` beyond.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Severity {
    Critical,
    Warning,
    Info,
}

impl AlertState {
    pub fn as_str(self) -> &'static str {
        match self {
            AlertState::Raised => "raised",
            AlertState::Active => "active",
            AlertState::Cleared => "cleared",
        }
    }
}

impl Severity {
    pub fn as_str(self) -> &'static str {
        match self {
            Severity::Critical => "critical",
            Severity::Warning => "warning",
            Severity::Info => "info",
        }
    }
}

/// The wire names, as `serde` writes them.
macro_rules! display_as_str {
    ($($t:ty),*) => {$(
        impl std::fmt::Display for $t {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.as_str())
            }
        }
    )*};
}
display_as_str!(AlertKind, AlertState, Severity);

/// One alert (`src/alerts/`): raised once, updated while it lasts, cleared once, under one id.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct Alert {
    /// Stable for the alert's life: `"<kind>-<n>"`.
    pub id: String,
    pub kind: AlertKind,
    pub state: AlertState,
    pub severity: Severity,
    /// Probability of the event within the alert's horizon, from the predicted Gaussians.
    pub probability: f64,
    /// Predicted seconds from this tick to the event (0: it is happening).
    pub time_to_event_s: f64,
    /// The vehicles concerned (ids with their source), downstream first for a wave.
    pub vehicles: Vec<String>,
    /// The zone's name, for `zone_intrusion`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub zone: Option<String>,
    /// Where: the predicted event point in the road frame (metres).
    pub x: f64,
    pub y: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub carriageway: Option<String>,
    /// The tick time it was raised at.
    pub raised_t: f64,
}

/// `GET /v1/alerts`: the alerts of the latest tick.
#[derive(Debug, Clone, Serialize, Deserialize, Default, PartialEq, utoipa::ToSchema)]
pub struct AlertsReply {
    pub tick: i64,
    pub t0: f64,
    pub alerts: Vec<Alert>,
}

/// The body of every whole-request refusal (401, 403, 404, 413, 415, 421, 429, 503, ...): a
/// machine-readable `code` (also the `code` label of `deeptrack_http_refusals_total`) and a reason.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct Refusal {
    pub code: String,
    pub reason: String,
}

/// The answer to an ingest call (HTTP body or WebSocket ack); a whole message refused on a
/// WebSocket carries the refusal's `code` and `reason` too.
#[derive(Debug, Clone, Serialize, Deserialize, Default, PartialEq, utoipa::ToSchema)]
pub struct IngestResponse {
    #[serde(default)]
    pub accepted: usize,
    #[serde(default)]
    pub rejected: Vec<crate::ingest::Rejected>,
    /// Accepted updates the site map could not place (off every carriageway, heading against the
    /// road): their vehicles are tracked, listed as not predicted with the reason.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub unplaced: Vec<crate::ingest::Rejected>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub code: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

impl IngestResponse {
    pub fn refused(code: &str, reason: String) -> IngestResponse {
        IngestResponse {
            code: Some(code.into()),
            reason: Some(reason),
            ..Default::default()
        }
    }

    /// The reason of the whole refusal, else of the first rejected update.
    pub fn first_reason(&self) -> Option<&str> {
        self.reason
            .as_deref()
            .or_else(|| self.rejected.first().map(|r| r.reason.as_str()))
    }
}

/// `GET /readyz` (200; a 503 is a [`Refusal`]).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct Ready {
    pub ready: bool,
}

/// `GET /healthz` (200; a 503 is a [`Refusal`]).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct Healthy {
    pub ok: bool,
}

/// `GET /v1/status`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct Status {
    pub version: String,
    pub model_version: String,
    pub interface_version: String,
    /// The scene clock (None until the first update).
    pub clock_s: Option<f64>,
    pub clock_mode: crate::config::ClockMode,
    pub tracked: usize,
    pub next_tick: Option<i64>,
    pub last_published_tick: i64,
    pub tick_delay_s: f64,
    pub max_lead_s: f64,
    /// `scene.stale_timeout_s`: a vehicle not heard for this long (wall time) no longer holds the
    /// clock, so at a pause in a recording longer than this, `deeptrack replay` waits a little
    /// longer than it before the next frame. None from a daemon older than this field.
    #[serde(default)]
    pub stale_timeout_s: Option<f64>,
    pub authenticated: bool,
    pub uptime_s: f64,
    pub interface: crate::model::Interface,
    /// How long the latest published tick took, from its snapshot to its publication.
    #[serde(default)]
    pub last_tick_duration_s: Option<f64>,
    /// Stream messages lost by lagging clients since start (`deeptrack_ws_dropped_messages_total`).
    #[serde(default)]
    pub stream_dropped_messages: u64,
    /// Bytes a second one source's prediction streams may be sent
    /// (`server.stream_bytes_per_s_per_source`): a reader taking more is skipped ticks
    /// (`deeptrack_stream_budget_skips_total`), and `deeptrack replay` paces itself under it.
    /// None from a daemon older than this field.
    #[serde(default)]
    pub stream_bytes_per_s_per_source: Option<f64>,
    /// Bytes a second all prediction streams together may be sent (`server.stream_bytes_per_s`).
    #[serde(default)]
    pub stream_bytes_per_s: Option<f64>,
}

/// `GET /v1/map`: what the live map page draws under the vehicles. Without a site map, the road
/// frame's lanes (`lane_edges_m`, metres from the left edge); with one, each carriageway's lane
/// edges as lines in the site's metric frame (e, n).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct MapView {
    /// `road` or `site`.
    pub frame: String,
    pub lane_edges_m: Vec<f64>,
    pub carriageways: Vec<CarriagewayView>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct CarriagewayView {
    pub name: String,
    pub lanes: usize,
    /// Each lane edge, left to right, as (e, n) points along the direction of travel.
    pub edges: Vec<Vec<[f64; 2]>>,
}

/// A tracked vehicle's latest sample.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct SampleInfo {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub lane: i32,
}

/// A vehicle's track as `GET /v1/vehicles/{id}` reports it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct TrackInfo {
    pub samples: usize,
    pub first_t: Option<f64>,
    pub last: Option<SampleInfo>,
    pub buffered_s: Option<f64>,
    pub class: Option<String>,
    pub length: Option<f64>,
    pub source: String,
}

/// `GET /v1/vehicles/{id}` (a vehicle neither tracked nor predicted is a 404 [`Refusal`]).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct Vehicle {
    pub id: String,
    pub tracked: bool,
    pub track: Option<TrackInfo>,
    pub prediction: Option<Prediction>,
    pub not_predicted_reason: Option<String>,
}

/// One model's live figures per horizon (1..5 s); `None` where nothing was scored yet.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default, utoipa::ToSchema)]
pub struct Figures {
    pub n: u64,
    pub rmse_m: Vec<Option<f64>>,
    pub rmse_lon_m: Vec<Option<f64>>,
    pub rmse_lat_m: Vec<Option<f64>>,
    pub inside_1sigma: Vec<Option<f64>>,
    pub inside_95: Vec<Option<f64>>,
    pub miss_rate_5s: Option<f64>,
    /// The raw sums, so that a client can difference two reads (`deeptrack replay` does).
    pub sum_se_m2: Vec<f64>,
    pub n_inside_95: Vec<u64>,
}

/// A breakdown cell: count and RMSE per horizon.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default, utoipa::ToSchema)]
pub struct Brief {
    pub n: u64,
    pub rmse_m: Vec<Option<f64>>,
}

/// Something per predictor, and for what was served.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default, utoipa::ToSchema)]
pub struct ByModel<T> {
    pub network: T,
    pub cv: T,
    pub decay: T,
    /// The car-following expert (cv where a vehicle has no leader).
    #[serde(default)]
    pub idm: T,
    pub served: T,
}

/// The figures of a window or of the totals since start.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default, utoipa::ToSchema)]
pub struct Summary {
    #[serde(flatten)]
    pub models: ByModel<Figures>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub by_lane_band: Option<std::collections::BTreeMap<String, ByModel<Brief>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub by_speed_band: Option<std::collections::BTreeMap<String, ByModel<Brief>>>,
}

/// One fallback scope's state.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct ScopeState {
    pub scope: String,
    pub serving: String,
    pub since_s: Option<f64>,
    pub ratio: Option<f64>,
    pub n: u64,
    pub switches: u64,
    pub ticks: u64,
    pub ticks_on_fallback: u64,
}

/// The fallback's settings and state.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct FallbackInfo {
    pub enabled: bool,
    pub model: crate::config::FallbackModel,
    pub scope: crate::config::FallbackScope,
    pub window_s: f64,
    pub min_samples: usize,
    pub horizons_s: Vec<usize>,
    pub enter_margin: f64,
    pub exit_margin: f64,
    pub min_hold_s: f64,
    pub states: Vec<ScopeState>,
}

/// One regime's mixture weights at 1..5 s, per expert, along the road (`network` .. `idm`) and
/// across it (`lateral`): those it serves, its own blended with the pooled weights of its
/// carriageway by its evidence (`points`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct RegimeWeights {
    /// The carriageway on the site map (absent without a map).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub carriageway: Option<String>,
    pub lane_band: String,
    pub speed_band: String,
    pub network: Vec<f64>,
    pub cv: Vec<f64>,
    pub decay: Vec<f64>,
    #[serde(default)]
    pub idm: Vec<f64>,
    /// The weights across the road.
    #[serde(default)]
    pub lateral: ExpertWeights,
    /// Per horizon: its scored points of the last some 3,000 ticks (discounted); it serves
    /// `points / (points + prior_points)` of its own weights.
    #[serde(default)]
    pub points: Vec<f64>,
}

/// Mixture weights at 1..5 s, per expert.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct ExpertWeights {
    pub network: Vec<f64>,
    pub cv: Vec<f64>,
    pub decay: Vec<f64>,
    pub idm: Vec<f64>,
}

/// The served mixture's settings and learned state (`quality::mixture`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct MixtureInfo {
    pub enabled: bool,
    pub eta: f64,
    pub share: f64,
    #[serde(default)]
    pub prior_points: f64,
    pub calibrate: bool,
    /// Per horizon: the scale on the served sigmas that holds the live 95 % coverage at 0.95.
    pub sigma_scale: Vec<f64>,
    /// Regime-horizon steps taken since start (or restore).
    pub steps: u64,
    pub regimes: Vec<RegimeWeights>,
}

/// `POST /v1/mixture/reset`: what was forgotten.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct MixtureReset {
    pub reset: bool,
    pub steps_forgotten: u64,
}

/// `GET /v1/quality`: the sliding window (with breakdowns), the totals since start, the fallback
/// and the mixture.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct QualityReport {
    pub scene_time_s: Option<f64>,
    pub horizons_s: Vec<u32>,
    pub window_s: f64,
    pub miss_radius_m: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mixture: Option<MixtureInfo>,
    pub window: Summary,
    pub total: Summary,
    pub fallback: FallbackInfo,
}
