//! The read routes: the latest tick, one vehicle, status, live quality, metrics, readiness and
//! liveness. Every body is a type of [`crate::api`]; every refusal goes through [`refuse`].

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{Path, Query, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;

use super::routes::{refuse, AppState};
use crate::api;
use crate::sync::lock;

#[derive(serde::Deserialize)]
pub struct PredictionsQuery {
    format: Option<String>,
}

/// The latest tick's shared text: a reader that does not read holds a reference to it, not a copy.
/// `?format=geojson`: the same tick as GeoJSON, made once per tick ([`crate::geojson_out`]).
pub async fn get_predictions(
    State(state): State<Arc<AppState>>,
    Query(q): Query<PredictionsQuery>,
) -> Response {
    match q.format.as_deref() {
        None | Some("json") => {
            // built outside the lock by the first reader of this tick
            let published = lock(&state.latest).published.clone();
            let text = published.text().clone();
            ([(header::CONTENT_TYPE, "application/json")], text).into_response()
        }
        Some("geojson") => {
            let text = georeferenced(&state.cfg.site).then(|| {
                let (tick, cell) = {
                    let l = lock(&state.latest);
                    (l.published.tick.clone(), l.geojson.clone())
                };
                let text = cell.get_or_init(|| {
                    let fc = crate::geojson_out::collection(&tick)?;
                    Some(serde_json::to_vec(&fc).expect("serializable").into())
                });
                text.clone()
            });
            match text.flatten() {
                Some(t) => ([(header::CONTENT_TYPE, "application/geo+json")], t).into_response(),
                None => refuse(
                    &state.metrics,
                    StatusCode::CONFLICT,
                    "no_georeference",
                    "format=geojson needs a georeferenced site map (site.map_file, site.origin_lat_deg, site.origin_lon_deg)",
                ),
            }
        }
        Some(f) => refuse(
            &state.metrics,
            StatusCode::BAD_REQUEST,
            "bad_format",
            format!("format {f:?}: json or geojson"),
        ),
    }
}

fn georeferenced(site: &crate::config::SiteConfig) -> bool {
    !site.map_file.is_empty() && crate::site::Frame::of(site).georeferenced()
}

pub async fn get_vehicle(State(state): State<Arc<AppState>>, Path(id): Path<String>) -> Response {
    let track = {
        let sc = lock(&state.feed.scene);
        sc.vehicle(&id).map(|v| {
            let (first, last) = (v.track.first().copied(), v.track.last().copied());
            api::TrackInfo {
                samples: v.track.len(),
                first_t: first.map(|s| s.t),
                last: last.map(|s| api::SampleInfo {
                    t: s.t,
                    x: s.x,
                    y: s.y,
                    lane: s.lane,
                }),
                buffered_s: first.zip(last).map(|(a, b)| b.t - a.t),
                class: v.class.clone(),
                length: v.length,
                source: v.source.clone(),
            }
        })
    };
    let (prediction, reason) = {
        let l = lock(&state.latest);
        let p = l
            .index
            .get(&id)
            .map(|&i| l.published.tick.predictions[i].clone());
        let r = l.skipped.get(&id).map(|s| s.as_str().to_string());
        (p, r)
    };
    // a vehicle off the site map is tracked with its reason, without a track in the scene
    if track.is_none() && prediction.is_none() && reason.is_none() {
        let why = format!("vehicle {id:?} is not tracked");
        return refuse(&state.metrics, StatusCode::NOT_FOUND, "not_found", why);
    }
    Json(api::Vehicle {
        id,
        tracked: track.is_some() || reason.is_some(),
        track,
        prediction,
        not_predicted_reason: reason,
    })
    .into_response()
}

pub async fn get_status(State(state): State<Arc<AppState>>) -> Response {
    let (clock, tracked, next_tick) = {
        let sc = lock(&state.feed.scene);
        (sc.clock(), sc.len(), sc.next_tick())
    };
    let last_tick = lock(&state.latest).published.tick.tick;
    let i = &state.iface;
    let s = &state.cfg.scene;
    Json(api::Status {
        version: env!("CARGO_PKG_VERSION").into(),
        model_version: i.model_version.clone(),
        interface_version: crate::model::INTERFACE_VERSION.into(),
        clock_s: clock,
        clock_mode: s.clock,
        tracked,
        next_tick,
        last_published_tick: last_tick,
        tick_delay_s: s.tick_delay_s,
        max_lead_s: s.max_lead_s,
        stale_timeout_s: Some(s.stale_timeout_s),
        authenticated: state.auth.required,
        uptime_s: state.started.elapsed().as_secs_f64(),
        interface: i.clone(),
        last_tick_duration_s: lock(&state.latest).duration_s,
        stream_dropped_messages: state.metrics.ws_dropped.get(),
        stream_bytes_per_s_per_source: Some(state.cfg.server.stream_bytes_per_s_per_source),
        stream_bytes_per_s: Some(state.cfg.server.stream_bytes_per_s),
    })
    .into_response()
}

/// The lanes the map page draws: the road frame's lane edges, or the site map's carriageways.
pub async fn get_map(State(state): State<Arc<AppState>>) -> Response {
    let carriageways = state.feed.site().map(|s| {
        let cw = s.carriageways.iter();
        cw.map(|c| api::CarriagewayView {
            name: c.name.clone(),
            lanes: c.lanes.len(),
            edges: (c.edges.iter())
                .map(|&d| c.line.offset(d).into_iter().map(|(e, n)| [e, n]).collect())
                .collect(),
        })
        .collect()
    });
    Json(api::MapView {
        frame: if carriageways.is_some() {
            "site"
        } else {
            "road"
        }
        .into(),
        lane_edges_m: state.cfg.lanes.edges_m.clone(),
        carriageways: carriageways.unwrap_or_default(),
    })
    .into_response()
}

/// The live scores: the sliding window (`quality.window_s`) with breakdowns, the totals since start
/// (with the raw sums, so a client can difference two reads), and the fallback's state.
pub async fn get_quality(State(state): State<Arc<AppState>>) -> Response {
    let report = lock(&state.quality).report(&state.cfg);
    Json(report).into_response()
}

/// The alerts of the latest tick (`crate::alerts`): active ones and those it cleared.
pub async fn get_alerts(State(state): State<Arc<AppState>>) -> Response {
    let tick = lock(&state.latest).published.tick.clone();
    Json(api::AlertsReply {
        tick: tick.tick,
        t0: tick.t0,
        alerts: tick.alerts.clone(),
    })
    .into_response()
}

/// `POST /v1/mixture/reset` (the `clock` role): the mixture forgets what it learned (weights and
/// calibration back to their start), for experiments (`deeptrack replay --fresh`).
pub async fn reset_mixture(State(state): State<Arc<AppState>>) -> Response {
    let mut q = lock(&state.quality);
    let steps = q.mixture.learned.steps;
    q.mixture.reset();
    tracing::info!(steps, "mixture reset");
    Json(api::MixtureReset {
        reset: true,
        steps_forgotten: steps,
    })
    .into_response()
}

pub async fn get_metrics(State(state): State<Arc<AppState>>) -> Response {
    state.metrics.ready.set(i64::from(state.readiness().0));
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

pub async fn readyz(State(state): State<Arc<AppState>>) -> Response {
    if state.readiness().0 {
        (StatusCode::OK, Json(api::Ready { ready: true })).into_response()
    } else {
        let why = "the inference worker is not running or is stuck on a tick";
        refuse(
            &state.metrics,
            StatusCode::SERVICE_UNAVAILABLE,
            "worker_not_ready",
            why,
        )
    }
}

pub async fn healthz(State(state): State<Arc<AppState>>) -> Response {
    if state.healthy() {
        (StatusCode::OK, Json(api::Healthy { ok: true })).into_response()
    } else {
        let why = "inference worker dead or stuck";
        refuse(
            &state.metrics,
            StatusCode::SERVICE_UNAVAILABLE,
            "worker_dead",
            why,
        )
    }
}
