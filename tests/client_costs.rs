//! The second hardening ring against the real daemon on loopback: what one client can make the
//! daemon hold (control-frame floods, readers that never read, HTTP/2 streams with a shut window,
//! idle HTTP/2), who may hold WebSocket slots, revoked tokens, DNS rebinding, the budget of
//! anonymous local clients, the no-clock-yet state, and a JSON answer on every error path.

mod common;

use std::collections::BTreeSet;
use std::time::{Duration, Instant};

use common::*;
use deeptrack::config::Config;
use futures::{SinkExt, StreamExt};
use serde_json::{json, Value};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::protocol::frame::coding::{Data, OpCode};
use tokio_tungstenite::tungstenite::protocol::frame::Frame;
use tokio_tungstenite::tungstenite::Message;

const TRACKER: &str = "tracker-secret-0123456789";
const EVIL: &str = "evil-secret-0123456789ab";
const READER: &str = "reader-secret-0123456789";

fn with_tokens(mut cfg: Config) -> Config {
    cfg.auth.tokens =
        format!("radar:ingest+clock:{TRACKER}; evil:ingest:{EVIL}; tmc:read:{READER}");
    cfg
}

type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<TcpStream>>;

async fn ws(d: &Daemon, path: &str, token: Option<&str>) -> Result<Ws, u16> {
    let mut r = format!("{}{path}", d.ws).into_client_request().unwrap();
    if let Some(t) = token {
        r.headers_mut()
            .insert("authorization", format!("Bearer {t}").parse().unwrap());
    }
    match tokio_tungstenite::connect_async(r).await {
        Ok((s, _)) => Ok(s),
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => Err(r.status().as_u16()),
        Err(e) => panic!("{path}: {e}"),
    }
}

/// Reads until the daemon closes; its close code (None: no close frame).
async fn close_code(s: &mut Ws, within: Duration) -> Option<u16> {
    let deadline = Instant::now() + within;
    while let Ok(Some(m)) = tokio::time::timeout_at(deadline.into(), s.next()).await {
        match m {
            Ok(Message::Close(f)) => return f.map(|f| u16::from(f.code)),
            Ok(_) => continue,
            Err(_) => return None,
        }
    }
    panic!("the daemon did not close the socket within {within:?}");
}

/// A raw HTTP/1 request; status and body (JSON when it parses).
async fn raw(d: &Daemon, request: &str) -> (u16, Value) {
    let mut s = TcpStream::connect(d.addr).await.unwrap();
    s.write_all(request.as_bytes()).await.unwrap();
    let mut buf = Vec::new();
    let _ = tokio::time::timeout(Duration::from_secs(5), s.read_to_end(&mut buf)).await;
    let text = String::from_utf8_lossy(&buf).to_string();
    let status = text
        .split(' ')
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or_else(|| panic!("no status in {text:?}"));
    let body = text.split_once("\r\n\r\n").map_or("", |b| b.1);
    (
        status,
        serde_json::from_str(body).unwrap_or(Value::String(body.into())),
    )
}

async fn metrics(d: &Daemon) -> String {
    metrics_text(&d.base).await
}

fn frame(n: usize, t: f64) -> Value {
    json!((0..n)
        .map(|k| {
            let u = deeptrack::synth::update(k, n, 5, t);
            json!({"id": u.id, "t": u.t, "x": u.x, "y": u.y, "lane": u.lane})
        })
        .collect::<Vec<_>>())
}

/// Posts `secs` of 10 Hz history for `n` vehicles, so that the next tick predicts them.
async fn drive(d: &Daemon, n: usize, secs: f64, token: Option<&str>) {
    let c = reqwest::Client::new();
    for k in 0..=(secs * 10.0) as usize {
        let mut r = c
            .post(format!("{}/v1/tracks", d.base))
            .json(&frame(n, k as f64 * 0.1));
        if let Some(t) = token {
            r = r.bearer_auth(t);
        }
        assert_eq!(r.send().await.unwrap().status(), 200);
    }
}

/// One client pinging as fast as it can is closed (1008) well within a second or two, and counted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_ping_flood_is_closed_within_seconds() {
    let d = start(test_config()).await;
    let mut s = ws(&d, "/v1/ingest", None).await.unwrap();
    let t = Instant::now();
    for _ in 0..200 {
        if s.send(Message::Ping(vec![7u8; 125].into())).await.is_err() {
            break;
        }
    }
    assert_eq!(close_code(&mut s, Duration::from_secs(3)).await, Some(1008));
    assert!(t.elapsed() < Duration::from_secs(3), "{:?}", t.elapsed());
    let m = metrics(&d).await;
    assert_eq!(
        metric(
            &m,
            "deeptrack_ws_clients_dropped_total{reason=\"control_flood\"}"
        ),
        1.0
    );
    // a client that pings now and then is fine
    let mut ok = ws(&d, "/v1/ingest", None).await.unwrap();
    for _ in 0..5 {
        ok.send(Message::Ping(vec![1u8].into())).await.unwrap();
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    ok.send(Message::Text(frame(2, 0.0).to_string().into()))
        .await
        .unwrap();
    loop {
        match ok.next().await.unwrap().unwrap() {
            Message::Text(t) => {
                let v: Value = serde_json::from_str(&t).unwrap();
                assert_eq!(v["accepted"], 2, "{v}");
                break;
            }
            Message::Pong(_) => continue,
            other => panic!("{other:?}"),
        }
    }
}

/// A message over limits.max_body_bytes ends with 1009, invalid UTF-8 with 1007.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn protocol_errors_end_with_their_close_codes() {
    let mut cfg = test_config();
    cfg.limits.max_body_bytes = 4096;
    let d = start(cfg).await;
    let mut s = ws(&d, "/v1/ingest", None).await.unwrap();
    s.send(Message::Text("x".repeat(10_000).into()))
        .await
        .unwrap();
    assert_eq!(close_code(&mut s, Duration::from_secs(3)).await, Some(1009));
    let mut s = ws(&d, "/v1/ingest", None).await.unwrap();
    let bad = Frame::message(vec![b'[', 0xff, 0xfe, b']'], OpCode::Data(Data::Text), true);
    s.send(Message::Frame(bad)).await.unwrap();
    assert_eq!(close_code(&mut s, Duration::from_secs(3)).await, Some(1007));
    let m = metrics(&d).await;
    assert_eq!(
        metric(&m, "deeptrack_ws_clients_dropped_total{reason=\"too_big\"}"),
        1.0
    );
    assert_eq!(
        metric(
            &m,
            "deeptrack_ws_clients_dropped_total{reason=\"invalid_utf8\"}"
        ),
        1.0
    );
}

/// Every error path the daemon or its HTTP stack answers is JSON with a stable code.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_error_path_answers_json_with_a_code() {
    let d = start(test_config()).await;
    let host = format!("Host: {}\r\n", d.addr);
    let long = "a".repeat(9000);
    let many: String = (0..70).map(|i| format!("X-H{i}: v\r\n")).collect();
    let body = "[]";
    let cases: Vec<(String, u16, &str)> = vec![
        (format!("GET /nope HTTP/1.1\r\n{host}Connection: close\r\n\r\n"), 404, "not_found"),
        (format!("DELETE /v1/tracks HTTP/1.1\r\n{host}Connection: close\r\n\r\n"), 405, "method_not_allowed"),
        (format!("GET /v1/status?{long} HTTP/1.1\r\n{host}Connection: close\r\n\r\n"), 414, "uri_too_long"),
        (format!("GET /v1/status HTTP/1.1\r\n{host}{many}Connection: close\r\n\r\n"), 431, "headers_too_large"),
        (
            format!("POST /v1/tracks HTTP/1.1\r\n{host}Content-Type: application/json\r\nContent-Encoding: gzip\r\nContent-Length: 2\r\nConnection: close\r\n\r\n{body}"),
            415,
            "unsupported_encoding",
        ),
        (
            format!("POST /v1/tracks HTTP/1.1\r\n{host}Content-Type: application/json; charset=utf-16\r\nContent-Length: 2\r\nConnection: close\r\n\r\n{body}"),
            415,
            "unsupported_media_type",
        ),
        (format!("GET /v1/predictions/stream HTTP/1.1\r\n{host}Connection: close\r\n\r\n"), 400, "malformed"),
        (format!("GET /v1/predictions/stream?y_min=NaN HTTP/1.1\r\n{host}Connection: close\r\n\r\n"), 400, "malformed"),
        (format!("GET /v1/predictions/stream?bogus=1 HTTP/1.1\r\n{host}Connection: close\r\n\r\n"), 400, "malformed"),
        (format!("GET /v1/vehicles/ghost HTTP/1.1\r\n{host}Connection: close\r\n\r\n"), 404, "not_found"),
    ];
    // what hyper answers on its own, before any handler: the same envelope
    let hundreds: String = (0..120).map(|i| format!("X-H{i}: v\r\n")).collect();
    let huge = format!("X-Big: {}\r\n", "b".repeat(70_000));
    let cases: Vec<(String, u16, &str)> = cases
        .into_iter()
        .chain([
            ("GARBAGE\r\n\r\n".to_string(), 400, "malformed"),
            (
                format!("GET /v1/status HTTP/1.1\r\n{host}{hundreds}\r\n"),
                431,
                "headers_too_large",
            ),
            (
                format!("GET /v1/status HTTP/1.1\r\n{host}{huge}\r\n"),
                431,
                "headers_too_large",
            ),
        ])
        .collect();
    for (request, status, code) in cases {
        let (s, v) = raw(&d, &request).await;
        assert_eq!(
            (s, v["code"].as_str()),
            (status, Some(code)),
            "{v} for {}",
            &request[..40.min(request.len())]
        );
        assert!(v["reason"].as_str().is_some_and(|r| !r.is_empty()), "{v}");
    }
    let (_, v) = raw(
        &d,
        &format!(
            "GET /v1/predictions/stream?y_min=NaN HTTP/1.1\r\n{host}Connection: close\r\n\r\n"
        ),
    )
    .await;
    assert!(
        v["reason"].as_str().unwrap().contains("must be numbers"),
        "{v}"
    );
    let (s, v) = raw(
        &d,
        &format!("GET /healthz HTTP/1.1\r\n{host}Connection: close\r\n\r\n"),
    )
    .await;
    assert_eq!((s, &v), (200, &json!({"ok": true})));
    let m = metrics(&d).await;
    assert_eq!(
        metric(&m, "deeptrack_http_refusals_total{code=\"not_found\"}"),
        2.0
    );
    assert_eq!(
        metric(&m, "deeptrack_http_refusals_total{code=\"uri_too_long\"}"),
        1.0
    );
}

/// A page served under another name that resolves to the daemon (DNS rebinding) is refused, also
/// with its own same-origin `Origin`; the daemon's own names work.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rebinding_host_is_refused() {
    let d = start(test_config()).await;
    let p = d.addr.port();
    let evil = format!("Host: evil.example:{p}\r\nOrigin: http://evil.example:{p}\r\n");
    for request in [
        format!("GET /v1/predictions HTTP/1.1\r\n{evil}Connection: close\r\n\r\n"),
        format!("POST /v1/tracks HTTP/1.1\r\n{evil}Content-Type: application/json\r\nContent-Length: 2\r\nConnection: close\r\n\r\n[]"),
        format!("GET /v1/ingest HTTP/1.1\r\n{evil}Connection: Upgrade\r\nUpgrade: websocket\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n"),
    ] {
        let (s, v) = raw(&d, &request).await;
        assert_eq!((s, v["code"].as_str()), (421, Some("host_not_allowed")), "{v}");
    }
    let own = format!("Host: localhost:{p}\r\nOrigin: http://localhost:{p}\r\n");
    let (s, _) = raw(
        &d,
        &format!("GET /v1/status HTTP/1.1\r\n{own}Connection: close\r\n\r\n"),
    )
    .await;
    assert_eq!(s, 200);
    let (s, _) = raw(
        &d,
        &format!(
            "GET /v1/status HTTP/1.1\r\nHost: {}\r\nConnection: close\r\n\r\n",
            d.addr
        ),
    )
    .await;
    assert_eq!(s, 200);
    // configured names are the daemon's too
    let mut cfg = test_config();
    cfg.auth.allowed_hosts = vec!["rsu-12.example".into()];
    let d2 = start(cfg).await;
    let (s, _) = raw(
        &d2,
        "GET /v1/status HTTP/1.1\r\nHost: rsu-12.example\r\nConnection: close\r\n\r\n",
    )
    .await;
    assert_eq!(s, 200);
}

/// Removing a token from the tokens file closes its open sockets (1008) within the reload interval.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_revoked_token_has_its_sockets_closed() {
    // removed when dropped, whether the test passes or panics
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let file = dir.join("tokens.toml");
    let token = |name: &str, secret: &str, roles: &str| {
        format!("[[token]]\nname = \"{name}\"\ntoken = \"{secret}\"\nroles = [{roles}]\n")
    };
    let radar = token("radar", TRACKER, "\"ingest\", \"clock\"");
    let tmc = token("tmc", READER, "\"read\"");
    std::fs::write(&file, format!("{radar}{tmc}")).unwrap();
    let mut cfg = test_config();
    cfg.auth.tokens_file = file.display().to_string();
    cfg.auth.reload_interval_s = 0.2;
    let d = start(cfg).await;
    let mut ingest = ws(&d, "/v1/ingest", Some(TRACKER)).await.unwrap();
    let mut stream = ws(&d, "/v1/predictions/stream", Some(READER))
        .await
        .unwrap();
    ingest
        .send(Message::Text(frame(2, 0.0).to_string().into()))
        .await
        .unwrap();
    assert!(matches!(ingest.next().await, Some(Ok(Message::Text(_)))));
    // the reader loses its token, the tracker keeps its own
    tokio::time::sleep(Duration::from_millis(1100)).await; // a new mtime on coarse file systems
    std::fs::write(&file, &radar).unwrap();
    let t = Instant::now();
    assert_eq!(
        close_code(&mut stream, Duration::from_secs(3)).await,
        Some(1008)
    );
    assert!(
        t.elapsed() < Duration::from_millis(1500),
        "{:?}",
        t.elapsed()
    );
    ingest
        .send(Message::Text(frame(2, 0.1).to_string().into()))
        .await
        .unwrap();
    match ingest.next().await {
        Some(Ok(Message::Text(a))) => assert!(a.contains("\"accepted\":2"), "{a}"),
        other => panic!("the tracker's socket stays: {other:?}"),
    }
    // now the tracker's token loses the ingest role
    tokio::time::sleep(Duration::from_millis(1100)).await;
    std::fs::write(&file, token("radar", TRACKER, "\"read\"")).unwrap();
    assert_eq!(
        close_code(&mut ingest, Duration::from_secs(3)).await,
        Some(1008)
    );
}

/// An upgrade attempt: the status and, when refused, the code.
async fn upgrade(d: &Daemon, path: &str, token: &str) -> (u16, Option<String>) {
    let r = reqwest::Client::new()
        .get(format!("{}{path}", d.base))
        .bearer_auth(token)
        .header("connection", "upgrade")
        .header("upgrade", "websocket")
        .header("sec-websocket-version", "13")
        .header("sec-websocket-key", "dGhlIHNhbXBsZSBub25jZQ==")
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    let v: Option<Value> = r.json().await.ok();
    (status, v.and_then(|v| v["code"].as_str().map(String::from)))
}

/// Readers cannot take the slots reserved for ingest, and one source holds at most its share.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn readers_cannot_lock_the_tracker_out() {
    const READER2: &str = "reader2-secret-012345678";
    let mut cfg = with_tokens(test_config());
    cfg.auth.tokens.push_str(&format!("; tmc2:read:{READER2}"));
    cfg.server.max_ws_clients = 8;
    cfg.server.ws_reserved_ingest = 2;
    cfg.server.ws_per_source = 5;
    let d = start(cfg).await;
    let mut held = Vec::new();
    for i in 0..5 {
        let path = format!("/v1/predictions/stream?ids=none{i}");
        held.push(ws(&d, &path, Some(READER)).await.unwrap());
    }
    let full = |c: &str| Some(c.to_string());
    let stream = "/v1/predictions/stream";
    assert_eq!(
        upgrade(&d, stream, READER).await,
        (503, full("too_many_ws_per_source"))
    );
    held.push(ws(&d, stream, Some(READER2)).await.unwrap());
    // 6 of 8 taken: no reader gets another, the last 2 are the reserve for ingest
    assert_eq!(
        upgrade(&d, stream, READER2).await,
        (503, full("too_many_ws_clients"))
    );
    let mut tracker = ws(&d, "/v1/ingest", Some(TRACKER))
        .await
        .expect("the reserve");
    held.push(ws(&d, "/v1/ingest", Some(EVIL)).await.unwrap());
    assert_eq!(
        upgrade(&d, "/v1/ingest", EVIL).await,
        (503, full("too_many_ws_clients"))
    );
    tracker
        .send(Message::Text(frame(2, 0.0).to_string().into()))
        .await
        .unwrap();
    match tracker.next().await {
        Some(Ok(Message::Text(a))) => assert!(a.contains("\"accepted\":2"), "{a}"),
        other => panic!("{other:?}"),
    }
    // a slot given back is free again
    drop(held.pop());
    let t = Instant::now();
    loop {
        match upgrade(&d, "/v1/ingest", EVIL).await.0 {
            101 => break,
            503 if t.elapsed() < Duration::from_secs(3) => {
                tokio::time::sleep(Duration::from_millis(50)).await
            }
            s => panic!("status {s}"),
        }
    }
}

/// Without tokens every local client is anonymous, but each connection has its own update budget:
/// a flooding client is refused while another client's updates are all accepted. The flooder holds
/// one WebSocket, so its batches are on one connection by construction (an HTTP client's pool may
/// open a second connection, a new budget, when the first has not gone back to it yet).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flooding_local_client_does_not_spend_the_trackers_budget() {
    let mut cfg = test_config();
    // a burst of 50 that refills at 1 update/s: a loaded machine cannot refill 30 updates between
    // two batches (at 50/s it could, in 0.6 s, and did once under the parallel test load)
    cfg.limits.updates_per_s_per_source = 1.0;
    cfg.limits.update_burst_per_source = 50.0;
    let d = start(cfg).await;
    let (mut flood, _) = tokio_tungstenite::connect_async(format!("{}/v1/ingest", d.ws))
        .await
        .unwrap();
    let mut send = async |body: Value| -> Value {
        flood
            .send(Message::Text(body.to_string().into()))
            .await
            .unwrap();
        match flood.next().await.unwrap().unwrap() {
            Message::Text(t) => serde_json::from_str(&t).unwrap(),
            m => panic!("unexpected {m:?}"),
        }
    };
    let ack = send(frame(40, 0.0)).await;
    assert_eq!(ack["accepted"], 40, "{ack}");
    let ack = send(frame(40, 0.1)).await;
    assert_eq!(
        ack["code"], "rate_limited",
        "the flooder spent its own budget: {ack}"
    );
    // the same vehicles (one namespace without tokens), from the tracker's own connection
    let tracker = reqwest::Client::new();
    let r = post_updates(&tracker, &d.base, &frame(40, 0.2)).await;
    assert_eq!(
        (r.accepted, r.code),
        (40, None),
        "the tracker's connection has its own budget"
    );
    let ack = send(frame(40, 0.3)).await;
    assert_eq!(
        ack["code"], "rate_limited",
        "and the flooder's is still spent: {ack}"
    );
}

/// Before the first update of a clock source, a source without the clock role is held off: it
/// cannot park vehicles at t = 1e9 for ever.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_vehicles_before_the_clock_starts() {
    let d = start(with_tokens(test_config())).await;
    let c = reqwest::Client::new();
    let far: Vec<Value> = (0..100)
        .map(|i| json!({"id": i, "t": 1e9, "x": 5.0, "y": 10.0}))
        .collect();
    let r = c
        .post(format!("{}/v1/tracks", d.base))
        .bearer_auth(EVIL)
        .json(&far)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    let v: deeptrack::api::IngestResponse = r.json().await.unwrap();
    assert_eq!(v.accepted, 0);
    assert_eq!(v.rejected[0].code, "no_clock", "{v:?}");
    let s: deeptrack::api::Status = c
        .get(format!("{}/v1/status", d.base))
        .bearer_auth(READER)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!((s.tracked, s.clock_s), (0, None), "{s:?}");
}

async fn next_tick(s: &mut Ws) -> Value {
    loop {
        match tokio::time::timeout(Duration::from_secs(5), s.next()).await {
            Ok(Some(Ok(Message::Text(t)))) => return serde_json::from_str(&t).unwrap(),
            Ok(Some(Ok(_))) => continue,
            other => panic!("no tick: {other:?}"),
        }
    }
}

/// Stream views: a big tick arrives whole (fragmented into bounded frames), filters cut what they
/// say, and formats beyond `server.max_stream_formats` are refused while held ones are shared.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_views_are_exact_and_formats_are_capped() {
    let mut cfg = test_config();
    cfg.server.max_stream_formats = 1;
    // no wall-clock ticks while the three clients connect one after another: each must see the
    // same first tick
    cfg.scene.quiet_fallback_s = 3600.0;
    let d = start(cfg).await;
    let mut full = ws(&d, "/v1/predictions/stream", None).await.unwrap();
    let mut cut = ws(
        &d,
        "/v1/predictions/stream?y_min=100&y_max=400&horizons=5,25&decimals=1",
        None,
    )
    .await
    .unwrap();
    assert_eq!(
        ws(&d, "/v1/predictions/stream?decimals=2", None)
            .await
            .err(),
        Some(503),
        "a second format is one too many"
    );
    let mut same = ws(
        &d,
        "/v1/predictions/stream?ids=v3,v4&horizons=5,25&decimals=1",
        None,
    )
    .await
    .expect("a held format is shared");
    drive(&d, 300, 3.2, None).await;
    // the first tick that predicts anything, on all three
    let (a, b, c) = loop {
        let (a, b, c) = (
            next_tick(&mut full).await,
            next_tick(&mut cut).await,
            next_tick(&mut same).await,
        );
        assert_eq!(
            (a["tick"].clone(), a["tick"].clone()),
            (b["tick"].clone(), c["tick"].clone())
        );
        if !a["predictions"].as_array().unwrap().is_empty() {
            break (a, b, c);
        }
    };
    let all = a["predictions"].as_array().unwrap();
    assert!(all.len() >= 250, "{}", all.len());
    assert!(
        a.to_string().len() > 4 * 64 * 1024,
        "the full tick spans several frames"
    );
    let want: Vec<&Value> = all
        .iter()
        .filter(|p| (100.0..=400.0).contains(&p["y0"].as_f64().unwrap()))
        .collect();
    let got = b["predictions"].as_array().unwrap();
    assert!(!want.is_empty() && want.len() < all.len());
    assert_eq!(got.len(), want.len());
    for (g, w) in got.iter().zip(&want) {
        assert_eq!(g["id"], w["id"]);
        let pts = g["points"].as_array().unwrap();
        assert_eq!(pts.len(), 2);
        let y = |v: &Value| v.as_f64().unwrap();
        assert_eq!(
            y(&pts[1]["y"]),
            (y(&w["points"][24]["y"]) * 10.0).round() / 10.0
        );
        assert_eq!(
            y(&pts[0]["sigma_x"]),
            (y(&w["points"][4]["sigma_x"]) * 10.0).round() / 10.0
        );
    }
    let ids: Vec<&str> = c["predictions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["id"].as_str().unwrap())
        .collect();
    let mut ids = ids;
    ids.sort();
    assert_eq!(ids, ["v3", "v4"], "{c}");
}

/// HTTP/2 with a flow-control window that never opens: the streams cannot send, and the connection
/// is closed once its oldest response is `server.response_timeout_s` old. An idle HTTP/2
/// connection is closed after `server.header_read_timeout_s`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http2_streams_that_cannot_send_and_idle_http2_are_closed() {
    let mut cfg = test_config();
    cfg.server.body_read_timeout_s = 0.5;
    cfg.server.response_timeout_s = 1.5;
    cfg.server.header_read_timeout_s = 1.0;
    let d = start(cfg).await;
    let open = |window: u32| async move {
        let tcp = TcpStream::connect(d.addr).await.unwrap();
        let (client, conn) = h2::client::Builder::new()
            .initial_window_size(window)
            .handshake::<_, bytes::Bytes>(tcp)
            .await
            .unwrap();
        let t = Instant::now();
        let ended = tokio::spawn(async move {
            let _ = conn.await;
            t.elapsed()
        });
        (client, ended)
    };
    let (client, ended) = open(0).await;
    let mut client = client.ready().await.unwrap();
    let mut pending = Vec::new();
    for _ in 0..16 {
        let req = axum::http::Request::get(format!("http://{}/v1/predictions", d.addr))
            .body(())
            .unwrap();
        let (resp, _) = client.send_request(req, true).unwrap();
        pending.push(resp);
        client = client.ready().await.unwrap();
    }
    let took = tokio::time::timeout(Duration::from_secs(5), ended)
        .await
        .expect("the daemon closes a connection whose streams cannot send")
        .unwrap();
    assert!(took >= Duration::from_millis(1400), "{took:?}");
    drop(pending);
    let (_idle, ended) = open(65_535).await;
    let took = tokio::time::timeout(Duration::from_secs(5), ended)
        .await
        .expect("the daemon closes an idle HTTP/2 connection")
        .unwrap();
    assert!(took >= Duration::from_millis(900), "{took:?}");
    let m = metrics(&d).await;
    let closed = |r: &str| {
        metric(
            &m,
            &format!("deeptrack_connections_closed_total{{reason=\"{r}\"}}"),
        )
    };
    assert!(closed("response_timeout") >= 1.0, "{m}");
    assert!(closed("idle_timeout") >= 1.0);
}

/// An HTTP/1 client that pipelines requests for the whole tick and never reads loses its connection
/// after `server.response_timeout_s`; the daemon keeps answering others meanwhile.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_http1_reader_that_never_reads_is_closed() {
    let mut cfg = test_config();
    cfg.server.body_read_timeout_s = 0.5;
    cfg.server.response_timeout_s = 1.5;
    let d = start(cfg).await;
    drive(&d, 300, 3.6, None).await;
    let mut size = 0;
    for _ in 0..100 {
        let r = reqwest::get(format!("{}/v1/predictions", d.base))
            .await
            .unwrap();
        size = r.bytes().await.unwrap().len();
        if size > 500_000 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(size > 500_000, "{size}");
    let mut slow = Vec::new();
    for _ in 0..5 {
        let sock = tokio::net::TcpSocket::new_v4().unwrap();
        sock.set_recv_buffer_size(4096).unwrap();
        let mut s = sock.connect(d.addr).await.unwrap();
        let one = format!("GET /v1/predictions HTTP/1.1\r\nHost: {}\r\n\r\n", d.addr);
        s.write_all(one.repeat(16).as_bytes()).await.unwrap();
        slow.push(s);
    }
    tokio::time::sleep(Duration::from_millis(700)).await;
    let (s, _) = raw(
        &d,
        &format!(
            "GET /v1/status HTTP/1.1\r\nHost: {}\r\nConnection: close\r\n\r\n",
            d.addr
        ),
    )
    .await;
    assert_eq!(s, 200);
    tokio::time::sleep(Duration::from_millis(2000)).await;
    let m = metrics(&d).await;
    let closed = metric(
        &m,
        "deeptrack_connections_closed_total{reason=\"response_timeout\"}",
    );
    assert_eq!(closed, 5.0, "every slow reader");
    for mut s in slow {
        let mut buf = vec![0u8; 1 << 16];
        let mut total = 0;
        loop {
            match tokio::time::timeout(Duration::from_secs(2), s.read(&mut buf)).await {
                Ok(Ok(0)) | Ok(Err(_)) => break,
                Ok(Ok(n)) => total += n,
                Err(_) => panic!("the connection is still open"),
            }
        }
        assert!(total < 16 * size, "it never got all sixteen answers");
    }
}

/// Without tokens every local client is one source: the stream budget serves the oldest stream
/// first, so the reader connected before a flood of 30 readers keeps every tick, while the flood
/// shares what the budget leaves (counted as skips) instead of what it asks for.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_oldest_reader_keeps_every_tick_while_a_flood_shares_the_rest() {
    let mut cfg = test_config();
    const BUDGET: f64 = 4e6; // bytes/s; a tick of 80 vehicles is about 0.3 MB, 5 a second
    cfg.server.stream_bytes_per_s = BUDGET;
    cfg.server.stream_bytes_per_s_per_source = BUDGET;
    let d = start(cfg).await;
    let mut honest = ws(&d, "/v1/predictions/stream", None).await.unwrap();
    // what the flood got: bytes, and which ticks (a message starts `{"tick":N,`)
    let flood_got = std::sync::Arc::new(std::sync::Mutex::new((0usize, BTreeSet::new())));
    let mut flood = Vec::new();
    for _ in 0..30 {
        let mut s = ws(&d, "/v1/predictions/stream", None).await.unwrap();
        let got = flood_got.clone();
        flood.push(tokio::spawn(async move {
            while let Some(Ok(Message::Text(t))) = s.next().await {
                let g: i64 = t[8..].split(',').next().unwrap().parse().unwrap();
                let mut got = got.lock().unwrap();
                got.0 += t.len();
                got.1.insert(g);
            }
        }));
    }
    let driver = {
        let base = d.base.clone();
        tokio::spawn(async move {
            let c = reqwest::Client::new();
            let t0 = Instant::now();
            for k in 0..80 {
                let at = t0 + Duration::from_millis(100 * k as u64);
                tokio::time::sleep_until(at.into()).await;
                let body = frame(80, k as f64 * 0.1);
                let r = c.post(format!("{base}/v1/tracks")).json(&body).send();
                assert_eq!(r.await.unwrap().status(), 200);
            }
        })
    };
    let (start_at, mut seen, mut honest_bytes) = (Instant::now(), BTreeSet::new(), 0usize);
    while !driver.is_finished() {
        let Ok(Some(Ok(Message::Text(t)))) =
            tokio::time::timeout(Duration::from_secs(2), honest.next()).await
        else {
            continue;
        };
        let g = serde_json::from_str::<Value>(&t).unwrap()["tick"]
            .as_i64()
            .unwrap();
        seen.insert(g);
        honest_bytes += t.len();
    }
    let secs = start_at.elapsed().as_secs_f64();
    let ticks = seen.len();
    assert!(ticks >= 20, "{ticks} ticks in {secs:.1} s");
    let (got, flood_ticks) = flood_got.lock().unwrap().clone();
    // a slow (debug) build may skip ticks for inference; what anyone got, the oldest reader got
    let missed: Vec<_> = flood_ticks.difference(&seen).collect();
    assert!(
        missed.is_empty(),
        "the oldest reader missed ticks {missed:?}"
    );
    let asked = 30 * honest_bytes; // what the flood would have got without the budget
                                   // the budget's bound: its rate, a one-second burst, one message over per tick
    let bound = BUDGET * (secs + 1.0) + (ticks as f64 + 1.0) * (honest_bytes / ticks) as f64;
    assert!(
        (got as f64) < bound && got < asked / 2,
        "the flood got {got} bytes of {asked} asked (bound {bound:.0}) in {secs:.1} s"
    );
    let skips = metric(&metrics(&d).await, "deeptrack_stream_budget_skips_total");
    assert!(skips > 100.0, "skips counted: {skips}");
    for f in flood {
        f.abort();
    }
}

/// A replay paces itself under its source's stream budget (`/v1/status` says what it is): at
/// `--speed max` against a 2 MB/s budget no tick is skipped for it and none is missing. Before the
/// pacing, the same replay missed ticks in 6 runs of 6.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replay_paces_itself_under_its_stream_budget() {
    let mut cfg = test_config();
    cfg.server.stream_bytes_per_s_per_source = 2e6;
    let d = start(cfg).await;
    let r = deeptrack::replay::run(&replay_args(
        &d.base,
        root().join("tests/fixtures/parity_scene.csv"),
    ))
    .await
    .unwrap();
    let skips = metric(&metrics(&d).await, "deeptrack_stream_budget_skips_total");
    assert_eq!((r.n_ticks_missed, skips), (0, 0.0), "{r:?}");
    assert!(r.n_ticks > 100 && r.n_scored > 0, "{r:?}");
}

/// A replay whose stream shares its source's budget with an older reader (a browser on the same
/// host) cannot pace for both, and is told so: the ticks the budget skipped for it are counted in
/// its report and named in its table, never silently missing from its coverage.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replay_behind_an_older_reader_reports_the_ticks_it_missed() {
    let mut cfg = test_config();
    cfg.server.stream_bytes_per_s_per_source = 2e6;
    let d = start(cfg).await;
    let mut older = ws(&d, "/v1/predictions/stream", None).await.unwrap();
    let reader = tokio::spawn(async move { while let Some(Ok(_)) = older.next().await {} });
    let r = deeptrack::replay::run(&replay_args(
        &d.base,
        root().join("tests/fixtures/parity_scene.csv"),
    ))
    .await
    .unwrap();
    reader.abort();
    let skips = metric(&metrics(&d).await, "deeptrack_stream_budget_skips_total");
    assert!(r.n_ticks_missed > 0 && skips > 0.0, "{r:?}");
    assert!(
        r.n_ticks_missed as f64 <= skips,
        "{} > {skips}",
        r.n_ticks_missed
    );
    assert!(r.n_ticks + r.n_ticks_missed > 100, "{r:?}");
    let table = deeptrack::replay::table(&r);
    assert!(
        table.contains(&format!(
            "ticks missing from the stream: {}",
            r.n_ticks_missed
        )),
        "{table}"
    );
}
