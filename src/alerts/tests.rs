use super::detect::Subject;
use super::*;
use crate::config::ZoneConfig;
use crate::kinematic::Pt;

const DT: f64 = 0.2;

/// A straight trajectory at `v` m/s along the road (and `vx` across) with sigmas growing
/// 0.2 m/s along and 0.1 m/s across.
fn straight(vx: f64, v: f64) -> Vec<Pt> {
    (1..=25)
        .map(|k| {
            let t = k as f64 * DT;
            Pt {
                x: vx * t,
                y: v * t,
                sx: 0.1 + 0.1 * t,
                sy: 0.2 + 0.2 * t,
                rho: 0.0,
            }
        })
        .collect()
}

/// Braking from `v` at `a` m/s² until stopped.
fn braking(v: f64, a: f64) -> Vec<Pt> {
    (1..=25)
        .map(|k| {
            let t = (k as f64 * DT).min(v / a);
            Pt {
                x: 0.0,
                y: v * t - 0.5 * a * t * t,
                sx: 0.2,
                sy: 0.3 + 0.2 * t,
                rho: 0.0,
            }
        })
        .collect()
}

fn subject<'a>(id: &'a str, lane: i32, origin: (f64, f64), traj: &'a [Pt], vy: f64) -> Subject<'a> {
    Subject {
        id,
        carriageway: 0,
        lane,
        origin,
        length: 4.5,
        traj,
        vy,
        ay: 0.0,
        reversing: false,
    }
}

fn alerts(cfg: AlertsConfig) -> Alerts {
    Alerts::new(&cfg, &[]).unwrap()
}

fn kinds(found: &[Found]) -> Vec<Kind> {
    let mut k: Vec<Kind> = found.iter().map(|f| f.key.kind).collect();
    k.sort();
    k
}

#[test]
fn a_fast_vehicle_closing_on_a_stopped_one_is_a_conflict_with_its_time_to_collision() {
    let (stopped, fast) = (straight(0.0, 0.0), straight(0.0, 25.0));
    // 60 m behind at 25 m/s: 55.5 m from the stopped one's rear, a time to collision of 1.5 s
    // (37.5 m) in 0.72 s, the footprints touch in 2.22 s
    let s = [
        subject("a/stopped", 2, (5.0, 100.0), &stopped, 0.0),
        subject("b/fast", 2, (5.0, 40.0), &fast, 25.0),
    ];
    let al = alerts(AlertsConfig::default());
    let (found, skipped) = al.find(&s, DT);
    assert_eq!(skipped, 0);
    assert_eq!(kinds(&found), [Kind::Conflict]);
    let c = &found[0];
    assert!(c.probability > 0.9, "{}", c.probability);
    assert!(
        (0.6..=1.01).contains(&c.time_to_event_s),
        "{}",
        c.time_to_event_s
    );
    assert_eq!(c.vehicles, ["b/fast", "a/stopped"], "in the road's order");
    assert!(!c.happening);
    // the same pair two lanes apart, or a vehicle far ahead, is not even checked
    let far = [
        subject("a/stopped", 4, (12.0, 100.0), &stopped, 0.0),
        subject("b/fast", 2, (5.0, 40.0), &fast, 25.0),
        subject("c/ahead", 2, (5.0, 400.0), &stopped, 0.0),
    ];
    assert_eq!(
        detect::pairs(&far, &al.cfg, |_, _| true).0,
        Vec::<(usize, usize)>::new()
    );
}

#[test]
fn vehicles_keeping_their_distance_or_lane_raise_nothing() {
    let (t, u) = (straight(0.0, 25.0), straight(0.0, 25.0));
    let s = [
        subject("a/1", 2, (5.0, 100.0), &t, 25.0),
        subject("a/2", 2, (5.0, 70.0), &u, 25.0),
        // side by side in the next lane
        subject("a/3", 3, (8.7, 100.0), &u, 25.0),
    ];
    let (found, _) = alerts(AlertsConfig::default()).find(&s, DT);
    assert!(found.is_empty(), "{found:?}");
}

#[test]
fn overlapping_footprints_now_are_a_conflict_happening() {
    let t = straight(0.0, 10.0);
    // b's front 3 m behind a's: within a's 4.5 m length
    let s = [
        subject("a/1", 2, (5.0, 100.0), &t, 10.0),
        subject("a/2", 2, (5.5, 97.0), &t, 10.0),
    ];
    let (found, _) = alerts(AlertsConfig::default()).find(&s, DT);
    assert_eq!(found.len(), 1);
    assert!(found[0].happening && found[0].time_to_event_s == 0.0);
}

#[test]
fn hard_braking_is_found_in_the_prediction_and_in_the_measurement() {
    let cfg = AlertsConfig::default();
    let b = braking(20.0, 6.0);
    let s = subject("a/1", 2, (5.0, 100.0), &b, 20.0);
    let (d, f) = detect::hard_braking(&s, &cfg, DT);
    assert!((d - 6.0).abs() < 0.7, "{d}");
    let f = f.expect("predicted");
    assert!(!f.happening && f.time_to_event_s < 0.5);
    // gentle braking: none; measured hard braking: happening
    let g = braking(20.0, 1.0);
    assert!(
        detect::hard_braking(&subject("a/2", 2, (5.0, 0.0), &g, 20.0), &cfg, DT)
            .1
            .is_none()
    );
    let mut m = subject("a/3", 2, (5.0, 0.0), &g, 20.0);
    m.ay = -5.0;
    assert!(detect::hard_braking(&m, &cfg, DT).1.unwrap().happening);
    // a stopped vehicle does not brake
    let z = straight(0.0, 0.0);
    assert!(
        detect::hard_braking(&subject("a/4", 2, (5.0, 0.0), &z, 0.0), &cfg, DT)
            .1
            .is_none()
    );
}

#[test]
fn three_braking_vehicles_in_a_row_are_one_wave_that_keeps_its_id_upstream() {
    let cfg = AlertsConfig::default();
    let (b, f) = (braking(15.0, 3.0), straight(0.0, 15.0));
    // lane 2, downstream first: 3 braking, one cruising, then the wave's next vehicles
    let mk = |ids: &'static [&'static str], brakes: &[bool]| -> Vec<(String, bool)> {
        ids.iter()
            .zip(brakes)
            .map(|(i, &b)| (i.to_string(), b))
            .collect()
    };
    let scene1 = mk(
        &["v/1", "v/2", "v/3", "v/4", "v/5"],
        &[true, true, true, false, false],
    );
    let scene2 = mk(
        &["v/1", "v/2", "v/3", "v/4", "v/5"],
        &[false, true, true, true, true],
    );
    let mut al = alerts(cfg.clone());
    let mut ids = Vec::new();
    for (t0, scene) in [(0.0, &scene1), (0.2, &scene2)] {
        let s: Vec<Subject> = scene
            .iter()
            .enumerate()
            .map(|(i, (id, br))| {
                let traj = if *br { &b } else { &f };
                subject(id, 2, (5.0, 500.0 - 40.0 * i as f64), traj, 15.0)
            })
            .collect();
        let (found, _) = al.find(&s, DT);
        let waves: Vec<&Found> = found
            .iter()
            .filter(|f| f.key.kind == Kind::BrakingWave)
            .collect();
        assert_eq!(waves.len(), 1, "{found:?}");
        let (out, _) = al.update(t0, found, |_| None);
        let w: Vec<&Alert> = out.iter().filter(|a| a.kind == Kind::BrakingWave).collect();
        ids.push((w[0].id.clone(), w[0].vehicles.clone()));
    }
    assert_eq!(ids[0].1, ["v/1", "v/2", "v/3"], "downstream first");
    assert_eq!(ids[1].1, ["v/2", "v/3", "v/4", "v/5"]);
    assert_eq!(ids[0].0, ids[1].0, "the same wave, one alert");
}

#[test]
fn a_vehicle_heading_into_a_closed_lane_is_alerted_before_it_enters() {
    let cfg = AlertsConfig {
        zones: vec![ZoneConfig {
            name: "lane 3 closed".into(),
            kind: "closed_lane".into(),
            carriageway: String::new(),
            polygon: vec![[7.3, 200.0], [11.0, 200.0], [11.0, 320.0], [7.3, 320.0]],
        }],
        ..Default::default()
    };
    let al = alerts(cfg.clone());
    // in lane 3, 90 m before the zone at 30 m/s: enters in 3 s
    let t = straight(0.0, 30.0);
    let (found, _) = al.find(&[subject("a/1", 3, (9.1, 110.0), &t, 30.0)], DT);
    assert_eq!(kinds(&found), [Kind::ZoneIntrusion]);
    let z = &found[0];
    assert_eq!(z.zone.as_deref(), Some("lane 3 closed"));
    assert!(
        (2.6..=3.2).contains(&z.time_to_event_s),
        "{}",
        z.time_to_event_s
    );
    // in lane 2 beside it: nothing; inside: happening
    let (beside, _) = al.find(&[subject("a/2", 2, (5.5, 110.0), &t, 30.0)], DT);
    assert!(beside.is_empty(), "{beside:?}");
    let (inside, _) = al.find(&[subject("a/3", 3, (9.0, 250.0), &t, 30.0)], DT);
    assert!(inside[0].happening);
    // a zone on a carriageway the map does not have stops the daemon at start
    let mut bad = cfg.clone();
    bad.zones[0].carriageway = "north".into();
    assert!(Alerts::new(&bad, &[]).is_err());
    assert!(Alerts::new(&bad, &["south".into()]).is_err());
    assert!(Alerts::new(&bad, &["south".into(), "north".into()]).is_ok());
}

#[test]
fn wrong_way_needs_a_second_of_backwards_motion() {
    let cfg = AlertsConfig::default();
    let t = straight(0.0, -20.0);
    let mut s = subject("a/1", 2, (5.0, 100.0), &t, -20.0);
    assert!(
        detect::wrong_way(&s, &cfg).is_none(),
        "one noisy velocity is not enough"
    );
    s.reversing = true;
    assert!(detect::wrong_way(&s, &cfg).unwrap().happening);
}

fn conflict(p: f64, happening: bool) -> Found {
    Found {
        key: Key::pair(Kind::Conflict, "a/1", "a/2"),
        probability: p,
        time_to_event_s: 2.0,
        vehicles: vec!["a/1".into(), "a/2".into()],
        zone: None,
        at: (5.0, 100.0),
        carriageway: 0,
        happening,
    }
}

#[test]
fn one_event_is_one_alert_raised_kept_and_cleared_with_hysteresis() {
    let cfg = AlertsConfig::default();
    let mut al = alerts(cfg.clone());
    let mut step = |t0: f64, found: Vec<Found>| al.update(t0, found, |_| None);
    // below the raise probability: nothing
    assert!(step(0.0, vec![conflict(0.4, false)]).0.is_empty());
    let (out, tally) = step(0.2, vec![conflict(0.6, false)]);
    assert_eq!((out.len(), out[0].state), (1, AlertState::Raised));
    assert_eq!(tally.raised, [Kind::Conflict]);
    assert_eq!(out[0].severity, Severity::Warning);
    let id = out[0].id.clone();
    // dips between the two thresholds keep it, with the same id
    let (out, _) = step(0.4, vec![conflict(0.3, false)]);
    assert_eq!(
        (out[0].id.as_str(), out[0].state),
        (id.as_str(), AlertState::Active)
    );
    // the collision happens 1.0 s after the raise: lead time 1.0 s, counted once
    let (_, tally) = step(1.2, vec![conflict(1.0, true)]);
    assert_eq!(tally.events, [(Kind::Conflict, Some(1.0))]);
    let (_, tally) = step(1.4, vec![conflict(1.0, true)]);
    assert!(tally.events.is_empty());
    // gone: cleared after clear_ticks ticks, published once as cleared
    for k in 1..cfg.clear_ticks {
        let (out, _) = step(1.4 + 0.2 * k as f64, vec![]);
        assert_eq!(out[0].state, AlertState::Active);
    }
    let (out, tally) = step(9.0, vec![]);
    assert_eq!(
        (out[0].id.as_str(), out[0].state),
        (id.as_str(), AlertState::Cleared)
    );
    assert_eq!(tally.active, [0; 5]);
    assert!(step(9.2, vec![]).0.is_empty());
    // the next event of the pair is a new alert
    let (out, _) = step(9.4, vec![conflict(0.9, false)]);
    assert_ne!(out[0].id, id);
}

#[test]
fn an_event_without_an_alert_is_counted_once_and_the_alerts_held_are_bounded() {
    let cfg = AlertsConfig {
        max_active: 2,
        ..Default::default()
    };
    let mut al = alerts(cfg);
    let (_, tally) = al.update(0.0, vec![conflict(1.0, true)], |_| None);
    assert_eq!(tally.events, [(Kind::Conflict, None)], "nobody was warned");
    let (_, tally) = al.update(0.2, vec![conflict(1.0, true)], |_| None);
    assert!(tally.events.is_empty());
    let many: Vec<Found> = (0..5)
        .map(|i| Found {
            key: Key::one(Kind::HardBraking, &format!("a/{i}")),
            ..conflict(1.0, false)
        })
        .collect();
    let (out, tally) = al.update(0.4, many, |_| None);
    assert_eq!(
        (out.len(), tally.dropped),
        (2, 4),
        "one held already, one more fits"
    );
}

#[test]
fn pairs_are_bounded_and_counted() {
    let t = straight(0.0, 20.0);
    let s: Vec<Subject> = (0..40)
        .map(|i| subject("a/x", 2, (5.0, 10.0 * i as f64), &t, 20.0))
        .collect();
    let cfg = AlertsConfig {
        max_pairs: 100,
        ..Default::default()
    };
    let (pairs, skipped) = detect::pairs(&s, &cfg, |_, _| true);
    assert_eq!(pairs.len(), 100);
    // 40 vehicles 10 m apart, 120 m of range: each sees the next 12 (fewer at the end)
    let all: u64 = (0..40u64).map(|i| (39 - i).min(12)).sum();
    assert_eq!(pairs.len() as u64 + skipped, all);
}

/// The conflict check's shortcuts (ranges apart across or along, the normal tail, the strips'
/// bound) only skip what cannot change its finding: the same findings as the check that
/// integrates every step within 40 sigmas, over pairs of many offsets, speeds and spreads.
#[test]
fn the_conflict_shortcuts_change_no_finding() {
    let cfg = AlertsConfig::default();
    let z = gauss::upper_tail_z(cfg.clear_probability);
    let (mut compared, mut found, mut apart, mut apart_along) = (0, 0, 0, 0);
    for spread in [0.3, 1.0, 3.0] {
        let wide = |vx: f64, v: f64| -> Vec<Pt> {
            straight(vx, v)
                .into_iter()
                .map(|p| Pt {
                    sx: p.sx * spread,
                    sy: p.sy * spread,
                    rho: 0.3,
                    ..p
                })
                .collect()
        };
        for dx in [0.0, 1.0, 2.5, 3.66, 5.0] {
            for dy in [-110.0, -40.0, -12.0, -3.0, 6.0, 15.0, 30.0, 60.0, 110.0] {
                for (va, vb, vxb) in [(25.0, 20.0, 0.0), (20.0, 28.0, -0.8), (30.0, 0.0, 0.3)] {
                    let (ta, tb) = (wide(0.0, va), wide(vxb, vb));
                    let a = subject("a/1", 2, (5.0, 100.0), &ta, va);
                    let b = subject("a/2", 3, (5.0 + dx, 100.0 + dy), &tb, vb);
                    let exact = detect::conflict(&a, &b, &cfg, DT, 40.0);
                    let quick = detect::conflict(&a, &b, &cfg, DT, z);
                    let pick =
                        |f: &Option<Found>| f.as_ref().map(|f| (f.probability, f.time_to_event_s));
                    assert_eq!(
                        pick(&quick),
                        pick(&exact),
                        "dx {dx} dy {dy} v {va}/{vb} x{spread}"
                    );
                    let (aa, ab) = (
                        detect::Across::of(&a, &cfg, DT),
                        detect::Across::of(&b, &cfg, DT),
                    );
                    if aa.apart(&ab, &cfg, z) {
                        apart += 1;
                        assert!(exact.is_none(), "ruled out, but {exact:?}");
                    }
                    let (la, lb) = (
                        detect::Along::of(&a, &cfg, DT),
                        detect::Along::of(&b, &cfg, DT),
                    );
                    assert_eq!(la.apart(&lb, &cfg, z), lb.apart(&la, &cfg, z));
                    if la.apart(&lb, &cfg, z) {
                        apart_along += 1;
                        assert!(exact.is_none(), "ruled out along, but {exact:?}");
                    }
                    compared += 1;
                    found += usize::from(exact.is_some());
                }
            }
        }
    }
    // the grid holds findings and pairs ruled out across and along, not only one kind
    assert_eq!(compared, 405);
    assert!(
        found > 20 && apart > 20 && apart_along > 20,
        "{found} found, {apart} apart across, {apart_along} along"
    );
}

#[test]
fn the_wire_names_are_the_metric_labels_and_the_severity_bands() {
    // serde writes each variant under the name its metrics label and the page read (`as_str`)
    let wire = |v: serde_json::Value| v.as_str().unwrap_or_default().to_string();
    let kinds: Vec<String> = Kind::ALL.iter().map(|k| wire(json(k))).collect();
    assert_eq!(
        kinds,
        [
            "conflict",
            "hard_braking",
            "braking_wave",
            "zone_intrusion",
            "wrong_way"
        ]
    );
    for k in Kind::ALL {
        assert_eq!(wire(json(&k)), k.as_str());
        let back: Kind = serde_json::from_value(json(&k)).unwrap();
        assert_eq!(back, k);
    }
    for s in [AlertState::Raised, AlertState::Active, AlertState::Cleared] {
        assert_eq!(wire(json(&s)), s.to_string());
    }
    assert!(serde_json::from_str::<Kind>("\"collision\"").is_err());
    // the bands: at most 1.5 s critical, at most 3 s warning, beyond info
    let bands = [0.0, 1.5, 1.6, 3.0, 3.1].map(|t| wire(json(&severity(t))));
    assert_eq!(
        bands,
        ["critical", "critical", "warning", "warning", "info"]
    );
}

fn json<T: serde::Serialize>(v: &T) -> serde_json::Value {
    serde_json::to_value(v).unwrap()
}
