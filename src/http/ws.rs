//! WebSocket transport, on hyper's upgrade and tungstenite's frames instead of axum's `WebSocket`,
//! because what a client can make the daemon hold is decided here:
//!
//! - **Outbound memory per socket is bounded.** Every text message goes out as frames of at most
//!   [`FRAME_BYTES`], each flushed before the next, and tungstenite's write buffer is capped
//!   (`server.ws_max_write_buffer_bytes`). axum's socket has tungstenite copy a whole message into
//!   a write buffer that keeps its capacity (a `Vec` drained, not shrunk), so every stream client
//!   kept one whole tick (1.9 MB at 500 vehicles) for as long as it stayed. A shared tick is sent as
//!   slices of one reference-counted buffer.
//! - **Control frames have a budget** (`server.ws_max_control_per_s`). tungstenite answers every
//!   ping with a pong; a client that pings and never reads made its pongs pile up without bound
//!   (+1.84 GB in about 9 s, measured in issue 18). Over the budget the client is closed (1008) and counted.
//! - **Protocol errors end with their close code**: 1009 for a message or frame over
//!   `limits.max_body_bytes`, 1007 for invalid UTF-8, 1002 for other protocol violations.
//! - Pings every `server.ws_ping_interval_s`; silent for `server.ws_pong_timeout_s`: closed (1001).

use std::time::{Duration, Instant};

use axum::extract::Request;
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::Response;
use bytes::{Bytes, BytesMut};
use futures::{SinkExt, StreamExt};
use hyper::upgrade::OnUpgrade;
use hyper_util::rt::TokioIo;
use tokio_tungstenite::tungstenite::handshake::derive_accept_key;
use tokio_tungstenite::tungstenite::protocol::frame::coding::{Data, OpCode};
use tokio_tungstenite::tungstenite::protocol::frame::Frame;
use tokio_tungstenite::tungstenite::protocol::{CloseFrame, Role, WebSocketConfig};
use tokio_tungstenite::tungstenite::{Error as WsError, Message, Utf8Bytes};
use tokio_tungstenite::WebSocketStream;

use super::bucket::Bucket;
use crate::config::ServerConfig;

/// The largest frame we send; a message over it is fragmented (RFC 6455 §5.4).
pub const FRAME_BYTES: usize = 64 * 1024;

/// An upgraded connection.
pub type Stream = WebSocketStream<TokioIo<hyper::upgrade::Upgraded>>;

/// Why an upgrade request is not one (answered `400 malformed` by the caller).
pub fn check_upgrade(req: &Request) -> Result<(), &'static str> {
    let h = req.headers();
    let has_token = |name: header::HeaderName, token: &str| {
        h.get_all(name).iter().any(|v| {
            v.to_str()
                .is_ok_and(|s| s.split(',').any(|p| p.trim().eq_ignore_ascii_case(token)))
        })
    };
    if req.method() != axum::http::Method::GET {
        return Err("a WebSocket upgrade is a GET request");
    }
    if !has_token(header::CONNECTION, "upgrade") || !has_token(header::UPGRADE, "websocket") {
        return Err(
            "this route needs a WebSocket upgrade (Connection: upgrade, Upgrade: websocket)",
        );
    }
    if h.get(header::SEC_WEBSOCKET_VERSION).map(|v| v.as_bytes()) != Some(b"13") {
        return Err("Sec-WebSocket-Version must be 13");
    }
    if h.get(header::SEC_WEBSOCKET_KEY).is_none() {
        return Err("Sec-WebSocket-Key is missing");
    }
    if req.extensions().get::<OnUpgrade>().is_none() {
        return Err("this connection cannot be upgraded");
    }
    Ok(())
}

/// Answers a checked upgrade request with `101` and runs `handler` on the socket once hyper hands it
/// over. `max_message` bounds a message and a frame the client sends.
pub fn upgrade<F, Fut>(
    mut req: Request,
    cfg: &ServerConfig,
    max_message: usize,
    handler: F,
) -> Response
where
    F: FnOnce(Socket) -> Fut + Send + 'static,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    let key = req
        .headers()
        .get(header::SEC_WEBSOCKET_KEY)
        .map(|k| derive_accept_key(k.as_bytes()))
        .unwrap_or_default();
    let on = req.extensions_mut().remove::<OnUpgrade>();
    let ws_cfg = WebSocketConfig::default()
        .max_message_size(Some(max_message))
        .max_frame_size(Some(max_message))
        .write_buffer_size(0)
        .max_write_buffer_size(cfg.ws_max_write_buffer_bytes);
    let limits = SocketLimits::new(cfg);
    tokio::spawn(async move {
        let Some(on) = on else { return };
        let Ok(io) = on.await else { return };
        let ws =
            WebSocketStream::from_raw_socket(TokioIo::new(io), Role::Server, Some(ws_cfg)).await;
        handler(Socket::new(ws, limits)).await;
    });
    let mut r = Response::new(axum::body::Body::empty());
    *r.status_mut() = StatusCode::SWITCHING_PROTOCOLS;
    let h = r.headers_mut();
    h.insert(header::CONNECTION, HeaderValue::from_static("upgrade"));
    h.insert(header::UPGRADE, HeaderValue::from_static("websocket"));
    if let Ok(v) = HeaderValue::from_str(&key) {
        h.insert(header::SEC_WEBSOCKET_ACCEPT, v);
    }
    r
}

/// The timing and budget rules of one socket (from `[server]`).
#[derive(Debug, Clone, Copy)]
struct SocketLimits {
    ping_every: Duration,
    pong_timeout: Duration,
    send_timeout: Duration,
    control_per_s: f64,
}

impl SocketLimits {
    fn new(cfg: &ServerConfig) -> SocketLimits {
        SocketLimits {
            ping_every: Duration::from_secs_f64(cfg.ws_ping_interval_s),
            pong_timeout: Duration::from_secs_f64(cfg.ws_pong_timeout_s),
            send_timeout: Duration::from_secs_f64(cfg.ws_send_timeout_s),
            control_per_s: cfg.ws_max_control_per_s,
        }
    }
}

/// Why a socket is being dropped by us: the close code to send (none when the socket takes no data)
/// and the `deeptrack_ws_clients_dropped_total{reason}` label.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dismiss {
    pub code: Option<u16>,
    pub label: &'static str,
    pub reason: &'static str,
}

impl Dismiss {
    pub const SEND_TIMEOUT: Dismiss = Dismiss {
        code: None,
        label: "send_timeout",
        reason: "",
    };
    pub const fn close(code: u16, label: &'static str, reason: &'static str) -> Dismiss {
        Dismiss {
            code: Some(code),
            label,
            reason,
        }
    }
}

/// What the client sent.
#[derive(Debug)]
pub enum Incoming {
    Text(Utf8Bytes),
    Binary(Bytes),
    /// The client closed, or the connection failed.
    Gone,
    /// The client broke a rule: drop it.
    Drop(Dismiss),
}

/// A server-side WebSocket with its liveness and control-frame budget.
pub struct Socket {
    ws: Stream,
    limits: SocketLimits,
    ping: tokio::time::Interval,
    last_seen: Instant,
    control: Bucket,
}

impl Socket {
    fn new(ws: Stream, limits: SocketLimits) -> Socket {
        let mut ping = tokio::time::interval_at(
            tokio::time::Instant::now() + limits.ping_every,
            limits.ping_every,
        );
        ping.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        Socket {
            ws,
            limits,
            ping,
            last_seen: Instant::now(),
            control: Bucket::full(limits.control_per_s, 2.0 * limits.control_per_s),
        }
    }

    /// The next data message. Answers control frames (within the budget), pings the client and
    /// notices a dead one. Cancel-safe: every await in it is.
    pub async fn recv(&mut self) -> Incoming {
        loop {
            tokio::select! {
                m = self.ws.next() => {
                    self.last_seen = Instant::now();
                    match m {
                        None | Some(Ok(Message::Close(_))) => return Incoming::Gone,
                        Some(Ok(Message::Text(t))) => return Incoming::Text(t),
                        Some(Ok(Message::Binary(b))) => return Incoming::Binary(b),
                        Some(Ok(Message::Ping(_) | Message::Pong(_))) => {
                            if !self.control.take(1.0) {
                                return Incoming::Drop(Dismiss::close(1008, "control_flood",
                                    "too many control frames (server.ws_max_control_per_s)"));
                            }
                        }
                        Some(Ok(Message::Frame(_))) => {}
                        Some(Err(e)) => return protocol_error(e),
                    }
                }
                _ = self.ping.tick() => {
                    if self.last_seen.elapsed() > self.limits.pong_timeout {
                        return Incoming::Drop(Dismiss::close(1001, "dead_peer", "no answer to pings"));
                    }
                    let ping = self.ws.send(Message::Ping(Bytes::new()));
                    if tokio::time::timeout(self.limits.send_timeout, ping).await.is_err() {
                        return Incoming::Drop(Dismiss::SEND_TIMEOUT);
                    }
                }
            }
        }
    }

    /// Sends one text message made of `parts` (concatenated), in frames of at most [`FRAME_BYTES`],
    /// within `server.ws_send_timeout_s`. A part of a frame's size or more is sent as slices of its
    /// own buffer (no copy); smaller parts are gathered into one frame.
    pub async fn send_text(&mut self, parts: &[Bytes]) -> Result<(), Dismiss> {
        let send = async {
            let mut frames = Frames::default();
            for p in parts {
                for f in frames.push(p) {
                    self.ws.send(Message::Frame(f)).await?;
                }
            }
            for f in frames.finish() {
                self.ws.send(Message::Frame(f)).await?;
            }
            Ok::<(), WsError>(())
        };
        match tokio::time::timeout(self.limits.send_timeout, send).await {
            Ok(Ok(())) => Ok(()),
            Ok(Err(_)) => Err(Dismiss {
                code: None,
                label: "gone",
                reason: "",
            }),
            Err(_) => Err(Dismiss::SEND_TIMEOUT),
        }
    }

    /// Closes with a close frame (best effort, one second) when `d.code` is set.
    pub async fn close(mut self, d: Dismiss) {
        if let Some(code) = d.code {
            let frame = Message::Close(Some(CloseFrame {
                code: code.into(),
                reason: Utf8Bytes::from_static(d.reason),
            }));
            let _ = tokio::time::timeout(Duration::from_secs(1), self.ws.send(frame)).await;
        }
    }

    /// Flushes what tungstenite queued on its own (the reply to the client's close frame).
    pub async fn finish(mut self) {
        let _ = tokio::time::timeout(Duration::from_secs(1), self.ws.flush()).await;
    }
}

fn protocol_error(e: WsError) -> Incoming {
    match e {
        WsError::Capacity(_) => Incoming::Drop(Dismiss::close(
            1009,
            "too_big",
            "message over limits.max_body_bytes",
        )),
        WsError::Utf8(_) => {
            Incoming::Drop(Dismiss::close(1007, "invalid_utf8", "text is not UTF-8"))
        }
        WsError::Protocol(_) => Incoming::Drop(Dismiss::close(
            1002,
            "protocol_error",
            "WebSocket protocol violation",
        )),
        _ => Incoming::Gone,
    }
}

/// Cuts a message into frames: the first `Text`, the rest `Continue`, the last one final.
#[derive(Default)]
struct Frames {
    /// Bytes gathered for the next frame.
    buf: BytesMut,
    /// A full frame's payload not sent yet (it may be the last one).
    pending: Option<Bytes>,
    started: bool,
}

impl Frames {
    fn frame(&mut self, payload: Bytes, last: bool) -> Frame {
        let op = if self.started {
            OpCode::Data(Data::Continue)
        } else {
            OpCode::Data(Data::Text)
        };
        self.started = true;
        Frame::message(payload, op, last)
    }

    /// Adds a part; returns the frames that are now complete (never the last one).
    fn push(&mut self, part: &Bytes) -> Vec<Frame> {
        let mut out = Vec::new();
        let mut rest = part.clone();
        while !rest.is_empty() {
            let payload = if self.buf.is_empty() && rest.len() >= FRAME_BYTES {
                rest.split_to(FRAME_BYTES)
            } else {
                let n = (FRAME_BYTES - self.buf.len()).min(rest.len());
                self.buf.extend_from_slice(&rest.split_to(n));
                if self.buf.len() < FRAME_BYTES {
                    continue;
                }
                self.buf.split().freeze()
            };
            if let Some(p) = self.pending.replace(payload) {
                out.push(self.frame(p, false));
            }
        }
        out
    }

    /// The frames that end the message (an empty text frame for an empty message).
    fn finish(mut self) -> Vec<Frame> {
        let tail = self.buf.split().freeze();
        match self.pending.take() {
            None => vec![self.frame(tail, true)],
            Some(p) if tail.is_empty() => vec![self.frame(p, true)],
            Some(p) => vec![self.frame(p, false), self.frame(tail, true)],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cut(parts: &[&[u8]]) -> Vec<(bool, bool, Vec<u8>)> {
        let mut f = Frames::default();
        let mut out = Vec::new();
        for p in parts {
            out.extend(f.push(&Bytes::copy_from_slice(p)));
        }
        out.extend(f.finish());
        out.into_iter()
            .map(|fr| {
                let h = fr.header();
                let text = h.opcode == OpCode::Data(Data::Text);
                (text, h.is_final, fr.into_payload().to_vec())
            })
            .collect()
    }

    #[test]
    fn messages_are_cut_into_bounded_frames_that_join_to_the_message() {
        let big = vec![b'a'; 3 * FRAME_BYTES + 17];
        let small: Vec<u8> = (0..1000u32).map(|i| b'0' + (i % 10) as u8).collect();
        for parts in [
            vec![&b""[..]],
            vec![&b"{}"[..]],
            vec![&big[..]],
            vec![&small[..], &big[..], &small[..], &b","[..]],
            vec![&big[..FRAME_BYTES]],
            vec![&big[..FRAME_BYTES], &b"x"[..]],
        ] {
            let frames = cut(&parts);
            let joined: Vec<u8> = frames.iter().flat_map(|f| f.2.clone()).collect();
            let whole: Vec<u8> = parts.concat();
            assert_eq!(joined, whole);
            assert!(frames[0].0, "the first frame is a text frame");
            assert!(frames[1..].iter().all(|f| !f.0), "the others continue it");
            assert!(frames.last().unwrap().1, "the last is final");
            assert!(frames[..frames.len() - 1].iter().all(|f| !f.1));
            assert!(frames.iter().all(|f| f.2.len() <= FRAME_BYTES));
            if whole.len() > FRAME_BYTES {
                assert!(frames.len() >= whole.len().div_ceil(FRAME_BYTES));
            }
        }
    }
}
