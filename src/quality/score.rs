//! The scoring rule of one predicted point against the position observed later: squared error along
//! and across the road, the squared Mahalanobis distance under the predicted Gaussian (inside the
//! 1-sigma and the 95 % ellipse), the negative log-likelihood; and [`Acc`], their sums, from which
//! every RMSE and ellipse share is read. Live scoring ([`super::Quality`]) and `deeptrack replay`
//! both score through here, so "live equals replay" holds by construction (and is still tested).

use serde::Serialize;

/// The chi-square(2) 95 % quantile: a truth is inside the 95 % ellipse when its squared
/// Mahalanobis distance is at most this.
pub const CHI2_95: f64 = 5.991_464_547_107_979;

/// A predicted point's error against the truth.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PointError {
    /// Squared error along the road (`y`), m².
    pub lon2: f64,
    /// Squared error across the road (`x`), m².
    pub lat2: f64,
    /// Squared Mahalanobis distance under the predicted Gaussian.
    pub m2: f64,
    /// Negative log-likelihood of the truth (nats).
    pub nll: f64,
}

impl PointError {
    /// The error of a prediction with `mean`, `sigma` (x, y) and correlation `rho` when the vehicle
    /// was observed at `truth`.
    pub fn of(mean: (f64, f64), sigma: (f64, f64), rho: f64, truth: (f64, f64)) -> PointError {
        let (dx, dy) = (truth.0 - mean.0, truth.1 - mean.1);
        let (sx, sy) = sigma;
        let omr = (1.0 - rho * rho).max(1e-12);
        let z = (dx / sx).powi(2) + (dy / sy).powi(2) - 2.0 * rho * dx * dy / (sx * sy);
        PointError {
            lon2: dy * dy,
            lat2: dx * dx,
            m2: z / omr,
            // ln(sx sy) + ln(omr) / 2 as one logarithm: the scoring takes 25 a vehicle a tick
            nll: z / (2.0 * omr)
                + 0.5 * (sx * sx * sy * sy * omr).ln()
                + (2.0 * std::f64::consts::PI).ln(),
        }
    }

    /// Squared distance, m².
    pub fn d2(&self) -> f64 {
        self.lon2 + self.lat2
    }
}

/// Sums of scored points (one model, one horizon, one stratum).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Acc {
    pub n: u64,
    pub se: f64,
    pub se_lon: f64,
    pub se_lat: f64,
    pub in1: u64,
    pub in95: u64,
    pub miss: u64,
}

impl Acc {
    /// One scored point; `miss`: its error counts as a miss (the live score's 5 s miss radius).
    pub fn point(e: &PointError, miss: bool) -> Acc {
        Acc {
            n: 1,
            se: e.d2(),
            se_lon: e.lon2,
            se_lat: e.lat2,
            in1: u64::from(e.m2 <= 1.0),
            in95: u64::from(e.m2 <= CHI2_95),
            miss: u64::from(miss),
        }
    }

    pub fn add(&mut self, o: &Acc) {
        self.n += o.n;
        self.se += o.se;
        self.se_lon += o.se_lon;
        self.se_lat += o.se_lat;
        self.in1 += o.in1;
        self.in95 += o.in95;
        self.miss += o.miss;
    }

    /// RMSE in metres (NaN without points).
    pub fn rmse(&self) -> f64 {
        rmse(self.se, self.n)
    }

    pub fn rmse_lon(&self) -> f64 {
        rmse(self.se_lon, self.n)
    }

    pub fn rmse_lat(&self) -> f64 {
        rmse(self.se_lat, self.n)
    }

    /// The share of points inside the 1-sigma ellipse (NaN without points).
    pub fn share_1sigma(&self) -> f64 {
        share(self.in1, self.n)
    }

    /// The share inside the 95 % ellipse (NaN without points).
    pub fn share_95(&self) -> f64 {
        share(self.in95, self.n)
    }
}

/// RMSE from a sum of squared errors over `n` points: the one place it is computed (NaN for none).
pub fn rmse(sum_se: f64, n: u64) -> f64 {
    if n == 0 {
        f64::NAN
    } else {
        (sum_se / n as f64).sqrt()
    }
}

/// `count / n` (NaN for none).
pub fn share(count: u64, n: u64) -> f64 {
    if n == 0 {
        f64::NAN
    } else {
        count as f64 / n as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_point_is_scored_along_across_and_by_its_ellipse() {
        // 3 m behind and 0.4 m left of a prediction with sigmas (0.5, 2): m2 = 0.64 + 2.25
        let e = PointError::of((1.0, 10.0), (0.5, 2.0), 0.0, (0.6, 7.0));
        assert!((e.lon2 - 9.0).abs() < 1e-12 && (e.lat2 - 0.16).abs() < 1e-12);
        assert!((e.m2 - 2.89).abs() < 1e-12);
        let want_nll = 2.89 / 2.0 + (0.5f64 * 2.0).ln() + (2.0 * std::f64::consts::PI).ln();
        assert!((e.nll - want_nll).abs() < 1e-12);
        let a = Acc::point(&e, false);
        assert_eq!((a.in1, a.in95, a.miss), (0, 1, 0));
        // a correlation that follows the error's direction shrinks the distance
        let along = PointError::of((0.0, 0.0), (1.0, 1.0), 0.9, (1.0, 1.0));
        assert!((along.m2 - 0.2 / 0.19).abs() < 1e-12, "{}", along.m2);
        let across = PointError::of((0.0, 0.0), (1.0, 1.0), -0.9, (1.0, 1.0));
        assert!((across.m2 - 3.8 / 0.19).abs() < 1e-12, "{}", across.m2);
    }

    #[test]
    fn rmse_and_shares_come_from_the_sums() {
        let mut a = Acc::default();
        assert!(a.rmse().is_nan() && a.share_95().is_nan());
        for d in [3.0, 4.0] {
            a.add(&Acc::point(
                &PointError::of((0.0, 0.0), (1.0, 1.0), 0.0, (0.0, d)),
                d > 3.5,
            ));
        }
        assert!((a.rmse() - 12.5f64.sqrt()).abs() < 1e-12);
        assert_eq!((a.n, a.in95, a.miss), (2, 0, 1));
        assert!((a.rmse_lat() - 0.0).abs() < 1e-12);
    }
}
