//! The HTTP side: routes (handlers), and soon authentication and connection handling.

pub mod routes;
