//! Physically plausible outputs from any model: every trajectory is checked, and clamped, before it is
//! scored or served.
//!
//! In the road frame `y` is the direction of travel. Unless the vehicle is reversing (its history
//! moved back more than `plausibility.reverse_threshold_m` over the last second), no point may lie
//! behind the previous one; step speeds stay within `max_speed_mps` (along) and
//! `max_lateral_speed_mps` (across); between predicted steps the along-track speed changes by at most
//! `max_accel_mps2` up and `max_decel_mps2` down; every covariance is positive definite (sigmas at
//! least `min_sigma_m`, `|rho| <= max_abs_rho`). A trajectory with a non-finite mean cannot be
//! repaired: the caller serves the kinematic one instead. Each kind of violation is counted
//! (`deeptrack_plausibility_clamps_total{kind}`).

use crate::config::PlausibilityConfig;
use crate::kinematic::Pt;

/// Violations found in one trajectory (bit set).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Violations(pub u8);

impl Violations {
    pub const BACKWARDS: u8 = 1;
    pub const SPEED: u8 = 2;
    pub const ACCEL: u8 = 4;
    pub const LATERAL: u8 = 8;
    pub const COVARIANCE: u8 = 16;
    pub const NON_FINITE: u8 = 32;
    /// Label values of `deeptrack_plausibility_clamps_total{kind}`, in bit order.
    pub const LABELS: [&'static str; 6] = [
        "backwards",
        "speed",
        "accel",
        "lateral_speed",
        "covariance",
        "non_finite",
    ];

    pub fn has(self, bit: u8) -> bool {
        self.0 & bit != 0
    }
}

/// Reversing: the history moved back along `y` by more than the threshold over its last second.
pub fn reversing(hist: &[[f32; 2]], dt: f64, threshold_m: f64) -> bool {
    let n = hist.len();
    if n < 2 {
        return false;
    }
    let back = ((1.0 / dt).round() as usize).min(n - 1);
    (hist[n - 1][1] as f64 - hist[n - 1 - back][1] as f64) < -threshold_m
}

/// Clamps a trajectory (relative to the ego's position at t0) in place and says what was wrong.
pub fn clamp(pts: &mut [Pt], dt: f64, reversing: bool, cfg: &PlausibilityConfig) -> Violations {
    let mut v = Violations::default();
    if pts.iter().any(|p| !(p.x.is_finite() && p.y.is_finite())) {
        v.0 |= Violations::NON_FINITE;
        return v;
    }
    if within(pts, dt, reversing, cfg) {
        return v;
    }
    repair(pts, dt, reversing, cfg)
}

/// `clamp`'s work on finite points that are not [`within`] the bounds: each step's speed, clamped,
/// sets where the next step starts.
fn repair(pts: &mut [Pt], dt: f64, reversing: bool, cfg: &PlausibilityConfig) -> Violations {
    let mut v = Violations::default();
    let (mut px, mut py) = (0.0f64, 0.0f64);
    let mut prev_vy: Option<f64> = None;
    let (acc, dec) = (cfg.max_accel_mps2 * dt, cfg.max_decel_mps2 * dt);
    for p in pts.iter_mut() {
        let mut vy = (p.y - py) / dt;
        let mut vx = (p.x - px) / dt;
        let (lo, hi) = if reversing {
            (-cfg.max_speed_mps, cfg.max_speed_mps)
        } else {
            (0.0, cfg.max_speed_mps)
        };
        if vy < lo {
            v.0 |= if reversing {
                Violations::SPEED
            } else {
                Violations::BACKWARDS
            };
            vy = lo;
        }
        if vy > hi {
            v.0 |= Violations::SPEED;
            vy = hi;
        }
        if let Some(pv) = prev_vy {
            // a tolerance of a micrometre per second keeps float noise from counting
            if vy > pv + acc + 1e-6 {
                v.0 |= Violations::ACCEL;
                vy = pv + acc;
            } else if vy < pv - dec - 1e-6 {
                v.0 |= Violations::ACCEL;
                vy = pv - dec;
                if !reversing && vy < 0.0 {
                    vy = 0.0;
                }
            }
        }
        if vx.abs() > cfg.max_lateral_speed_mps {
            v.0 |= Violations::LATERAL;
            vx = vx.clamp(-cfg.max_lateral_speed_mps, cfg.max_lateral_speed_mps);
        }
        p.y = py + vy * dt;
        p.x = px + vx * dt;
        px = p.x;
        py = p.y;
        prev_vy = Some(vy);
        // covariance: positive definite, never degenerate
        if !covariance_ok(p, cfg) {
            v.0 |= Violations::COVARIANCE;
            p.sx = if p.sx.is_finite() {
                p.sx.max(cfg.min_sigma_m)
            } else {
                1e3
            };
            p.sy = if p.sy.is_finite() {
                p.sy.max(cfg.min_sigma_m)
            } else {
                1e3
            };
            p.rho = if p.rho.is_finite() {
                p.rho.clamp(-cfg.max_abs_rho, cfg.max_abs_rho)
            } else {
                0.0
            };
        }
    }
    v
}

/// A covariance `clamp` keeps: sigmas finite and at least `min_sigma_m`, `|rho| <= max_abs_rho`.
fn covariance_ok(p: &Pt, cfg: &PlausibilityConfig) -> bool {
    let good_sigma = |s: f64| s >= cfg.min_sigma_m && s.is_finite();
    good_sigma(p.sx) && good_sigma(p.sy) && p.rho.abs() <= cfg.max_abs_rho
}

/// Whether `clamp` finds nothing to change in finite `pts`: its checks on the points as they are.
/// Most trajectories pass, and here each step's speed comes from the given points, not from the
/// clamped one before it, so the steps do not wait on each other's divisions (the clamping loop is
/// one chain of them; it was a third of each vehicle's experts' cost).
fn within(pts: &[Pt], dt: f64, reversing: bool, cfg: &PlausibilityConfig) -> bool {
    let lo = if reversing { -cfg.max_speed_mps } else { 0.0 };
    let (acc, dec) = (cfg.max_accel_mps2 * dt, cfg.max_decel_mps2 * dt);
    let mut ok = true;
    // no speed before the first step: no acceleration to check there (NaN compares false)
    let (mut px, mut py, mut pv) = (0.0f64, 0.0f64, f64::NAN);
    for p in pts {
        let (vy, vx) = ((p.y - py) / dt, (p.x - px) / dt);
        ok &= vy >= lo
            && vy <= cfg.max_speed_mps
            && !(vy > pv + acc + 1e-6)
            && !(vy < pv - dec - 1e-6)
            && vx.abs() <= cfg.max_lateral_speed_mps
            && covariance_ok(p, cfg);
        (px, py, pv) = (p.x, p.y, vy);
    }
    ok
}

#[cfg(test)]
mod tests {
    use super::*;

    fn traj(ys: &[f64]) -> Vec<Pt> {
        ys.iter()
            .map(|&y| Pt {
                x: 0.0,
                y,
                sx: 0.5,
                sy: 1.0,
                rho: 0.0,
            })
            .collect()
    }

    #[test]
    fn backwards_points_are_clamped_unless_reversing() {
        let cfg = PlausibilityConfig::default();
        let mut t = traj(&[0.5, 0.8, 0.6, 0.2, -0.3]);
        let v = clamp(&mut t, 0.2, false, &cfg);
        assert!(v.has(Violations::BACKWARDS), "{v:?}");
        for w in t.windows(2) {
            assert!(w[1].y >= w[0].y, "{t:?}");
        }
        assert!(t[0].y >= 0.0);
        let mut r = traj(&[-0.2, -0.4, -0.6]);
        let v = clamp(&mut r, 0.2, true, &cfg);
        assert_eq!(v, Violations::default(), "a reversing vehicle may go back");
        assert!((r[2].y + 0.6).abs() < 1e-12);
    }

    #[test]
    fn speed_acceleration_and_covariance_are_bounded() {
        let cfg = PlausibilityConfig::default();
        // 30 m/s, then 130 m/s in one step, then back
        let mut t = traj(&[6.0, 12.0, 38.0, 44.0]);
        t[1].rho = 1.5;
        t[2].sx = f64::NAN;
        t[3].sy = -1.0;
        let v = clamp(&mut t, 0.2, false, &cfg);
        assert!(
            v.has(Violations::SPEED) && v.has(Violations::ACCEL) && v.has(Violations::COVARIANCE)
        );
        for w in t.windows(2) {
            let dv = (w[1].y - w[0].y) / 0.2;
            assert!(dv <= cfg.max_speed_mps + 1e-9);
        }
        let speeds: Vec<f64> = std::iter::once(t[0].y)
            .chain(t.windows(2).map(|w| w[1].y - w[0].y))
            .map(|d| d / 0.2)
            .collect();
        for w in speeds.windows(2) {
            assert!(w[1] - w[0] <= cfg.max_accel_mps2 * 0.2 + 1e-6, "{speeds:?}");
            assert!(w[0] - w[1] <= cfg.max_decel_mps2 * 0.2 + 1e-6, "{speeds:?}");
        }
        for p in &t {
            assert!(
                p.sx >= cfg.min_sigma_m
                    && p.sy >= cfg.min_sigma_m
                    && p.rho.abs() <= cfg.max_abs_rho
            );
        }
        let mut nan = traj(&[1.0, f64::NAN]);
        assert!(clamp(&mut nan, 0.2, false, &cfg).has(Violations::NON_FINITE));
    }

    #[test]
    fn a_plausible_trajectory_is_left_alone() {
        let cfg = PlausibilityConfig::default();
        let ys: Vec<f64> = (1..=25)
            .map(|k| 25.0 * k as f64 * 0.2 - 0.1 * (k as f64 * 0.2).powi(2))
            .collect();
        let mut t = traj(&ys);
        let before = t.clone();
        assert_eq!(clamp(&mut t, 0.2, false, &cfg), Violations::default());
        for (a, b) in t.iter().zip(&before) {
            assert!((a.y - b.y).abs() < 1e-9);
        }
    }

    #[test]
    fn the_quick_check_passes_exactly_what_the_repair_leaves_alone() {
        let cfg = PlausibilityConfig::default();
        // a small LCG: trajectories near and across every bound
        let mut seed = 0x2545_f491_4f6c_dd1d_u64;
        let mut u = move || {
            seed = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let (mut passed, mut failed) = (0, 0);
        for case in 0..4000 {
            let (v0, a) = (45.0 * u() - 2.0, 6.0 * u() - 4.0);
            let mut t: Vec<Pt> = (1..=25)
                .map(|k| {
                    let tk = k as f64 * 0.2;
                    Pt {
                        x: (2.0 * u() - 1.0) * 0.02 * tk,
                        y: v0 * tk + 0.5 * a * tk * tk + 0.01 * u(),
                        sx: 0.5 + u() - 0.002 * f64::from(case % 7 == 0),
                        sy: 1.0,
                        rho: 0.99 * (2.0 * u() - 1.0),
                    }
                })
                .collect();
            let reversing = case % 5 == 0;
            let quick = within(&t, 0.2, reversing, &cfg);
            let before = t.clone();
            let v = repair(&mut t, 0.2, reversing, &cfg);
            assert_eq!(quick, v == Violations::default(), "case {case}: {v:?}");
            if quick {
                passed += 1;
                for (a, b) in t.iter().zip(&before) {
                    assert!((a.y - b.y).abs() < 1e-9 && (a.x - b.x).abs() < 1e-9);
                }
            } else {
                failed += 1;
            }
        }
        assert!(
            passed > 400 && failed > 400,
            "{passed} passed, {failed} not"
        );
    }

    #[test]
    fn reversing_is_read_from_the_last_second() {
        let h: Vec<[f32; 2]> = (0..16).map(|k| [0.0, -(k as f32) * 0.3]).collect();
        assert!(reversing(&h, 0.2, 0.5));
        let h: Vec<[f32; 2]> = (0..16).map(|k| [0.0, (k as f32) * 0.3]).collect();
        assert!(!reversing(&h, 0.2, 0.5));
    }
}
