//! Start-up: bind, load the model, check it against the config, wire the worker, serve until shutdown.
//!
//! The port is bound *before* the model loads (seconds), so a port in use is reported at once.
//! Without any token the daemon serves loopback only, whatever `listen` says, and logs so: an open
//! roadside network must never reach an unauthenticated ingest.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{ensure, Context, Result};
use tokio::net::TcpListener;
use tokio::sync::{broadcast, mpsc, watch};

use crate::config::Config;
use crate::http::auth::Auth;
use crate::http::conn::{self, ConnConfig, Table};
use crate::http::routes::{self as api, AppState, Parts};
use crate::http::tls::Tls;
use crate::metrics::Metrics;
use crate::model::{Interface, Model};
use crate::publish::{self, Health, Latest};

/// Tick jobs waiting for the inference worker; when full, ingest waits (backpressure).
const JOB_QUEUE: usize = 8;
/// File descriptors kept free of connections (model files, logs, WebSockets beyond the table).
const FD_HEADROOM: u64 = 128;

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
    pub connections: Arc<Table>,
    pub handle: tokio::task::JoinHandle<Result<()>>,
}

/// Why a daemon that must have tokens (`auth.require_tokens`, set in the container image) does not
/// start, and how to give it some.
pub const NO_TOKENS: &str = "no auth token configured, and auth.require_tokens is set (the container \
image sets it: a daemon without tokens would serve loopback only, unreachable from outside the \
container). Pass tokens (roles: ingest, clock, read, metrics), inline:
  docker run -p 8080:8080 -e DEEPTRACK_AUTH_TOKENS='tracker:ingest+clock:SECRET1;tmc:read:SECRET2' deeptrack
or as a mounted file (deploy/tokens.example.toml):
  docker run -p 8080:8080 -v $PWD/tokens.toml:/run/secrets/deeptrack_tokens:ro \
    -e DEEPTRACK_AUTH_TOKENS_FILE=/run/secrets/deeptrack_tokens deeptrack
(secrets: openssl rand -hex 24). To serve loopback only without tokens, set DEEPTRACK_AUTH_REQUIRE_TOKENS=false.";

/// The address to bind: `listen`, or its loopback twin when no token is configured (one rule, used
/// by the start and by `deeptrack check-config`).
pub fn effective_addr(addr: SocketAddr, authenticated: bool) -> SocketAddr {
    if authenticated || addr.ip().is_loopback() {
        return addr;
    }
    if addr.is_ipv6() {
        SocketAddr::from((std::net::Ipv6Addr::LOCALHOST, addr.port()))
    } else {
        SocketAddr::from((std::net::Ipv4Addr::LOCALHOST, addr.port()))
    }
}

async fn bind_addr(listen: &str, authenticated: bool) -> Result<SocketAddr> {
    let addrs: Vec<SocketAddr> = tokio::net::lookup_host(listen)
        .await
        .with_context(|| format!("listen address {listen:?}"))?
        .collect();
    let addr = *addrs
        .first()
        .context("listen address resolves to nothing")?;
    let bound = effective_addr(addr, authenticated);
    if bound != addr {
        tracing::warn!(listen, bound = %bound,
            "no auth token configured: serving loopback only (set auth.tokens_file or DEEPTRACK_AUTH_TOKENS to listen on the network)");
    }
    Ok(bound)
}

/// Re-reads tokens and certificates when their files change (and at once on SIGHUP).
async fn reload_loop(state: Arc<AppState>, tls: Option<Arc<Tls>>) {
    let every = Duration::from_secs_f64(state.cfg.auth.reload_interval_s);
    #[cfg(unix)]
    let mut hup = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()).ok();
    loop {
        #[cfg(unix)]
        let forced = match hup.as_mut() {
            Some(h) => tokio::select! {
                _ = h.recv() => true,
                _ = tokio::time::sleep(every) => false,
            },
            None => {
                tokio::time::sleep(every).await;
                false
            }
        };
        #[cfg(not(unix))]
        let forced = {
            tokio::time::sleep(every).await;
            false
        };
        let m = &state.metrics;
        if let Some(r) = state.auth.reload(forced) {
            match r {
                Ok(n) => {
                    m.reloads.with_label_values(&["tokens", "ok"]).inc();
                    tracing::info!(tokens = n, "tokens reloaded");
                }
                Err(e) => {
                    m.reloads.with_label_values(&["tokens", "error"]).inc();
                    tracing::error!(error = %format!("{e:#}"), "tokens file not reloaded; the previous tokens stay in force");
                }
            }
        }
        if let Some(r) = tls.as_ref().and_then(|t| t.reload(forced)) {
            match r {
                Ok(()) => {
                    m.reloads.with_label_values(&["tls", "ok"]).inc();
                    tracing::info!("TLS certificate reloaded");
                }
                Err(e) => {
                    m.reloads.with_label_values(&["tls", "error"]).inc();
                    tracing::error!(error = %format!("{e:#}"), "TLS certificate not reloaded; the previous one stays in force");
                }
            }
        }
    }
}

/// Hands freed heap back to the OS every few seconds: after floods of connections, vehicles or
/// stream clients glibc keeps the freed memory in its arenas otherwise (measured: 50 dropped stream
/// clients at 500 vehicles left RSS 2.5x up). A trim walks the heap in well under a millisecond here.
async fn trim_loop() {
    loop {
        tokio::time::sleep(Duration::from_secs(5)).await;
        conn::trim_heap();
    }
}

/// Binds, loads the model and serves in a task until `shutdown` resolves.
pub async fn start(
    cfg: Config,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<Running> {
    cfg.validate()?;
    // a bad map stops the start with the file, the feature and the reason
    let site = crate::site::Site::load(&cfg.site)?.map(Arc::new);
    check_alerts(&cfg, site.as_deref())?;
    let auth = Arc::new(Auth::new(&cfg.auth)?);
    let tls = match cfg.tls.cert_file.is_empty() {
        true => None,
        false => Some(Arc::new(Tls::load(
            cfg.tls.cert_file.as_ref(),
            cfg.tls.key_file.as_ref(),
        )?)),
    };
    ensure!(auth.required || !cfg.auth.require_tokens, "{NO_TOKENS}");
    let addr = bind_addr(&cfg.listen, auth.required).await?;
    let listener = TcpListener::bind(addr)
        .await
        .with_context(|| format!("binding {addr}"))?;
    let addr = listener.local_addr()?;
    let (conn_cfg, fd_limit) = conn_config(&cfg);
    let model = load_model(&cfg).await?;
    let metrics = Arc::new(Metrics::new(&model.iface.model_version));
    let (stop_tx, stop_rx) = watch::channel(false);
    let carriageways: Vec<String> = site
        .iter()
        .flat_map(|s| s.carriageways.iter().map(|c| c.name.clone()))
        .collect();
    let state = spawn_core(cfg, model, site, auth, metrics.clone(), stop_rx.clone());
    let mut background = vec![
        tokio::spawn(state.feed.clone().quiet_clock()),
        tokio::spawn(reload_loop(state.clone(), tls.clone())),
        tokio::spawn(trim_loop()),
    ];
    if !state.cfg.mqtt.host.is_empty() {
        background.extend(crate::mqtt::spawn(&state, &carriageways));
    }
    tokio::spawn(async move {
        shutdown.await;
        let _ = stop_tx.send(true);
    });
    let app = api::router(state.clone());
    tracing::info!(%addr, tls = tls.is_some(), authenticated = state.auth.required,
        max_connections = conn_cfg.max_connections, fd_limit = ?fd_limit,
        clock = ?state.cfg.scene.clock, "serving");
    let table = Arc::new(Table::default());
    let serve = conn::serve(
        listener,
        app,
        tls,
        conn_cfg,
        table.clone(),
        metrics,
        stop_rx,
    );
    let serve = tokio::spawn(serve);
    let handle = tokio::spawn(async move {
        let r = serve.await.context("server task")?;
        for b in background {
            b.abort();
        }
        r.context("server")
    });
    Ok(Running {
        addr,
        state,
        connections: table,
        handle,
    })
}

/// The accept loop's settings; the connection cap lowered to fit the file-descriptor limit.
fn conn_config(cfg: &Config) -> (ConnConfig, Option<u64>) {
    let fd_limit = conn::raise_fd_limit();
    let s = &cfg.server;
    let max_connections = match fd_limit {
        Some(n) => (s.max_connections as u64)
            .min(n.saturating_sub(FD_HEADROOM + s.max_ws_clients as u64))
            .max(16) as usize,
        None => s.max_connections,
    };
    let secs = Duration::from_secs_f64;
    let c = ConnConfig {
        max_connections,
        header_read_timeout: secs(s.header_read_timeout_s),
        tls_handshake_timeout: secs(s.tls_handshake_timeout_s),
        shutdown_drain: secs(s.shutdown_drain_s),
        response_timeout: secs(s.response_timeout_s),
        h2_max_streams: s.h2_max_streams,
        send_buffer: s.socket_send_buffer_bytes,
    };
    (c, fd_limit)
}

/// The alert zones name carriageways the site map has (or none without a map).
pub fn check_alerts(cfg: &Config, site: Option<&crate::site::Site>) -> Result<()> {
    let names: Vec<String> = site
        .iter()
        .flat_map(|s| &s.carriageways)
        .map(|c| c.name.clone())
        .collect();
    crate::alerts::Alerts::new(&cfg.alerts, &names).map(drop)
}

/// Loads the model (off the executor: seconds) and checks it against the config.
/// Loads the model as the config says (split graphs or the dense one) and checks it fits the config.
pub fn load_model_blocking(cfg: &Config) -> Result<Model> {
    let model = Model::load(&cfg.model, &cfg.inference.batch_buckets)?;
    let model = match cfg.inference.occupied_slots_only {
        true => model,
        false => model.dense_only(),
    };
    check_compatible(cfg, &model.iface)?;
    Ok(model)
}

async fn load_model(cfg: &Config) -> Result<Model> {
    let t = std::time::Instant::now();
    let c = cfg.clone();
    let model = tokio::task::spawn_blocking(move || load_model_blocking(&c)).await??;
    tracing::info!(model = %cfg.model.display(), version = %model.iface.model_version,
        load_s = t.elapsed().as_secs_f64(), buckets = ?cfg.inference.batch_buckets,
        occupied_slots_only = model.is_split(), scene_level = model.is_scene_level(),
        encoders_in_rust = model.encoders_in_rust(), decoder_in_rust = model.decoder_in_rust(),
        interaction_in_rust = model.interaction_in_rust(),
        "model loaded");
    Ok(model)
}

/// The shared state and the inference worker it feeds; ready once the worker runs.
fn spawn_core(
    cfg: Config,
    model: Model,
    site: Option<Arc<crate::site::Site>>,
    auth: Arc<Auth>,
    metrics: Arc<Metrics>,
    shutdown: watch::Receiver<bool>,
) -> Arc<AppState> {
    let (jobs_tx, jobs_rx) = mpsc::channel(JOB_QUEUE);
    let (stream_tx, _) = broadcast::channel(cfg.limits.ws_client_queue);
    let latest = Arc::new(Mutex::new(Latest::default()));
    let health = Arc::new(Health::default());
    let pipeline =
        crate::pipeline::Pipeline::new(&cfg, &model.iface, Some(metrics.clone()), site.clone());
    let state = api::new_state(Parts {
        quality: pipeline.quality.clone(),
        inputs: pipeline.inputs.clone(),
        cfg,
        iface: model.iface.clone(),
        jobs: jobs_tx,
        latest: latest.clone(),
        stream: stream_tx.clone(),
        metrics: metrics.clone(),
        health: health.clone(),
        auth,
        shutdown,
        site,
    });
    let _worker = publish::spawn_worker(
        Arc::new(model),
        pipeline,
        jobs_rx,
        latest,
        stream_tx,
        metrics,
        health,
    );
    state.ready.store(true, Ordering::SeqCst);
    state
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
