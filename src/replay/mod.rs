//! `deeptrack replay`: stream a recording through a running daemon and score its predictions online.
//!
//! The recording is converted to the ingest schema (metres, road frame), sent over `/v1/ingest` one
//! frame (rows of equal time) per message, in time order, at the chosen speed; the prediction stream
//! is scored against the recording's own trajectories. Sensor times are shifted by a whole multiple of
//! 1000 s past the daemon's clock, so a replay never collides with earlier data and keeps the daemon's
//! tick grid; at `--speed max` the daemon ticks on sensor time only, so scores are reproducible.
//!
//! A recording in site coordinates (SUMO FCD, [`recording::fcd`]) is sent as `e`/`n` with its
//! heading and speed, and scored on the map: each predicted point's `map` position and Gaussian
//! against the recording's own world position.
//!
//! With `--send sdsm|cpm` ([`standards`]) the frames go out as the object lists roadside units
//! send, through the daemon's site map, and are scored as the same frames sent as JSON.
//!
//! With `--faults` ([`faults`]) the recording is sent with tracker faults (drops, id swaps, delivery
//! jitter and delay, position noise) and still scored against the clean recording. The daemon's own live scores
//! (`GET /v1/quality`, read before and after) are reported beside the replay's.

pub mod alerts;
pub mod client;
pub mod faults;
pub mod plan;
pub mod score;
pub mod standards;
pub mod stream;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context, Result};
use futures::{SinkExt, StreamExt};
use serde::Serialize;
use tokio_tungstenite::tungstenite::Message;

use crate::api::TickResult;
use crate::recording::{self, Format, Recording};
use client::Client;
use plan::Plan;
pub use score::{live_delta, round6, Live};
use score::{Owners, Scores, Truth};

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
    /// The messages' form: ingest JSON, or SDSM / CPM through the site map.
    pub send: standards::Sender,
    /// Reset the daemon's mixture first (`--fresh`): the replay starts from nothing learned.
    pub fresh: bool,
    /// Score the alerts against these conflicts and zone entries (`--conflicts`, `--zones-config`).
    pub alert_truth: Option<alerts::AlertTruth>,
}

/// The figures of a replay (`--json` writes this).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Report {
    pub file: String,
    pub format: String,
    /// The messages' form (json, sdsm, cpm).
    pub sent_as: String,
    pub n_updates: usize,
    pub n_rejected: usize,
    pub n_ticks: usize,
    /// Ticks made due by the replay's accepted updates, between the first and the last received,
    /// that never reached its stream (a gap in the recording makes none due): the daemon skipped
    /// them for it (its stream budget, `deeptrack_stream_budget_skips_total`, which the
    /// sender paces under, but shares with any other reader of the same source) or never ran
    /// them. Their vehicles are not scored, and coverage falls by as much.
    pub n_ticks_missed: usize,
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
    /// The live rule recomputed from the published stream ([`score::observed`]): scored
    /// predictions and their RMSE and 95 % share per horizon; `live` must equal these.
    pub n_observed: u64,
    pub observed_rmse_m: Vec<f64>,
    pub observed_inside_95: Vec<f64>,
    pub faults: Option<faults::Faults>,
    pub fault_stats: Option<faults::FaultStats>,
    /// The alerts against what happened (with `--conflicts` or `--zones-config`).
    pub alerts: Option<alerts::AlertScore>,
    /// Timing fields (differ between runs).
    pub updates_per_s: f64,
    pub latency_ms: Latency,
    pub wall_s: f64,
}

#[derive(Debug, Clone, Serialize, PartialEq, Default)]
pub struct Latency {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let k = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[k]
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

/// Runs a replay against a daemon and scores it: connect, send while collecting the stream, score.
pub async fn run(args: &ReplayArgs) -> Result<Report> {
    let mut rec = load(args)?;
    let client = Client::new(&args.url, args.token.clone())?;
    // a replay starts on an empty scene
    let status = client.status_on_empty_scene().await?;
    let closed = plan::close_pauses(&mut rec.rows, status.max_lead_s);
    if !closed.shifts.is_empty() {
        tracing::info!(
            n_pauses = closed.shifts.len(),
            "the recording's pauses longer than the daemon's scene.max_lead_s ({} s) are closed to a few seconds",
            status.max_lead_s
        );
    }
    let alert_truth = args.alert_truth.as_ref().map(|a| a.moved(&closed));
    if args.fresh {
        client.reset_mixture().await?;
    }
    let mut plan = Plan::new(&status, &rec, args.send.earliest_s())?;
    plan.id_prefix = args.send.id_prefix();
    let quality_before = client.quality().await;
    let injected = args.faults.as_ref().map(|f| faults::inject(&rec.rows, f));
    let frames = plan.frames(&rec.rows, injected.as_ref())?;
    let stream = client.socket("/v1/predictions/stream").await?;
    let (mut tx, acks) = client.socket("/v1/ingest").await?.split();
    let (_stream_tx, stream_rx) = stream.split();
    let pace = stream::Pace::new(plan.first_tick, &status);
    let collector = tokio::spawn(stream::collect(stream_rx, plan.clone(), pace.clone()));
    let ack_reader = tokio::spawn(stream::read_acks(acks, pace.clone()));
    let bar = progress_bar(args.progress, frames.len());
    let start = Instant::now();
    let how = stream::How {
        speed: args.speed,
        sender: &args.send,
        pause: stream::Pause::of(&status),
    };
    let sent_at = stream::send(&mut tx, &frames, &how, &plan, &pace, &bar).await?;
    bar.finish_and_clear();
    let send_s = start.elapsed().as_secs_f64();
    let ticks = collected(collector, &plan).await?;
    let wall_s = start.elapsed().as_secs_f64();
    let _ = tx.send(Message::Close(None)).await;
    let acks = tokio::time::timeout(Duration::from_secs(5), ack_reader)
        .await
        .unwrap_or(Ok(stream::Acks::default()))?;
    let n_ticks_missed = missed(&ticks, &pace.due());
    warn_rejected(&acks, closed.shifts.len(), how.pause.is_some());
    let live = match (&quality_before, client.quality().await) {
        (b, Some(a)) => live_delta(b.as_ref(), &a),
        _ => None,
    };
    let truth = Truth::new(&rec.rows);
    let owners = Owners {
        injected: injected.as_ref(),
        faults: args.faults.as_ref(),
    };
    let scores = Scores::of(ticks.iter().map(|(_, t)| t), &truth, &plan, &owners);
    let observed = score::observed(ticks.iter().map(|(_, t)| t), &plan);
    let alert_score = alert_truth
        .as_ref()
        .map(|a| alerts::score(ticks.iter().map(|(_, t)| t), &rec.rows, a, &plan));
    let timing = Timing {
        latency_ms: latency(&ticks, &sent_at, &plan),
        updates_per_s: rec.rows.len() as f64 / send_s.max(1e-9),
        wall_s,
    };
    let facts = Facts {
        rec: &rec,
        args,
        n_rejected: acks.rejected,
        n_ticks: ticks.len(),
        n_ticks_missed,
        eligible: truth.eligible(&plan),
        live,
        observed,
        fault_stats: injected.map(|i| i.stats),
        alerts: alert_score,
    };
    Ok(report(facts, &scores, &plan, timing))
}

/// The stream's ticks, once its last is in (at most 120 s after the last update); an error where
/// a recording in site coordinates came back without a single map point.
async fn collected(
    collector: tokio::task::JoinHandle<Result<Vec<(Instant, TickResult)>, String>>,
    plan: &Plan,
) -> Result<Vec<(Instant, TickResult)>> {
    let ticks = match tokio::time::timeout(Duration::from_secs(120), collector).await {
        Ok(r) => r?.map_err(|e| anyhow::anyhow!("prediction stream incomplete: {e}"))?,
        Err(_) => bail!(
            "the daemon did not publish tick {} within 120 s after the last update",
            plan.last_tick
        ),
    };
    let unmapped = |t: &(Instant, TickResult)| t.1.predictions.iter().all(|p| p.map0.is_none());
    if plan.coords == recording::Coords::Site && ticks.iter().all(unmapped) {
        bail!("no prediction came back on a map: a recording in site coordinates (SUMO FCD) needs a daemon with a [site] map of the same network");
    }
    Ok(ticks)
}

/// Warns of the updates the daemon rejected and, where pauses of the recording were closed
/// ([`plan::close_pauses`]) but the daemon does not report its `scene.stale_timeout_s` (older than
/// that field), why: the replay could not wait at them ([`stream::Pause`]), and the daemon refuses
/// what follows one until its clock re-anchors.
fn warn_rejected(acks: &stream::Acks, pauses: usize, waited: bool) {
    let Some(e) = &acks.first_error else {
        return;
    };
    tracing::warn!(first = %e, n_rejected = acks.rejected, "the daemon rejected updates");
    if pauses > 0 && !waited {
        tracing::warn!(
            n_pauses = pauses,
            "the daemon does not report its scene.stale_timeout_s: the replay did not wait at the \
             recording's pauses, and after one the daemon refuses updates (time_ahead) until its \
             clock re-anchors"
        );
    }
}

/// The ticks accepted updates made due (`due`) that never reached the stream, between the first
/// and the last tick received, warned of: the daemon skipped them for this client or did not run
/// them, and their vehicles go unscored. Ticks no accepted update made due (a gap in the
/// recording, updates refused until the daemon's clock re-anchored) are not owed.
fn missed(ticks: &[(Instant, TickResult)], due: &std::collections::BTreeSet<i64>) -> usize {
    let got: std::collections::BTreeSet<i64> = ticks.iter().map(|(_, t)| t.tick).collect();
    let (Some(&first), Some(&last)) = (got.first(), got.last()) else {
        return 0;
    };
    let n = due.range(first..=last).filter(|g| !got.contains(g)).count();
    if n > 0 {
        tracing::warn!(
            n_ticks_missed = n,
            "ticks missing from the replay's stream: the daemon skipped them for this client (its \
             stream budget, shared with another reader of this source?) or did not run them"
        );
    }
    n
}

fn progress_bar(show: bool, n: usize) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let b = indicatif::ProgressBar::new(n as u64);
    if let Ok(style) =
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} frames  {per_sec}  eta {eta}")
    {
        b.set_style(style);
    }
    b
}

/// Update-to-prediction latency: from sending the frame that made each tick due to receiving it.
fn latency(ticks: &[(Instant, TickResult)], sent_at: &[(f64, Instant)], plan: &Plan) -> Latency {
    let mut l: Vec<f64> = ticks
        .iter()
        .filter_map(|(recv, tick)| {
            let trigger = tick.t0 + plan.delay - plan.eps;
            let k = sent_at.partition_point(|(t, _)| *t < trigger);
            sent_at
                .get(k)
                .map(|(_, s)| recv.duration_since(*s).as_secs_f64() * 1e3)
        })
        .collect();
    l.sort_by(f64::total_cmp);
    Latency {
        p50: percentile(&l, 0.5),
        p99: percentile(&l, 0.99),
        max: l.last().copied().unwrap_or(0.0),
    }
}

/// The timing figures of a run.
struct Timing {
    latency_ms: Latency,
    updates_per_s: f64,
    wall_s: f64,
}

/// What a run knows besides its scores.
struct Facts<'a> {
    rec: &'a Recording,
    args: &'a ReplayArgs,
    n_rejected: usize,
    n_ticks: usize,
    n_ticks_missed: usize,
    eligible: usize,
    live: Option<Live>,
    observed: [crate::quality::Acc; 5],
    fault_stats: Option<faults::FaultStats>,
    alerts: Option<alerts::AlertScore>,
}

fn report(f: Facts, s: &Scores, plan: &Plan, t: Timing) -> Report {
    let nf = s.n.max(1) as f64;
    let per_h =
        |g: &dyn Fn(&crate::quality::Acc) -> f64| s.horizons.iter().map(|a| round6(g(a))).collect();
    Report {
        file: f.args.path.display().to_string(),
        format: format!("{:?}", f.rec.format),
        sent_as: f.args.send.name().into(),
        n_updates: f.rec.rows.len(),
        n_rejected: f.n_rejected,
        n_ticks: f.n_ticks,
        n_ticks_missed: f.n_ticks_missed,
        n_predictions: s.n_predictions,
        n_scored: s.n,
        n_eligible: f.eligible,
        coverage: round6(s.n as f64 / f.eligible.max(1) as f64),
        rmse_m: per_h(&|a| score_rmse(a)),
        ade_m: round6(s.ade / nf),
        fde_m: round6(s.fde / nf),
        nll: round6(s.nll / (nf * plan.fut_len as f64)),
        inside_1sigma: per_h(&|a| crate::quality::score::share(a.in1, a.n.max(1))),
        inside_95: per_h(&|a| crate::quality::score::share(a.in95, a.n.max(1))),
        served_by: s.served_by.clone(),
        n_coasted: s.n_coasted,
        n_backwards_points: s.n_backwards,
        live: f.live,
        n_observed: f.observed[0].n,
        observed_rmse_m: f.observed.iter().map(|a| round6(score_rmse(a))).collect(),
        observed_inside_95: f
            .observed
            .iter()
            .map(|a| round6(crate::quality::score::share(a.in95, a.n.max(1))))
            .collect(),
        faults: f.args.faults.clone(),
        fault_stats: f.fault_stats,
        alerts: f.alerts,
        updates_per_s: t.updates_per_s,
        latency_ms: t.latency_ms,
        wall_s: t.wall_s,
    }
}

/// RMSE of a horizon, 0 when nothing was scored (as the report always had it).
fn score_rmse(a: &crate::quality::Acc) -> f64 {
    crate::quality::score::rmse(a.se, a.n.max(1))
}

/// The final table.
pub fn table(r: &Report) -> String {
    let mut s = String::new();
    s += &format!(
        "replay of {} ({}, sent as {})\n",
        r.file, r.format, r.sent_as
    );
    s += &format!(
        "  updates sent {} ({} rejected), ticks {}, predictions {}, scored {} of {} eligible (coverage {:.3})\n",
        r.n_updates, r.n_rejected, r.n_ticks, r.n_predictions, r.n_scored, r.n_eligible, r.coverage
    );
    if r.n_ticks_missed > 0 {
        s += &format!(
            "  ticks missing from the stream: {} (skipped for this client by the daemon's stream budget, shared with another reader of this source, or not run); replay slower or alone\n",
            r.n_ticks_missed
        );
    }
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
    s += &format!(
        "  scored as the daemon observes (its stream's own positions): {}, RMSE {}\n",
        r.n_observed,
        share(&r.observed_rmse_m)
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
            "  faults: drop {} (burst {}), swap {}, jitter {} ms, delay {} ms for {}, position noise {} m white + {} m drift ({} s): {} of {} samples dropped, {} swaps, {} delayed, {} displaced\n",
            f.drop, f.burst, f.swap, f.jitter_ms, f.delay_ms, f.delay_share, f.noise_m, f.drift_m, f.drift_tau_s,
            st.dropped, st.samples, st.swaps, st.delayed, st.displaced
        );
    }
    if let Some(a) = &r.alerts {
        s += &alert_lines(a);
    }
    s += &format!(
        "  client: {:.0} updates/s, update-to-prediction latency p50 {:.1} ms, p99 {:.1} ms; wall {:.1} s\n",
        r.updates_per_s, r.latency_ms.p50, r.latency_ms.p99, r.wall_s
    );
    s
}

/// The summary's lines on the alerts against what happened.
fn alert_lines(a: &alerts::AlertScore) -> String {
    format!(
        "  alerts raised: {}\n  conflicts (TTC <= truth limit): {} of {} recalled ({:.3}), median lead {:.2} s; conflict alerts {}: precision {:.3}, F1 {:.3}, false alarms {} ({:.3} per 100 vehicle-minutes of {:.1})\n  zone entries: {} of {} alerted >= 2 s before ({:.3}), median lead {:.2} s\n  hard braking: {} of {} alerted by the tick that measures it, {} >= 1 s before, median lead {:.2} s; braking alerts {}: precision {:.3}\n",
        a.raised.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", "),
        a.n_recalled, a.n_conflicts, a.recall, a.lead_s_median, a.n_conflict_alerts, a.precision, a.f1,
        a.false_alarms, a.false_alarms_per_100_vehicle_minutes, a.vehicle_minutes,
        a.n_zone_entries_alerted_2s, a.n_zone_entries, a.zone_alerted_2s_share, a.zone_lead_s_median,
        a.n_braking_alerted, a.n_braking_events, a.n_braking_alerted_1s, a.braking_lead_s_median,
        a.n_braking_alerts, a.braking_precision
    )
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

#[cfg(test)]
mod tests {
    use super::*;

    fn ticks(gs: &[i64]) -> Vec<(Instant, TickResult)> {
        (gs.iter())
            .map(|&g| {
                let t = TickResult {
                    tick: g,
                    ..Default::default()
                };
                (Instant::now(), t)
            })
            .collect()
    }

    /// Only the ticks the replay's accepted updates made due are owed, between the first and the
    /// last received: a gap in the recording owes none, and a daemon's absurd tick numbers cost no
    /// arithmetic.
    #[test]
    fn missed_ticks_are_the_due_ones_that_never_came() {
        let due = |g: &[i64]| {
            g.iter()
                .copied()
                .collect::<std::collections::BTreeSet<i64>>()
        };
        assert_eq!(missed(&ticks(&[]), &due(&[1, 2])), 0);
        assert_eq!(missed(&ticks(&[3, 4, 5]), &due(&[3, 4, 5])), 0);
        assert_eq!(missed(&ticks(&[3, 5, 9]), &due(&[3, 4, 5, 6, 7, 8, 9])), 4);
        // a recording gap between 5 and 9: nothing due there, nothing owed
        assert_eq!(missed(&ticks(&[3, 4, 5, 9]), &due(&[3, 4, 5, 9])), 0);
        // due before the first or after the last tick received: the stream's ends, not gaps
        assert_eq!(missed(&ticks(&[4, 5]), &due(&[2, 3, 4, 5, 6])), 0);
        assert_eq!(missed(&ticks(&[9, 3, 4]), &due(&[3, 4, 9])), 0);
        assert_eq!(
            missed(
                &ticks(&[i64::MIN, i64::MAX]),
                &due(&[i64::MIN, 0, i64::MAX])
            ),
            1
        );
    }
}
