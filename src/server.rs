//! Start-up: load the model, check it against the config, wire the worker, serve until shutdown.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};

use anyhow::{ensure, Context, Result};
use tokio::net::TcpListener;
use tokio::sync::{broadcast, mpsc};

use crate::http::routes::{self as api, AppState};
use crate::config::Config;
use crate::metrics::Metrics;
use crate::model::{Interface, Model};
use crate::publish::{self, Latest};

/// Tick jobs waiting for the inference worker; when full, ingest waits (backpressure).
const JOB_QUEUE: usize = 8;

/// Refuses a config whose timing disagrees with the model's interface.
pub fn check_compatible(cfg: &Config, iface: &Interface) -> Result<()> {
    ensure!(
        (cfg.scene.tick_period_s - iface.dt_s).abs() < 1e-9,
        "scene.tick_period_s = {} s but the model samples every {} s",
        cfg.scene.tick_period_s,
        iface.dt_s
    );
    ensure!(
        (cfg.scene.history_s - iface.history_s()).abs() < 1e-9,
        "scene.history_s = {} s but the model reads {} s of history",
        cfg.scene.history_s,
        iface.history_s()
    );
    Ok(())
}

/// A running daemon (for tests and `main`).
pub struct Running {
    pub addr: SocketAddr,
    pub state: Arc<AppState>,
    pub handle: tokio::task::JoinHandle<Result<()>>,
}

/// Loads the model, binds the listener and serves in a task until `shutdown` resolves.
pub async fn start(
    cfg: Config,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<Running> {
    cfg.validate()?;
    let t = std::time::Instant::now();
    let path = cfg.model.clone();
    let buckets = cfg.inference.batch_buckets.clone();
    let split = cfg.inference.occupied_slots_only;
    let model = tokio::task::spawn_blocking(move || {
        Model::load(&path, &buckets).map(|m| if split { m } else { m.dense_only() })
    })
    .await??;
    check_compatible(&cfg, &model.iface)?;
    tracing::info!(model = %cfg.model.display(), version = %model.iface.model_version,
        load_s = t.elapsed().as_secs_f64(), buckets = ?cfg.inference.batch_buckets,
        occupied_slots_only = model.is_split(), scene_level = model.is_scene_level(), "model loaded");
    let metrics = Arc::new(Metrics::new(&model.iface.model_version));
    let (jobs_tx, jobs_rx) = mpsc::channel(JOB_QUEUE);
    let (stream_tx, _) = broadcast::channel(cfg.limits.ws_client_queue);
    let latest = Arc::new(Mutex::new(Latest::default()));
    let iface = model.iface.clone();
    let listener = TcpListener::bind(&cfg.listen)
        .await
        .with_context(|| format!("binding {}", cfg.listen))?;
    let addr = listener.local_addr()?;
    let state = api::new_state(
        cfg,
        iface,
        jobs_tx,
        latest.clone(),
        stream_tx.clone(),
        metrics.clone(),
    );
    let _worker = publish::spawn_worker(Arc::new(model), jobs_rx, latest, stream_tx, metrics);
    state.ready.store(true, Ordering::SeqCst);
    let clock = tokio::spawn(api::quiet_clock(state.clone()));
    let app = api::router(state.clone());
    tracing::info!(%addr, "serving");
    let handle = tokio::spawn(async move {
        let r = axum::serve(listener, app)
            .with_graceful_shutdown(shutdown)
            .await;
        clock.abort();
        r.context("server")
    });
    Ok(Running {
        addr,
        state,
        handle,
    })
}

/// Resolves on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        if let Ok(mut s) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        {
            s.recv().await;
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
    tracing::info!("shutting down");
}
