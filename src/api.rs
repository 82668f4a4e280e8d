//! The reply bodies of the prediction routes (`GET /v1/predictions`, the stream, `GET /v1/vehicles`),
//! shared by the daemon, `deeptrack replay`, the examples and the tests.

use serde::{Deserialize, Serialize};

use crate::kinematic::Kind;

/// One predicted point in the road frame.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Point {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub sigma_x: f64,
    pub sigma_y: f64,
    pub rho: f64,
}

/// A vehicle's prediction at one tick.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Prediction {
    pub id: String,
    pub t0: f64,
    /// Position at t0 (interpolated), road frame.
    pub x0: f64,
    pub y0: f64,
    pub points: Vec<Point>,
    /// Which model produced it: `network`, or the kinematic fallback (`cv`, `decay`).
    #[serde(default = "network")]
    pub model: String,
    /// Seconds the vehicle has been coasted through a tracker dropout (absent: observed at t0).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub coasted_s: f64,
}

fn network() -> String {
    Kind::Network.as_str().into()
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

/// A vehicle tracked at a tick but not predicted, and why.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct NotPredicted {
    pub id: String,
    pub reason: String,
}

/// Everything published for one tick.
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct TickResult {
    pub tick: i64,
    pub t0: f64,
    pub model: String,
    pub tracked: usize,
    pub predictions: Vec<Prediction>,
    pub not_predicted: Vec<NotPredicted>,
}
