//! The car-following expert: the Intelligent Driver Model (Treiber, Hennecke & Helbing 2000)
//! behind the ego's leader, fitted to the ego's own history.
//!
//! The rule is the evaluation's `idm` baseline (`training/deeptrack_train/baselines.py`), to the
//! same constants, grid and order; `tests/parity.rs` holds the two to the same numbers on the
//! parity scene (`tests/fixtures/idm.json`):
//! - the **leader** is the nearest occupied slot ahead in the ego's own lane of the neighbour
//!   grid (the model's input), assumed to keep its speed at t0; its gap is front bumper to front
//!   bumper less [`VEH_LEN_M`], since the trackers report front bumpers;
//! - the **fit**: time gap `T`, maximum acceleration `a` and desired speed `v0` (the highest speed
//!   of the history plus 1 or 4 m/s) are chosen from a small grid by how well IDM explains the
//!   ego's accelerations (central differences) over its last 2 s;
//! - the **rollout**: 5 s at half the model step, never backwards, braking at most
//!   [`MAX_DECEL_MPS2`];
//! - laterally, and wherever there is no leader (free flow), it is constant velocity: the cv
//!   expert's points, whose uncertainty table it shares.

use super::Pt;
use crate::model::{Interface, ModelInput};

/// The length assumed for a leader whose front bumper is tracked (m).
pub const VEH_LEN_M: f64 = 4.5;
/// Comfortable deceleration, minimum gap (m) and acceleration exponent of IDM.
const B_MPS2: f64 = 2.0;
const S0_M: f64 = 2.0;
/// The fit's grid: time gaps (s), maximum accelerations (m/s²), desired speed over the history's
/// highest (m/s).
const T_S: [f64; 4] = [0.8, 1.2, 1.6, 2.2];
const A_MPS2: [f64; 3] = [0.6, 1.2, 2.4];
const V_EXTRA_MPS: [f64; 2] = [1.0, 4.0];
/// Central-difference accelerations the fit explains: the last 2 s at 5 Hz.
const FIT_POINTS: usize = 10;
const SUBSTEPS: usize = 2;
pub const MAX_DECEL_MPS2: f64 = 9.0;

/// The leader's history in the ego's frame: the nearest occupied same-lane slot ahead.
pub fn leader<'a>(input: &'a ModelInput, iface: &Interface) -> Option<&'a [[f32; 2]]> {
    (iface.ego_slot() + 1..(iface.grid_lanes / 2 + 1) * iface.grid_cells)
        .filter(|&s| input.mask.get(s).is_some_and(|&m| m > 0.0))
        .filter_map(|s| input.nbr.get(s).filter(|h| !h.is_empty()))
        .min_by(|a, b| a[a.len() - 1][1].total_cmp(&b[b.len() - 1][1]))
        .map(Vec::as_slice)
}

/// IDM's acceleration at speed `v`, gap `gap` and closing speed `dv`, with `sqrt_ab` = sqrt(a b)
/// worked out by the caller (the fit and the rollout evaluate one `a` at many points).
fn accel(v: f64, gap: f64, dv: f64, p: &Params, sqrt_ab: f64) -> f64 {
    p.a * (1.0 - free_term(v, p.v0) - interaction_term(v, gap, dv, p.t, sqrt_ab))
}

/// IDM's free-road term, (v / v0)^4.
fn free_term(v: f64, v0: f64) -> f64 {
    (v.max(0.0) / v0).powi(4)
}

/// IDM's interaction term, (s* / gap)^2, with the desired gap s* of time gap `t`.
fn interaction_term(v: f64, gap: f64, dv: f64, t: f64, sqrt_ab: f64) -> f64 {
    let s_star = S0_M + (v * t + v * dv / (2.0 * sqrt_ab)).max(0.0);
    (s_star / gap.max(0.5)).powi(2)
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Params {
    t: f64,
    a: f64,
    v0: f64,
}

/// The points the fit reads: its accelerations are central differences.
const TAIL: usize = FIT_POINTS + 2;

/// The grid point that best explains the ego's last [`FIT_POINTS`] accelerations (the first on
/// ties, as the baseline's strict comparison keeps it), from the last along-road positions `e`
/// (ego) and `l` (leader) at step `dt`; `vmax`: the history's highest speed. What a fit point
/// measures (speed, gap, closing speed, acceleration) does not depend on the grid point, so it is
/// worked out once, not once per grid point.
fn fit(e: &[f64; TAIL], l: &[f64; TAIL], dt: f64, vmax: f64) -> Params {
    let v_h = |k: usize| (e[k + 2] - e[k]) / (2.0 * dt);
    // (speed, gap, closing speed, measured acceleration) at each fit point; arrays, as the fit
    // runs for most vehicles of every tick
    let points: [(f64, f64, f64, f64); FIT_POINTS] = std::array::from_fn(|k| {
        let acc = (e[k + 2] - 2.0 * e[k + 1] + e[k]) / (dt * dt);
        let vl = (l[k + 2] - l[k]) / (2.0 * dt);
        let gap = l[k + 1] - e[k + 1] - VEH_LEN_M;
        (v_h(k), gap, v_h(k) - vl, acc)
    });
    let mut best = Params {
        t: T_S[0],
        a: A_MPS2[0],
        v0: vmax + V_EXTRA_MPS[0],
    };
    let mut best_err = f64::INFINITY;
    // the free-road term depends on the desired speed alone, the interaction term on the time gap
    // and a alone: each is worked out once per fit point, not once per grid point (the same
    // expressions as `accel`, so the same numbers)
    let free = points.map(|(v, ..)| V_EXTRA_MPS.map(|extra| free_term(v, vmax + extra)));
    let mut inter = [0.0; FIT_POINTS];
    for t in T_S {
        for a in A_MPS2 {
            let sqrt_ab = (a * B_MPS2).sqrt();
            for (i, &(v, gap, dv, _)) in points.iter().enumerate() {
                inter[i] = interaction_term(v, gap, dv, t, sqrt_ab);
            }
            for (e, extra) in V_EXTRA_MPS.into_iter().enumerate() {
                let p = Params {
                    t,
                    a,
                    v0: vmax + extra,
                };
                let err = points
                    .iter()
                    .zip(&free)
                    .zip(&inter)
                    .map(|((&(.., acc), f), it)| (a * (1.0 - f[e] - it) - acc).powi(2))
                    .sum::<f64>()
                    / FIT_POINTS as f64;
                if err < best_err {
                    (best, best_err) = (p, err);
                }
            }
        }
    }
    best
}

/// The IDM trajectory: `cv` (the constant-velocity expert's points, relative to the ego at t0)
/// with its along-road positions replaced by the rollout behind `leader`; `cv` as it is without a
/// leader or with too short a history to fit.
pub fn predict(cv: Vec<Pt>, hist: &[[f32; 2]], leader: Option<&[[f32; 2]]>, dt: f64) -> Vec<Pt> {
    let Some(lead) = leader else { return cv };
    let n = hist.len();
    if n < TAIL || lead.len() != n {
        return cv;
    }
    if !hist.iter().chain(lead).all(|p| p[1].is_finite()) {
        return cv;
    }
    // along-road positions in f64 (exact), on the stack: the fit runs for most vehicles a tick
    let along = |h: &[[f32; 2]], k: usize| h[k][1] as f64;
    let tail = |h: &[[f32; 2]]| -> [f64; TAIL] { std::array::from_fn(|i| along(h, n - TAIL + i)) };
    let (e, l) = (tail(hist), tail(lead));
    // the one velocity rule (the last two points), as cv reads it
    let v_now = super::velocity(hist, dt).1;
    let vl = super::velocity(lead, dt).1;
    let vmax = (0..n - 2)
        .map(|k| (along(hist, k + 2) - along(hist, k)) / (2.0 * dt))
        .fold(v_now, f64::max);
    let p = fit(&e, &l, dt, vmax);
    let sqrt_ab = (p.a * B_MPS2).sqrt();
    let (mut y, mut v, mut yl) = (0.0, v_now.max(0.0), l[TAIL - 1]);
    let h = dt / SUBSTEPS as f64;
    let mut out = cv;
    for pt in out.iter_mut() {
        for _ in 0..SUBSTEPS {
            let acc = accel(v, yl - y - VEH_LEN_M, v - vl, &p, sqrt_ab).max(-MAX_DECEL_MPS2);
            let v_new = (v + acc * h).max(0.0);
            y += 0.5 * (v + v_new) * h;
            v = v_new;
            yl += vl * h;
        }
        pt.y = y;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 0.2;

    /// 16 points at 5 Hz of along-road positions `f(t)`, relative to t0 (t = -3 s ..= 0).
    fn hist(f: impl Fn(f64) -> f64) -> Vec<[f32; 2]> {
        (0..16)
            .map(|k| [0.0, f((k as f64 - 15.0) * DT) as f32])
            .collect()
    }

    fn cv(v: f64) -> Vec<Pt> {
        (1..=25)
            .map(|k| Pt {
                y: v * k as f64 * DT,
                sx: 1.0,
                sy: 1.0,
                ..Pt::default()
            })
            .collect()
    }

    #[test]
    fn without_a_leader_it_is_constant_velocity() {
        let h = hist(|t| 20.0 * t);
        assert_eq!(predict(cv(20.0), &h, None, DT), cv(20.0));
    }

    #[test]
    fn closing_on_a_slow_leader_it_brakes_and_never_reaches_it() {
        // 25 m/s towards a leader 40 m ahead doing 10 m/s: cv would drive through it
        let ego = hist(|t| 25.0 * t);
        let lead = hist(|t| 40.0 + 10.0 * t);
        let p = predict(cv(25.0), &ego, Some(&lead), DT);
        let mut prev = 0.0;
        for (k, q) in p.iter().enumerate() {
            let t = (k + 1) as f64 * DT;
            assert!(q.y >= prev, "backwards at {t}");
            assert!(
                q.y < 40.0 + 10.0 * t - 2.0,
                "into the leader at {t}: {}",
                q.y
            );
            prev = q.y;
        }
        assert!(p[24].y < 0.8 * 125.0, "braked: {} vs cv 125", p[24].y);
        // the lateral part and the uncertainty are cv's
        assert!(p
            .iter()
            .zip(cv(25.0))
            .all(|(a, b)| a.x == b.x && a.sy == b.sy));
    }

    #[test]
    fn a_free_leader_far_ahead_leaves_it_near_its_speed() {
        let ego = hist(|t| 20.0 * t);
        let lead = hist(|t| 150.0 + 20.0 * t);
        let p = predict(cv(20.0), &ego, Some(&lead), DT);
        assert!((p[24].y - 100.0).abs() < 8.0, "{}", p[24].y);
    }

    #[test]
    fn the_leader_is_the_nearest_slot_ahead_in_the_ego_lane() {
        let iface = crate::grid::tests_support::iface();
        let mut inp = ModelInput::empty(&iface);
        let put = |inp: &mut ModelInput, slot: usize, y: f32| {
            inp.mask[slot] = 1.0;
            inp.nbr[slot] = vec![[0.0, y]; iface.hist_len];
        };
        let ego = iface.ego_slot();
        put(&mut inp, ego - 1, -5.0); // behind
        put(&mut inp, ego + iface.grid_cells + 1, 12.0); // the lane to the right
        assert!(leader(&inp, &iface).is_none());
        put(&mut inp, ego + 4, 60.0);
        put(&mut inp, ego + 2, 31.0);
        assert_eq!(leader(&inp, &iface).unwrap()[0][1], 31.0);
    }
}
