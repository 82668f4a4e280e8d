//! `deeptrack replay`: stream a recording through a running daemon and score its predictions online.
//!
//! The recording is converted to the ingest schema (metres, road frame), sent over `/v1/ingest` one
//! frame (rows of equal time) per message, in time order, at the chosen speed; the prediction stream
//! is scored against the recording's own trajectories. Sensor times are shifted by a whole multiple of
//! 1000 s past the daemon's clock, so a replay never collides with earlier data and keeps the daemon's
//! tick grid; at `--speed max` the daemon ticks on sensor time only, so scores are reproducible.
//!
//! With `--faults` ([`faults`]) the recording is sent with tracker faults (drops, id swaps, delivery
//! jitter and delay) and still scored against the clean recording. The daemon's own live scores
//! (`GET /v1/quality`, read before and after) are reported beside the replay's.

pub mod faults;

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context, Result};
use futures::{SinkExt, StreamExt};
use serde::Serialize;
use serde_json::{json, Value};
use tokio_tungstenite::tungstenite::Message;

use crate::model::INTERFACE_VERSION;
use crate::publish::TickResult;
use crate::recording::{self, Format, Recording, Row};

#[derive(Debug, Clone)]
pub struct ReplayArgs {
    pub path: PathBuf,
    pub format: Option<Format>,
    pub url: String,
    /// Real-time multiple; None = as fast as the daemon takes it.
    pub speed: Option<f64>,
    pub from_s: f64,
    pub duration_s: Option<f64>,
    pub progress: bool,
    /// Bearer token (ingest + read roles) of an authenticated daemon.
    pub token: Option<String>,
    /// Tracker faults to inject.
    pub faults: Option<faults::Faults>,
}

/// The figures of a replay (`--json` writes this).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Report {
    pub file: String,
    pub format: String,
    pub n_updates: usize,
    pub n_rejected: usize,
    pub n_ticks: usize,
    pub n_predictions: usize,
    pub n_scored: usize,
    pub n_eligible: usize,
    pub coverage: f64,
    pub rmse_m: Vec<f64>,
    pub ade_m: f64,
    pub fde_m: f64,
    pub nll: f64,
    /// Per horizon (1..5 s): the share of truths inside the predicted Gaussian's 1-sigma ellipse
    /// (Mahalanobis distance <= 1; 39.3 % for a calibrated 2-d Gaussian) and 95 % ellipse.
    pub inside_1sigma: Vec<f64>,
    pub inside_95: Vec<f64>,
    /// Published predictions by the model that produced them (network, cv, decay).
    pub served_by: std::collections::BTreeMap<String, usize>,
    /// Published predictions of coasted vehicles.
    pub n_coasted: usize,
    /// Served points behind the previous point (or the current position) along the road.
    pub n_backwards_points: usize,
    /// The daemon's own live scores of this replay (difference of `/v1/quality` totals).
    pub live: Option<Live>,
    pub faults: Option<faults::Faults>,
    pub fault_stats: Option<faults::FaultStats>,
    /// Timing fields (differ between runs).
    pub updates_per_s: f64,
    pub latency_ms: Latency,
    pub wall_s: f64,
}

/// Live scores of the served predictions, as the daemon computed them.
#[derive(Debug, Clone, Serialize, PartialEq, Default)]
pub struct Live {
    pub n_scored: u64,
    pub rmse_m: Vec<f64>,
    pub inside_95: Vec<f64>,
    /// The same for the network and constant velocity, on the same vehicles and ticks.
    pub network_rmse_m: Vec<f64>,
    pub cv_rmse_m: Vec<f64>,
    pub decay_rmse_m: Vec<f64>,
}

/// The `total` sums of one model in a `/v1/quality` answer.
fn sums(q: &Value, model: &str) -> Option<(u64, Vec<f64>, Vec<f64>)> {
    let m = &q["total"][model];
    let n = m["n"].as_u64()?;
    let se = m["sum_se_m2"]
        .as_array()?
        .iter()
        .filter_map(Value::as_f64)
        .collect();
    let in95 = m["n_inside_95"]
        .as_array()?
        .iter()
        .filter_map(Value::as_f64)
        .collect();
    Some((n, se, in95))
}

/// Live scores from two `/v1/quality` reads (before and after a replay).
pub fn live_delta(before: &Value, after: &Value) -> Option<Live> {
    let d = |model: &str| -> Option<(u64, Vec<f64>, Vec<f64>)> {
        let (n0, se0, i0) = sums(before, model).unwrap_or((0, vec![0.0; 5], vec![0.0; 5]));
        let (n1, se1, i1) = sums(after, model)?;
        let n = n1.checked_sub(n0)?;
        let se = se1
            .iter()
            .zip(se0.iter().chain(std::iter::repeat(&0.0)))
            .map(|(a, b)| a - b)
            .collect();
        let i = i1
            .iter()
            .zip(i0.iter().chain(std::iter::repeat(&0.0)))
            .map(|(a, b)| a - b)
            .collect();
        Some((n, se, i))
    };
    let rmse = |n: u64, se: &[f64]| {
        se.iter()
            .map(|s| round6((s / n.max(1) as f64).sqrt()))
            .collect::<Vec<_>>()
    };
    let (n, se, i95) = d("served")?;
    Some(Live {
        n_scored: n,
        rmse_m: rmse(n, &se),
        inside_95: i95.iter().map(|c| round6(c / n.max(1) as f64)).collect(),
        network_rmse_m: d("network")
            .map(|(n, se, _)| rmse(n, &se))
            .unwrap_or_default(),
        cv_rmse_m: d("cv").map(|(n, se, _)| rmse(n, &se)).unwrap_or_default(),
        decay_rmse_m: d("decay")
            .map(|(n, se, _)| rmse(n, &se))
            .unwrap_or_default(),
    })
}

#[derive(Debug, Clone, Serialize, PartialEq, Default)]
pub struct Latency {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

/// Per-vehicle ground truth, for interpolation at arbitrary times.
struct Truth {
    tracks: HashMap<String, Vec<(f64, f64, f64)>>,
}

impl Truth {
    fn new(rows: &[Row]) -> Truth {
        let mut tracks: HashMap<String, Vec<(f64, f64, f64)>> = HashMap::new();
        for r in rows {
            tracks
                .entry(r.id.to_string())
                .or_default()
                .push((r.t, r.x, r.y));
        }
        for v in tracks.values_mut() {
            v.sort_by(|a, b| a.0.total_cmp(&b.0));
            v.dedup_by(|b, a| b.0 == a.0);
        }
        Truth { tracks }
    }

    /// Grid span covered by a vehicle (same rule as the daemon and the Python builder).
    fn span(&self, id: &str, dt: f64, eps: f64) -> Option<(i64, i64)> {
        let v = self.tracks.get(id)?;
        let ga = ((v.first()?.0 - eps) / dt).ceil() as i64;
        let gb = ((v.last()?.0 + eps) / dt).floor() as i64;
        (gb >= ga).then_some((ga, gb))
    }

    fn at(&self, id: &str, t: f64) -> Option<(f64, f64)> {
        let v = self.tracks.get(id)?;
        let j = v.partition_point(|s| s.0 <= t);
        if j == 0 {
            return Some((v[0].1, v[0].2));
        }
        if j == v.len() {
            let l = v[v.len() - 1];
            return Some((l.1, l.2));
        }
        let (a, b) = (v[j - 1], v[j]);
        let w = t - a.0;
        Some((
            (b.1 - a.1) / (b.0 - a.0) * w + a.1,
            (b.2 - a.2) / (b.0 - a.0) * w + a.2,
        ))
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let k = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[k]
}

fn round6(x: f64) -> f64 {
    (x * 1e6).round() / 1e6
}

fn ws_url(http: &str, path: &str) -> String {
    let base = http.trim_end_matches('/');
    let base = base
        .strip_prefix("http://")
        .map(|r| format!("ws://{r}"))
        .unwrap_or_else(|| {
            base.strip_prefix("https://")
                .map(|r| format!("wss://{r}"))
                .unwrap_or_else(|| base.to_string())
        });
    format!("{base}{path}")
}

/// Reads the recording and keeps the rows of the requested window.
pub fn load(args: &ReplayArgs) -> Result<Recording> {
    ensure!(args.path.exists(), "{} does not exist", args.path.display());
    let mut rec = recording::read(&args.path, args.format)?;
    let to = args.duration_s.map_or(f64::INFINITY, |d| args.from_s + d);
    rec.rows.retain(|r| r.t >= args.from_s && r.t < to);
    ensure!(
        !rec.rows.is_empty(),
        "no rows between {} s and {} s",
        args.from_s,
        to
    );
    Ok(rec)
}

/// Runs a replay against a daemon and scores it.
pub async fn run(args: &ReplayArgs) -> Result<Report> {
    let rec = load(args)?;
    let http = reqwest::Client::builder()
        .timeout(Duration::from_secs(10))
        .build()?;
    let get_status = || async {
        let mut req = http.get(format!("{}/v1/status", args.url.trim_end_matches('/')));
        if let Some(t) = &args.token {
            req = req.bearer_auth(t);
        }
        req.send()
            .await
            .with_context(|| format!("daemon not reachable at {}", args.url))?
            .error_for_status()
            .context("daemon status")?
            .json::<Value>()
            .await
            .context("daemon status is not JSON")
    };
    // a replay starts on an empty scene: the vehicles of an earlier run would outvote its first
    // frames on the scene clock (the daemon's quiet fallback evicts them within seconds)
    let mut status = get_status().await?;
    let wait_until = Instant::now() + Duration::from_secs(30);
    while status["tracked"].as_u64().unwrap_or(0) > 0 && Instant::now() < wait_until {
        tokio::time::sleep(Duration::from_millis(100)).await;
        status = get_status().await?;
    }
    if status["tracked"].as_u64().unwrap_or(0) > 0 {
        tracing::warn!(tracked = %status["tracked"], "the daemon still tracks vehicles; replaying beside them");
    }
    // ids come back as `source/id` from an authenticated daemon
    let namespaced = status["authenticated"].as_bool().unwrap_or(false);
    let iface = &status["interface"];
    let version = status["interface_version"].as_str().unwrap_or("");
    ensure!(
        version == INTERFACE_VERSION,
        "the daemon serves model interface {version:?}, not {INTERFACE_VERSION:?}"
    );
    let dt = iface["dt_s"]
        .as_f64()
        .context("status lacks interface.dt_s")?;
    let fut_len = iface["fut_len"]
        .as_u64()
        .context("status lacks interface.fut_len")? as usize;
    let hist_len = iface["hist_len"]
        .as_u64()
        .context("status lacks interface.hist_len")? as i64;
    let steps_per_s = (1.0 / dt).round() as usize;
    ensure!(
        dt > 0.0 && ((1.0 / dt) - steps_per_s as f64).abs() < 1e-9 && fut_len >= 5 * steps_per_s,
        "model interface (dt {dt} s, {fut_len} future steps) does not fit scoring at 1..5 s"
    );
    let delay = status["tick_delay_s"].as_f64().unwrap_or(0.1);
    let eps = 1e-6;
    // the recording is shifted to start 1-2 s after the daemon's clock (whole seconds keep the tick
    // grid's phase): the daemon refuses updates more than max_lead_s ahead of its clock
    let r0 = rec.rows.first().map_or(0.0, |r| r.t);
    let base = match status["clock_s"].as_f64() {
        Some(c) => {
            let lead = status["max_lead_s"].as_f64().unwrap_or(f64::INFINITY);
            ensure!(
                lead >= 2.0,
                "the daemon's scene.max_lead_s is {lead} s; a replay on a warm daemon needs >= 2 s"
            );
            ((c - r0).ceil() + 1.0).max(0.0)
        }
        None => 0.0,
    };

    let get_quality = || async {
        let mut req = http.get(format!("{}/v1/quality", args.url.trim_end_matches('/')));
        if let Some(t) = &args.token {
            req = req.bearer_auth(t);
        }
        match req.send().await {
            Ok(r) if r.status().is_success() => r.json::<Value>().await.ok(),
            _ => None,
        }
    };
    let quality_before = get_quality().await;

    // messages: rows of equal time, in order; with faults, the rows as the faulty tracker delivers
    // them, one message per 10 ms of arrival time
    let injected = args.faults.as_ref().map(|f| faults::inject(&rec.rows, f));
    let mut frames: Vec<(f64, Vec<Value>)> = Vec::new();
    let as_json =
        |r: &Row| json!({"id": r.id, "t": r.t + base, "x": r.x, "y": r.y, "lane": r.lane});
    match &injected {
        None => {
            for r in &rec.rows {
                let u = as_json(r);
                match frames.last_mut() {
                    Some((t, v)) if *t == r.t => v.push(u),
                    _ => frames.push((r.t, vec![u])),
                }
            }
        }
        Some(inj) => {
            let slot = |a: f64| (a / 0.01).floor() as i64;
            let mut cur: Option<i64> = None;
            for (a, r) in &inj.sends {
                let u = as_json(r);
                match frames.last_mut() {
                    Some((_, v)) if cur == Some(slot(*a)) => v.push(u),
                    _ => {
                        cur = Some(slot(*a));
                        frames.push((*a, vec![u]));
                    }
                }
            }
        }
    }
    ensure!(!frames.is_empty(), "every sample was dropped");
    let t_last = rec
        .rows
        .iter()
        .map(|r| r.t)
        .fold(f64::NEG_INFINITY, f64::max);
    let last_tick = (((t_last + base) - delay + eps) / dt).floor() as i64;
    let t_first_row = rec.rows.iter().map(|r| r.t).fold(f64::INFINITY, f64::min);
    let first_tick = (((t_first_row + base) - eps) / dt).ceil() as i64;

    let ws_request = |path: &str| -> Result<_> {
        use tokio_tungstenite::tungstenite::client::IntoClientRequest;
        let mut req = ws_url(&args.url, path).into_client_request()?;
        if let Some(t) = &args.token {
            req.headers_mut()
                .insert("authorization", format!("Bearer {t}").parse()?);
        }
        Ok(req)
    };
    let (stream, _) = tokio_tungstenite::connect_async(ws_request("/v1/predictions/stream")?)
        .await
        .context("connecting to the prediction stream")?;
    let (ingest, _) = tokio_tungstenite::connect_async(ws_request("/v1/ingest")?)
        .await
        .context("connecting to ingest")?;
    let (mut tx, mut acks) = ingest.split();
    let (_stream_tx, mut stream_rx) = stream.split();

    // collect ticks until the last one this replay makes due
    // Err: the stream ended first (the daemon drops a client that lags too far behind, with a close
    // frame that says so), so a partial score is never reported as a whole one
    // the latest tick the collector has read: the sender keeps at most MAX_IN_FLIGHT ticks ahead of
    // it, so that at --speed max the daemon never finds this client too far behind its stream
    let read_tick = std::sync::Arc::new(std::sync::atomic::AtomicI64::new(first_tick - 1));
    let read_tick_c = read_tick.clone();
    let collector = tokio::spawn(async move {
        let read_tick = read_tick_c;
        let mut out: Vec<(Instant, TickResult)> = Vec::new();
        let mut closed = String::from("the stream ended");
        while let Some(msg) = stream_rx.next().await {
            let t = match msg {
                Ok(Message::Text(t)) => t,
                Ok(Message::Close(frame)) => {
                    if let Some(f) = frame {
                        closed = format!("the daemon closed the stream: {}", f.reason);
                    }
                    break;
                }
                Ok(_) => continue,
                Err(e) => {
                    closed = format!("stream error: {e}");
                    break;
                }
            };
            let Ok(tick) = serde_json::from_str::<TickResult>(&t) else {
                continue;
            };
            if tick.tick < first_tick {
                continue; // the daemon catching up from earlier data
            }
            let done = tick.tick >= last_tick;
            read_tick.fetch_max(tick.tick, std::sync::atomic::Ordering::SeqCst);
            out.push((Instant::now(), tick));
            if done {
                return Ok(out);
            }
        }
        Err(format!(
            "{closed} after {} of the replay's ticks, before tick {last_tick}",
            out.len()
        ))
    });
    // pacing state: the tick each sent message can make due (in order), how many were acked, and the
    // latest tick made due by an accepted message
    let pace = std::sync::Arc::new(Pace::default());
    let pace_a = pace.clone();
    let ack_reader = tokio::spawn(async move {
        let pace = pace_a;
        let (mut accepted, mut rejected) = (0usize, 0usize);
        let mut first_error: Option<String> = None;
        // pings and other control frames come between the acks (the daemon pings every
        // server.ws_ping_interval_s): skip them, stop at the close
        while let Some(Ok(m)) = acks.next().await {
            let t = match m {
                Message::Text(t) => t,
                Message::Close(_) => break,
                _ => continue,
            };
            if let Ok(v) = serde_json::from_str::<Value>(&t) {
                let n = v["accepted"].as_u64().unwrap_or(0);
                pace.acked(n > 0);
                accepted += n as usize;
                let r = v["rejected"].as_array().map_or(0, |a| a.len());
                rejected += r;
                if first_error.is_none() {
                    first_error = v["reason"].as_str().map(str::to_string).or_else(|| {
                        v["rejected"]
                            .get(0)
                            .and_then(|x| x["reason"].as_str())
                            .map(str::to_string)
                    });
                }
            }
        }
        (accepted, rejected, first_error)
    });

    let bar = if args.progress {
        let b = indicatif::ProgressBar::new(frames.len() as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:40} {pos}/{len} frames  {per_sec}  eta {eta}",
            )
            .unwrap(),
        );
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let start = Instant::now();
    let t_first = frames[0].0;
    let n_updates = rec.rows.len();
    let mut sent_at: Vec<(f64, Instant)> = Vec::with_capacity(frames.len());
    for (t, batch) in frames {
        if let Some(s) = args.speed {
            let due = start + Duration::from_secs_f64((t - t_first) / s);
            tokio::time::sleep_until(due.into()).await;
        }
        // the tick this frame can make due; wait (bounded) while the stream reader is far behind
        // what the daemon accepted, or too many messages are unacknowledged
        let makes_due = ((t + base - delay + eps) / dt).floor() as i64;
        let wait_until = Instant::now() + Duration::from_secs(2);
        while pace.too_far(read_tick.load(std::sync::atomic::Ordering::SeqCst))
            && Instant::now() < wait_until
        {
            tokio::time::sleep(Duration::from_micros(200)).await;
        }
        pace.sent(makes_due);
        tx.send(Message::Text(Value::Array(batch).to_string().into()))
            .await
            .context("sending updates")?;
        sent_at.push((t + base, Instant::now()));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let send_s = start.elapsed().as_secs_f64();
    let ticks = match tokio::time::timeout(Duration::from_secs(120), collector).await {
        Ok(r) => r?.map_err(|e| anyhow::anyhow!("prediction stream incomplete: {e}"))?,
        Err(_) => {
            bail!("the daemon did not publish tick {last_tick} within 120 s after the last update")
        }
    };
    let wall_s = start.elapsed().as_secs_f64();
    let _ = tx.send(Message::Close(None)).await;
    let (_accepted, n_rejected, first_error) =
        tokio::time::timeout(Duration::from_secs(5), ack_reader)
            .await
            .unwrap_or(Ok((0, 0, None)))?;
    if let Some(e) = &first_error {
        tracing::warn!(first = %e, n_rejected, "the daemon rejected updates");
    }

    // scoring
    let quality_after = get_quality().await;
    let live = match (&quality_before, &quality_after) {
        (Some(b), Some(a)) => live_delta(b, a),
        _ => None,
    };
    let truth = Truth::new(&rec.rows);
    let base_tick = (base / dt).round() as i64;
    let h = hist_len - 1;
    let f = fut_len as i64;
    let mut eligible = 0usize;
    for id in truth.tracks.keys() {
        if let Some((ga, gb)) = truth.span(id, dt, eps) {
            let lo = (ga + h).max(first_tick - base_tick);
            let hi = (gb - f).min(last_tick - base_tick);
            if hi >= lo {
                eligible += (hi - lo + 1) as usize;
            }
        }
    }
    let horizons: Vec<usize> = (1..=5).map(|s| s * steps_per_s - 1).collect();
    let mut se = [0.0; 5];
    let (mut in1, mut in95) = ([0usize; 5], [0usize; 5]);
    let (mut ade, mut fde, mut nll, mut n) = (0.0, 0.0, 0.0, 0usize);
    let mut latencies = Vec::new();
    let mut n_predictions = 0;
    let mut served_by = std::collections::BTreeMap::new();
    let (mut n_coasted, mut n_backwards) = (0usize, 0usize);
    for (recv, tick) in &ticks {
        // latency: from sending the frame that made this tick due to receiving the tick
        let trigger = tick.t0 + delay - eps;
        let k = sent_at.partition_point(|(t, _)| *t < trigger);
        if let Some((_, s)) = sent_at.get(k) {
            latencies.push(recv.duration_since(*s).as_secs_f64() * 1e3);
        }
        let g = tick.tick - base_tick;
        for p in &tick.predictions {
            n_predictions += 1;
            *served_by.entry(p.model.clone()).or_insert(0usize) += 1;
            n_coasted += usize::from(p.coasted_s > 0.0);
            let mut prev = p.y0;
            for q in &p.points {
                n_backwards += usize::from(q.y < prev - 1e-6);
                prev = q.y;
            }
            let id = if namespaced {
                p.id.split_once('/').map_or(p.id.as_str(), |(_, i)| i)
            } else {
                p.id.as_str()
            };
            // with id swaps: the vehicle that held this tracker id when the tick was built, or
            // shortly before or after (delivery jitter and delay decide what the daemon had heard):
            // the one whose position at t0 is nearest the prediction's origin, as a tracking
            // evaluation associates by position
            let owner;
            let id = match (&injected, id.parse::<i64>(), &args.faults) {
                (Some(inj), Ok(ext), Some(f)) => {
                    let t = tick.t0 - base;
                    let late = delay + (f.jitter_ms + f.delay_ms) / 1e3;
                    let cands = inj.owners_between(ext, t - dt, t + late);
                    let best = cands
                        .iter()
                        .filter_map(|c| {
                            let (x, y) = truth.at(&c.to_string(), t)?;
                            Some(((x - p.x0).hypot(y - p.y0), *c))
                        })
                        .min_by(|a, b| a.0.total_cmp(&b.0))
                        .map_or(cands[0], |b| b.1);
                    owner = best.to_string();
                    owner.as_str()
                }
                _ => id,
            };
            let Some((ga, gb)) = truth.span(id, dt, eps) else {
                continue;
            };
            if g < ga + h || g > gb - f || p.points.len() < fut_len {
                continue; // no full 5 s future in the recording
            }
            let mut d_sum = 0.0;
            for (k, pt) in p.points.iter().enumerate().take(fut_len) {
                let tt = (g + k as i64 + 1) as f64 * dt;
                let (tx_, ty) = truth.at(id, tt).unwrap();
                let (dx, dy) = (tx_ - pt.x, ty - pt.y);
                let d2 = dx * dx + dy * dy;
                d_sum += d2.sqrt();
                if k == fut_len - 1 {
                    fde += d2.sqrt();
                }
                let (sx, sy, r) = (pt.sigma_x, pt.sigma_y, pt.rho);
                let omr = 1.0 - r * r;
                let z = (dx / sx).powi(2) + (dy / sy).powi(2) - 2.0 * r * dx * dy / (sx * sy);
                if let Some(i) = horizons.iter().position(|&hk| hk == k) {
                    se[i] += d2;
                    let m2 = z / omr; // squared Mahalanobis distance
                    in1[i] += usize::from(m2 <= 1.0);
                    in95[i] += usize::from(m2 <= CHI2_95);
                }
                nll += z / (2.0 * omr)
                    + (sx * sy).ln()
                    + 0.5 * omr.ln()
                    + (2.0 * std::f64::consts::PI).ln();
            }
            ade += d_sum / fut_len as f64;
            n += 1;
        }
    }
    latencies.sort_by(f64::total_cmp);
    let nf = n.max(1) as f64;
    Ok(Report {
        file: args.path.display().to_string(),
        format: format!("{:?}", rec.format),
        n_updates,
        n_rejected,
        n_ticks: ticks.len(),
        n_predictions,
        n_scored: n,
        n_eligible: eligible,
        coverage: round6(n as f64 / eligible.max(1) as f64),
        rmse_m: se.iter().map(|s| round6((s / nf).sqrt())).collect(),
        ade_m: round6(ade / nf),
        fde_m: round6(fde / nf),
        nll: round6(nll / (nf * fut_len as f64)),
        inside_1sigma: in1.iter().map(|&c| round6(c as f64 / nf)).collect(),
        inside_95: in95.iter().map(|&c| round6(c as f64 / nf)).collect(),
        served_by,
        n_coasted,
        n_backwards_points: n_backwards,
        live,
        faults: args.faults.clone(),
        fault_stats: injected.map(|i| i.stats),
        updates_per_s: n_updates as f64 / send_s.max(1e-9),
        latency_ms: Latency {
            p50: percentile(&latencies, 0.5),
            p99: percentile(&latencies, 0.99),
            max: latencies.last().copied().unwrap_or(0.0),
        },
        wall_s,
    })
}

/// The replay's sender pacing (see `run`).
#[derive(Default)]
struct Pace {
    inner: std::sync::Mutex<(std::collections::VecDeque<i64>, i64)>,
}

impl Pace {
    fn sent(&self, makes_due: i64) {
        let mut g = crate::sync::lock(&self.inner);
        g.0.push_back(makes_due);
    }
    fn acked(&self, accepted: bool) {
        let mut g = crate::sync::lock(&self.inner);
        if let Some(d) = g.0.pop_front() {
            if accepted {
                g.1 = g.1.max(d);
            }
        }
    }
    fn too_far(&self, read_tick: i64) -> bool {
        let g = crate::sync::lock(&self.inner);
        g.0.len() > MAX_UNACKED || (g.1 != 0 && g.1 - read_tick > MAX_IN_FLIGHT)
    }
}

/// Messages the sender may have unacknowledged.
const MAX_UNACKED: usize = 4;

/// Ticks the sender may be ahead of the stream reader (the daemon drops a client lagging
/// `server.stream_max_lag_ticks`, 16 by default).
const MAX_IN_FLIGHT: i64 = 6;

/// The chi-square(2) 95 % quantile: a truth is inside the 95 % ellipse when its squared
/// Mahalanobis distance is at most this.
const CHI2_95: f64 = 5.991_464_547_107_979;

/// The final table.
pub fn table(r: &Report) -> String {
    let mut s = String::new();
    s += &format!("replay of {} ({})\n", r.file, r.format);
    s += &format!(
        "  updates sent {} ({} rejected), ticks {}, predictions {}, scored {} of {} eligible (coverage {:.3})\n",
        r.n_updates, r.n_rejected, r.n_ticks, r.n_predictions, r.n_scored, r.n_eligible, r.coverage
    );
    s += "  | RMSE 1 s | 2 s | 3 s | 4 s | 5 s | ADE | FDE | NLL |\n  |---|---|---|---|---|---|---|---|\n";
    s += &format!(
        "  | {} | {:.3} | {:.3} | {:.3} |\n",
        r.rmse_m
            .iter()
            .map(|x| format!("{x:.3}"))
            .collect::<Vec<_>>()
            .join(" | "),
        r.ade_m,
        r.fde_m,
        r.nll
    );
    let share = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.3}"))
            .collect::<Vec<_>>()
            .join(" / ")
    };
    s += &format!(
        "  inside the 1-sigma ellipse (1..5 s): {}; inside the 95 % ellipse: {}\n",
        share(&r.inside_1sigma),
        share(&r.inside_95)
    );
    s += &format!(
        "  served by: {}; coasted {}; points running backwards {}\n",
        r.served_by
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect::<Vec<_>>()
            .join(", "),
        r.n_coasted,
        r.n_backwards_points
    );
    if let Some(l) = &r.live {
        s += &format!(
            "  daemon's live score of the same stream: scored {}, RMSE {} (network {}, cv {}); inside 95 %: {}\n",
            l.n_scored,
            share(&l.rmse_m),
            share(&l.network_rmse_m),
            share(&l.cv_rmse_m),
            share(&l.inside_95)
        );
    }
    if let (Some(f), Some(st)) = (&r.faults, &r.fault_stats) {
        s += &format!(
            "  faults: drop {} (burst {}), swap {}, jitter {} ms, delay {} ms for {}: {} of {} samples dropped, {} swaps, {} delayed\n",
            f.drop, f.burst, f.swap, f.jitter_ms, f.delay_ms, f.delay_share, st.dropped, st.samples, st.swaps, st.delayed
        );
    }
    s += &format!(
        "  client: {:.0} updates/s, update-to-prediction latency p50 {:.1} ms, p99 {:.1} ms; wall {:.1} s\n",
        r.updates_per_s, r.latency_ms.p50, r.latency_ms.p99, r.wall_s
    );
    s
}

/// Parses `--speed`: a positive number or `max`.
pub fn parse_speed(s: &str) -> Result<Option<f64>> {
    if s == "max" {
        return Ok(None);
    }
    let v: f64 = s
        .parse()
        .with_context(|| format!("--speed {s:?}: a number or max"))?;
    ensure!(v > 0.0 && v.is_finite(), "--speed must be > 0");
    Ok(Some(v))
}
