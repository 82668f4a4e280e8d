//! What a replay sends and when its ticks are due: the daemon's model interface and clock, the
//! recording's time shift, and the recording cut into ingest messages.

use anyhow::{ensure, Context, Result};

use super::faults::Injected;
use crate::api;
use crate::ingest::WireUpdate;
use crate::model::INTERFACE_VERSION;
use crate::recording::{Coords, Recording, Row};

/// The replay's timeline on the daemon.
#[derive(Debug, Clone)]
pub struct Plan {
    pub dt: f64,
    pub fut_len: usize,
    pub hist_len: i64,
    pub steps_per_s: usize,
    pub delay: f64,
    pub eps: f64,
    /// Seconds added to every sample time.
    pub base: f64,
    /// Ids come back as `source/id` (an authenticated daemon).
    pub namespaced: bool,
    /// The first and the last tick the recording makes due.
    pub first_tick: i64,
    pub last_tick: i64,
    /// The frame the recording is sent and scored in.
    pub coords: Coords,
    /// What the daemon puts before a recording's id (a standard's `source:`).
    pub id_prefix: Option<String>,
}

impl Plan {
    /// The recording's id of a published vehicle id (without the source namespace of an
    /// authenticated daemon and a standard's prefix).
    pub fn recording_id<'a>(&self, id: &'a str) -> &'a str {
        let id = match self.namespaced {
            true => id.split_once('/').map_or(id, |(_, i)| i),
            false => id,
        };
        match &self.id_prefix {
            Some(pre) => id.strip_prefix(pre.as_str()).unwrap_or(id),
            None => id,
        }
    }

    /// From the daemon's status and the recording's rows. Sensor times are shifted to start 1-2 s
    /// after the daemon's clock, by whole seconds (which keeps the tick grid's phase): the daemon
    /// refuses updates more than `max_lead_s` ahead of its clock; and to start after `earliest_s`
    /// (Unix s) where the messages' form cannot say earlier times (a CPM's clock starts in 2004).
    pub fn new(status: &api::Status, rec: &Recording, earliest_s: f64) -> Result<Plan> {
        let rows = &rec.rows;
        ensure!(
            status.interface_version == INTERFACE_VERSION,
            "the daemon serves model interface {:?}, not {INTERFACE_VERSION:?}",
            status.interface_version
        );
        let i = &status.interface;
        let (dt, fut_len) = (i.dt_s, i.fut_len);
        let steps_per_s = (1.0 / dt).round() as usize;
        ensure!(
            dt > 0.0
                && ((1.0 / dt) - steps_per_s as f64).abs() < 1e-9
                && fut_len >= 5 * steps_per_s,
            "model interface (dt {dt} s, {fut_len} future steps) does not fit scoring at 1..5 s"
        );
        let r0 = rows.iter().map(|r| r.t).fold(f64::INFINITY, f64::min);
        let t_last = rows.iter().map(|r| r.t).fold(f64::NEG_INFINITY, f64::max);
        ensure!(r0.is_finite(), "no rows");
        let base = match status.clock_s {
            Some(c) => {
                let lead = status.max_lead_s;
                ensure!(
                    lead >= 2.0,
                    "the daemon's scene.max_lead_s is {lead} s; a replay on a warm daemon needs >= 2 s"
                );
                ((c - r0).ceil() + 1.0).max(0.0)
            }
            None => 0.0,
        };
        let base = base.max((earliest_s - r0).ceil());
        let (delay, eps) = (status.tick_delay_s, 1e-6);
        Ok(Plan {
            dt,
            fut_len,
            hist_len: i.hist_len as i64,
            steps_per_s,
            delay,
            eps,
            base,
            namespaced: status.authenticated,
            first_tick: (((r0 + base) - eps) / dt).ceil() as i64,
            last_tick: (((t_last + base) - delay + eps) / dt).floor() as i64,
            coords: rec.coords(),
            id_prefix: None,
        })
    }

    /// The tick a message of (shifted) sensor time `t` makes due.
    pub fn makes_due(&self, t: f64) -> i64 {
        ((t - self.delay + self.eps) / self.dt).floor() as i64
    }

    /// The wire form of a row, shifted onto the daemon's timeline.
    pub fn update(&self, r: &Row) -> WireUpdate {
        r.wire(self.base, self.coords)
    }

    /// The messages, in order, with the (shifted) sensor or arrival time each is sent at: rows of
    /// equal time; with faults, the rows as the faulty tracker delivers them, one message per 10 ms
    /// of arrival time.
    pub fn frames(&self, rows: &[Row], injected: Option<&Injected>) -> Result<Vec<Frame>> {
        let mut frames: Vec<Frame> = Vec::new();
        let mut push = |key: i64, at: f64, r: &Row| match frames.last_mut() {
            Some(f) if f.key == key => f.updates.push(self.update(r)),
            _ => frames.push(Frame {
                key,
                at: at + self.base,
                updates: vec![self.update(r)],
            }),
        };
        match injected {
            None => rows.iter().for_each(|r| push(r.t.to_bits() as i64, r.t, r)),
            Some(inj) => inj
                .sends
                .iter()
                .for_each(|(a, r)| push((a / 0.01).floor() as i64, *a, r)),
        }
        ensure!(!frames.is_empty(), "every sample was dropped");
        Ok(frames)
    }
}

/// The pauses of a recording closed by [`close_pauses`]: from each listed recording time on,
/// rows were moved this many seconds earlier (cumulative, in order).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Closed {
    pub shifts: Vec<(f64, f64)>,
}

impl Closed {
    /// Where recording time `t` lies after the closing (the times of other files of the same
    /// recording, e.g. its conflicts, move with its rows).
    pub fn time(&self, t: f64) -> f64 {
        let k = self.shifts.partition_point(|&(from, _)| from <= t);
        t - k.checked_sub(1).map_or(0.0, |k| self.shifts[k].1)
    }
}

/// Closes every pause of the recording (a span with no row at all) longer than the daemon's lead
/// window `lead_s` to between `lead_s - 2` and `lead_s - 1` s, by whole seconds (which keeps the
/// tick grid's phase): the rows after it move earlier. No vehicle is seen across such a pause
/// (the daemon evicts a track after its stale timeout), so what it predicts is unchanged, but
/// updates more than `lead_s` ahead of its clock are refused until it re-anchors, and faster than
/// real time no wall time passes for its clock to get there: the replay of US-101's last 900 s
/// lost 1,911 of its 10,152 updates after its four pauses of 50-80 s. `lead_s` below 3 s: nothing
/// is closed.
pub fn close_pauses(rows: &mut [Row], lead_s: f64) -> Closed {
    let mut times: Vec<f64> = rows.iter().map(|r| r.t).filter(|t| t.is_finite()).collect();
    times.sort_unstable_by(f64::total_cmp);
    times.dedup();
    let mut closed = Closed::default();
    if !(lead_s >= 3.0) {
        return closed;
    }
    let mut total = 0.0;
    for w in times.windows(2) {
        let gap = w[1] - w[0];
        if gap > lead_s {
            total += (gap - (lead_s - 1.0)).ceil();
            closed.shifts.push((w[1], total));
        }
    }
    for r in rows.iter_mut() {
        r.t = closed.time(r.t);
    }
    closed
}

/// One ingest message.
#[derive(Debug)]
pub struct Frame {
    /// What makes rows one message (their time, or their 10 ms of arrival).
    key: i64,
    /// When it is sent, on the daemon's timeline (s).
    pub at: f64,
    pub updates: Vec<WireUpdate>,
}

impl Frame {
    pub fn text(&self) -> Result<String> {
        serde_json::to_string(&self.updates).context("serializing updates")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(id: i64, t: f64) -> Row {
        Row {
            id,
            t,
            x: 1.0,
            y: 2.0,
            lane: 1,
            heading: None,
            speed: None,
            length: None,
            class: None,
            world: None,
        }
    }

    #[test]
    fn pauses_longer_than_the_lead_window_close_by_whole_seconds_and_nothing_else_moves() {
        // 10 Hz from 0 to 1 s, a 52.8 s pause, 1 s more, a 4.5 s gap (under the lead), 1 s more
        let mut times: Vec<f64> = (0..=10).map(|k| k as f64 * 0.1).collect();
        times.extend((0..=10).map(|k| 53.8 + k as f64 * 0.1));
        times.extend((0..=10).map(|k| 59.3 + k as f64 * 0.1));
        let mut rows: Vec<Row> = times.iter().rev().map(|&t| row(7, t)).collect(); // any order
        let closed = close_pauses(&mut rows, 5.0);
        // 52.8 s -> 3.8 s: 49 whole seconds out; the later gap stays; each row moved by its span
        assert_eq!(closed.shifts, vec![(53.8, 49.0)]);
        let mut got: Vec<f64> = rows.iter().map(|r| r.t).collect();
        got.sort_unstable_by(f64::total_cmp);
        let want: Vec<f64> = times
            .iter()
            .map(|&t| if t >= 53.8 { t - 49.0 } else { t })
            .collect();
        assert_eq!(got, want);
        let gaps: Vec<f64> = got
            .windows(2)
            .map(|w| w[1] - w[0])
            .filter(|g| *g > 0.2)
            .collect();
        assert_eq!(gaps.len(), 2);
        assert!(
            (3.0..=4.0).contains(&gaps[0]) && (gaps[1] - 4.5).abs() < 1e-9,
            "{gaps:?}"
        );
        // other times of the recording (its conflicts) map the same way
        assert_eq!(closed.time(0.5), 0.5);
        assert_eq!(closed.time(55.0), 6.0);
        // two pauses add up; a lead under 3 s closes nothing
        let mut two = vec![row(1, 0.0), row(1, 20.0), row(2, 100.0)];
        let c = close_pauses(&mut two, 5.0);
        assert_eq!(c.shifts, vec![(20.0, 16.0), (100.0, 92.0)]);
        assert_eq!(
            two.iter().map(|r| r.t).collect::<Vec<_>>(),
            vec![0.0, 4.0, 8.0]
        );
        let mut none = vec![row(1, 0.0), row(1, 20.0)];
        assert_eq!(close_pauses(&mut none, 2.5), Closed::default());
        assert_eq!(none[1].t, 20.0);
    }
}
