//! Tracker faults injected into a recording (`deeptrack replay --faults ...`).
//!
//! `--faults drop=0.1,swap=0.01,jitter_ms=50,delay_ms=300` (every key optional):
//! - `drop`: share of samples lost, in bursts of mean `burst` frames (default 1: independent);
//! - `swap`: per vehicle and frame, the chance that the tracker swaps its id with the nearest other
//!   vehicle (within `swap_radius_m`, default 15 m); ids stay swapped, as a tracker's do;
//! - `jitter_ms`: each sample reaches the daemon 0..jitter_ms late (uniform; timestamps are right,
//!   the delivery order is not);
//! - `delay_ms`: a share `delay_share` (default 0.05) of samples is held back this long on top;
//! - `noise_m`: white position noise, this standard deviation in metres on each axis, every sample;
//! - `drift_m`: position error that wanders as a tracker's does (a first-order Gauss-Markov process
//!   per vehicle, stationary standard deviation `drift_m` on each axis, time constant
//!   `drift_tau_s`, default 1.5 s): what a Kalman-filtered track does, which white noise does not;
//! - `seed` (default 1): the same seed gives the same faults (a ChaCha8 stream; the position noise
//!   draws from a stream of its own, so adding it leaves the other faults as they were).
//!
//! The replay scores the predictions against the clean recording: a prediction published under a
//! tracker id at `t0` is the vehicle that held that id at `t0` ([`Injected::owner`]).

use std::collections::HashMap;

use anyhow::{bail, Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::recording::Row;

/// What to inject.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Faults {
    pub drop: f64,
    pub burst: f64,
    pub swap: f64,
    pub swap_radius_m: f64,
    pub jitter_ms: f64,
    pub delay_ms: f64,
    pub delay_share: f64,
    pub noise_m: f64,
    pub drift_m: f64,
    pub drift_tau_s: f64,
    pub seed: u64,
}

impl Default for Faults {
    fn default() -> Self {
        Faults {
            drop: 0.0,
            burst: 1.0,
            swap: 0.0,
            swap_radius_m: 15.0,
            jitter_ms: 0.0,
            delay_ms: 0.0,
            delay_share: 0.05,
            noise_m: 0.0,
            drift_m: 0.0,
            drift_tau_s: 1.5,
            seed: 1,
        }
    }
}

impl std::str::FromStr for Faults {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Faults> {
        let mut f = Faults::default();
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (k, v) = part
                .split_once('=')
                .with_context(|| format!("--faults {part:?}: key=value"))?;
            let x: f64 = v
                .trim()
                .parse()
                .with_context(|| format!("--faults {k}: {v:?} is not a number"))?;
            if !x.is_finite() || x < 0.0 {
                bail!("--faults {k} must be a finite number >= 0");
            }
            match k.trim() {
                "drop" if x < 1.0 => f.drop = x,
                "burst" if x >= 1.0 => f.burst = x,
                "swap" if x <= 1.0 => f.swap = x,
                "swap_radius_m" => f.swap_radius_m = x,
                "jitter_ms" if x <= 60_000.0 => f.jitter_ms = x,
                "delay_ms" if x <= 60_000.0 => f.delay_ms = x,
                "delay_share" if x <= 1.0 => f.delay_share = x,
                "noise_m" if x <= 100.0 => f.noise_m = x,
                "drift_m" if x <= 100.0 => f.drift_m = x,
                "drift_tau_s" if (0.01..=3600.0).contains(&x) => f.drift_tau_s = x,
                "seed" => f.seed = x as u64,
                "drop" | "burst" | "swap" | "jitter_ms" | "delay_ms" | "delay_share" | "noise_m"
                | "drift_m" | "drift_tau_s" => {
                    bail!("--faults {k} = {x} is out of range (drop < 1, burst >= 1, swap and delay_share <= 1, *_ms <= 60000, noise_m and drift_m <= 100, drift_tau_s 0.01..3600)")
                }
                other => bail!(
                    "--faults: unknown key {other:?} (drop, burst, swap, swap_radius_m, jitter_ms, delay_ms, delay_share, noise_m, drift_m, drift_tau_s, seed)"
                ),
            }
        }
        Ok(f)
    }
}

/// Counts of what was injected.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct FaultStats {
    pub samples: usize,
    pub dropped: usize,
    pub swaps: usize,
    pub delayed: usize,
    /// Samples sent with a position error.
    pub displaced: usize,
}

/// A recording with faults: what is sent (in delivery order) and who held each tracker id when.
#[derive(Debug, Clone)]
pub struct Injected {
    /// (arrival time in recording seconds, row with the tracker's id), sorted by arrival.
    pub sends: Vec<(f64, Row)>,
    /// Per tracker id: (from time, true vehicle id), in time order.
    holders: HashMap<i64, Vec<(f64, i64)>>,
    pub stats: FaultStats,
}

impl Injected {
    /// Every true vehicle that held tracker id `ext` at some time in `[a, b]`.
    pub fn owners_between(&self, ext: i64, a: f64, b: f64) -> Vec<i64> {
        let mut out = vec![self.owner(ext, a)];
        if let Some(h) = self.holders.get(&ext) {
            for (from, id) in h {
                if *from > a && *from <= b + 1e-9 && !out.contains(id) {
                    out.push(*id);
                }
            }
        }
        out
    }

    /// The true vehicle behind tracker id `ext` at time `t`.
    pub fn owner(&self, ext: i64, t: f64) -> i64 {
        match self.holders.get(&ext) {
            Some(h) => {
                let k = h.partition_point(|(from, _)| *from <= t + 1e-9);
                if k == 0 {
                    ext
                } else {
                    h[k - 1].1
                }
            }
            None => ext,
        }
    }
}

/// Injects `f` into `rows` (sorted by time, then id): frame by frame (rows of equal time), id swaps
/// between near vehicles first, then each row dropped, jittered or delayed.
pub fn inject(rows: &[Row], f: &Faults) -> Injected {
    let mut inj = Injector::new(f, rows.len());
    let mut i = 0;
    while i < rows.len() {
        let t = rows[i].t;
        let j = i + rows[i..].iter().take_while(|r| r.t == t).count();
        inj.swap_ids(&rows[i..j], t);
        inj.deliver(&rows[i..j], t);
        i = j;
    }
    // stable: equal arrivals keep the recording's order
    inj.sends.sort_by(|a, b| a.0.total_cmp(&b.0));
    Injected {
        sends: inj.sends,
        holders: inj.holders,
        stats: inj.stats,
    }
}

/// The faulty tracker's state while it runs through a recording (one random stream, drawn in a
/// fixed order, so a seed gives one run).
struct Injector<'a> {
    f: &'a Faults,
    rng: ChaCha8Rng,
    /// Tracker id of each true vehicle (identity at first).
    ext_of: HashMap<i64, i64>,
    holders: HashMap<i64, Vec<(f64, i64)>>,
    dropping: HashMap<i64, bool>,
    stats: FaultStats,
    sends: Vec<(f64, Row)>,
    /// The position noise's own stream, and each true vehicle's drift (x, y) and its time.
    noise_rng: ChaCha8Rng,
    drift: HashMap<i64, (f64, f64, f64)>,
    /// A burst of mean length B frames starts with p / (B (1 - p)), so that a share p is dropped.
    p_start: f64,
    p_stay: f64,
}

impl<'a> Injector<'a> {
    fn new(f: &'a Faults, n: usize) -> Injector<'a> {
        let p_start = if f.drop > 0.0 {
            (f.drop / (f.burst * (1.0 - f.drop))).min(1.0)
        } else {
            0.0
        };
        Injector {
            f,
            rng: ChaCha8Rng::seed_from_u64(f.seed),
            ext_of: HashMap::new(),
            holders: HashMap::new(),
            dropping: HashMap::new(),
            stats: FaultStats::default(),
            sends: Vec::with_capacity(n),
            noise_rng: ChaCha8Rng::seed_from_u64(f.seed ^ 0x6e6f_6973_655f_6d00),
            drift: HashMap::new(),
            p_start,
            p_stay: 1.0 - 1.0 / f.burst,
        }
    }

    fn ext(&self, id: i64) -> i64 {
        *self.ext_of.get(&id).unwrap_or(&id)
    }

    /// Id swaps between near vehicles of one frame.
    fn swap_ids(&mut self, frame: &[Row], t: f64) {
        if !(self.f.swap > 0.0 && frame.len() > 1) {
            return;
        }
        let mut taken = vec![false; frame.len()];
        for a in 0..frame.len() {
            if taken[a] || !(self.rng.random::<f64>() < self.f.swap) {
                continue;
            }
            let near = (0..frame.len())
                .filter(|&b| b != a && !taken[b])
                .map(|b| {
                    let d = (frame[a].x - frame[b].x).hypot(frame[a].y - frame[b].y);
                    (d, b)
                })
                .filter(|(d, _)| *d <= self.f.swap_radius_m)
                .min_by(|x, y| x.0.total_cmp(&y.0));
            let Some((_, b)) = near else { continue };
            let (ia, ib) = (frame[a].id, frame[b].id);
            let (ea, eb) = (self.ext(ia), self.ext(ib));
            self.ext_of.insert(ia, eb);
            self.ext_of.insert(ib, ea);
            self.holders.entry(eb).or_default().push((t, ia));
            self.holders.entry(ea).or_default().push((t, ib));
            (taken[a], taken[b]) = (true, true);
            self.stats.swaps += 1;
        }
    }

    /// Each row of a frame dropped (in bursts), or sent under its tracker id with jitter and,
    /// for a share, a delay.
    fn deliver(&mut self, frame: &[Row], t: f64) {
        for r in frame {
            self.stats.samples += 1;
            let was = self.dropping.get(&r.id).copied().unwrap_or(false);
            let p = if was { self.p_stay } else { self.p_start };
            let d = self.rng.random::<f64>() < p;
            self.dropping.insert(r.id, d);
            if d {
                self.stats.dropped += 1;
                continue;
            }
            let mut arrival = t + self.rng.random::<f64>() * self.f.jitter_ms / 1e3;
            if self.f.delay_ms > 0.0 && self.rng.random::<f64>() < self.f.delay_share {
                arrival += self.f.delay_ms / 1e3;
                self.stats.delayed += 1;
            }
            let mut row = r.clone();
            row.id = self.ext(r.id);
            self.displace(&mut row, r.id);
            self.sends.push((arrival, row));
        }
    }

    /// The position error of true vehicle `id`'s sample `row`: its drift, stepped from its last
    /// sample (`phi = exp(-dt / tau)`, the innovation keeping the stationary deviation), plus white
    /// noise; the same offset on the world position, where there is one (the error is isotropic).
    fn displace(&mut self, row: &mut Row, id: i64) {
        let (white, drift) = (self.f.noise_m, self.f.drift_m);
        if white <= 0.0 && drift <= 0.0 {
            return;
        }
        let gauss = |rng: &mut ChaCha8Rng| {
            // Box-Muller from two uniforms in (0, 1]
            let (u, v) = (1.0 - rng.random::<f64>(), rng.random::<f64>());
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        };
        let (mut dx, mut dy) = (0.0, 0.0);
        if drift > 0.0 {
            let rng = &mut self.noise_rng;
            let d = match self.drift.get(&id) {
                Some(&(x, y, t)) => {
                    let phi = (-(row.t - t).abs() / self.f.drift_tau_s).exp();
                    let k = drift * (1.0 - phi * phi).sqrt();
                    (phi * x + k * gauss(rng), phi * y + k * gauss(rng), row.t)
                }
                None => (drift * gauss(rng), drift * gauss(rng), row.t),
            };
            self.drift.insert(id, d);
            (dx, dy) = (d.0, d.1);
        }
        if white > 0.0 {
            dx += white * gauss(&mut self.noise_rng);
            dy += white * gauss(&mut self.noise_rng);
        }
        (row.x, row.y) = (row.x + dx, row.y + dy);
        if let Some((wx, wy)) = &mut row.world {
            (*wx, *wy) = (*wx + dx, *wy + dy);
        }
        self.stats.displaced += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(n: i64, frames: usize) -> Vec<Row> {
        let mut out = Vec::new();
        for k in 0..frames {
            for v in 0..n {
                out.push(Row {
                    id: v,
                    t: k as f64 * 0.1,
                    x: 1.8 + 3.7 * (v % 3) as f64,
                    y: 10.0 * v as f64 + 25.0 * k as f64 * 0.1,
                    lane: (v % 3) as i32 + 1,
                    ..Row::default()
                });
            }
        }
        out
    }

    #[test]
    fn parses_the_issue_form_and_refuses_nonsense() {
        let f: Faults = "drop=0.1,swap=0.01,jitter_ms=50,delay_ms=300"
            .parse()
            .unwrap();
        assert_eq!(
            (f.drop, f.swap, f.jitter_ms, f.delay_ms),
            (0.1, 0.01, 50.0, 300.0)
        );
        for bad in ["drop=1.5", "swap=-1", "jitter_ms=nan", "colour=3", "drop"] {
            assert!(bad.parse::<Faults>().is_err(), "{bad}");
        }
    }

    #[test]
    fn drops_the_asked_share_and_is_reproducible() {
        let r = rows(20, 2000);
        let f: Faults = "drop=0.1,burst=3,seed=7".parse().unwrap();
        let a = inject(&r, &f);
        let share = a.stats.dropped as f64 / a.stats.samples as f64;
        assert!((share - 0.1).abs() < 0.01, "dropped {share}");
        let b = inject(&r, &f);
        assert_eq!(a.sends.len(), b.sends.len());
        assert!(a
            .sends
            .iter()
            .zip(&b.sends)
            .all(|(x, y)| x.0 == y.0 && x.1 == y.1));
    }

    #[test]
    fn swaps_exchange_ids_and_owners_say_who_is_who() {
        let r = rows(6, 300);
        let f: Faults = "swap=0.01,seed=3".parse().unwrap();
        let inj = inject(&r, &f);
        assert!(inj.stats.swaps > 0);
        // every sent row maps back to a true vehicle whose clean position it carries
        for (_, row) in &inj.sends {
            let true_id = inj.owner(row.id, row.t);
            let clean = r.iter().find(|c| c.id == true_id && c.t == row.t).unwrap();
            assert_eq!((clean.x, clean.y), (row.x, row.y));
        }
        // no frame has one tracker id twice
        let mut seen = std::collections::HashSet::new();
        for (_, row) in &inj.sends {
            assert!(seen.insert((row.id, (row.t * 10.0).round() as i64)));
        }
    }

    #[test]
    fn position_noise_has_the_asked_spread_and_drift_wanders_slowly() {
        let r = rows(20, 3000);
        let clean = inject(&r, &Faults::default());
        let f: Faults = "noise_m=0.2,drift_m=0.5,drift_tau_s=1.5,seed=5"
            .parse()
            .unwrap();
        let inj = inject(&r, &f);
        assert_eq!(inj.stats.displaced, r.len());
        // sends are in the recording's order here (no jitter): the errors, per vehicle
        let mut errs: HashMap<i64, Vec<(f64, f64)>> = HashMap::new();
        for ((_, a), (_, b)) in inj.sends.iter().zip(&clean.sends) {
            assert_eq!((a.id, a.t), (b.id, b.t));
            errs.entry(a.id).or_default().push((a.x - b.x, a.y - b.y));
        }
        let all: Vec<f64> = errs.values().flatten().flat_map(|e| [e.0, e.1]).collect();
        let sd = (all.iter().map(|e| e * e).sum::<f64>() / all.len() as f64).sqrt();
        // white 0.2 and drift 0.5 add in variance: 0.539
        assert!((sd - 0.539).abs() < 0.03, "{sd}");
        // 0.1 s apart the drift has barely moved (phi = 0.936), the white noise has not: the
        // error of consecutive samples correlates with 0.936 * 0.25 / 0.29 = 0.81
        let (mut num, mut den) = (0.0, 0.0);
        for e in errs.values() {
            for w in e.windows(2) {
                num += w[0].0 * w[1].0;
                den += w[0].0 * w[0].0;
            }
        }
        assert!((num / den - 0.81).abs() < 0.04, "{}", num / den);
        // the other faults draw from their own stream: adding noise leaves the drops as they were
        let a = inject(&r, &"drop=0.1,seed=5".parse().unwrap());
        let b = inject(&r, &"drop=0.1,noise_m=0.2,seed=5".parse().unwrap());
        assert_eq!(a.stats.dropped, b.stats.dropped);
        assert!(a
            .sends
            .iter()
            .zip(&b.sends)
            .all(|(x, y)| (x.1.id, x.1.t) == (y.1.id, y.1.t)));
        for bad in ["noise_m=-1", "drift_m=1000", "drift_tau_s=0"] {
            assert!(bad.parse::<Faults>().is_err(), "{bad}");
        }
    }

    #[test]
    fn jitter_and_delay_reorder_delivery_only() {
        let r = rows(5, 100);
        let f: Faults = "jitter_ms=50,delay_ms=300,delay_share=0.1".parse().unwrap();
        let inj = inject(&r, &f);
        assert_eq!(inj.sends.len(), r.len());
        assert!(inj.stats.delayed > 0);
        for (arr, row) in &inj.sends {
            let late = arr - row.t;
            assert!((0.0..=0.35 + 1e-9).contains(&late), "{late}");
        }
        assert!(inj.sends.windows(2).all(|w| w[0].0 <= w[1].0));
    }
}
