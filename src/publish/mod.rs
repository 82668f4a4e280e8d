//! The inference worker and the publication of predictions (what a tick computes after its
//! snapshot is [`crate::pipeline`]).
//!
//! Tick jobs come in order over a bounded channel; a dedicated OS thread runs the model (tract is
//! CPU-bound and must not block the async executor), then stores the tick as the latest result and
//! broadcasts it to every stream client; its first reader serializes it, once, off the tick's
//! path. Then, before the next job, the thread learns from the published tick
//! ([`crate::pipeline::Pipeline::learn`]). The broadcast channel is bounded: a slow client lags and loses messages (counted) instead
//! of delaying the tick.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bytes::Bytes;
use tokio::sync::{broadcast, mpsc};

use crate::grid::Skip;
use crate::metrics::{Metrics, Stage};
use crate::model::Model;
use crate::scene::TickJob;
use crate::view::Published;

pub use crate::api::{NotPredicted, Point, Prediction, TickResult};
use crate::pipeline::{run_job, Pipeline};

/// The latest tick, as published (its text is shared by every `GET /v1/predictions`, built by
/// the first: a reader that does not read holds a reference count, not a copy) and a per-vehicle
/// index into it.
pub struct Latest {
    pub published: Arc<Published>,
    /// The tick as GeoJSON, made by the first reader that asks (None: no lon/lat to give).
    pub geojson: Arc<std::sync::OnceLock<Option<Bytes>>>,
    pub index: HashMap<String, usize>,
    pub skipped: HashMap<String, Skip>,
    /// From the tick's snapshot to its publication (None before the first tick).
    pub duration_s: Option<f64>,
}

impl Default for Latest {
    fn default() -> Latest {
        Latest {
            published: Arc::new(Published::new(Arc::new(TickResult::default()))),
            geojson: Default::default(),
            index: HashMap::new(),
            skipped: HashMap::new(),
            duration_s: None,
        }
    }
}

impl Latest {
    /// A tick's result as the latest, indexed by vehicle (serialized by its first reader, off
    /// the tick).
    fn of(result: TickResult, job: &TickJob, metrics: &Metrics) -> Latest {
        let index = result
            .predictions
            .iter()
            .enumerate()
            .map(|(i, p)| (p.id.clone(), i))
            .collect();
        Latest {
            published: Arc::new(Published::measured(
                Arc::new(result),
                metrics.ws_message_bytes.clone(),
            )),
            geojson: Default::default(),
            index,
            skipped: job.skipped.iter().cloned().collect(),
            duration_s: Some(job.started.elapsed().as_secs_f64()),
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
                metrics.stage(Stage::Snapshot, job.snapshot_s);
                let queued = job.started.elapsed().as_secs_f64() - job.snapshot_s;
                metrics.stage(Stage::Queue, queued.max(0.0));
                health.set_busy(true);
                let result = run_job(&model, &job, &pipeline);
                let t_store = Instant::now();
                let (result, lesson) = match result {
                    Ok(r) => r,
                    Err(e) => {
                        health.set_busy(false);
                        tracing::error!(tick = job.g, error = %e, "inference failed; tick dropped");
                        continue;
                    }
                };
                if !job.inputs.is_empty() {
                    metrics
                        .inference_batch_size
                        .observe(job.inputs.len() as f64);
                }
                metrics.predictions.inc_by(result.predictions.len() as u64);
                let next = Latest::of(result, &job, &metrics);
                let published = next.published.clone();
                // held until the learning is done: a reader of the scores who has seen this
                // tick sees what it taught
                let mut scores = crate::sync::lock(&pipeline.quality);
                let old = std::mem::replace(&mut *crate::sync::lock(&latest), next);
                // The tick is published: to `GET` readers now, to stream readers by the send. Its
                // first stream reader then serializes it, and on a one-core box the scheduler may
                // run that reader at once, inside `send`: the reader's time, not the tick's, so the
                // tick ends here.
                let now = Instant::now();
                // no receivers is fine: nobody is streaming
                let _ = stream.send(published);
                drop(old);
                for a in &job.arrivals {
                    metrics
                        .update_to_prediction
                        .observe(now.duration_since(*a).as_secs_f64());
                }
                metrics.stage(Stage::Store, now.duration_since(t_store).as_secs_f64());
                metrics
                    .tick_duration
                    .observe(now.duration_since(job.started).as_secs_f64());
                // published: what the tick leaves to learn waits for nobody now
                pipeline.learn_holding(&mut scores, &job, &lesson);
                drop(scores);
                pipeline.recycle(lesson);
                pipeline.inputs.give(job.inputs);
                health.set_busy(false);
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
