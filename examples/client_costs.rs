//! What each attack of the second hardening ring costs the daemon, at the sizes of issue 18, beside
//! the same load without it. Throughout: the tracker streams N vehicles at 10 Hz over the ingest
//! WebSocket, an honest reader checks that it gets every tick and how many vehicles each predicts,
//! and a prober times `/healthz` every 100 ms. Then one phase per attack (`--phase` seconds each),
//! with a phase without attack first and last. Per phase: RSS at start and peak, tick p50/p99 from
//! the daemon's histogram, the slowest `/healthz`, ticks missed, the fewest vehicles predicted in a
//! tick, the tracker's rejected updates, and what the attack got through.
//!   scripts/client-costs.sh      (starts a release daemon with tokens and runs this)
//! Traffic goes only to the given loopback address; every loop stops with its phase.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures::{SinkExt, StreamExt};
use serde_json::{json, Value};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;

#[path = "common/args.rs"]
mod args;
use args::arg;

type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<TcpStream>>;

/// Counters of the steady load, reset per phase.
#[derive(Default)]
struct Load {
    ticks: AtomicU64,
    missed: AtomicU64,
    /// Fewest vehicles predicted in one tick (u64::MAX: none seen).
    fewest: AtomicU64,
    rejected: AtomicU64,
    health_max_us: AtomicU64,
}

impl Load {
    fn reset(&self) {
        for a in [
            &self.ticks,
            &self.missed,
            &self.rejected,
            &self.health_max_us,
        ] {
            a.store(0, Ordering::Relaxed);
        }
        self.fewest.store(u64::MAX, Ordering::Relaxed);
    }
}

fn rss_mib(pid: u32) -> f64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            let l = s.lines().find(|l| l.starts_with("VmRSS:"))?;
            l.split_whitespace().nth(1)?.parse::<f64>().ok()
        })
        .map_or(f64::NAN, |k| k / 1024.0)
}

/// Cumulative buckets of the tick histogram: (upper bound, count).
fn buckets(text: &str) -> Vec<(f64, f64)> {
    let name = "deeptrack_tick_duration_seconds_bucket{";
    text.lines()
        .filter(|l| l.starts_with(name))
        .filter_map(|l| {
            let le = l.split("le=\"").nth(1)?.split('"').next()?;
            let le = if le == "+Inf" {
                f64::INFINITY
            } else {
                le.parse().ok()?
            };
            Some((le, l.rsplit(' ').next()?.parse().ok()?))
        })
        .collect()
}

/// Quantile of the observations between two snapshots (linear within a bucket).
fn quantile(now: &[(f64, f64)], before: &[(f64, f64)], q: f64) -> f64 {
    let d: Vec<(f64, f64)> = now
        .iter()
        .zip(before)
        .map(|(a, b)| (a.0, a.1 - b.1))
        .collect();
    let total = d.last().map_or(0.0, |x| x.1);
    let want = q * total;
    let mut prev = (0.0, 0.0);
    for &(le, c) in &d {
        if c >= want && total > 0.0 {
            if !le.is_finite() {
                return prev.0;
            }
            let frac = if c > prev.1 {
                (want - prev.1) / (c - prev.1)
            } else {
                1.0
            };
            return prev.0 + frac * (le - prev.0);
        }
        prev = (le, c);
    }
    f64::NAN
}

async fn ws(url: &str, token: &str) -> Result<Ws, String> {
    let mut req = url.into_client_request().map_err(|e| e.to_string())?;
    req.headers_mut()
        .insert("authorization", format!("Bearer {token}").parse().unwrap());
    match tokio_tungstenite::connect_async(req).await {
        Ok((s, _)) => Ok(s),
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => Err(r.status().to_string()),
        Err(e) => Err(e.to_string()),
    }
}

struct Ctx {
    http: String,
    wsu: String,
    addr: std::net::SocketAddr,
    n: usize,
    tracker: String,
    reader: String,
    scraper: String,
    attackers: Vec<String>,
    load: Arc<Load>,
}

/// The tracker: N vehicles at 10 Hz, each re-entering as a new id after 3 km.
async fn tracker(c: Arc<Ctx>, base: f64, end: Instant) {
    let s = ws(&format!("{}/v1/ingest", c.wsu), &c.tracker)
        .await
        .expect("tracker");
    let (mut tx, mut acks) = s.split();
    let (load, n) = (c.load.clone(), c.n as u64);
    tokio::spawn(async move {
        while let Some(Ok(m)) = acks.next().await {
            let Message::Text(t) = m else { continue };
            let v: Value = serde_json::from_str(&t).unwrap_or(Value::Null);
            let r = v["rejected"].as_array().map_or(0, |a| a.len()) as u64;
            // a message refused whole (rate limit, parse) carries a code and no list
            let whole = if v["code"].is_string() { n } else { 0 };
            load.rejected.fetch_add(r + whole, Ordering::Relaxed);
        }
    });
    let start = Instant::now();
    for k in 0u64.. {
        let t = k as f64 * 0.1;
        let at = start + Duration::from_secs_f64(t);
        if at > end {
            break;
        }
        tokio::time::sleep_until(at.into()).await;
        let batch: Vec<Value> = (0..c.n)
            .map(|v| {
                let u = deeptrack::synth::update(v, c.n, 5, t);
                let lap = (u.y / 3000.0).floor();
                json!({"id": format!("{}-{lap}", u.id), "t": base + t, "x": u.x, "y": u.y - 3000.0 * lap, "lane": u.lane})
            })
            .collect();
        if tx
            .send(Message::Text(Value::Array(batch).to_string().into()))
            .await
            .is_err()
        {
            break;
        }
    }
}

/// The honest reader: every tick in order, and how many vehicles each predicts.
async fn reader(c: Arc<Ctx>, end: Instant) {
    let mut s = ws(&format!("{}/v1/predictions/stream", c.wsu), &c.reader)
        .await
        .expect("reader");
    let mut last: Option<i64> = None;
    while let Ok(Some(Ok(m))) = tokio::time::timeout(Duration::from_secs(5), s.next()).await {
        if Instant::now() > end {
            break;
        }
        let Message::Text(t) = m else { continue };
        let v: Value = serde_json::from_str(&t).unwrap_or(Value::Null);
        let g = v["tick"].as_i64().unwrap_or(0);
        if let Some(l) = last {
            c.load
                .missed
                .fetch_add((g - l - 1).max(0) as u64, Ordering::Relaxed);
        }
        last = Some(g);
        c.load.ticks.fetch_add(1, Ordering::Relaxed);
        let n = v["predictions"].as_array().map_or(0, |a| a.len()) as u64;
        c.load.fewest.fetch_min(n, Ordering::Relaxed);
    }
}

/// `/healthz` every 100 ms; the slowest answer of the phase.
async fn prober(c: Arc<Ctx>, end: Instant) {
    let client = reqwest::Client::new();
    while Instant::now() < end {
        let t = Instant::now();
        let ok = client
            .get(format!("{}/healthz", c.http))
            .timeout(Duration::from_secs(10))
            .send()
            .await
            .is_ok_and(|r| r.status().is_success());
        let us = if ok {
            t.elapsed().as_micros() as u64
        } else {
            10_000_000
        };
        c.load.health_max_us.fetch_max(us, Ordering::Relaxed);
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Stream clients that read everything: `filtered` gives each its own `y_min`.
async fn readers(c: Arc<Ctx>, n: usize, filtered: bool, stop: Arc<AtomicBool>) -> String {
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
async fn h2_window(c: Arc<Ctx>, conns: usize, streams: usize, stop: Arc<AtomicBool>) -> String {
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
    format!("{opened} streams opened on {conns} connections")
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
async fn slow_readers(c: Arc<Ctx>, conns: usize, pipeline: usize, stop: Arc<AtomicBool>) -> String {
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
async fn still_open(conns: &mut [TcpStream]) -> usize {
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
async fn ping_flood(c: Arc<Ctx>, stop: Arc<AtomicBool>) -> String {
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
async fn slot_lockout(c: Arc<Ctx>, stop: Arc<AtomicBool>) -> String {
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

async fn attack(c: Arc<Ctx>, name: String, stop: Arc<AtomicBool>) -> String {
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

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let http = arg("--url", "http://127.0.0.1:8080");
    let phase = Duration::from_secs_f64(arg("--phase", "30").parse()?);
    let attacks = arg(
        "--attacks",
        "none,filters,unfiltered,h2window,slowread,pingflood,slots,none",
    );
    let pid: u32 = arg("--pid", "0").parse()?;
    let c = Arc::new(Ctx {
        wsu: http.replacen("http://", "ws://", 1),
        addr: http.trim_start_matches("http://").parse()?,
        http,
        n: arg("--vehicles", "500").parse()?,
        tracker: arg("--tracker-token", ""),
        reader: arg("--reader-token", ""),
        scraper: arg("--metrics-token", ""),
        attackers: arg("--attacker-tokens", "")
            .split(',')
            .map(String::from)
            .collect(),
        load: Arc::new(Load::default()),
    });
    deeptrack::http::conn::raise_fd_limit();
    let names: Vec<&str> = attacks.split(',').collect();
    let warm = Duration::from_secs(8);
    let end = Instant::now() + warm + (phase + Duration::from_secs(5)) * names.len() as u32 + phase;
    tokio::spawn(tracker(c.clone(), 1000.0, end));
    tokio::spawn(reader(c.clone(), end));
    tokio::spawn(prober(c.clone(), end));
    tokio::time::sleep(warm).await;
    let client = reqwest::Client::new();
    let metrics = || {
        client
            .get(format!("{}/metrics", c.http))
            .bearer_auth(&c.scraper)
            .send()
    };
    println!(
        "{} vehicles at 10 Hz, {} s a phase\n{:<11} {:>9} {:>9} {:>9} {:>9} {:>10} {:>6} {:>7} {:>8}  attack",
        c.n, phase.as_secs_f64(), "phase", "rss_MiB", "peak_MiB", "tick_p50", "tick_p99", "healthz_max", "ticks", "missed", "fewest"
    );
    for name in names {
        let before = buckets(&metrics().await?.text().await?);
        c.load.reset();
        let rss0 = rss_mib(pid);
        let stop = Arc::new(AtomicBool::new(false));
        let task = tokio::spawn(attack(c.clone(), name.to_string(), stop.clone()));
        let (t, mut peak) = (Instant::now(), rss0);
        while t.elapsed() < phase {
            tokio::time::sleep(Duration::from_millis(250)).await;
            peak = peak.max(rss_mib(pid));
        }
        let after = buckets(&metrics().await?.text().await?);
        stop.store(true, Ordering::Relaxed);
        let what = task.await.unwrap_or_default();
        let l = &c.load;
        let fewest = l.fewest.load(Ordering::Relaxed);
        println!(
            "{:<11} {:>9.1} {:>9.1} {:>7.1}ms {:>7.1}ms {:>8.1}ms {:>6} {:>7} {:>8}  {} (tracker rejected {})",
            name,
            rss0,
            peak,
            quantile(&after, &before, 0.5) * 1e3,
            quantile(&after, &before, 0.99) * 1e3,
            l.health_max_us.load(Ordering::Relaxed) as f64 / 1e3,
            l.ticks.load(Ordering::Relaxed),
            l.missed.load(Ordering::Relaxed),
            if fewest == u64::MAX { "-".into() } else { fewest.to_string() },
            what,
            l.rejected.load(Ordering::Relaxed),
        );
        tokio::time::sleep(Duration::from_secs(5)).await; // let the daemon drop what the attack held
    }
    Ok(())
}
