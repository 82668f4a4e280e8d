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

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use anyhow::{Context, Result};
use serde::Serialize;

use super::plan::Plan;
use crate::alerts::detect::Zone;
use crate::api::TickResult;
use crate::recording::Row;

/// An alert matches an event at most this long after its last tick (it was cleared just before),
/// and must have been active within this long before the event to recall it.
pub const WINDOW_S: f64 = 5.0;
/// A zone entry is alerted in time with at least this lead.
pub const ZONE_LEAD_S: f64 = 2.0;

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

/// The zones of a daemon config's `[alerts]` (road frame, no site map).
pub fn read_zones(config: &Path) -> Result<Vec<Zone>> {
    let cfg = crate::config::Config::from_file(config)?;
    cfg.alerts.zones.iter().map(|z| Zone::new(z, &[])).collect()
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
}

/// One alert as the stream showed it: its subjects and when it was raised and last seen
/// (recording time).
struct Seen {
    kind: String,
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
                kind: a.kind.clone(),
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
        *s.raised.entry(a.kind.clone()).or_insert(0) += 1;
    }
    let conflicts: Vec<&Seen> = seen.iter().filter(|a| a.kind == "conflict").collect();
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
    s
}

fn score_zones(s: &mut AlertScore, seen: &[Seen], rows: &[Row], truth: &AlertTruth) {
    let mut leads = Vec::new();
    for ((v, z), t) in zone_entries(rows, &truth.zones) {
        s.n_zone_entries += 1;
        let lead = seen
            .iter()
            .filter(|a| {
                a.kind == "zone_intrusion"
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
