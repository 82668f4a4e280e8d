//! Scoring a replay: every published prediction against the recording's own trajectory, with the
//! rule live scoring uses ([`crate::quality::score`]), and the daemon's live scores of the same
//! stream read back from `GET /v1/quality`.

use std::collections::{BTreeMap, HashMap};

use super::faults::{Faults, Injected};
use super::plan::Plan;
use crate::api::{self, Prediction, TickResult};
use crate::quality::score::{self, Acc, PointError};
use crate::recording::{Coords, Row};
use crate::tracks::{Sample, Track};

/// The recording's trajectories, interpolated and spanned by the daemon's own rules
/// ([`Track::position_at`], [`Track::grid_span`]).
pub struct Truth {
    tracks: HashMap<String, Track>,
}

impl Truth {
    pub fn new(rows: &[Row]) -> Truth {
        let mut by_id: HashMap<String, Vec<&Row>> = HashMap::new();
        for r in rows {
            by_id.entry(r.id.to_string()).or_default().push(r);
        }
        let tracks = by_id
            .into_iter()
            .map(|(id, mut v)| {
                v.sort_by(|a, b| a.t.total_cmp(&b.t));
                let mut tr = Track::new(v.len());
                for r in v {
                    // a repeated time is refused: its first row stands
                    let s = Sample {
                        t: r.t,
                        x: r.x,
                        y: r.y,
                        lane: r.lane,
                        carriageway: 0,
                    };
                    let _ = tr.push(s, f64::INFINITY);
                }
                (id, tr)
            })
            .collect();
        Truth { tracks }
    }

    fn span(&self, id: &str, p: &Plan) -> Option<(i64, i64)> {
        self.tracks.get(id)?.grid_span(p.dt, p.eps)
    }

    fn at(&self, id: &str, t: f64, p: &Plan) -> Option<(f64, f64)> {
        self.tracks.get(id)?.position_at(t, p.eps)
    }

    /// Vehicle-ticks with 3 s of history and 5 s of future inside the replay's ticks.
    pub fn eligible(&self, p: &Plan) -> usize {
        let base_tick = (p.base / p.dt).round() as i64;
        let (h, f) = (p.hist_len - 1, p.fut_len as i64);
        self.tracks
            .values()
            .filter_map(|tr| tr.grid_span(p.dt, p.eps))
            .map(|(ga, gb)| {
                let lo = (ga + h).max(p.first_tick - base_tick);
                let hi = (gb - f).min(p.last_tick - base_tick);
                (hi - lo + 1).max(0) as usize
            })
            .sum()
    }
}

/// The replay's own figures.
#[derive(Debug, Default)]
pub struct Scores {
    /// At 1..5 s.
    pub horizons: [Acc; 5],
    pub ade: f64,
    pub fde: f64,
    /// Sum over every scored point.
    pub nll: f64,
    pub n: usize,
    pub n_predictions: usize,
    pub served_by: BTreeMap<String, usize>,
    pub n_coasted: usize,
    pub n_backwards: usize,
}

/// Who a prediction's id belongs to, and with which faults it was sent.
pub struct Owners<'a> {
    pub injected: Option<&'a Injected>,
    pub faults: Option<&'a Faults>,
}

impl Owners<'_> {
    /// The recording's vehicle a prediction is scored against. With id swaps: the vehicle that
    /// held this tracker id when the tick was built, or shortly before or after (delivery jitter
    /// and delay decide what the daemon had heard): the one whose position at t0 is nearest the
    /// prediction's origin, as a tracking evaluation associates by position.
    fn of(&self, id: &str, p: &Prediction, truth: &Truth, plan: &Plan) -> String {
        let (Some(inj), Ok(ext), Some(f)) = (self.injected, id.parse::<i64>(), self.faults) else {
            return id.to_string();
        };
        let t = p.t0 - plan.base;
        let late = plan.delay + (f.jitter_ms + f.delay_ms) / 1e3;
        let cands = inj.owners_between(ext, t - plan.dt, t + late);
        cands
            .iter()
            .filter_map(|c| {
                let (x, y) = truth.at(&c.to_string(), t, plan)?;
                let (x0, y0) = origin(p, plan.coords)?;
                Some(((x - x0).hypot(y - y0), *c))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map_or(cands[0], |b| b.1)
            .to_string()
    }
}

impl Scores {
    /// Scores every prediction of the ticks.
    pub fn of<'t>(
        ticks: impl IntoIterator<Item = &'t TickResult>,
        truth: &Truth,
        plan: &Plan,
        owners: &Owners,
    ) -> Scores {
        let mut s = Scores::default();
        let base_tick = (plan.base / plan.dt).round() as i64;
        for tick in ticks {
            for p in &tick.predictions {
                s.count(p);
                let id = plan.recording_id(&p.id);
                let owner = owners.of(id, p, truth, plan);
                s.score(tick.tick - base_tick, p, &owner, truth, plan);
            }
        }
        s
    }

    /// What was published, scored or not.
    fn count(&mut self, p: &Prediction) {
        self.n_predictions += 1;
        *self.served_by.entry(p.model.clone()).or_insert(0) += 1;
        self.n_coasted += usize::from(p.coasted_s > 0.0);
        let mut prev = p.y0;
        for q in &p.points {
            self.n_backwards += usize::from(q.y < prev - 1e-6);
            prev = q.y;
        }
    }

    /// One prediction made at grid index `g` (of the recording's timeline) against its vehicle's
    /// truth, when the recording holds its whole 5 s future.
    fn score(&mut self, g: i64, p: &Prediction, id: &str, truth: &Truth, plan: &Plan) {
        let Some((ga, gb)) = truth.span(id, plan) else {
            return;
        };
        let f = plan.fut_len;
        if g < ga + plan.hist_len - 1 || g > gb - f as i64 || p.points.len() < f {
            return;
        }
        let mut d_sum = 0.0;
        for (k, pt) in p.points.iter().enumerate().take(f) {
            let t = (g + k as i64 + 1) as f64 * plan.dt;
            let Some(obs) = truth.at(id, t, plan) else {
                return;
            };
            let Some(e) = error_of(pt, plan.coords, obs) else {
                return;
            };
            d_sum += e.d2().sqrt();
            if k == f - 1 {
                self.fde += e.d2().sqrt();
            }
            if (k + 1) % plan.steps_per_s == 0 && (k + 1) / plan.steps_per_s <= 5 {
                self.horizons[(k + 1) / plan.steps_per_s - 1].add(&Acc::point(&e, false));
            }
            self.nll += e.nll;
        }
        self.ade += d_sum / f as f64;
        self.n += 1;
    }
}

/// A prediction's origin in the recording's frame (on the map for a site-frame recording).
fn origin(p: &Prediction, coords: Coords) -> Option<(f64, f64)> {
    match coords {
        Coords::Road => Some((p.x0, p.y0)),
        Coords::Site => p.map0.as_ref().map(|m| (m.e, m.n)),
    }
}

/// A predicted point against the truth, both in the recording's frame: a site-frame recording is
/// scored on the map (world coordinates), its Gaussian as the daemon rotated it there.
fn error_of(pt: &api::Point, coords: Coords, truth: (f64, f64)) -> Option<PointError> {
    Some(match coords {
        Coords::Road => PointError::of((pt.x, pt.y), (pt.sigma_x, pt.sigma_y), pt.rho, truth),
        Coords::Site => {
            let m = pt.map.as_ref()?;
            PointError::of((m.e, m.n), (m.sigma_e, m.sigma_n), m.rho, truth)
        }
    })
}

/// The daemon's live rule recomputed from its published stream alone: each prediction against the
/// positions its vehicle is published at (`x0`, `y0`, not coasted) at the ticks of its horizons,
/// counted once every horizon was observed ([`crate::quality`]'s rule, through the same scorer).
/// Where the recording and the daemon's tracks differ (updates the daemon refused, vehicles coasted
/// through gaps), this, not the recording's score, is what the live figures must equal.
pub fn observed<'t>(ticks: impl IntoIterator<Item = &'t TickResult>, plan: &Plan) -> [Acc; 5] {
    let ticks: Vec<&TickResult> = ticks.into_iter().collect();
    let seen: HashMap<(i64, &str), (f64, f64)> = ticks
        .iter()
        .flat_map(|t| t.predictions.iter().map(move |p| (t.tick, p)))
        .filter(|(_, p)| p.coasted_s == 0.0)
        .map(|(g, p)| ((g, p.id.as_str()), (p.x0, p.y0)))
        .collect();
    let sps = plan.steps_per_s;
    let mut out = [Acc::default(); 5];
    for t in &ticks {
        for p in &t.predictions {
            let at = |h: usize| seen.get(&(t.tick + (h * sps) as i64, p.id.as_str()));
            let pts = |h: usize| p.points.get(h * sps - 1);
            let Some(obs) = (1..=5)
                .map(|h| Some((at(h)?, pts(h)?)))
                .collect::<Option<Vec<_>>>()
            else {
                continue;
            };
            for (acc, (truth, q)) in out.iter_mut().zip(obs) {
                let e = PointError::of((q.x, q.y), (q.sigma_x, q.sigma_y), q.rho, *truth);
                acc.add(&Acc::point(&e, false));
            }
        }
    }
    out
}

/// Live scores of the served predictions, as the daemon computed them.
#[derive(Debug, Clone, serde::Serialize, PartialEq, Default)]
pub struct Live {
    pub n_scored: u64,
    pub rmse_m: Vec<f64>,
    pub inside_95: Vec<f64>,
    /// The same for each expert, on the same vehicles and ticks.
    pub network_rmse_m: Vec<f64>,
    pub cv_rmse_m: Vec<f64>,
    pub decay_rmse_m: Vec<f64>,
    pub idm_rmse_m: Vec<f64>,
}

/// One model's totals between two reads: (n, sums of squared errors, counts inside 95 %).
fn delta(before: Option<&api::Figures>, after: &api::Figures) -> Option<(u64, Vec<f64>, Vec<u64>)> {
    let zero = api::Figures::default();
    let b = before.unwrap_or(&zero);
    let n = after.n.checked_sub(b.n)?;
    let at = |v: &[f64], k: usize| v.get(k).copied().unwrap_or(0.0);
    let se = (0..after.sum_se_m2.len())
        .map(|k| at(&after.sum_se_m2, k) - at(&b.sum_se_m2, k))
        .collect();
    let ct = |v: &[u64], k: usize| v.get(k).copied().unwrap_or(0);
    let in95 = (0..after.n_inside_95.len())
        .map(|k| ct(&after.n_inside_95, k).saturating_sub(ct(&b.n_inside_95, k)))
        .collect();
    Some((n, se, in95))
}

/// Live scores from two `/v1/quality` reads (before and after a replay).
pub fn live_delta(before: Option<&api::QualityReport>, after: &api::QualityReport) -> Option<Live> {
    let total = |q: Option<&api::QualityReport>| q.map(|q| q.total.models.clone());
    let (b, a) = (total(before), after.total.models.clone());
    let rmse = |(n, se, _): (u64, Vec<f64>, Vec<u64>)| -> Vec<f64> {
        se.iter()
            .map(|s| round6(score::rmse(*s, n.max(1))))
            .collect()
    };
    let (n, se, i95) = delta(b.as_ref().map(|m| &m.served), &a.served)?;
    Some(Live {
        n_scored: n,
        rmse_m: rmse((n, se, Vec::new())),
        inside_95: i95
            .iter()
            .map(|&c| round6(score::share(c, n.max(1))))
            .collect(),
        network_rmse_m: delta(b.as_ref().map(|m| &m.network), &a.network)
            .map(rmse)
            .unwrap_or_default(),
        cv_rmse_m: delta(b.as_ref().map(|m| &m.cv), &a.cv)
            .map(rmse)
            .unwrap_or_default(),
        decay_rmse_m: delta(b.as_ref().map(|m| &m.decay), &a.decay)
            .map(rmse)
            .unwrap_or_default(),
        idm_rmse_m: delta(b.as_ref().map(|m| &m.idm), &a.idm)
            .map(rmse)
            .unwrap_or_default(),
    })
}

pub fn round6(x: f64) -> f64 {
    (x * 1e6).round() / 1e6
}
