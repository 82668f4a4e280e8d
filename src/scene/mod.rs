//! Scene state: all tracks, the sensor-time scene clock, and the tick snapshots.
//!
//! **Clock semantics.** The scene clock is the latest sensor time `t` of any accepted update. Ticks
//! are the grid times `T = g * tick_period`; tick `T` runs as soon as the clock reaches
//! `T + tick_delay` (so every vehicle's sample at `T` has arrived from a tracker that sends in time
//! order). Its inputs are built right then, inside the ingest call that moved the clock, so a replay
//! at any speed yields the same ticks and predictions. When no update arrives for `quiet_fallback_s`
//! of wall time, the clock follows the wall clock, so ticks and evictions go on while the road is
//! quiet. If the clock jumps more than `MAX_CATCHUP` ticks, the ticks in between are skipped (counted).
//!
//! The state lives behind a `std::sync::Mutex`; every section is short and never awaits.

use std::collections::HashMap;
use std::time::Instant;

use crate::config::Config;
use crate::grid::{self, Skip};
use crate::ingest::{Reject, Update};
use crate::model::{Interface, ModelInput};
use crate::tracks::{PushError, Sample, Track};

/// At most this many ticks are run to catch up with a jump of the clock.
pub const MAX_CATCHUP: i64 = 10;
/// Updates more than this far ahead of the scene clock are refused (a sensor glitch would otherwise
/// stop every tick until real time caught up).
pub const MAX_TIME_JUMP_S: f64 = 3600.0;
/// Bound on the arrival instants remembered between two ticks (latency metric only).
const MAX_ARRIVALS: usize = 20_000;

/// A tracked vehicle.
#[derive(Debug)]
pub struct Vehicle {
    pub track: Track,
    pub class: Option<String>,
    pub length: Option<f64>,
}

/// Everything the inference worker needs for one tick.
#[derive(Debug)]
pub struct TickJob {
    pub g: i64,
    pub t0: f64,
    pub ids: Vec<String>,
    pub origins: Vec<(f64, f64)>,
    pub inputs: Vec<ModelInput>,
    pub skipped: Vec<(String, Skip)>,
    pub tracked: usize,
    pub arrivals: Vec<Instant>,
    pub started: Instant,
}

/// Result of applying one update.
#[derive(Debug, Default)]
pub struct Applied {
    pub evicted_cap: usize,
}

pub struct Scene {
    pub iface: Interface,
    tick_period: f64,
    tick_delay: f64,
    stale_timeout: f64,
    max_vehicles: usize,
    max_samples: usize,
    keep_s: f64,
    vehicles: HashMap<String, Vehicle>,
    clock: Option<f64>,
    next_tick: Option<i64>,
    arrivals: Vec<Instant>,
    pub last_update_wall: Instant,
    pub evicted_stale: u64,
    pub ticks_skipped: u64,
}

impl Scene {
    pub fn new(cfg: &Config, iface: Interface) -> Scene {
        let s = &cfg.scene;
        Scene {
            keep_s: iface.history_s() + s.tick_delay_s + 2.0 * iface.dt_s,
            iface,
            tick_period: s.tick_period_s,
            tick_delay: s.tick_delay_s,
            stale_timeout: s.stale_timeout_s,
            max_vehicles: s.max_vehicles,
            max_samples: s.max_samples_per_vehicle,
            vehicles: HashMap::new(),
            clock: None,
            next_tick: None,
            arrivals: Vec::new(),
            last_update_wall: Instant::now(),
            evicted_stale: 0,
            ticks_skipped: 0,
        }
    }

    pub fn clock(&self) -> Option<f64> {
        self.clock
    }

    /// Grid index of the next tick to run.
    pub fn next_tick(&self) -> Option<i64> {
        self.next_tick
    }

    /// (stale evictions, skipped ticks) since the last call.
    pub fn take_counters(&mut self) -> (u64, u64) {
        (
            std::mem::take(&mut self.evicted_stale),
            std::mem::take(&mut self.ticks_skipped),
        )
    }

    pub fn len(&self) -> usize {
        self.vehicles.len()
    }

    pub fn is_empty(&self) -> bool {
        self.vehicles.is_empty()
    }

    pub fn vehicle(&self, id: &str) -> Option<&Vehicle> {
        self.vehicles.get(id)
    }

    fn eps(&self) -> f64 {
        self.iface.time_eps_s
    }

    /// Adds one validated update. The buffer of its vehicle is never corrupted by a refused one.
    pub fn apply(&mut self, u: &Update, arrival: Instant) -> Result<Applied, Reject> {
        if let Some(c) = self.clock {
            if u.t > c + MAX_TIME_JUMP_S {
                return Err(Reject::new(
                    "time_jump",
                    format!(
                        "t = {} s is more than {MAX_TIME_JUMP_S} s ahead of the scene clock {c} s",
                        u.t
                    ),
                ));
            }
        }
        let mut applied = Applied::default();
        if !self.vehicles.contains_key(&u.id) && self.vehicles.len() >= self.max_vehicles {
            // evict the stalest vehicle, unless even it was updated within the last tick period
            let (sid, st) = self
                .vehicles
                .iter()
                .map(|(k, v)| (k, v.track.last().map(|s| s.t).unwrap_or(f64::NEG_INFINITY)))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .map(|(k, t)| (k.clone(), t))
                .expect("cap >= 1");
            if st > u.t.max(self.clock.unwrap_or(u.t)) - self.tick_period {
                return Err(Reject::new(
                    "vehicle_cap",
                    format!(
                        "vehicle cap reached ({} tracked, all current)",
                        self.max_vehicles
                    ),
                ));
            }
            self.vehicles.remove(&sid);
            applied.evicted_cap += 1;
        }
        let max_samples = self.max_samples;
        let v = self
            .vehicles
            .entry(u.id.clone())
            .or_insert_with(|| Vehicle {
                track: Track::new(max_samples),
                class: None,
                length: None,
            });
        if let Some(last) = v.track.last() {
            if u.t > last.t + self.stale_timeout {
                v.track.clear(); // reappeared after a gap longer than the stale timeout
            }
        }
        let keep = self.keep_s;
        match v.track.push(
            Sample {
                t: u.t,
                x: u.x,
                y: u.y,
                lane: u.lane,
            },
            keep,
        ) {
            Ok(()) => {}
            Err(PushError::NotNewer) => {
                let last = v.track.last().map(|s| s.t).unwrap_or(f64::NAN);
                if v.track.is_empty() {
                    self.vehicles.remove(&u.id);
                }
                return Err(Reject::new(
                    "not_newer",
                    format!(
                        "t = {} s is not after this vehicle's latest sample ({last} s)",
                        u.t
                    ),
                ));
            }
        }
        if u.class.is_some() {
            v.class = u.class.clone();
        }
        if u.length.is_some() {
            v.length = u.length;
        }
        self.clock = Some(self.clock.map_or(u.t, |c| c.max(u.t)));
        if self.next_tick.is_none() {
            self.next_tick = Some(((u.t - self.eps()) / self.tick_period).ceil() as i64);
        }
        if self.arrivals.len() < MAX_ARRIVALS {
            self.arrivals.push(arrival);
        }
        self.last_update_wall = arrival;
        Ok(applied)
    }

    /// Moves the clock forward without data (the wall-clock fallback).
    pub fn advance_clock(&mut self, to: f64) {
        if let Some(c) = self.clock {
            if to > c {
                self.clock = Some(to);
            }
        }
    }

    /// Builds the jobs of every tick that is due, in order, evicting stale vehicles first.
    pub fn due_ticks(&mut self) -> Vec<TickJob> {
        let (Some(clock), Some(mut next)) = (self.clock, self.next_tick) else {
            return Vec::new();
        };
        let last_due = ((clock - self.tick_delay + self.eps()) / self.tick_period).floor() as i64;
        if last_due < next {
            return Vec::new();
        }
        if last_due - next + 1 > MAX_CATCHUP {
            let skip = last_due - next + 1 - MAX_CATCHUP;
            self.ticks_skipped += skip as u64;
            next += skip;
        }
        let mut jobs = Vec::new();
        for g in next..=last_due {
            self.evict_stale(g as f64 * self.tick_period);
            jobs.push(self.snapshot(g));
        }
        self.next_tick = Some(last_due + 1);
        jobs
    }

    fn evict_stale(&mut self, now: f64) {
        let limit = now - self.stale_timeout;
        let before = self.vehicles.len();
        self.vehicles
            .retain(|_, v| v.track.last().is_some_and(|s| s.t >= limit));
        self.evicted_stale += (before - self.vehicles.len()) as u64;
    }

    /// Resamples every track for tick `g` and builds the model inputs.
    pub fn snapshot(&mut self, g: i64) -> TickJob {
        let started = Instant::now();
        let mut parts = Vec::with_capacity(self.vehicles.len());
        let mut skipped = Vec::new();
        // deterministic order: by id
        let mut ids: Vec<&String> = self.vehicles.keys().collect();
        ids.sort_unstable();
        for id in ids {
            match grid::resample(id, &self.vehicles[id].track, g, &self.iface) {
                Ok(r) => parts.push(r),
                Err(s) => skipped.push((id.clone(), s)),
            }
        }
        let inputs = grid::build_inputs(&parts, &self.iface);
        TickJob {
            g,
            t0: g as f64 * self.iface.dt_s,
            ids: parts.iter().map(|p| p.id.to_string()).collect(),
            origins: parts.iter().map(|p| p.origin()).collect(),
            inputs,
            skipped,
            tracked: self.vehicles.len(),
            arrivals: std::mem::take(&mut self.arrivals),
            started,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::tests_support::iface;

    fn upd(id: &str, t: f64, y: f64) -> Update {
        Update {
            id: id.into(),
            t,
            x: 5.49,
            y,
            lane: 2,
            length: None,
            class: None,
        }
    }

    fn scene(max_vehicles: usize) -> Scene {
        let mut c = Config::default();
        c.scene.max_vehicles = max_vehicles;
        Scene::new(&c, iface())
    }

    #[test]
    fn ticks_fire_on_sensor_time_after_the_delay() {
        let mut s = scene(10);
        let now = Instant::now();
        s.apply(&upd("a", 0.0, 0.0), now).unwrap();
        assert_eq!(s.due_ticks().len(), 0, "tick 0 needs t >= 0.1");
        s.apply(&upd("a", 0.1, 1.0), now).unwrap();
        let j = s.due_ticks();
        assert_eq!(j.iter().map(|j| j.g).collect::<Vec<_>>(), vec![0]);
        assert_eq!(j[0].skipped.len(), 1, "no history yet: not predicted");
        // the ingest path: ticks are taken after every update
        let mut j = Vec::new();
        for k in 2..=40 {
            s.apply(&upd("a", k as f64 * 0.1, k as f64), now).unwrap();
            j.extend(s.due_ticks());
        }
        assert_eq!(j.first().unwrap().g, 1);
        assert_eq!(
            j.last().unwrap().g,
            19,
            "t = 4.0 -> ticks up to 3.8 + delay"
        );
        let full: Vec<_> = j
            .iter()
            .filter(|j| !j.ids.is_empty())
            .map(|j| j.g)
            .collect();
        assert_eq!(full.first(), Some(&15), "3 s of history from t = 3.0 on");
    }

    #[test]
    fn old_samples_are_refused_and_buffers_stay_intact() {
        let mut s = scene(10);
        let now = Instant::now();
        s.apply(&upd("a", 1.0, 0.0), now).unwrap();
        s.apply(&upd("a", 2.0, 5.0), now).unwrap();
        let r = s.apply(&upd("a", 1.5, 99.0), now).unwrap_err();
        assert_eq!(r.label, "not_newer");
        assert_eq!(s.vehicle("a").unwrap().track.last().unwrap().y, 5.0);
        assert_eq!(s.vehicle("a").unwrap().track.len(), 2);
    }

    #[test]
    fn cap_evicts_the_stalest_or_refuses_when_all_are_current() {
        let mut s = scene(2);
        let now = Instant::now();
        s.apply(&upd("a", 0.0, 0.0), now).unwrap();
        s.apply(&upd("b", 1.0, 0.0), now).unwrap();
        let r = s.apply(&upd("c", 1.0, 0.0), now).unwrap();
        assert_eq!(r.evicted_cap, 1);
        assert!(s.vehicle("a").is_none() && s.vehicle("c").is_some());
        let r = s.apply(&upd("d", 1.05, 0.0), now).unwrap_err();
        assert_eq!(r.label, "vehicle_cap");
        assert_eq!(s.len(), 2);
    }

    #[test]
    fn stale_vehicles_are_evicted_and_jumps_refused() {
        let mut s = scene(10);
        let now = Instant::now();
        s.apply(&upd("a", 0.0, 0.0), now).unwrap();
        s.apply(&upd("b", 0.0, 0.0), now).unwrap();
        for k in 1..=30 {
            s.apply(&upd("b", k as f64 * 0.1, 0.0), now).unwrap();
        }
        s.due_ticks();
        assert!(s.vehicle("a").is_none(), "unseen for > 2 s");
        assert_eq!(s.evicted_stale, 1);
        assert_eq!(
            s.apply(&upd("b", 1e9, 0.0), now).unwrap_err().label,
            "time_jump"
        );
    }

    #[test]
    fn clock_jumps_skip_ticks() {
        let mut s = scene(10);
        let now = Instant::now();
        s.apply(&upd("a", 0.0, 0.0), now).unwrap();
        s.apply(&upd("a", 100.0, 0.0), now).unwrap();
        let j = s.due_ticks();
        assert_eq!(j.len() as i64, MAX_CATCHUP);
        assert_eq!(j.last().unwrap().g, 499);
        assert!(s.ticks_skipped > 0);
    }
}
