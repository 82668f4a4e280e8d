//! Load generator: drives N synthetic vehicles at 10 Hz over the ingest WebSocket of a running daemon
//! and prints the achieved update rate and the update-to-prediction latency seen by a stream client.
//!   cargo run --release --example load -- --url ws://127.0.0.1:8080 --vehicles 200 --seconds 20 [--lanes 6]
//! Traffic goes only to the given address (loopback by default); the run stops by itself.

use std::time::{Duration, Instant};

use deeptrack::ingest::WireUpdate;
use futures::{SinkExt, StreamExt};
use serde_json::Value;
use tokio_tungstenite::tungstenite::Message;

#[path = "common/args.rs"]
mod args;
use args::arg;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let url = arg("--url", "ws://127.0.0.1:8080");
    let n: usize = arg("--vehicles", "200").parse()?;
    let seconds: f64 = arg("--seconds", "20").parse()?;
    // fewer lanes, denser lanes: 200 vehicles on 600 m of 5 lanes have about 9 occupied neighbour
    // slots each, on 6 lanes about 6
    let lanes: usize = arg("--lanes", "6").parse()?;
    anyhow::ensure!((1..=20).contains(&lanes), "--lanes takes 1 to 20");
    let (stream, _) =
        tokio_tungstenite::connect_async(format!("{url}/v1/predictions/stream")).await?;
    let (ingest, _) = tokio_tungstenite::connect_async(format!("{url}/v1/ingest")).await?;
    let (mut tx, mut acks) = ingest.split();
    tokio::spawn(async move { while acks.next().await.is_some() {} });
    // sensor time starts 1-2 s after whatever the daemon saw before (whole seconds: the daemon refuses
    // updates more than scene.max_lead_s ahead of its clock)
    let http = url.replacen("ws://", "http://", 1);
    // read as plain JSON: an older daemon's status (a baseline timed beside this one) has other fields
    let status: Value = reqwest::get(format!("{http}/v1/status"))
        .await?
        .json()
        .await?;
    let base = status["clock_s"].as_f64().map_or(0.0, |c| c.ceil() + 1.0);
    let start = Instant::now();
    let sent: std::sync::Arc<std::sync::Mutex<Vec<(f64, Instant)>>> = Default::default();
    let sent2 = sent.clone();
    let deadline = tokio::time::Instant::from_std(start + Duration::from_secs_f64(seconds + 3.0));
    let reader = tokio::spawn(async move {
        // the write half stays: the pongs to the daemon's pings go out through it
        let (_tx, mut rx) = stream.split();
        let mut lat = Vec::new();
        let mut preds = 0usize;
        while let Ok(Some(Ok(m))) = tokio::time::timeout_at(deadline, rx.next()).await {
            // the daemon pings every server.ws_ping_interval_s; the reader stopped at the first
            // ping before, and timed only the ticks of the first 10 s
            let Message::Text(t) = m else {
                continue;
            };
            let v: Value = serde_json::from_str(&t).unwrap();
            let t0 = v["t0"].as_f64().unwrap();
            let n_p = v["predictions"].as_array().map_or(0, |a| a.len());
            preds += n_p;
            if n_p == 0 {
                continue;
            }
            let s = sent2.lock().unwrap();
            // the frame that made the tick due: first one at or after t0 + 0.1 s
            if let Some((_, at)) = s.iter().find(|(ts, _)| *ts >= t0 + 0.1 - 1e-6) {
                lat.push(at.elapsed().as_secs_f64() * 1e3);
            }
        }
        (lat, preds)
    });
    let mut frames = 0usize;
    let mut k = 0usize;
    loop {
        let t_rel = k as f64 * 0.1;
        if t_rel > seconds {
            break;
        }
        tokio::time::sleep_until((start + Duration::from_secs_f64(t_rel)).into()).await;
        let t = base + t_rel;
        let batch: Vec<WireUpdate> = (0..n)
            .map(|v| {
                let mut u = deeptrack::synth::update(v, n, lanes, t_rel);
                u.t = t;
                u.wire()
            })
            .collect();
        tx.send(Message::Text(serde_json::to_string(&batch)?.into()))
            .await?;
        sent.lock().unwrap().push((t, Instant::now()));
        frames += 1;
        k += 1;
    }
    let elapsed = start.elapsed().as_secs_f64();
    let (mut lat, preds) = reader.await?;
    lat.sort_by(f64::total_cmp);
    let pct = |q: f64| {
        if lat.is_empty() {
            f64::NAN
        } else {
            lat[((lat.len() - 1) as f64 * q).round() as usize]
        }
    };
    println!(
        "vehicles {n}: {:.0} updates/s over {elapsed:.1} s ({frames} frames), {preds} predictions, \
         update-to-prediction p50 {:.1} ms, p99 {:.1} ms ({} ticks)",
        (frames * n) as f64 / elapsed,
        pct(0.5),
        pct(0.99),
        lat.len()
    );
    Ok(())
}
