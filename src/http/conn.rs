//! The accept loop: our own instead of `axum::serve`, which has no connection cap, no header or idle
//! timeout and no TLS.
//!
//! - **A cap on connections** (`server.max_connections`, lowered to fit the file-descriptor limit).
//!   At the cap, a new connection evicts the oldest one that is *idle* (between requests, or never
//!   sent one), else the oldest whose request has run for over a second; only when every slot holds
//!   a fresh request is the newcomer refused. Thousands of idle or slow connections therefore cannot
//!   lock a real client out, they only ever take each other's slots.
//! - **Header and idle timeout** (`server.header_read_timeout_s`): a connection must deliver a
//!   request's headers that long after it opened or after its last response, else it is closed
//!   (slowloris; hyper's timer for HTTP/1, the sweeper below for HTTP/2, whose idle connections hyper
//!   keeps open as long as they answer pings). Bodies have their own timeout in the handlers.
//! - **Response deadline** (`server.response_timeout_s`): every request in flight is tracked until
//!   its response body is written or dropped; a connection holding one for longer is closed. A client
//!   that never reads (HTTP/1 with a full receive buffer, HTTP/2 with a shut flow-control window)
//!   therefore holds its responses for a bounded time; and what it holds is a reference to the tick's
//!   shared text, not a copy (`GET /v1/predictions` serves `Latest::text`).
//! - **HTTP/2 streams**: at most `server.h2_max_streams` at once per connection.
//! - **Kernel send buffers** fixed at `server.socket_send_buffer_bytes` per connection.
//! - **TLS** ([`super::tls`]) when configured, with a handshake timeout.
//! - **Graceful shutdown**: stop accepting, let requests in flight finish, close the rest after
//!   `server.shutdown_drain_s`.
//!
//! WebSocket connections leave this table once upgraded; their own cap and ping/pong live in
//! [`super::routes`].

use std::collections::{BTreeMap, HashMap};
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::Router;
use hyper::body::{Frame, Incoming, SizeHint};
use hyper::Request;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto::Builder;
use tokio::io::{AsyncRead, AsyncWrite};
use tokio::net::TcpListener;
use tokio::sync::{watch, Notify};
use tower::ServiceExt;

use super::routes::stopped;
use super::tls::Tls;
use super::watched::Watched;
use crate::metrics::Metrics;
use crate::sync::lock;

/// Settings of the accept loop.
#[derive(Debug, Clone)]
pub struct ConnConfig {
    pub max_connections: usize,
    pub header_read_timeout: Duration,
    pub tls_handshake_timeout: Duration,
    pub shutdown_drain: Duration,
    pub response_timeout: Duration,
    pub h2_max_streams: u32,
    /// SO_SNDBUF of each accepted socket; 0: the kernel's autotuning.
    pub send_buffer: usize,
}

/// The peer of a request's connection (a request extension, set by the accept loop).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Peer(pub SocketAddr);

/// The requests a connection has in flight (one for HTTP/1, up to `h2_max_streams` for HTTP/2),
/// from their start until their response body is done.
#[derive(Debug)]
struct Inflight {
    next: u64,
    started: BTreeMap<u64, Instant>,
    /// When the last request finished (or the connection opened): idle since then.
    idle_since: Instant,
}

impl Inflight {
    fn new(now: Instant) -> Inflight {
        Inflight {
            next: 0,
            started: BTreeMap::new(),
            idle_since: now,
        }
    }

    /// The oldest request's start (ids grow with time, so it is the first), or None when idle.
    fn oldest(&self) -> Option<Instant> {
        self.started.first_key_value().map(|(_, t)| *t)
    }
}

type SharedInflight = Arc<Mutex<Inflight>>;

impl Slot {
    /// A new connection's table entry and what its task keeps of it.
    fn open(peer: Peer, metrics: Arc<Metrics>) -> (Slot, SlotHandle) {
        let now = Instant::now();
        let slot = Slot {
            opened: now,
            inflight: Arc::new(Mutex::new(Inflight::new(now))),
            blocked: Arc::new(AtomicU64::new(0)),
            kill: Arc::new(Notify::new()),
        };
        let handle = SlotHandle {
            metrics,
            inflight: slot.inflight.clone(),
            blocked: slot.blocked.clone(),
            opened: now,
            kill: slot.kill.clone(),
            peer,
        };
        (slot, handle)
    }
}

struct Slot {
    opened: Instant,
    inflight: SharedInflight,
    /// ms since `opened` + 1 since when the socket has refused our writes; 0 while it takes them.
    blocked: Arc<AtomicU64>,
    kill: Arc<Notify>,
}

/// Every open (not upgraded) connection.
#[derive(Default)]
pub struct Table {
    slots: Mutex<HashMap<u64, Slot>>,
    next: AtomicU64,
}

/// What the sweeper decides about one connection: its oldest request went unanswered, or its
/// socket refused our writes, for longer than `respond_within`; or it was idle past `idle_after`.
/// A connection whose socket refuses writes is never idle: hyper holds the whole response by then
/// (its body is done), so only the socket tells that a reader stopped reading.
fn verdict(
    s: &Slot,
    now: Instant,
    idle_after: Duration,
    respond_within: Duration,
) -> Option<&'static str> {
    let blocked = s.blocked.load(Ordering::Relaxed);
    let blocked_since = (blocked > 0).then(|| s.opened + Duration::from_millis(blocked - 1));
    let f = lock(&s.inflight);
    match f.oldest().into_iter().chain(blocked_since).min() {
        Some(t) if now.saturating_duration_since(t) > respond_within => Some("response_timeout"),
        Some(_) => None,
        None if now.saturating_duration_since(f.idle_since) > idle_after => Some("idle_timeout"),
        None => None,
    }
}

impl Table {
    fn slots(&self) -> MutexGuard<'_, HashMap<u64, Slot>> {
        lock(&self.slots)
    }

    pub fn len(&self) -> usize {
        self.slots().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Makes room for one more under `max`: evicts an idle or long-running connection. False when
    /// every slot holds a young request.
    fn make_room(&self, max: usize, metrics: &Metrics) -> bool {
        let mut slots = self.slots();
        if slots.len() < max {
            return true;
        }
        let now = Instant::now();
        let oldest: Vec<(u64, Instant, Option<Instant>)> = slots
            .iter()
            .map(|(k, s)| (*k, s.opened, lock(&s.inflight).oldest()))
            .collect();
        let idle = oldest
            .iter()
            .filter(|(_, _, busy)| busy.is_none())
            .min_by_key(|(_, opened, _)| *opened)
            .map(|(k, _, _)| *k);
        let victim = idle.or_else(|| {
            oldest
                .iter()
                .filter_map(|(k, _, busy)| busy.map(|t| (*k, t)))
                .filter(|(_, since)| now.saturating_duration_since(*since) > Duration::from_secs(1))
                .min_by_key(|(_, since)| *since)
                .map(|(k, _)| k)
        });
        let Some(k) = victim else { return false };
        if let Some(s) = slots.remove(&k) {
            s.kill.notify_one();
        }
        let why = if idle.is_some() {
            "evicted_idle"
        } else {
            "evicted_slow"
        };
        metrics.connections_closed.with_label_values(&[why]).inc();
        true
    }

    /// Closes every connection past its response deadline or idle too long.
    fn sweep(&self, cfg: &ConnConfig, metrics: &Metrics) {
        let now = Instant::now();
        let mut slots = self.slots();
        let doomed: Vec<(u64, &'static str)> = slots
            .iter()
            .filter_map(|(k, s)| {
                verdict(s, now, cfg.header_read_timeout, cfg.response_timeout).map(|v| (*k, v))
            })
            .collect();
        for (k, why) in doomed {
            if let Some(s) = slots.remove(&k) {
                s.kill.notify_one();
            }
            metrics.connections_closed.with_label_values(&[why]).inc();
        }
    }
}

/// Sweeps the table twice a second until shutdown.
async fn sweeper(table: Arc<Table>, cfg: Arc<ConnConfig>, metrics: Arc<Metrics>) {
    let mut every = tokio::time::interval(Duration::from_millis(500));
    every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        every.tick().await;
        table.sweep(&cfg, &metrics);
    }
}

/// A response body that takes its request off the connection's in-flight list when it is done
/// (written to the end, or dropped with the connection).
struct Tracked {
    inner: Body,
    done: Option<(SharedInflight, u64)>,
}

impl Tracked {
    fn wrap(mut self, body: Body) -> Tracked {
        self.inner = body;
        self
    }

    fn finish(&mut self) {
        if let Some((f, id)) = self.done.take() {
            let mut f = lock(&f);
            f.started.remove(&id);
            if f.started.is_empty() {
                f.idle_since = Instant::now();
            }
        }
    }
}

impl std::ops::Drop for Tracked {
    fn drop(&mut self) {
        self.finish();
    }
}

impl hyper::body::Body for Tracked {
    type Data = bytes::Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let r = Pin::new(&mut self.inner).poll_frame(cx);
        if matches!(r, Poll::Ready(None) | Poll::Ready(Some(Err(_)))) {
            self.finish();
        }
        r
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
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

/// No Nagle delay, and a fixed kernel send buffer: autotuning lets it grow to 4 MB (tcp_wmem here)
/// for a reader that does not read, so hundreds of them hold gigabytes of kernel memory.
fn tune_socket(tcp: &tokio::net::TcpStream, bytes: usize) {
    let _ = tcp.set_nodelay(true);
    #[cfg(unix)]
    if bytes > 0 {
        use std::os::fd::AsRawFd;
        let v = bytes.min(i32::MAX as usize) as libc::c_int;
        // SAFETY: a valid socket fd and a c_int option value of the size given
        unsafe {
            libc::setsockopt(
                tcp.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_SNDBUF,
                &v as *const libc::c_int as *const libc::c_void,
                std::mem::size_of::<libc::c_int>() as libc::socklen_t,
            );
        }
    }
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
    metrics: Arc<Metrics>,
    inflight: SharedInflight,
    blocked: Arc<AtomicU64>,
    opened: Instant,
    kill: Arc<Notify>,
    peer: Peer,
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
        metrics,
        inflight: flight,
        blocked,
        opened,
        kill,
        peer,
    } = slot;
    let io = Watched {
        inner: io,
        opened,
        blocked,
        replacement: None,
        metrics,
    };
    let svc = hyper::service::service_fn(move |mut req: Request<Incoming>| {
        let app = app.clone();
        let id = {
            let mut f = lock(&flight);
            let id = f.next;
            f.next += 1;
            f.started.insert(id, Instant::now());
            id
        };
        // dropped with the handler if the connection goes first, else handed to the body
        let guard = Tracked {
            inner: Body::empty(),
            done: Some((flight.clone(), id)),
        };
        req.extensions_mut().insert(peer);
        async move {
            let r = app.oneshot(req).await;
            r.map(|resp| resp.map(|b| guard.wrap(b)))
        }
    });
    let mut b = Builder::new(TokioExecutor::new());
    b.http1()
        .timer(TokioTimer::new())
        .header_read_timeout(cfg.header_read_timeout)
        .max_buf_size(64 * 1024);
    b.http2()
        .timer(TokioTimer::new())
        .max_concurrent_streams(cfg.h2_max_streams)
        // what one stream may have queued beyond its window (hyper's default is ~400 kB)
        .max_send_buf_size(64 * 1024)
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
    let sweep = tokio::spawn(sweeper(table.clone(), cfg.clone(), metrics.clone()));
    let mut last_accept_error = Instant::now() - Duration::from_secs(60);
    loop {
        let (tcp, peer) = tokio::select! {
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
        tune_socket(&tcp, cfg.send_buffer);
        let id = table.next.fetch_add(1, Ordering::Relaxed);
        let (slot, handle) = Slot::open(Peer(peer), metrics.clone());
        table.slots().insert(id, slot);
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
            table.slots().remove(&id);
            metrics.connections.set(table.len() as i64);
        });
    }
    sweep.abort();
    // drain: requests in flight finish (each connection shuts down gracefully), then we go
    let deadline = Instant::now() + cfg.shutdown_drain;
    while !table.is_empty() && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_socket_that_refuses_writes_is_not_idle_but_late() {
        let peer = Peer("127.0.0.1:1".parse().unwrap());
        let (slot, _handle) = Slot::open(peer, Arc::new(Metrics::new("test")));
        let (idle, respond) = (Duration::from_secs(10), Duration::from_secs(20));
        let at = |s: u64| slot.opened + Duration::from_secs(s);
        assert_eq!(verdict(&slot, at(5), idle, respond), None);
        assert_eq!(verdict(&slot, at(11), idle, respond), Some("idle_timeout"));
        slot.blocked.store(2_001, Ordering::Relaxed); // refused since 2 s after opening
        assert_eq!(verdict(&slot, at(11), idle, respond), None, "not idle");
        assert_eq!(verdict(&slot, at(21), idle, respond), None);
        assert_eq!(
            verdict(&slot, at(23), idle, respond),
            Some("response_timeout")
        );
        lock(&slot.inflight).started.insert(0, at(1));
        assert_eq!(
            verdict(&slot, at(22), idle, respond),
            Some("response_timeout"),
            "the older of the request and the refusal counts"
        );
    }

    /// A request that is started on a connection and the guard that ends it, as `serve_io` does.
    fn start(slot: &Slot, at: Instant) -> Tracked {
        let mut f = lock(&slot.inflight);
        let id = f.next;
        f.next += 1;
        f.started.insert(id, at);
        Tracked {
            inner: Body::empty(),
            done: Some((slot.inflight.clone(), id)),
        }
    }

    #[test]
    fn an_http2_connection_with_one_stream_still_running_is_not_idle() {
        // one flag per connection (the first design) said idle as soon as either of two HTTP/2
        // streams finished; the table evicted the connection with the other still running
        let metrics = Metrics::new("test");
        let peer = Peer("127.0.0.1:1".parse().unwrap());
        let table = Table::default();
        let (h2, _h) = Slot::open(peer, Arc::new(Metrics::new("test")));
        let (idle, _i) = Slot::open(peer, Arc::new(Metrics::new("test")));
        let now = Instant::now();
        let long = start(&h2, now);
        let short = start(&h2, now);
        drop(short); // the quick stream's response is done; the long one still runs
        let (d10, d20) = (Duration::from_secs(10), Duration::from_secs(20));
        assert_eq!(verdict(&h2, now + Duration::from_secs(11), d10, d20), None);
        table.slots().insert(0, h2);
        table.slots().insert(1, idle);
        assert!(table.make_room(2, &metrics));
        assert!(
            table.slots().contains_key(&0),
            "the connection still answering a stream stays"
        );
        assert!(!table.slots().contains_key(&1), "the idle one goes");
        drop(long);
        let h2 = table.slots().remove(&0).unwrap();
        assert!(lock(&h2.inflight).started.is_empty());
    }

    #[test]
    fn a_poisoned_connection_lock_does_not_take_the_sweeper_down() {
        // `lock().unwrap()` here panicked in the sweeper and the accept loop on every later pass
        let metrics = Metrics::new("test");
        let peer = Peer("127.0.0.1:1".parse().unwrap());
        let table = Table::default();
        let (slot, _h) = Slot::open(peer, Arc::new(Metrics::new("test")));
        crate::sync::poison(&slot.inflight);
        let guard = start(&slot, Instant::now());
        table.slots().insert(0, slot);
        crate::sync::poison(&table.slots);
        assert!(!table.make_room(1, &metrics), "one young request: no room");
        drop(guard);
        assert!(table.make_room(1, &metrics), "now idle: evicted");
        assert_eq!(table.len(), 0);
    }
}
