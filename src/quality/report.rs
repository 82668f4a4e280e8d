//! The live figures as `GET /v1/quality` reports them ([`crate::api::QualityReport`]): per model,
//! the window with its lane and speed breakdowns, the totals since start with their raw sums, and
//! the fallback's settings and state.

use super::{fallback, mixture, score, Acc, Quality, Table, HORIZONS, LANE_BANDS, SERVED};
use crate::api;
use crate::config::Config;
use crate::kinematic::Kind;

impl Quality {
    /// The figures of one table (per model, with breakdowns when asked).
    pub fn summary(&self, t: &Table, breakdown: bool) -> api::Summary {
        let all = [0usize, 1, 2];
        let models = ByModelOf(|m| figures(&t.sum(m, &all))).build();
        let (mut by_lane, mut by_speed) = (None, None);
        if breakdown {
            let lanes = LANE_BANDS
                .iter()
                .enumerate()
                .map(|(l, name)| {
                    (
                        name.to_string(),
                        ByModelOf(|m| brief(&t.sum(m, &[l]))).build(),
                    )
                })
                .collect();
            let speeds = self
                .speed_labels()
                .into_iter()
                .enumerate()
                .map(|(s, name)| (name, ByModelOf(|m| brief(&t.sum_speed(m, s))).build()))
                .collect();
            (by_lane, by_speed) = (Some(lanes), Some(speeds));
        }
        api::Summary {
            models,
            by_lane_band: by_lane,
            by_speed_band: by_speed,
        }
    }

    /// `GET /v1/quality`.
    pub fn report(&self, c: &Config) -> api::QualityReport {
        let w = self.window(c.quality.window_s);
        let f = &c.fallback;
        api::QualityReport {
            scene_time_s: self.now_s.is_finite().then_some(self.now_s),
            horizons_s: (1..=HORIZONS as u32).collect(),
            window_s: c.quality.window_s,
            miss_radius_m: c.quality.miss_radius_m,
            mixture: Some(self.mixture_info()),
            window: self.summary(&w, true),
            total: self.summary(&self.total, false),
            fallback: api::FallbackInfo {
                enabled: f.enabled,
                model: f.model,
                scope: f.scope,
                window_s: f.window_s,
                min_samples: f.min_samples,
                horizons_s: f.horizons_s.clone(),
                enter_margin: f.enter_margin,
                exit_margin: f.exit_margin,
                min_hold_s: f.min_hold_s,
                states: self
                    .fallback
                    .states
                    .iter()
                    .map(fallback::State::info)
                    .collect(),
            },
        }
    }
}

impl Quality {
    fn mixture_info(&self) -> api::MixtureInfo {
        let m = &self.mixture;
        let speeds = self.speed_labels();
        // regimes are numbered carriageway, then lane band, then speed band: the order of `cells`
        let mut cells = Vec::new();
        for road in &self.roads {
            for lane in LANE_BANDS {
                cells.extend(speeds.iter().map(|speed| (road, lane, speed)));
            }
        }
        let regimes = cells
            .into_iter()
            .zip(&m.learned.evidence)
            .enumerate()
            .map(|(r, ((road, lane, speed), points))| {
                let w: [_; HORIZONS] = std::array::from_fn(|h| m.served(r, h));
                let axis = |a: usize| {
                    let of = |e: Kind| -> Vec<f64> {
                        let e = e as usize;
                        w.iter().map(|h| (h[a][e] * 1e4).round() / 1e4).collect()
                    };
                    api::ExpertWeights {
                        network: of(Kind::Network),
                        cv: of(Kind::Cv),
                        decay: of(Kind::Decay),
                        idm: of(Kind::Idm),
                    }
                };
                let (along, lateral) = (axis(mixture::ALONG), axis(mixture::ACROSS));
                api::RegimeWeights {
                    carriageway: road.name.clone(),
                    lane_band: lane.to_string(),
                    speed_band: speed.clone(),
                    network: along.network,
                    cv: along.cv,
                    decay: along.decay,
                    idm: along.idm,
                    lateral,
                    points: points.iter().map(|n| (n * 10.0).round() / 10.0).collect(),
                }
            })
            .collect();
        api::MixtureInfo {
            enabled: m.cfg.enabled,
            eta: m.cfg.eta,
            share: m.cfg.share,
            prior_points: m.cfg.prior_points,
            calibrate: m.cfg.calibrate,
            sigma_scale: m
                .learned
                .sigma_scale
                .iter()
                .map(|s| (s * 1e4).round() / 1e4)
                .collect(),
            steps: m.learned.steps,
            regimes,
        }
    }
}

/// A figure rounded to `digits` decimals; None when there is none (NaN: nothing scored).
fn rounded(x: f64, digits: i32) -> Option<f64> {
    let k = 10f64.powi(digits);
    x.is_finite().then(|| (x * k).round() / k)
}

fn figures(a: &[Acc; HORIZONS]) -> api::Figures {
    let each = |f: &dyn Fn(&Acc) -> f64| a.iter().map(|c| rounded(f(c), 6)).collect();
    api::Figures {
        n: a[0].n,
        rmse_m: each(&Acc::rmse),
        rmse_lon_m: each(&Acc::rmse_lon),
        rmse_lat_m: each(&Acc::rmse_lat),
        // shares of nothing read 0, as they always have
        inside_1sigma: each(&|c| score::share(c.in1, c.n.max(1))),
        inside_95: each(&|c| score::share(c.in95, c.n.max(1))),
        miss_rate_5s: rounded(score::share(a[HORIZONS - 1].miss, a[0].n.max(1)), 6),
        sum_se_m2: a.iter().map(|c| c.se).collect(),
        n_inside_95: a.iter().map(|c| c.in95).collect(),
    }
}

fn brief(a: &[Acc; HORIZONS]) -> api::Brief {
    api::Brief {
        n: a[0].n,
        rmse_m: a.iter().map(|c| rounded(c.rmse(), 4)).collect(),
    }
}

/// Builds an [`api::ByModel`] from one function of the model row.
struct ByModelOf<F>(F);

impl<T, F: Fn(usize) -> T> ByModelOf<F> {
    fn build(self) -> api::ByModel<T> {
        api::ByModel {
            network: (self.0)(Kind::Network as usize),
            cv: (self.0)(Kind::Cv as usize),
            decay: (self.0)(Kind::Decay as usize),
            idm: (self.0)(Kind::Idm as usize),
            served: (self.0)(SERVED),
        }
    }
}
