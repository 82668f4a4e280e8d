//! Admitting one update into the scene, in stages: its time against the call's window (a refusal
//! from a clock source may re-anchor the clock), room under the vehicle caps, re-stitching
//! ([`super::stitch`]), the motion check (a jump is refused, a confirmed one restarts the track),
//! the store. What each stage guards against is [`super`]'s documentation.

use std::time::{Duration, Instant};

use super::{vehicle_key, Applied, Call, Restart, Scene, Source, Vehicle, MAX_ARRIVALS};
use crate::ingest::{Reject, Update};
use crate::tracks::{PushError, Sample, Track};

impl Scene {
    fn implausible(&self, from: &Sample, t: f64, x: f64, y: f64) -> bool {
        let dt = t - from.t;
        let d = (x - from.x).hypot(y - from.y);
        !(d <= self.max_speed * dt + self.jump_tolerance)
    }

    /// Adds one validated update of `source` (its id not yet namespaced). The buffer of its vehicle is
    /// never changed by a refused one. Stages: the time window (which may re-anchor the clock), room
    /// for a new vehicle, re-stitching, the motion check, the store.
    pub fn apply(&mut self, call: &mut Call, u: &Update, src: Source) -> Result<Applied, Reject> {
        self.admit_time(call, u, src)?;
        let key = vehicle_key(src.name, &u.id);
        let mut applied = Applied::default();
        if !self.vehicles.contains_key(&key) {
            applied.evicted_cap = self.make_room(call, src.name, u.t)?;
        }
        let sample = Sample {
            t: u.t,
            x: u.x,
            y: u.y,
            lane: u.lane,
            carriageway: u.carriageway,
        };
        if self.tracker.restitch && call.stitch_budget > 0 {
            applied.restitched = self.restitch(call, &key, src.name, &sample);
        }
        let restart = self.check_motion(&key, &sample)?;
        applied.restarted = restart == Restart::Confirmed;
        self.store(call, &key, src, u, sample, restart)?;
        applied.late = self
            .last_tick_t
            .is_some_and(|lt| u.t <= lt + self.iface.time_eps_s);
        if src.drives_clock {
            call.latest = Some(call.latest.map_or(u.t, |c| c.max(u.t)));
            call.earliest = Some(call.earliest.map_or(u.t, |c| c.min(u.t)));
        }
        if self.arrivals.len() < MAX_ARRIVALS {
            self.arrivals.push(call.arrival);
        }
        self.last_update_wall = call.arrival;
        Ok(applied)
    }

    /// The time window of the call; a refusal from a clock source may re-anchor the clock when most
    /// fresh vehicles agree on another timeline ([`clock`]).
    fn admit_time(&mut self, call: &mut Call, u: &Update, src: Source) -> Result<(), Reject> {
        if !src.drives_clock && self.clock().is_none() {
            // no window yet to hold it to: a source that cannot start the clock could otherwise
            // park vehicles at any time (t = 1e9) for as long as it likes
            return Err(Reject::new(
                "no_clock",
                "the scene clock has not started: updates of sources without the clock role wait for the first clock update",
            ));
        }
        let Err(r) = call.window.check(u.t) else {
            return Ok(());
        };
        // only clock sources can move the clock: the others' refusals cost nothing more
        if !src.drives_clock {
            return Err(r);
        }
        let fresh = self.fresh_in(call);
        let key = vehicle_key(src.name, &u.id);
        if self.clock.note_refused(&key, u.t, fresh, call.arrival) {
            let old: Vec<String> = self.vehicles.keys().cloned().collect();
            for k in &old {
                self.remove(k);
            }
            self.counters.evicted_reanchor += old.len() as u64;
            self.clock.reanchor();
            // the rest of this call is on the new timeline, with no vehicle left
            call.window = self.clock.window();
            call.fresh = Some(0);
            tracing::warn!(
                t = u.t,
                "scene clock re-anchored: most vehicles agree on another time"
            );
        }
        Err(r)
    }

    /// Fresh clock vehicles at this call's arrival: one scan of the scene per call, kept up to date
    /// by the stages that add, refresh or remove them. A scan per refused update, under the scene
    /// mutex, let one client that sends a batch of refused updates cost a scan of the scene each.
    fn fresh_in(&mut self, call: &mut Call) -> usize {
        if let Some(n) = call.fresh {
            return n;
        }
        self.fresh_scans += 1;
        let n = self
            .vehicles
            .values()
            .filter(|v| self.is_fresh(v, call.arrival))
            .count();
        call.fresh = Some(n);
        n
    }

    /// A vehicle that counts for the clock at `wall`: from a clock source, heard within the stale
    /// timeout of wall time.
    pub(super) fn is_fresh(&self, v: &Vehicle, wall: Instant) -> bool {
        v.drives_clock
            && wall.saturating_duration_since(v.last_wall)
                <= Duration::from_secs_f64(self.stale_timeout)
    }

    /// Room for a new vehicle of `source` under the caps: evicts one (returns how many), or refuses.
    fn make_room(&mut self, call: &mut Call, source: &str, t: f64) -> Result<usize, Reject> {
        if self.source_len(source) >= self.max_per_source {
            return Err(Reject::new(
                "source_cap",
                format!(
                    "this source already has {} vehicles tracked (limits.max_vehicles_per_source)",
                    self.max_per_source
                ),
            ));
        }
        if self.vehicles.len() < self.max_vehicles {
            return Ok(0);
        }
        // room is made at the expense of the source holding the most vehicles, so that no source
        // can starve another by flooding ids; within it, the stalest goes
        let Some((big, big_n)) = self
            .per_source
            .iter()
            .max_by(|a, b| a.1.cmp(b.1).then_with(|| b.0.cmp(a.0)))
            .map(|(k, n)| (k.clone(), *n))
        else {
            return Err(Reject::new("vehicle_cap", "vehicle cap reached"));
        };
        let Some((sid, st)) = self
            .vehicles
            .iter()
            .filter(|(_, v)| v.source == big)
            .map(|(k, v)| (k, v.track.last().map(|s| s.t).unwrap_or(f64::NEG_INFINITY)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(k, t)| (k.clone(), t))
        else {
            return Err(Reject::new("vehicle_cap", "vehicle cap reached"));
        };
        let now = self.clock.now().unwrap_or(t).max(t);
        let smaller = big != source && self.source_len(source) < big_n;
        if !smaller && st > now - self.iface.dt_s {
            return Err(Reject::new(
                "vehicle_cap",
                format!(
                    "vehicle cap reached ({} tracked, all current)",
                    self.max_vehicles
                ),
            ));
        }
        if let Some(v) = self.remove(&sid) {
            if self.is_fresh(&v, call.arrival) {
                call.fresh = call.fresh.map(|n| n.saturating_sub(1));
            }
        }
        Ok(1)
    }

    /// Whether `sample` continues the vehicle's track, restarts it (a long gap, or a jump confirmed
    /// by the next sample: the tracker gave the id to another object), or is refused as implausible
    /// (kept aside as the possible first sample of that other object).
    fn check_motion(&mut self, key: &str, sample: &Sample) -> Result<Restart, Reject> {
        let Some((v, last)) = self
            .vehicles
            .get(key)
            .and_then(|v| v.track.last().map(|l| (v, *l)))
        else {
            return Ok(Restart::No);
        };
        let (t, x, y) = (sample.t, sample.x, sample.y);
        if t > last.t + self.stale_timeout {
            return Ok(Restart::Gap); // reappeared after a long gap
        }
        if sample.carriageway != last.carriageway && t > last.t {
            // matched on another carriageway: positions in another frame, a new track there
            return Ok(Restart::Gap);
        }
        if !(t > last.t && self.implausible(&last, t, x, y)) {
            return Ok(Restart::No);
        }
        let confirmed = v
            .pending
            .is_some_and(|p| t > p.t && !self.implausible(&p, t, x, y));
        if confirmed {
            return Ok(Restart::Confirmed);
        }
        self.vehicles.get_mut(key).expect("present").pending = Some(*sample);
        Err(Reject::new(
            "implausible_motion",
            format!(
                "a jump of {:.1} m in {:.3} s from this vehicle's last sample (limits.max_speed_mps = {})",
                (x - last.x).hypot(y - last.y),
                t - last.t,
                self.max_speed
            ),
        ))
    }

    /// Stores an admitted sample in its vehicle (created, or restarted as another object).
    fn store(
        &mut self,
        call: &mut Call,
        key: &str,
        src: Source,
        u: &Update,
        sample: Sample,
        restart: Restart,
    ) -> Result<(), Reject> {
        let was_fresh = self
            .vehicles
            .get(key)
            .is_some_and(|v| self.is_fresh(v, call.arrival));
        let is_new = !self.vehicles.contains_key(key);
        let serial = self.next_serial;
        if is_new || restart != Restart::No {
            self.next_serial += 1;
        }
        let (keep, max_samples) = (self.keep_s, self.max_samples);
        let v = self
            .vehicles
            .entry(key.to_string())
            .or_insert_with(|| Vehicle {
                track: Track::new(max_samples),
                class: None,
                length: None,
                source: src.name.to_string(),
                drives_clock: src.drives_clock,
                last_wall: call.arrival,
                pending: None,
                serial,
            });
        if restart != Restart::No {
            // a restarted track is another object for scoring
            v.serial = serial;
            v.track.clear();
            if let (Restart::Confirmed, Some(p)) = (restart, v.pending.take()) {
                let _ = v.track.push(p, keep);
            }
        }
        if let Err(PushError::NotNewer) = v.track.push(sample, keep) {
            let last = v.track.last().map(|s| s.t).unwrap_or(f64::NAN);
            if is_new {
                self.vehicles.remove(key);
            }
            return Err(Reject::new(
                "not_newer",
                format!(
                    "t = {} s is not after this vehicle's latest sample ({last} s)",
                    u.t
                ),
            ));
        }
        v.pending = None;
        v.last_wall = call.arrival;
        self.unplaced.forget(key);
        if u.class.is_some() {
            v.class = u.class.clone();
        }
        if u.length.is_some() {
            v.length = u.length;
        }
        if is_new {
            *self.per_source.entry(src.name.to_string()).or_insert(0) += 1;
        }
        if src.drives_clock && !was_fresh {
            call.fresh = call.fresh.map(|n| n + 1);
        }
        Ok(())
    }
}
