//! Soak under attack: a tracker streams N vehicles at 10 Hz while a second source attacks the clock
//! and the parser, 50 stream clients never read, waves of idle and slow connections hit the port,
//! and the second ring's attacks (examples/common/attacks.rs: ping flood, HTTP/2 with a shut window,
//! HTTP/1 readers that never read, 250 filtered streams, slot lockout) take turns, 20 s each every
//! 100 s from 45 s on (`--ring2 false` leaves them out; they need `--read-attacker-tokens`). Prints RSS, tick p50/p99 and every loss once per interval and a summary at the end.
//!   scripts/soak.sh            (starts a release daemon with tokens and runs this for 10 min)
//! Traffic goes only to the given loopback address; every loop is bounded by --seconds.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use deeptrack::ingest::WireUpdate;
use futures::{SinkExt, StreamExt};
use serde_json::{json, Value};
use tokio::io::AsyncWriteExt;
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;

#[path = "common/args.rs"]
mod args;
use args::arg;
#[path = "common/attacks.rs"]
mod attacks;
#[path = "common/measure.rs"]
mod measure;
use measure::{buckets, metric, quantile, rss_kib};

#[derive(Default)]
struct Counts {
    sent: AtomicU64,
    accepted: AtomicU64,
    rejected: AtomicU64,
    ticks: AtomicU64,
    missed_ticks: AtomicU64,
    last_tick: AtomicU64,
}

async fn ws(
    url: &str,
    token: &str,
) -> anyhow::Result<tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<TcpStream>>>
{
    let mut req = url.into_client_request()?;
    req.headers_mut()
        .insert("authorization", format!("Bearer {token}").parse()?);
    Ok(tokio_tungstenite::connect_async(req).await?.0)
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let http = arg("--url", "http://127.0.0.1:8080");
    let wsu = http.replacen("http://", "ws://", 1);
    let seconds: f64 = arg("--seconds", "600").parse()?;
    let n: usize = arg("--vehicles", "200").parse()?;
    let n_stuck: usize = arg("--stuck", "50").parse()?;
    let n_flood: usize = arg("--flood", "19000").parse()?;
    let pid: u32 = arg("--pid", "0").parse()?;
    let (tracker, evil, reader, scraper) = (
        arg("--tracker-token", ""),
        arg("--attacker-token", ""),
        arg("--reader-token", ""),
        arg("--metrics-token", ""),
    );
    let fd = deeptrack::http::conn::raise_fd_limit();
    println!("soak: {n} vehicles at 10 Hz for {seconds} s, {n_stuck} stuck stream clients, floods of {n_flood} connections (client fd limit {fd:?})");
    let client = reqwest::Client::builder()
        .timeout(Duration::from_secs(10))
        .build()?;
    let get_metrics = {
        let (client, http, scraper) = (client.clone(), http.clone(), scraper.clone());
        move || {
            let (client, http, scraper) = (client.clone(), http.clone(), scraper.clone());
            async move {
                client
                    .get(format!("{http}/metrics"))
                    .bearer_auth(&scraper)
                    .send()
                    .await?
                    .text()
                    .await
            }
        }
    };
    let status: deeptrack::api::Status = client
        .get(format!("{http}/v1/status"))
        .bearer_auth(&reader)
        .send()
        .await?
        .json()
        .await?;
    let base = status.clock_s.map_or(100.0, |c| c.ceil() + 1.0);
    let counts = Arc::new(Counts::default());
    let start = Instant::now();
    let end = start + Duration::from_secs_f64(seconds);

    // the reading client: every tick, in order
    let mut stream = ws(&format!("{wsu}/v1/predictions/stream"), &reader).await?;
    let c = counts.clone();
    let reading = tokio::spawn(async move {
        let mut last: Option<i64> = None;
        while let Ok(Some(Ok(m))) =
            tokio::time::timeout(Duration::from_secs(5), stream.next()).await
        {
            if Instant::now() > end {
                break;
            }
            if let Message::Text(t) = m {
                let v: Value = serde_json::from_str(&t).unwrap_or(Value::Null);
                let g = v["tick"].as_i64().unwrap_or(0);
                if let Some(l) = last {
                    c.missed_ticks
                        .fetch_add((g - l - 1).max(0) as u64, Ordering::Relaxed);
                }
                last = Some(g);
                c.ticks.fetch_add(1, Ordering::Relaxed);
                c.last_tick.store(g as u64, Ordering::Relaxed);
            }
        }
    });
    // clients that never read, on sockets with tiny receive buffers
    let mut stuck = Vec::new();
    // spread over the attackers' read tokens (one token holds at most server.ws_per_source)
    let stuck_tokens: Vec<String> = arg("--read-attacker-tokens", "")
        .split(',')
        .filter(|t| !t.is_empty())
        .map(String::from)
        .collect();
    let mut stuck_refused = 0;
    for i in 0..n_stuck {
        let sock = tokio::net::TcpSocket::new_v4()?;
        sock.set_recv_buffer_size(4096)?;
        let addr = http.trim_start_matches("http://").parse()?;
        let tcp = sock.connect(addr).await?;
        let mut req = format!("{wsu}/v1/predictions/stream").into_client_request()?;
        let token = stuck_tokens
            .get(i % stuck_tokens.len().max(1))
            .unwrap_or(&reader);
        req.headers_mut()
            .insert("authorization", format!("Bearer {token}").parse()?);
        match tokio_tungstenite::client_async(req, tcp).await {
            Ok((s, _)) => stuck.push(s),
            Err(_) => stuck_refused += 1,
        }
    }
    if stuck_refused > 0 {
        println!("  {stuck_refused} stuck clients refused a slot");
    }

    // the tracker: vehicles drive 3 km and leave; each re-entry is a new id
    let ingest = ws(&format!("{wsu}/v1/ingest"), &tracker).await?;
    let (mut tx, mut acks) = ingest.split();
    let c = counts.clone();
    tokio::spawn(async move {
        while let Some(Ok(m)) = acks.next().await {
            let Message::Text(t) = m else { continue }; // pings come between the acks
            let v: Value = serde_json::from_str(&t).unwrap_or(Value::Null);
            c.accepted
                .fetch_add(v["accepted"].as_u64().unwrap_or(0), Ordering::Relaxed);
            c.rejected.fetch_add(
                v["rejected"].as_array().map_or(0, |a| a.len()) as u64,
                Ordering::Relaxed,
            );
        }
    });
    let c = counts.clone();
    let tracking = tokio::spawn(async move {
        let mut k = 0u64;
        loop {
            let t_rel = k as f64 * 0.1;
            let at = start + Duration::from_secs_f64(t_rel);
            if at > end {
                break;
            }
            tokio::time::sleep_until(at.into()).await;
            let batch: Vec<WireUpdate> = (0..n)
                .map(|v| {
                    let mut u = deeptrack::synth::update(v, n, 5, t_rel);
                    // past 3 km a vehicle comes round again as another one
                    let lap = (u.y / 3000.0).floor();
                    u.id = format!("{}-{lap}", u.id);
                    u.t = base + t_rel;
                    u.y -= 3000.0 * lap;
                    u.wire()
                })
                .collect();
            if tx
                .send(Message::Text(
                    serde_json::to_string(&batch).expect("json").into(),
                ))
                .await
                .is_err()
            {
                break;
            }
            c.sent.fetch_add(n as u64, Ordering::Relaxed);
            k += 1;
        }
    });

    // the attacker: clock attacks, garbage, oversize and deep bodies, an id flood each minute
    let (client2, http2, evil2) = (client.clone(), http.clone(), evil.clone());
    let attacking = tokio::spawn(async move {
        let mut k = 0u64;
        let big = "[".to_string() + &"{\"id\":1,\"t\":1,\"x\":1,\"y\":1},".repeat(120_000) + "{}]";
        let deep = "[".repeat(50_000) + &"]".repeat(50_000);
        while Instant::now() < end {
            tokio::time::sleep(Duration::from_millis(500)).await;
            let c = base + start.elapsed().as_secs_f64();
            let mut body = json!([
                {"id": "x", "t": 1e300, "x": 5.0, "y": 1.0},
                {"id": "x", "t": -1e300, "x": 5.0, "y": 1.0},
                {"id": "x", "t": c + 3599.0, "x": 5.0, "y": 1.0},
                {"id": format!("run{}", k % 20), "t": c + 4.9, "x": 5.0, "y": 1.0},
                {"id": "v1-0", "t": c, "x": 5.0, "y": 9999.0},
            ])
            .to_string();
            body.insert_str(body.len() - 1, ", NaN, {oops}");
            let post = |b: String| {
                client2
                    .post(format!("{http2}/v1/tracks"))
                    .bearer_auth(&evil2)
                    .header("content-type", "application/json")
                    .body(b)
                    .send()
            };
            let _ = post(body).await;
            if k.is_multiple_of(20) {
                let _ = post(big.clone()).await;
                let _ = post(deep.clone()).await;
            }
            if k % 120 == 60 {
                let flood: Vec<Value> = (0..10_000)
                    .map(|i| json!({"id": format!("flood{k}-{i}"), "t": c, "x": 5.0, "y": (i % 3000) as f64}))
                    .collect();
                let _ = post(Value::Array(flood).to_string()).await;
            }
            k += 1;
        }
    });

    // connection floods: idle connections at 120 s (held 20 s), slowloris at 300 s
    let addr: std::net::SocketAddr = http.trim_start_matches("http://").parse()?;
    let flooding = tokio::spawn(async move {
        let wait = |s: f64| tokio::time::sleep_until((start + Duration::from_secs_f64(s)).into());
        wait(seconds.min(120.0)).await;
        // a connect can take a SYN retry (1 s) when the accept backlog overflows during the burst:
        // keep going, within a time budget
        let mut idle = Vec::new();
        let (mut failed, budget) = (0usize, Instant::now() + Duration::from_secs(60));
        while idle.len() < n_flood && failed < 500 && Instant::now() < budget {
            match tokio::time::timeout(Duration::from_secs(3), TcpStream::connect(addr)).await {
                Ok(Ok(s)) => idle.push(s),
                _ => failed += 1,
            }
        }
        let opened = idle.len();
        println!(
            "  idle flood: {opened} connections opened ({failed} connects failed) in {:.1} s",
            (Instant::now() - (start + Duration::from_secs_f64(seconds.min(120.0)))).as_secs_f64()
        );
        tokio::time::sleep(Duration::from_secs(20)).await;
        drop(idle);
        wait(seconds.min(300.0)).await;
        let mut slow = Vec::new();
        for _ in 0..(n_flood / 4) {
            if let Ok(Ok(mut s)) =
                tokio::time::timeout(Duration::from_secs(3), TcpStream::connect(addr)).await
            {
                let _ = s
                    .write_all(b"POST /v1/tracks HTTP/1.1\r\nHost: localhost\r\n")
                    .await;
                slow.push(s);
            }
        }
        for _ in 0..30 {
            tokio::time::sleep(Duration::from_secs(1)).await;
            for s in slow.iter_mut() {
                let _ = s.write_all(b"X").await;
            }
        }
        opened
    });

    // the second ring, one attack at a time
    let ring2 = {
        let target = Arc::new(attacks::Target {
            addr,
            wsu: wsu.clone(),
            tracker: tracker.clone(),
            attackers: arg("--read-attacker-tokens", "")
                .split(',')
                .filter(|t| !t.is_empty())
                .map(String::from)
                .collect(),
        });
        let on = arg("--ring2", "true") == "true" && !target.attackers.is_empty();
        tokio::spawn(async move {
            let names = ["pingflood", "h2window", "slowread", "filters", "slots"];
            let mut said = Vec::new();
            for k in 0.. {
                let at = start + Duration::from_secs(45 + 100 * k as u64);
                if !on || at + Duration::from_secs(20) > end {
                    break;
                }
                tokio::time::sleep_until(at.into()).await;
                let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
                let name = names[k % names.len()];
                let task = tokio::spawn(attacks::run(target.clone(), name.into(), stop.clone()));
                tokio::time::sleep(Duration::from_secs(20)).await;
                stop.store(true, Ordering::Relaxed);
                let what = task.await.unwrap_or_default();
                println!(
                    "  ring 2 at {:.0} s: {name}: {what}",
                    (at - start).as_secs_f64()
                );
                said.push(format!("{name}: {what}"));
            }
            said
        })
    };

    // the monitor
    let every = Duration::from_secs_f64(arg("--every", "30").parse()?);
    let m0 = get_metrics().await?;
    let mut prev = buckets(&m0, "deeptrack_tick_duration_seconds");
    let first = prev.clone();
    let mut rss = Vec::new();
    let mut healthz_fail = 0u64;
    println!(
        "{:>6} {:>9} {:>9} {:>9} {:>7} {:>9} {:>8} {:>8} {:>7}",
        "t_s", "rss_MiB", "tick_p50", "tick_p99", "ticks", "missed", "lost_msg", "dropped", "conns"
    );
    let mut next = start + every;
    let mut warm_rss = 0u64;
    let mut pre_flood_rss = 0u64;
    let mut post_flood_rss = 0u64;
    while Instant::now() < end {
        tokio::time::sleep_until(next.into()).await;
        next += every;
        let h = client
            .get(format!("{http}/healthz"))
            .timeout(Duration::from_secs(2))
            .send()
            .await;
        if !h.is_ok_and(|r| r.status().is_success()) {
            healthz_fail += 1;
        }
        let Ok(m) = get_metrics().await else { continue };
        let b = buckets(&m, "deeptrack_tick_duration_seconds");
        let r = rss_kib(pid);
        let t = start.elapsed().as_secs_f64();
        rss.push((t, r));
        if warm_rss == 0 && t >= 30.0 {
            warm_rss = r;
        }
        if t < 120.0 {
            pre_flood_rss = r;
        }
        if (170.0..300.0).contains(&t) {
            post_flood_rss = r;
        }
        let dropped = metric(
            &m,
            "deeptrack_ws_clients_dropped_total{reason=\"send_timeout\"}",
        ) + metric(&m, "deeptrack_ws_clients_dropped_total{reason=\"lagging\"}");
        println!(
            "{:>6.0} {:>9.1} {:>8.1}ms {:>8.1}ms {:>7} {:>9} {:>8} {:>8} {:>7}",
            t,
            r as f64 / 1024.0,
            quantile(&b, &prev, 0.5) * 1e3,
            quantile(&b, &prev, 0.99) * 1e3,
            counts.ticks.load(Ordering::Relaxed),
            counts.missed_ticks.load(Ordering::Relaxed),
            metric(&m, "deeptrack_ws_dropped_messages_total"),
            dropped,
            metric(&m, "deeptrack_connections"),
        );
        prev = b;
    }
    tracking.await?;
    tokio::time::sleep(Duration::from_secs(2)).await;
    let _ = attacking.await;
    let opened = flooding.await.unwrap_or(0);
    let ring2 = ring2.await.unwrap_or_default();
    let _ = reading.await;
    let m = get_metrics().await?;
    let b = buckets(&m, "deeptrack_tick_duration_seconds");
    let end_rss = rss_kib(pid);
    let max_rss = rss.iter().map(|x| x.1).max().unwrap_or(0);
    println!("\nsummary");
    println!(
        "  tracker updates sent {} accepted {} rejected {}",
        counts.sent.load(Ordering::Relaxed),
        counts.accepted.load(Ordering::Relaxed),
        counts.rejected.load(Ordering::Relaxed)
    );
    println!(
        "  ticks received {} (last {}), missed {}",
        counts.ticks.load(Ordering::Relaxed),
        counts.last_tick.load(Ordering::Relaxed),
        counts.missed_ticks.load(Ordering::Relaxed)
    );
    println!(
        "  tick duration over the run: p50 {:.1} ms, p99 {:.1} ms",
        quantile(&b, &first, 0.5) * 1e3,
        quantile(&b, &first, 0.99) * 1e3
    );
    println!(
        "  stream: {} stuck clients dropped, {} messages lost (counted)",
        metric(
            &m,
            "deeptrack_ws_clients_dropped_total{reason=\"send_timeout\"}"
        ) + metric(&m, "deeptrack_ws_clients_dropped_total{reason=\"lagging\"}"),
        metric(&m, "deeptrack_ws_dropped_messages_total")
    );
    println!(
        "  idle flood: {opened} connections opened; evicted idle {}, refused {}",
        metric(
            &m,
            "deeptrack_connections_closed_total{reason=\"evicted_idle\"}"
        ),
        metric(
            &m,
            "deeptrack_connections_closed_total{reason=\"refused_full\"}"
        )
    );
    println!("  attacker refusals: out_of_bounds {}, time_ahead {}, malformed {}, body_too_large {}, too_deep {}", metric(&m, "deeptrack_track_updates_total{result=\"out_of_bounds\"}"), metric(&m, "deeptrack_track_updates_total{result=\"time_ahead\"}"), metric(&m, "deeptrack_track_updates_total{result=\"malformed\"}"), metric(&m, "deeptrack_http_refusals_total{code=\"body_too_large\"}"), metric(&m, "deeptrack_http_refusals_total{code=\"too_deep\"}"));
    println!(
        "  ring 2 attacks: {}",
        if ring2.is_empty() {
            "none".into()
        } else {
            ring2.join("; ")
        }
    );
    println!(
        "  ring 2 refusals: control_flood {}, response_timeout {}, too_many_ws_per_source {}, too_many_ws_clients {}",
        metric(&m, "deeptrack_ws_clients_dropped_total{reason=\"control_flood\"}"),
        metric(&m, "deeptrack_connections_closed_total{reason=\"response_timeout\"}"),
        metric(&m, "deeptrack_http_refusals_total{code=\"too_many_ws_per_source\"}"),
        metric(&m, "deeptrack_http_refusals_total{code=\"too_many_ws_clients\"}"),
    );
    println!(
        "  healthz failures {healthz_fail}, ticks skipped {}",
        metric(&m, "deeptrack_ticks_skipped_total")
    );
    println!("  RSS MiB: at 30 s {:.1}, before the flood {:.1}, after it {:.1}, max {:.1}, end {:.1} (end/30 s {:+.1} %)",
        warm_rss as f64 / 1024.0, pre_flood_rss as f64 / 1024.0, post_flood_rss as f64 / 1024.0, max_rss as f64 / 1024.0, end_rss as f64 / 1024.0,
        100.0 * (end_rss as f64 / warm_rss.max(1) as f64 - 1.0));
    drop(stuck);
    Ok(())
}
