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

use axum::extract::ws::Utf8Bytes;

use serde::Serialize;
use tokio::sync::{broadcast, mpsc};

use crate::grid::Skip;
use crate::metrics::Metrics;
use crate::model::Model;
use crate::scene::TickJob;

/// One predicted point in the road frame.
#[derive(Debug, Clone, Serialize, serde::Deserialize, PartialEq)]
pub struct Point {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub sigma_x: f64,
    pub sigma_y: f64,
    pub rho: f64,
}

/// A vehicle's prediction at one tick.
#[derive(Debug, Clone, Serialize, serde::Deserialize, PartialEq)]
pub struct Prediction {
    pub id: String,
    pub t0: f64,
    /// Position at t0 (interpolated), road frame.
    pub x0: f64,
    pub y0: f64,
    pub points: Vec<Point>,
}

/// A vehicle tracked at a tick but not predicted, and why.
#[derive(Debug, Clone, Serialize, serde::Deserialize, PartialEq)]
pub struct NotPredicted {
    pub id: String,
    pub reason: String,
}

/// Everything published for one tick.
#[derive(Debug, Clone, Serialize, serde::Deserialize, Default)]
pub struct TickResult {
    pub tick: i64,
    pub t0: f64,
    pub model: String,
    pub tracked: usize,
    pub predictions: Vec<Prediction>,
    pub not_predicted: Vec<NotPredicted>,
}

/// The latest tick and a per-vehicle index into it.
#[derive(Default)]
pub struct Latest {
    pub tick: Arc<TickResult>,
    pub index: HashMap<String, usize>,
    pub skipped: HashMap<String, Skip>,
}

pub type Shared<T> = Arc<Mutex<T>>;

/// One tick as the stream sends it: serialized once, shared by every client (a clone is a reference
/// count, not a copy of megabytes); filtered subscriptions read `tick`.
#[derive(Debug)]
pub struct Published {
    pub tick: Arc<TickResult>,
    pub text: Utf8Bytes,
}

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

/// Runs the model for one job and builds the published result.
pub fn run_job(model: &Model, job: &TickJob) -> anyhow::Result<TickResult> {
    let preds = model.predict(&job.inputs)?;
    let dt = model.iface.dt_s;
    let predictions = job
        .ids
        .iter()
        .zip(&job.origins)
        .zip(preds)
        .map(|((id, &(ox, oy)), steps)| Prediction {
            id: id.clone(),
            t0: job.t0,
            x0: ox,
            y0: oy,
            points: steps
                .iter()
                .enumerate()
                .map(|(k, g)| Point {
                    t: job.t0 + (k + 1) as f64 * dt,
                    x: ox + g.mu_x as f64,
                    y: oy + g.mu_y as f64,
                    sigma_x: g.sigma_x as f64,
                    sigma_y: g.sigma_y as f64,
                    rho: g.rho as f64,
                })
                .collect(),
        })
        .collect();
    Ok(TickResult {
        tick: job.g,
        t0: job.t0,
        model: model.iface.model_version.clone(),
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
    })
}

/// Spawns the inference thread. It ends when every job sender is dropped.
pub fn spawn_worker(
    model: Arc<Model>,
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
                let result = run_job(&model, &job);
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
                let text = serde_json::to_string(&result).expect("serializable");
                metrics.ws_message_bytes.observe(text.len() as f64);
                let index = result
                    .predictions
                    .iter()
                    .enumerate()
                    .map(|(i, p)| (p.id.clone(), i))
                    .collect();
                let skipped = job.skipped.iter().cloned().collect();
                let tick = Arc::new(result);
                {
                    let mut l = latest.lock().unwrap_or_else(|p| p.into_inner());
                    *l = Latest {
                        tick: tick.clone(),
                        index,
                        skipped,
                    };
                }
                // no receivers is fine: nobody is streaming
                let _ = stream.send(Arc::new(Published {
                    tick,
                    text: text.into(),
                }));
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
