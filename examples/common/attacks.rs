#![allow(dead_code)] // each example uses what it needs
//! The attacks of the second hardening ring (issue 18) as clients, shared by the soak and the
//! client-costs examples. Each runs until `stop` and says what it got through. Loopback only.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures::StreamExt;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

pub type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<TcpStream>>;

/// Where the attacks go and the tokens they use (`attackers` hold the `read` role).
pub struct Target {
    pub addr: std::net::SocketAddr,
    pub wsu: String,
    pub tracker: String,
    pub attackers: Vec<String>,
}

/// A WebSocket with a bearer token; the refusal's status on failure.
pub async fn ws(url: &str, token: &str) -> Result<Ws, String> {
    let mut req = url.into_client_request().map_err(|e| e.to_string())?;
    req.headers_mut()
        .insert("authorization", format!("Bearer {token}").parse().unwrap());
    match tokio_tungstenite::connect_async(req).await {
        Ok((s, _)) => Ok(s),
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => Err(r.status().to_string()),
        Err(e) => Err(e.to_string()),
    }
}

/// Stream clients that read everything: `filtered` gives each its own `y_min`.
pub async fn readers(c: Arc<Target>, n: usize, filtered: bool, stop: Arc<AtomicBool>) -> String {
    let mut tasks = Vec::new();
    let mut refused = 0;
    for i in 0..n {
        let q = if filtered {
            format!("?y_min=-1000.{i:03}")
        } else {
            String::new()
        };
        let token = &c.attackers[i % c.attackers.len()];
        match ws(&format!("{}/v1/predictions/stream{q}", c.wsu), token).await {
            Ok(mut s) => {
                let stop = stop.clone();
                tasks.push(tokio::spawn(async move {
                    while !stop.load(Ordering::Relaxed) {
                        match tokio::time::timeout(Duration::from_millis(200), s.next()).await {
                            Ok(Some(Ok(_))) | Err(_) => {}
                            _ => break,
                        }
                    }
                }));
            }
            Err(_) => refused += 1,
        }
    }
    let held = tasks.len();
    for t in tasks {
        let _ = t.await;
    }
    format!("{held} connected, {refused} refused")
}

/// HTTP/2 connections with a shut window, each opening as many `GET /v1/predictions` as allowed.
pub async fn h2_window(
    c: Arc<Target>,
    conns: usize,
    streams: usize,
    stop: Arc<AtomicBool>,
) -> String {
    let mut held = Vec::new();
    let mut opened = 0;
    for _ in 0..conns {
        let Ok(tcp) = TcpStream::connect(c.addr).await else {
            continue;
        };
        let Ok((client, conn)) = h2::client::Builder::new()
            .initial_window_size(0)
            .handshake::<_, bytes::Bytes>(tcp)
            .await
        else {
            continue;
        };
        let ended = tokio::spawn(conn);
        let mut client = client;
        for _ in 0..streams {
            let Ok(Ok(ready)) =
                tokio::time::timeout(Duration::from_millis(500), client.clone().ready()).await
            else {
                break;
            };
            client = ready;
            let req = axum::http::Request::get(format!("http://{}/v1/predictions", c.addr))
                .header("authorization", format!("Bearer {}", c.attackers[0]))
                .body(())
                .unwrap();
            match client.send_request(req, true) {
                Ok((resp, _)) => {
                    held.push(resp);
                    opened += 1;
                }
                Err(_) => break,
            }
        }
        hold(ended, stop.clone());
    }
    while !stop.load(Ordering::Relaxed) {
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    drop(held);
    format!("{opened} streams requested on {conns} connections")
}

/// Keeps a connection's task running until the phase ends (it ends itself if the daemon closes).
fn hold(ended: tokio::task::JoinHandle<Result<(), h2::Error>>, stop: Arc<AtomicBool>) {
    tokio::spawn(async move {
        let phase_over = async {
            while !stop.load(Ordering::Relaxed) {
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        };
        tokio::select! {
            _ = ended => {}
            _ = phase_over => {}
        }
    });
}

/// HTTP/1 connections that pipeline requests for the whole tick and never read.
pub async fn slow_readers(
    c: Arc<Target>,
    conns: usize,
    pipeline: usize,
    stop: Arc<AtomicBool>,
) -> String {
    let mut held = Vec::new();
    let one = format!(
        "GET /v1/predictions HTTP/1.1\r\nHost: {}\r\nAuthorization: Bearer {}\r\n\r\n",
        c.addr, c.attackers[0]
    );
    for _ in 0..conns {
        let sock = tokio::net::TcpSocket::new_v4().unwrap();
        let _ = sock.set_recv_buffer_size(4096);
        if let Ok(mut s) = sock.connect(c.addr).await {
            if s.write_all(one.repeat(pipeline).as_bytes()).await.is_ok() {
                held.push(s);
            }
        }
    }
    let n = held.len();
    let t = Instant::now();
    let mut open_after = None;
    while !stop.load(Ordering::Relaxed) {
        tokio::time::sleep(Duration::from_millis(250)).await;
        if open_after.is_none() && t.elapsed() > Duration::from_secs(24) {
            open_after = Some(still_open(&mut held).await);
        }
    }
    let open = match open_after {
        Some(k) => format!("{k} still open after 24 s"),
        None => format!("{} still open at the end", still_open(&mut held).await),
    };
    format!("{n} connections, {open}")
}

/// How many of these connections the daemon has not closed (reads what they hold, without waiting).
pub async fn still_open(conns: &mut [TcpStream]) -> usize {
    let mut open = 0;
    let mut buf = vec![0u8; 1 << 16];
    for s in conns.iter_mut() {
        let alive = loop {
            match tokio::time::timeout(Duration::from_millis(1), s.read(&mut buf)).await {
                Ok(Ok(0)) | Ok(Err(_)) => break false,
                Ok(Ok(_)) => continue,
                Err(_) => break true,
            }
        };
        open += alive as usize;
    }
    open
}

/// One WebSocket client sending 125-byte pings as fast as it can, never reading.
pub async fn ping_flood(c: Arc<Target>, stop: Arc<AtomicBool>) -> String {
    let sock = tokio::net::TcpSocket::new_v4().unwrap();
    let _ = sock.set_recv_buffer_size(4096);
    let Ok(mut s) = sock.connect(c.addr).await else {
        return "no connection".into();
    };
    let hs = format!(
        "GET /v1/ingest HTTP/1.1\r\nHost: {}\r\nAuthorization: Bearer {}\r\nUpgrade: websocket\r\n\
         Connection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n",
        c.addr, c.tracker
    );
    let _ = s.write_all(hs.as_bytes()).await;
    let mut head = [0u8; 512];
    let _ = s.read(&mut head).await;
    let mut frame = vec![0x89u8, 0x80 | 125, 1, 2, 3, 4];
    frame.extend((0..125u8).map(|i| b'p' ^ [1, 2, 3, 4][i as usize % 4]));
    let burst = frame.repeat(256);
    let (t, mut sent, mut closed_after) = (Instant::now(), 0u64, None);
    while !stop.load(Ordering::Relaxed) {
        match tokio::time::timeout(Duration::from_millis(100), s.write_all(&burst)).await {
            Ok(Ok(())) => sent += 256,
            Ok(Err(_)) => {
                closed_after.get_or_insert(t.elapsed());
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            Err(_) => {}
        }
    }
    match closed_after {
        Some(d) => format!("{sent} pings, closed after {:.2} s", d.as_secs_f64()),
        None => format!("{sent} pings, never closed"),
    }
}

/// One read token opens 256 cheap streams; then the tracker's token asks for a new ingest socket.
pub async fn slot_lockout(c: Arc<Target>, stop: Arc<AtomicBool>) -> String {
    let mut held = Vec::new();
    let mut refused = 0;
    for i in 0..256 {
        match ws(
            &format!("{}/v1/predictions/stream?ids=none{i}", c.wsu),
            &c.attackers[0],
        )
        .await
        {
            Ok(s) => held.push(s),
            Err(_) => refused += 1,
        }
    }
    let tracker = ws(&format!("{}/v1/ingest", c.wsu), &c.tracker).await;
    while !stop.load(Ordering::Relaxed) {
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    format!(
        "{} held, {refused} refused; the tracker's new ingest socket: {}",
        held.len(),
        match tracker {
            Ok(_) => "accepted".to_string(),
            Err(e) => format!("refused ({e})"),
        }
    )
}

/// Runs the attack `name` until `stop`.
pub async fn run(c: Arc<Target>, name: String, stop: Arc<AtomicBool>) -> String {
    match name.as_str() {
        "none" => String::new(),
        "filters" => readers(c, 250, true, stop).await,
        "unfiltered" => readers(c, 250, false, stop).await,
        "h2window" => h2_window(c, 8, 64, stop).await,
        "slowread" => slow_readers(c, 300, 4, stop).await,
        "pingflood" => ping_flood(c, stop).await,
        "slots" => slot_lockout(c, stop).await,
        other => format!("unknown attack {other:?}"),
    }
}
