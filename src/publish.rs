//! The inference worker and the publication of predictions.
//!
//! Tick jobs come in order over a bounded channel; a dedicated OS thread runs the model (tract is
//! CPU-bound and must not block the async executor), then stores the tick as the latest result and
//! broadcasts it, serialized once, to every stream client. The broadcast channel is bounded: a slow
//! client lags and loses messages (counted) instead of delaying the tick.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bytes::Bytes;
use tokio::sync::{broadcast, mpsc};

use crate::config::{Config, KinematicConfig, PlausibilityConfig};
use crate::grid::Skip;
use crate::kinematic::{self, Kind, Pt};
use crate::metrics::Metrics;
use crate::model::{Interface, Model};
use crate::plausible::{self, Violations};
use crate::quality::{self, Quality};
use crate::scene::TickJob;
use crate::view::Published;

pub use crate::api::{NotPredicted, Point, Prediction, TickResult};

/// The latest tick, its text (shared by every `GET /v1/predictions`: a reader that does not read
/// holds a reference count, not a copy) and a per-vehicle index into it.
pub struct Latest {
    pub tick: Arc<TickResult>,
    pub text: Bytes,
    pub index: HashMap<String, usize>,
    pub skipped: HashMap<String, Skip>,
}

impl Default for Latest {
    fn default() -> Latest {
        let tick = Arc::new(TickResult::default());
        Latest {
            text: serde_json::to_vec(&*tick).expect("serializable").into(),
            tick,
            index: HashMap::new(),
            skipped: HashMap::new(),
        }
    }
}

pub type Shared<T> = Arc<Mutex<T>>;

/// The inference worker's heartbeat, read by `/readyz` and `/healthz`.
#[derive(Debug)]
pub struct Health {
    origin: Instant,
    alive: AtomicBool,
    /// ms since `origin` + 1 when the job in hand started; 0 when idle.
    busy_since: AtomicU64,
    /// ms since `origin` + 1 when the worker was first seen not ready; 0 while ready.
    unready_since: AtomicU64,
}

impl Default for Health {
    fn default() -> Self {
        Health {
            origin: Instant::now(),
            alive: AtomicBool::new(true),
            busy_since: AtomicU64::new(0),
            unready_since: AtomicU64::new(0),
        }
    }
}

impl Health {
    fn now_ms(&self) -> u64 {
        self.origin.elapsed().as_millis() as u64 + 1
    }

    pub fn set_busy(&self, busy: bool) {
        let v = if busy { self.now_ms() } else { 0 };
        self.busy_since.store(v, Ordering::SeqCst);
    }

    pub fn set_dead(&self) {
        self.alive.store(false, Ordering::SeqCst);
    }

    /// The worker runs and no job has held it for longer than `stall`.
    pub fn worker_ok(&self, stall: Duration) -> bool {
        let since = self.busy_since.load(Ordering::SeqCst);
        let stuck = since != 0 && self.now_ms().saturating_sub(since) > stall.as_millis() as u64;
        self.alive.load(Ordering::SeqCst) && !stuck
    }

    /// Readiness, remembering since when it is lost; returns (ready, seconds not ready).
    pub fn observe(&self, stall: Duration) -> (bool, f64) {
        if self.worker_ok(stall) {
            self.unready_since.store(0, Ordering::SeqCst);
            return (true, 0.0);
        }
        let now = self.now_ms();
        let _ = self
            .unready_since
            .compare_exchange(0, now, Ordering::SeqCst, Ordering::SeqCst);
        let since = self.unready_since.load(Ordering::SeqCst);
        (false, now.saturating_sub(since) as f64 / 1000.0)
    }
}

/// Clears `alive` when the worker thread ends, also by a panic.
struct AliveGuard(Arc<Health>);
impl Drop for AliveGuard {
    fn drop(&mut self) {
        self.0.set_dead();
    }
}

/// What turns the network's outputs into served predictions: the kinematic baselines, the
/// plausibility clamps, live scoring and the fallback decision.
pub struct Pipeline {
    pub kinematic: KinematicConfig,
    pub plausibility: PlausibilityConfig,
    pub coast_sigma_mps: f64,
    pub quality: Arc<Mutex<Quality>>,
    pub metrics: Option<Arc<Metrics>>,
}

impl Pipeline {
    pub fn new(cfg: &Config, iface: &Interface, metrics: Option<Arc<Metrics>>) -> Pipeline {
        let registry = metrics
            .as_ref()
            .map_or_else(prometheus::Registry::new, |m| m.registry.clone());
        Pipeline {
            kinematic: cfg.kinematic.clone(),
            plausibility: cfg.plausibility.clone(),
            coast_sigma_mps: cfg.tracker.coast_sigma_mps,
            quality: Arc::new(Mutex::new(Quality::new(cfg, iface.dt_s, &registry))),
            metrics,
        }
    }
}

/// Runs the model for one job, scores what is due, decides the fallback and builds the published
/// result.
pub fn run_job(model: &Model, job: &TickJob, pl: &Pipeline) -> anyhow::Result<TickResult> {
    let preds = model.predict(&job.inputs)?;
    Ok(serve(&model.iface, job, &preds, pl))
}

/// Everything of a tick after inference: kinematic baselines, plausibility clamps, live scoring, the
/// fallback decision and the published result (`bench_infer` times it on its own).
pub fn serve(
    iface: &Interface,
    job: &TickJob,
    preds: &[Vec<crate::model::Gaussian>],
    pl: &Pipeline,
) -> TickResult {
    let dt = iface.dt_s;
    let fut = iface.fut_len;
    let n = job.ids.len();
    let mut trajs: Vec<[Vec<Pt>; 3]> = Vec::with_capacity(n);
    let mut net_ok = Vec::with_capacity(n);
    let mut speeds = Vec::with_capacity(n);
    let mut clamps = [0u64; Violations::LABELS.len()];
    for (i, steps) in preds.iter().enumerate() {
        let hist = &job.inputs[i].ego;
        let rev = plausible::reversing(hist, dt, pl.plausibility.reverse_threshold_m);
        let mut net: Vec<Pt> = steps
            .iter()
            .map(|g| Pt {
                x: g.mu_x as f64,
                y: g.mu_y as f64,
                sx: g.sigma_x as f64,
                sy: g.sigma_y as f64,
                rho: g.rho as f64,
            })
            .collect();
        let mut cv = kinematic::predict(Kind::Cv, hist, dt, fut, &pl.kinematic);
        let mut dc = kinematic::predict(Kind::Decay, hist, dt, fut, &pl.kinematic);
        let mut ok = true;
        for (k, t) in [&mut net, &mut cv, &mut dc].into_iter().enumerate() {
            let v = plausible::clamp(t, dt, rev, &pl.plausibility);
            for (b, c) in clamps.iter_mut().enumerate() {
                *c += u64::from(v.has(1 << b));
            }
            if k == 0 && v.has(Violations::NON_FINITE) {
                ok = false;
            }
        }
        if !ok {
            net.clone_from(&cv);
        }
        let coast = job.coasted_s.get(i).copied().unwrap_or(0.0);
        if coast > 0.0 {
            let extra = pl.coast_sigma_mps * coast;
            for t in [&mut net, &mut cv, &mut dc] {
                for p in t.iter_mut() {
                    p.sx = p.sx.hypot(extra);
                    p.sy = p.sy.hypot(extra);
                }
            }
        }
        let (vx, vy) = kinematic::velocity(hist, dt);
        speeds.push(vx.hypot(vy));
        net_ok.push(ok);
        trajs.push([net, cv, dc]);
    }
    // live scoring of what this tick observes, then the decision this tick is served by
    let served: Vec<Kind> = {
        let mut q = crate::sync::lock(&pl.quality);
        let truth: HashMap<u64, (f64, f64)> = (0..n)
            .filter(|&i| job.coasted_s.get(i).copied().unwrap_or(0.0) == 0.0)
            .map(|i| (job.serials[i], job.origins[i]))
            .collect();
        q.observe(job.g, &truth);
        for s in q.decide() {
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
            if let Some(m) = &pl.metrics {
                m.fallback_switches
                    .with_label_values(&[
                        s.scope,
                        if s.to == Kind::Network {
                            "network"
                        } else {
                            "kinematic"
                        },
                    ])
                    .inc();
            }
        }
        if n > 0 {
            q.fallback.count_tick();
        }
        let served: Vec<Kind> = (0..n)
            .map(|i| {
                let k = q.fallback.serving(q.lane_band(job.lanes[i]));
                if k == Kind::Network && !net_ok[i] {
                    Kind::Cv
                } else {
                    k
                }
            })
            .collect();
        let entries: Vec<quality::Entry> = (0..n)
            .map(|i| quality::Entry {
                serial: job.serials[i],
                lane: job.lanes[i],
                speed_mps: speeds[i],
                served: served[i],
                origin: job.origins[i],
                trajs: [&trajs[i][0], &trajs[i][1], &trajs[i][2]],
            })
            .collect();
        q.record(job.g, &entries);
        if let Some(m) = &pl.metrics {
            for st in &q.fallback.states {
                m.fallback_active
                    .with_label_values(&[st.scope])
                    .set(i64::from(st.kind != Kind::Network));
            }
        }
        served
    };
    if let Some(m) = &pl.metrics {
        for (b, c) in clamps.iter().enumerate() {
            if *c > 0 {
                m.plausibility_clamps
                    .with_label_values(&[Violations::LABELS[b]])
                    .inc_by(*c);
            }
        }
        for k in Kind::ALL {
            let c = served.iter().filter(|&&s| s == k).count() as u64;
            if c > 0 {
                m.served_predictions
                    .with_label_values(&[k.as_str()])
                    .inc_by(c);
            }
        }
        let coasted = job.coasted_s.iter().filter(|&&c| c > 0.0).count() as u64;
        m.coasted_predictions.inc_by(coasted);
        for a in &job.sample_age_s {
            m.sample_age.observe(*a);
        }
    }
    let predictions = (0..n)
        .map(|i| {
            let (ox, oy) = job.origins[i];
            let kind = served[i];
            Prediction {
                id: job.ids[i].clone(),
                t0: job.t0,
                x0: ox,
                y0: oy,
                points: trajs[i][kind as usize]
                    .iter()
                    .enumerate()
                    .map(|(k, g)| Point {
                        t: job.t0 + (k + 1) as f64 * dt,
                        x: ox + g.x,
                        y: oy + g.y,
                        sigma_x: g.sx,
                        sigma_y: g.sy,
                        rho: g.rho,
                    })
                    .collect(),
                model: kind.as_str().into(),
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
    }
}

/// Spawns the inference thread. It ends when every job sender is dropped.
pub fn spawn_worker(
    model: Arc<Model>,
    pipeline: Pipeline,
    mut jobs: mpsc::Receiver<TickJob>,
    latest: Shared<Latest>,
    stream: broadcast::Sender<Arc<Published>>,
    metrics: Arc<Metrics>,
    health: Arc<Health>,
) -> std::thread::JoinHandle<()> {
    std::thread::Builder::new()
        .name("inference".into())
        .spawn(move || {
            let _alive = AliveGuard(health.clone());
            while let Some(job) = jobs.blocking_recv() {
                let t_inf = Instant::now();
                health.set_busy(true);
                let result = run_job(&model, &job, &pipeline);
                health.set_busy(false);
                let result = match result {
                    Ok(r) => r,
                    Err(e) => {
                        tracing::error!(tick = job.g, error = %e, "inference failed; tick dropped");
                        continue;
                    }
                };
                if !job.inputs.is_empty() {
                    metrics
                        .inference_duration
                        .observe(t_inf.elapsed().as_secs_f64());
                    metrics
                        .inference_batch_size
                        .observe(job.inputs.len() as f64);
                }
                metrics.predictions.inc_by(result.predictions.len() as u64);
                let index = result
                    .predictions
                    .iter()
                    .enumerate()
                    .map(|(i, p)| (p.id.clone(), i))
                    .collect();
                let skipped = job.skipped.iter().cloned().collect();
                let published = Arc::new(Published::new(Arc::new(result)));
                metrics
                    .ws_message_bytes
                    .observe(published.text.len() as f64);
                {
                    let mut l = crate::sync::lock(&latest);
                    *l = Latest {
                        tick: published.tick.clone(),
                        text: published.text.clone(),
                        index,
                        skipped,
                    };
                }
                // no receivers is fine: nobody is streaming
                let _ = stream.send(published);
                let now = Instant::now();
                for a in &job.arrivals {
                    metrics
                        .update_to_prediction
                        .observe(now.duration_since(*a).as_secs_f64());
                }
                metrics
                    .tick_duration
                    .observe(now.duration_since(job.started).as_secs_f64());
            }
        })
        .expect("spawning the inference thread")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn health_follows_the_worker() {
        let h = Health::default();
        let stall = Duration::from_millis(20);
        assert_eq!(h.observe(stall), (true, 0.0));
        h.set_busy(true);
        assert!(h.worker_ok(stall), "a job just started");
        std::thread::sleep(Duration::from_millis(40));
        assert!(!h.worker_ok(stall), "one job held it past the stall limit");
        let (ready, _) = h.observe(stall);
        assert!(!ready);
        std::thread::sleep(Duration::from_millis(30));
        let (_, for_s) = h.observe(stall);
        assert!(for_s >= 0.025, "unready for {for_s} s");
        h.set_busy(false);
        assert_eq!(h.observe(stall), (true, 0.0), "recovered");
        h.set_dead();
        assert!(!h.worker_ok(stall));
    }

    #[test]
    fn a_panicking_worker_is_marked_dead() {
        let h = Arc::new(Health::default());
        let h2 = h.clone();
        let _ = std::thread::spawn(move || {
            let _alive = AliveGuard(h2);
            panic!("inference blew up");
        })
        .join();
        assert!(!h.worker_ok(Duration::from_secs(10)));
    }
}
