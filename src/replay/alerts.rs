//! Scoring a replay's alerts against what happened: the conflicts SUMO's SSM device recorded
//! (`--conflicts`, a CSV written by `deeptrack_train.sumo_incidents`) and the vehicles that
//! entered a zone (`--zones-config`: the daemon's config; entries are read from the recording).
//!
//! - A **conflict** of the truth (minimum time to collision at most [`AlertTruth::max_ttc_s`])
//!   is *recalled* when a `conflict` alert about the same two vehicles was raised at or before
//!   its time and still active within [`WINDOW_S`] before it; the lead time is the event time
//!   minus that alert's raise.
//! - An alert is a *true* alert when an SSM conflict of its pair (any recorded one) falls between
//!   its raise and [`WINDOW_S`] after its last tick; else a *false alarm*, counted per 100
//!   vehicle-minutes of predictions.
//! - A **zone entry** is the first recording row of a vehicle inside a zone; it is alerted in
//!   time when a `zone_intrusion` alert of that vehicle and zone was raised at least
//!   [`ZONE_LEAD_S`] before.
//! - A **hard braking** is read from the recording itself ([`braking_events`]): the speed along
//!   the road falling by the daemon's `hard_braking_mps2` or more over one second, from at least
//!   its `braking_min_speed_mps` (the config of `--zones-config`, else the defaults); its time is
//!   the end of that second, when a measurement can first show it. It is alerted when a
//!   `hard_braking` alert of its vehicle was raised by then (within [`TICK_S`]: the tick that
//!   measures it) and still active within [`WINDOW_S`] before; a `hard_braking` alert is true
//!   when such a braking of its vehicle falls between one second before its raise and
//!   [`WINDOW_S`] after its last tick.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use anyhow::{Context, Result};
use serde::Serialize;

use super::plan::Plan;
use crate::alerts::detect::Zone;
use crate::api::{AlertKind, TickResult};
use crate::recording::Row;

/// An alert matches an event at most this long after its last tick (it was cleared just before),
/// and must have been active within this long before the event to recall it.
pub const WINDOW_S: f64 = 5.0;
/// A zone entry is alerted in time with at least this lead.
pub const ZONE_LEAD_S: f64 = 2.0;
/// A braking is alerted if the alert came at the latest with the tick that measured it.
pub const TICK_S: f64 = 0.2;

/// One conflict the simulator recorded (recording ids and time).
#[derive(Debug, Clone, PartialEq)]
pub struct Conflict {
    pub t: f64,
    pub a: String,
    pub b: String,
    pub ttc_s: f64,
}

/// What the alerts are scored against.
#[derive(Debug, Clone, Default)]
pub struct AlertTruth {
    pub conflicts: Vec<Conflict>,
    pub zones: Vec<Zone>,
    pub max_ttc_s: f64,
    /// Hard braking: at least this deceleration over one second (m/s²) from at least this speed.
    pub braking_mps2: f64,
    pub braking_min_speed_mps: f64,
}

impl AlertTruth {
    /// The same truth on the timeline of the recording's rows after [`plan::close_pauses`].
    pub fn moved(&self, closed: &super::plan::Closed) -> AlertTruth {
        let mut a = self.clone();
        for c in &mut a.conflicts {
            c.t = closed.time(c.t);
        }
        a
    }

    /// Braking read with the daemon's own thresholds (the defaults without a config).
    pub fn new(
        conflicts: Vec<Conflict>,
        config: Option<&crate::config::Config>,
        max_ttc_s: f64,
    ) -> Result<AlertTruth> {
        let default = crate::config::AlertsConfig::default();
        let a = config.map_or(&default, |c| &c.alerts);
        Ok(AlertTruth {
            conflicts,
            zones: a
                .zones
                .iter()
                .map(|z| Zone::new(z, &[]))
                .collect::<Result<_>>()?,
            max_ttc_s,
            braking_mps2: a.hard_braking_mps2,
            braking_min_speed_mps: a.braking_min_speed_mps,
        })
    }
}

/// Reads `t,ego,foe,min_ttc_s` (a header line, then one conflict a line).
pub fn read_conflicts(path: &Path) -> Result<Vec<Conflict>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate().skip(1) {
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        let bad = || format!("{}:{}: want t,ego,foe,min_ttc_s", path.display(), n + 1);
        anyhow::ensure!(f.len() >= 4, bad());
        let t: f64 = f[0].parse().with_context(bad)?;
        let ttc_s: f64 = f[3].parse().with_context(bad)?;
        anyhow::ensure!(t.is_finite() && ttc_s.is_finite(), bad());
        out.push(Conflict {
            t,
            a: f[1].into(),
            b: f[2].into(),
            ttc_s,
        });
    }
    Ok(out)
}

/// The figures of a replay's alerts, beside the counts they come from.
#[derive(Debug, Clone, Serialize, PartialEq, Default)]
pub struct AlertScore {
    /// Alerts raised, by kind.
    pub raised: BTreeMap<String, usize>,
    pub n_conflicts: usize,
    pub n_recalled: usize,
    pub recall: f64,
    pub n_conflict_alerts: usize,
    pub n_true_alerts: usize,
    pub precision: f64,
    pub f1: f64,
    /// Each recalled conflict's lead time (s), and their median.
    pub leads_s: Vec<f64>,
    pub lead_s_median: f64,
    pub false_alarms: usize,
    pub vehicle_minutes: f64,
    pub false_alarms_per_100_vehicle_minutes: f64,
    pub n_zone_entries: usize,
    pub n_zone_entries_alerted_2s: usize,
    pub zone_alerted_2s_share: f64,
    pub zone_lead_s_median: f64,
    pub n_braking_events: usize,
    /// Alerted by the tick that measured it, and at least one second before.
    pub n_braking_alerted: usize,
    pub n_braking_alerted_1s: usize,
    pub braking_leads_s: Vec<f64>,
    pub braking_lead_s_median: f64,
    pub n_braking_alerts: usize,
    pub n_braking_true_alerts: usize,
    pub braking_precision: f64,
}

/// One alert as the stream showed it: its subjects and when it was raised and last seen
/// (recording time).
struct Seen {
    kind: AlertKind,
    vehicles: Vec<String>,
    zone: Option<String>,
    raised: f64,
    last: f64,
}

fn seen_alerts<'t>(
    ticks: impl IntoIterator<Item = &'t TickResult>,
    plan: &Plan,
) -> (Vec<Seen>, f64) {
    let mut by_id: HashMap<String, Seen> = HashMap::new();
    let mut predictions = 0usize;
    for tick in ticks {
        predictions += tick.predictions.len();
        let t = tick.t0 - plan.base;
        for a in &tick.alerts {
            let e = by_id.entry(a.id.clone()).or_insert_with(|| Seen {
                kind: a.kind,
                vehicles: a
                    .vehicles
                    .iter()
                    .map(|v| plan.recording_id(v).to_string())
                    .collect(),
                zone: a.zone.clone(),
                raised: t,
                last: t,
            });
            e.last = t;
        }
    }
    let mut v: Vec<Seen> = by_id.into_values().collect();
    v.sort_by(|a, b| a.raised.total_cmp(&b.raised));
    (v, predictions as f64 * plan.dt / 60.0)
}

fn same_pair(s: &Seen, a: &str, b: &str) -> bool {
    s.vehicles.len() == 2
        && ((s.vehicles[0] == a && s.vehicles[1] == b)
            || (s.vehicles[0] == b && s.vehicles[1] == a))
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The first time each vehicle's front is inside each zone, for vehicles first seen outside it:
/// (vehicle, zone) -> t.
fn zone_entries(rows: &[Row], zones: &[Zone]) -> BTreeMap<(String, String), f64> {
    let mut sorted: Vec<&Row> = rows.iter().collect();
    sorted.sort_by(|a, b| a.t.total_cmp(&b.t));
    let mut first_seen: HashMap<i64, ()> = HashMap::new();
    let mut inside_at_start: HashMap<(i64, &str), ()> = HashMap::new();
    let mut out: BTreeMap<(String, String), f64> = BTreeMap::new();
    for r in sorted {
        let first = first_seen.insert(r.id, ()).is_none();
        for z in zones.iter().filter(|z| z.contains(r.x, r.y)) {
            if first {
                inside_at_start.insert((r.id, z.name.as_str()), ());
            }
            if inside_at_start.contains_key(&(r.id, z.name.as_str())) {
                continue;
            }
            out.entry((r.id.to_string(), z.name.clone())).or_insert(r.t);
        }
    }
    out
}

/// Scores the alerts of the ticks against the truth.
pub fn score<'t>(
    ticks: impl IntoIterator<Item = &'t TickResult>,
    rows: &[Row],
    truth: &AlertTruth,
    plan: &Plan,
) -> AlertScore {
    let (seen, vehicle_minutes) = seen_alerts(ticks, plan);
    let t_end = rows.iter().map(|r| r.t).fold(f64::NEG_INFINITY, f64::max);
    let mut s = AlertScore {
        vehicle_minutes,
        ..Default::default()
    };
    for a in &seen {
        *s.raised.entry(a.kind.as_str().to_string()).or_insert(0) += 1;
    }
    let conflicts: Vec<&Seen> = seen
        .iter()
        .filter(|a| a.kind == AlertKind::Conflict)
        .collect();
    let mut leads = Vec::new();
    for c in truth
        .conflicts
        .iter()
        .filter(|c| c.ttc_s <= truth.max_ttc_s && c.t <= t_end)
    {
        s.n_conflicts += 1;
        let lead = conflicts
            .iter()
            .filter(|a| same_pair(a, &c.a, &c.b) && a.raised <= c.t && a.last >= c.t - WINDOW_S)
            .map(|a| c.t - a.raised)
            .fold(None, |m: Option<f64>, l| Some(m.map_or(l, |m| m.max(l))));
        if let Some(l) = lead {
            s.n_recalled += 1;
            leads.push(l);
        }
    }
    s.n_conflict_alerts = conflicts.len();
    s.n_true_alerts = conflicts
        .iter()
        .filter(|a| {
            truth
                .conflicts
                .iter()
                .any(|c| same_pair(a, &c.a, &c.b) && c.t >= a.raised && c.t <= a.last + WINDOW_S)
        })
        .count();
    s.false_alarms = s.n_conflict_alerts - s.n_true_alerts;
    let share = |n: usize, d: usize| if d == 0 { 0.0 } else { n as f64 / d as f64 };
    s.recall = share(s.n_recalled, s.n_conflicts);
    s.precision = share(s.n_true_alerts, s.n_conflict_alerts);
    s.f1 = match s.recall + s.precision {
        x if x > 0.0 => 2.0 * s.recall * s.precision / x,
        _ => 0.0,
    };
    s.lead_s_median = median(leads.clone());
    s.leads_s = leads;
    s.false_alarms_per_100_vehicle_minutes = match vehicle_minutes {
        m if m > 0.0 => 100.0 * s.false_alarms as f64 / m,
        _ => 0.0,
    };
    score_zones(&mut s, &seen, rows, truth);
    score_braking(&mut s, &seen, rows, truth);
    s
}

/// The hard brakings of a recording: (vehicle, time), each braking once until its deceleration
/// over one second falls below `mps2` again. Speeds are those between consecutive rows (along
/// the road); a gap of more than half a second starts the vehicle over.
pub fn braking_events(rows: &[Row], mps2: f64, min_speed: f64) -> Vec<(String, f64)> {
    let mut by_id: BTreeMap<i64, Vec<(f64, f64)>> = BTreeMap::new();
    for r in rows {
        by_id.entry(r.id).or_default().push((r.t, r.y));
    }
    let mut out = Vec::new();
    for (id, mut v) in by_id {
        v.sort_by(|a, b| a.0.total_cmp(&b.0));
        // (time, speed) between consecutive rows
        let speeds: Vec<(f64, f64)> = v
            .windows(2)
            .filter(|w| w[1].0 - w[0].0 > 1e-6 && w[1].0 - w[0].0 <= 0.5)
            .map(|w| {
                (
                    (w[0].0 + w[1].0) / 2.0,
                    (w[1].1 - w[0].1) / (w[1].0 - w[0].0),
                )
            })
            .collect();
        let (mut back, mut braking) = (0, false);
        for (j, &(t, vj)) in speeds.iter().enumerate() {
            while back < j && t - speeds[back + 1].0 >= 1.0 - 1e-6 {
                back += 1;
            }
            let (t0, v0) = speeds[back];
            let span = t - t0;
            if !(0.9..=1.5).contains(&span) {
                braking = false;
                continue;
            }
            let hard = v0 >= min_speed && (v0 - vj) / span >= mps2;
            if hard && !braking {
                out.push((id.to_string(), t));
            }
            braking = hard;
        }
    }
    out
}

fn score_braking(s: &mut AlertScore, seen: &[Seen], rows: &[Row], truth: &AlertTruth) {
    let events = braking_events(rows, truth.braking_mps2, truth.braking_min_speed_mps);
    let alerts: Vec<&Seen> = seen
        .iter()
        .filter(|a| a.kind == AlertKind::HardBraking)
        .collect();
    let of = |a: &Seen, v: &str| a.vehicles.len() == 1 && a.vehicles[0] == v;
    let mut leads = Vec::new();
    for (v, t) in &events {
        s.n_braking_events += 1;
        let lead = alerts
            .iter()
            .filter(|a| of(a, v) && a.raised <= t + TICK_S && a.last >= t - WINDOW_S)
            .map(|a| t - a.raised)
            .fold(None, |m: Option<f64>, l| Some(m.map_or(l, |m| m.max(l))));
        if let Some(l) = lead {
            s.n_braking_alerted += 1;
            s.n_braking_alerted_1s += usize::from(l >= 1.0);
            leads.push(l);
        }
    }
    s.braking_lead_s_median = median(leads.clone());
    s.braking_leads_s = leads;
    s.n_braking_alerts = alerts.len();
    s.n_braking_true_alerts = alerts
        .iter()
        .filter(|a| {
            events
                .iter()
                .any(|(v, t)| of(a, v) && *t >= a.raised - 1.0 && *t <= a.last + WINDOW_S)
        })
        .count();
    s.braking_precision = match s.n_braking_alerts {
        0 => 0.0,
        n => s.n_braking_true_alerts as f64 / n as f64,
    };
}

fn score_zones(s: &mut AlertScore, seen: &[Seen], rows: &[Row], truth: &AlertTruth) {
    let mut leads = Vec::new();
    for ((v, z), t) in zone_entries(rows, &truth.zones) {
        s.n_zone_entries += 1;
        let lead = seen
            .iter()
            .filter(|a| {
                a.kind == AlertKind::ZoneIntrusion
                    && a.zone.as_deref() == Some(&z)
                    && a.vehicles == [v.clone()]
            })
            .filter(|a| a.raised <= t && a.last >= t - WINDOW_S)
            .map(|a| t - a.raised)
            .fold(0.0f64, f64::max);
        s.n_zone_entries_alerted_2s += usize::from(lead >= ZONE_LEAD_S);
        leads.push(lead);
    }
    s.zone_alerted_2s_share = match s.n_zone_entries {
        0 => 0.0,
        n => s.n_zone_entries_alerted_2s as f64 / n as f64,
    };
    s.zone_lead_s_median = median(leads);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 10 Hz rows of a vehicle at 20 m/s that brakes at `decel` from t = 5 s to 7 s.
    fn braking(id: i64, decel: f64) -> Vec<Row> {
        (0..=100)
            .map(|k| {
                let t = k as f64 * 0.1;
                let b = (t - 5.0).clamp(0.0, 2.0);
                let y = 20.0 * t - 0.5 * decel * b * b - decel * 2.0 * (t - 7.0).max(0.0);
                Row {
                    id,
                    t,
                    x: 5.5,
                    y,
                    lane: 2,
                    heading: None,
                    speed: None,
                    length: None,
                    class: None,
                    world: None,
                }
            })
            .collect()
    }

    fn truth() -> AlertTruth {
        AlertTruth::new(Vec::new(), None, 1.5).unwrap()
    }

    #[test]
    fn a_hard_braking_is_one_event_when_a_second_has_shed_4_m_per_s() {
        let mut rows = braking(1, 6.0);
        rows.extend(braking(2, 3.0)); // firm, not hard
        let e = braking_events(&rows, 4.0, 5.0);
        assert_eq!(e.len(), 1, "{e:?}");
        assert_eq!(e[0].0, "1");
        // 6 m/s² from t = 5 s: 4 m/s shed over the second ending at 5.67 s (speeds between rows
        // are those of the half steps)
        assert!((e[0].1 - 5.7).abs() < 0.11, "{e:?}");
    }

    #[test]
    fn braking_alerts_are_scored_by_their_vehicle_and_time() {
        let rows = braking(1, 6.0);
        let seen = |v: &str, raised: f64, last: f64| Seen {
            kind: AlertKind::HardBraking,
            vehicles: vec![v.into()],
            zone: None,
            raised,
            last,
        };
        // ahead by 1.2 s, and a false one of a vehicle that never braked
        let mut s = AlertScore::default();
        score_braking(
            &mut s,
            &[seen("1", 4.5, 7.0), seen("9", 3.0, 4.0)],
            &rows,
            &truth(),
        );
        assert_eq!(
            (
                s.n_braking_events,
                s.n_braking_alerted,
                s.n_braking_alerted_1s
            ),
            (1, 1, 1)
        );
        assert!((s.braking_lead_s_median - 1.2).abs() < 0.11, "{s:?}");
        assert_eq!((s.n_braking_alerts, s.n_braking_true_alerts), (2, 1));
        // measured as it happens, with the next tick: alerted, with no lead
        let mut s = AlertScore::default();
        score_braking(&mut s, &[seen("1", 5.8, 7.0)], &rows, &truth());
        assert_eq!((s.n_braking_alerted, s.n_braking_alerted_1s), (1, 0));
        // too late
        let mut s = AlertScore::default();
        score_braking(&mut s, &[seen("1", 6.5, 7.0)], &rows, &truth());
        assert_eq!((s.n_braking_alerted, s.n_braking_true_alerts), (0, 1));
    }
}
