//! Scene state: all tracks, the scene clock ([`clock`]), and the tick snapshots.
//!
//! **Clock semantics.** Ticks are the grid times `T = g * tick_period`; tick `T` runs as soon as the
//! scene clock reaches `T + tick_delay` (so every vehicle's sample at `T` has arrived from a tracker
//! that sends in time order). Its inputs are built right then, at the end of the ingest call that
//! moved the clock, so a replay at any speed yields the same ticks and predictions. How the clock
//! follows the updates, and why no client can break it, is [`clock`]'s documentation.
//!
//! **Sources.** Every update comes from a source (an ingest token's name; `""` without tokens). The
//! vehicle key is `source/id` (just `id` for `""`), so one source can never write another's vehicles,
//! and each source holds at most `limits.max_vehicles_per_source` of the scene.
//!
//! **Plausibility.** A sample that implies more than `limits.max_speed_mps` (plus
//! `limits.jump_tolerance_m` of sensor noise) from the vehicle's last one is refused; a second refused
//! sample that is plausible from the first means the tracker gave the id to another object: the track
//! restarts from those two (counted).
//!
//! **Tracker faults.** A vehicle whose samples stop for up to `tracker.coast_s` is coasted through
//! the dropout ([`grid::resample`]). Each vehicle has a serial that follows the physical object: when
//! a sample falls outside its own track's motion gate but inside another track's of the same source
//! (not yet updated at that time), the tracker swapped ids and the two tracks change keys; a new id
//! whose first sample falls inside the gate of a track that stopped updating (at most
//! `tracker.restitch_max_gap_s` ago) continues that track (a split). Gates: `gate_lon_m` along and
//! `gate_lat_m` across the road around the constant-velocity extrapolation of the track, both
//! growing by `gate_growth_mps` per second of gap. Searches are bounded per ingest call
//! ([`MAX_STITCH_SEARCHES`]). A sample for a time whose tick was already built is *late*: it is kept
//! for the later ticks and counted.
//!
//! The state lives behind a `std::sync::Mutex`; every section is short and never awaits.

mod admit;
pub mod clock;
mod stitch;
pub mod unplaced;

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

use crate::config::Config;
use crate::grid::{self, Skip};
use crate::ingest::{Reject, Update};
use crate::model::{Interface, ModelInput};
use crate::spare::Spare;
use crate::tracks::{Sample, Track};
use clock::{ClockConfig, SceneClock, Window};

pub use clock::MAX_CATCHUP;

/// Bound on the arrival instants remembered between two ticks (latency metric only).
const MAX_ARRIVALS: usize = 20_000;
/// Re-stitch searches (each a scan of the scene) one ingest call may make.
pub const MAX_STITCH_SEARCHES: u32 = 32;

/// A tracked vehicle.
#[derive(Debug)]
pub struct Vehicle {
    pub track: Track,
    pub class: Option<String>,
    pub length: Option<f64>,
    pub source: String,
    /// From a source that drives the clock.
    pub drives_clock: bool,
    /// Wall time of its latest accepted update (who counts for the live clock and against a
    /// re-anchor).
    pub last_wall: Instant,
    /// The latest refused implausible sample (a possible id switch).
    pending: Option<Sample>,
    /// Follows the physical vehicle through id re-stitches (live scoring keys on it).
    pub serial: u64,
}

/// Everything the inference worker needs for one tick.
#[derive(Debug)]
pub struct TickJob {
    pub g: i64,
    pub t0: f64,
    pub ids: Vec<String>,
    pub serials: Vec<u64>,
    pub lanes: Vec<i32>,
    /// Per vehicle: its carriageway on the site map (0 without one).
    pub carriageways: Vec<u16>,
    /// Per vehicle: seconds coasted through a dropout (0: observed at the tick).
    pub coasted_s: Vec<f64>,
    /// Per vehicle: its source has the `clock` role (its scores train the mixture).
    pub trains: Vec<bool>,
    /// Per vehicle: scene clock minus the time of its latest sample, when the tick was built.
    pub sample_age_s: Vec<f64>,
    pub origins: Vec<(f64, f64)>,
    /// Per vehicle: its length as its tracker gave it (alerts' footprints).
    pub lengths: Vec<Option<f64>>,
    pub inputs: Vec<ModelInput>,
    pub skipped: Vec<(String, Skip)>,
    /// Vehicles not predicted that drive against their carriageway, and where (the alerts').
    pub wrong_way: Vec<(String, crate::site::Matched)>,
    pub tracked: usize,
    pub arrivals: Vec<Instant>,
    pub started: Instant,
    /// Seconds the snapshot took (resampling, grid, inputs), from `started`.
    pub snapshot_s: f64,
}

/// Result of applying one update.
#[derive(Debug, Default)]
pub struct Applied {
    pub evicted_cap: usize,
    /// The track restarted (an implausible jump confirmed by the next sample).
    pub restarted: bool,
    /// The update was re-stitched onto another track: `swap` or `split`.
    pub restitched: Option<&'static str>,
    /// Its time's tick had already been built.
    pub late: bool,
}

/// What the motion check decided for an admitted sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Restart {
    /// It continues the track.
    No,
    /// The vehicle reappeared after more than the stale timeout: a new track.
    Gap,
    /// An implausible jump confirmed by this sample: a new track from the two.
    Confirmed,
}

/// One ingest call: the admission window is fixed when it starts.
#[derive(Debug)]
pub struct Call {
    window: Window,
    /// Fresh clock vehicles, once a refusal needed the count ([`Scene::fresh_in`]).
    fresh: Option<usize>,
    earliest: Option<f64>,
    latest: Option<f64>,
    arrival: Instant,
    stitch_budget: u32,
}

/// Counters since the last [`Scene::take_counters`].
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Counters {
    pub evicted_stale: u64,
    pub evicted_reanchor: u64,
    pub ticks_skipped: u64,
    pub reanchors: u64,
}

/// Who sent an update.
#[derive(Debug, Clone, Copy)]
pub struct Source<'a> {
    /// Namespace of its vehicle ids (`""`: none).
    pub name: &'a str,
    /// Its vehicles count for the clock (the `clock` role).
    pub drives_clock: bool,
}

impl Source<'_> {
    /// The rule for a source's name, whatever carries it (a token, an MQTT ingest topic): it
    /// prefixes vehicle ids (`<name>/<id>`) and labels budgets, so 1..=32 of `[A-Za-z0-9_.-]`.
    pub fn valid_name(name: &str) -> bool {
        !name.is_empty()
            && name.len() <= 32
            && name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "_.-".contains(c))
    }
}

impl Source<'static> {
    /// The single source of a daemon without tokens.
    pub const ANONYMOUS: Source<'static> = Source {
        name: "",
        drives_clock: true,
    };
}

/// The vehicle key of `id` from `source`.
pub fn vehicle_key(source: &str, id: &str) -> String {
    if source.is_empty() {
        id.to_string()
    } else {
        format!("{source}/{id}")
    }
}

pub struct Scene {
    pub iface: Interface,
    stale_timeout: f64,
    max_vehicles: usize,
    max_per_source: usize,
    max_samples: usize,
    max_speed: f64,
    jump_tolerance: f64,
    keep_s: f64,
    tracker: crate::config::TrackerConfig,
    next_serial: u64,
    /// Time of the latest tick built.
    last_tick_t: Option<f64>,
    vehicles: HashMap<String, Vehicle>,
    /// Vehicles heard off the site map: tracked, not predicted ([`unplaced`]).
    unplaced: unplaced::Unplaced,
    per_source: HashMap<String, usize>,
    clock: SceneClock,
    arrivals: Vec<Instant>,
    fresh_scratch: Vec<f64>,
    /// Scans of the scene for its fresh clock vehicles (at most one per ingest call).
    fresh_scans: u64,
    pub last_update_wall: Instant,
    counters: Counters,
    /// The model inputs the worker gave back, filled again by the next snapshot.
    inputs: Arc<Spare<ModelInput>>,
}

impl Scene {
    pub fn new(cfg: &Config, iface: Interface) -> Scene {
        let s = &cfg.scene;
        let clock = SceneClock::new(ClockConfig {
            mode: s.clock,
            tick_period: iface.dt_s,
            tick_delay: s.tick_delay_s,
            eps: iface.time_eps_s,
            max_lead: s.max_lead_s,
            stale_timeout: s.stale_timeout_s,
        });
        Scene {
            keep_s: iface.history_s() + s.tick_delay_s + 2.0 * iface.dt_s,
            iface,
            stale_timeout: s.stale_timeout_s,
            max_vehicles: s.max_vehicles,
            max_per_source: cfg.limits.max_vehicles_per_source,
            max_samples: s.max_samples_per_vehicle,
            max_speed: cfg.limits.max_speed_mps,
            jump_tolerance: cfg.limits.jump_tolerance_m,
            tracker: cfg.tracker.clone(),
            next_serial: 0,
            last_tick_t: None,
            vehicles: HashMap::new(),
            unplaced: Default::default(),
            per_source: HashMap::new(),
            clock,
            arrivals: Vec::new(),
            fresh_scratch: Vec::new(),
            fresh_scans: 0,
            last_update_wall: Instant::now(),
            counters: Counters::default(),
            inputs: Arc::default(),
        }
    }

    pub fn clock(&self) -> Option<f64> {
        self.clock.now()
    }

    /// Grid index of the next tick to run.
    pub fn next_tick(&self) -> Option<i64> {
        self.clock.next_tick()
    }

    /// Counters since the last call.
    pub fn take_counters(&mut self) -> Counters {
        let mut c = std::mem::take(&mut self.counters);
        c.ticks_skipped = std::mem::take(&mut self.clock.ticks_skipped);
        c.reanchors = std::mem::take(&mut self.clock.reanchors);
        c
    }

    pub fn len(&self) -> usize {
        self.vehicles.len()
    }

    pub fn is_empty(&self) -> bool {
        self.vehicles.is_empty()
    }

    pub fn vehicle(&self, key: &str) -> Option<&Vehicle> {
        self.vehicles.get(key)
    }

    /// Vehicles of one source.
    pub fn source_len(&self, source: &str) -> usize {
        self.per_source.get(source).copied().unwrap_or(0)
    }

    fn remove(&mut self, key: &str) -> Option<Vehicle> {
        let v = self.vehicles.remove(key)?;
        if let Some(n) = self.per_source.get_mut(&v.source) {
            *n -= 1;
            if *n == 0 {
                self.per_source.remove(&v.source);
            }
        }
        Some(v)
    }

    /// Starts an ingest call.
    pub fn begin(&self, arrival: Instant) -> Call {
        Call {
            window: self.clock.window(),
            fresh: None,
            earliest: None,
            latest: None,
            arrival,
            stitch_budget: MAX_STITCH_SEARCHES,
        }
    }

    /// One update on its own (tests, benchmarks): a whole call.
    pub fn apply_one(&mut self, u: &Update, arrival: Instant) -> Result<Applied, Reject> {
        self.apply_one_from(u, arrival, Source::ANONYMOUS)
    }

    /// The carriageway of a vehicle's latest sample (map matching prefers it).
    pub fn carriageway_of(&self, src: Source, id: &str) -> Option<u16> {
        let v = self.vehicles.get(&vehicle_key(src.name, id))?;
        v.track.last().map(|s| s.carriageway)
    }

    /// One update of `src` on its own: a whole call.
    pub fn apply_one_from(
        &mut self,
        u: &Update,
        arrival: Instant,
        src: Source,
    ) -> Result<Applied, Reject> {
        let mut call = self.begin(arrival);
        let r = self.apply(&mut call, u, src);
        self.finish(call);
        r
    }

    /// Ends an ingest call: the clock moves (see [`clock`]).
    pub fn finish(&mut self, call: Call) {
        if call.latest.is_none() && self.clock.now().is_some() {
            return;
        }
        // vehicles not heard for the stale timeout of wall time (a tracker that lost most of its
        // tracks at once) do not count: else they would hold the clock until their own eviction,
        // which needs the clock to move
        let mut scratch = std::mem::take(&mut self.fresh_scratch);
        scratch.clear();
        scratch.extend(
            self.vehicles
                .values()
                .filter(|v| self.is_fresh(v, call.arrival))
                .filter_map(|v| v.track.last().map(|s| s.t)),
        );
        self.clock.settle(call.earliest, call.latest, &mut scratch);
        self.fresh_scratch = scratch;
    }

    /// The wall-clock fallback: moves the clock by `step` seconds without data.
    pub fn advance_quiet(&mut self, step: f64) {
        self.clock.advance_quiet(step);
    }

    /// Builds the jobs of every tick that is due, in order, evicting stale vehicles first.
    pub fn due_ticks(&mut self) -> Vec<TickJob> {
        let mut jobs = Vec::new();
        for g in self.clock.take_due() {
            self.evict_stale(g as f64 * self.iface.dt_s);
            jobs.push(self.snapshot(g));
            self.last_tick_t = Some(g as f64 * self.iface.dt_s);
        }
        jobs
    }

    fn evict_stale(&mut self, now: f64) {
        let limit = now - self.stale_timeout;
        let gone: Vec<String> = self
            .vehicles
            .iter()
            .filter(|(_, v)| !v.track.last().is_some_and(|s| s.t >= limit))
            .map(|(k, _)| k.clone())
            .collect();
        for k in &gone {
            self.remove(k);
        }
        self.counters.evicted_stale += gone.len() as u64;
    }

    /// Fills the model inputs the worker gives back to `spare` in later snapshots.
    pub fn share_inputs(&mut self, spare: Arc<Spare<ModelInput>>) {
        self.inputs = spare;
    }

    /// Resamples every track for tick `g` and builds the model inputs.
    pub fn snapshot(&mut self, g: i64) -> TickJob {
        let started = Instant::now();
        let mut parts = Vec::with_capacity(self.vehicles.len());
        let mut skipped = Vec::new();
        // deterministic order: by id
        let mut ids: Vec<&String> = self.vehicles.keys().collect();
        ids.sort_unstable();
        let coast = self.tracker.coast_s;
        for id in ids {
            match grid::resample(id, &self.vehicles[id].track, g, &self.iface, coast) {
                Ok(r) => parts.push(r),
                Err(s) => skipped.push((id.clone(), s)),
            }
        }
        let mut spare = self.inputs.draw();
        let inputs = grid::build_inputs(&parts, &self.iface, &mut spare);
        self.inputs.put_back(spare);
        let now = self.clock.now().unwrap_or(g as f64 * self.iface.dt_s);
        skipped.extend(self.unplaced.current(now - self.stale_timeout));
        let wrong_way = self.unplaced.wrong_way(now - unplaced::WRONG_WAY_S);
        // each part's vehicle, looked up by its id once
        let vehicles: Vec<&Vehicle> = parts.iter().map(|p| &self.vehicles[p.id]).collect();
        TickJob {
            g,
            t0: g as f64 * self.iface.dt_s,
            serials: vehicles.iter().map(|v| v.serial).collect(),
            lanes: parts.iter().map(|p| p.lane).collect(),
            carriageways: parts.iter().map(|p| p.carriageway).collect(),
            coasted_s: parts.iter().map(|p| p.coasted_s).collect(),
            trains: vehicles.iter().map(|v| v.drives_clock).collect(),
            sample_age_s: (vehicles.iter())
                .map(|v| v.track.last().map_or(0.0, |s| now - s.t))
                .collect(),
            ids: parts.iter().map(|p| p.id.to_string()).collect(),
            origins: parts.iter().map(|p| p.origin()).collect(),
            lengths: vehicles.iter().map(|v| v.length).collect(),
            inputs,
            skipped,
            wrong_way,
            tracked: self.vehicles.len() + self.unplaced.len(),
            arrivals: std::mem::take(&mut self.arrivals),
            started,
            snapshot_s: started.elapsed().as_secs_f64(),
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
            carriageway: 0,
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
        s.apply_one(&upd("a", 0.0, 0.0), now).unwrap();
        assert_eq!(s.due_ticks().len(), 0, "tick 0 needs t >= 0.1");
        s.apply_one(&upd("a", 0.1, 1.0), now).unwrap();
        let j = s.due_ticks();
        assert_eq!(j.iter().map(|j| j.g).collect::<Vec<_>>(), vec![0]);
        assert_eq!(j[0].skipped.len(), 1, "no history yet: not predicted");
        // the ingest path: ticks are taken after every update
        let mut j = Vec::new();
        for k in 2..=40 {
            s.apply_one(&upd("a", k as f64 * 0.1, k as f64), now)
                .unwrap();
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
        s.apply_one(&upd("a", 1.0, 0.0), now).unwrap();
        s.apply_one(&upd("a", 2.0, 5.0), now).unwrap();
        let r = s.apply_one(&upd("a", 1.5, 99.0), now).unwrap_err();
        assert_eq!(r.label, "not_newer");
        assert_eq!(s.vehicle("a").unwrap().track.last().unwrap().y, 5.0);
        assert_eq!(s.vehicle("a").unwrap().track.len(), 2);
    }

    #[test]
    fn cap_evicts_the_stalest_or_refuses_when_all_are_current() {
        let mut s = scene(2);
        let now = Instant::now();
        s.apply_one(&upd("a", 0.0, 0.0), now).unwrap();
        s.apply_one(&upd("b", 1.0, 0.0), now).unwrap();
        let r = s.apply_one(&upd("c", 1.0, 0.0), now).unwrap();
        assert_eq!(r.evicted_cap, 1);
        assert!(s.vehicle("a").is_none() && s.vehicle("c").is_some());
        let r = s.apply_one(&upd("d", 1.05, 0.0), now).unwrap_err();
        assert_eq!(r.label, "vehicle_cap");
        assert_eq!(s.len(), 2);
    }

    #[test]
    fn stale_vehicles_are_evicted_and_jumps_refused() {
        let mut s = scene(10);
        let now = Instant::now();
        s.apply_one(&upd("a", 0.0, 0.0), now).unwrap();
        s.apply_one(&upd("b", 0.0, 0.0), now).unwrap();
        for k in 1..=30 {
            s.apply_one(&upd("b", k as f64 * 0.1, 0.0), now).unwrap();
        }
        s.due_ticks();
        assert!(s.vehicle("a").is_none(), "unseen for > 2 s");
        assert_eq!(s.take_counters().evicted_stale, 1);
        assert_eq!(
            s.apply_one(&upd("b", 1e9, 0.0), now).unwrap_err().label,
            "time_ahead"
        );
        assert_eq!(
            s.apply_one(&upd("b", 0.5, 0.0), now).unwrap_err().label,
            "time_behind"
        );
    }

    #[test]
    fn clock_jumps_skip_ticks() {
        let mut c = Config::default();
        c.scene.clock = crate::config::ClockMode::Replay;
        c.scene.max_lead_s = 200.0;
        let mut s = Scene::new(&c, iface());
        let now = Instant::now();
        s.apply_one(&upd("a", 0.0, 0.0), now).unwrap();
        s.apply_one(&upd("a", 100.0, 0.0), now).unwrap();
        let j = s.due_ticks();
        assert_eq!(j.len() as i64, MAX_CATCHUP);
        assert_eq!(j.last().unwrap().g, 499);
        assert!(s.take_counters().ticks_skipped > 0);
    }

    /// Ten vehicles on the road at 10 Hz; one more writes 4.9 s ahead in every call.
    #[test]
    fn a_runaway_vehicle_cannot_move_the_live_clock() {
        let mut s = scene(100);
        let now = Instant::now();
        let mut ticks = 0;
        for k in 0..=40 {
            let t = k as f64 * 0.1;
            let mut call = s.begin(now);
            for v in 0..10 {
                let u = crate::synth::update(v, 10, 5, t);
                s.apply(&mut call, &u, Source::ANONYMOUS).unwrap();
            }
            let w = s.clock().map_or(0.0, |c| c + 4.9);
            let _ = s.apply(&mut call, &upd("evil", w, w * 30.0), Source::ANONYMOUS);
            s.finish(call);
            let jobs = s.due_ticks();
            ticks += jobs.len();
            assert!(
                (s.clock().unwrap() - t).abs() < 1e-9,
                "clock {:?} at {t}",
                s.clock()
            );
            for j in jobs {
                if j.t0 >= 3.0 {
                    assert!(
                        j.ids.len() >= 10,
                        "every real vehicle predicted at {}",
                        j.t0
                    );
                }
            }
        }
        assert_eq!(ticks, 20, "one tick per 0.2 s, none skipped");
        assert_eq!(s.take_counters().ticks_skipped, 0);
    }

    #[test]
    fn an_absurd_first_update_is_outvoted_by_the_road() {
        let mut s = scene(100);
        let now = Instant::now();
        s.apply_one(&upd("bogus", 1e9, 0.0), now).unwrap();
        assert_eq!(s.clock(), Some(1e9));
        let mut refused = 0;
        for k in 0..=40 {
            let t = 12.0 + k as f64 * 0.1;
            let mut call = s.begin(now);
            for v in 0..3 {
                let u = crate::synth::update(v, 3, 3, t);
                if s.apply(&mut call, &u, Source::ANONYMOUS).is_err() {
                    refused += 1;
                }
            }
            s.finish(call);
            s.due_ticks();
        }
        assert_eq!(
            refused, 2,
            "two refusals agree, then the scene moves to their time"
        );
        assert!((s.clock().unwrap() - 16.0).abs() < 1e-9);
        assert!(s.vehicle("bogus").is_none());
        let c = s.take_counters();
        assert_eq!((c.reanchors, c.evicted_reanchor), (1, 1));
        assert_eq!(s.len(), 3);
    }

    #[test]
    fn a_batch_of_refused_clock_updates_costs_one_scan_of_the_scene() {
        // each refusal of a clock source counted the scene's fresh vehicles anew, under the scene
        // mutex: a batch of 500 far-off updates cost 500 scans of 400 vehicles
        let mut s = scene(1000);
        let now = Instant::now();
        let mut call = s.begin(now);
        for v in 0..400 {
            s.apply(
                &mut call,
                &crate::synth::update(v, 3, 3, 10.0),
                Source::ANONYMOUS,
            )
            .unwrap();
        }
        s.finish(call);
        let mut call = s.begin(now);
        for v in 0..500 {
            let far = upd(&format!("far{}", v % 300), 5000.0 + v as f64 * 0.1, 0.0);
            assert!(s.apply(&mut call, &far, Source::ANONYMOUS).is_err());
        }
        s.finish(call);
        assert_eq!(s.fresh_scans, 1, "one scan for the whole call");
        assert_eq!(
            s.len(),
            400,
            "300 far ids do not outvote 400 fresh vehicles"
        );
        assert_eq!(s.take_counters().reanchors, 0);
    }

    #[test]
    fn the_count_of_fresh_vehicles_follows_the_call() {
        // vehicles added in the same call before the refusals count against the re-anchor, as a
        // count taken at each refusal would
        let mut s = scene(100);
        let now = Instant::now();
        s.apply_one(&upd("first", 10.0, 0.0), now).unwrap();
        let mut call = s.begin(now);
        assert!(s
            .apply(&mut call, &upd("far0", 900.0, 0.0), Source::ANONYMOUS)
            .is_err());
        for v in 0..3 {
            s.apply(
                &mut call,
                &crate::synth::update(v, 3, 3, 10.0),
                Source::ANONYMOUS,
            )
            .unwrap();
        }
        // 4 fresh vehicles now: 4 far ids do not move the scene, a fifth does
        for v in 1..4 {
            let u = upd(&format!("far{v}"), 900.0, 0.0);
            assert!(s.apply(&mut call, &u, Source::ANONYMOUS).is_err());
        }
        assert_eq!(s.len(), 4, "4 of 4: no majority yet");
        assert!(s
            .apply(&mut call, &upd("far4", 900.0, 0.0), Source::ANONYMOUS)
            .is_err());
        assert_eq!(s.len(), 0, "5 of 4: the scene moved to their timeline");
        s.finish(call);
        assert_eq!(s.take_counters().reanchors, 1);
    }

    #[test]
    fn teleports_are_refused_and_an_id_switch_restarts_the_track() {
        let mut s = scene(10);
        let now = Instant::now();
        for k in 0..10 {
            s.apply_one(&upd("a", k as f64 * 0.1, 30.0 * k as f64 * 0.1), now)
                .unwrap();
        }
        // 9.9 km in 0.05 s
        let r = s.apply_one(&upd("a", 0.95, 9927.0), now).unwrap_err();
        assert_eq!(r.label, "implausible_motion");
        assert_eq!(s.vehicle("a").unwrap().track.len(), 10, "buffer untouched");
        // the next sample goes on from the old track: still the same vehicle
        s.apply_one(&upd("a", 1.0, 30.0), now).unwrap();
        // another object took the id: two consistent samples far away
        assert!(s.apply_one(&upd("a", 1.1, 500.0), now).is_err());
        let r = s.apply_one(&upd("a", 1.2, 503.0), now).unwrap();
        assert!(r.restarted);
        let tr = &s.vehicle("a").unwrap().track;
        assert_eq!((tr.len(), tr.first().unwrap().y), (2, 500.0));
    }

    #[test]
    fn sources_are_namespaced_and_capped() {
        let mut c = Config::default();
        c.limits.max_vehicles_per_source = 2;
        let mut s = Scene::new(&c, iface());
        let now = Instant::now();
        let radar = Source {
            name: "radar",
            drives_clock: true,
        };
        let other = Source {
            name: "other",
            drives_clock: false,
        };
        let mut call = s.begin(now);
        s.apply(&mut call, &upd("1", 1.0, 10.0), radar).unwrap();
        s.apply(&mut call, &upd("2", 1.0, 20.0), radar).unwrap();
        assert_eq!(
            s.apply(&mut call, &upd("3", 1.0, 30.0), radar)
                .unwrap_err()
                .label,
            "source_cap"
        );
        s.finish(call);
        // the same id from another source is another vehicle; it cannot touch radar/1
        let mut call = s.begin(now);
        s.apply(&mut call, &upd("1", 1.0, 900.0), other).unwrap();
        s.finish(call);
        assert_eq!(s.vehicle("radar/1").unwrap().track.last().unwrap().y, 10.0);
        assert_eq!(s.vehicle("other/1").unwrap().track.last().unwrap().y, 900.0);
        assert_eq!((s.source_len("radar"), s.source_len("other")), (2, 1));
        // at the global cap a smaller source takes the place of the largest one's stalest vehicle
        let mut c2 = Config::default();
        c2.scene.max_vehicles = 3;
        let mut s2 = Scene::new(&c2, iface());
        // before any clock update, a source without the clock role is held off
        assert_eq!(
            s2.apply_one_from(&upd("0", 1.0, 0.0), now, other)
                .unwrap_err()
                .label,
            "no_clock"
        );
        assert!(s2.is_empty());
        s2.apply_one_from(&upd("0", 0.9, 0.0), now, radar).unwrap();
        s2.remove("radar/0");
        let mut call = s2.begin(now);
        for id in ["1", "2", "3"] {
            s2.apply(&mut call, &upd(id, 1.0, 0.0), other).unwrap();
        }
        s2.apply(&mut call, &upd("9", 1.0, 0.0), radar).unwrap();
        assert_eq!(
            s2.apply(&mut call, &upd("4", 1.0, 0.0), other)
                .unwrap_err()
                .label,
            "vehicle_cap"
        );
        s2.finish(call);
        assert_eq!((s2.source_len("other"), s2.source_len("radar")), (2, 1));
        // a source without the clock role follows the clock, it does not move it
        let mut call = s.begin(now);
        s.apply(&mut call, &upd("1", 5.0, 901.0), other).unwrap();
        s.finish(call);
        assert_eq!(s.clock(), Some(1.0));
    }

    fn at(id: &str, t: f64, x: f64, y: f64) -> Update {
        Update {
            id: id.into(),
            t,
            x,
            y,
            lane: 2,
            carriageway: 0,
            length: None,
            class: None,
        }
    }

    /// Two vehicles side by side in adjacent lanes at 25 and 20 m/s; at 2.0 s the tracker swaps
    /// their ids. The tracks follow the vehicles, not the ids.
    #[test]
    fn swapped_ids_are_restitched_onto_their_tracks() {
        let mut s = scene(10);
        let now = Instant::now();
        let (mut serial_a, mut serial_b) = (0, 0);
        for k in 0..=40 {
            let t = k as f64 * 0.1;
            let (pa, pb) = ((1.8, 25.0 * t), (5.5, 3.0 + 20.0 * t));
            let (ua, ub) = if k >= 20 { (pb, pa) } else { (pa, pb) };
            let mut call = s.begin(now);
            let ra = s
                .apply(&mut call, &at("a", t, ua.0, ua.1), Source::ANONYMOUS)
                .unwrap();
            let rb = s
                .apply(&mut call, &at("b", t, ub.0, ub.1), Source::ANONYMOUS)
                .unwrap();
            s.finish(call);
            if k == 19 {
                serial_a = s.vehicle("a").unwrap().serial;
                serial_b = s.vehicle("b").unwrap().serial;
            }
            if k == 20 {
                assert_eq!(ra.restitched, Some("swap"));
                assert_eq!(
                    rb.restitched, None,
                    "the first sample already re-stitched both"
                );
            }
        }
        // "a" now names the vehicle that was "b": its track is continuous at 20 m/s
        let a = s.vehicle("a").unwrap();
        assert_eq!(a.serial, serial_b);
        assert_eq!(s.vehicle("b").unwrap().serial, serial_a);
        let speeds: Vec<f64> = a
            .track
            .samples()
            .collect::<Vec<_>>()
            .windows(2)
            .map(|w| (w[1].y - w[0].y) / (w[1].t - w[0].t))
            .collect();
        assert!(speeds.iter().all(|v| (v - 20.0).abs() < 1e-6), "{speeds:?}");
        assert!(a.track.len() > 30, "history kept: {}", a.track.len());
    }

    /// The tracker loses "a" for 0.4 s and finds it again as "c": "c" continues the track.
    #[test]
    fn a_split_track_continues_under_its_new_id() {
        let mut s = scene(10);
        let now = Instant::now();
        for k in 0..=30 {
            let t = k as f64 * 0.1;
            s.apply_one(&at("a", t, 1.8, 25.0 * t), now).unwrap();
            s.apply_one(&at("far", t, 9.0, 500.0 + 25.0 * t), now)
                .unwrap();
        }
        let serial = s.vehicle("a").unwrap().serial;
        for k in 31..=34 {
            let t = k as f64 * 0.1;
            s.apply_one(&at("far", t, 9.0, 500.0 + 25.0 * t), now)
                .unwrap();
        }
        let r = s.apply_one(&at("c", 3.5, 1.8, 25.0 * 3.5), now).unwrap();
        assert_eq!(r.restitched, Some("split"));
        assert!(s.vehicle("a").is_none());
        let c = s.vehicle("c").unwrap();
        assert_eq!(c.serial, serial);
        assert!(c.track.len() > 30);
        // a genuinely new vehicle elsewhere is not stitched to anything
        let r = s.apply_one(&at("new", 3.5, 9.0, 100.0), now).unwrap();
        assert_eq!(r.restitched, None);
        // another source cannot take a track over, even with a sample right on its extrapolation
        let mut call = s.begin(now);
        let other = Source {
            name: "other",
            drives_clock: false,
        };
        let r = s
            .apply(&mut call, &at("x", 3.6, 9.0, 500.0 + 25.0 * 3.6), other)
            .unwrap();
        s.finish(call);
        assert_eq!(r.restitched, None);
        assert!(s.vehicle("far").is_some() && s.vehicle("other/x").is_some());
    }

    /// A dropout of 0.5 s is coasted: the vehicle is still predicted, flagged, and is nobody's
    /// neighbour meanwhile; beyond tracker.coast_s it is not predicted.
    #[test]
    fn dropouts_are_coasted_up_to_the_limit() {
        let mut s = scene(10);
        let now = Instant::now();
        let mut jobs = Vec::new();
        for k in 0..=60 {
            let t = k as f64 * 0.1;
            if !(36..=40).contains(&k) && k < 48 {
                s.apply_one(&at("a", t, 1.8, 25.0 * t), now).unwrap();
            }
            s.apply_one(&at("b", t, 1.8, 20.0 + 25.0 * t), now).unwrap();
            jobs.extend(s.due_ticks());
        }
        let find = |g: i64| jobs.iter().find(|j| j.g == g).unwrap();
        let coast = |g: i64| {
            let j = find(g);
            j.ids.iter().position(|x| x == "a").map(|i| j.coasted_s[i])
        };
        // observed at 3.4 s: a is b's neighbour (20 m behind it, same lane)
        let j = find(17);
        let ib = j.ids.iter().position(|x| x == "b").unwrap();
        assert_eq!(coast(17), Some(0.0));
        assert_eq!(j.inputs[ib].mask.iter().sum::<f32>(), 1.0);
        // tick at 3.8 s (built at 3.9 s): a's last sample is at 3.5 s
        let j = find(19);
        let i = j
            .ids
            .iter()
            .position(|x| x == "a")
            .expect("a coasted, still predicted");
        assert!((j.coasted_s[i] - 0.3).abs() < 1e-6, "{}", j.coasted_s[i]);
        assert!(
            (j.origins[i].1 - 95.0).abs() < 1e-6,
            "extrapolated at 25 m/s: {:?}",
            j.origins[i]
        );
        let ib = j.ids.iter().position(|x| x == "b").unwrap();
        assert_eq!(
            j.inputs[ib].mask.iter().sum::<f32>(),
            0.0,
            "a coasted vehicle is no neighbour"
        );
        // back from 4.1 s; its last sample is at 4.7 s: coasted to 5.6 s, dropped at 5.8 s
        assert_eq!(coast(22), Some(0.0));
        assert!((coast(28).unwrap() - 0.9).abs() < 1e-6);
        assert_eq!(coast(29), None, "coasted longer than tracker.coast_s");
    }

    #[test]
    fn late_samples_are_kept_and_counted() {
        let mut s = scene(10);
        let now = Instant::now();
        for k in 0..=20 {
            let t = k as f64 * 0.1;
            s.apply_one(&at("a", t, 1.8, 25.0 * t), now).unwrap();
            s.due_ticks();
        }
        // b's sample at 1.85 s comes after the tick at 1.8 s was built
        let r = s.apply_one(&at("b", 1.75, 9.0, 300.0), now).unwrap();
        assert!(r.late);
        let r = s.apply_one(&at("a", 2.1, 1.8, 25.0 * 2.1), now).unwrap();
        assert!(!r.late);
    }
}
