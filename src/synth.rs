//! Synthetic freeway traffic for benchmarks, the load generator and tests: `n` vehicles spread over
//! the lanes, each at its own constant speed with a little lateral sway, sampled at 10 Hz.

use crate::ingest::Update;

/// Lane centre (1 = leftmost) for 3.66 m lanes.
pub fn lane_centre(lane: i32) -> f64 {
    (lane as f64 - 0.5) * 3.66
}

/// The updates of vehicle `k` (of `n`, over `lanes` lanes) at time `t`.
pub fn update(k: usize, n: usize, lanes: usize, t: f64) -> Update {
    let lane = (k % lanes) as i32 + 1;
    let per_lane = n.div_ceil(lanes).max(1);
    let slot = k / lanes;
    let spacing = 600.0 / per_lane as f64;
    let v = 12.0 + 3.0 * lane as f64 + (k % 7) as f64 * 0.5;
    let y = slot as f64 * spacing + v * t;
    let x = lane_centre(lane) + 0.2 * (0.7 * t + k as f64).sin();
    Update {
        id: format!("v{k}"),
        t,
        x,
        y,
        lane,
        carriageway: 0,
        length: None,
        class: None,
    }
}

/// A whole scene: `n` vehicles from `t0` to `t1` at 10 Hz, in time order.
pub fn scene(n: usize, lanes: usize, t0: f64, t1: f64) -> Vec<Update> {
    let steps = ((t1 - t0) * 10.0).round() as usize;
    (0..=steps)
        .flat_map(|s| (0..n).map(move |k| update(k, n, lanes, t0 + s as f64 * 0.1)))
        .collect()
}

/// A scene fed `n` synthetic vehicles over 6 lanes for 4 s (ticks taken after every update, as a
/// tracker streaming in time order would make them), and the grid index of its last due tick.
pub fn loaded_scene(n: usize, iface: &crate::model::Interface) -> (crate::scene::Scene, i64) {
    let mut sc = crate::scene::Scene::new(&crate::config::Config::default(), iface.clone());
    let now = std::time::Instant::now();
    let mut last = 0;
    for u in scene(n, 6, 0.0, 4.0) {
        sc.apply_one(&u, now).expect("synthetic updates are valid");
        if let Some(j) = sc.due_ticks().last() {
            last = j.g;
        }
    }
    (sc, last)
}
