//! What a tick computes after its snapshot, as stages in the order data flows:
//! inference ([`run_job`]) → [`candidates`] (each vehicle's kinematic state once, the network's and
//! the three kinematic experts' trajectories, plausibility clamps, coasting) → [`Pipeline::choose`]
//! (the served trajectories: the mixture's, or the fallback's choice) → [`Pipeline::raise`] (the
//! alerts of the served trajectories, [`crate::alerts`]) → [`publication`] (the published tick).
//! The worker ([`crate::publish`]) runs them, publishes the tick, and only then runs
//! [`Pipeline::learn`] on what the tick left ([`Lesson`]): live scoring of what this tick observes,
//! the mixture's and the fallback's learning, the record of this tick's predictions, the counters.
//! Nothing a client reads waits for the learning; the next tick serves what it learned (a tick,
//! 0.1 s, later than when it learned before publishing).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use crate::alerts::{detect, detect::Subject, Alerts, Tally};
use crate::api::{Alert, MapPoint, NotPredicted, Point, Prediction, TickResult};
use crate::config::{AlertPredictor, Config, KinematicConfig, PlausibilityConfig};
use crate::kinematic::{self, idm, Kind, Pt};
use crate::metrics::{Metrics, Stage};
use crate::model::{Gaussian, Interface, Model, ModelInput};
use crate::plausible::{self, Violations};
use crate::quality::{self, mixture::Plan, mixture::EXPERTS, Quality};
use crate::scene::TickJob;
use crate::site::Site;
use crate::spare::Spare;
use crate::sync::lock;
use crate::view::round_to;

/// What turns the network's outputs into served predictions: the kinematic baselines, the
/// plausibility clamps, live scoring and the fallback decision.
pub struct Pipeline {
    pub kinematic: KinematicConfig,
    pub plausibility: PlausibilityConfig,
    pub coast_sigma_mps: f64,
    pub quality: Arc<Mutex<Quality>>,
    pub metrics: Option<Arc<Metrics>>,
    /// The site map: predictions are published on it too.
    pub site: Option<Arc<Site>>,
    /// The alert lifecycle (None: `alerts.enabled = false`); only the worker locks it.
    pub alerts: Option<Mutex<Alerts>>,
    /// The trajectory buffers of the last tick learned from, for the next one's candidates and
    /// served trajectories ([`Pipeline::learn`] gives them back).
    pub spare: Spare<Vec<Pt>>,
    /// The model inputs of the last tick learned from, for the scene's next snapshot (it holds
    /// the other handle: [`crate::scene::Scene::share_inputs`]).
    pub inputs: Arc<Spare<ModelInput>>,
}

/// Every vehicle's expert trajectories of one tick, relative to its position at t0.
pub struct Candidates {
    /// Per vehicle, in [`Kind`] order.
    pub trajs: Vec<[Vec<Pt>; EXPERTS]>,
    /// The network's trajectory was finite (else it holds the constant-velocity one).
    pub net_ok: Vec<bool>,
    pub speeds: Vec<f64>,
    /// Per vehicle: its kinematic state at t0.
    pub states: Vec<kinematic::State>,
    /// The vehicle was reversing (its trajectories may run backwards).
    pub reversing: Vec<bool>,
    /// Clamps made, per kind of violation.
    pub clamps: [u64; Violations::LABELS.len()],
}

/// What a tick leaves to do once it is published: its experts' and served trajectories to score
/// and record, and its alerts' counts.
pub struct Lesson {
    pub c: Candidates,
    pub served: Vec<Served>,
    pub tally: Option<Tally>,
}

/// Runs the model for one job, then every later stage up to the published tick; the worker hands
/// the [`Lesson`] to [`Pipeline::learn`] after publishing.
pub fn run_job(
    model: &Model,
    job: &TickJob,
    pl: &Pipeline,
) -> anyhow::Result<(TickResult, Lesson)> {
    let t = Instant::now();
    let preds = model.predict(&job.inputs)?;
    if !job.inputs.is_empty() {
        if let Some(m) = &pl.metrics {
            m.inference_duration.observe(t.elapsed().as_secs_f64());
        }
        pl.lap(Stage::Model, t);
    }
    Ok(serve(&model.iface, job, &preds, pl))
}

/// Everything of a tick after inference up to the published tick (`bench_infer` times it on its
/// own).
pub fn serve(
    iface: &Interface,
    job: &TickJob,
    preds: &[Vec<Gaussian>],
    pl: &Pipeline,
) -> (TickResult, Lesson) {
    let t = Instant::now();
    let c = candidates(iface, job, preds, pl);
    let t = pl.lap(Stage::Candidates, t);
    let served = pl.choose(job, &c, iface.dt_s);
    let t = pl.lap(Stage::Choose, t);
    let (alerts, tally) = pl.raise(job, &c, &served, iface.dt_s);
    let t = pl.lap(Stage::Alerts, t);
    let published = publication(iface, job, &served, pl.site.as_deref(), alerts);
    pl.lap(Stage::Publication, t);
    (published, Lesson { c, served, tally })
}

/// What one vehicle is served: a trajectory relative to its position at t0, and where it came
/// from.
#[derive(Debug, Clone)]
pub struct Served {
    pub traj: Vec<Pt>,
    /// `mixture`, or the one predictor the fallback serves (`network`, `cv`, `decay`).
    pub model: &'static str,
    /// The mixture's expert with the most weight along the road at 5 s.
    pub expert: Option<Kind>,
}

impl Pipeline {
    /// Observes `stage`, run since `since`, when metrics are on; returns the next stage's start.
    fn lap(&self, stage: Stage, since: Instant) -> Instant {
        let now = Instant::now();
        if let Some(m) = &self.metrics {
            m.stage(stage, now.duration_since(since).as_secs_f64());
        }
        now
    }

    /// `site`: the site map, if any (predictions are published on it too, and the mixture learns
    /// per carriageway).
    pub fn new(
        cfg: &Config,
        iface: &Interface,
        metrics: Option<Arc<Metrics>>,
        site: Option<Arc<Site>>,
    ) -> Pipeline {
        let names: Vec<String> = site
            .iter()
            .flat_map(|s| &s.carriageways)
            .map(|c| c.name.clone())
            .collect();
        // zones were checked against the map at start (server::check_alerts)
        let alerts = match Alerts::new(&cfg.alerts, &names) {
            Ok(a) => cfg.alerts.enabled.then(|| Mutex::new(a)),
            Err(e) => {
                tracing::error!("alerts off: {e:#}");
                None
            }
        };
        let registry = metrics
            .as_ref()
            .map_or_else(prometheus::Registry::new, |m| m.registry.clone());
        let roads: Vec<quality::Road> = site
            .iter()
            .flat_map(|s| &s.carriageways)
            .map(|c| quality::Road {
                name: Some(c.name.clone()),
                lanes: c.lanes.len() as i32,
            })
            .collect();
        let mut q = Quality::new(cfg, iface.dt_s, &registry, &roads);
        if !cfg.mixture.state_file.is_empty() {
            // the learned state belongs to this model file
            q.mixture.model_sha256 = crate::model::sha256_file(&cfg.model)
                .unwrap_or_else(|_| iface.model_version.clone());
            match q.mixture.restore() {
                Ok(true) => {
                    tracing::info!(file = %cfg.mixture.state_file, "mixture state restored")
                }
                Ok(false) => {}
                Err(e) => tracing::warn!("mixture state not restored, starting fresh: {e:#}"),
            }
        }
        Pipeline {
            kinematic: cfg.kinematic.clone(),
            plausibility: cfg.plausibility.clone(),
            coast_sigma_mps: cfg.tracker.coast_sigma_mps,
            quality: Arc::new(Mutex::new(q)),
            metrics,
            site,
            alerts,
            spare: Spare::default(),
            inputs: Arc::default(),
        }
    }

    /// What each vehicle is served: the mixture of its experts' trajectories with the weights
    /// learned so far (`mixture.enabled`), else the fallback's choice (the network falls back to
    /// cv where it was not finite).
    pub fn choose(&self, job: &TickJob, c: &Candidates, dt: f64) -> Vec<Served> {
        let n = job.ids.len();
        let q = lock(&self.quality);
        // each regime's plan once this tick, for all its vehicles
        let mut plans: HashMap<usize, Plan> = HashMap::new();
        let mut bufs = self.spare.draw();
        let served = (0..n)
            .map(|i| {
                let t = &c.trajs[i];
                let cw = job.carriageways.get(i).copied().unwrap_or(0);
                if q.mixture.cfg.enabled {
                    let regime = q.regime(cw, job.lanes[i], c.speeds[i]);
                    let steps = t[0].len();
                    let plan =
                        (plans.entry(regime)).or_insert_with(|| q.mixture.plan(regime, steps, dt));
                    if plan.steps() < steps {
                        *plan = q.mixture.plan(regime, steps, dt);
                    }
                    let mut traj = bufs.take();
                    plan.combine(t, &mut traj);
                    // the blend of plausible trajectories with weights that change along them
                    // is held to the same bounds
                    plausible::clamp(&mut traj, dt, c.reversing[i], &self.plausibility);
                    return Served {
                        traj,
                        model: "mixture",
                        expert: Some(plan.dominant),
                    };
                }
                let kind = match q.fallback.serving(q.lane_band(cw, job.lanes[i])) {
                    Kind::Network if !c.net_ok[i] => Kind::Cv,
                    k => k,
                };
                let mut traj = bufs.take();
                traj.extend_from_slice(&t[kind as usize]);
                Served {
                    traj,
                    model: kind.as_str(),
                    expert: None,
                }
            })
            .collect();
        self.spare.put_back(bufs);
        served
    }

    /// What a published tick leaves ([`Lesson`]), after the tick (timed by
    /// `deeptrack_learning_duration_seconds`, not in the tick's stages):
    /// scores the predictions whose horizons this tick observes (the mixture learns from them),
    /// lets the fallback decide, records this tick's predictions for scoring, and counts.
    /// Its trajectory buffers then go to the next tick ([`Pipeline::recycle`]).
    pub fn learn(&self, job: &TickJob, lesson: Lesson) {
        self.learn_holding(&mut lock(&self.quality), job, &lesson);
        self.recycle(lesson);
    }

    /// Gives a learned tick's trajectories (its experts' and the served ones) to the next tick's
    /// stages to fill again ([`Spare`]).
    pub fn recycle(&self, lesson: Lesson) {
        let experts = lesson.c.trajs.into_iter().flatten();
        self.spare
            .give(experts.chain(lesson.served.into_iter().map(|s| s.traj)));
    }

    /// [`Pipeline::learn`] with the scores already locked: the worker locks them before it
    /// publishes the tick, so a client that has seen a tick and then reads `/v1/quality` sees what
    /// that tick taught (a replay's live scores equal its own).
    pub fn learn_holding(&self, q: &mut Quality, job: &TickJob, lesson: &Lesson) {
        let t = Instant::now();
        self.score(q, job, &lesson.c, &lesson.served);
        if let Some(tally) = &lesson.tally {
            self.count_alerts(tally);
        }
        self.count(job, &lesson.c, &lesson.served);
        if let Some(m) = &self.metrics {
            m.learning_duration.observe(t.elapsed().as_secs_f64());
        }
    }

    fn score(&self, q: &mut Quality, job: &TickJob, c: &Candidates, served: &[Served]) {
        let n = job.ids.len();
        let truth: HashMap<u64, (f64, f64)> = (0..n)
            .filter(|&i| job.coasted_s.get(i).copied().unwrap_or(0.0) == 0.0)
            .map(|i| (job.serials[i], job.origins[i]))
            .collect();
        q.observe(job.g, &truth);
        for s in q.decide() {
            self.note_switch(&s);
        }
        if n > 0 {
            q.fallback.count_tick();
        }
        let entries: Vec<quality::Entry> = (0..n)
            .map(|i| quality::Entry {
                serial: job.serials[i],
                carriageway: job.carriageways.get(i).copied().unwrap_or(0),
                lane: job.lanes[i],
                speed_mps: c.speeds[i],
                trains: job.trains.get(i).copied().unwrap_or(false),
                origin: job.origins[i],
                trajs: std::array::from_fn(|m| match c.trajs[i].get(m) {
                    Some(t) => t.as_slice(),
                    None => served[i].traj.as_slice(),
                }),
            })
            .collect();
        q.record(job.g, &entries);
        let now = q.now_s;
        if let Err(e) = q.mixture.maybe_save(now) {
            tracing::warn!("mixture state not saved: {e:#}");
        }
        if let Some(m) = &self.metrics {
            for st in &q.fallback.states {
                m.fallback_active
                    .with_label_values(&[st.scope])
                    .set(i64::from(st.kind != Kind::Network));
            }
        }
    }

    /// The alerts of this tick's served trajectories: found, then raised, kept or cleared
    /// ([`crate::alerts`]), and what to count of them.
    pub fn raise(
        &self,
        job: &TickJob,
        c: &Candidates,
        served: &[Served],
        dt: f64,
    ) -> (Vec<Alert>, Option<Tally>) {
        let Some(alerts) = &self.alerts else {
            return (Vec::new(), None);
        };
        let mut a = lock(alerts);
        let subjects: Vec<Subject> = (0..served.len())
            .map(|i| Subject {
                id: &job.ids[i],
                carriageway: job.carriageways.get(i).copied().unwrap_or(0),
                lane: job.lanes[i],
                origin: job.origins[i],
                length: job
                    .lengths
                    .get(i)
                    .copied()
                    .flatten()
                    .unwrap_or(a.cfg.default_length_m),
                traj: match a.cfg.predictor {
                    AlertPredictor::Served => &served[i].traj,
                    AlertPredictor::Cv => &c.trajs[i][Kind::Cv as usize],
                },
                vy: c.states[i].vy,
                ay: c.states[i].ay,
                reversing: c.reversing[i],
            })
            .collect();
        let (mut found, skipped) = a.find(&subjects, dt);
        found.extend(job.wrong_way.iter().map(|(id, m)| detect::against(id, m)));
        let site = self.site.as_deref();
        let name = |cw: u16| {
            site.and_then(|s| s.carriageways.get(cw as usize))
                .map(|c| c.name.clone())
        };
        let (out, mut tally) = a.update(job.t0, found, name);
        tally.pairs_skipped = skipped;
        (out, Some(tally))
    }

    fn count_alerts(&self, t: &Tally) {
        let Some(m) = self.metrics.as_ref().map(|m| &m.alerts) else {
            return;
        };
        for k in &t.raised {
            m.raised.with_label_values(&[k.as_str()]).inc();
        }
        for (k, lead) in &t.events {
            let alerted = if lead.is_some() { "yes" } else { "no" };
            m.events.with_label_values(&[k.as_str(), alerted]).inc();
            if let Some(l) = lead {
                m.lead_time.with_label_values(&[k.as_str()]).observe(*l);
            }
        }
        for k in crate::alerts::Kind::ALL {
            m.active
                .with_label_values(&[k.as_str()])
                .set(t.active[k as usize]);
        }
        m.dropped.inc_by(t.dropped);
        m.pairs_skipped.inc_by(t.pairs_skipped);
    }

    fn note_switch(&self, s: &quality::fallback::Switch) {
        tracing::warn!(
            scope = s.scope,
            from = s.from.as_str(),
            to = s.to.as_str(),
            ratio = s.ratio,
            n = s.n,
            "fallback: {} now served by {} (network / kinematic windowed error ratio {:.3})",
            s.scope,
            s.to.as_str(),
            s.ratio
        );
        if let Some(m) = &self.metrics {
            let to = if s.to == Kind::Network {
                "network"
            } else {
                "kinematic"
            };
            m.fallback_switches.with_label_values(&[s.scope, to]).inc();
        }
    }

    /// The tick's counters: clamps, served models, coasted vehicles, sample ages.
    fn count(&self, job: &TickJob, c: &Candidates, served: &[Served]) {
        let Some(m) = &self.metrics else { return };
        for (b, n) in c.clamps.iter().enumerate() {
            if *n > 0 {
                m.plausibility_clamps
                    .with_label_values(&[Violations::LABELS[b]])
                    .inc_by(*n);
            }
        }
        for k in ["network", "cv", "decay", "mixture"] {
            let n = served.iter().filter(|s| s.model == k).count() as u64;
            if n > 0 {
                m.served_predictions.with_label_values(&[k]).inc_by(n);
            }
        }
        let coasted = job.coasted_s.iter().filter(|&&c| c > 0.0).count() as u64;
        m.coasted_predictions.inc_by(coasted);
        for a in &job.sample_age_s {
            m.sample_age.observe(*a);
        }
    }
}

/// Per vehicle: its kinematic state (once), the network's trajectory and the kinematic experts' (idm
/// behind the leader of its neighbour grid), each
/// clamped to what is physically plausible, widened by the coasting uncertainty of a vehicle
/// coasted through a dropout. A network trajectory that is not finite is replaced by cv's.
pub fn candidates(
    iface: &Interface,
    job: &TickJob,
    preds: &[Vec<Gaussian>],
    pl: &Pipeline,
) -> Candidates {
    let (dt, fut) = (iface.dt_s, iface.fut_len);
    let n = preds.len();
    let mut c = Candidates {
        trajs: Vec::with_capacity(n),
        net_ok: Vec::with_capacity(n),
        speeds: Vec::with_capacity(n),
        states: Vec::with_capacity(n),
        reversing: Vec::with_capacity(n),
        clamps: [0; Violations::LABELS.len()],
    };
    let sigmas = kinematic::sigmas(dt, fut, &pl.kinematic);
    let mut bufs = pl.spare.draw();
    for (i, steps) in preds.iter().enumerate() {
        let hist = &job.inputs[i].ego;
        let state = kinematic::State::of(hist, dt, &pl.kinematic);
        let rev = plausible::reversing(hist, dt, pl.plausibility.reverse_threshold_m);
        let on = |kind: Kind, mut buf: Vec<Pt>| {
            buf.extend(kinematic::points(kind, &state, dt, &sigmas, &pl.kinematic));
            buf
        };
        let mut net = bufs.take();
        net.extend(steps.iter().map(Pt::from));
        let cv = on(Kind::Cv, bufs.take());
        let mut behind = bufs.take();
        behind.extend_from_slice(&cv);
        let leader = idm::leader(&job.inputs[i], iface);
        let mut t = [
            net,
            cv,
            on(Kind::Decay, bufs.take()),
            idm::predict(behind, hist, leader, dt),
        ];
        let mut ok = true;
        for (k, traj) in t.iter_mut().enumerate() {
            let v = plausible::clamp(traj, dt, rev, &pl.plausibility);
            for (b, n) in c.clamps.iter_mut().enumerate() {
                *n += u64::from(v.has(1 << b));
            }
            ok &= !(k == 0 && v.has(Violations::NON_FINITE));
        }
        if !ok {
            let [net, cv, ..] = &mut t;
            net.clone_from(cv);
        }
        widen_coasted(&mut t, job.coasted_s.get(i).copied().unwrap_or(0.0), pl);
        c.speeds.push(state.speed());
        c.states.push(state);
        c.reversing.push(rev);
        c.net_ok.push(ok);
        c.trajs.push(t);
    }
    pl.spare.put_back(bufs);
    c
}

/// A vehicle coasted for `coast` s: its position at t0 is extrapolated, so every point is less
/// certain by `tracker.coast_sigma_mps` per second coasted.
fn widen_coasted(trajs: &mut [Vec<Pt>; EXPERTS], coast: f64, pl: &Pipeline) {
    if coast <= 0.0 {
        return;
    }
    let extra = pl.coast_sigma_mps * coast;
    for p in trajs.iter_mut().flatten() {
        p.sx = p.sx.hypot(extra);
        p.sy = p.sy.hypot(extra);
    }
}

/// The published tick: each vehicle's served trajectory in absolute road coordinates, and the
/// vehicles not predicted with their reasons.
pub fn publication(
    iface: &Interface,
    job: &TickJob,
    served: &[Served],
    site: Option<&Site>,
    alerts: Vec<Alert>,
) -> TickResult {
    let predictions = served
        .iter()
        .enumerate()
        .map(|(i, sv)| {
            let (ox, oy) = job.origins[i];
            let cw = job.carriageways.get(i).copied().unwrap_or(0);
            let on_map = |x: f64, y: f64, g: &Pt| site.map(|s| map_point(s, cw, x, y, g));
            Prediction {
                id: job.ids[i].clone(),
                t0: job.t0,
                x0: ox,
                y0: oy,
                carriageway: site.map(|s| s.carriageways[cw as usize].name.clone()),
                map0: on_map(ox, oy, &Pt::default()),
                points: sv
                    .traj
                    .iter()
                    .enumerate()
                    .map(|(k, g)| Point {
                        t: job.t0 + (k + 1) as f64 * iface.dt_s,
                        x: ox + g.x,
                        y: oy + g.y,
                        sigma_x: g.sx,
                        sigma_y: g.sy,
                        rho: g.rho,
                        map: on_map(ox + g.x, oy + g.y, g),
                    })
                    .collect(),
                model: sv.model.into(),
                expert: sv.expert.map(|k| k.as_str().into()),
                coasted_s: job.coasted_s.get(i).copied().unwrap_or(0.0),
            }
        })
        .collect();
    TickResult {
        tick: job.g,
        t0: job.t0,
        model: iface.model_version.clone(),
        tracked: job.tracked,
        predictions,
        not_predicted: job
            .skipped
            .iter()
            .map(|(id, s)| NotPredicted {
                id: id.clone(),
                reason: s.as_str().into(),
            })
            .collect(),
        alerts,
    }
}

/// A point on the site map, rounded to the millimetre (lat/lon to 1e-8 degree, about a millimetre;
/// rho to 1e-4): a tenth of the model's best error, and a third less text to publish.
fn map_point(site: &Site, cw: u16, x: f64, y: f64, g: &Pt) -> MapPoint {
    let w = site.world(cw, x, y, (g.sx, g.sy, g.rho));
    let mm = |v: f64| round_to(v, 3);
    MapPoint {
        e: mm(w.e),
        n: mm(w.n),
        sigma_e: mm(w.sigma_e).max(1e-3),
        sigma_n: mm(w.sigma_n).max(1e-3),
        rho: round_to(w.rho, 4),
        lat: w.lat_lon.map(|l| round_to(l.0, 8)),
        lon: w.lat_lon.map(|l| round_to(l.1, 8)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::tests_support::iface;

    /// A job of `n` synthetic vehicles (5 s of 10 Hz updates) and a network output per vehicle
    /// that goes straight ahead at 20 m/s.
    fn job(n: usize) -> (TickJob, Vec<Vec<Gaussian>>) {
        let (mut sc, g) = crate::synth::loaded_scene(n, &iface());
        let job = sc.snapshot(g);
        let preds = job
            .inputs
            .iter()
            .map(|_| {
                (1..=25)
                    .map(|k| Gaussian {
                        mu_x: 0.0,
                        mu_y: 4.0 * k as f32,
                        sigma_x: 0.5,
                        sigma_y: 1.0,
                        rho: 0.0,
                    })
                    .collect()
            })
            .collect();
        (job, preds)
    }

    fn pipeline() -> Pipeline {
        Pipeline::new(&Config::default(), &iface(), None, None)
    }

    #[test]
    fn a_network_trajectory_that_is_not_finite_is_replaced_by_cv() {
        let (job, mut preds) = job(6);
        assert_eq!(job.ids.len(), 6, "{:?}", job.skipped);
        preds[2][7].mu_y = f32::NAN;
        let pl = pipeline();
        let c = candidates(&iface(), &job, &preds, &pl);
        assert_eq!(c.net_ok, [true, true, false, true, true, true]);
        assert_eq!(c.trajs[2][0], c.trajs[2][1], "cv stands in");
        assert_eq!(c.clamps[5], 1, "one non_finite clamp");
        // the kinematic state is the history's: 12 + 3 lane + k % 7 / 2 m/s (synth)
        let want = 12.0 + 3.0 * 3.0 + 2.0 * 0.5;
        assert!((c.speeds[2] - want).abs() < 0.2, "{}", c.speeds[2]);
        // the fallback path serves cv for it; the mixture's network row is cv's too
        let mut fallback = Config::default();
        fallback.mixture.enabled = false;
        let fb = Pipeline::new(&fallback, &iface(), None, None);
        assert_eq!(
            fb.choose(&job, &c, 0.2)[2].model,
            "cv",
            "served cv, not the network"
        );
        let mixed = &pl.choose(&job, &c, 0.2)[2];
        assert_eq!(mixed.model, "mixture");
        assert!(mixed
            .traj
            .iter()
            .all(|p| p.x.is_finite() && p.y.is_finite()));
    }

    #[test]
    fn coasted_vehicles_are_less_certain_and_published_in_road_coordinates() {
        let (mut job, preds) = job(2);
        job.coasted_s[1] = 1.0;
        let pl = pipeline();
        let c = candidates(&iface(), &job, &preds, &pl);
        let (a, b) = (&c.trajs[0][0][0], &c.trajs[1][0][0]);
        let extra = pl.coast_sigma_mps;
        assert!((b.sx - a.sx.hypot(extra)).abs() < 1e-9 && (b.sy - a.sy.hypot(extra)).abs() < 1e-9);
        let served = |i: usize, k: Kind| Served {
            traj: c.trajs[i][k as usize].clone(),
            model: k.as_str(),
            expert: None,
        };
        let t = publication(
            &iface(),
            &job,
            &[served(0, Kind::Network), served(1, Kind::Decay)],
            None,
            Vec::new(),
        );
        let p = &t.predictions[0];
        assert_eq!(
            (p.model.as_str(), t.predictions[1].model.as_str()),
            ("network", "decay")
        );
        assert!(
            (p.points[4].t - (job.t0 + 1.0)).abs() < 1e-9,
            "step 5 is 1 s ahead"
        );
        assert!(
            (p.points[4].y - (p.y0 + 20.0)).abs() < 1e-4,
            "absolute, not relative"
        );
        assert_eq!(t.predictions[1].coasted_s, 1.0);
        assert_eq!(t.tracked, job.tracked);
    }
}
