//! A hostile or broken client against the real daemon on loopback: it must not stop predictions for
//! the other vehicles, write another source's vehicles, hold connections, or go unnoticed.

mod common;

use std::time::{Duration, Instant};

use common::*;
use deeptrack::config::Config;
use futures::{SinkExt, StreamExt};
use serde_json::{json, Value};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;

const TRACKER: &str = "tracker-secret-0123456789";
const EVIL: &str = "evil-secret-0123456789ab";
const READER: &str = "reader-secret-0123456789";
const SCRAPER: &str = "scraper-secret-012345678";

fn with_tokens(mut cfg: Config) -> Config {
    cfg.auth.tokens = format!(
        "radar:ingest+clock:{TRACKER}; evil:ingest:{EVIL}; tmc:read:{READER}; prom:metrics:{SCRAPER}"
    );
    cfg
}

async fn req(
    d: &Daemon,
    method: &str,
    path: &str,
    token: Option<&str>,
    body: Option<String>,
) -> (u16, Value) {
    let c = reqwest::Client::new();
    let url = format!("{}{path}", d.base);
    let mut r = match method {
        "POST" => c
            .post(url)
            .header("content-type", "application/json")
            .body(body.unwrap_or_default()),
        _ => c.get(url),
    };
    if let Some(t) = token {
        r = r.bearer_auth(t);
    }
    let r = r.send().await.unwrap();
    let status = r.status().as_u16();
    let text = r.text().await.unwrap();
    (
        status,
        serde_json::from_str(&text).unwrap_or(Value::String(text)),
    )
}

async fn metrics_text(d: &Daemon, token: Option<&str>) -> String {
    match req(d, "GET", "/metrics", token, None).await {
        (200, Value::String(s)) => s,
        other => panic!("metrics: {other:?}"),
    }
}

/// One 10 Hz frame of `n` synthetic vehicles at `t` (offset `base`), as JSON.
fn frame(n: usize, t: f64, base: f64) -> Vec<Value> {
    (0..n)
        .map(|k| {
            let u = deeptrack::synth::update(k, n, 5, t);
            json!({"id": u.id, "t": u.t + base, "x": u.x, "y": u.y, "lane": u.lane})
        })
        .collect()
}

async fn settle(d: &Daemon, token: Option<&str>) -> Value {
    for _ in 0..300 {
        let (_, s) = req(d, "GET", "/v1/status", token, None).await;
        if s["next_tick"].as_i64().map(|n| n - 1) == s["last_published_tick"].as_i64() {
            return req(d, "GET", "/v1/predictions", token, None).await.1;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    panic!("ticks did not settle");
}

/// The road's tracker (clock role) streams 8 vehicles for 4 s; a second source with an ingest token
/// throws every clock attack at it in between. Every real vehicle is predicted at the end.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clock_attacks_from_another_source_do_not_stop_predictions() {
    let d = start(with_tokens(test_config())).await;
    let base = 1000.0;
    for k in 0..=40 {
        let t = k as f64 * 0.1;
        let (s, r) = req(
            &d,
            "POST",
            "/v1/tracks",
            Some(TRACKER),
            Some(json!(frame(8, t, base)).to_string()),
        )
        .await;
        assert_eq!(s, 200, "{r}");
        let c = base + t;
        let attack = json!([
            {"id": "a", "t": 1e300, "x": 5.0, "y": 1.0},
            {"id": "a", "t": -1e300, "x": 5.0, "y": 1.0},
            {"id": "a", "t": c + 3599.0, "x": 5.0, "y": 1.0},
            {"id": "b0", "t": c + 4.9, "x": 5.0, "y": 1.0},
            {"id": "b1", "t": c + 4.9, "x": 5.0, "y": 1.0},
            {"id": "b2", "t": c + 4.9, "x": 5.0, "y": 1.0},
            {"id": "b3", "t": c + 4.9, "x": 5.0, "y": 1.0},
            {"id": "b4", "t": c + 4.9, "x": 5.0, "y": 1.0},
            {"id": "b5", "t": c + 4.9, "x": 5.0, "y": 1.0},
            {"id": "b6", "t": c + 4.9, "x": 5.0, "y": 1.0},
            {"id": "b7", "t": c + 4.9, "x": 5.0, "y": 1.0},
            {"id": "b8", "t": c + 4.9, "x": 5.0, "y": 1.0},
            {"id": "b9", "t": c + 4.9, "x": 5.0, "y": 1.0},
            // a real id: it lands in the attacker's own namespace
            {"id": "v3", "t": c + 0.05, "x": 5.0, "y": 9999.0},
        ]);
        let (s, _) = req(
            &d,
            "POST",
            "/v1/tracks",
            Some(EVIL),
            Some(attack.to_string()),
        )
        .await;
        assert_eq!(s, 422);
    }
    let tick = settle(&d, Some(READER)).await;
    assert!(
        (tick["t0"].as_f64().unwrap() - (base + 3.8)).abs() < 1e-6,
        "{}",
        tick["t0"]
    );
    let preds = tick["predictions"].as_array().unwrap();
    for k in 0..8 {
        let id = format!("radar/v{k}");
        let p = preds
            .iter()
            .find(|p| p["id"] == id.as_str())
            .unwrap_or_else(|| panic!("{id} not predicted"));
        let u = deeptrack::synth::update(k, 8, 5, 3.8);
        assert!(
            (p["y0"].as_f64().unwrap() - u.y).abs() < 1e-6,
            "{id} was not moved by the attacker"
        );
    }
    let (_, st) = req(&d, "GET", "/v1/status", Some(READER), None).await;
    assert!(
        (st["clock_s"].as_f64().unwrap() - (base + 4.0)).abs() < 1e-9,
        "{st}"
    );
    let m = metrics_text(&d, Some(SCRAPER)).await;
    assert!(
        metric(
            &m,
            "deeptrack_track_updates_total{result=\"out_of_bounds\"}"
        ) >= 82.0
    );
    assert!(metric(&m, "deeptrack_track_updates_total{result=\"time_ahead\"}") >= 41.0);
    assert_eq!(metric(&m, "deeptrack_ticks_skipped_total"), 0.0);
    assert_eq!(
        metric(&m, "deeptrack_evictions_total{reason=\"stale\"}"),
        0.0,
        "no real vehicle evicted"
    );
}

/// Without tokens (loopback): one absurd first update, then the road; one runaway vehicle among the
/// road's vehicles. The clock follows the road.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_absurd_first_update_and_a_runaway_vehicle_are_outvoted() {
    let d = start(test_config()).await;
    let (s, _) = req(
        &d,
        "POST",
        "/v1/tracks",
        None,
        Some(json!([{"id": "x", "t": 1e9, "x": 5.0, "y": 1.0}]).to_string()),
    )
    .await;
    assert_eq!(s, 200);
    for k in 0..=40 {
        let t = k as f64 * 0.1;
        let mut f = frame(6, t, 12.0);
        f.push(json!({"id": "runaway", "t": 12.0 + t + 4.5, "x": 9.0, "y": 50.0 + 40.0 * t}));
        let (s, ack) = req(&d, "POST", "/v1/tracks", None, Some(json!(f).to_string())).await;
        assert!(s == 200 || s == 422, "{s} {ack}");
        // two road vehicles refused at 1e9's window are enough to move the scene to the road's
        // time (the rest of that batch is taken); from then on every road vehicle is taken
        let road_refused = ack["rejected"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|r| r["index"].as_u64().unwrap() < 6)
            .count();
        assert_eq!(road_refused, if k == 0 { 2 } else { 0 }, "post {k}: {ack}");
    }
    let tick = settle(&d, None).await;
    assert!(
        (tick["t0"].as_f64().unwrap() - 15.8).abs() < 1e-6,
        "{}",
        tick["t0"]
    );
    assert!(
        tick["predictions"].as_array().unwrap().len() >= 6,
        "{}",
        tick["not_predicted"]
    );
    let m = metrics_text(&d, None).await;
    assert_eq!(metric(&m, "deeptrack_clock_reanchors_total"), 1.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_route_but_healthz_needs_the_right_token() {
    let mut cfg = with_tokens(test_config());
    cfg.auth.allowed_origins = vec!["https://tmc.example".into()];
    let d = start(cfg).await;
    for path in [
        "/v1/predictions",
        "/v1/status",
        "/v1/vehicles/radar/1",
        "/readyz",
        "/metrics",
    ] {
        let (s, r) = req(&d, "GET", path, None, None).await;
        assert_eq!(
            (s, r["code"].as_str()),
            (401, Some("unauthenticated")),
            "{path}: {r}"
        );
        let (s, _) = req(&d, "GET", path, Some("wrong-token-0123456789"), None).await;
        assert_eq!(s, 401, "{path}");
        let (s, r) = req(&d, "GET", path, Some(TRACKER), None).await;
        assert_eq!((s, r["code"].as_str()), (403, Some("forbidden")), "{path}");
    }
    let body = json!([{"id": 1, "t": 1.0, "x": 5.0, "y": 10.0}]).to_string();
    assert_eq!(
        req(&d, "POST", "/v1/tracks", None, Some(body.clone()))
            .await
            .0,
        401
    );
    assert_eq!(
        req(&d, "POST", "/v1/tracks", Some(READER), Some(body.clone()))
            .await
            .0,
        403
    );
    assert_eq!(req(&d, "GET", "/healthz", None, None).await.0, 200);
    assert_eq!(req(&d, "GET", "/metrics", Some(SCRAPER), None).await.0, 200);
    assert_eq!(req(&d, "GET", "/readyz", Some(READER), None).await.0, 200);
    // two sources write vehicle 1: two vehicles
    assert_eq!(
        req(&d, "POST", "/v1/tracks", Some(TRACKER), Some(body))
            .await
            .0,
        200
    );
    let other = json!([{"id": 1, "t": 1.05, "x": 9.0, "y": 500.0}]).to_string();
    assert_eq!(
        req(&d, "POST", "/v1/tracks", Some(EVIL), Some(other))
            .await
            .0,
        200
    );
    let (s, v) = req(&d, "GET", "/v1/vehicles/radar/1", Some(READER), None).await;
    assert_eq!(
        (s, v["track"]["last"]["y"].as_f64()),
        (200, Some(10.0)),
        "{v}"
    );
    let (_, v) = req(&d, "GET", "/v1/vehicles/evil/1", Some(READER), None).await;
    assert_eq!(v["track"]["last"]["y"].as_f64(), Some(500.0));
    // a web page on another origin cannot use even a valid token's session
    let r = reqwest::Client::new()
        .get(format!("{}/v1/predictions", d.base))
        .bearer_auth(READER)
        .header("origin", "https://evil.example")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 403);
    let r = reqwest::Client::new()
        .get(format!("{}/v1/predictions", d.base))
        .bearer_auth(READER)
        .header("origin", "https://tmc.example")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    // WebSocket: no token refused; the query token of a browser works
    let url = format!("ws://{}/v1/predictions/stream", d.addr);
    match tokio_tungstenite::connect_async(url.as_str()).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => assert_eq!(r.status().as_u16(), 401),
        other => panic!("stream without a token: {other:?}"),
    }
    let (ws, _) = tokio_tungstenite::connect_async(format!("{url}?access_token={READER}"))
        .await
        .expect("query token");
    drop(ws);
    let m = metrics_text(&d, Some(SCRAPER)).await;
    assert!(
        metric(
            &m,
            "deeptrack_http_refusals_total{code=\"unauthenticated\"}"
        ) >= 12.0
    );
    assert!(
        metric(
            &m,
            "deeptrack_http_refusals_total{code=\"origin_not_allowed\"}"
        ) >= 1.0
    );
}

fn self_signed(dir: &std::path::Path, tag: &str) -> (String, String, Vec<u8>) {
    let ck = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let (cert, key) = (
        dir.join(format!("{tag}.crt")),
        dir.join(format!("{tag}.key")),
    );
    std::fs::write(&cert, ck.cert.pem()).unwrap();
    std::fs::write(&key, ck.signing_key.serialize_pem()).unwrap();
    (
        cert.to_string_lossy().into(),
        key.to_string_lossy().into(),
        ck.cert.der().to_vec(),
    )
}

async fn https_get(addr: std::net::SocketAddr, der: &[u8], path: &str) -> std::io::Result<String> {
    use tokio_rustls::rustls;
    let mut roots = rustls::RootCertStore::empty();
    roots.add(der.to_vec().into()).unwrap();
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    let cfg = rustls::ClientConfig::builder_with_provider(provider.into())
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots)
        .with_no_client_auth();
    let tcp = TcpStream::connect(addr).await?;
    let name = rustls::pki_types::ServerName::try_from("localhost").unwrap();
    let mut tls = tokio_rustls::TlsConnector::from(std::sync::Arc::new(cfg))
        .connect(name, tcp)
        .await?;
    tls.write_all(
        format!("GET {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n").as_bytes(),
    )
    .await?;
    let mut out = String::new();
    tls.read_to_string(&mut out).await?;
    Ok(out)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_with_a_self_signed_certificate_and_its_reload() {
    // removed when dropped, whether the test passes or panics
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let (cert, key, der1) = self_signed(dir, "a");
    let mut cfg = test_config();
    cfg.tls.cert_file = cert.clone();
    cfg.tls.key_file = key.clone();
    cfg.auth.reload_interval_s = 0.2;
    let d = start(cfg).await;
    let r = https_get(d.addr, &der1, "/healthz").await.unwrap();
    assert!(r.starts_with("HTTP/1.1 200"), "{r}");
    // plain HTTP to the TLS port gets nothing served
    assert!(reqwest::get(format!("http://{}/healthz", d.addr))
        .await
        .is_err());
    // a renewed certificate is picked up without a restart
    let (_, _, der2) = {
        let ck = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
        tokio::time::sleep(Duration::from_millis(1100)).await; // a newer mtime
        std::fs::write(&key, ck.signing_key.serialize_pem()).unwrap();
        std::fs::write(&cert, ck.cert.pem()).unwrap();
        (0, 0, ck.cert.der().to_vec())
    };
    let t0 = Instant::now();
    loop {
        if let Ok(r) = https_get(d.addr, &der2, "/healthz").await {
            assert!(r.starts_with("HTTP/1.1 200"));
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "new certificate not served"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(
        https_get(d.addr, &der1, "/healthz").await.is_err(),
        "old one retired"
    );
}

/// Slowloris and idle connections far past the cap: they are cut after the header timeout, evict
/// one another at the cap, and a real client still gets through.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_and_slow_connections_cannot_lock_clients_out() {
    let mut cfg = test_config();
    cfg.server.max_connections = 32;
    // long enough that 300 connects on a loaded machine all land before the first one times out
    cfg.server.header_read_timeout_s = 2.0;
    let d = start(cfg).await;
    let mut held = Vec::new();
    for k in 0..300 {
        let mut s = TcpStream::connect(d.addr).await.unwrap();
        if k % 2 == 0 {
            s.write_all(b"GET /healthz HTTP/1.1\r\nHo").await.unwrap(); // slowloris
        }
        held.push(s);
    }
    for _ in 0..5 {
        let (s, _) = req(&d, "GET", "/healthz", None, None).await;
        assert_eq!(s, 200);
    }
    let m = metrics_text(&d, None).await;
    assert!(metric(&m, "deeptrack_connections") <= 32.0);
    assert!(
        metric(
            &m,
            "deeptrack_connections_closed_total{reason=\"evicted_idle\"}"
        ) >= 268.0
    );
    // the survivors are closed by the header timeout: every held socket reads EOF
    tokio::time::sleep(Duration::from_millis(2400)).await;
    for s in held.iter_mut() {
        let mut buf = [0u8; 64];
        // EOF or a reset: either is the daemon closing it; a timeout is a socket left hanging
        let n = match tokio::time::timeout(Duration::from_secs(2), s.read(&mut buf))
            .await
            .expect("closed by the daemon, not left hanging")
        {
            Ok(n) => n,
            Err(e) => {
                assert_eq!(e.kind(), std::io::ErrorKind::ConnectionReset, "{e}");
                0
            }
        };
        assert!(
            n == 0 || buf.starts_with(b"HTTP/1.1 408"),
            "{:?}",
            String::from_utf8_lossy(&buf[..n])
        );
    }
    // an idle keep-alive connection is closed too
    let mut s = TcpStream::connect(d.addr).await.unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\n\r\n")
        .await
        .unwrap();
    let mut buf = vec![0u8; 4096];
    let n = s.read(&mut buf).await.unwrap();
    assert!(buf[..n].starts_with(b"HTTP/1.1 200"));
    let n = tokio::time::timeout(Duration::from_secs(4), s.read(&mut buf))
        .await
        .expect("idle cut")
        .unwrap();
    assert_eq!(n, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_bodies_deep_nesting_media_types_and_rate_limits() {
    let mut cfg = test_config();
    cfg.server.body_read_timeout_s = 0.5;
    cfg.limits.updates_per_s_per_source = 1.0; // a slow machine must not refill the 10 updates between the posts
    cfg.limits.update_burst_per_source = 20.0;
    let d = start(cfg).await;
    // a body that never completes: 408, JSON
    let mut s = TcpStream::connect(d.addr).await.unwrap();
    s.write_all(b"POST /v1/tracks HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n[{\"id\"")
        .await
        .unwrap();
    let mut buf = vec![0u8; 4096];
    let n = tokio::time::timeout(Duration::from_secs(3), s.read(&mut buf))
        .await
        .unwrap()
        .unwrap();
    let text = String::from_utf8_lossy(&buf[..n]);
    assert!(
        text.starts_with("HTTP/1.1 408") && text.contains("\"code\":\"body_timeout\""),
        "{text}"
    );
    // media types are case-insensitive
    let r = reqwest::Client::new()
        .post(format!("{}/v1/tracks", d.base))
        .header("content-type", "APPLICATION/JSON; charset=UTF-8")
        .body(json!([{"id": 1, "t": 1.0, "x": 5.0, "y": 1.0}]).to_string())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    // deep nesting: 400 with its code
    let deep = "[".repeat(100_000) + &"]".repeat(100_000);
    let (s, r) = req(&d, "POST", "/v1/tracks", None, Some(deep)).await;
    assert_eq!((s, r["code"].as_str()), (400, Some("too_deep")), "{r}");
    // 20 updates of burst, then 429 (without tokens the budget is the connection's: one client)
    let batch = |t0: f64| {
        json!((0..10)
            .map(|k| json!({"id": format!("r{k}"), "t": t0, "x": 5.0, "y": k as f64}))
            .collect::<Vec<_>>())
    };
    // one connection for all three, so all three spend one budget (a pooled client may open another)
    let mut one = TcpStream::connect(d.addr).await.unwrap();
    for t in [1.1, 1.2] {
        let (s, r) = post_on(&mut one, "/v1/tracks", &batch(t)).await;
        assert_eq!(s, 200, "{r}");
    }
    let (s, r) = post_on(&mut one, "/v1/tracks", &batch(1.3)).await;
    assert_eq!((s, r["code"].as_str()), (429, Some("rate_limited")), "{r}");
    let m = metrics_text(&d, None).await;
    assert_eq!(
        metric(&m, "deeptrack_http_refusals_total{code=\"rate_limited\"}"),
        1.0
    );
    assert_eq!(
        metric(&m, "deeptrack_http_refusals_total{code=\"body_timeout\"}"),
        1.0
    );
}

/// One HTTP/1.1 POST on a kept-alive connection, and the reply's status and JSON body.
async fn post_on(s: &mut TcpStream, path: &str, body: &Value) -> (u16, Value) {
    let body = body.to_string();
    let head = format!(
        "POST {path} HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    s.write_all((head + &body).as_bytes()).await.unwrap();
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    loop {
        let n = tokio::time::timeout(Duration::from_secs(10), s.read(&mut chunk))
            .await
            .expect("a reply within 10 s")
            .unwrap();
        assert!(n > 0, "the daemon closed the connection");
        buf.extend_from_slice(&chunk[..n]);
        let Some(end) = buf.windows(4).position(|w| w == b"\r\n\r\n") else {
            continue;
        };
        let head = String::from_utf8_lossy(&buf[..end]).to_ascii_lowercase();
        let len: usize = head
            .lines()
            .find_map(|l| l.strip_prefix("content-length:"))
            .map(|v| v.trim().parse().unwrap())
            .expect("a content-length");
        if buf.len() >= end + 4 + len {
            let status = head[9..12].parse().unwrap();
            return (
                status,
                serde_json::from_slice(&buf[end + 4..end + 4 + len]).unwrap(),
            );
        }
    }
}

/// A stream client that reads nothing, on a socket with a tiny receive buffer.
async fn stuck_client(addr: std::net::SocketAddr) -> impl Send {
    let sock = tokio::net::TcpSocket::new_v4().unwrap();
    sock.set_recv_buffer_size(4096).unwrap();
    let tcp = sock.connect(addr).await.unwrap();
    let req = format!("ws://{addr}/v1/predictions/stream")
        .into_client_request()
        .unwrap();
    let (ws, _) = tokio_tungstenite::client_async(req, tcp).await.unwrap();
    ws
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stuck_stream_clients_are_dropped_and_their_losses_counted() {
    let mut cfg = test_config();
    cfg.server.ws_send_timeout_s = 0.3;
    let d = start(cfg).await;
    let stuck: Vec<_> = futures::future::join_all((0..3).map(|_| stuck_client(d.addr))).await;
    let (mut good, _) =
        tokio_tungstenite::connect_async(format!("ws://{}/v1/predictions/stream", d.addr))
            .await
            .unwrap();
    let reader = tokio::spawn(async move {
        let mut ticks = Vec::new();
        // the last tick the data makes due: t = 6.0 s, tick delay 0.1 s
        while let Ok(Some(Ok(m))) = tokio::time::timeout(Duration::from_secs(20), good.next()).await
        {
            if let Message::Text(t) = m {
                let v: Value = serde_json::from_str(&t).unwrap();
                ticks.push(v["tick"].as_i64().unwrap());
                if ticks.last() == Some(&29) {
                    break;
                }
            }
        }
        ticks
    });
    for k in 0..=60 {
        let (s, _) = req(
            &d,
            "POST",
            "/v1/tracks",
            None,
            Some(json!(frame(300, k as f64 * 0.1, 0.0)).to_string()),
        )
        .await;
        assert_eq!(s, 200);
    }
    let ticks = reader.await.unwrap();
    let want: Vec<i64> = (ticks[0]..=ticks[0] + ticks.len() as i64 - 1).collect();
    assert_eq!(ticks, want, "the reading client lost nothing");
    assert_eq!(ticks.last(), Some(&29), "{ticks:?}");
    assert!(ticks.len() >= 20, "{} ticks", ticks.len());
    let m = metrics_text(&d, None).await;
    let dropped = metric(
        &m,
        "deeptrack_ws_clients_dropped_total{reason=\"send_timeout\"}",
    ) + metric(&m, "deeptrack_ws_clients_dropped_total{reason=\"lagging\"}");
    assert_eq!(dropped, 3.0, "{m}");
    assert!(metric(&m, "deeptrack_ws_dropped_messages_total") >= 3.0);
    // (test_config's stream budgets do not bind: a skip would be the budget's, not a loss)
    assert_eq!(metric(&m, "deeptrack_stream_budget_skips_total"), 0.0);
    // the reader has gone (the daemon notices its close on its next read or write); the stuck
    // clients are gone too, though the test still holds their sockets
    let until = Instant::now() + Duration::from_secs(5);
    let mut clients = metric(&m, "deeptrack_ws_clients");
    while clients > 0.0 && Instant::now() < until {
        tokio::time::sleep(Duration::from_millis(50)).await;
        clients = metric(&metrics_text(&d, None).await, "deeptrack_ws_clients");
    }
    assert_eq!(clients, 0.0);
    drop(stuck);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_closes_websockets_with_a_close_frame() {
    let mut d = start(test_config()).await;
    let (mut ws, _) =
        tokio_tungstenite::connect_async(format!("ws://{}/v1/predictions/stream", d.addr))
            .await
            .unwrap();
    d.stop.take().unwrap().send(()).unwrap();
    let m = tokio::time::timeout(Duration::from_secs(5), ws.next())
        .await
        .unwrap();
    match m {
        Some(Ok(Message::Close(Some(f)))) => assert_eq!(u16::from(f.code), 1001),
        other => panic!("expected a close frame, got {other:?}"),
    }
    tokio::time::timeout(Duration::from_secs(10), &mut d.handle)
        .await
        .expect("drained")
        .unwrap()
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_used_port_is_reported_before_the_model_loads() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let mut cfg = test_config();
    cfg.listen = taken.local_addr().unwrap().to_string();
    cfg.model = "models/does-not-exist.onnx".into();
    let e = deeptrack::server::start(cfg, std::future::pending())
        .await
        .err()
        .unwrap();
    assert!(format!("{e:#}").contains("binding"), "{e:#}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_tokens_the_daemon_binds_loopback_only() {
    let mut cfg = test_config();
    cfg.listen = "0.0.0.0:0".into();
    let d = start(cfg).await;
    assert!(d.addr.ip().is_loopback(), "{}", d.addr);
    let mut cfg = with_tokens(test_config());
    cfg.listen = "0.0.0.0:0".into();
    let d = start(cfg).await;
    assert!(d.addr.ip().is_unspecified(), "{}", d.addr);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_clients_are_capped() {
    let mut cfg = test_config();
    cfg.server.max_ws_clients = 2;
    cfg.server.ws_reserved_ingest = 0; // the reserve has its own test (client_costs.rs)
    let d = start(cfg).await;
    let url = format!("ws://{}/v1/predictions/stream", d.addr);
    let a = tokio_tungstenite::connect_async(url.as_str())
        .await
        .unwrap();
    let b = tokio_tungstenite::connect_async(url.as_str())
        .await
        .unwrap();
    match tokio_tungstenite::connect_async(url.as_str()).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => assert_eq!(r.status().as_u16(), 503),
        other => panic!("third client: {other:?}"),
    }
    drop((a, b));
    // axum's own refusals are JSON with a code too: a plain GET on a WebSocket route, a bad filter
    for path in [
        "/v1/predictions/stream",
        "/v1/ingest",
        "/v1/predictions/stream?bogus=1",
        "/v1/predictions/stream?decimals=99",
    ] {
        let (s, r) = req(&d, "GET", path, None, None).await;
        assert!((400..500).contains(&s), "{path}: {s}");
        assert_eq!(r["code"], "malformed", "{path}: {r}");
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let (mut c, _) = tokio_tungstenite::connect_async(url.as_str())
        .await
        .expect("a slot is free again");
    c.send(Message::Close(None)).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_peer_is_disconnected() {
    let mut cfg = test_config();
    cfg.server.ws_ping_interval_s = 0.2;
    cfg.server.ws_pong_timeout_s = 0.5;
    let d = start(cfg).await;
    // a client that never answers the pings: a raw socket after the upgrade handshake, writing
    // nothing (a WebSocket library would answer them when read)
    let mut s = TcpStream::connect(d.addr).await.unwrap();
    s.write_all(
        b"GET /v1/ingest HTTP/1.1\r\nHost: localhost\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
          Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n",
    )
    .await
    .unwrap();
    let mut got = Vec::new();
    let mut buf = [0u8; 1024];
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(3) {
        match tokio::time::timeout(Duration::from_millis(500), s.read(&mut buf)).await {
            Ok(Ok(0)) => break,
            Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
            _ => {}
        }
    }
    assert!(
        got.starts_with(b"HTTP/1.1 101"),
        "{:?}",
        String::from_utf8_lossy(&got)
    );
    // pings (0x89) first, then a close frame (0x88) with status 1001 (0x03e9)
    assert!(got.windows(2).any(|w| w == [0x89, 0x00]), "pinged first");
    let close = got
        .windows(4)
        .any(|w| w[0] == 0x88 && w[2] == 0x03 && w[3] == 0xe9);
    assert!(
        close,
        "no close frame 1001 in {:02x?}",
        &got[got.len().saturating_sub(64)..]
    );
    let m = metrics_text(&d, None).await;
    assert_eq!(
        metric(
            &m,
            "deeptrack_ws_clients_dropped_total{reason=\"dead_peer\"}"
        ),
        1.0
    );
    // one that reads (and so answers pings) stays connected
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{}/v1/ingest", d.addr))
        .await
        .unwrap();
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(1200) {
        match tokio::time::timeout(Duration::from_millis(300), ws.next()).await {
            Ok(Some(Ok(Message::Close(_)))) | Ok(None) | Ok(Some(Err(_))) => {
                panic!("dropped while answering pings")
            }
            _ => {}
        }
    }
    ws.send(Message::Text(
        json!([{"id": 1, "t": 1.0, "x": 5.0, "y": 1.0}])
            .to_string()
            .into(),
    ))
    .await
    .unwrap();
    // and its ingest still works: the ack comes (pings may come first)
    let ack = loop {
        match tokio::time::timeout(Duration::from_secs(5), ws.next())
            .await
            .expect("an ack within 5 s")
        {
            Some(Ok(Message::Text(t))) => break t,
            Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
            other => panic!("no ack: {other:?}"),
        }
    };
    let ack: serde_json::Value = serde_json::from_str(&ack).unwrap();
    assert_eq!(ack["accepted"], 1, "{ack}");
}

/// The served mixture learns from the road's own tracker only (the `clock` role): a source without
/// it that streams vehicles of its own for 12 s beside the tracker, jerking along at 20 +- 3 m/s
/// 3 km down the road (nobody's neighbour), leaves every weight and scale exactly as the tracker
/// alone leaves them; and the tracker alone does move them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_source_without_the_clock_role_cannot_move_the_mixture() {
    async fn learned(with_evil: bool) -> Value {
        let mut cfg = with_tokens(test_config());
        cfg.mixture.enabled = true;
        let d = start(cfg).await;
        let base = 1000.0;
        for k in 0..=120 {
            let t = k as f64 * 0.1;
            let (s, r) = req(
                &d,
                "POST",
                "/v1/tracks",
                Some(TRACKER),
                Some(json!(frame(8, t, base)).to_string()),
            )
            .await;
            assert_eq!(s, 200, "{r}");
            if with_evil {
                let jerky: Vec<Value> = (0..8)
                    .map(|j| {
                        let y =
                            3000.0 + 40.0 * j as f64 + 20.0 * t + 2.0 * (1.5 * t + j as f64).sin();
                        json!({"id": format!("e{j}"), "t": base + t, "x": 5.5, "y": y, "lane": 2})
                    })
                    .collect();
                let (s, r) = req(
                    &d,
                    "POST",
                    "/v1/tracks",
                    Some(EVIL),
                    Some(json!(jerky).to_string()),
                )
                .await;
                assert_eq!(s, 200, "{r}");
            }
        }
        let tick = settle(&d, Some(READER)).await;
        let evil_predicted = tick["predictions"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|p| p["id"].as_str().unwrap().starts_with("evil/"))
            .count();
        assert_eq!(
            evil_predicted,
            if with_evil { 8 } else { 0 },
            "the other source is predicted, as any"
        );
        let (s, q) = req(&d, "GET", "/v1/quality", Some(READER), None).await;
        assert_eq!(s, 200);
        q["mixture"].clone()
    }
    let clean = learned(false).await;
    let attacked = learned(true).await;
    assert!(clean["steps"].as_u64().unwrap() > 100, "{clean}");
    let even = 0.25; // four experts, evenly weighted at the start
    let moved = clean["regimes"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r["decay"].as_array().unwrap().clone())
        .any(|w| (w.as_f64().unwrap() - even).abs() > 0.01);
    assert!(moved, "the tracker trained the mixture: {clean}");
    assert_eq!(
        attacked, clean,
        "the source without the clock role moved the mixture"
    );
}
