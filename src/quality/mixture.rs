//! What the daemon serves: a per-horizon mixture of the four experts (the network, cv, decay, idm),
//! its weights learned live per regime from the scored predictions, and a per-horizon scale on its
//! covariance that holds the live 95 % ellipse coverage at 0.95.
//!
//! **Weights.** One weight vector per regime (lane band x speed band, the bands of the live
//! figures), horizon (1..5 s; a point between two horizons takes the linear blend of their
//! weights, so a trajectory has no step) and axis (across the road and along it: the best expert
//! across is often not the best along). As each horizon of a prediction is observed, per axis, the
//! gradient of the mixture mean's squared error on that axis with respect to each weight,
//! `2 (mean - truth) (expert - mean)`, normalized by that axis's running mean squared error at that
//! horizon and clipped to `±mixture.max_gradient`, is summed per regime and horizon; once a tick,
//! each regime-horizon with scores takes one exponentiated-gradient step with the mean of its
//! gradients, `w_e <- w_e exp(-eta g_e)`, renormalized, then a fixed share `mixture.share` of
//! the weight is spread evenly (Herbster & Warmuth's fixed share: the weights follow a change of
//! regime within the horizon's delay plus a few seconds, and no expert's weight dies for good).
//! Exponentiated gradient has a regret bound against the best fixed convex combination (Kivinen
//! & Warmuth 1997), which is at least as good as the best single expert. The squared error is the
//! sum of the axes' and each axis's mean depends on its own weights only: two separate problems.
//!
//! **Thin regimes lean on the pooled weights.** One more weight vector per carriageway and horizon
//! learns the same way from the points of all its regimes (its own mean's gradients). A regime serves
//! `n / (n + prior_points)` of its own weights and the rest of the pooled ones, `n` its scored
//! points of the last some 3,000 ticks (a discounted count): a regime of a dense stream stands
//! on its own within seconds, while one of a sparse stream (US-101's shared tracks give each of
//! the 12 regimes well under a point a tick) serves mostly what the whole road has learned
//! until its own evidence counts. Each carriageway pools its own regimes: one direction's traffic
//! moves nothing the other serves.
//!
//! **The served Gaussian.** Mean = the weighted mean of the experts' means, each axis with its
//! weights; covariance moment-matched per axis (see [`mix`]), its sigmas times the horizon's
//! calibration scale.
//!
//! **Calibration.** Per horizon, once a tick, over the served points observed that tick:
//! `log scale += rate / 10 * (outside - 0.05 * observed)`, at most `±rate` a tick, within
//! `[min_scale, max_scale]` (a stochastic-approximation quantile tracker: the scale settles where
//! 95 % of the live points fall inside, at a pace set per point, so that a few vehicles calibrate
//! as surely as many, only slower). Where fewer than 10 points a tick are scored (a sparse stream:
//! US-101's shared tracks give 1-4 a tick and horizon), each point moves the scale
//! `10 / points a tick` times as far, at most 4x: that stream's scale then settles in tens of
//! seconds instead of minutes, and a tick still moves it by at most `rate`.
//!
//! **What can move it.** Only vehicles of `clock`-role sources train the weights and the scale
//! (the caller's `trains`). One tick moves a log-weight by at most `eta * max_gradient` and a
//! log-scale by at most `rate`, whatever the traffic; a source with `m` of the `n`
//! scored vehicles of a regime contributes `m / n` of that regime's step.
//!
//! **State.** [`Learned`] is written to `mixture.state_file` (atomically: a temporary file, then
//! a rename) every `save_interval_s` with the model's sha-256 and a fingerprint of this config;
//! at start it is restored only when both match (another model starts fresh).

use std::path::Path;

use anyhow::{ensure, Context, Result};
use serde::{Deserialize, Serialize};

use super::{PointError, CHI2_95, HORIZONS};
use crate::config::MixtureConfig;
use crate::kinematic::{Kind, Pt};

/// The experts, in [`Kind`] order.
pub const EXPERTS: usize = Kind::ALL.len();

/// The state file's format: 4 since the weights are per axis (a file of version 3 starts fresh).
const STATE_VERSION: u32 = 4;

/// The axes a weight is learned for: across the road (x) and along it (y).
pub const AXES: usize = 2;
pub const ACROSS: usize = 0;
pub const ALONG: usize = 1;

/// The least running mean squared error an axis's gradients are divided by (1 cm squared).
const UNIT_FLOOR_M2: f64 = 1e-4;

/// Per tick, a regime's count of scored points keeps this share of itself (about 3,000 ticks).
const EVIDENCE_KEEP: f64 = 1.0 - 1.0 / 3000.0;

/// The number of points a tick that move the calibration by its whole rate.
const CALIBRATION_POINTS: f64 = 10.0;

/// The most a point of a sparse stream's calibration counts, in points (see the module doc).
const SPARSE_BOOST: f64 = 4.0;

/// One horizon's weights: per axis, per expert.
pub type Blend = [[f64; EXPERTS]; AXES];

/// One regime's weights: per horizon.
pub type Weights = [Blend; HORIZONS];

/// The learned state, as kept across restarts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Learned {
    /// Per regime: its own weights.
    pub weights: Vec<Weights>,
    /// Per carriageway: the weights learned from the points of all its regimes.
    pub pooled: Vec<Weights>,
    /// Per regime and horizon: its scored points, discounted by `EVIDENCE_KEEP` a tick.
    pub evidence: Vec<[f64; HORIZONS]>,
    pub sigma_scale: [f64; HORIZONS],
    /// Per horizon and axis: the running mean squared error of the mixture's mean (the
    /// gradients' unit).
    pub error_scale_m2: [[f64; AXES]; HORIZONS],
    /// Steps taken (regime-horizon updates).
    pub steps: u64,
}

impl Learned {
    fn fresh(pools: usize, regimes: usize) -> Learned {
        let even = [[[1.0 / EXPERTS as f64; EXPERTS]; AXES]; HORIZONS];
        Learned {
            weights: vec![even; regimes],
            pooled: vec![even; pools],
            evidence: vec![[0.0; HORIZONS]; regimes],
            sigma_scale: [1.0; HORIZONS],
            error_scale_m2: [[0.0; AXES]; HORIZONS],
            steps: 0,
        }
    }
}

/// The file form of [`Learned`]: what it was learned for.
#[derive(Serialize, Deserialize)]
struct Saved {
    version: u32,
    model_sha256: String,
    config: String,
    learned: Learned,
}

/// What a state file was learned for, read before its weights (whose shape depends on it).
#[derive(Deserialize)]
struct Header {
    version: u32,
    model_sha256: String,
    config: String,
}

/// This tick's sums, per regime and horizon.
#[derive(Clone, Copy, Default)]
struct Pending {
    grad: Blend,
    n: u32,
}

pub struct Mixture {
    pub cfg: MixtureConfig,
    pub learned: Learned,
    pending: Vec<[Pending; HORIZONS]>,
    /// This tick's sums for the pooled weights, per carriageway.
    pooled_pending: Vec<[Pending; HORIZONS]>,
    /// Regimes a carriageway (they are numbered carriageway first).
    per_pool: usize,
    /// Per horizon this tick: the mixture's summed squared error per axis and its count.
    err2: [([f64; AXES], u32); HORIZONS],
    /// Per horizon this tick: served points outside the 95 % ellipse, and observed.
    outside: [(u32, u32); HORIZONS],
    /// Per horizon: the points observed a tick, averaged over the last some 20 ticks.
    points_a_tick: [f64; HORIZONS],
    /// What the saved state must match: the model's sha-256 and this config.
    pub model_sha256: String,
    last_save_s: f64,
}

/// Where a point `t` seconds ahead lies between the scored horizons: (lower, upper, fraction).
fn blend(t: f64) -> (usize, usize, f64) {
    let u = (t - 1.0).clamp(0.0, (HORIZONS - 1) as f64);
    let a = (u.floor() as usize).min(HORIZONS - 1);
    ((a), (a + 1).min(HORIZONS - 1), u - a as f64)
}

/// One regime's mixture for one tick ([`Mixture::plan`]).
#[derive(Debug, Clone)]
pub struct Plan {
    /// Per step: the weights and the sigma scale.
    steps: Vec<(Blend, f64)>,
    /// The expert with the most weight along the road at 5 s.
    pub dominant: Kind,
}

impl Plan {
    /// The steps it covers.
    pub fn steps(&self) -> usize {
        self.steps.len()
    }

    /// A vehicle's served trajectory from its experts' (each as long as the plan, or shorter),
    /// appended to `out` (a tick's spare buffer, [`crate::spare::Spare`]).
    pub fn combine(&self, trajs: &[Vec<Pt>; EXPERTS], out: &mut Vec<Pt>) {
        out.extend(
            (self.steps.iter().enumerate())
                .take(trajs[0].len())
                .map(|(k, (w, scale))| {
                    let pts: [Pt; EXPERTS] = std::array::from_fn(|e| trajs[e][k]);
                    mix(&pts, w, *scale)
                }),
        );
    }
}

impl Mixture {
    /// A fresh mixture of `pools` carriageways of `per_pool` regimes each.
    pub fn new(cfg: &MixtureConfig, pools: usize, per_pool: usize, model_sha256: &str) -> Mixture {
        let (pools, per_pool) = (pools.max(1), per_pool.max(1));
        let regimes = pools * per_pool;
        Mixture {
            cfg: cfg.clone(),
            learned: Learned::fresh(pools, regimes),
            pending: vec![[Pending::default(); HORIZONS]; regimes],
            pooled_pending: vec![[Pending::default(); HORIZONS]; pools],
            per_pool,
            err2: [([0.0; AXES], 0); HORIZONS],
            outside: [(0, 0); HORIZONS],
            points_a_tick: [CALIBRATION_POINTS; HORIZONS],
            model_sha256: model_sha256.into(),
            last_save_s: f64::NAN,
        }
    }

    /// The weights `regime` serves at horizon `h`: its own and the pooled ones, by its evidence.
    pub fn served(&self, regime: usize, h: usize) -> Blend {
        let l = &self.learned;
        let n = l.evidence[regime][h];
        let own = if self.cfg.prior_points > 0.0 {
            n / (n + self.cfg.prior_points)
        } else {
            1.0
        };
        let (w, p) = (&l.weights[regime][h], &l.pooled[regime / self.per_pool][h]);
        std::array::from_fn(|a| std::array::from_fn(|e| own * w[a][e] + (1.0 - own) * p[a][e]))
    }

    /// The weights for a point `t` seconds ahead, from a regime's served weights per horizon.
    fn weights_at(served: &[Blend; HORIZONS], t: f64) -> Blend {
        let (a, b, f) = blend(t);
        let (wa, wb) = (&served[a], &served[b]);
        std::array::from_fn(|x| std::array::from_fn(|e| wa[x][e] * (1.0 - f) + wb[x][e] * f))
    }

    fn scale_at(&self, t: f64) -> f64 {
        if !self.cfg.calibrate {
            return 1.0;
        }
        let (a, b, f) = blend(t);
        let s = &self.learned.sigma_scale;
        s[a] * (1.0 - f) + s[b] * f
    }

    /// The expert with the most weight along the road at 5 s in `regime` (the axis of most of
    /// the error).
    pub fn dominant(&self, regime: usize) -> Kind {
        let w = self.served(regime, HORIZONS - 1)[ALONG];
        let k = (0..EXPERTS)
            .max_by(|&a, &b| w[a].total_cmp(&w[b]))
            .unwrap_or(0);
        Kind::ALL[k]
    }

    /// What every vehicle of `regime` is mixed with this tick: the weights and the sigma scale at
    /// each of `len` steps of `dt`, and the dominant expert. A tick works it out once a regime (a
    /// few dozen), not once a vehicle (hundreds).
    pub fn plan(&self, regime: usize, len: usize, dt: f64) -> Plan {
        // each horizon's blend of own and pooled weights once, not at every point
        let served: [Blend; HORIZONS] = std::array::from_fn(|h| self.served(regime, h));
        Plan {
            steps: (0..len)
                .map(|k| {
                    let t = (k + 1) as f64 * dt;
                    (Self::weights_at(&served, t), self.scale_at(t))
                })
                .collect(),
            dominant: self.dominant(regime),
        }
    }

    /// One observed horizon `h` of a prediction of `regime`: its experts' points and the served
    /// one (absolute), and where the vehicle was. Only a vehicle that `trains` counts.
    pub fn observe(
        &mut self,
        regime: usize,
        h: usize,
        pts: &[Pt; EXPERTS],
        served: &Pt,
        truth: (f64, f64),
        trains: bool,
    ) {
        if !trains {
            return;
        }
        let unit = self.learned.error_scale_m2[h].map(|u| u.max(UNIT_FLOOR_M2));
        let truth = [truth.0, truth.1];
        let g = self.cfg.max_gradient;
        let Some(r2) = gradient(
            &self.learned.weights[regime][h],
            pts,
            truth,
            &unit,
            g,
            &mut self.pending[regime][h],
        ) else {
            return;
        };
        let pool = regime / self.per_pool;
        gradient(
            &self.learned.pooled[pool][h],
            pts,
            truth,
            &unit,
            g,
            &mut self.pooled_pending[pool][h],
        );
        for (acc, r2) in self.err2[h].0.iter_mut().zip(r2) {
            *acc += r2.min(1e4);
        }
        self.err2[h].1 += 1;
        let m2 = PointError::of(
            (served.x, served.y),
            (served.sx, served.sy),
            served.rho,
            (truth[0], truth[1]),
        )
        .m2;
        self.outside[h].0 += u32::from(!(m2 <= CHI2_95));
        self.outside[h].1 += 1;
    }

    /// Takes this tick's steps (see the module doc) and clears its sums.
    pub fn step(&mut self) {
        let (eta, share) = (self.cfg.eta, self.cfg.share);
        let l = &mut self.learned;
        let regimes = l.weights.iter_mut().zip(l.evidence.iter_mut());
        for ((w, n), p) in regimes.zip(self.pending.iter_mut()) {
            for h in 0..HORIZONS {
                n[h] = n[h] * EVIDENCE_KEEP + p[h].n as f64;
                if eg_step(&mut w[h], &mut p[h], eta, share) {
                    l.steps += 1;
                }
            }
        }
        for (w, p) in l.pooled.iter_mut().zip(self.pooled_pending.iter_mut()) {
            for h in 0..HORIZONS {
                eg_step(&mut w[h], &mut p[h], eta, share);
            }
        }
        for h in 0..HORIZONS {
            let (se, n) = std::mem::take(&mut self.err2[h]);
            for (s, se) in self.learned.error_scale_m2[h].iter_mut().zip(se) {
                if n > 0 {
                    let mse = se / n as f64;
                    *s = if *s > 0.0 {
                        0.98 * *s + 0.02 * mse
                    } else {
                        mse
                    };
                }
            }
            let (out, n) = std::mem::take(&mut self.outside[h]);
            let pace = &mut self.points_a_tick[h];
            *pace = 0.95 * *pace + 0.05 * n as f64;
            if n > 0 && self.cfg.calibrate {
                // each point moves log(scale) by rate / 10 (up if outside, a twentieth of that
                // down if inside), up to 4x that on a sparse stream; a tick by at most the rate
                let rate = self.cfg.calibration_rate;
                let boost = (CALIBRATION_POINTS / pace.max(1e-3)).clamp(1.0, SPARSE_BOOST);
                let push = (out as f64 - 0.05 * n as f64) * boost * rate / CALIBRATION_POINTS;
                let s = &mut self.learned.sigma_scale[h];
                *s = (*s * push.clamp(-rate, rate).exp())
                    .clamp(self.cfg.min_scale, self.cfg.max_scale);
            }
        }
    }

    /// What the saved state must have been learned with: the config's learning keys.
    fn fingerprint(&self) -> String {
        let c = &self.cfg;
        format!(
            "regimes={}x{} eta={} share={} prior_points={} max_gradient={} calibrate={} rate={} scale={}..{}",
            self.learned.pooled.len(),
            self.per_pool,
            c.eta,
            c.share,
            c.prior_points,
            c.max_gradient,
            c.calibrate,
            c.calibration_rate,
            c.min_scale,
            c.max_scale
        )
    }

    /// Restores the state of `mixture.state_file` when it was learned for this model and config;
    /// Ok(false): nothing restored (no file, or another model or config: a fresh start).
    pub fn restore(&mut self) -> Result<bool> {
        let path = Path::new(&self.cfg.state_file);
        if self.cfg.state_file.is_empty() || !path.exists() {
            return Ok(false);
        }
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let head: Header = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a mixture state", path.display()))?;
        if head.version != STATE_VERSION
            || head.model_sha256 != self.model_sha256
            || head.config != self.fingerprint()
        {
            tracing::info!(file = %path.display(), "mixture state is of another version, model or config: starting fresh");
            return Ok(false);
        }
        let saved: Saved = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a mixture state", path.display()))?;
        let l = saved.learned;
        ensure!(
            l.weights.len() == self.learned.weights.len()
                && l.pooled.len() == self.learned.pooled.len()
                && valid(&l, &self.cfg),
            "{}: weights or scales out of range",
            path.display()
        );
        self.learned = l;
        Ok(true)
    }

    /// Saves the state when `save_interval_s` has passed since the last save (scene time `now`).
    pub fn maybe_save(&mut self, now: f64) -> Result<()> {
        if self.cfg.state_file.is_empty() || !now.is_finite() {
            return Ok(());
        }
        if self.last_save_s.is_finite() && (now - self.last_save_s).abs() < self.cfg.save_interval_s
        {
            return Ok(());
        }
        self.last_save_s = now;
        self.save()
    }

    pub fn save(&self) -> Result<()> {
        let path = Path::new(&self.cfg.state_file);
        let saved = Saved {
            version: STATE_VERSION,
            model_sha256: self.model_sha256.clone(),
            config: self.fingerprint(),
            learned: self.learned.clone(),
        };
        let tmp = path.with_extension("tmp");
        std::fs::write(&tmp, serde_json::to_vec(&saved)?)
            .with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))
    }

    /// Forgets what was learned (`deeptrack replay --fresh`, experiments).
    pub fn reset(&mut self) {
        self.learned = Learned::fresh(self.learned.pooled.len(), self.learned.weights.len());
        self.pending
            .iter_mut()
            .for_each(|p| *p = [Pending::default(); HORIZONS]);
        self.pooled_pending
            .iter_mut()
            .for_each(|p| *p = [Pending::default(); HORIZONS]);
        self.err2 = [([0.0; AXES], 0); HORIZONS];
        self.outside = [(0, 0); HORIZONS];
        self.points_a_tick = [CALIBRATION_POINTS; HORIZONS];
    }
}

/// A point's coordinate on axis `a`.
fn coord(p: &Pt, a: usize) -> f64 {
    if a == ACROSS {
        p.x
    } else {
        p.y
    }
}

/// One scored point's clipped gradients for the weights `w`, per axis (normalized by that axis's
/// `unit`), added to `p`; its squared error per axis, None when not finite (nothing added).
fn gradient(
    w: &Blend,
    pts: &[Pt; EXPERTS],
    truth: [f64; AXES],
    unit: &[f64; AXES],
    clip: f64,
    p: &mut Pending,
) -> Option<[f64; AXES]> {
    let mut r2 = [0.0; AXES];
    let mut d = [[0.0; EXPERTS]; AXES];
    for a in 0..AXES {
        let mean: f64 = (0..EXPERTS).map(|e| w[a][e] * coord(&pts[e], a)).sum();
        let r = mean - truth[a];
        r2[a] = r * r;
        for (e, q) in pts.iter().enumerate() {
            d[a][e] = (2.0 * r * (coord(q, a) - mean) / unit[a]).clamp(-clip, clip);
        }
    }
    if !r2.iter().all(|x| x.is_finite()) {
        return None;
    }
    for (acc, d) in p.grad.iter_mut().zip(&d) {
        acc.iter_mut().zip(d).for_each(|(g, d)| *g += d);
    }
    p.n += 1;
    Some(r2)
}

/// One exponentiated-gradient step of each axis of `w` with the mean of `p`'s gradients, then the
/// fixed share; clears `p`. False when `p` holds nothing (no step).
fn eg_step(w: &mut Blend, p: &mut Pending, eta: f64, share: f64) -> bool {
    if p.n == 0 {
        return false;
    }
    let n = p.n as f64;
    for (w, g) in w.iter_mut().zip(&p.grad) {
        let mut v: [f64; EXPERTS] = std::array::from_fn(|e| w[e] * (-eta * g[e] / n).exp());
        let sum: f64 = v.iter().sum();
        for x in v.iter_mut() {
            *x = (1.0 - share) * *x / sum + share / EXPERTS as f64;
        }
        *w = v;
    }
    *p = Pending::default();
    true
}

/// Every weight a distribution, every scale within its bounds.
fn valid(l: &Learned, cfg: &MixtureConfig) -> bool {
    let dist = |w: &[f64; EXPERTS]| {
        w.iter().all(|x| x.is_finite() && *x >= 0.0) && (w.iter().sum::<f64>() - 1.0).abs() < 1e-6
    };
    l.weights
        .iter()
        .chain(&l.pooled)
        .flatten()
        .flatten()
        .all(dist)
        && l.evidence.len() == l.weights.len()
        && l.evidence
            .iter()
            .flatten()
            .all(|n| n.is_finite() && *n >= 0.0)
        && l.sigma_scale
            .iter()
            .all(|s| (cfg.min_scale..=cfg.max_scale).contains(s))
        && l.error_scale_m2
            .iter()
            .flatten()
            .all(|s| s.is_finite() && *s >= 0.0)
}

/// The weighted mixture of Gaussians `pts`, moment-matched per axis (each axis's mean and
/// variance from its own weights, the covariance from their average), its sigmas scaled by
/// `scale`. With the same weights on both axes it is the mixture distribution's moments.
pub fn mix(pts: &[Pt; EXPERTS], w: &Blend, scale: f64) -> Pt {
    let (wx, wy) = (&w[ACROSS], &w[ALONG]);
    let x: f64 = (0..EXPERTS).map(|e| wx[e] * pts[e].x).sum();
    let y: f64 = (0..EXPERTS).map(|e| wy[e] * pts[e].y).sum();
    let (mut cxx, mut cyy, mut cxy) = (0.0, 0.0, 0.0);
    for e in 0..EXPERTS {
        let p = &pts[e];
        let (dx, dy) = (p.x - x, p.y - y);
        cxx += wx[e] * (p.sx * p.sx + dx * dx);
        cyy += wy[e] * (p.sy * p.sy + dy * dy);
        cxy += 0.5 * (wx[e] + wy[e]) * (p.rho * p.sx * p.sy + dx * dy);
    }
    let (sx, sy) = (cxx.max(1e-12).sqrt(), cyy.max(1e-12).sqrt());
    Pt {
        x,
        y,
        sx: sx * scale,
        sy: sy * scale,
        rho: (cxy / (sx * sy)).clamp(-0.999, 0.999),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pt(x: f64, y: f64, s: f64) -> Pt {
        Pt {
            x,
            y,
            sx: s,
            sy: s,
            rho: 0.0,
        }
    }

    #[test]
    fn the_mixture_is_moment_matched() {
        let p = [
            pt(0.0, 0.0, 1.0),
            pt(0.0, 4.0, 1.0),
            pt(2.0, 0.0, 1.0),
            pt(9.0, 9.0, 1.0),
        ];
        let m = mix(&p, &[[0.5, 0.5, 0.0, 0.0]; AXES], 1.0);
        assert!((m.x, m.y) == (0.0, 2.0));
        // each 1 m^2 plus the means' spread, 4 m^2 along
        assert!((m.sx - 1.0).abs() < 1e-12 && (m.sy - 5f64.sqrt()).abs() < 1e-12);
        let m = mix(&p, &[[0.5, 0.0, 0.5, 0.0]; AXES], 2.0);
        assert!((m.x - 1.0).abs() < 1e-12 && (m.sx - 2.0 * 2f64.sqrt()).abs() < 1e-12);
        assert!((m.rho).abs() < 1e-12);
        let one = mix(&p, &[[0.0, 1.0, 0.0, 0.0]; AXES], 1.0);
        assert_eq!((one.x, one.y, one.sx), (0.0, 4.0, 1.0));
        // across the road from the third expert, along it from the second: each axis its own
        // mean and spread, and a covariance that stays positive-definite
        let split = mix(&p, &[[0.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 0.0]], 1.0);
        assert_eq!((split.x, split.y, split.sx, split.sy), (2.0, 4.0, 1.0, 1.0));
        assert!(split.rho.abs() < 0.999);
    }

    fn mixture() -> Mixture {
        Mixture::new(&MixtureConfig::default(), 1, 2, "sha")
    }

    /// `ticks` ticks of 50 vehicles in regime 0 whose truth is expert `best`'s point plus noise
    /// of 1 m a side; the others are 3 m off along the road and 3-6 m across it, all on one side
    /// (so that no blend of them is as good). Returns the served points' share inside the 95 %
    /// ellipse per horizon.
    fn train(m: &mut Mixture, ticks: usize, best: usize, trains: bool) -> [f64; HORIZONS] {
        train_in(m, 0, ticks, 50, best, trains)
    }

    /// As [`train`], in `regime` with `per_tick` vehicles a tick.
    fn train_in(
        m: &mut Mixture,
        regime: usize,
        ticks: usize,
        per_tick: usize,
        best: usize,
        trains: bool,
    ) -> [f64; HORIZONS] {
        let mut seed = 7u64;
        let mut noise = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0 * 3f64.sqrt()
        };
        let mut inside = [0usize; HORIZONS];
        for _ in 0..ticks {
            for _ in 0..per_tick {
                let truth = (noise(), 100.0 + noise());
                let pts: [Pt; EXPERTS] = std::array::from_fn(|e| {
                    if e == best {
                        pt(0.0, 100.0, 1.0)
                    } else {
                        pt(3.0 + e as f64, 103.0, 1.0)
                    }
                });
                for (h, count) in inside.iter_mut().enumerate() {
                    let w = m.served(regime, h);
                    let served = mix(&pts, &w, m.scale_at(h as f64 + 1.0));
                    let (mu, sigma) = ((served.x, served.y), (served.sx, served.sy));
                    let m2 = PointError::of(mu, sigma, served.rho, truth).m2;
                    *count += usize::from(m2 <= CHI2_95);
                    m.observe(regime, h, &pts, &served, truth, trains);
                }
            }
            m.step();
        }
        inside.map(|k| k as f64 / (per_tick * ticks.max(1)).max(1) as f64)
    }

    #[test]
    fn the_weights_go_to_the_best_expert_and_follow_a_change() {
        let mut m = mixture();
        // from an even start (a quarter each), 24 s at 5 Hz
        train(&mut m, 120, 2, true);
        for h in 0..HORIZONS {
            assert!(
                m.learned.weights[0][h].iter().all(|w| w[2] > 0.9),
                "{h}: {:?}",
                m.learned.weights[0][h]
            );
        }
        assert_eq!(m.dominant(0), Kind::Decay);
        // the other regime learned nothing
        assert_eq!(
            m.learned.weights[1],
            [[[1.0 / EXPERTS as f64; EXPERTS]; AXES]; HORIZONS]
        );
        // then the network is right: within 20 s (100 ticks at 5 Hz) it holds most of the weight
        train(&mut m, 100, 0, true);
        assert!(
            m.learned.weights[0][4].iter().all(|w| w[0] > 0.9),
            "{:?}",
            m.learned.weights[0][4]
        );
        // no weight below the fixed share's floor
        let floor = m.cfg.share / EXPERTS as f64;
        assert!(m.learned.weights[0]
            .iter()
            .flatten()
            .flatten()
            .all(|&w| w >= floor * 0.999));
    }

    #[test]
    fn each_axis_learns_its_own_best_expert() {
        // along the road the network is right and 2 m off across it; decay the other way round;
        // the others are off on the same side on both axes (so no blend of them is right)
        let pts = [
            pt(2.0, 100.0, 1.0),
            pt(3.0, 103.0, 1.0),
            pt(0.0, 104.0, 1.0),
            pt(4.0, 105.0, 1.0),
        ];
        let mut m = mixture();
        let mut k = 0u32;
        for _ in 0..120 {
            for _ in 0..50 {
                // the truth scatters by up to 0.5 m a side around (0, 100)
                k += 1;
                let d = |j: u32| ((k * j) % 101) as f64 / 100.0 - 0.5;
                let truth = (d(37), 100.0 + d(61));
                for h in 0..HORIZONS {
                    let served = mix(&pts, &m.served(0, h), 1.0);
                    m.observe(0, h, &pts, &served, truth, true);
                }
            }
            m.step();
        }
        let w = m.learned.weights[0][4];
        assert!(w[ALONG][0] > 0.9 && w[ACROSS][2] > 0.9, "{w:?}");
        assert_eq!(m.dominant(0), Kind::Network);
        // what is served lies nearer the truth than any expert
        let served = mix(&pts, &m.served(0, 4), 1.0);
        assert!(
            served.x.abs() < 0.3 && (served.y - 100.0).abs() < 0.3,
            "{served:?}"
        );
    }

    #[test]
    fn a_thin_regime_serves_the_pooled_weights_until_its_own_evidence_counts() {
        let mut m = mixture();
        // a dense regime 0 where decay is best: 24 s of 50 vehicles a tick
        train_in(&mut m, 0, 120, 50, 2, true);
        assert!(
            m.learned.pooled[0][4][ALONG][2] > 0.9,
            "{:?}",
            m.learned.pooled[0][4]
        );
        assert!(m.served(0, 4)[ALONG][2] > 0.9);
        // regime 1 has seen nothing: it serves the pooled weights, not the even start
        let even = [[1.0 / EXPERTS as f64; EXPERTS]; AXES];
        assert_eq!(m.learned.weights[1][4], even);
        assert!(m.served(1, 4)[ALONG][2] > 0.9, "{:?}", m.served(1, 4));
        assert_eq!(m.dominant(1), Kind::Decay);
        // regime 1 is thin (one vehicle a tick) and there the network is best: after 60 s its
        // own evidence (300 points) serves more than half, and the network leads there
        train_in(&mut m, 1, 300, 1, 0, true);
        let n = m.learned.evidence[1][4];
        assert!((250.0..300.0).contains(&n), "{n}");
        let own = n / (n + m.cfg.prior_points);
        let (w, p, s) = (
            m.learned.weights[1][4][ALONG],
            m.learned.pooled[0][4][ALONG],
            m.served(1, 4)[ALONG],
        );
        for e in 0..EXPERTS {
            assert!((s[e] - (own * w[e] + (1.0 - own) * p[e])).abs() < 1e-12);
        }
        assert!(w[0] > 0.9 && s[0] > 0.5, "own {w:?}, served {s:?}");
        assert_eq!(m.dominant(1), Kind::Network);
        // regime 0, dense, stands on its own (its 6,000 points, 5,400 after the discount, serve
        // 96 % of its own weights), though the pooled weights now lean to the network
        assert!(m.served(0, 4)[ALONG][2] > 0.85, "{:?}", m.served(0, 4));
        assert!(m.learned.evidence[0][4] / (m.learned.evidence[0][4] + 200.0) > 0.96);
        // without the prior each regime serves its own weights alone
        let mut alone = Mixture::new(
            &MixtureConfig {
                prior_points: 0.0,
                ..MixtureConfig::default()
            },
            1,
            2,
            "",
        );
        train_in(&mut alone, 0, 120, 50, 2, true);
        assert_eq!(alone.served(1, 4), even);
        // nor does one carriageway's traffic move what another serves
        let mut roads = Mixture::new(&MixtureConfig::default(), 2, 1, "");
        train_in(&mut roads, 0, 120, 50, 2, true);
        assert!(roads.served(0, 4)[ALONG][2] > 0.9);
        assert_eq!(roads.served(1, 4), even);
    }

    #[test]
    fn vehicles_that_do_not_train_move_nothing_and_one_tick_moves_a_bounded_step() {
        let mut m = mixture();
        train(&mut m, 50, 1, false);
        assert_eq!(m.learned, Learned::fresh(1, 2));
        let before = m.learned.weights[0];
        train(&mut m, 1, 1, true);
        let bound = m.cfg.eta * m.cfg.max_gradient;
        for (after, before) in m.learned.weights[0].iter().zip(&before) {
            for (a, b) in after.iter().flatten().zip(before.iter().flatten()) {
                let moved = (a / b).ln().abs();
                assert!(moved <= 2.0 * bound + 1e-9, "{moved}");
            }
        }
    }

    #[test]
    fn calibration_brings_the_95_ellipse_to_95_percent() {
        // every expert says sigma 1 m and the truth scatters uniformly by 1 m a side around the
        // best one: the uniform's tails are short, so the unscaled ellipse holds too much
        let mut off = Mixture::new(
            &MixtureConfig {
                calibrate: false,
                ..MixtureConfig::default()
            },
            1,
            2,
            "",
        );
        let unscaled = train(&mut off, 200, 2, true);
        assert_eq!(off.learned.sigma_scale, [1.0; HORIZONS]);
        let mut m = mixture();
        train(&mut m, 600, 2, true);
        let then = train(&mut m, 200, 2, true);
        for h in 0..HORIZONS {
            assert!(unscaled[h] > 0.98, "{h}: {unscaled:?}");
            assert!(
                (0.93..=0.97).contains(&then[h]),
                "{h}: {then:?}, scale {:?}",
                m.learned.sigma_scale
            );
        }
        assert!(m.learned.sigma_scale.iter().all(|&s| s < 1.0));
    }

    /// `ticks` ticks of `per_tick` vehicles whose experts all say (0, 100) with sigma 1 m and whose
    /// truth scatters uniformly with standard deviation `spread` a side. Returns the served points'
    /// share inside the 95 % ellipse at 5 s.
    fn scatter(m: &mut Mixture, ticks: usize, per_tick: usize, spread: f64) -> f64 {
        let mut seed = 11u64;
        let mut noise = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0 * 3f64.sqrt() * spread
        };
        let pts = [pt(0.0, 100.0, 1.0); EXPERTS];
        let (h, mut inside) = (HORIZONS - 1, 0);
        for _ in 0..ticks {
            for _ in 0..per_tick {
                let truth = (noise(), 100.0 + noise());
                let served = mix(&pts, &m.learned.weights[0][h], m.scale_at(5.0));
                let m2 =
                    PointError::of((served.x, served.y), (served.sx, served.sy), 0.0, truth).m2;
                inside += usize::from(m2 <= CHI2_95);
                m.observe(0, h, &pts, &served, truth, true);
            }
            m.step();
        }
        inside as f64 / (ticks * per_tick).max(1) as f64
    }

    #[test]
    fn a_sparse_stream_follows_a_change_in_tens_of_seconds_and_holds_95_percent() {
        // one scored point a tick (a sparse real stream): a clean road first, then one whose
        // errors are three times as wide
        let mut m = mixture();
        scatter(&mut m, 1500, 1, 0.3);
        let clean = m.learned.sigma_scale[HORIZONS - 1];
        assert!(
            (0.93..=0.97).contains(&scatter(&mut m, 3000, 1, 0.3)),
            "{clean}"
        );
        // 60 s at 5 Hz after the change, the scale has come most of the way (threefold)
        scatter(&mut m, 300, 1, 0.9);
        let wide = m.learned.sigma_scale[HORIZONS - 1];
        assert!(wide > 2.5 * clean, "{clean} -> {wide}");
        let share = scatter(&mut m, 3000, 1, 0.9);
        assert!((0.93..=0.97).contains(&share), "{share}, scale {wide}");
        // one tick moves the scale by at most the rate, however many points and wherever they are
        let before = m.learned.sigma_scale[HORIZONS - 1];
        scatter(&mut m, 1, 1000, 30.0);
        let moved = (m.learned.sigma_scale[HORIZONS - 1] / before).ln();
        assert!(
            moved > 0.0 && moved <= m.cfg.calibration_rate + 1e-12,
            "{moved}"
        );
    }

    #[test]
    fn the_state_round_trips_only_for_its_model_and_config() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("mixture.json").display().to_string();
        let cfg = MixtureConfig {
            state_file: file.clone(),
            ..MixtureConfig::default()
        };
        let mut m = Mixture::new(&cfg, 1, 2, "sha-a");
        train(&mut m, 30, 2, true);
        m.save().unwrap();
        let mut same = Mixture::new(&cfg, 1, 2, "sha-a");
        assert!(same.restore().unwrap());
        assert_eq!(same.learned, m.learned);
        let mut other_model = Mixture::new(&cfg, 1, 2, "sha-b");
        assert!(!other_model.restore().unwrap());
        assert_eq!(other_model.learned, Learned::fresh(1, 2));
        let faster = MixtureConfig {
            eta: 0.5,
            ..cfg.clone()
        };
        assert!(!Mixture::new(&faster, 1, 2, "sha-a").restore().unwrap());
        // a file of the three-expert format (version 1) starts fresh, without an error
        let mut old: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
        old["version"] = 1.into();
        old["learned"]["weights"] =
            serde_json::to_value([[[0.5, 0.25, 0.25]; HORIZONS]; 2]).unwrap();
        std::fs::write(&file, old.to_string()).unwrap();
        let mut v1 = Mixture::new(&cfg, 1, 2, "sha-a");
        assert!(!v1.restore().unwrap());
        assert_eq!(v1.learned, Learned::fresh(1, 2));
        std::fs::write(&file, b"{\"version\": 1").unwrap();
        assert!(Mixture::new(&cfg, 1, 2, "sha-a").restore().is_err());
    }
}
