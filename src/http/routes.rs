//! HTTP and WebSocket routes (axum) and the state they share.
//!
//! | route | role | what |
//! |---|---|---|
//! | `POST /v1/tracks` | ingest | JSON array / object, or NDJSON (`Content-Type: application/x-ndjson`) of updates |
//! | `GET /v1/ingest` | ingest | WebSocket; each text message one update or an array; each answered with an ack |
//! | `GET /v1/predictions` | read | the latest tick |
//! | `GET /v1/predictions/stream` | read | WebSocket, one message per tick; query filters cut the payload |
//! | `GET /v1/vehicles/{id}` | read | track state and latest prediction of one vehicle |
//! | `GET /v1/status`, `/readyz` | read | scene clock, model interface, counters; readiness |
//! | `GET /v1/quality` | read | live self-scores (window, totals), fallback state |
//! | `GET /metrics` | metrics | Prometheus text |
//! | `GET /healthz` | — | liveness |
//!
//! Every refusal is JSON `{"code", "error"}` (ingest answers add `accepted` and `rejected`) with a
//! stable reason code, counted in `deeptrack_http_refusals_total{code}` or, per update,
//! `deeptrack_track_updates_total{result}`.

use std::collections::{HashMap, HashSet};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use axum::extract::rejection::QueryRejection;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{CloseFrame, Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::{Path, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Extension, Json, Router};
use serde::{Deserialize, Serialize};
use serde_json::json;
use tokio::sync::{broadcast, mpsc, watch, OwnedSemaphorePermit, Semaphore};

use super::auth::{Auth, Principal, Roles};
use crate::config::Config;
use crate::ingest::split::{self, BodyError, Item};
use crate::ingest::{self, Rejected};
use crate::metrics::Metrics;
use crate::model::Interface;
use crate::publish::{Health, Latest, Prediction, Published, Shared, TickResult};
use crate::quality::Quality;
use crate::scene::{Counters, Scene, Source, TickJob};

/// A token bucket of updates for one source.
#[derive(Debug, Clone, Copy)]
struct Bucket {
    tokens: f64,
    at: Instant,
}

/// State shared by every handler.
pub struct AppState {
    pub cfg: Config,
    pub iface: Interface,
    pub scene: Shared<Scene>,
    /// Serializes ingest calls so that tick jobs leave in the order their inputs were taken.
    pub seq: tokio::sync::Mutex<()>,
    pub jobs: mpsc::Sender<TickJob>,
    pub latest: Shared<Latest>,
    pub stream: broadcast::Sender<Arc<Published>>,
    pub metrics: Arc<Metrics>,
    /// The model is loaded and the worker was started.
    pub ready: AtomicBool,
    pub health: Arc<Health>,
    pub auth: Arc<Auth>,
    pub started: Instant,
    /// Update budgets per source (one entry per token name: bounded by the token file).
    rates: Mutex<HashMap<String, Bucket>>,
    ws_slots: Arc<Semaphore>,
    pub shutdown: watch::Receiver<bool>,
    /// Live self-scoring, owned by the inference worker (`GET /v1/quality` reads it).
    pub quality: Shared<Quality>,
}

/// Resolves once shutdown is signalled (the watch guard is not held across the caller's awaits).
pub async fn stopped(rx: &mut watch::Receiver<bool>) {
    let _ = rx.wait_for(|s| *s).await;
}

/// Locks a mutex; a panic elsewhere must not take every later request down with it.
pub fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// The answer to an ingest call (HTTP body or WebSocket ack).
#[derive(Debug, Serialize, Deserialize, Default, PartialEq)]
pub struct IngestResponse {
    pub accepted: usize,
    pub rejected: Vec<Rejected>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub code: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

impl IngestResponse {
    fn refused(code: &str, error: String) -> IngestResponse {
        IngestResponse {
            code: Some(code.into()),
            error: Some(error),
            ..Default::default()
        }
    }
}

pub fn router(state: Arc<AppState>) -> Router {
    let guard = |role: Roles| {
        middleware::from_fn_with_state(
            (state.clone(), role),
            |State((st, role)): State<(Arc<AppState>, Roles)>, req: Request, next: Next| async move {
                authorize(st, role, req, next).await
            },
        )
    };
    let ingest = Router::new()
        .route("/v1/tracks", post(post_tracks))
        .route("/v1/ingest", get(ws_ingest))
        .route_layer(guard(Roles::INGEST));
    let read = Router::new()
        .route("/v1/predictions", get(get_predictions))
        .route("/v1/predictions/stream", get(ws_stream))
        .route("/v1/vehicles/{*id}", get(get_vehicle))
        .route("/v1/status", get(get_status))
        .route("/v1/quality", get(get_quality))
        .route("/readyz", get(readyz))
        .route_layer(guard(Roles::READ));
    let metrics = Router::new()
        .route("/metrics", get(get_metrics))
        .route_layer(guard(Roles::METRICS));
    Router::new()
        .merge(ingest)
        .merge(read)
        .merge(metrics)
        .route("/healthz", get(healthz))
        .with_state(state)
}

/// A whole-request refusal: JSON, a reason code, counted.
pub fn refuse(
    metrics: &Metrics,
    status: StatusCode,
    code: &'static str,
    msg: impl Into<String>,
) -> Response {
    metrics.http_refusals.with_label_values(&[code]).inc();
    (status, Json(IngestResponse::refused(code, msg.into()))).into_response()
}

fn query_param<'a>(query: Option<&'a str>, name: &str) -> Option<&'a str> {
    query?
        .split('&')
        .filter_map(|kv| kv.split_once('='))
        .find(|(k, _)| *k == name)
        .map(|(_, v)| v)
}

async fn authorize(st: Arc<AppState>, role: Roles, mut req: Request, next: Next) -> Response {
    let is_ws = req
        .headers()
        .get(header::UPGRADE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.eq_ignore_ascii_case("websocket"));
    let query_token = if is_ws {
        query_param(req.uri().query(), "access_token")
    } else {
        None
    };
    match st.auth.check(req.headers(), query_token, role) {
        Ok(p) => {
            req.extensions_mut().insert(p);
            next.run(req).await
        }
        Err(d) => {
            let status = match d {
                super::auth::Denied::Unauthenticated => StatusCode::UNAUTHORIZED,
                _ => StatusCode::FORBIDDEN,
            };
            let mut r = refuse(
                &st.metrics,
                status,
                d.code(),
                match d {
                    super::auth::Denied::Unauthenticated => "a valid bearer token is required",
                    super::auth::Denied::Forbidden => {
                        "this token does not hold the role for this route"
                    }
                    super::auth::Denied::Origin => {
                        "requests from this browser origin are not allowed"
                    }
                },
            );
            if status == StatusCode::UNAUTHORIZED {
                r.headers_mut()
                    .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            }
            r
        }
    }
}

impl AppState {
    /// Takes `n` updates from the source's budget; false when it is spent.
    fn take_budget(&self, source: &str, n: usize) -> bool {
        let l = &self.cfg.limits;
        let now = Instant::now();
        let mut rates = lock(&self.rates);
        let b = rates.entry(source.to_string()).or_insert(Bucket {
            tokens: l.update_burst_per_source,
            at: now,
        });
        let refill = now.duration_since(b.at).as_secs_f64() * l.updates_per_s_per_source;
        b.tokens = (b.tokens + refill).min(l.update_burst_per_source);
        b.at = now;
        if b.tokens >= n as f64 {
            b.tokens -= n as f64;
            true
        } else {
            false
        }
    }

    fn record_counters(&self, c: Counters, tracked: usize) {
        let m = &self.metrics;
        m.evictions
            .with_label_values(&["stale"])
            .inc_by(c.evicted_stale);
        m.evictions
            .with_label_values(&["reanchor"])
            .inc_by(c.evicted_reanchor);
        m.ticks_skipped.inc_by(c.ticks_skipped);
        m.clock_reanchors.inc_by(c.reanchors);
        m.tracked_vehicles.set(tracked as i64);
    }
}

/// Validates and applies a batch, then hands the due tick jobs to the inference worker (waiting for
/// room: a replay at full speed is slowed down rather than losing ticks).
pub async fn ingest_items(state: &AppState, who: &Principal, items: Vec<Item>) -> IngestResponse {
    let arrival = Instant::now();
    let _order = state.seq.lock().await;
    let mut resp = IngestResponse::default();
    let src = Source {
        name: &who.name,
        drives_clock: who.roles.has(Roles::CLOCK),
    };
    let jobs = {
        let mut sc = lock(&state.scene);
        let mut call = sc.begin(arrival);
        for (index, item) in items.into_iter().enumerate() {
            let r = item
                .and_then(|v| ingest::validate(v, &state.cfg.limits, &state.cfg.lanes))
                .and_then(|u| sc.apply(&mut call, &u, src));
            match r {
                Ok(a) => {
                    resp.accepted += 1;
                    if a.evicted_cap > 0 {
                        state
                            .metrics
                            .evictions
                            .with_label_values(&["cap"])
                            .inc_by(a.evicted_cap as u64);
                    }
                    if a.restarted {
                        state.metrics.track_restarts.inc();
                    }
                    if let Some(k) = a.restitched {
                        state.metrics.restitches.with_label_values(&[k]).inc();
                    }
                    if a.late {
                        state.metrics.late_samples.inc();
                    }
                }
                Err(rej) => {
                    state
                        .metrics
                        .track_updates
                        .with_label_values(&[rej.label])
                        .inc();
                    resp.rejected.push(Rejected {
                        index,
                        code: rej.label.into(),
                        reason: rej.reason,
                    });
                }
            }
        }
        // ticks are taken once the whole batch is in: a batch may hold several vehicles' histories in
        // any order, and every vehicle it covers must be in the ticks it makes due
        sc.finish(call);
        let jobs = sc.due_ticks();
        let c = sc.take_counters();
        state.record_counters(c, sc.len());
        jobs
    };
    state
        .metrics
        .track_updates
        .with_label_values(&["accepted"])
        .inc_by(resp.accepted as u64);
    if !resp.rejected.is_empty() {
        tracing::debug!(accepted = resp.accepted, rejected = resp.rejected.len(), first = %resp.rejected[0].reason,
            "updates rejected");
    }
    send_jobs(state, jobs).await;
    resp
}

async fn send_jobs(state: &AppState, jobs: Vec<TickJob>) {
    for j in jobs {
        if state.jobs.send(j).await.is_err() {
            tracing::error!("inference worker is gone");
            state.health.set_dead();
            return;
        }
    }
}

/// The wall-clock fallback: while no update arrives, the scene clock follows the wall clock, one
/// timer period at a time (a stalled process resumes where it stopped, it does not jump).
pub async fn quiet_clock(state: Arc<AppState>) {
    let period = Duration::from_millis(100);
    let quiet = Duration::from_secs_f64(state.cfg.scene.quiet_fallback_s);
    let mut timer = tokio::time::interval(period);
    timer.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last = Instant::now();
    loop {
        timer.tick().await;
        let now = Instant::now();
        let step = now.duration_since(last).min(period * 2).as_secs_f64();
        last = now;
        let _order = state.seq.lock().await;
        let jobs = {
            let mut sc = lock(&state.scene);
            if sc.clock().is_some() && sc.last_update_wall.elapsed() >= quiet {
                sc.advance_quiet(step);
                let jobs = sc.due_ticks();
                let c = sc.take_counters();
                state.record_counters(c, sc.len());
                jobs
            } else {
                Vec::new()
            }
        };
        send_jobs(&state, jobs).await;
    }
}

/// The media type of a request, lower case, parameters dropped (`Application/JSON; charset=utf-8`).
fn media_type(headers: &HeaderMap) -> Option<String> {
    let v = headers.get(header::CONTENT_TYPE)?.to_str().ok()?;
    Some(v.split(';').next()?.trim().to_ascii_lowercase())
}

async fn read_body(state: &AppState, req: Request) -> Result<axum::body::Bytes, Response> {
    let limit = state.cfg.limits.max_body_bytes;
    let m = &state.metrics;
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    let too_large = || {
        refuse(
            m,
            StatusCode::PAYLOAD_TOO_LARGE,
            "body_too_large",
            format!("body over {limit} bytes (limits.max_body_bytes)"),
        )
    };
    if declared.is_some_and(|n| n > limit as u64) {
        return Err(too_large());
    }
    let timeout = Duration::from_secs_f64(state.cfg.server.body_read_timeout_s);
    match tokio::time::timeout(timeout, axum::body::to_bytes(req.into_body(), limit)).await {
        Err(_) => Err(refuse(
            m,
            StatusCode::REQUEST_TIMEOUT,
            "body_timeout",
            format!("body not received within {} s", timeout.as_secs_f64()),
        )),
        Ok(Err(e)) => {
            let mut src: Option<&(dyn std::error::Error + 'static)> = Some(&e);
            let mut over = false;
            while let Some(s) = src {
                over |= s.is::<http_body_util::LengthLimitError>();
                src = s.source();
            }
            if over {
                Err(too_large())
            } else {
                Err(refuse(
                    m,
                    StatusCode::BAD_REQUEST,
                    "malformed",
                    "the body could not be read",
                ))
            }
        }
        Ok(Ok(b)) => Ok(b),
    }
}

fn body_error(state: &AppState, e: BodyError) -> Response {
    let status = match e {
        BodyError::TooMany(_) => StatusCode::PAYLOAD_TOO_LARGE,
        _ => StatusCode::BAD_REQUEST,
    };
    refuse(&state.metrics, status, e.code(), e.message())
}

async fn post_tracks(
    State(state): State<Arc<AppState>>,
    Extension(who): Extension<Principal>,
    req: Request,
) -> Response {
    let mt = media_type(req.headers()).unwrap_or_else(|| "application/json".into());
    let ndjson = mt == "application/x-ndjson" || mt == "application/ndjson";
    if !ndjson && mt != "application/json" {
        return refuse(
            &state.metrics,
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            format!("content type {mt:?}: use application/json or application/x-ndjson"),
        );
    }
    let body = match read_body(&state, req).await {
        Ok(b) => b,
        Err(r) => return r,
    };
    let l = &state.cfg.limits;
    let items = if ndjson {
        split::split_ndjson(&body, l.max_batch, l.max_json_depth)
    } else {
        split::split_json(&body, l.max_batch, l.max_json_depth)
    };
    let items = match items {
        Ok(i) => i,
        Err(e) => return body_error(&state, e),
    };
    if !state.take_budget(&who.name, items.len()) {
        let mut r = refuse(
            &state.metrics,
            StatusCode::TOO_MANY_REQUESTS,
            "rate_limited",
            format!(
                "over {} updates/s for this source (limits.updates_per_s_per_source)",
                l.updates_per_s_per_source
            ),
        );
        r.headers_mut()
            .insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
        return r;
    }
    let resp = ingest_items(&state, &who, items).await;
    let status = if resp.rejected.is_empty() {
        StatusCode::OK
    } else {
        StatusCode::UNPROCESSABLE_ENTITY
    };
    (status, Json(resp)).into_response()
}

/// A WebSocket slot and the client gauge, released together.
struct WsClient {
    _permit: OwnedSemaphorePermit,
    metrics: Arc<Metrics>,
}

impl Drop for WsClient {
    fn drop(&mut self) {
        self.metrics.ws_clients.dec();
    }
}

fn ws_slot(state: &AppState) -> Result<WsClient, Response> {
    match state.ws_slots.clone().try_acquire_owned() {
        Ok(p) => {
            state.metrics.ws_clients.inc();
            Ok(WsClient {
                _permit: p,
                metrics: state.metrics.clone(),
            })
        }
        Err(_) => Err(refuse(
            &state.metrics,
            StatusCode::SERVICE_UNAVAILABLE,
            "too_many_ws_clients",
            format!(
                "{} WebSocket clients connected (server.max_ws_clients)",
                state.cfg.server.max_ws_clients
            ),
        )),
    }
}

async fn close(socket: &mut WebSocket, code: u16, reason: &'static str) {
    let frame = Message::Close(Some(CloseFrame {
        code,
        reason: Utf8Bytes::from_static(reason),
    }));
    let _ = tokio::time::timeout(Duration::from_secs(1), socket.send(frame)).await;
}

/// Ping timer and dead-peer detection for one socket.
struct Liveness {
    ping: tokio::time::Interval,
    last_seen: Instant,
    timeout: Duration,
}

impl Liveness {
    fn new(cfg: &crate::config::ServerConfig) -> Liveness {
        let every = Duration::from_secs_f64(cfg.ws_ping_interval_s);
        let mut ping = tokio::time::interval_at(tokio::time::Instant::now() + every, every);
        ping.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        Liveness {
            ping,
            last_seen: Instant::now(),
            timeout: Duration::from_secs_f64(cfg.ws_pong_timeout_s),
        }
    }

    fn dead(&self) -> bool {
        self.last_seen.elapsed() > self.timeout
    }
}

/// axum's own rejections (not a WebSocket upgrade, a bad query) as JSON with a code, like ours.
fn rejection(state: &AppState, r: impl IntoResponse) -> Response {
    let r = r.into_response();
    let status = r.status();
    refuse(
        &state.metrics,
        status,
        "malformed",
        format!(
            "request refused: {}",
            status.canonical_reason().unwrap_or("bad request")
        ),
    )
}

async fn ws_ingest(
    State(state): State<Arc<AppState>>,
    Extension(who): Extension<Principal>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Response {
    let ws = match ws {
        Ok(w) => w,
        Err(e) => return rejection(&state, e),
    };
    let slot = match ws_slot(&state) {
        Ok(s) => s,
        Err(r) => return r,
    };
    let max = state.cfg.limits.max_body_bytes;
    ws.max_message_size(max)
        .max_frame_size(max)
        .on_upgrade(move |socket| ingest_socket(state, who, socket, slot))
}

async fn ingest_socket(
    state: Arc<AppState>,
    who: Principal,
    mut socket: WebSocket,
    _slot: WsClient,
) {
    let mut live = Liveness::new(&state.cfg.server);
    let mut shutdown = state.shutdown.clone();
    let l = &state.cfg.limits;
    loop {
        let msg = tokio::select! {
            m = socket.recv() => m,
            _ = live.ping.tick() => {
                if live.dead() {
                    state.metrics.ws_clients_dropped.with_label_values(&["dead_peer"]).inc();
                    close(&mut socket, 1001, "no answer to pings").await;
                    return;
                }
                let _ = socket.send(Message::Ping(Default::default())).await;
                continue;
            }
            _ = stopped(&mut shutdown) => {
                state.metrics.ws_clients_dropped.with_label_values(&["shutdown"]).inc();
                close(&mut socket, 1001, "server shutting down").await;
                return;
            }
        };
        live.last_seen = Instant::now();
        let text = match msg {
            Some(Ok(Message::Text(t))) => t,
            Some(Ok(Message::Close(_))) | Some(Err(_)) | None => break,
            Some(Ok(Message::Binary(_))) => {
                let r =
                    IngestResponse::refused("malformed", "send updates as text messages".into());
                state
                    .metrics
                    .http_refusals
                    .with_label_values(&["malformed"])
                    .inc();
                let _ = socket
                    .send(Message::Text(
                        serde_json::to_string(&r).expect("json").into(),
                    ))
                    .await;
                continue;
            }
            Some(Ok(_)) => continue,
        };
        let resp = match split::split_json(text.as_bytes(), l.max_batch, l.max_json_depth) {
            Ok(items) if !state.take_budget(&who.name, items.len()) => {
                state
                    .metrics
                    .http_refusals
                    .with_label_values(&["rate_limited"])
                    .inc();
                IngestResponse::refused(
                    "rate_limited",
                    format!(
                        "over {} updates/s for this source",
                        l.updates_per_s_per_source
                    ),
                )
            }
            Ok(items) => ingest_items(&state, &who, items).await,
            Err(e) => {
                state
                    .metrics
                    .http_refusals
                    .with_label_values(&[e.code()])
                    .inc();
                IngestResponse::refused(e.code(), e.message())
            }
        };
        if socket
            .send(Message::Text(
                serde_json::to_string(&resp).expect("json").into(),
            ))
            .await
            .is_err()
        {
            break;
        }
    }
}

/// What a stream client asked for (query string); every part optional.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamQuery {
    /// Vehicle ids, comma-separated.
    pub ids: Option<String>,
    /// Along-road range of the vehicle's position at t0, metres.
    pub y_min: Option<f64>,
    pub y_max: Option<f64>,
    /// Horizon steps to keep (1..=25, comma-separated; 5,10,15,20,25 = the 1..5 s points).
    pub horizons: Option<String>,
    /// Decimal places of every number (0..=6).
    pub decimals: Option<u32>,
    /// Leave out the vehicles that were not predicted.
    pub predictions_only: Option<bool>,
    /// The WebSocket token (read by the auth layer).
    pub access_token: Option<String>,
}

/// A parsed subscription.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StreamFilter {
    ids: Option<HashSet<String>>,
    y: Option<(f64, f64)>,
    horizons: Option<Vec<usize>>,
    decimals: Option<u32>,
    predictions_only: bool,
}

impl StreamFilter {
    pub fn parse(q: &StreamQuery, fut_len: usize) -> Result<StreamFilter, String> {
        let ids = match &q.ids {
            None => None,
            Some(s) => {
                let set: HashSet<String> = s
                    .split(',')
                    .map(str::trim)
                    .filter(|x| !x.is_empty())
                    .map(String::from)
                    .collect();
                if set.len() > 10_000 {
                    return Err("at most 10000 ids".into());
                }
                Some(set)
            }
        };
        let y = match (q.y_min, q.y_max) {
            (None, None) => None,
            (a, b) => {
                let (a, b) = (a.unwrap_or(f64::NEG_INFINITY), b.unwrap_or(f64::INFINITY));
                if a.is_nan() || b.is_nan() || a > b {
                    return Err("y_min must not exceed y_max".into());
                }
                Some((a, b))
            }
        };
        let horizons = match &q.horizons {
            None => None,
            Some(s) => {
                let mut v = Vec::new();
                for p in s.split(',').map(str::trim).filter(|x| !x.is_empty()) {
                    let k: usize = p
                        .parse()
                        .map_err(|_| format!("horizon {p:?} is not a step"))?;
                    if !(1..=fut_len).contains(&k) {
                        return Err(format!("horizons are steps 1..={fut_len}"));
                    }
                    v.push(k - 1);
                }
                v.sort_unstable();
                v.dedup();
                Some(v)
            }
        };
        if q.decimals.is_some_and(|d| d > 6) {
            return Err("decimals must be 0..=6".into());
        }
        Ok(StreamFilter {
            ids,
            y,
            horizons,
            decimals: q.decimals,
            predictions_only: q.predictions_only.unwrap_or(false),
        })
    }

    pub fn is_identity(&self) -> bool {
        *self == StreamFilter::default()
    }

    /// The client's view of a tick.
    pub fn apply(&self, t: &TickResult) -> TickResult {
        let r = |x: f64| match self.decimals {
            Some(d) => {
                let s = 10f64.powi(d as i32);
                (x * s).round() / s
            }
            None => x,
        };
        let keep = |id: &str| self.ids.as_ref().is_none_or(|s| s.contains(id));
        let predictions = t
            .predictions
            .iter()
            .filter(|p| keep(&p.id))
            .filter(|p| self.y.is_none_or(|(a, b)| p.y0 >= a && p.y0 <= b))
            .map(|p| {
                let pts: Vec<_> = match &self.horizons {
                    Some(h) => h.iter().filter_map(|&k| p.points.get(k).cloned()).collect(),
                    None => p.points.clone(),
                };
                Prediction {
                    id: p.id.clone(),
                    t0: p.t0,
                    x0: r(p.x0),
                    y0: r(p.y0),
                    points: pts
                        .into_iter()
                        .map(|mut q| {
                            q.x = r(q.x);
                            q.y = r(q.y);
                            q.sigma_x = r(q.sigma_x);
                            q.sigma_y = r(q.sigma_y);
                            q.rho = r(q.rho);
                            q.t = (q.t * 1e6).round() / 1e6;
                            q
                        })
                        .collect(),
                    model: p.model.clone(),
                    coasted_s: p.coasted_s,
                }
            })
            .collect();
        TickResult {
            tick: t.tick,
            t0: t.t0,
            model: t.model.clone(),
            tracked: t.tracked,
            predictions,
            not_predicted: if self.predictions_only {
                Vec::new()
            } else {
                t.not_predicted
                    .iter()
                    .filter(|n| keep(&n.id))
                    .cloned()
                    .collect()
            },
        }
    }
}

async fn ws_stream(
    State(state): State<Arc<AppState>>,
    q: Result<Query<StreamQuery>, QueryRejection>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Response {
    let Query(q) = match q {
        Ok(q) => q,
        Err(e) => {
            return refuse(
                &state.metrics,
                StatusCode::BAD_REQUEST,
                "malformed",
                format!("stream query: {}", e.body_text()),
            )
        }
    };
    let ws = match ws {
        Ok(w) => w,
        Err(e) => return rejection(&state, e),
    };
    let filter = match StreamFilter::parse(&q, state.iface.fut_len) {
        Ok(f) => f,
        Err(e) => return refuse(&state.metrics, StatusCode::BAD_REQUEST, "malformed", e),
    };
    let slot = match ws_slot(&state) {
        Ok(s) => s,
        Err(r) => return r,
    };
    ws.on_upgrade(move |socket| stream_socket(state, socket, filter, slot))
}

async fn stream_socket(
    state: Arc<AppState>,
    mut socket: WebSocket,
    filter: StreamFilter,
    _slot: WsClient,
) {
    let mut rx = state.stream.subscribe();
    let mut live = Liveness::new(&state.cfg.server);
    let mut shutdown = state.shutdown.clone();
    let (m, cfg) = (&state.metrics, &state.cfg.server);
    let send_timeout = Duration::from_secs_f64(cfg.ws_send_timeout_s);
    loop {
        tokio::select! {
            msg = rx.recv() => match msg {
                Ok(p) => {
                    // too far behind: drop it before it costs more (its queue is lost, counted)
                    if rx.len() > cfg.stream_max_lag_ticks {
                        m.ws_dropped.inc_by(rx.len() as u64 + 1);
                        m.ws_clients_dropped.with_label_values(&["lagging"]).inc();
                        close(&mut socket, 1008, "too far behind the stream").await;
                        return;
                    }
                    let text = if filter.is_identity() {
                        p.text.clone()
                    } else {
                        serde_json::to_string(&filter.apply(&p.tick)).expect("json").into()
                    };
                    match tokio::time::timeout(send_timeout, socket.send(Message::Text(text))).await {
                        Ok(Ok(())) => {}
                        Ok(Err(_)) => return,
                        Err(_) => {
                            m.ws_dropped.inc_by(rx.len() as u64 + 1);
                            m.ws_clients_dropped.with_label_values(&["send_timeout"]).inc();
                            return; // a socket that takes no data takes no close frame either
                        }
                    }
                }
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    m.ws_dropped.inc_by(n + rx.len() as u64);
                    m.ws_clients_dropped.with_label_values(&["lagging"]).inc();
                    close(&mut socket, 1008, "too far behind the stream").await;
                    return;
                }
                Err(broadcast::error::RecvError::Closed) => return,
            },
            incoming = socket.recv() => {
                live.last_seen = Instant::now();
                match incoming {
                    Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                    _ => {}
                }
            },
            _ = live.ping.tick() => {
                if live.dead() {
                    m.ws_clients_dropped.with_label_values(&["dead_peer"]).inc();
                    close(&mut socket, 1001, "no answer to pings").await;
                    return;
                }
                let _ = tokio::time::timeout(send_timeout, socket.send(Message::Ping(Default::default()))).await;
            }
            _ = stopped(&mut shutdown) => {
                m.ws_clients_dropped.with_label_values(&["shutdown"]).inc();
                close(&mut socket, 1001, "server shutting down").await;
                return;
            }
        }
    }
}

async fn get_predictions(State(state): State<Arc<AppState>>) -> Response {
    let tick = lock(&state.latest).tick.clone();
    Json(tick.as_ref().clone()).into_response()
}

async fn get_vehicle(State(state): State<Arc<AppState>>, Path(id): Path<String>) -> Response {
    let track = {
        let sc = lock(&state.scene);
        sc.vehicle(&id).map(|v| {
            let (first, last) = (v.track.first().copied(), v.track.last().copied());
            json!({
                "samples": v.track.len(),
                "first_t": first.map(|s| s.t),
                "last": last.map(|s| json!({"t": s.t, "x": s.x, "y": s.y, "lane": s.lane})),
                "buffered_s": first.zip(last).map(|(a, b)| b.t - a.t),
                "class": v.class,
                "length": v.length,
                "source": v.source,
            })
        })
    };
    let (prediction, reason) = {
        let l = lock(&state.latest);
        let p = l.index.get(&id).map(|&i| l.tick.predictions[i].clone());
        let r = l.skipped.get(&id).map(|s| s.as_str());
        (p, r)
    };
    if track.is_none() && prediction.is_none() {
        return (
            StatusCode::NOT_FOUND,
            Json(IngestResponse::refused(
                "not_found",
                format!("vehicle {id:?} is not tracked"),
            )),
        )
            .into_response();
    }
    Json(json!({
        "id": id,
        "tracked": track.is_some(),
        "track": track,
        "prediction": prediction,
        "not_predicted_reason": reason,
    }))
    .into_response()
}

async fn get_status(State(state): State<Arc<AppState>>) -> Response {
    let (clock, tracked, next_tick) = {
        let sc = lock(&state.scene);
        (sc.clock(), sc.len(), sc.next_tick())
    };
    let last_tick = lock(&state.latest).tick.tick;
    let i = &state.iface;
    let s = &state.cfg.scene;
    Json(json!({
        "version": env!("CARGO_PKG_VERSION"),
        "model_version": i.model_version,
        "interface_version": crate::model::INTERFACE_VERSION,
        "clock_s": clock,
        "clock_mode": s.clock,
        "tracked": tracked,
        "next_tick": next_tick,
        "last_published_tick": last_tick,
        "tick_delay_s": s.tick_delay_s,
        "max_lead_s": s.max_lead_s,
        "authenticated": state.auth.required,
        "uptime_s": state.started.elapsed().as_secs_f64(),
        "interface": {
            "dt_s": i.dt_s, "hist_len": i.hist_len, "fut_len": i.fut_len, "grid_lanes": i.grid_lanes,
            "grid_cells": i.grid_cells, "cell_m": i.cell_m, "half_range_m": i.half_range_m,
            "training_data_sha256": i.training_data_sha256,
        },
    }))
    .into_response()
}

/// The live scores: the sliding window (`quality.window_s`) with breakdowns, the totals since start
/// (with the raw sums, so a client can difference two reads), and the fallback's state.
async fn get_quality(State(state): State<Arc<AppState>>) -> Response {
    let q = lock(&state.quality);
    let c = &state.cfg;
    let w = q.window(c.quality.window_s);
    let states: Vec<_> = q
        .fallback
        .states
        .iter()
        .map(|s| {
            json!({
                "scope": s.scope, "serving": s.serving, "since_s": s.since_s,
                "ratio": if s.ratio.is_finite() { Some((s.ratio * 1e4).round() / 1e4) } else { None },
                "n": s.n, "switches": s.switches,
                "ticks": s.ticks, "ticks_on_fallback": s.ticks_fallback,
            })
        })
        .collect();
    Json(json!({
        "scene_time_s": if q.now_s.is_finite() { Some(q.now_s) } else { None },
        "horizons_s": [1, 2, 3, 4, 5],
        "window_s": c.quality.window_s,
        "miss_radius_m": c.quality.miss_radius_m,
        "window": q.summary(&w, true),
        "total": q.summary(&q.total, false),
        "fallback": {
            "enabled": c.fallback.enabled,
            "model": c.fallback.model,
            "scope": c.fallback.scope,
            "window_s": c.fallback.window_s,
            "min_samples": c.fallback.min_samples,
            "horizons_s": c.fallback.horizons_s,
            "enter_margin": c.fallback.enter_margin,
            "exit_margin": c.fallback.exit_margin,
            "min_hold_s": c.fallback.min_hold_s,
            "states": states,
        },
    }))
    .into_response()
}

async fn get_metrics(State(state): State<Arc<AppState>>) -> Response {
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        state.metrics.render(),
    )
        .into_response()
}

impl AppState {
    /// Ready: the model is loaded and the worker runs, not stuck on a job.
    pub fn readiness(&self) -> (bool, f64) {
        let stall = Duration::from_secs_f64(self.cfg.server.worker_stall_s);
        let (ok, for_s) = self.health.observe(stall);
        (ok && self.ready.load(Ordering::SeqCst), for_s)
    }

    /// Live: not unready for longer than `server.unhealthy_after_s`.
    pub fn healthy(&self) -> bool {
        let (_, unready_s) = self.readiness();
        unready_s <= self.cfg.server.unhealthy_after_s
    }
}

async fn readyz(State(state): State<Arc<AppState>>) -> Response {
    if state.readiness().0 {
        (StatusCode::OK, Json(json!({"ready": true}))).into_response()
    } else {
        (
            StatusCode::SERVICE_UNAVAILABLE,
            Json(json!({"ready": false, "code": "worker_not_ready",
                "error": "the inference worker is not running or is stuck on a tick"})),
        )
            .into_response()
    }
}

async fn healthz(State(state): State<Arc<AppState>>) -> Response {
    if state.healthy() {
        (StatusCode::OK, "ok").into_response()
    } else {
        (
            StatusCode::SERVICE_UNAVAILABLE,
            "inference worker dead or stuck",
        )
            .into_response()
    }
}

/// What the shared state is made of (used by `server::start`).
pub struct Parts {
    pub cfg: Config,
    pub iface: Interface,
    pub jobs: mpsc::Sender<TickJob>,
    pub latest: Shared<Latest>,
    pub stream: broadcast::Sender<Arc<Published>>,
    pub metrics: Arc<Metrics>,
    pub health: Arc<Health>,
    pub auth: Arc<Auth>,
    pub shutdown: watch::Receiver<bool>,
    pub quality: Shared<Quality>,
}

/// Creates the shared state.
pub fn new_state(p: Parts) -> Arc<AppState> {
    let scene = Arc::new(Mutex::new(Scene::new(&p.cfg, p.iface.clone())));
    let ws = p.cfg.server.max_ws_clients;
    Arc::new(AppState {
        cfg: p.cfg,
        iface: p.iface,
        scene,
        seq: tokio::sync::Mutex::new(()),
        jobs: p.jobs,
        latest: p.latest,
        stream: p.stream,
        metrics: p.metrics,
        ready: AtomicBool::new(false),
        health: p.health,
        auth: p.auth,
        started: Instant::now(),
        rates: Mutex::new(HashMap::new()),
        ws_slots: Arc::new(Semaphore::new(ws)),
        shutdown: p.shutdown,
        quality: p.quality,
    })
}
