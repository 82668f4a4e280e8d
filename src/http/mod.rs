//! The HTTP side: [`routes`] (the router, request checks, ingest and the shared state), [`read`]
//! (the read routes), [`auth`] (tokens, roles, origins),
//! [`conn`] (the accept loop: connection cap, timeouts, graceful shutdown) over [`watched`]
//! sockets, [`tls`], [`ws`]
//! (WebSocket transport: bounded frames, control-frame budget, close codes) [`slots`] (who may
//! hold how many sockets) and [`budget`] (stream bytes per source).

pub mod auth;
pub mod bucket;
pub mod budget;
pub mod conn;
pub mod openapi;
pub mod page;
pub mod read;
pub mod routes;
pub mod slots;
pub mod sockets;
pub mod tls;
pub mod watched;
pub mod ws;
