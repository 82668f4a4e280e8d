//! Properties over arbitrary inputs (proptest, a bounded number of cases per run): the ring buffer,
//! resampling and grid invariants, and the parsers and the scene never panicking on anything a client
//! can send. These stand in for coverage-guided fuzzing in CI (see docs/hardening.md).

mod common;

use std::time::Instant;

use common::*;
use deeptrack::config::{Config, LaneConfig, Limits};
use deeptrack::ingest::split;
use deeptrack::model::{read_metadata, Interface};
use deeptrack::scene::{Scene, Source, MAX_CATCHUP};
use deeptrack::tracks::{Sample, Track};
use proptest::prelude::*;

fn iface() -> Interface {
    Interface::from_metadata(&read_metadata(&model_path()).unwrap()).unwrap()
}

fn cfg() -> ProptestConfig {
    ProptestConfig {
        cases: 256,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

proptest! {
    #![proptest_config(cfg())]

    /// Any push sequence: times stay strictly increasing, the cap holds, a refused push changes nothing.
    #[test]
    fn ring_buffer_invariants(ts in prop::collection::vec(-50.0f64..50.0, 1..200), cap in 2usize..40) {
        let mut tr = Track::new(cap);
        for (k, &t) in ts.iter().enumerate() {
            let before: Vec<Sample> = tr.samples().copied().collect();
            let s = Sample { t, x: k as f64, y: 2.0 * k as f64, lane: 1, carriageway: 0 };
            match tr.push(s, 3.0) {
                Ok(()) => prop_assert_eq!(tr.last().copied(), Some(s)),
                Err(_) => {
                    let after: Vec<Sample> = tr.samples().copied().collect();
                    prop_assert_eq!(before, after);
                }
            }
            prop_assert!(tr.len() <= cap);
            let v: Vec<f64> = tr.samples().map(|s| s.t).collect();
            prop_assert!(v.windows(2).all(|w| w[0] < w[1]));
        }
    }

    /// Interpolation stays between the two samples around the query time and is exact at samples.
    #[test]
    fn resampling_is_linear_between_neighbours(
        gaps in prop::collection::vec(0.01f64..1.0, 2..30),
        ys in prop::collection::vec(-100.0f64..100.0, 30),
        q in 0.0f64..1.0,
    ) {
        let mut tr = Track::new(64);
        let mut t = 0.0;
        let mut pts = Vec::new();
        for (k, g) in gaps.iter().enumerate() {
            t += g;
            let s = Sample { t, x: 0.0, y: ys[k], lane: 1, carriageway: 0 };
            tr.push(s, 1e9).unwrap();
            pts.push(s);
        }
        for s in &pts {
            prop_assert_eq!(tr.position_at(s.t, 1e-6).unwrap().1, s.y);
        }
        let tq = pts[0].t + q * (pts.last().unwrap().t - pts[0].t);
        let y = tr.position_at(tq, 1e-6).unwrap().1;
        let j = pts.iter().rposition(|s| s.t <= tq).unwrap();
        let (a, b) = (pts[j], pts[(j + 1).min(pts.len() - 1)]);
        let (lo, hi) = (a.y.min(b.y), a.y.max(b.y));
        prop_assert!(y >= lo - 1e-9 && y <= hi + 1e-9, "{} outside [{}, {}]", y, lo, hi);
    }

    /// A neighbour's slot is inside the grid, never the ego's, and only within range and lanes.
    #[test]
    fn grid_slots(dy in -200.0f64..200.0, dlane in -3i32..=3) {
        let i = iface();
        match deeptrack::grid::slot_of(dy, dlane, &i) {
            Some((slot, off)) => {
                prop_assert!(slot < i.n_slots() && slot != i.ego_slot());
                prop_assert!(dy.abs() < i.half_range_m && dlane.abs() <= 1);
                prop_assert!(off <= i.cell_m / 2.0 + 1e-9);
            }
            None => prop_assert!(dy.abs() >= i.half_range_m || dlane.abs() > 1 || dy.abs() < i.cell_m / 2.0 && dlane == 0),
        }
    }

    /// Arbitrary bytes: the splitters never panic, and never return more elements than allowed.
    #[test]
    fn splitters_take_any_bytes(body in prop::collection::vec(any::<u8>(), 0..400)) {
        if let Ok(items) = split::split_json(&body, 50, 8) {
            prop_assert!(items.len() <= 50);
        }
        if let Ok(items) = split::split_ndjson(&body, 50, 8) {
            prop_assert!(items.len() <= 50);
        }
    }

    /// A batch of n elements (any mix of valid and broken ones) is split into n items when n is
    /// within the cap and refused as a whole beyond it; a cut anywhere inside the array is malformed.
    #[test]
    fn batches_split_into_their_elements_or_are_refused_whole(
        elems in prop::collection::vec(prop::sample::select(vec![
            "{\"id\": 1, \"t\": 1.0, \"x\": 5.0, \"y\": 1.0}", "NaN", "{oops}", "[1,[2]]", "\"]\"",
        ]), 0..80),
        cut in 1usize..1000,
    ) {
        let body = format!("[{}]", elems.join(","));
        match split::split_json(body.as_bytes(), 50, 8) {
            Ok(items) => {
                prop_assert!(elems.len() <= 50);
                prop_assert_eq!(items.len(), elems.len());
            }
            Err(e) => {
                prop_assert!(elems.len() > 50, "{:?}", e);
                prop_assert_eq!(e.code(), "batch_too_large");
            }
        }
        let cut = cut % body.len().max(1);
        if cut > 0 && elems.len() <= 50 {
            let r = split::split_json(&body.as_bytes()[..cut], 50, 8);
            prop_assert!(r.is_err(), "a body cut at byte {} of {:?} parsed", cut, body);
        }
    }

    /// Valid updates with garbage between them: every valid one survives its neighbours.
    #[test]
    fn garbage_never_costs_the_valid_neighbours(
        junk in prop::collection::vec(prop::sample::select(vec![
            "NaN", "{oops}", "\"str\"", "[1,[2]]", "-", "{\"id\":}", "1e999", "{\"a\":[{\"b\":\"]\"}]}",
        ]), 0..10),
        n_valid in 1usize..10,
    ) {
        let mut parts: Vec<String> = (0..n_valid)
            .map(|k| format!("{{\"id\": {k}, \"t\": 1.0, \"x\": 5.0, \"y\": 1.0}}"))
            .collect();
        for (k, j) in junk.iter().enumerate() {
            parts.insert((k * 3) % (parts.len() + 1), j.to_string());
        }
        let body = format!("[{}]", parts.join(","));
        let items = split::split_json(body.as_bytes(), 100, 8).unwrap();
        let valid = items
            .into_iter()
            .filter_map(|i| i.ok())
            .filter(|v| deeptrack::site::validate(v.clone(), &Limits::default(), &LaneConfig::default()).is_ok())
            .count();
        prop_assert_eq!(valid, n_valid);
    }

    /// Any sequence of updates (absurd times, ids, positions): the scene never panics, the clock
    /// never goes back except by a counted re-anchor, and no call makes more than MAX_CATCHUP ticks due.
    #[test]
    fn the_scene_survives_any_update_sequence(
        ups in prop::collection::vec((0u8..6, 0usize..3, prop::sample::select(vec![
            0.0, 0.1, 0.2, 3.0, -1.0, 1e9, 4e9, 1e300, f64::NAN, 3599.0,
        ]), -1.0f64..8.0, -50.0f64..50.0), 1..120),
        live in any::<bool>(),
    ) {
        let mut c = Config::default();
        c.scene.clock = if live { deeptrack::config::ClockMode::Live } else { deeptrack::config::ClockMode::Replay };
        c.scene.max_vehicles = 5;
        c.limits.max_vehicles_per_source = 3;
        let mut sc = Scene::new(&c, iface());
        let sources = [
            Source::ANONYMOUS,
            Source { name: "radar", drives_clock: true },
            Source { name: "camera", drives_clock: false },
        ];
        let now = Instant::now();
        let mut last_clock = f64::NEG_INFINITY;
        for (k, (id, src, base, dt, y)) in ups.into_iter().enumerate() {
            let v = serde_json::json!({"id": id, "t": base + dt + k as f64 * 0.05, "x": 5.0, "y": y});
            let mut call = sc.begin(now);
            if let Ok(u) = deeptrack::site::validate(v, &c.limits, &c.lanes) {
                let _ = sc.apply(&mut call, &u, sources[src]);
            }
            sc.finish(call);
            prop_assert!(sc.due_ticks().len() as i64 <= MAX_CATCHUP);
            // the per-source counts add up to the scene and hold their caps
            let counts: Vec<usize> = sources.iter().map(|s| sc.source_len(s.name)).collect();
            prop_assert_eq!(counts.iter().sum::<usize>(), sc.len());
            prop_assert!(counts.iter().all(|&n| n <= 3) && sc.len() <= 5, "{:?}", counts);
            let reanchored = sc.take_counters().reanchors > 0;
            if let Some(t) = sc.clock() {
                // a re-anchor drops every track of the old timeline, and the refused update is not kept
                prop_assert!(t >= last_clock || (reanchored && sc.is_empty()), "clock {} after {}", t, last_clock);
                last_clock = t;
            }
        }
    }

    /// Any value for any numeric key from the environment: parsed or refused, validated, no panic.
    #[test]
    fn config_overrides_never_panic(
        key in prop::sample::select(vec![
            "DEEPTRACK_SCENE_QUIET_FALLBACK_S", "DEEPTRACK_SCENE_MAX_LEAD_S", "DEEPTRACK_LIMITS_T_MAX_S",
            "DEEPTRACK_SCENE_MAX_VEHICLES", "DEEPTRACK_SERVER_MAX_CONNECTIONS", "DEEPTRACK_LANES_EDGES_M",
            "DEEPTRACK_SERVER_WS_PING_INTERVAL_S", "DEEPTRACK_SCENE_CLOCK", "DEEPTRACK_INFERENCE_BATCH_BUCKETS",
        ]),
        value in prop::sample::select(vec![
            "nan", "inf", "-inf", "1e308", "-1", "0", "0.5", "3", "[1, 2]", "[]", "[nan]", "live", "x", "",
            "99999999999999999999",
        ]),
    ) {
        let mut c = Config::default();
        let accepted = c.apply_env(vec![(key.to_string(), value.to_string())]).is_ok()
            && c.validate().is_ok();
        // no key of these takes a non-finite, empty or non-numeric value (the clock mode aside)
        let absurd = ["nan", "inf", "-inf", "[nan]", "x", "", "99999999999999999999"].contains(&value)
            || (value == "live" && key != "DEEPTRACK_SCENE_CLOCK");
        prop_assert!(!(absurd && accepted), "{}={:?} was accepted", key, value);
    }
}
