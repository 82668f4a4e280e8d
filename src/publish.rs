//! The inference worker and the publication of predictions.
//!
//! Tick jobs come in order over a bounded channel; a dedicated OS thread runs the model (tract is
//! CPU-bound and must not block the async executor), then stores the tick as the latest result and
//! broadcasts it, serialized once, to every stream client. The broadcast channel is bounded: a slow
//! client lags and loses messages (counted) instead of delaying the tick.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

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
    stream: broadcast::Sender<Arc<str>>,
    metrics: Arc<Metrics>,
) -> std::thread::JoinHandle<()> {
    std::thread::Builder::new()
        .name("inference".into())
        .spawn(move || {
            while let Some(job) = jobs.blocking_recv() {
                let t_inf = Instant::now();
                let result = match run_job(&model, &job) {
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
                let text: Arc<str> = serde_json::to_string(&result).expect("serializable").into();
                let index = result
                    .predictions
                    .iter()
                    .enumerate()
                    .map(|(i, p)| (p.id.clone(), i))
                    .collect();
                let skipped = job.skipped.iter().cloned().collect();
                {
                    let mut l = latest.lock().unwrap();
                    *l = Latest {
                        tick: Arc::new(result),
                        index,
                        skipped,
                    };
                }
                // no receivers is fine: nobody is streaming
                let _ = stream.send(text);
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
