//! The OpenAPI 3 document of the daemon's routes, generated from the request and reply types of
//! [`crate::api`] (utoipa), served at `GET /openapi.json` and committed as `docs/openapi.json`
//! (`tests/openapi.rs` fails when the two drift; `deeptrack openapi > docs/openapi.json` rewrites
//! it). Integrators generate clients from it.
//!
//! The functions below document the routes only; the handlers live in `read`, `routes`,
//! `sockets` and `page`. Every whole refusal is a [`crate::api::Refusal`] with its reason code;
//! the codes each status can carry are listed in its description. Refusals any route can give
//! (414, 421, 431 from the request-shape checks; 401 and 403 where a role is needed) are listed on
//! every route.

use std::sync::OnceLock;

use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};

use crate::api::*;
use crate::ingest::{Rejected, WireId, WireUpdate};

/// Bearer tokens (roles ingest, clock, read, metrics); none configured: loopback only, no token.
struct Bearer;

impl Modify for Bearer {
    fn modify(&self, doc: &mut utoipa::openapi::OpenApi) {
        let scheme = HttpBuilder::new()
            .scheme(HttpAuthScheme::Bearer)
            .description(Some(
                "A token of auth.tokens_file or auth.tokens, with the route's role. A browser's \
                 WebSocket may pass it as ?access_token=. A daemon without tokens serves \
                 loopback only and asks for none.",
            ))
            .build();
        let c = doc.components.get_or_insert_with(Default::default);
        c.add_security_scheme("bearer", SecurityScheme::Http(scheme));
    }
}

#[derive(OpenApi)]
#[openapi(
    info(
        title = "deeptrack",
        description = "5 s trajectory predictions for every vehicle on a highway section (DeepTrack, served by tract).",
        license(name = "MIT")
    ),
    paths(
        post_tracks, ws_ingest, get_predictions, ws_stream, get_vehicle, get_status,
        get_quality, get_alerts, reset_mixture, get_map, readyz, healthz, metrics, page, openapi_json
    ),
    components(schemas(WireUpdate, WireId, Rejected)),
    modifiers(&Bearer),
    tags(
        (name = "ingest", description = "Track updates from a roadside tracker"),
        (name = "read", description = "Predictions, vehicles, status and live scores"),
        (name = "operations", description = "Health, readiness, metrics, the map page, this document")
    )
)]
struct Doc;

/// The document, built once.
pub fn document() -> &'static str {
    static DOC: OnceLock<String> = OnceLock::new();
    DOC.get_or_init(|| Doc::openapi().to_pretty_json().expect("serializable") + "\n")
}

pub async fn serve() -> axum::response::Response {
    use axum::response::IntoResponse;
    let h = [(axum::http::header::CONTENT_TYPE, "application/json")];
    (h, document()).into_response()
}

/// One ETSI CPM (TS 103 324 v2.1.1) in UPER.
#[derive(utoipa::ToSchema)]
#[schema(value_type = String, format = Binary)]
#[allow(dead_code)]
struct UperCpm(Vec<u8>);

/// `GET /v1/predictions?format=`.
#[derive(serde::Serialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
#[allow(dead_code)]
enum PredictionsFormat {
    Json,
    Geojson,
}

/// Updates, each checked on its own: a JSON array (or one object) of updates, an SAE J3224 SDSM
/// (JSON, its objects counted as updates), NDJSON (`application/x-ndjson`), or one ETSI CPM in
/// UPER (`application/octet-stream`).
#[utoipa::path(post, path = "/v1/tracks", tag = "ingest", security(("bearer" = ["ingest"])),
    request_body(content(
        (Vec<WireUpdate> = "application/json"),
        (String = "application/x-ndjson"),
        (UperCpm = "application/octet-stream")
    )),
    responses(
        (status = 200, description = "Every update accepted", body = IngestResponse),
        (status = 422, description = "Some updates refused, each with its index, code and reason", body = IngestResponse),
        (status = 400, description = "malformed, too_deep: the body's structure is broken", body = Refusal),
        (status = 401, description = "unauthenticated", body = Refusal),
        (status = 403, description = "forbidden, origin_not_allowed", body = Refusal),
        (status = 408, description = "body_timeout: the body came slower than server.body_read_timeout_s", body = Refusal),
        (status = 413, description = "body_too_large, batch_too_large", body = Refusal),
        (status = 414, description = "uri_too_long", body = Refusal),
        (status = 415, description = "unsupported_media_type, unsupported_encoding", body = Refusal),
        (status = 421, description = "host_not_allowed", body = Refusal),
        (status = 429, description = "rate_limited: the source's update budget is spent", body = Refusal),
        (status = 431, description = "headers_too_large", body = Refusal)
    ))]
#[allow(dead_code)]
fn post_tracks() {}

/// WebSocket: each text message one update or an array (or an SDSM), each binary message one
/// UPER CPM; each answered with an ack (an [`IngestResponse`]).
#[utoipa::path(get, path = "/v1/ingest", tag = "ingest", security(("bearer" = ["ingest"])),
    responses(
        (status = 101, description = "Switching to the WebSocket protocol"),
        (status = 400, description = "malformed: not a WebSocket upgrade", body = Refusal),
        (status = 401, description = "unauthenticated", body = Refusal),
        (status = 403, description = "forbidden, origin_not_allowed", body = Refusal),
        (status = 503, description = "too_many_ws_clients, too_many_ws_per_source", body = Refusal)
    ))]
#[allow(dead_code)]
fn ws_ingest() {}

/// The latest tick: every predicted vehicle, and the tracked ones not predicted with the reason.
#[utoipa::path(get, path = "/v1/predictions", tag = "read", security(("bearer" = ["read"])),
    params(("format" = Option<PredictionsFormat>, Query, description = "json (default) or geojson: a LineString per vehicle in lon/lat")),
    responses(
        (status = 200, description = "The latest tick", body = TickResult),
        (status = 400, description = "bad_format", body = Refusal),
        (status = 401, description = "unauthenticated", body = Refusal),
        (status = 403, description = "forbidden", body = Refusal),
        (status = 409, description = "no_georeference: format=geojson without a georeferenced site map", body = Refusal)
    ))]
#[allow(dead_code)]
fn get_predictions() {}

/// WebSocket, one [`TickResult`] a tick, cut by the query.
#[utoipa::path(get, path = "/v1/predictions/stream", tag = "read", security(("bearer" = ["read"])),
    params(
        ("ids" = Option<String>, Query, description = "Comma-separated vehicle ids to keep"),
        ("y_min" = Option<f64>, Query, description = "Keep vehicles whose y0 is at least this (m)"),
        ("y_max" = Option<f64>, Query, description = "Keep vehicles whose y0 is at most this (m)"),
        ("horizons" = Option<String>, Query, description = "Comma-separated point numbers 1..25 to keep, e.g. 5,10,15,20,25"),
        ("decimals" = Option<u32>, Query, description = "Round numbers to this many decimals"),
        ("predictions_only" = Option<bool>, Query, description = "Leave out the vehicles not predicted"),
        ("access_token" = Option<String>, Query, description = "The bearer token, for clients that cannot set headers")
    ),
    responses(
        (status = 101, description = "Switching to the WebSocket protocol"),
        (status = 400, description = "malformed: a bad filter, or not a WebSocket upgrade", body = Refusal),
        (status = 401, description = "unauthenticated", body = Refusal),
        (status = 403, description = "forbidden, origin_not_allowed", body = Refusal),
        (status = 503, description = "too_many_ws_clients, too_many_ws_per_source, too_many_stream_formats", body = Refusal)
    ))]
#[allow(dead_code)]
fn ws_stream() {}

/// One vehicle's track state and latest prediction, or why it has none.
#[utoipa::path(get, path = "/v1/vehicles/{id}", tag = "read", security(("bearer" = ["read"])),
    params(("id" = String, Path, description = "The vehicle id as published (`source/id` with tokens)")),
    responses(
        (status = 200, description = "The vehicle", body = Vehicle),
        (status = 401, description = "unauthenticated", body = Refusal),
        (status = 403, description = "forbidden", body = Refusal),
        (status = 404, description = "not_found: neither tracked nor predicted", body = Refusal)
    ))]
#[allow(dead_code)]
fn get_vehicle() {}

/// Scene clock, ticks, the model's interface, the latest tick's duration.
#[utoipa::path(get, path = "/v1/status", tag = "read", security(("bearer" = ["read"])),
    responses(
        (status = 200, description = "The daemon's state", body = Status),
        (status = 401, description = "unauthenticated", body = Refusal),
        (status = 403, description = "forbidden", body = Refusal)
    ))]
#[allow(dead_code)]
fn get_status() {}

/// Live self-scores of the window and since start, by model, lane band and speed band; the
/// fallback's state.
#[utoipa::path(get, path = "/v1/quality", tag = "read", security(("bearer" = ["read"])),
    responses(
        (status = 200, description = "The live scores", body = QualityReport),
        (status = 401, description = "unauthenticated", body = Refusal),
        (status = 403, description = "forbidden", body = Refusal)
    ))]
#[allow(dead_code)]
fn get_quality() {}

/// The alerts of the latest tick: conflicts, hard braking, braking waves, zone intrusions and
/// wrong-way vehicles, each with its probability, time to the event and vehicles; active ones
/// (`raised` on their first tick) and those the tick cleared. The same list is in every published
/// tick (`alerts`) and, with MQTT, on `<prefix>/<site>/alerts`.
#[utoipa::path(get, path = "/v1/alerts", tag = "read", security(("bearer" = ["read"])),
    responses(
        (status = 200, description = "The latest tick's alerts", body = AlertsReply),
        (status = 401, description = "unauthenticated", body = Refusal),
        (status = 403, description = "forbidden", body = Refusal)
    ))]
#[allow(dead_code)]
fn get_alerts() {}

/// Forget what the mixture learned (its weights and calibration start over): for experiments.
#[utoipa::path(post, path = "/v1/mixture/reset", tag = "read", security(("bearer" = ["clock"])),
    responses(
        (status = 200, description = "The mixture starts over", body = MixtureReset),
        (status = 401, description = "unauthenticated", body = Refusal),
        (status = 403, description = "forbidden", body = Refusal)
    ))]
#[allow(dead_code)]
fn reset_mixture() {}

/// The lanes the map page draws.
#[utoipa::path(get, path = "/v1/map", tag = "read", security(("bearer" = ["read"])),
    responses(
        (status = 200, description = "Road-frame lanes or the site map's carriageways", body = MapView),
        (status = 401, description = "unauthenticated", body = Refusal),
        (status = 403, description = "forbidden", body = Refusal)
    ))]
#[allow(dead_code)]
fn get_map() {}

/// Readiness: the model is loaded and the inference worker runs, not stuck.
#[utoipa::path(get, path = "/readyz", tag = "operations", security(("bearer" = ["read"])),
    responses(
        (status = 200, description = "Ready", body = Ready),
        (status = 401, description = "unauthenticated", body = Refusal),
        (status = 403, description = "forbidden", body = Refusal),
        (status = 503, description = "worker_not_ready", body = Refusal)
    ))]
#[allow(dead_code)]
fn readyz() {}

/// Liveness (no token): fails once the worker has been dead or stuck for server.unhealthy_after_s.
#[utoipa::path(get, path = "/healthz", tag = "operations",
    responses(
        (status = 200, description = "Alive", body = Healthy),
        (status = 503, description = "worker_dead", body = Refusal)
    ))]
#[allow(dead_code)]
fn healthz() {}

/// Prometheus text exposition.
#[utoipa::path(get, path = "/metrics", tag = "operations", security(("bearer" = ["metrics"])),
    responses(
        (status = 200, description = "Prometheus text format 0.0.4", body = String, content_type = "text/plain"),
        (status = 401, description = "unauthenticated", body = Refusal),
        (status = 403, description = "forbidden", body = Refusal)
    ))]
#[allow(dead_code)]
fn metrics() {}

/// The live map page (no token: it holds no data; it reads the read routes with one).
#[utoipa::path(get, path = "/", tag = "operations",
    responses((status = 200, description = "The page", body = String, content_type = "text/html")))]
#[allow(dead_code)]
fn page() {}

/// This document.
#[utoipa::path(get, path = "/openapi.json", tag = "operations",
    responses((status = 200, description = "OpenAPI 3 document", body = Object)))]
#[allow(dead_code)]
fn openapi_json() {}
