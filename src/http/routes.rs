//! HTTP and WebSocket API (axum).
//!
//! | route | what |
//! |---|---|
//! | `POST /v1/tracks` | JSON array / object, or NDJSON (`Content-Type: application/x-ndjson`) of updates |
//! | `GET /v1/ingest` | WebSocket; each text message one update or an array; each answered with an ack |
//! | `GET /v1/predictions` | the latest tick |
//! | `GET /v1/predictions/stream` | WebSocket, one message per tick |
//! | `GET /v1/vehicles/{id}` | track state and latest prediction of one vehicle |
//! | `GET /v1/status` | scene clock, model interface, counters |
//! | `GET /metrics`, `/healthz`, `/readyz` | Prometheus text, liveness, readiness |

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use axum::body::Bytes;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{DefaultBodyLimit, Path, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use tokio::sync::{broadcast, mpsc};

use crate::config::Config;
use crate::ingest::{self, Rejected};
use crate::metrics::Metrics;
use crate::model::Interface;
use crate::publish::{Latest, Shared};
use crate::scene::{Scene, TickJob};

/// State shared by every handler.
pub struct AppState {
    pub cfg: Config,
    pub iface: Interface,
    pub scene: Shared<Scene>,
    /// Serializes ingest calls so that tick jobs leave in the order their inputs were taken.
    pub seq: tokio::sync::Mutex<()>,
    pub jobs: mpsc::Sender<TickJob>,
    pub latest: Shared<Latest>,
    pub stream: broadcast::Sender<Arc<str>>,
    pub metrics: Arc<Metrics>,
    pub ready: AtomicBool,
    pub started: Instant,
}

/// The answer to an ingest call (HTTP body or WebSocket ack).
#[derive(Debug, Serialize, Deserialize, Default, PartialEq)]
pub struct IngestResponse {
    pub accepted: usize,
    pub rejected: Vec<Rejected>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

pub fn router(state: Arc<AppState>) -> Router {
    let limit = state.cfg.limits.max_body_bytes;
    Router::new()
        .route("/v1/tracks", post(post_tracks))
        .route("/v1/ingest", get(ws_ingest))
        .route("/v1/predictions", get(get_predictions))
        .route("/v1/predictions/stream", get(ws_stream))
        .route("/v1/vehicles/{id}", get(get_vehicle))
        .route("/v1/status", get(get_status))
        .route("/metrics", get(get_metrics))
        .route("/healthz", get(|| async { "ok" }))
        .route("/readyz", get(readyz))
        .layer(DefaultBodyLimit::max(limit))
        .with_state(state)
}

/// Validates and applies a batch, then hands the due tick jobs to the inference worker (waiting for
/// room: a replay at full speed is slowed down rather than losing ticks).
pub async fn ingest_items(state: &AppState, items: Vec<Value>) -> IngestResponse {
    let arrival = Instant::now();
    let _order = state.seq.lock().await;
    let mut resp = IngestResponse::default();
    let mut jobs = Vec::new();
    {
        let mut sc = state.scene.lock().unwrap();
        for (index, v) in items.into_iter().enumerate() {
            let r = ingest::validate(v, &state.cfg.limits, &state.cfg.lanes)
                .and_then(|u| sc.apply(&u, arrival));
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
                }
                Err(rej) => {
                    state
                        .metrics
                        .track_updates
                        .with_label_values(&[rej.label])
                        .inc();
                    resp.rejected.push(Rejected {
                        index,
                        reason: rej.reason,
                    });
                }
            }
        }
        // ticks are taken once the whole batch is in: a batch may hold several vehicles' histories in
        // any order, and every vehicle it covers must be in the ticks it makes due
        jobs.extend(sc.due_ticks());
        let (stale, skipped) = sc.take_counters();
        state
            .metrics
            .evictions
            .with_label_values(&["stale"])
            .inc_by(stale);
        state.metrics.ticks_skipped.inc_by(skipped);
        state.metrics.tracked_vehicles.set(sc.len() as i64);
    }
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
            state.ready.store(false, Ordering::SeqCst);
            return;
        }
    }
}

/// The wall-clock fallback: while no update arrives, the scene clock follows the wall clock.
pub async fn quiet_clock(state: Arc<AppState>) {
    let period = std::time::Duration::from_millis(100);
    let quiet = std::time::Duration::from_secs_f64(state.cfg.scene.quiet_fallback_s);
    let mut last = Instant::now();
    loop {
        tokio::time::sleep(period).await;
        let now = Instant::now();
        let step = now.duration_since(last).as_secs_f64();
        last = now;
        let _order = state.seq.lock().await;
        let jobs = {
            let mut sc = state.scene.lock().unwrap();
            match sc.clock() {
                Some(c) if sc.last_update_wall.elapsed() >= quiet => {
                    sc.advance_clock(c + step);
                    let jobs = sc.due_ticks();
                    let (stale, skipped) = sc.take_counters();
                    state
                        .metrics
                        .evictions
                        .with_label_values(&["stale"])
                        .inc_by(stale);
                    state.metrics.ticks_skipped.inc_by(skipped);
                    state.metrics.tracked_vehicles.set(sc.len() as i64);
                    jobs
                }
                _ => Vec::new(),
            }
        };
        send_jobs(&state, jobs).await;
    }
}

fn error(status: StatusCode, msg: impl Into<String>) -> Response {
    let body = IngestResponse {
        error: Some(msg.into()),
        ..Default::default()
    };
    (status, Json(body)).into_response()
}

async fn post_tracks(
    State(state): State<Arc<AppState>>,
    headers: HeaderMap,
    body: Bytes,
) -> Response {
    let ctype = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("application/json");
    let ndjson =
        ctype.starts_with("application/x-ndjson") || ctype.starts_with("application/ndjson");
    if !ndjson && !ctype.starts_with("application/json") {
        state
            .metrics
            .track_updates
            .with_label_values(&["malformed"])
            .inc();
        return error(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            format!("content type {ctype:?}: use application/json or application/x-ndjson"),
        );
    }
    let items = match ingest::split_body(&body, ndjson, state.cfg.limits.max_batch) {
        Ok(i) => i,
        Err(e) => {
            state
                .metrics
                .track_updates
                .with_label_values(&["malformed"])
                .inc();
            let status = if e.contains("limit") {
                StatusCode::PAYLOAD_TOO_LARGE
            } else {
                StatusCode::BAD_REQUEST
            };
            return error(status, e);
        }
    };
    let resp = ingest_items(&state, items).await;
    let status = if resp.rejected.is_empty() {
        StatusCode::OK
    } else {
        StatusCode::UNPROCESSABLE_ENTITY
    };
    (status, Json(resp)).into_response()
}

struct ClientGuard(Arc<Metrics>);
impl ClientGuard {
    fn new(m: &Arc<Metrics>) -> ClientGuard {
        m.ws_clients.inc();
        ClientGuard(m.clone())
    }
}
impl Drop for ClientGuard {
    fn drop(&mut self) {
        self.0.ws_clients.dec();
    }
}

async fn ws_ingest(State(state): State<Arc<AppState>>, ws: WebSocketUpgrade) -> Response {
    let max = state.cfg.limits.max_body_bytes;
    ws.max_message_size(max)
        .max_frame_size(max)
        .on_upgrade(move |socket| ingest_socket(state, socket))
}

async fn ingest_socket(state: Arc<AppState>, mut socket: WebSocket) {
    let _guard = ClientGuard::new(&state.metrics);
    while let Some(msg) = socket.recv().await {
        let text = match msg {
            Ok(Message::Text(t)) => t,
            Ok(Message::Close(_)) | Err(_) => break,
            Ok(Message::Binary(_)) => {
                let r = IngestResponse {
                    error: Some("send updates as text messages".into()),
                    ..Default::default()
                };
                let _ = socket
                    .send(Message::Text(serde_json::to_string(&r).unwrap().into()))
                    .await;
                continue;
            }
            Ok(_) => continue,
        };
        let resp = match ingest::split_body(text.as_bytes(), false, state.cfg.limits.max_batch) {
            Ok(items) => ingest_items(&state, items).await,
            Err(e) => {
                state
                    .metrics
                    .track_updates
                    .with_label_values(&["malformed"])
                    .inc();
                IngestResponse {
                    error: Some(e),
                    ..Default::default()
                }
            }
        };
        if socket
            .send(Message::Text(serde_json::to_string(&resp).unwrap().into()))
            .await
            .is_err()
        {
            break;
        }
    }
}

async fn ws_stream(State(state): State<Arc<AppState>>, ws: WebSocketUpgrade) -> Response {
    ws.on_upgrade(move |socket| stream_socket(state, socket))
}

async fn stream_socket(state: Arc<AppState>, mut socket: WebSocket) {
    let _guard = ClientGuard::new(&state.metrics);
    let mut rx = state.stream.subscribe();
    loop {
        tokio::select! {
            msg = rx.recv() => match msg {
                Ok(text) => {
                    if socket.send(Message::Text(text.as_ref().into())).await.is_err() {
                        break;
                    }
                }
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    state.metrics.ws_dropped.inc_by(n);
                }
                Err(broadcast::error::RecvError::Closed) => break,
            },
            incoming = socket.recv() => match incoming {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                _ => {}
            },
        }
    }
}

async fn get_predictions(State(state): State<Arc<AppState>>) -> Response {
    let tick = state.latest.lock().unwrap().tick.clone();
    Json(tick.as_ref().clone()).into_response()
}

async fn get_vehicle(State(state): State<Arc<AppState>>, Path(id): Path<String>) -> Response {
    let track = {
        let sc = state.scene.lock().unwrap();
        sc.vehicle(&id).map(|v| {
            let (first, last) = (v.track.first().copied(), v.track.last().copied());
            json!({
                "samples": v.track.len(),
                "first_t": first.map(|s| s.t),
                "last": last.map(|s| json!({"t": s.t, "x": s.x, "y": s.y, "lane": s.lane})),
                "buffered_s": first.zip(last).map(|(a, b)| b.t - a.t),
                "class": v.class,
                "length": v.length,
            })
        })
    };
    let (prediction, reason) = {
        let l = state.latest.lock().unwrap();
        let p = l.index.get(&id).map(|&i| l.tick.predictions[i].clone());
        let r = l.skipped.get(&id).map(|s| s.as_str());
        (p, r)
    };
    if track.is_none() && prediction.is_none() {
        return error(
            StatusCode::NOT_FOUND,
            format!("vehicle {id:?} is not tracked"),
        );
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
        let sc = state.scene.lock().unwrap();
        (sc.clock(), sc.len(), sc.next_tick())
    };
    let last_tick = state.latest.lock().unwrap().tick.tick;
    let i = &state.iface;
    Json(json!({
        "version": env!("CARGO_PKG_VERSION"),
        "model_version": i.model_version,
        "interface_version": crate::model::INTERFACE_VERSION,
        "clock_s": clock,
        "tracked": tracked,
        "next_tick": next_tick,
        "last_published_tick": last_tick,
        "tick_delay_s": state.cfg.scene.tick_delay_s,
        "uptime_s": state.started.elapsed().as_secs_f64(),
        "interface": {
            "dt_s": i.dt_s, "hist_len": i.hist_len, "fut_len": i.fut_len, "grid_lanes": i.grid_lanes,
            "grid_cells": i.grid_cells, "cell_m": i.cell_m, "half_range_m": i.half_range_m,
            "training_data_sha256": i.training_data_sha256,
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

async fn readyz(State(state): State<Arc<AppState>>) -> Response {
    if state.ready.load(Ordering::SeqCst) {
        (StatusCode::OK, "ready").into_response()
    } else {
        (StatusCode::SERVICE_UNAVAILABLE, "not ready").into_response()
    }
}

/// Creates the shared state (used by `server::start`).
pub fn new_state(
    cfg: Config,
    iface: Interface,
    jobs: mpsc::Sender<TickJob>,
    latest: Shared<Latest>,
    stream: broadcast::Sender<Arc<str>>,
    metrics: Arc<Metrics>,
) -> Arc<AppState> {
    let scene = Arc::new(Mutex::new(Scene::new(&cfg, iface.clone())));
    Arc::new(AppState {
        cfg,
        iface,
        scene,
        seq: tokio::sync::Mutex::new(()),
        jobs,
        latest,
        stream,
        metrics,
        ready: AtomicBool::new(false),
        started: Instant::now(),
    })
}
