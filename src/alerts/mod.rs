//! Alerts from the served predictions: what a traffic-management centre acts on, seconds ahead.
//!
//! Each tick, after the served trajectories are chosen ([`crate::pipeline`]), [`Alerts::tick`]
//! looks for events in them ([`detect`]):
//! - **conflict**: two vehicles whose time to collision falls to `conflict_ttc_s` or less
//!   (footprints, tracked length or `alerts.default_length_m` times `alerts.width_m`, overlapping
//!   included) within `conflict_horizon_s`; the probability is that of the difference of the two
//!   predicted Gaussians (taken as independent) falling in that box, the highest over the steps
//!   ([`gauss`], [`detect::conflict`]); the time is when the time to collision reaches the limit;
//! - **hard_braking**: a deceleration of `hard_braking_mps2` over one second in the served mean
//!   (probability 1) or measured now;
//! - **braking_wave**: `wave_min_vehicles` or more consecutive vehicles of one lane braking;
//! - **zone_intrusion**: a vehicle's front inside a configured zone within `zone_horizon_s`;
//! - **wrong_way**: moving against the direction of travel: a second of backwards motion in the
//!   road frame; on a site map, a second of headings against the carriageway the vehicle is on
//!   (such a vehicle is not predicted, [`crate::scene::unplaced`], and raised from its place).
//!
//! The lifecycle makes one event one alert: an alert is raised when its probability reaches
//! `raise_probability`, keeps its id while it stays above `clear_probability`, and is cleared after
//! `clear_ticks` ticks in a row below (or without its vehicles). A tick publishes every active
//! alert (`raised` on its first tick, then `active`) and those it clears (`cleared`, once).
//!
//! When the event itself is observed (footprints overlapping, a zone entered, a hard deceleration
//! measured), its alert's lead time (event minus raise) is recorded once, and an event nobody was
//! alerted to is counted as such: the live precision and recall of the alerts.
//!
//! Who can raise what: an alert is computed from the positions the sources sent, like the
//! predictions; a source can make an alert about another source's vehicle only by placing its own
//! vehicles next to it (their ids are in the alert), and its vehicles are bounded by
//! `limits.max_vehicles_per_source`; the alerts held are bounded by `max_active`.

pub mod detect;
pub mod gauss;

use std::collections::{HashMap, HashSet};

use crate::api::{Alert, AlertState, Severity};
use crate::config::AlertsConfig;
use detect::{Across, Along, Subject, Zone};

/// The kinds of alert: the published type ([`crate::api::AlertKind`]).
pub use crate::api::AlertKind as Kind;

/// What makes two ticks' findings the same event: the kind and its subjects (a vehicle pair,
/// a vehicle and a zone, a vehicle, a wave's lane and first vehicle).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Key {
    pub kind: Kind,
    pub a: String,
    pub b: String,
}

impl Key {
    pub fn one(kind: Kind, a: &str) -> Key {
        Key::pair(kind, a, "")
    }

    pub fn pair(kind: Kind, a: &str, b: &str) -> Key {
        Key {
            kind,
            a: a.to_string(),
            b: b.to_string(),
        }
    }
}

/// One event found in one tick's predictions.
#[derive(Debug, Clone, PartialEq)]
pub struct Found {
    pub key: Key,
    pub probability: f64,
    pub time_to_event_s: f64,
    pub vehicles: Vec<String>,
    pub zone: Option<String>,
    /// Where (road frame).
    pub at: (f64, f64),
    pub carriageway: u16,
    /// The event is observed now.
    pub happening: bool,
}

/// What one tick did, for the metrics.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Tally {
    pub raised: Vec<Kind>,
    /// Events observed: (kind, lead time in s if an alert was raised before, else None).
    pub events: Vec<(Kind, Option<f64>)>,
    /// Alerts not raised because `max_active` were held.
    pub dropped: u64,
    /// Pairs beyond `max_pairs`, not checked.
    pub pairs_skipped: u64,
    pub active: [i64; Kind::ALL.len()],
}

#[derive(Debug)]
struct Active {
    id: String,
    /// The number in `id`: alerts are published in the order they were raised.
    n: u64,
    raised_t: f64,
    /// Ticks in a row below `clear_probability`.
    below: u32,
    last: Found,
    first_tick: bool,
    event_seen: bool,
    /// Found this tick (a flag, not a set of cloned keys: a jam holds a thousand alerts).
    found_now: bool,
}

/// Ongoing unalerted events remembered (so one is counted once); beyond, forgotten.
const MAX_UNALERTED: usize = 10_000;

/// The alert lifecycle's state: owned by the pipeline, touched by the inference worker only.
pub struct Alerts {
    pub cfg: AlertsConfig,
    zones: Vec<Zone>,
    /// Sigmas from a box's edge to the mean beyond which its probability is below
    /// `clear_probability` (the conflict check's cheap test).
    clear_sigmas: f64,
    active: HashMap<Key, Active>,
    unalerted: HashSet<Key>,
    next_id: u64,
}

impl Alerts {
    /// `carriageways`: the site map's carriageway names (empty without a map); a zone on a
    /// carriageway the map does not have is an error.
    pub fn new(cfg: &AlertsConfig, carriageways: &[String]) -> anyhow::Result<Alerts> {
        let zones = cfg
            .zones
            .iter()
            .map(|z| Zone::new(z, carriageways))
            .collect::<anyhow::Result<_>>()?;
        Ok(Alerts {
            cfg: cfg.clone(),
            zones,
            clear_sigmas: gauss::upper_tail_z(cfg.clear_probability),
            active: HashMap::new(),
            unalerted: HashSet::new(),
            next_id: 1,
        })
    }

    /// The events of one tick's vehicles (`dt`: the step of their trajectories).
    pub fn find(&self, s: &[Subject], dt: f64) -> (Vec<Found>, u64) {
        let cfg = &self.cfg;
        let across: Vec<Across> = s.iter().map(|v| Across::of(v, cfg, dt)).collect();
        let along: Vec<Along> = s.iter().map(|v| Along::of(v, cfg, dt)).collect();
        let z = self.clear_sigmas;
        let (pairs, skipped) = detect::pairs(s, cfg, |a, b| {
            !across[a].apart(&across[b], cfg, z) && !along[a].apart(&along[b], cfg, z)
        });
        let mut found: Vec<Found> = pairs
            .iter()
            .filter_map(|&(a, b)| detect::conflict(&s[a], &s[b], cfg, dt, z))
            .collect();
        let mut decel = Vec::with_capacity(s.len());
        for v in s {
            let (d, f) = detect::hard_braking(v, cfg, dt);
            decel.push(d);
            found.extend(f);
            found.extend(detect::wrong_way(v, cfg));
            for z in &self.zones {
                found.extend(detect::intrusion(v, z, cfg, dt));
            }
        }
        for run in detect::waves(s, &decel, cfg) {
            found.push(self.wave(s, &run));
        }
        (found, skipped)
    }

    /// A braking wave, under the key of the active wave of its lane it shares a vehicle with
    /// (a wave keeps its id while it travels upstream), else a new one.
    fn wave(&self, s: &[Subject], run: &[usize]) -> Found {
        let head = &s[run[0]];
        let lane = format!("{}/{}", head.carriageway, head.lane);
        let vehicles: Vec<String> = run.iter().map(|&i| s[i].id.to_string()).collect();
        let key = self
            .active
            .iter()
            .filter(|(k, _)| k.kind == Kind::BrakingWave && k.b == lane)
            .find(|(_, a)| a.last.vehicles.iter().any(|v| vehicles.contains(v)))
            .map(|(k, _)| k.clone())
            .unwrap_or_else(|| Key::pair(Kind::BrakingWave, head.id, &lane));
        let happening = run.iter().any(|&i| -s[i].ay >= self.cfg.wave_braking_mps2);
        let tail = &s[*run.last().expect("a run has vehicles")];
        Found {
            key,
            probability: 1.0,
            time_to_event_s: 0.0,
            vehicles,
            zone: None,
            at: (
                (head.origin.0 + tail.origin.0) / 2.0,
                (head.origin.1 + tail.origin.1) / 2.0,
            ),
            carriageway: head.carriageway,
            happening,
        }
    }

    /// Raises, keeps and clears alerts on this tick's findings (tick time `t0`); returns what the
    /// tick publishes (ordered by id) and what it did. `carriageway`: a carriageway's name.
    pub fn update(
        &mut self,
        t0: f64,
        found: Vec<Found>,
        carriageway: impl Fn(u16) -> Option<String>,
    ) -> (Vec<Alert>, Tally) {
        let mut tally = Tally::default();
        // an unalerted event is remembered while it happens (the keys borrowed, not cloned)
        let happening: HashSet<&Key> = (found.iter().filter(|f| f.happening))
            .map(|f| &f.key)
            .collect();
        self.unalerted.retain(|k| happening.contains(k));
        for f in found {
            self.absorb(t0, f, &mut tally);
        }
        let out = self.age(&carriageway, &mut tally);
        (out, tally)
    }

    /// One finding: it updates its alert, raises a new one, or is below the raise probability.
    fn absorb(&mut self, t0: f64, f: Found, tally: &mut Tally) {
        let cfg = &self.cfg;
        if let Some(a) = self.active.get_mut(&f.key) {
            a.below = if f.probability >= cfg.clear_probability {
                0
            } else {
                a.below + 1
            };
            if f.happening && !a.event_seen {
                a.event_seen = true;
                tally.events.push((f.key.kind, Some(t0 - a.raised_t)));
            }
            a.last = f;
            a.found_now = true;
            return;
        }
        if f.probability < cfg.raise_probability {
            return;
        }
        let kind = f.key.kind;
        // raised as it happens: nobody was warned (counted once while it lasts)
        if f.happening
            && self.unalerted.len() < MAX_UNALERTED
            && self.unalerted.insert(f.key.clone())
        {
            tally.events.push((kind, None));
        }
        if self.active.len() >= cfg.max_active {
            tally.dropped += 1;
            return;
        }
        let id = format!("{}-{}", kind.as_str(), self.next_id);
        self.next_id += 1;
        tally.raised.push(kind);
        let active = Active {
            id,
            n: self.next_id - 1,
            raised_t: t0,
            below: 0,
            event_seen: f.happening,
            first_tick: true,
            last: f,
            found_now: true,
        };
        self.active.insert(active.last.key.clone(), active);
    }

    /// Every alert's state after this tick (those not found tick on toward their clearing), the
    /// cleared ones published once and forgotten.
    fn age(
        &mut self,
        carriageway: &impl Fn(u16) -> Option<String>,
        tally: &mut Tally,
    ) -> Vec<Alert> {
        let mut out: Vec<(u64, Alert)> = Vec::with_capacity(self.active.len());
        let clear_ticks = self.cfg.clear_ticks;
        self.active.retain(|k, a| {
            if !std::mem::take(&mut a.found_now) {
                a.below += 1;
            }
            let state = match (a.below >= clear_ticks, a.first_tick) {
                (true, _) => AlertState::Cleared,
                (false, true) => AlertState::Raised,
                (false, false) => AlertState::Active,
            };
            a.first_tick = false;
            out.push((a.n, publish(a, state, carriageway)));
            let kept = state != AlertState::Cleared;
            if kept {
                tally.active[k.kind as usize] += 1;
            }
            kept
        });
        out.sort_unstable_by_key(|(n, _)| *n);
        out.into_iter().map(|(_, a)| a).collect()
    }
}

/// Severity: `critical` when the event is at most 1.5 s away (or happening), `warning` within
/// 3 s, `info` beyond.
pub fn severity(time_to_event_s: f64) -> Severity {
    match time_to_event_s {
        t if t <= 1.5 => Severity::Critical,
        t if t <= 3.0 => Severity::Warning,
        _ => Severity::Info,
    }
}

fn publish(a: &Active, state: AlertState, carriageway: &impl Fn(u16) -> Option<String>) -> Alert {
    let f = &a.last;
    let r3 = |v: f64| crate::view::round_to(v, 3);
    Alert {
        id: a.id.clone(),
        kind: f.key.kind,
        state,
        severity: severity(f.time_to_event_s),
        probability: r3(f.probability),
        time_to_event_s: r3(f.time_to_event_s),
        vehicles: f.vehicles.clone(),
        zone: f.zone.clone(),
        x: r3(f.at.0),
        y: r3(f.at.1),
        carriageway: carriageway(f.carriageway),
        raised_t: a.raised_t,
    }
}

#[cfg(test)]
mod tests;
