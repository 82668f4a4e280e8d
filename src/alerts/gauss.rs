//! Probabilities of regions under a 2-d Gaussian. Boxes (two footprints) are integrated
//! ([`Gauss::in_box`]); any other region (a zone polygon) is read from a fixed set of
//! standard-normal points: the share of the points, mapped through the Gaussian's Cholesky
//! factor, that fall in the region ([`Gauss::share`]). The points are a Halton (2, 3) sequence
//! through the Box–Muller transform, the same every tick, so a probability is a deterministic
//! function of the predictions (no flicker from random draws). With [`N`] points the share is
//! within about ±0.03 of the exact probability.

use std::sync::OnceLock;

use crate::kinematic::Pt;

/// Points a probability is read from.
pub const N: usize = 512;

/// Regions further than this many sigmas from the mean are not looked at (probability 0).
pub const REACH_SIGMAS: f64 = 4.0;

fn halton(mut i: usize, base: usize) -> f64 {
    let (mut f, mut r) = (1.0, 0.0);
    while i > 0 {
        f /= base as f64;
        r += f * (i % base) as f64;
        i /= base;
    }
    r
}

/// The fixed standard-normal points.
pub fn points() -> &'static [[f64; 2]] {
    static P: OnceLock<Vec<[f64; 2]>> = OnceLock::new();
    P.get_or_init(|| {
        (1..=N)
            .map(|i| {
                let (u1, u2) = (halton(i, 2), halton(i, 3));
                let r = (-2.0 * u1.ln()).sqrt();
                let a = 2.0 * std::f64::consts::PI * u2;
                [r * a.cos(), r * a.sin()]
            })
            .collect()
    })
}

/// A 2-d Gaussian by its mean and Cholesky factor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gauss {
    pub mx: f64,
    pub my: f64,
    pub sx: f64,
    pub sy: f64,
    l21: f64,
    l22: f64,
}

impl Gauss {
    /// From a mean, sigmas and a correlation (|rho| < 1; sigmas are floored at 1 mm).
    pub fn new(mean: (f64, f64), sx: f64, sy: f64, rho: f64) -> Gauss {
        Gauss::from_cov(mean, sx * sx, sy * sy, rho * sx * sy)
    }

    fn from_cov(mean: (f64, f64), xx: f64, yy: f64, xy: f64) -> Gauss {
        let sx = xx.max(1e-6).sqrt();
        let sy = yy.max(1e-6).sqrt();
        let l21 = (xy / sx).clamp(-0.999 * sy, 0.999 * sy);
        Gauss {
            mx: mean.0,
            my: mean.1,
            sx,
            sy,
            l21,
            l22: (sy * sy - l21 * l21).max(1e-6).sqrt(),
        }
    }

    /// The point `p` of a trajectory relative to `origin`.
    pub fn at(origin: (f64, f64), p: &Pt) -> Gauss {
        Gauss::new((origin.0 + p.x, origin.1 + p.y), p.sx, p.sy, p.rho)
    }

    /// The difference `b - a` of two independent Gaussians.
    pub fn difference(a: &Gauss, b: &Gauss) -> Gauss {
        let cov = |g: &Gauss| (g.sx * g.sx, g.sy * g.sy, g.l21 * g.sx);
        let (ca, cb) = (cov(a), cov(b));
        Gauss::from_cov(
            (b.mx - a.mx, b.my - a.my),
            ca.0 + cb.0,
            ca.1 + cb.1,
            ca.2 + cb.2,
        )
    }

    /// Whether the box `[x0, x1] x [y0, y1]` is within reach of the mean.
    pub fn reaches(&self, (x0, x1): (f64, f64), (y0, y1): (f64, f64)) -> bool {
        let (rx, ry) = (REACH_SIGMAS * self.sx, REACH_SIGMAS * self.sy);
        self.mx + rx >= x0 && self.mx - rx <= x1 && self.my + ry >= y0 && self.my - ry <= y1
    }

    /// The probability of the region `inside`.
    pub fn share(&self, inside: impl Fn(f64, f64) -> bool) -> f64 {
        let n = points()
            .iter()
            .filter(|z| {
                let x = self.mx + self.sx * z[0];
                let y = self.my + self.l21 * z[0] + self.l22 * z[1];
                inside(x, y)
            })
            .count();
        n as f64 / N as f64
    }

    /// An upper bound of [`Gauss::in_box`] for the price of four error functions: the smaller of
    /// the box's two marginal probabilities (the box lies within each of its strips).
    pub fn box_bound(&self, (cx, hx): (f64, f64), (cy, hy): (f64, f64)) -> f64 {
        let strip = |c: f64, h: f64, m: f64, s: f64| {
            normal_cdf((c + h - m) / s) - normal_cdf((c - h - m) / s)
        };
        strip(cx, hx, self.mx, self.sx).min(strip(cy, hy, self.my, self.sy))
    }

    /// The probability that the point lies within `hx` of `cx` across and `hy` of `cy` along,
    /// computed, not sampled (the conflict check runs it for every pair and step): along, given
    /// the across value, the Gaussian is 1-d, so the box is one integral across of a difference
    /// of two normal CDFs, by Gauss–Legendre on unit pieces of the standard-normal range.
    pub fn in_box(&self, (cx, hx): (f64, f64), (cy, hy): (f64, f64)) -> f64 {
        if !self.reaches((cx - hx, cx + hx), (cy - hy, cy + hy)) {
            return 0.0;
        }
        const Z: f64 = 6.0; // beyond, less than 1e-9 of the mass
        let lo = ((cx - hx - self.mx) / self.sx).max(-Z);
        let hi = ((cx + hx - self.mx) / self.sx).min(Z);
        if lo >= hi {
            return 0.0;
        }
        if lo <= -Z && hi >= Z {
            // the box holds the whole width: the along marginal alone
            let sy = self.l21.hypot(self.l22);
            return normal_cdf((cy + hy - self.my) / sy) - normal_cdf((cy - hy - self.my) / sy);
        }
        let band = |z: f64| {
            let m = self.my + self.l21 * z;
            normal_cdf((cy + hy - m) / self.l22) - normal_cdf((cy - hy - m) / self.l22)
        };
        if self.l21 == 0.0 {
            return (normal_cdf(hi) - normal_cdf(lo)) * band(0.0);
        }
        // 5-point Gauss–Legendre nodes and weights on [-1, 1]
        const X: [f64; 5] = [
            0.0,
            0.538_469_310_105_683,
            -0.538_469_310_105_683,
            0.906_179_845_938_664,
            -0.906_179_845_938_664,
        ];
        const W: [f64; 5] = [
            0.568_888_888_888_889,
            0.478_628_670_499_366,
            0.478_628_670_499_366,
            0.236_926_885_056_189,
            0.236_926_885_056_189,
        ];
        let pieces = ((hi - lo) / 1.5).ceil().max(1.0);
        let h = (hi - lo) / pieces;
        let mut sum = 0.0;
        for k in 0..pieces as usize {
            let mid = lo + h * (k as f64 + 0.5);
            for (x, w) in X.iter().zip(W) {
                let z = mid + 0.5 * h * x;
                sum += w * 0.5 * h * normal_pdf(z) * band(z);
            }
        }
        sum.clamp(0.0, 1.0)
    }
}

/// The z beyond which the standard normal holds `p` (its upper tail; 0 for `p` of one half or
/// more): a strip whose edge is further than z sigmas from the mean holds less than `p`.
pub fn upper_tail_z(p: f64) -> f64 {
    if p.is_nan() || p >= 0.5 {
        return 0.0;
    }
    let p = p.max(1e-12);
    let (mut lo, mut hi) = (0.0, 8.0);
    for _ in 0..60 {
        let mid = (lo + hi) / 2.0;
        if normal_cdf_exact(-mid) > p {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    hi
}

fn normal_pdf(z: f64) -> f64 {
    (-0.5 * z * z).exp() / (2.0 * std::f64::consts::PI).sqrt()
}

/// The standard normal CDF by Abramowitz & Stegun, *Handbook of Mathematical Functions*, 7.1.26
/// (|error of erf| ≤ 1.5e-7, so of the CDF ≤ 7.5e-8): one exp, where libm's erfc takes two and two
/// rational functions. The conflict check evaluates it up to 80 times a step of every near pair, and
/// its probabilities are compared with thresholds of 0.01 and more.
fn normal_cdf(z: f64) -> f64 {
    let x = z.abs() * std::f64::consts::FRAC_1_SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * x);
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736
                + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    // P(Z > |z|)
    let upper = 0.5 * poly * (-x * x).exp();
    if z >= 0.0 {
        1.0 - upper
    } else {
        upper
    }
}

/// The same to full precision (libm), where a tail far below 1e-7 matters: [`upper_tail_z`].
fn normal_cdf_exact(z: f64) -> f64 {
    0.5 * libm::erfc(-z / std::f64::consts::SQRT_2)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The standard normal CDF to full precision: the reference the fast one is held to.
    fn phi(x: f64) -> f64 {
        normal_cdf_exact(x)
    }

    #[test]
    fn the_fast_normal_cdf_is_within_its_bound_of_the_exact_one() {
        let mut worst: f64 = 0.0;
        for i in 0..=24_000 {
            let z = -12.0 + f64::from(i) * 1e-3;
            worst = worst.max((normal_cdf(z) - phi(z)).abs());
        }
        assert!(worst < 7.5e-8, "worst error {worst:e}");
        assert_eq!(
            (normal_cdf(f64::INFINITY), normal_cdf(f64::NEG_INFINITY)),
            (1.0, 0.0)
        );
        assert!(normal_cdf(f64::NAN).is_nan());
    }

    #[test]
    fn box_probabilities_match_the_exact_ones_without_correlation() {
        // independent axes: the box probability is the product of two interval probabilities
        for &(mx, my, sx, sy, hx, hy) in &[
            (0.0, 0.0, 1.0, 1.0, 1.0, 1.0),
            (0.5, -2.0, 0.8, 3.0, 0.9, 4.5),
            (2.0, 6.0, 1.0, 2.0, 1.8, 4.5),
            (0.0, 0.0, 0.3, 0.5, 1.8, 4.5),
        ] {
            let g = Gauss::new((mx, my), sx, sy, 0.0);
            let p1 = |m: f64, s: f64, h: f64| phi((h - m) / s) - phi((-h - m) / s);
            let exact = p1(mx, sx, hx) * p1(my, sy, hy);
            let got = g.in_box((0.0, hx), (0.0, hy));
            assert!((got - exact).abs() < 0.03, "{got} vs {exact}");
        }
    }

    #[test]
    fn correlated_box_probabilities_agree_with_the_sampled_ones() {
        for &(mx, my, sx, sy, rho) in &[
            (0.3, 2.0, 1.0, 3.0, 0.6),
            (-0.5, -4.0, 0.6, 2.5, -0.8),
            (1.0, 8.0, 1.5, 4.0, 0.3),
        ] {
            let g = Gauss::new((mx, my), sx, sy, rho);
            let (bx, by) = ((0.0, 1.8), (1.0, 6.0));
            let sampled = g.share(|x, y| (x - bx.0).abs() < bx.1 && (y - by.0).abs() < by.1);
            let got = g.in_box(bx, by);
            assert!((got - sampled).abs() < 0.03, "{got} vs {sampled}");
            let bound = g.box_bound(bx, by);
            assert!(
                got <= bound + 1e-9 && bound < 1.0,
                "{got} above its bound {bound}"
            );
        }
    }

    #[test]
    fn tails_are_the_normal_quantiles() {
        for (p, z) in [(0.3, 0.524_400_5), (0.025, 1.959_964), (0.001, 3.090_232)] {
            assert!(
                (upper_tail_z(p) - z).abs() < 1e-6,
                "{p}: {}",
                upper_tail_z(p)
            );
            assert!((phi(-upper_tail_z(p)) - p).abs() < 1e-6);
        }
        assert_eq!(upper_tail_z(0.5), 0.0);
        assert_eq!(upper_tail_z(f64::NAN), 0.0);
    }

    #[test]
    fn correlation_and_differences_are_carried() {
        // x = y exactly (rho -> 1): the strip |x - y| < 0.1 holds nearly all the mass
        let g = Gauss::new((0.0, 0.0), 1.0, 1.0, 0.999);
        assert!(g.share(|x, y| (x - y).abs() < 0.2) > 0.9);
        let a = Gauss::new((1.0, 10.0), 0.3, 0.4, 0.0);
        let b = Gauss::new((2.0, 25.0), 0.4, 0.3, 0.0);
        let d = Gauss::difference(&a, &b);
        assert_eq!((d.mx, d.my), (1.0, 15.0));
        assert!((d.sx - 0.5).abs() < 1e-12 && (d.sy - 0.5).abs() < 1e-12);
        assert_eq!(d.in_box((0.0, 1.8), (0.0, 4.5)), 0.0, "20 sigmas away");
    }
}
