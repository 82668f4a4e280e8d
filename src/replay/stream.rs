//! The replay's three concurrent parts on the daemon's two sockets: the sender (paced, and held
//! back while the daemon's stream runs ahead of this client's reading of it, or while what the
//! stream sent it nears the daemon's stream budget), the reader of the ingest acks, and the
//! collector of the prediction stream.

use std::collections::{BTreeSet, VecDeque};
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use futures::stream::{SplitSink, SplitStream};
use futures::{SinkExt, StreamExt};
use tokio_tungstenite::tungstenite::Message;

use super::client::Socket;
use super::plan::{Frame, Plan};
use crate::api::{IngestResponse, Status, TickResult};
use crate::http::bucket::Bucket;
use crate::sync::lock;

/// Messages the sender may have unacknowledged.
const MAX_UNACKED: usize = 4;

/// Ticks the sender may be ahead of the stream reader (the daemon drops a client lagging
/// `server.stream_max_lag_ticks`, 16 by default).
const MAX_IN_FLIGHT: i64 = 6;

/// The share of the daemon's stream budget the replay reads at most, and the seconds of it it may
/// read in a burst: under the daemon's own (its full rate, bursts of two seconds per source), so
/// the ticks the sender makes due while the stream's bytes are still on the way stay inside it.
const BUDGET_SHARE: f64 = 0.8;
const BUDGET_BURST_S: f64 = 1.0;

/// The sender's pacing state: the tick each sent message can make due (in order), the latest tick
/// made due by an accepted message, the latest tick the collector has read, and what the stream
/// may still send this client before the daemon's budget skips a tick for it. Also every tick an
/// accepted message made due: the ticks the stream owes the replay (a gap in the recording, or
/// updates the daemon refused, make none).
pub struct Pace {
    inner: Mutex<(VecDeque<i64>, i64)>,
    read_tick: AtomicI64,
    stream: Mutex<Option<StreamBytes>>,
    due: Mutex<BTreeSet<i64>>,
}

/// A mirror of the daemon's stream budget for this client, and the size of the last tick read.
struct StreamBytes {
    bucket: Bucket,
    last: f64,
}

impl Pace {
    /// `status`: the daemon's stream budgets (a daemon without them is not paced by bytes).
    pub fn new(first_tick: i64, status: &Status) -> Arc<Pace> {
        let budgets = [
            status.stream_bytes_per_s_per_source,
            status.stream_bytes_per_s,
        ];
        Pace::with_budget(first_tick, smaller_budget(budgets))
    }

    /// Paced under `budget` bytes a second of stream (None: not by bytes).
    fn with_budget(first_tick: i64, budget: Option<f64>) -> Arc<Pace> {
        let stream = budget.map(|b| StreamBytes {
            bucket: Bucket::full(BUDGET_SHARE * b, BUDGET_SHARE * b * BUDGET_BURST_S),
            last: 0.0,
        });
        Arc::new(Pace {
            inner: Mutex::new((VecDeque::new(), 0)),
            read_tick: AtomicI64::new(first_tick - 1),
            stream: Mutex::new(stream),
            due: Mutex::new(BTreeSet::new()),
        })
    }
    /// The ticks accepted messages made due (read once the acks are all in).
    pub fn due(&self) -> BTreeSet<i64> {
        lock(&self.due).clone()
    }
    fn sent(&self, makes_due: i64) {
        lock(&self.inner).0.push_back(makes_due);
    }
    fn acked(&self, accepted: bool) {
        let mut g = lock(&self.inner);
        if let Some(d) = g.0.pop_front() {
            if accepted {
                g.1 = g.1.max(d);
                lock(&self.due).insert(d);
            }
        }
    }
    fn read(&self, tick: i64, bytes: usize) {
        self.read_tick.fetch_max(tick, Ordering::SeqCst);
        if let Some(s) = lock(&self.stream).as_mut() {
            s.bucket.pay(bytes as f64);
            s.last = bytes as f64;
        }
    }
    fn too_far(&self) -> bool {
        let read = self.read_tick.load(Ordering::SeqCst);
        let g = lock(&self.inner);
        g.0.len() > MAX_UNACKED || (g.1 != 0 && g.1 - read > MAX_IN_FLIGHT)
    }
    /// Whether the next tick, as large as the last, would take the stream past its budget share.
    fn over_budget(&self) -> bool {
        lock(&self.stream)
            .as_mut()
            .is_some_and(|s| s.bucket.level() < s.last)
    }
}

/// The smaller of a daemon's stream budgets; one that is not a positive finite number (an absurd
/// or hostile status) is ignored, so it can neither stall the sender nor switch the pacing off.
fn smaller_budget(budgets: [Option<f64>; 2]) -> Option<f64> {
    (budgets.into_iter().flatten())
        .filter(|b| b.is_finite() && *b > 0.0)
        .reduce(f64::min)
}

/// Collects ticks until the last one the replay makes due, with their arrival instants. Err: the
/// stream ended first (the daemon drops a client that lags too far behind, with a close frame that
/// says so), so a partial score is never reported as a whole one.
pub async fn collect(
    mut rx: SplitStream<Socket>,
    plan: Plan,
    pace: Arc<Pace>,
) -> Result<Vec<(Instant, TickResult)>, String> {
    let mut out = Vec::new();
    let mut closed = String::from("the stream ended");
    while let Some(msg) = rx.next().await {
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
        pace.read(tick.tick, t.len());
        if tick.tick < plan.first_tick {
            continue; // the daemon catching up from earlier data
        }
        let done = tick.tick >= plan.last_tick;
        out.push((Instant::now(), tick));
        if done {
            return Ok(out);
        }
    }
    Err(format!(
        "{closed} after {} of the replay's ticks, before tick {}",
        out.len(),
        plan.last_tick
    ))
}

/// What the daemon said to the replay's updates.
#[derive(Debug, Default)]
pub struct Acks {
    pub accepted: usize,
    pub rejected: usize,
    pub first_error: Option<String>,
}

/// Reads the acks until the socket closes; pings and other control frames come between them (the
/// daemon pings every `server.ws_ping_interval_s`).
pub async fn read_acks(mut rx: SplitStream<Socket>, pace: Arc<Pace>) -> Acks {
    let mut acks = Acks::default();
    while let Some(Ok(m)) = rx.next().await {
        let t = match m {
            Message::Text(t) => t,
            Message::Close(_) => break,
            _ => continue,
        };
        let Ok(r) = serde_json::from_str::<IngestResponse>(&t) else {
            continue;
        };
        pace.acked(r.accepted > 0);
        acks.accepted += r.accepted;
        acks.rejected += r.rejected.len();
        if acks.first_error.is_none() {
            acks.first_error = r.first_reason().map(str::to_string);
        }
    }
    acks
}

/// How frames go out: at what speed (None: as fast as the daemon takes them), in what form, and
/// how long to wait at a pause in the recording.
pub struct How<'a> {
    pub speed: Option<f64>,
    pub sender: &'a super::standards::Sender,
    pub pause: Option<Pause>,
}

/// The wall time the sender lets pass at a pause in the recording: where no row comes for longer
/// than the daemon's `stale_timeout_s`, the vehicles before the pause must stop counting for its
/// clock (they count while heard within `stale_timeout_s` of wall time) or they hold it back and
/// the updates after the pause run more than `max_lead_s` ahead of it and are refused. In real
/// time the pause itself lets that pass; faster, the sender waits a little longer than
/// `stale_timeout_s` (and [`super::plan::close_pauses`] has shortened pauses longer than
/// `max_lead_s` to a few seconds, which the daemon's quiet fallback partly covers meanwhile).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pause {
    /// A pause in the recording longer than this (s) is waited at.
    pub longer_than_s: f64,
    pub wait: Duration,
}

impl Pause {
    /// The wait for a daemon of `status`; None from one that does not say its `stale_timeout_s`.
    pub fn of(status: &Status) -> Option<Pause> {
        let stale = status
            .stale_timeout_s
            .filter(|s| s.is_finite() && *s >= 0.0)?;
        Some(Pause {
            longer_than_s: stale,
            // at most a minute: a daemon's absurd setting does not hold the replay for good
            wait: Duration::from_secs_f64((stale + 0.5).min(60.0)),
        })
    }

    /// The wall time still to wait before a frame `gap_s` after the previous one, which the
    /// speed spaces `natural` apart: none unless the gap is a pause.
    fn extra(&self, gap_s: f64, natural: Duration) -> Duration {
        if gap_s > self.longer_than_s {
            self.wait.saturating_sub(natural)
        } else {
            Duration::ZERO
        }
    }
}

/// Sends the frames at `speed`, each held back (at most 2 s) while too many are unacknowledged,
/// the stream reader is far behind what the daemon accepted, or the stream's bytes near the
/// daemon's stream budget (at `--speed max` a fast daemon makes ticks faster than one source may
/// read them, and would skip some for this client). Returns the (shifted) time and the instant
/// each frame went out.
pub async fn send(
    tx: &mut SplitSink<Socket, Message>,
    frames: &[Frame],
    how: &How<'_>,
    plan: &Plan,
    pace: &Pace,
    bar: &indicatif::ProgressBar,
) -> Result<Vec<(f64, Instant)>> {
    let start = Instant::now();
    let t_first = frames.first().map_or(0.0, |f| f.at);
    let mut sent_at: Vec<(f64, Instant)> = Vec::with_capacity(frames.len());
    // wall time the pauses added to the speed's schedule
    let mut paused = Duration::ZERO;
    for f in frames {
        if let (Some(p), Some(&(at, sent))) = (&how.pause, sent_at.last()) {
            let natural = how
                .speed
                .map_or(Duration::ZERO, |s| Duration::from_secs_f64((f.at - at) / s));
            let extra = p.extra(f.at - at, natural);
            if !extra.is_zero() {
                paused += extra;
                tokio::time::sleep_until((sent + natural + extra).into()).await;
            }
        }
        if let Some(s) = how.speed {
            let due = start + paused + Duration::from_secs_f64((f.at - t_first) / s);
            tokio::time::sleep_until(due.into()).await;
        }
        let wait_until = Instant::now() + Duration::from_secs(2);
        while (pace.too_far() || pace.over_budget()) && Instant::now() < wait_until {
            tokio::time::sleep(Duration::from_micros(200)).await;
        }
        pace.sent(plan.makes_due(f.at));
        tx.send(how.sender.message(f)?)
            .await
            .context("sending updates")?;
        sent_at.push((f.at, Instant::now()));
        bar.inc(1);
    }
    Ok(sent_at)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pause_longer_than_the_stale_timeout_is_waited_at_a_little_longer() {
        let status = |lead: f64, stale: Option<f64>| {
            let mut s: Status = serde_json::from_value(serde_json::json!({
                "version": "x", "model_version": "m", "interface_version": "i", "clock_s": null,
                "clock_mode": "live", "tracked": 0, "next_tick": null, "last_published_tick": -1,
                "tick_delay_s": 0.1, "max_lead_s": lead, "authenticated": false, "uptime_s": 0.0,
                "interface": serde_json::to_value(crate::grid::tests_support::iface()).unwrap(),
            }))
            .unwrap();
            s.stale_timeout_s = stale;
            s
        };
        // a daemon older than the field: no wait (the replay warns of the refusals instead)
        assert_eq!(Pause::of(&status(5.0, None)), None);
        assert_eq!(Pause::of(&status(5.0, Some(f64::NAN))), None);
        let p = Pause::of(&status(5.0, Some(2.0))).unwrap();
        assert_eq!(
            (p.longer_than_s, p.wait),
            (2.0, Duration::from_millis(2500))
        );
        assert_eq!(
            Pause::of(&status(5.0, Some(1e9))).unwrap().wait,
            Duration::from_secs(60)
        );
        // at --speed max (no natural spacing) a closed pause of 3.8 s waits 2.5 s, a 0.1 s step
        // or a gap of two dropped frames nothing
        assert_eq!(p.extra(3.8, Duration::ZERO), Duration::from_millis(2500));
        assert_eq!(p.extra(0.1, Duration::ZERO), Duration::ZERO);
        assert_eq!(p.extra(0.3, Duration::ZERO), Duration::ZERO);
        // in real time the pause itself is longer than the wait: nothing added
        assert_eq!(p.extra(3.8, Duration::from_millis(3800)), Duration::ZERO);
        // at 10x a 3 s pause is 0.3 s of wall time: 2.2 s more
        let at_10x = p.extra(3.0, Duration::from_millis(300));
        assert_eq!(at_10x, Duration::from_millis(2200));
    }

    #[test]
    fn the_smaller_sane_budget_paces_and_absurd_ones_are_ignored() {
        assert_eq!(smaller_budget([Some(2e6), Some(48e6)]), Some(2e6));
        assert_eq!(smaller_budget([None, Some(5.0)]), Some(5.0));
        assert_eq!(smaller_budget([None, None]), None);
        for absurd in [f64::NAN, f64::INFINITY, -1.0, 0.0] {
            assert_eq!(smaller_budget([Some(absurd), None]), None, "{absurd}");
            assert_eq!(smaller_budget([Some(absurd), Some(7.0)]), Some(7.0));
        }
        // a tick larger than what is left holds the sender; none when not paced by bytes
        let paced = Pace::with_budget(0, Some(1000.0));
        assert!(!paced.over_budget());
        paced.read(1, 5000);
        assert!(paced.over_budget());
        let free = Pace::with_budget(0, None);
        free.read(1, usize::MAX);
        assert!(!free.over_budget());
    }
}
