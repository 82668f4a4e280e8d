//! The HTTP side: [`routes`] (handlers and the shared state), [`auth`] (tokens, roles, origins),
//! [`conn`] (the accept loop: connection cap, timeouts, graceful shutdown) and [`tls`].

pub mod auth;
pub mod conn;
pub mod routes;
pub mod tls;
