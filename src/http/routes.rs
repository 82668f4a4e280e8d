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
//! | `GET /v1/map` | read | the lanes the map page draws (road frame or site map) |
//! | `GET /metrics` | metrics | Prometheus text |
//! | `GET /healthz` | — | liveness |
//! | `GET /`, `/page.js`, `/page.css` | — | the live map page ([`super::page`]; no data in it) |
//! | `GET /openapi.json` | — | the OpenAPI document of these routes ([`super::openapi`]) |
//!
//! Every refusal is JSON `{"code", "reason"}` with a stable reason code, counted in
//! `deeptrack_http_refusals_total{code}` (per update: `deeptrack_track_updates_total{result}`, in the
//! ingest answer's `rejected` list): also unknown routes and methods, a `Host` the daemon is not
//! known by (DNS rebinding, 421), an over-long URI (414) or header block (431), and a body in an
//! encoding or charset it does not read (415). The WebSocket routes live in [`super::sockets`].

use std::collections::HashMap;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::extract::{Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Extension, Json, Router};
use tokio::sync::{broadcast, mpsc, watch};

use super::auth::{Auth, Principal, Roles};
use super::bucket::Bucket;
use super::budget::StreamBudget;
use super::conn::Peer;
use super::read;
use super::slots::WsSlots;
use super::sockets;
use crate::config::Config;
use crate::feed::Feed;
use crate::ingest;
use crate::ingest::split::BodyError;
use crate::metrics::Metrics;
use crate::model::Interface;
use crate::publish::{Health, Latest, Shared};
use crate::quality::Quality;
use crate::scene::{Scene, TickJob};
use crate::sync::lock;
use crate::view::{Formats, Published};

/// State shared by every handler.
pub struct AppState {
    pub cfg: Config,
    pub iface: Interface,
    /// The scene and what feeds it ([`crate::feed`]).
    pub feed: Arc<Feed>,
    pub latest: Shared<Latest>,
    pub stream: broadcast::Sender<Arc<Published>>,
    pub metrics: Arc<Metrics>,
    /// The model is loaded and the worker was started.
    pub ready: AtomicBool,
    pub health: Arc<Health>,
    pub auth: Arc<Auth>,
    pub started: Instant,
    /// Update budgets per source: one per token name, and without tokens one per connection
    /// (bounded: [`MAX_BUDGETS`], the oldest full ones pruned).
    rates: Mutex<HashMap<String, Bucket>>,
    pub ws_slots: Arc<WsSlots>,
    /// The stream formats clients hold.
    pub formats: Arc<Formats>,
    /// Stream bytes per source.
    pub stream_budget: Arc<StreamBudget>,
    pub shutdown: watch::Receiver<bool>,
    /// Live self-scoring, owned by the inference worker (`GET /v1/quality` reads it).
    pub quality: Shared<Quality>,
}

/// Resolves once shutdown is signalled (the watch guard is not held across the caller's awaits).
pub async fn stopped(rx: &mut watch::Receiver<bool>) {
    let _ = rx.wait_for(|s| *s).await;
}

/// Update budgets kept at most; past it, budgets idle for a minute are forgotten.
const MAX_BUDGETS: usize = 4096;

pub use crate::api::{IngestResponse, Refusal};

/// The budget an update counts against: the token's name, or for the anonymous client of a daemon
/// without tokens its connection, so one local client cannot spend another's.
pub fn budget_key(who: &Principal, peer: Option<Peer>) -> String {
    match (who.is_anonymous(), peer) {
        (true, Some(p)) => format!("@{}", p.0),
        _ => who.name.to_string(),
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
        .route("/v1/ingest", get(sockets::ws_ingest))
        .route_layer(guard(Roles::INGEST));
    let read = Router::new()
        .route("/v1/predictions", get(read::get_predictions))
        .route("/v1/predictions/stream", get(sockets::ws_stream))
        .route("/v1/vehicles/{*id}", get(read::get_vehicle))
        .route("/v1/status", get(read::get_status))
        .route("/v1/quality", get(read::get_quality))
        .route("/v1/alerts", get(read::get_alerts))
        .route("/v1/map", get(read::get_map))
        .route("/readyz", get(read::readyz))
        .route_layer(guard(Roles::READ));
    let clock = Router::new()
        .route("/v1/mixture/reset", post(read::reset_mixture))
        .route_layer(guard(Roles::CLOCK));
    let metrics = Router::new()
        .route("/metrics", get(read::get_metrics))
        .route_layer(guard(Roles::METRICS));
    let st = state.clone();
    Router::new()
        .merge(ingest)
        .merge(read)
        .merge(clock)
        .merge(metrics)
        .route("/healthz", get(read::healthz))
        .route("/", get(super::page::index))
        .route("/page.js", get(super::page::script))
        .route("/page.css", get(super::page::style))
        .route("/openapi.json", get(super::openapi::serve))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(st, request_shape))
        .with_state(state)
}

/// Longest request target (path and query) answered; beyond it `414`.
const MAX_URI_BYTES: usize = 8 * 1024;
/// Most header fields and header bytes answered; beyond them `431` (hyper itself refuses past
/// 64 kB of request head, before any handler runs).
const MAX_HEADERS: usize = 64;
const MAX_HEADER_BYTES: usize = 16 * 1024;

/// Checks every request before routing: its size and its `Host` (DNS rebinding). An HTTP/2
/// request's authority stands for its Host.
async fn request_shape(State(st): State<Arc<AppState>>, mut req: Request, next: Next) -> Response {
    let m = &st.metrics;
    let target = req.uri().path_and_query().map_or(0, |p| p.as_str().len());
    if target > MAX_URI_BYTES {
        let why = format!("request target over {MAX_URI_BYTES} bytes");
        return refuse(m, StatusCode::URI_TOO_LONG, "uri_too_long", why);
    }
    let h = req.headers();
    let bytes: usize = h.iter().map(|(k, v)| k.as_str().len() + v.len()).sum();
    if h.len() > MAX_HEADERS || bytes > MAX_HEADER_BYTES {
        let why = format!("over {MAX_HEADERS} header fields or {MAX_HEADER_BYTES} header bytes");
        return refuse(
            m,
            StatusCode::REQUEST_HEADER_FIELDS_TOO_LARGE,
            "headers_too_large",
            why,
        );
    }
    if !req.headers().contains_key(header::HOST) {
        if let Some(a) = req
            .uri()
            .authority()
            .and_then(|a| HeaderValue::from_str(a.as_str()).ok())
        {
            req.headers_mut().insert(header::HOST, a);
        }
    }
    let host = match req.headers().get(header::HOST).map(|v| v.to_str()) {
        None => None,
        Some(Ok(h)) => Some(h),
        Some(Err(_)) => Some(""),
    };
    if st.auth.check_host(host).is_err() {
        let why = "this Host is not a name of the daemon (auth.allowed_hosts)";
        return refuse(m, StatusCode::MISDIRECTED_REQUEST, "host_not_allowed", why);
    }
    next.run(req).await
}

async fn not_found(State(st): State<Arc<AppState>>, req: Request) -> Response {
    let why = format!("no route {}", req.uri().path());
    refuse(&st.metrics, StatusCode::NOT_FOUND, "not_found", why)
}

async fn method_not_allowed(State(st): State<Arc<AppState>>, req: Request) -> Response {
    let why = format!("{} is not served on {}", req.method(), req.uri().path());
    refuse(
        &st.metrics,
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        why,
    )
}

/// A whole-request refusal: JSON, a reason code, counted.
pub fn refuse(
    metrics: &Metrics,
    status: StatusCode,
    code: &'static str,
    msg: impl Into<String>,
) -> Response {
    metrics.http_refusals.with_label_values(&[code]).inc();
    let body = Refusal {
        code: code.into(),
        reason: msg.into(),
    };
    (status, Json(body)).into_response()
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
                    super::auth::Denied::Host => "this Host is not a name of the daemon",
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
    /// Takes `n` updates from the budget `key` (see [`budget_key`]); false when it is spent.
    pub fn take_budget(&self, source: &str, n: usize) -> bool {
        let l = &self.cfg.limits;
        let now = Instant::now();
        let mut rates = lock(&self.rates);
        if rates.len() >= MAX_BUDGETS && !rates.contains_key(source) {
            rates.retain(|_, b| now.duration_since(b.at) < Duration::from_secs(60));
            if rates.len() >= MAX_BUDGETS {
                return false; // 4096 clients active within a minute: no budget for a new one
            }
        }
        rates
            .entry(source.to_string())
            .or_insert_with(|| Bucket::full(l.updates_per_s_per_source, l.update_burst_per_source))
            .take(n as f64)
    }
}

/// The media type of a request, lower case, and whether its `charset` (if any) is UTF-8
/// (`Application/JSON; charset="UTF-8"`). A type that is not text is `Some("")`.
fn media_type(headers: &HeaderMap) -> Option<(String, bool)> {
    let Ok(v) = headers.get(header::CONTENT_TYPE)?.to_str() else {
        return Some((String::new(), false));
    };
    let mut parts = v.split(';');
    let mt = parts.next().unwrap_or("").trim().to_ascii_lowercase();
    let utf8 = parts
        .filter_map(|p| p.split_once('='))
        .filter(|(k, _)| k.trim().eq_ignore_ascii_case("charset"))
        .all(|(_, c)| {
            let c = c.trim().trim_matches('"');
            c.eq_ignore_ascii_case("utf-8") || c.eq_ignore_ascii_case("utf8")
        });
    Some((mt, utf8))
}

/// Refuses a body in a `Content-Encoding` or a charset we do not read (415): gzip bytes are not
/// malformed JSON, and UTF-16 read as UTF-8 would be.
fn check_encoding(state: &AppState, headers: &HeaderMap, utf8: bool) -> Result<(), Response> {
    let m = &state.metrics;
    let enc = headers.get_all(header::CONTENT_ENCODING).iter().any(|v| {
        v.to_str().map_or(true, |s| {
            s.split(',')
                .any(|e| !e.trim().eq_ignore_ascii_case("identity"))
        })
    });
    if enc {
        let why = "Content-Encoding is not supported: send the body uncompressed";
        return Err(refuse(
            m,
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_encoding",
            why,
        ));
    }
    if !utf8 {
        let why = "only charset=utf-8 is read";
        return Err(refuse(
            m,
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            why,
        ));
    }
    Ok(())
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
    peer: Option<Extension<Peer>>,
    req: Request,
) -> Response {
    let (mt, utf8) = media_type(req.headers()).unwrap_or_else(|| ("application/json".into(), true));
    if let Err(r) = check_encoding(&state, req.headers(), utf8) {
        return r;
    }
    let ndjson = mt == "application/x-ndjson" || mt == "application/ndjson";
    let cpm = mt == "application/octet-stream";
    if !ndjson && !cpm && mt != "application/json" {
        return refuse(
            &state.metrics,
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            format!("content type {mt:?}: use application/json, application/x-ndjson or application/octet-stream (a UPER CPM)"),
        );
    }
    let body = match read_body(&state, req).await {
        Ok(b) => b,
        Err(r) => return r,
    };
    let l = &state.cfg.limits;
    let read = if cpm {
        ingest::cpm_messages(&body, l)
    } else {
        ingest::json_messages(&body, ndjson, l)
    };
    let messages = match read {
        Ok(m) => m,
        Err(e) => return body_error(&state, e),
    };
    if !state.take_budget(
        &budget_key(&who, peer.map(|p| p.0)),
        ingest::cost(&messages),
    ) {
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
    let resp = state.feed.ingest(who.source(), messages).await;
    let status = if resp.rejected.is_empty() {
        StatusCode::OK
    } else {
        StatusCode::UNPROCESSABLE_ENTITY
    };
    (status, Json(resp)).into_response()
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
    pub site: Option<Arc<crate::site::Site>>,
    /// The model inputs the worker gives back to the scene ([`crate::pipeline::Pipeline::inputs`]).
    pub inputs: Arc<crate::spare::Spare<crate::model::ModelInput>>,
}

/// Creates the shared state.
pub fn new_state(p: Parts) -> Arc<AppState> {
    let mut scene = Scene::new(&p.cfg, p.iface.clone());
    scene.share_inputs(p.inputs.clone());
    let feed = Feed::new(
        &p.cfg,
        scene,
        p.jobs,
        p.metrics.clone(),
        p.health.clone(),
        p.site.clone(),
    );
    let ws_slots = WsSlots::new(&p.cfg.server, Some(p.metrics.clone()));
    let formats = Formats::new(p.cfg.server.max_stream_formats);
    let stream_budget = StreamBudget::new(
        p.cfg.server.stream_bytes_per_s,
        p.cfg.server.stream_bytes_per_s_per_source,
    );
    Arc::new(AppState {
        cfg: p.cfg,
        iface: p.iface,
        feed: Arc::new(feed),
        latest: p.latest,
        stream: p.stream,
        metrics: p.metrics,
        ready: AtomicBool::new(false),
        health: p.health,
        auth: p.auth,
        started: Instant::now(),
        rates: Mutex::new(HashMap::new()),
        ws_slots,
        formats,
        stream_budget,
        shutdown: p.shutdown,
        quality: p.quality,
    })
}
