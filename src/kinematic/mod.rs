//! Kinematic predictors: the experts the served mixture blends with the network and scores live
//! beside it (see [`crate::quality`]).
//!
//! cv and decay read the same resampled history the network reads (positions relative to the ego at `t0`,
//! road frame: `x` lateral, `y` along the direction of travel):
//! - **cv**: constant velocity from the last two history points (the "CV" of every table in
//!   `models/metrics.md`).
//! - **decay**: the same velocity, plus the acceleration of a quadratic fitted to the last
//!   `kinematic.fit_s` of history, decaying as `exp(-t / decay_tau_s)`; a vehicle that brakes to a stop
//!   stays stopped (it never runs backwards), and lateral velocity decays with `lateral_tau_s` (a lane
//!   change ends). This is the model Autoware added to its map-based prediction for the same reason.
//!
//! Their uncertainty is a per-horizon table (`kinematic.sigma_lon_m`, `sigma_lat_m` at 1..5 s,
//! linear in between), calibrated on US-101 p1 (the first 900 s of the shared tracks): `scripts/quality-check.sh` prints the
//! measured errors and the scale that gives 95 % coverage (docs/quality.md).

use crate::config::KinematicConfig;

pub mod idm;

/// One predicted point relative to the ego's position at `t0`, in f64.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pt {
    pub x: f64,
    pub y: f64,
    pub sx: f64,
    pub sy: f64,
    pub rho: f64,
}

impl From<&crate::model::Gaussian> for Pt {
    fn from(g: &crate::model::Gaussian) -> Pt {
        Pt {
            x: g.mu_x as f64,
            y: g.mu_y as f64,
            sx: g.sigma_x as f64,
            sy: g.sigma_y as f64,
            rho: g.rho as f64,
        }
    }
}

/// Which predictor produced a trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Kind {
    Network = 0,
    Cv = 1,
    Decay = 2,
    Idm = 3,
}

impl Kind {
    pub const ALL: [Kind; 4] = [Kind::Network, Kind::Cv, Kind::Decay, Kind::Idm];

    pub fn as_str(self) -> &'static str {
        match self {
            Kind::Network => "network",
            Kind::Cv => "cv",
            Kind::Decay => "decay",
            Kind::Idm => "idm",
        }
    }
}

/// The one velocity rule: the displacement from `from` to `to` over the `dt` seconds between them.
pub fn finite_velocity(from: (f64, f64), to: (f64, f64), dt: f64) -> (f64, f64) {
    ((to.0 - from.0) / dt, (to.1 - from.1) / dt)
}

/// Velocity from the last two history points (m/s), relative history in metres.
pub fn velocity(hist: &[[f32; 2]], dt: f64) -> (f64, f64) {
    let n = hist.len();
    if n < 2 {
        return (0.0, 0.0);
    }
    let p = |k: usize| (hist[k][0] as f64, hist[k][1] as f64);
    finite_velocity(p(n - 2), p(n - 1), dt)
}

/// Second derivative of the least-squares quadratic through the last `n` points (spacing `dt`).
fn ls_accel(v: &[f64], dt: f64) -> f64 {
    let n = v.len();
    if n < 3 {
        return 0.0;
    }
    // normal equations of c0 + c1 t + c2 t^2 with t = k * dt, k = 0..n
    let mut s = [0.0f64; 5];
    let mut r = [0.0f64; 3];
    for (k, &y) in v.iter().enumerate() {
        let t = k as f64 * dt;
        let mut p = 1.0;
        for (j, sj) in s.iter_mut().enumerate() {
            *sj += p;
            if j < 3 {
                r[j] += p * y;
            }
            p *= t;
        }
    }
    let m = [[s[0], s[1], s[2]], [s[1], s[2], s[3]], [s[2], s[3], s[4]]];
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(&m);
    if !(d.abs() > 1e-12) {
        return 0.0;
    }
    let mut m2 = m;
    for (row, rv) in m2.iter_mut().zip(r) {
        row[2] = rv;
    }
    2.0 * det(&m2) / d
}

/// Sigma at time `t` (s) from a table at 1, 2, ... s (linear in between, from `floor` at 0).
pub fn sigma_at(table: &[f64], t: f64, floor: f64) -> f64 {
    if table.is_empty() {
        return floor;
    }
    if t <= 1.0 {
        return floor + (table[0] - floor) * t.max(0.0);
    }
    let i = (t.floor() as usize).min(table.len());
    if i >= table.len() {
        let n = table.len();
        let slope = if n >= 2 {
            table[n - 1] - table[n - 2]
        } else {
            table[0]
        };
        return table[n - 1] + slope * (t - n as f64);
    }
    let w = t - i as f64;
    table[i - 1] + (table[i] - table[i - 1]) * w
}

/// What both kinematic models read of a vehicle's history, computed once per vehicle per tick and
/// shared by every consumer (the two predictors, live scoring's speed band).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    /// Velocity at t0 (m/s): lateral, along.
    pub vx: f64,
    pub vy: f64,
    /// Along-road acceleration of the decay model's fit (m/s², clamped; 0 when it cannot be fitted).
    pub ay: f64,
}

impl State {
    pub fn of(hist: &[[f32; 2]], dt: f64, cfg: &KinematicConfig) -> State {
        let (vx, vy) = velocity(hist, dt);
        let n = ((cfg.fit_s / dt).round() as usize + 1).clamp(3, hist.len().max(3));
        let tail = &hist[hist.len().saturating_sub(n)..];
        let ys: Vec<f64> = tail.iter().map(|p| p[1] as f64).collect();
        let a = ls_accel(&ys, dt);
        let ay = if a.is_finite() {
            a.clamp(-cfg.max_decel_mps2, cfg.max_accel_mps2)
        } else {
            0.0
        };
        State { vx, vy, ay }
    }

    pub fn speed(&self) -> f64 {
        self.vx.hypot(self.vy)
    }
}

/// A kinematic trajectory of `fut_len` points at `dt` from a vehicle's [`State`].
pub fn predict(kind: Kind, st: &State, dt: f64, fut_len: usize, cfg: &KinematicConfig) -> Vec<Pt> {
    predict_on(kind, st, dt, &sigmas(dt, fut_len, cfg), cfg)
}

/// The kinematic experts' sigmas (across, along) at each step of `dt` up to `fut_len`: the same
/// for every vehicle, so a tick works them out once ([`predict_on`]).
pub fn sigmas(dt: f64, fut_len: usize, cfg: &KinematicConfig) -> Vec<(f64, f64)> {
    (1..=fut_len)
        .map(|k| {
            let t = k as f64 * dt;
            (
                sigma_at(&cfg.sigma_lat_m, t, cfg.sigma_floor_m),
                sigma_at(&cfg.sigma_lon_m, t, cfg.sigma_floor_m),
            )
        })
        .collect()
}

/// [`predict`] with its [`sigmas`] given: one point a step of `sigmas`.
pub fn predict_on(
    kind: Kind,
    st: &State,
    dt: f64,
    sigmas: &[(f64, f64)],
    cfg: &KinematicConfig,
) -> Vec<Pt> {
    points(kind, st, dt, sigmas, cfg).collect()
}

/// The points of [`predict_on`], for a caller that has a buffer to put them in.
pub fn points<'a>(
    kind: Kind,
    st: &State,
    dt: f64,
    sigmas: &'a [(f64, f64)],
    cfg: &KinematicConfig,
) -> impl Iterator<Item = Pt> + 'a {
    let (vx, vy) = (st.vx, st.vy);
    let ay = if kind == Kind::Decay { st.ay } else { 0.0 };
    let tau = cfg.decay_tau_s.max(1e-3);
    let tau_lat = cfg.lateral_tau_s.max(1e-3);
    // time at which a braking vehicle stops (decay model): v(t) = vy + ay tau (1 - e^{-t/tau})
    let t_stop = if kind == Kind::Decay && vy > 0.0 && ay < 0.0 && vy + ay * tau < 0.0 {
        Some(-tau * (1.0 + vy / (ay * tau)).ln())
    } else {
        None
    };
    // e^{-t/tau} at t = k dt is the k-th power of one step's factor: one exp a trajectory, not
    // two a point (a tick predicts 200 of them); and e^{-t_stop/tau} once
    let (step, step_lat) = ((-dt / tau).exp(), (-dt / tau_lat).exp());
    let at_stop = t_stop.map(|s| (s, (-s / tau).exp()));
    let (mut e, mut e_lat) = (1.0f64, 1.0f64);
    (sigmas.iter().enumerate()).map(move |(k, &(sx, sy))| {
        let t = (k + 1) as f64 * dt;
        (e, e_lat) = (e * step, e_lat * step_lat);
        let (x, y) = match kind {
            Kind::Decay => {
                let (tl, el) = at_stop.filter(|&(s, _)| t > s).unwrap_or((t, e));
                (
                    vx * tau_lat * (1.0 - e_lat),
                    vy * tl + ay * tau * (tl - tau * (1.0 - el)),
                )
            }
            _ => (vx * t, vy * t),
        };
        Pt {
            x,
            y,
            sx,
            sy,
            rho: 0.0,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hist(f: impl Fn(f64) -> f64, dt: f64) -> Vec<[f32; 2]> {
        (0..16)
            .map(|k| {
                let t = (k as f64 - 15.0) * dt;
                [0.0, (f(t) - f(0.0)) as f32]
            })
            .collect()
    }

    #[test]
    fn cv_extrapolates_and_decay_equals_it_without_acceleration() {
        let cfg = KinematicConfig::default();
        let h = hist(|t| 25.0 * t, 0.2);
        let cv = predict(Kind::Cv, &State::of(&h, 0.2, &cfg), 0.2, 25, &cfg);
        let dc = predict(Kind::Decay, &State::of(&h, 0.2, &cfg), 0.2, 25, &cfg);
        assert!((cv[24].y - 125.0).abs() < 1e-3, "{}", cv[24].y);
        for (a, b) in cv.iter().zip(&dc) {
            assert!((a.y - b.y).abs() < 1e-3);
        }
        // the uncertainty table is read at 1..5 s
        assert!((cv[4].sy - cfg.sigma_lon_m[0]).abs() < 1e-9);
        assert!((cv[24].sx - cfg.sigma_lat_m[4]).abs() < 1e-9);
    }

    #[test]
    fn a_braking_vehicle_stops_and_never_goes_back() {
        let cfg = KinematicConfig::default();
        // 3 m/s at t0, braking at 6 m/s^2: stops within a second
        let h = hist(|t| 3.0 * t - 3.0 * t * t, 0.2);
        let dc = predict(Kind::Decay, &State::of(&h, 0.2, &cfg), 0.2, 25, &cfg);
        let mut prev = 0.0;
        for p in &dc {
            assert!(p.y >= prev - 1e-9, "backwards: {} after {prev}", p.y);
            prev = p.y;
        }
        let cv = predict(Kind::Cv, &State::of(&h, 0.2, &cfg), 0.2, 25, &cfg);
        assert!(
            dc[24].y < 2.0 && cv[24].y > 15.0,
            "decay stops: {} vs cv {}",
            dc[24].y,
            cv[24].y
        );
        assert_eq!(dc[24].y, dc[10].y, "stopped for good");
    }

    /// The step factors' powers give the closed form's points: braking to a stop within the
    /// horizon, and accelerating while drifting across.
    #[test]
    fn decay_points_are_the_closed_form() {
        let cfg = KinematicConfig::default();
        let (tau, tau_lat) = (cfg.decay_tau_s, cfg.lateral_tau_s);
        for st in [
            State {
                vx: 0.4,
                vy: 3.0,
                ay: -6.0,
            },
            State {
                vx: -0.8,
                vy: 20.0,
                ay: 1.5,
            },
        ] {
            let t_stop =
                (st.vy + st.ay * tau < 0.0).then(|| -tau * (1.0 + st.vy / (st.ay * tau)).ln());
            let pts = predict(Kind::Decay, &st, 0.2, 25, &cfg);
            for (k, p) in pts.iter().enumerate() {
                let t = (k + 1) as f64 * 0.2;
                let tl = t_stop.map_or(t, |s| t.min(s));
                let y = st.vy * tl + st.ay * tau * (tl - tau * (1.0 - (-tl / tau).exp()));
                let x = st.vx * tau_lat * (1.0 - (-t / tau_lat).exp());
                assert!(
                    (p.y - y).abs() < 1e-9 && (p.x - x).abs() < 1e-9,
                    "{k}: {p:?}"
                );
            }
            assert_eq!(t_stop.is_some(), st.ay < 0.0, "the first case stops");
        }
    }

    #[test]
    fn ls_accel_recovers_a_parabola() {
        let v: Vec<f64> = (0..6)
            .map(|k| 0.5 * -3.0 * (k as f64 * 0.2).powi(2))
            .collect();
        assert!((ls_accel(&v, 0.2) + 3.0).abs() < 1e-9);
    }
}
