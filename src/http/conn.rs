//! The accept loop: our own instead of `axum::serve`, which has no connection cap, no header or idle
//! timeout and no TLS.
//!
//! - **A cap on connections** (`server.max_connections`, lowered to fit the file-descriptor limit).
//!   At the cap, a new connection evicts the oldest one that is *idle* (between requests, or never
//!   sent one), else the oldest whose request has run for over a second; only when every slot holds
//!   a fresh request is the newcomer refused. Thousands of idle or slow connections therefore cannot
//!   lock a real client out, they only ever take each other's slots.
//! - **Header and idle timeout** (`server.header_read_timeout_s`, hyper's timer): a connection must
//!   deliver a request's headers that long after it opened or after its last response, else it is
//!   closed (slowloris). Bodies have their own timeout in the handlers.
//! - **TLS** ([`super::tls`]) when configured, with a handshake timeout.
//! - **Graceful shutdown**: stop accepting, let requests in flight finish, close the rest after
//!   `server.shutdown_drain_s`.
//!
//! WebSocket connections leave this table once upgraded; their own cap and ping/pong live in
//! [`super::routes`].

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::Router;
use hyper::body::Incoming;
use hyper::Request;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto::Builder;
use tokio::io::{AsyncRead, AsyncWrite};
use tokio::net::TcpListener;
use tokio::sync::{watch, Notify};
use tower::ServiceExt;

use super::routes::stopped;
use super::tls::Tls;
use crate::metrics::Metrics;

/// Settings of the accept loop.
#[derive(Debug, Clone)]
pub struct ConnConfig {
    pub max_connections: usize,
    pub header_read_timeout: Duration,
    pub tls_handshake_timeout: Duration,
    pub shutdown_drain: Duration,
}

struct Slot {
    opened: Instant,
    /// A request is being served (set by the service wrapper).
    busy: Arc<AtomicBool>,
    /// When the request in service started (ms since `opened`), for the eviction order.
    busy_since_ms: Arc<AtomicU64>,
    kill: Arc<Notify>,
}

/// Every open (not upgraded) connection.
#[derive(Default)]
pub struct Table {
    slots: Mutex<HashMap<u64, Slot>>,
    next: AtomicU64,
}

impl Table {
    pub fn len(&self) -> usize {
        self.slots.lock().expect("conn table").len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Makes room for one more under `max`: evicts an idle or long-running connection. False when
    /// every slot holds a young request.
    fn make_room(&self, max: usize, metrics: &Metrics) -> bool {
        let mut slots = self.slots.lock().expect("conn table");
        if slots.len() < max {
            return true;
        }
        let now = Instant::now();
        let idle = slots
            .iter()
            .filter(|(_, s)| !s.busy.load(Ordering::Relaxed))
            .min_by_key(|(_, s)| s.opened)
            .map(|(k, _)| *k);
        let victim = idle.or_else(|| {
            slots
                .iter()
                .map(|(k, s)| {
                    let since =
                        s.opened + Duration::from_millis(s.busy_since_ms.load(Ordering::Relaxed));
                    (k, since)
                })
                .filter(|(_, since)| now.saturating_duration_since(*since) > Duration::from_secs(1))
                .min_by_key(|(_, since)| *since)
                .map(|(k, _)| *k)
        });
        match victim {
            Some(k) => {
                let s = slots.remove(&k).expect("present");
                s.kill.notify_one();
                metrics
                    .connections_closed
                    .with_label_values(&[if idle.is_some() {
                        "evicted_idle"
                    } else {
                        "evicted_slow"
                    }])
                    .inc();
                true
            }
            None => false,
        }
    }
}

/// Raises the soft limit on open files to the hard limit; returns the soft limit now in force.
pub fn raise_fd_limit() -> Option<u64> {
    #[cfg(unix)]
    unsafe {
        let mut r = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        if libc::getrlimit(libc::RLIMIT_NOFILE, &mut r) != 0 {
            return None;
        }
        if r.rlim_cur < r.rlim_max {
            let want = libc::rlimit {
                rlim_cur: r.rlim_max,
                rlim_max: r.rlim_max,
            };
            if libc::setrlimit(libc::RLIMIT_NOFILE, &want) == 0 {
                r.rlim_cur = r.rlim_max;
            }
        }
        #[allow(clippy::unnecessary_cast)] // rlim_t is not u64 on every unix
        Some(r.rlim_cur as u64)
    }
    #[cfg(not(unix))]
    None
}

/// Gives freed heap back to the OS (glibc keeps it in its arenas after a flood of connections).
pub fn trim_heap() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    unsafe {
        libc::malloc_trim(0);
    }
}

/// What a connection task holds of its slot.
#[derive(Clone)]
struct SlotHandle {
    busy: Arc<AtomicBool>,
    busy_since_ms: Arc<AtomicU64>,
    opened: Instant,
    kill: Arc<Notify>,
}

async fn serve_io<I>(
    io: I,
    app: Router,
    slot: SlotHandle,
    cfg: &ConnConfig,
    mut shutdown: watch::Receiver<bool>,
) where
    I: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    let SlotHandle {
        busy,
        busy_since_ms,
        opened,
        kill,
    } = slot;
    let svc = hyper::service::service_fn(move |req: Request<Incoming>| {
        let app = app.clone();
        let busy = busy.clone();
        busy_since_ms.store(opened.elapsed().as_millis() as u64, Ordering::Relaxed);
        busy.store(true, Ordering::Relaxed);
        async move {
            let r = app.oneshot(req).await;
            busy.store(false, Ordering::Relaxed);
            r
        }
    });
    let mut b = Builder::new(TokioExecutor::new());
    b.http1()
        .timer(TokioTimer::new())
        .header_read_timeout(cfg.header_read_timeout)
        .max_buf_size(64 * 1024);
    b.http2()
        .timer(TokioTimer::new())
        .max_concurrent_streams(64)
        .keep_alive_interval(Some(Duration::from_secs(20)))
        .keep_alive_timeout(Duration::from_secs(20));
    let conn = b.serve_connection_with_upgrades(TokioIo::new(io), svc);
    tokio::pin!(conn);
    tokio::select! {
        _ = conn.as_mut() => return,
        _ = kill.notified() => return,
        _ = stopped(&mut shutdown) => {}
    }
    conn.as_mut().graceful_shutdown();
    let _ = tokio::time::timeout(cfg.shutdown_drain, conn).await;
}

/// Serves `app` on `listener` until `shutdown` turns true, then drains.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    tls: Option<Arc<Tls>>,
    cfg: ConnConfig,
    table: Arc<Table>,
    metrics: Arc<Metrics>,
    mut shutdown: watch::Receiver<bool>,
) -> anyhow::Result<()> {
    let cfg = Arc::new(cfg);
    let mut last_accept_error = Instant::now() - Duration::from_secs(60);
    loop {
        let (tcp, _peer) = tokio::select! {
            r = listener.accept() => match r {
                Ok(c) => c,
                Err(e) => {
                    // out of file descriptors (or a transient network error): wait, do not spin
                    metrics.connections_closed.with_label_values(&["accept_error"]).inc();
                    if last_accept_error.elapsed() > Duration::from_secs(5) {
                        tracing::warn!(error = %e, connections = table.len(), "accept failed");
                        last_accept_error = Instant::now();
                    }
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = stopped(&mut shutdown) => break,
        };
        if !table.make_room(cfg.max_connections, &metrics) {
            metrics
                .connections_closed
                .with_label_values(&["refused_full"])
                .inc();
            drop(tcp);
            continue;
        }
        let _ = tcp.set_nodelay(true);
        let id = table.next.fetch_add(1, Ordering::Relaxed);
        let slot = Slot {
            opened: Instant::now(),
            busy: Arc::new(AtomicBool::new(false)),
            busy_since_ms: Arc::new(AtomicU64::new(0)),
            kill: Arc::new(Notify::new()),
        };
        let handle = SlotHandle {
            busy: slot.busy.clone(),
            busy_since_ms: slot.busy_since_ms.clone(),
            opened: slot.opened,
            kill: slot.kill.clone(),
        };
        table.slots.lock().expect("conn table").insert(id, slot);
        metrics.connections.set(table.len() as i64);
        let (app, cfg, table, metrics, shutdown, tls) = (
            app.clone(),
            cfg.clone(),
            table.clone(),
            metrics.clone(),
            shutdown.clone(),
            tls.clone(),
        );
        tokio::spawn(async move {
            match tls {
                None => serve_io(tcp, app, handle, &cfg, shutdown).await,
                Some(tls) => {
                    let acceptor = tls.acceptor();
                    let hs = tokio::select! {
                        r = tokio::time::timeout(cfg.tls_handshake_timeout, acceptor.accept(tcp)) => r,
                        _ = handle.kill.notified() => Ok(Err(std::io::Error::other("evicted"))),
                    };
                    match hs {
                        Ok(Ok(stream)) => serve_io(stream, app, handle, &cfg, shutdown).await,
                        _ => metrics
                            .connections_closed
                            .with_label_values(&["tls_handshake"])
                            .inc(),
                    }
                }
            }
            table.slots.lock().expect("conn table").remove(&id);
            metrics.connections.set(table.len() as i64);
        });
    }
    // drain: requests in flight finish (each connection shuts down gracefully), then we go
    let deadline = Instant::now() + cfg.shutdown_drain;
    while !table.is_empty() && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    Ok(())
}
