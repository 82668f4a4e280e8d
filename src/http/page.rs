//! The live map page (`GET /`): lanes, every vehicle, each predicted path with its 95 % ellipses,
//! the vehicles not predicted and why, a status strip, and a vehicle's details on click.
//!
//! The page is three static files compiled into the binary (roadside units are offline: no CDN,
//! no build step). It holds no data itself, so it is served without a token; it reads the routes
//! every client reads (`/v1/map`, `/v1/status`, `/v1/predictions`, the stream, `/v1/vehicles`)
//! with the read token the operator gives it in the address (`/#token=...`, kept for the browser
//! tab only). Vehicle ids are client-supplied text: the script writes them with `textContent` and
//! attributes, never as markup, and the content security policy allows only the page's own
//! script and style, so an id cannot run code in an operator's browser.

use axum::http::header;
use axum::response::{IntoResponse, Response};

const INDEX: &str = include_str!("page/index.html");
const SCRIPT: &str = include_str!("page/page.js");
const STYLE: &str = include_str!("page/page.css");

/// Only the page's own files; data from the daemon's own origin (fetch and its WebSocket).
const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; \
connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

fn asset(body: &'static str, content_type: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CONTENT_SECURITY_POLICY, CSP),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
            (header::REFERRER_POLICY, "no-referrer"),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

pub async fn index() -> Response {
    asset(INDEX, "text/html; charset=utf-8")
}

pub async fn script() -> Response {
    asset(SCRIPT, "text/javascript; charset=utf-8")
}

pub async fn style() -> Response {
    asset(STYLE, "text/css; charset=utf-8")
}
