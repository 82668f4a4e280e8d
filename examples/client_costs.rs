//! What each attack of the second hardening ring costs the daemon, at the sizes of issue 18, beside
//! the same load without it. Throughout: the tracker streams N vehicles at 10 Hz over the ingest
//! WebSocket, an honest reader checks that it gets every tick and how many vehicles each predicts,
//! and a prober (a thread of its own) times `/healthz` every 100 ms. Then one phase per attack
//! (`--phase` seconds each), a phase without attack before each (the default order). Per phase:
//! RSS at start and peak, tick p50/p99 from the daemon's histogram and p99 over that of the last
//! phase without attack, the slowest `/healthz`, ticks missed, the fewest vehicles predicted (or
//! too new to be) in a tick, the tracker's rejected updates, and what the attack got through.
//!   scripts/client-costs.sh      (starts a release daemon with tokens and runs this)
//! Traffic goes only to the given loopback address; every loop stops with its phase.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use deeptrack::ingest::WireUpdate;
use futures::{SinkExt, StreamExt};
use serde_json::Value;
use tokio_tungstenite::tungstenite::Message;

#[path = "common/args.rs"]
mod args;
use args::arg;
#[path = "common/attacks.rs"]
mod attacks;
#[path = "common/measure.rs"]
mod measure;
use attacks::{ws, Target};
use deeptrack::grid::Skip;
use measure::{buckets, quantile, rss_kib};

/// Counters of the steady load, reset per phase.
#[derive(Default)]
struct Load {
    ticks: AtomicU64,
    missed: AtomicU64,
    /// Fewest vehicles predicted, or too new to be predicted, in one tick (u64::MAX: none seen).
    fewest: AtomicU64,
    rejected: AtomicU64,
    health_max_us: AtomicU64,
    /// Times the honest reader lost its socket (it reconnects).
    reader_drops: AtomicU64,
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
    rss_kib(pid) as f64 / 1024.0
}

fn tick_buckets(text: &str) -> Vec<(f64, f64)> {
    buckets(text, "deeptrack_tick_duration_seconds")
}

struct Ctx {
    http: String,
    wsu: String,
    n: usize,
    tracker: String,
    reader: String,
    scraper: String,
    target: Arc<Target>,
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
        let batch: Vec<WireUpdate> = (0..c.n)
            .map(|v| {
                let mut u = deeptrack::synth::update(v, c.n, 5, t);
                // past 3 km a vehicle comes round again as another one
                let lap = (u.y / 3000.0).floor();
                u.id = format!("{}-{lap}", u.id);
                u.t = base + t;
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
    }
}

/// The honest reader: every tick in order, and how many vehicles each predicts. Dropped, it
/// counts the drop and reconnects; the ticks it missed meanwhile count as missed.
async fn reader(c: Arc<Ctx>, end: Instant) {
    let mut last: Option<i64> = None;
    while Instant::now() < end {
        let url = format!("{}/v1/predictions/stream", c.wsu);
        let Ok(mut s) = ws(&url, &c.reader).await else {
            tokio::time::sleep(Duration::from_millis(200)).await;
            continue;
        };
        while let Ok(Some(Ok(m))) = tokio::time::timeout(Duration::from_secs(5), s.next()).await {
            if Instant::now() > end {
                return;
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
            // predicted, or too new to be (a vehicle re-entering after its lap is a new id)
            let new = v["not_predicted"].as_array().map_or(0, |a| {
                a.iter()
                    .filter(|e| e["reason"] == Skip::InsufficientHistory.as_str())
                    .count()
            });
            let n = (v["predictions"].as_array().map_or(0, |a| a.len()) + new) as u64;
            c.load.fewest.fetch_min(n, Ordering::Relaxed);
        }
        c.load.reader_drops.fetch_add(1, Ordering::Relaxed);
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

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let http = arg("--url", "http://127.0.0.1:8080");
    let phase = Duration::from_secs_f64(arg("--phase", "30").parse()?);
    let attacks = arg(
        "--attacks",
        "none,filters,none,unfiltered,none,h2window,none,slowread,none,pingflood,none,slots",
    );
    let pid: u32 = arg("--pid", "0").parse()?;
    let wsu = http.replacen("http://", "ws://", 1);
    let tracker_token = arg("--tracker-token", "");
    let target = Arc::new(Target {
        addr: http.trim_start_matches("http://").parse()?,
        wsu: wsu.clone(),
        tracker: tracker_token.clone(),
        attackers: arg("--attacker-tokens", "")
            .split(',')
            .map(String::from)
            .collect(),
    });
    let c = Arc::new(Ctx {
        wsu,
        http,
        n: arg("--vehicles", "500").parse()?,
        tracker: tracker_token,
        reader: arg("--reader-token", ""),
        scraper: arg("--metrics-token", ""),
        target,
        load: Arc::new(Load::default()),
    });
    deeptrack::http::conn::raise_fd_limit();
    let names: Vec<&str> = attacks.split(',').collect();
    let warm = Duration::from_secs(8);
    let end = Instant::now() + warm + (phase + Duration::from_secs(5)) * names.len() as u32 + phase;
    tokio::spawn(tracker(c.clone(), 1000.0, end));
    tokio::spawn(reader(c.clone(), end));
    // the prober on a thread of its own, so that it times the daemon, not this process's attackers
    let pc = c.clone();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("a runtime for the prober");
        rt.block_on(prober(pc, end));
    });
    tokio::time::sleep(warm).await;
    let client = reqwest::Client::new();
    let metrics = || {
        client
            .get(format!("{}/metrics", c.http))
            .bearer_auth(&c.scraper)
            .send()
    };
    println!(
        "{} vehicles at 10 Hz, {} s a phase\n{:<11} {:>9} {:>9} {:>9} {:>9} {:>8} {:>10} {:>6} {:>7} {:>8}  attack",
        c.n, phase.as_secs_f64(), "phase", "rss_MiB", "peak_MiB", "tick_p50", "tick_p99", "p99/none", "healthz_max", "ticks", "missed", "fewest"
    );
    let mut p99_none = f64::NAN;
    for name in names {
        let before = tick_buckets(&metrics().await?.text().await?);
        c.load.reset();
        let rss0 = rss_mib(pid);
        let stop = Arc::new(AtomicBool::new(false));
        let task = tokio::spawn(attacks::run(
            c.target.clone(),
            name.to_string(),
            stop.clone(),
        ));
        let (t, mut peak) = (Instant::now(), rss0);
        while t.elapsed() < phase {
            tokio::time::sleep(Duration::from_millis(250)).await;
            peak = peak.max(rss_mib(pid));
        }
        let after = tick_buckets(&metrics().await?.text().await?);
        stop.store(true, Ordering::Relaxed);
        let what = task.await.unwrap_or_default();
        let l = &c.load;
        let fewest = l.fewest.load(Ordering::Relaxed);
        let p99 = quantile(&after, &before, 0.99);
        if name == "none" {
            p99_none = p99;
        }
        println!(
            "{:<11} {:>9.1} {:>9.1} {:>7.1}ms {:>7.1}ms {:>8.2} {:>8.1}ms {:>6} {:>7} {:>8}  {} (tracker rejected {}, reader dropped {})",
            name,
            rss0,
            peak,
            quantile(&after, &before, 0.5) * 1e3,
            p99 * 1e3,
            p99 / p99_none,
            l.health_max_us.load(Ordering::Relaxed) as f64 / 1e3,
            l.ticks.load(Ordering::Relaxed),
            l.missed.load(Ordering::Relaxed),
            if fewest == u64::MAX { "-".into() } else { fewest.to_string() },
            what,
            l.rejected.load(Ordering::Relaxed),
            l.reader_drops.load(Ordering::Relaxed),
        );
        tokio::time::sleep(Duration::from_secs(5)).await; // let the daemon drop what the attack held
    }
    Ok(())
}
