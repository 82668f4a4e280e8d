//! The scene clock: which sensor time the scene is at, which updates it admits, which ticks are due.
//!
//! Every tick, eviction and prediction hangs on this one number, so no client may be able to break
//! it. The rules, each answering an attack that worked against the round-1 clock:
//!
//! - **Absolute bounds** (`limits.t_min_s ..= limits.t_max_s`, checked in ingest): `t = 1e300` or
//!   `-1e300` never reach here, and below `t_max_s` an f64 still resolves the time tolerance.
//! - **A window fixed for the whole call**: an update is admitted only within
//!   `[clock − stale_timeout_s, clock + max_lead_s]`, with `clock` taken when the call starts, so ten
//!   updates of `+max_lead` in one batch cannot ratchet the clock ten times.
//! - **Live mode** (the default): the clock is the latest time that *at least half* of the scene's
//!   vehicles have reached (within one tick period). A tracker sends every vehicle in the same frame,
//!   so that is the tracker's time; a minority of vehicles (one broken track, one hostile writer) can
//!   not pull it forward however far ahead it writes, and vehicles that just left the road (still in
//!   the scene until evicted) cannot hold it back. Only vehicles of sources with the `clock` role
//!   count (the anonymous source of a daemon without tokens has it), and only those heard within
//!   `stale_timeout_s` of wall time: when a tracker loses most of its tracks at once, the lost ones
//!   stop counting after that long instead of holding the clock (and so their own eviction) for good. **Replay mode** keeps the round-1
//!   rule (the clock is the latest time accepted) for trusted single-vehicle replays.
//! - **Re-anchoring by majority**: updates refused for lying outside the window are remembered as a
//!   candidate timeline; once more distinct vehicles agree on it than the scene holds fresh ones, the
//!   scene moves to it (its tracks are dropped, counted). One absurd first update cannot hold the
//!   clock against the real road.
//! - **Checked tick arithmetic**: grid indices come from checked float-to-int conversions and a jump
//!   runs at most [`MAX_CATCHUP`] ticks (the rest are skipped, counted): no loop over a count a client
//!   chose.
//! - **The wall fallback** (no updates for `quiet_fallback_s`) advances at most one step of its timer
//!   at a time, so a stalled process (SIGSTOP, VM pause) does not jump the clock by the stall and
//!   evict every track when it resumes.

use std::collections::HashSet;
use std::time::{Duration, Instant};

use crate::config::ClockMode;
use crate::ingest::Reject;

/// At most this many ticks are run to catch up with a jump of the clock.
pub const MAX_CATCHUP: i64 = 10;
/// Distinct vehicles remembered for a candidate timeline (bounds its memory).
const MAX_CANDIDATE_IDS: usize = 4096;

/// The clock's settings (from `[scene]`).
#[derive(Debug, Clone)]
pub struct ClockConfig {
    pub mode: ClockMode,
    pub tick_period: f64,
    pub tick_delay: f64,
    pub eps: f64,
    pub max_lead: f64,
    pub stale_timeout: f64,
}

/// The admission window of one ingest call.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Window {
    pub lo: f64,
    pub hi: f64,
}

impl Window {
    /// No clock yet: anything within the absolute bounds is admitted.
    pub const OPEN: Window = Window {
        lo: f64::NEG_INFINITY,
        hi: f64::INFINITY,
    };

    pub fn check(&self, t: f64) -> Result<(), Reject> {
        if t > self.hi {
            Err(Reject::new(
                "time_ahead",
                format!(
                    "t = {t} s is ahead of the scene clock's window (up to {} s)",
                    self.hi
                ),
            ))
        } else if t < self.lo {
            Err(Reject::new(
                "time_behind",
                format!(
                    "t = {t} s is behind the scene clock's window (from {} s)",
                    self.lo
                ),
            ))
        } else {
            Ok(())
        }
    }
}

/// A timeline that refused updates agree on.
#[derive(Debug)]
struct Candidate {
    t: f64,
    ids: HashSet<String>,
    since: Instant,
}

/// The scene clock. Owned by [`super::Scene`], behind its mutex.
#[derive(Debug)]
pub struct SceneClock {
    cfg: ClockConfig,
    now: Option<f64>,
    next_tick: Option<i64>,
    candidate: Option<Candidate>,
    pub ticks_skipped: u64,
    pub reanchors: u64,
}

/// Grid index `floor(x)` or `ceil(x)` when it is representable; `None` otherwise.
fn to_index(x: f64) -> Option<i64> {
    (x.is_finite() && x.abs() < 9.0e15).then_some(x as i64)
}

/// The latest time `t` among `times` such that at least half of them (rounded up) are `>= t - band`.
pub fn quorum_time(times: &mut [f64], band: f64) -> Option<f64> {
    if times.is_empty() {
        return None;
    }
    times.sort_unstable_by(|a, b| b.total_cmp(a));
    let need = times.len().div_ceil(2);
    // the count of times >= t - band grows as t goes down: the first t that reaches `need` wins
    let mut j = 0;
    for (i, &t) in times.iter().enumerate() {
        j = j.max(i);
        while j + 1 < times.len() && times[j + 1] >= t - band {
            j += 1;
        }
        if j + 1 >= need {
            return Some(t);
        }
    }
    times.last().copied()
}

impl SceneClock {
    pub fn new(cfg: ClockConfig) -> SceneClock {
        SceneClock {
            cfg,
            now: None,
            next_tick: None,
            candidate: None,
            ticks_skipped: 0,
            reanchors: 0,
        }
    }

    /// The scene's sensor time, once established.
    pub fn now(&self) -> Option<f64> {
        self.now
    }

    /// Grid index of the next tick to run.
    pub fn next_tick(&self) -> Option<i64> {
        self.next_tick
    }

    /// The window of a call starting now.
    pub fn window(&self) -> Window {
        match self.now {
            None => Window::OPEN,
            Some(c) => Window {
                lo: c - self.cfg.stale_timeout,
                hi: c + self.cfg.max_lead,
            },
        }
    }

    /// Moves the clock to `t` if that is forward. `t` must already have passed the absolute bounds.
    fn advance_to(&mut self, t: f64) {
        if !t.is_finite() {
            return;
        }
        match self.now {
            Some(c) if t <= c => {}
            _ => self.now = Some(t),
        }
        if self.next_tick.is_none() {
            self.next_tick = to_index(((t - self.cfg.eps) / self.cfg.tick_period).ceil());
        }
    }

    /// After a call: moves the clock from what the call did. `latest_accepted` is the largest time
    /// accepted in the call; `latest` the latest sample time of every vehicle that counts for the clock
    /// (live mode reads it; it is reordered).
    pub fn settle(
        &mut self,
        earliest_accepted: Option<f64>,
        latest_accepted: Option<f64>,
        latest: &mut [f64],
    ) {
        // the first tick is the first grid time the data covers, as if every update had been its own
        // call (a batch holding 4 s of history makes the last MAX_CATCHUP ticks of it due)
        if self.next_tick.is_none() {
            if let Some(t) = earliest_accepted.filter(|t| t.is_finite()) {
                self.next_tick = to_index(((t - self.cfg.eps) / self.cfg.tick_period).ceil());
            }
        }
        match self.cfg.mode {
            ClockMode::Replay => {
                if let Some(t) = latest_accepted {
                    self.advance_to(t);
                }
            }
            ClockMode::Live => {
                if let Some(t) = quorum_time(latest, self.cfg.tick_period) {
                    self.advance_to(t);
                }
            }
        }
    }

    /// The wall-clock fallback: no update for a while, the clock moves by `step` (capped by the
    /// caller to one timer period, so that a stall of the process is not one big jump).
    pub fn advance_quiet(&mut self, step: f64) {
        if let Some(c) = self.now {
            if step > 0.0 && step.is_finite() {
                self.now = Some(c + step);
            }
        }
    }

    /// Remembers an update refused for its time; returns true when the candidate timeline it joins
    /// now has more distinct vehicles than `fresh` (the vehicles heard recently) and at least two:
    /// then the caller re-anchors the scene with [`Self::reanchor`].
    pub fn note_refused(&mut self, id: &str, t: f64, fresh: usize, wall: Instant) -> bool {
        let tol = self.cfg.max_lead.max(self.cfg.tick_period);
        let expire = Duration::from_secs_f64(self.cfg.stale_timeout);
        let joins = self.candidate.as_ref().is_some_and(|c| {
            (t - c.t).abs() <= tol && wall.saturating_duration_since(c.since) <= expire
        });
        if !joins {
            // a new candidate replaces one that is old or on another timeline
            self.candidate = Some(Candidate {
                t,
                ids: HashSet::new(),
                since: wall,
            });
        }
        let c = self.candidate.as_mut().expect("set above");
        c.t = c.t.max(t);
        if c.ids.len() < MAX_CANDIDATE_IDS {
            c.ids.insert(id.to_string());
        }
        c.ids.len() >= 2 && c.ids.len() > fresh
    }

    /// Moves the scene to the candidate timeline (the caller drops the tracks of the old one).
    pub fn reanchor(&mut self) {
        if let Some(c) = self.candidate.take() {
            self.now = None;
            self.next_tick = None;
            // the candidate's own updates were refused; the clock restarts just before them
            self.advance_to(c.t - self.cfg.tick_period);
            self.reanchors += 1;
        }
    }

    /// Grid indices of the ticks that are due, in order (at most [`MAX_CATCHUP`]; the ones jumped over
    /// are counted in `ticks_skipped`), and marks them as run.
    pub fn take_due(&mut self) -> std::ops::RangeInclusive<i64> {
        #[allow(clippy::reversed_empty_ranges)]
        let none = 1..=0;
        let (Some(now), Some(next)) = (self.now, self.next_tick) else {
            return none;
        };
        let Some(last_due) =
            to_index(((now - self.cfg.tick_delay + self.cfg.eps) / self.cfg.tick_period).floor())
        else {
            return none;
        };
        if last_due < next {
            return none;
        }
        let mut first = next;
        let count = last_due.saturating_sub(next).saturating_add(1);
        if count > MAX_CATCHUP {
            let skip = count - MAX_CATCHUP;
            self.ticks_skipped = self.ticks_skipped.saturating_add(skip as u64);
            first = last_due - (MAX_CATCHUP - 1);
        }
        self.next_tick = last_due.checked_add(1);
        first..=last_due
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn clock(mode: ClockMode) -> SceneClock {
        SceneClock::new(ClockConfig {
            mode,
            tick_period: 0.2,
            tick_delay: 0.1,
            eps: 1e-6,
            max_lead: 5.0,
            stale_timeout: 2.0,
        })
    }

    #[test]
    fn live_clock_follows_half_of_the_vehicles() {
        let mut c = clock(ClockMode::Live);
        c.settle(None, Some(10.0), &mut [10.0, 10.0, 10.0]);
        assert_eq!(c.now(), Some(10.0));
        // one vehicle far ahead: the clock stays with the others
        c.settle(None, Some(14.9), &mut [10.1, 10.1, 14.9]);
        assert_eq!(c.now(), Some(10.1));
        // vehicles that left (behind) do not hold the clock back
        c.settle(None, Some(10.3), &mut [10.3, 8.5, 8.6, 10.3]);
        assert_eq!(c.now(), Some(10.3));
        // one vehicle with one that left: it leads
        c.settle(None, Some(10.5), &mut [10.5, 9.0]);
        assert_eq!(c.now(), Some(10.5));
        // a frame arriving in parts: the clock moves once half of it is in
        c.settle(None, Some(10.6), &mut [10.6, 10.5, 10.5, 10.5]);
        assert_eq!(
            c.now(),
            Some(10.6),
            "within one tick period of 10.6: all four"
        );
        c.settle(None, Some(11.0), &mut [11.0, 10.6, 10.6, 10.6]);
        assert_eq!(c.now(), Some(10.6));
        c.settle(None, Some(11.0), &mut [11.0, 11.0, 10.6, 10.6]);
        assert_eq!(c.now(), Some(11.0));
        // never backwards
        c.settle(None, None, &mut [9.0, 9.0, 9.0]);
        assert_eq!(c.now(), Some(11.0));
    }

    #[test]
    fn quorum_time_cases() {
        assert_eq!(quorum_time(&mut [], 0.2), None);
        assert_eq!(quorum_time(&mut [3.0], 0.2), Some(3.0));
        assert_eq!(
            quorum_time(&mut [1.0, 2.0, 3.0, 100.0, 101.0], 0.2),
            Some(3.0)
        );
        assert_eq!(quorum_time(&mut [100.0, 100.1, 1.0, 1.0], 0.2), Some(100.1));
    }

    #[test]
    fn replay_clock_is_the_latest_time() {
        let mut c = clock(ClockMode::Replay);
        c.settle(None, Some(3.0), &mut []);
        c.settle(None, Some(7.5), &mut [3.0]);
        assert_eq!(c.now(), Some(7.5));
    }

    #[test]
    fn the_window_is_fixed_by_the_clock() {
        let mut c = clock(ClockMode::Live);
        assert_eq!(c.window(), Window::OPEN);
        c.settle(None, Some(100.0), &mut [100.0]);
        let w = c.window();
        assert!(w.check(105.0).is_ok() && w.check(98.0).is_ok());
        assert_eq!(w.check(105.1).unwrap_err().label, "time_ahead");
        assert_eq!(w.check(97.9).unwrap_err().label, "time_behind");
    }

    #[test]
    fn catch_up_is_bounded_and_counted() {
        let mut c = clock(ClockMode::Replay);
        c.settle(None, Some(0.0), &mut []);
        c.settle(None, Some(1e9), &mut []);
        let r = c.take_due();
        assert_eq!(r.clone().count() as i64, MAX_CATCHUP);
        assert_eq!(*r.end(), ((1e9 - 0.1 + 1e-6) / 0.2f64).floor() as i64);
        assert!(c.ticks_skipped > 4_000_000_000);
        assert_eq!(c.take_due().count(), 0, "nothing due twice");
    }

    #[test]
    fn a_majority_on_another_timeline_reanchors() {
        let mut c = clock(ClockMode::Live);
        c.settle(None, Some(1e9), &mut [1e9]);
        let w = Instant::now();
        // real vehicles at t = 12: refused, remembered; one fresh (bogus) vehicle in the scene
        assert!(!c.note_refused("a", 12.0, 1, w));
        assert!(c.note_refused("b", 12.1, 1, w), "two agree, more than one");
        c.reanchor();
        assert!((c.now().unwrap() - 11.9).abs() < 1e-9);
        assert_eq!(c.reanchors, 1);
        assert!(c.window().check(12.2).is_ok());
        // a disagreeing refusal starts a new candidate instead of joining
        assert!(!c.note_refused("x", 500.0, 5, w));
        assert!(!c.note_refused("y", 12.0, 5, w));
    }

    #[test]
    fn quiet_steps_and_unrepresentable_times_are_harmless() {
        let mut c = clock(ClockMode::Live);
        c.advance_quiet(1.0);
        assert_eq!(c.now(), None, "no clock, nothing to advance");
        c.settle(None, Some(1.0), &mut [1.0]);
        c.advance_quiet(f64::NAN);
        c.advance_quiet(-3.0);
        assert_eq!(c.now(), Some(1.0));
        c.advance_quiet(0.1);
        assert!((c.now().unwrap() - 1.1).abs() < 1e-12);
        let mut c = clock(ClockMode::Replay);
        c.settle(None, Some(1e300), &mut []);
        assert_eq!(c.next_tick(), None, "no grid index for 1e300");
        assert_eq!(c.take_due().count(), 0);
    }
}
