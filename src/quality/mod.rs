//! Live self-scoring: every published prediction is matched, horizon by horizon, with the positions
//! its vehicle reports afterwards, beside the kinematic baselines on the same vehicles and ticks.
//!
//! **Matching.** At tick `g` the worker records, per predicted vehicle, the points at 1..5 s of the
//! network, of both kinematic models and which of them was served. At tick `g + k` (k = 5, 10, ...
//! steps) the vehicle's own position at that tick (the same resampling the model's inputs use: linear
//! interpolation between the samples around the tick time, as `deeptrack replay` interpolates the
//! recording) is the truth for horizon `k`. A prediction counts once all five horizons were observed
//! (the vehicle was tracked, not coasted, at each), exactly the rule of `deeptrack replay`, whose
//! scores these equal for the same stream. Vehicles are followed by their serial, which survives an
//! id re-stitch (`scene`), so a swapped tracker id never scores one vehicle against another.
//!
//! **Figures.** Squared error, 1-sigma and 95 % ellipse hits and misses (5 s error over
//! `quality.miss_radius_m`) are accumulated per model x horizon x lane band x speed band: since start
//! (`GET /v1/quality` `total`), in buckets of `quality.bucket_s` for the sliding windows (`window`,
//! and the fallback's decision in [`fallback`]), and in Prometheus histograms and counters
//! (`deeptrack_prediction_error_meters`, `..._inside_95_total`, `..._misses_total`; no per-vehicle
//! labels). Memory is bounded: at most 26 ticks of pending records of at most `scene.max_vehicles`
//! each, and `window_s / bucket_s` buckets.
//!
//! The state lives in the inference worker (one `Mutex`, locked once per tick there and briefly by
//! `GET /v1/quality`).

pub mod fallback;
pub mod mixture;
mod report;
pub mod score;

use std::collections::{HashMap, VecDeque};

use prometheus::{Histogram, HistogramOpts, IntCounter, Opts, Registry};

use crate::config::Config;
use crate::kinematic::Pt;

/// Horizons scored: 1..=5 s.
pub const HORIZONS: usize = 5;
/// Rows of the figures: the experts (in [`crate::kinematic::Kind`] order), and what was served.
pub const MODELS: usize = mixture::EXPERTS + 1;
pub const SERVED: usize = mixture::EXPERTS;
pub const MODEL_LABELS: [&str; MODELS] = ["network", "cv", "decay", "idm", "served"];
pub const LANE_BANDS: [&str; 3] = ["left", "middle", "right"];

pub use score::{Acc, PointError, CHI2_95};

/// Figures per lane band x speed band x model x horizon.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    pub n_speed: usize,
    pub cells: Vec<Acc>,
}

impl Table {
    fn new(n_speed: usize) -> Table {
        Table {
            n_speed,
            cells: vec![Acc::default(); LANE_BANDS.len() * n_speed * MODELS * HORIZONS],
        }
    }
    fn idx(&self, lane: usize, speed: usize, model: usize, h: usize) -> usize {
        ((lane * self.n_speed + speed) * MODELS + model) * HORIZONS + h
    }
    pub fn cell(&self, lane: usize, speed: usize, model: usize, h: usize) -> &Acc {
        &self.cells[self.idx(lane, speed, model, h)]
    }
    fn cell_mut(&mut self, lane: usize, speed: usize, model: usize, h: usize) -> &mut Acc {
        let i = self.idx(lane, speed, model, h);
        &mut self.cells[i]
    }
    fn add(&mut self, o: &Table) {
        for (a, b) in self.cells.iter_mut().zip(&o.cells) {
            a.add(b);
        }
    }
    fn clear(&mut self) {
        self.cells.iter_mut().for_each(|c| *c = Acc::default());
    }
    /// One model's sums per horizon over the lane bands in `lanes` and every speed band.
    pub fn sum(&self, model: usize, lanes: &[usize]) -> [Acc; HORIZONS] {
        let mut out = [Acc::default(); HORIZONS];
        for &l in lanes {
            for s in 0..self.n_speed {
                for (h, o) in out.iter_mut().enumerate() {
                    o.add(self.cell(l, s, model, h));
                }
            }
        }
        out
    }
    fn sum_speed(&self, model: usize, speed: usize) -> [Acc; HORIZONS] {
        let mut out = [Acc::default(); HORIZONS];
        for l in 0..LANE_BANDS.len() {
            for (h, o) in out.iter_mut().enumerate() {
                o.add(self.cell(l, speed, model, h));
            }
        }
        out
    }
}

/// One vehicle's prediction at one tick, waiting for its truths.
#[derive(Debug, Clone)]
struct Pending {
    serial: u64,
    /// The mixture's regime (carriageway x lane band x speed band).
    regime: u32,
    lane: u8,
    speed: u8,
    /// Its vehicle's source has the `clock` role: it trains the mixture.
    trains: bool,
    /// Absolute points at the five horizons, per model row (the experts, then what was served).
    pts: [[Pt; HORIZONS]; MODELS],
    /// Per model row and horizon: the error, once observed.
    obs: [[PointError; HORIZONS]; MODELS],
    seen: u8,
}

#[derive(Debug)]
struct TickRecord {
    g: i64,
    recs: Vec<Pending>,
}

/// What the worker hands over per predicted vehicle.
pub struct Entry<'a> {
    pub serial: u64,
    /// Its carriageway on the site map (0 without one).
    pub carriageway: u16,
    pub lane: i32,
    pub speed_mps: f64,
    /// Its source has the `clock` role (only those train the mixture).
    pub trains: bool,
    pub origin: (f64, f64),
    /// Relative trajectories (full length) per model row: the experts in [`Kind`] order, then the
    /// served one.
    pub trajs: [&'a [Pt]; MODELS],
}

/// Prometheus handles, resolved once (a label lookup per observation would cost a hash each).
struct Handles {
    error: Vec<Histogram>,
    inside95: Vec<IntCounter>,
    misses: Vec<IntCounter>,
    unscored: IntCounter,
}

impl Handles {
    /// Registers the live-score series with `registry` and resolves every label combination.
    fn new(registry: &Registry, speed: &[String]) -> Handles {
        let hist = prometheus::HistogramVec::new(
            HistogramOpts::new(
                "deeptrack_prediction_error_meters",
                "Live error of scored predictions (distance to the later observed position), by model, horizon, lane band and speed band",
            )
            .buckets(vec![0.25, 0.5, 1.0, 2.0, 3.0, 5.0, 8.0, 12.0, 20.0, 40.0]),
            &["model", "horizon_s", "lane_band", "speed_band"],
        )
        .expect("histogram");
        let in95 = prometheus::IntCounterVec::new(
            Opts::new(
                "deeptrack_prediction_inside_95_total",
                "Scored predictions whose observed position fell inside the predicted 95 % ellipse",
            ),
            &["model", "horizon_s", "lane_band", "speed_band"],
        )
        .expect("counter");
        let miss = prometheus::IntCounterVec::new(
            Opts::new(
                "deeptrack_prediction_misses_total",
                "Scored predictions whose 5 s error exceeded quality.miss_radius_m",
            ),
            &["model", "lane_band", "speed_band"],
        )
        .expect("counter");
        let unscored = IntCounter::new(
            "deeptrack_predictions_unscored_total",
            "Predictions never scored: their vehicle was not observed at every horizon (left, coasted, restarted)",
        )
        .expect("counter");
        // a registry that already has them (a second Quality in tests) keeps its own
        let _ = registry.register(Box::new(hist.clone()));
        let _ = registry.register(Box::new(in95.clone()));
        let _ = registry.register(Box::new(miss.clone()));
        let _ = registry.register(Box::new(unscored.clone()));
        let (mut error, mut inside95, mut misses) = (Vec::new(), Vec::new(), Vec::new());
        for lane in LANE_BANDS {
            for sp in speed {
                for m in MODEL_LABELS {
                    misses.push(miss.with_label_values(&[m, lane, sp]));
                    for h in 1..=HORIZONS {
                        let hs = h.to_string();
                        error.push(hist.with_label_values(&[m, &hs, lane, sp]));
                        inside95.push(in95.with_label_values(&[m, &hs, lane, sp]));
                    }
                }
            }
        }
        Handles {
            error,
            inside95,
            misses,
            unscored,
        }
    }
}

/// Live self-scoring state.
pub struct Quality {
    steps_per_s: usize,
    dt: f64,
    /// Per carriageway (one without a map): its name on the map and its number of lanes.
    pub roads: Vec<Road>,
    speed_bands: Vec<f64>,
    miss_radius: f64,
    bucket_ticks: i64,
    max_buckets: usize,
    pending: VecDeque<TickRecord>,
    /// Committed figures: since start, and per bucket (oldest first) for the windows.
    pub total: Table,
    buckets: VecDeque<(i64, Table)>,
    /// The first bucket anything was committed to (the fallback waits for one full window).
    first_bucket: Option<i64>,
    handles: Handles,
    spare: Vec<Vec<Pending>>,
    pub fallback: fallback::Fallback,
    pub mixture: mixture::Mixture,
    /// Scene time of the latest tick seen.
    pub now_s: f64,
    pub last_g: Option<i64>,
    pub started_g: Option<i64>,
}

/// What the figures and the mixture's regimes know of a carriageway.
#[derive(Debug, Clone, PartialEq)]
pub struct Road {
    /// Its name on the site map (None without a map).
    pub name: Option<String>,
    pub lanes: i32,
}

fn speed_labels(bands: &[f64]) -> Vec<String> {
    let mut out = Vec::new();
    let mut lo = 0.0;
    for &b in bands {
        out.push(format!("{lo}-{b}"));
        lo = b;
    }
    out.push(format!("{lo}+"));
    out
}

impl Quality {
    /// `roads`: the site map's carriageways (empty without a map: one road, `lanes.edges_m`).
    pub fn new(cfg: &Config, dt: f64, registry: &Registry, roads: &[Road]) -> Quality {
        let roads = if roads.is_empty() {
            vec![Road {
                name: None,
                lanes: (cfg.lanes.edges_m.len() as i32 - 1).max(1),
            }]
        } else {
            roads.to_vec()
        };
        let steps_per_s = (1.0 / dt).round().max(1.0) as usize;
        let speed = speed_labels(&cfg.quality.speed_bands_mps);
        let n_speed = speed.len();
        let handles = Handles::new(registry, &speed);
        let bucket_ticks = ((cfg.quality.bucket_s / dt).round() as i64).max(1);
        let max_buckets = ((cfg.quality.window_s / cfg.quality.bucket_s).ceil() as usize).max(1);
        Quality {
            steps_per_s,
            dt,
            mixture: mixture::Mixture::new(
                &cfg.mixture,
                roads.len(),
                LANE_BANDS.len() * n_speed,
                "",
            ),
            roads,
            speed_bands: cfg.quality.speed_bands_mps.clone(),
            miss_radius: cfg.quality.miss_radius_m,
            bucket_ticks,
            max_buckets,
            pending: VecDeque::new(),
            total: Table::new(n_speed),
            buckets: VecDeque::new(),
            first_bucket: None,
            handles,
            spare: Vec::new(),
            fallback: fallback::Fallback::new(&cfg.fallback),
            now_s: f64::NAN,
            last_g: None,
            started_g: None,
        }
    }

    pub fn speed_labels(&self) -> Vec<String> {
        speed_labels(&self.speed_bands)
    }

    /// Lane band of a lane number on carriageway `cw` (1 = its leftmost lane).
    pub fn lane_band(&self, cw: u16, lane: i32) -> usize {
        if lane <= 1 {
            0
        } else if lane >= self.road(cw).lanes {
            2
        } else {
            1
        }
    }

    pub fn speed_band(&self, v: f64) -> usize {
        self.speed_bands.iter().take_while(|&&b| v >= b).count()
    }

    fn road(&self, cw: u16) -> &Road {
        let last = self.roads.len() - 1;
        &self.roads[(cw as usize).min(last)]
    }

    /// The mixture's regime of a vehicle: its carriageway x lane band x speed band.
    pub fn regime(&self, cw: u16, lane: i32, speed_mps: f64) -> usize {
        let cw = (cw as usize).min(self.roads.len() - 1);
        (cw * LANE_BANDS.len() + self.lane_band(cw as u16, lane)) * self.total.n_speed
            + self.speed_band(speed_mps)
    }

    fn handle(&self, lane: usize, speed: usize, model: usize, h: usize) -> usize {
        ((lane * self.total.n_speed + speed) * MODELS + model) * HORIZONS + h
    }

    /// Scores the pending predictions whose horizon falls on tick `g`, from the positions of the
    /// vehicles observed (tracked and not coasted) at `g`: `truth` maps serial -> position.
    pub fn observe(&mut self, g: i64, truth: &HashMap<u64, (f64, f64)>) {
        self.last_g = Some(g);
        self.started_g.get_or_insert(g);
        self.now_s = g as f64 * self.dt;
        let sps = self.steps_per_s as i64;
        // records older than the longest horizon are done (their vehicles left or were not seen)
        while self
            .pending
            .front()
            .is_some_and(|r| r.g < g - HORIZONS as i64 * sps)
        {
            let r = self.pending.pop_front().expect("front");
            self.handles.unscored.inc_by(r.recs.len() as u64);
            self.recycle(r.recs);
        }
        for h in 0..HORIZONS {
            let ga = g - (h as i64 + 1) * sps;
            let Some(pos) = self.pending.iter().position(|r| r.g == ga) else {
                continue;
            };
            let rec = &mut self.pending[pos];
            for p in rec.recs.iter_mut() {
                let Some(&(tx, ty)) = truth.get(&p.serial) else {
                    continue;
                };
                for m in 0..MODELS {
                    let q = &p.pts[m][h];
                    p.obs[m][h] = PointError::of((q.x, q.y), (q.sx, q.sy), q.rho, (tx, ty));
                }
                p.seen |= 1 << h;
                let experts = std::array::from_fn(|e| p.pts[e][h]);
                let served = &p.pts[SERVED][h];
                let regime = p.regime as usize;
                (self.mixture).observe(regime, h, &experts, served, (tx, ty), p.trains);
            }
            if h == HORIZONS - 1 {
                let rec = self.pending.remove(pos).expect("present");
                self.commit(g, rec.recs);
            }
        }
        self.mixture.step();
    }

    fn commit(&mut self, g: i64, recs: Vec<Pending>) {
        let bucket = g.div_euclid(self.bucket_ticks);
        let first = *self.first_bucket.get_or_insert(bucket);
        if bucket < first {
            self.first_bucket = Some(bucket); // the clock re-anchored to an earlier timeline
        }
        if self.buckets.back().is_none_or(|b| b.0 != bucket) {
            let mut t = self
                .buckets
                .len()
                .checked_sub(self.max_buckets)
                .and_then(|_| self.buckets.pop_front())
                .map(|b| b.1)
                .unwrap_or_else(|| Table::new(self.total.n_speed));
            t.clear();
            self.buckets.push_back((bucket, t));
        }
        // buckets beyond the window (after a clock jump) go too
        let oldest = bucket - self.max_buckets as i64 + 1;
        while self.buckets.front().is_some_and(|b| b.0 < oldest) {
            self.buckets.pop_front();
        }
        let full = (1u8 << HORIZONS) - 1;
        let mut unscored = 0;
        for p in &recs {
            if p.seen != full {
                unscored += 1;
                continue;
            }
            let (lane, speed) = (p.lane as usize, p.speed as usize);
            for m in 0..MODELS {
                for h in 0..HORIZONS {
                    let e = &p.obs[m][h];
                    let d2 = e.d2();
                    let miss = h == HORIZONS - 1 && d2.sqrt() > self.miss_radius;
                    let a = Acc::point(e, miss);
                    self.total.cell_mut(lane, speed, m, h).add(&a);
                    let b = &mut self.buckets.back_mut().expect("pushed").1;
                    b.cell_mut(lane, speed, m, h).add(&a);
                    let k = self.handle(lane, speed, m, h);
                    self.handles.error[k].observe(d2.sqrt());
                    if a.in95 == 1 {
                        self.handles.inside95[k].inc();
                    }
                    if a.miss == 1 {
                        self.handles.misses[(lane * self.total.n_speed + speed) * MODELS + m].inc();
                    }
                }
            }
        }
        self.handles.unscored.inc_by(unscored);
        self.recycle(recs);
    }

    fn recycle(&mut self, mut v: Vec<Pending>) {
        if self.spare.len() < 4 {
            v.clear();
            self.spare.push(v);
        }
    }

    /// Records the predictions served at tick `g`.
    pub fn record(&mut self, g: i64, entries: &[Entry<'_>]) {
        // a tick at or before one already recorded (the clock re-anchored): those records are void
        while self.pending.back().is_some_and(|r| r.g >= g) {
            let r = self.pending.pop_back().expect("back");
            self.recycle(r.recs);
        }
        let mut recs = self.spare.pop().unwrap_or_default();
        let sps = self.steps_per_s;
        for e in entries {
            let mut pts = [[Pt::default(); HORIZONS]; MODELS];
            let mut ok = true;
            for (m, traj) in e.trajs.iter().enumerate() {
                for (h, slot) in pts[m].iter_mut().enumerate() {
                    let Some(q) = traj.get((h + 1) * sps - 1) else {
                        ok = false;
                        break;
                    };
                    *slot = Pt {
                        x: e.origin.0 + q.x,
                        y: e.origin.1 + q.y,
                        ..*q
                    };
                }
            }
            if !ok {
                continue;
            }
            recs.push(Pending {
                serial: e.serial,
                regime: self.regime(e.carriageway, e.lane, e.speed_mps) as u32,
                lane: self.lane_band(e.carriageway, e.lane) as u8,
                speed: self.speed_band(e.speed_mps) as u8,
                trains: e.trains,
                pts,
                obs: [[PointError::default(); HORIZONS]; MODELS],
                seen: 0,
            });
        }
        self.pending.push_back(TickRecord { g, recs });
    }

    /// Sum of the buckets of the last `seconds` (up to the latest tick).
    pub fn window(&self, seconds: f64) -> Table {
        let mut t = Table::new(self.total.n_speed);
        let Some(g) = self.last_g else { return t };
        let n = ((seconds / (self.bucket_ticks as f64 * self.dt)).ceil() as i64).max(1);
        let newest = g.div_euclid(self.bucket_ticks);
        for (b, tab) in self.buckets.iter().rev() {
            if *b <= newest - n {
                break;
            }
            t.add(tab);
        }
        t
    }

    /// Decides what each lane band is served from the windowed figures (see [`fallback`]).
    ///
    /// No decision is made before one whole window of scores exists ("after the first window"): the
    /// first scores of a fresh daemon come from the few vehicles whose 5 s have passed, and the
    /// first window would otherwise decide on them.
    pub fn decide(&mut self) -> Vec<fallback::Switch> {
        let win = self.fallback.window_s;
        let bucket_s = self.bucket_ticks as f64 * self.dt;
        let full = match (self.first_bucket, self.last_g) {
            (Some(first), Some(g)) => {
                (g.div_euclid(self.bucket_ticks) - first) as f64 * bucket_s >= win - 1e-9
            }
            _ => false,
        };
        if !full {
            return Vec::new();
        }
        let table = self.window(win);
        let now = self.now_s;
        self.fallback.update(&table, now)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quality() -> Quality {
        Quality::new(&Config::default(), 0.2, &Registry::new(), &[])
    }

    /// A vehicle at 20 m/s; the "network" predicts 18 m/s, cv the truth, decay 21 m/s.
    fn run(q: &mut Quality, ticks: i64) {
        let speeds = [18.0, 20.0, 21.0, 20.0];
        let trajs: Vec<Vec<Pt>> = speeds
            .iter()
            .map(|v| {
                (1..=25)
                    .map(|k| Pt {
                        x: 0.0,
                        y: v * k as f64 * 0.2,
                        sx: 0.5,
                        sy: 1.0,
                        rho: 0.0,
                    })
                    .collect()
            })
            .collect();
        for g in 0..ticks {
            let y = 20.0 * g as f64 * 0.2;
            let truth: HashMap<u64, (f64, f64)> = [(7u64, (1.0, y))].into();
            q.observe(g, &truth);
            q.record(
                g,
                &[Entry {
                    serial: 7,
                    carriageway: 0,
                    lane: 2,
                    speed_mps: 20.0,
                    trains: true,
                    origin: (1.0, y),
                    trajs: [&trajs[0], &trajs[1], &trajs[2], &trajs[3], &trajs[0]],
                }],
            );
        }
    }

    #[test]
    fn predictions_are_scored_against_the_later_positions() {
        let mut q = quality();
        run(&mut q, 100);
        // anchors 0..=74 have all five horizons observed by tick 99
        let net = q.total.sum(0, &[0, 1, 2]);
        assert_eq!(net[0].n, 75);
        for (h, a) in net.iter().enumerate() {
            let want = 2.0 * (h + 1) as f64; // 2 m/s slower
            assert!((a.rmse() - want).abs() < 1e-9, "{h}: {}", a.rmse());
        }
        let cv = q.total.sum(1, &[0, 1, 2]);
        assert!(cv[4].rmse() < 1e-9 && cv[4].in95 == 75 && cv[4].miss == 0);
        assert_eq!(
            q.total.sum(0, &[1])[4].miss,
            75,
            "10 m off at 5 s: every one a miss"
        );
        assert_eq!(
            q.total.sum(SERVED, &[1])[2],
            net[2],
            "served = network here"
        );
        // the window holds the latest buckets only
        let w = q.window(5.0);
        assert!(w.sum(0, &[1])[0].n <= 25 && w.sum(0, &[1])[0].n > 0);
    }

    #[test]
    fn a_vehicle_not_seen_at_every_horizon_is_not_scored() {
        let mut q = quality();
        let traj: Vec<Pt> = (1..=25)
            .map(|k| Pt {
                y: k as f64,
                sx: 1.0,
                sy: 1.0,
                ..Default::default()
            })
            .collect();
        q.record(
            0,
            &[Entry {
                serial: 1,
                carriageway: 0,
                lane: 1,
                speed_mps: 5.0,
                trains: true,
                origin: (0.0, 0.0),
                trajs: [&traj, &traj, &traj, &traj, &traj],
            }],
        );
        for g in 1..=40 {
            let truth: HashMap<u64, (f64, f64)> = if g == 15 {
                HashMap::new()
            } else {
                [(1u64, (0.0, 0.0))].into()
            };
            q.observe(g, &truth);
        }
        assert_eq!(q.total.sum(0, &[0, 1, 2])[0].n, 0);
    }

    #[test]
    fn bands() {
        let q = quality();
        assert_eq!(
            (
                q.lane_band(0, 1),
                q.lane_band(0, 3),
                q.lane_band(0, 7),
                q.lane_band(0, 8),
                q.lane_band(0, 9)
            ),
            (0, 1, 1, 2, 2)
        );
        // on a map, each carriageway's own lanes; regimes per carriageway
        let road = |name: &str, lanes| Road {
            name: Some(name.into()),
            lanes,
        };
        let reg = Registry::new();
        let m = Quality::new(
            &Config::default(),
            0.2,
            &reg,
            &[road("nb", 3), road("sb", 5)],
        );
        assert_eq!((m.lane_band(0, 3), m.lane_band(1, 3)), (2, 1));
        assert_eq!(m.mixture.learned.weights.len(), 2 * 3 * 4);
        assert_eq!(
            (
                m.regime(0, 3, 30.0),
                m.regime(1, 1, 0.0),
                m.regime(9, 1, 0.0)
            ),
            (11, 12, 12),
            "an unknown carriageway counts as the last"
        );
        assert_eq!(
            (q.speed_band(0.0), q.speed_band(5.0), q.speed_band(30.0)),
            (0, 1, 3)
        );
        assert_eq!(q.speed_labels(), vec!["0-5", "5-15", "15-25", "25+"]);
    }
}
