//! The two WebSocket routes: `GET /v1/ingest` (updates in, one ack per message out) and
//! `GET /v1/predictions/stream` (one message per tick, cut by the client's filter).
//!
//! What bounds a client here, beside the transport's own rules ([`super::ws`]):
//! - a slot ([`super::slots`]): per source, with a reserve for ingest;
//! - for the stream, a format lease ([`crate::view::Formats`]) and the lag rule: a client more than
//!   `server.stream_max_lag_ticks` behind, or whose message cannot be written within
//!   `server.ws_send_timeout_s`, is dropped and what it lost is counted;
//! - the stream budget ([`super::budget`]): a client it does not admit to a tick skips it, counted;
//! - the token it came with: when a reload removes the token or its role, the socket is closed
//!   (1008, `revoked`) at once.

use std::sync::Arc;

use axum::extract::{Query, Request, State};
use axum::http::StatusCode;
use axum::response::Response;
use axum::Extension;
use bytes::Bytes;
use tokio::sync::broadcast;

use super::auth::{Principal, Roles};
use super::budget::BudgetLease;
use super::conn::Peer;
use super::routes::{refuse, stopped, AppState, IngestResponse};
use super::slots::Slot;
use super::ws::{self, Dismiss, Incoming, Socket};
use crate::ingest::split::BodyError;
use crate::ingest::{cost, cpm_messages, json_messages, Message};
use crate::view::{FormatLease, StreamFilter, StreamQuery};

/// Who a slot is counted against: the token's name, or without tokens the peer's IP address.
fn slot_source(who: &Principal, peer: Option<Peer>) -> String {
    match (who.is_anonymous(), peer) {
        (true, Some(p)) => format!("@{}", p.0.ip()),
        _ => who.name.to_string(),
    }
}

fn open_slot(
    state: &AppState,
    who: &Principal,
    peer: Option<Peer>,
    ingest: bool,
) -> Result<Slot, Response> {
    state
        .ws_slots
        .acquire(&slot_source(who, peer), ingest)
        .map_err(|full| {
            let s = &state.cfg.server;
            refuse(
                &state.metrics,
                StatusCode::SERVICE_UNAVAILABLE,
                full.code(),
                format!(
                    "WebSocket slots taken (server.max_ws_clients = {}, {} reserved for ingest, \
                     server.ws_per_source = {})",
                    s.max_ws_clients, s.ws_reserved_ingest, s.ws_per_source
                ),
            )
        })
}

/// Counts a drop and closes the socket as the drop says.
async fn end(state: &AppState, socket: Socket, d: Dismiss) {
    if d.label != "gone" {
        state
            .metrics
            .ws_clients_dropped
            .with_label_values(&[d.label])
            .inc();
    }
    socket.close(d).await;
}

const REVOKED: Dismiss = Dismiss::close(1008, "revoked", "the token was revoked or lost its role");
const SHUTDOWN: Dismiss = Dismiss::close(1001, "shutdown", "server shutting down");

pub async fn ws_ingest(
    State(state): State<Arc<AppState>>,
    Extension(who): Extension<Principal>,
    peer: Option<Extension<Peer>>,
    req: Request,
) -> Response {
    let peer = peer.map(|p| p.0);
    if let Err(why) = ws::check_upgrade(&req) {
        return refuse(&state.metrics, StatusCode::BAD_REQUEST, "malformed", why);
    }
    let slot = match open_slot(&state, &who, peer, true) {
        Ok(s) => s,
        Err(r) => return r,
    };
    let max = state.cfg.limits.max_body_bytes;
    let cfg = state.cfg.server.clone();
    ws::upgrade(req, &cfg, max, move |socket| {
        ingest_socket(state, who, peer, socket, slot)
    })
}

/// One message's answer: its updates applied, or why the message was refused. A text message is
/// JSON like a POST body; a binary one is a UPER CPM.
async fn ingest_message(
    state: &AppState,
    who: &Principal,
    budget: &str,
    read: Result<Vec<Message>, BodyError>,
) -> IngestResponse {
    let l = &state.cfg.limits;
    let refused = |code: &'static str, reason: String| {
        state.metrics.http_refusals.with_label_values(&[code]).inc();
        IngestResponse::refused(code, reason)
    };
    match read {
        Ok(m) if !state.take_budget(budget, cost(&m)) => refused(
            "rate_limited",
            format!(
                "over {} updates/s for this source",
                l.updates_per_s_per_source
            ),
        ),
        Ok(m) => state.feed.ingest(who.source(), m).await,
        Err(e) => refused(e.code(), e.message()),
    }
}

async fn ingest_socket(
    state: Arc<AppState>,
    who: Principal,
    peer: Option<Peer>,
    mut socket: Socket,
    _slot: Slot,
) {
    let budget = super::routes::budget_key(&who, peer);
    let mut shutdown = state.shutdown.clone();
    let mut changes = state.auth.changes();
    loop {
        let ev = tokio::select! {
            e = socket.recv() => e,
            Ok(()) = changes.changed() => {
                if state.auth.still_holds(&who, Roles::INGEST) {
                    continue;
                }
                Incoming::Drop(REVOKED)
            }
            _ = stopped(&mut shutdown) => Incoming::Drop(SHUTDOWN),
        };
        let resp = match ev {
            Incoming::Text(t) => {
                let read = json_messages(t.as_bytes(), false, &state.cfg.limits);
                ingest_message(&state, &who, &budget, read).await
            }
            Incoming::Binary(b) => {
                let read = cpm_messages(&b, &state.cfg.limits);
                ingest_message(&state, &who, &budget, read).await
            }
            Incoming::Gone => return socket.finish().await,
            Incoming::Drop(d) => return end(&state, socket, d).await,
        };
        let text = Bytes::from(serde_json::to_vec(&resp).expect("json"));
        if let Err(d) = socket.send_text(&[text]).await {
            return end(&state, socket, d).await;
        }
    }
}

pub async fn ws_stream(
    State(state): State<Arc<AppState>>,
    Extension(who): Extension<Principal>,
    peer: Option<Extension<Peer>>,
    req: Request,
) -> Response {
    let m = &state.metrics;
    let q = match Query::<StreamQuery>::try_from_uri(req.uri()) {
        Ok(Query(q)) => q,
        Err(e) => {
            let why = format!("stream query: {}", e.body_text());
            return refuse(m, StatusCode::BAD_REQUEST, "malformed", why);
        }
    };
    let filter = match StreamFilter::parse(&q, state.iface.fut_len) {
        Ok(f) => f,
        Err(e) => return refuse(m, StatusCode::BAD_REQUEST, "malformed", e),
    };
    if let Err(why) = ws::check_upgrade(&req) {
        return refuse(m, StatusCode::BAD_REQUEST, "malformed", why);
    }
    let Some(lease) = state.formats.lease(&filter.format) else {
        let why = format!(
            "{} stream formats (horizons x decimals) are served already (server.max_stream_formats); \
             use one of them or the full format",
            state.cfg.server.max_stream_formats
        );
        return refuse(
            m,
            StatusCode::SERVICE_UNAVAILABLE,
            "too_many_stream_formats",
            why,
        );
    };
    let peer = peer.map(|p| p.0);
    let slot = match open_slot(&state, &who, peer, false) {
        Ok(s) => s,
        Err(r) => return r,
    };
    let budget = state.stream_budget.join(&slot_source(&who, peer));
    let cfg = state.cfg.server.clone();
    ws::upgrade(req, &cfg, 64 * 1024, move |socket| {
        stream_socket(state, who, socket, filter, (slot, lease, budget))
    })
}

/// What a stream client lost when it is dropped: the message in hand and its queue.
fn lost(state: &AppState, rx: &broadcast::Receiver<Arc<crate::view::Published>>, label: &str) {
    let m = &state.metrics;
    m.ws_dropped.inc_by(rx.len() as u64 + 1);
    m.ws_clients_dropped.with_label_values(&[label]).inc();
}

async fn stream_socket(
    state: Arc<AppState>,
    who: Principal,
    mut socket: Socket,
    filter: StreamFilter,
    held: (Slot, FormatLease, BudgetLease),
) {
    let budget = held.2;
    let mut rx = state.stream.subscribe();
    let mut shutdown = state.shutdown.clone();
    let mut changes = state.auth.changes();
    let lag = state.cfg.server.stream_max_lag_ticks;
    const LAGGING: Dismiss = Dismiss::close(1008, "lagging", "too far behind the stream");
    loop {
        let why = tokio::select! {
            msg = rx.recv() => match msg {
                Ok(p) if rx.len() > lag => {
                    // too far behind: drop it before it costs more (its queue is lost, counted)
                    drop(p);
                    lost(&state, &rx, "lagging");
                    return socket.close(LAGGING).await;
                }
                Ok(p) if !budget.admits(p.tick.tick, p.text().len()) => {
                    // not admitted to this tick: skip it before building anything for it
                    state.metrics.stream_budget_skips.inc();
                    continue;
                }
                Ok(p) => {
                    let parts = p.view(&filter);
                    budget.pay(p.tick.tick, parts.iter().map(Bytes::len).sum());
                    match socket.send_text(&parts).await {
                    Ok(()) => continue,
                    Err(d) if d.label == "gone" => return,
                    Err(d) => {
                        lost(&state, &rx, d.label);
                        return socket.close(d).await;
                    }
                    }
                }
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    state.metrics.ws_dropped.inc_by(n.saturating_sub(1));
                    lost(&state, &rx, "lagging");
                    return socket.close(LAGGING).await;
                }
                Err(broadcast::error::RecvError::Closed) => return,
            },
            ev = socket.recv() => match ev {
                Incoming::Text(_) | Incoming::Binary(_) => continue,
                Incoming::Gone => return socket.finish().await,
                Incoming::Drop(d) => d,
            },
            Ok(()) = changes.changed() => {
                if state.auth.still_holds(&who, Roles::READ) {
                    continue;
                }
                REVOKED
            }
            _ = stopped(&mut shutdown) => SHUTDOWN,
        };
        return end(&state, socket, why).await;
    }
}
