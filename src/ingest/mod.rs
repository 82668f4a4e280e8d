//! Track updates from the tracker: parsing and validation.
//!
//! A body is a JSON array of updates, one JSON object, or NDJSON (one update a line), split by
//! [`split`] so that each element is parsed and checked on its own: one bad update never costs the
//! valid ones beside it. Every refusal carries a stable reason code (the metrics label).

pub mod split;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::config::{LaneConfig, Limits};

/// A validated update, in the road frame (metres, seconds).
#[derive(Debug, Clone, PartialEq)]
pub struct Update {
    pub id: String,
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub lane: i32,
    pub length: Option<f64>,
    pub class: Option<String>,
}

impl Update {
    /// The update as a client sends it (`deeptrack replay`, the examples and the tests use this
    /// instead of writing JSON by hand).
    pub fn wire(&self) -> WireUpdate {
        WireUpdate {
            id: WireId::Str(self.id.clone()),
            t: self.t,
            x: self.x,
            y: self.y,
            lane: Some(self.lane as i64),
            length: self.length,
            class: self.class.clone(),
        }
    }
}

/// The wire form; unknown fields are rejected so that typos (`"lan": 2`) do not pass silently.
#[derive(Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct WireUpdate {
    pub id: WireId,
    pub t: f64,
    pub x: f64,
    pub y: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lane: Option<i64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub length: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub class: Option<String>,
}

#[derive(Debug, Deserialize, Serialize, Clone, PartialEq)]
#[serde(untagged)]
pub enum WireId {
    Int(i64),
    Str(String),
}

impl WireId {
    pub fn canonical(&self) -> String {
        match self {
            WireId::Int(i) => i.to_string(),
            WireId::Str(s) => s.clone(),
        }
    }
}

/// Why an update was refused; `label` is the metrics label (a small fixed set).
#[derive(Debug, Clone, PartialEq)]
pub struct Reject {
    pub label: &'static str,
    pub reason: String,
}

impl Reject {
    pub fn new(label: &'static str, reason: impl Into<String>) -> Reject {
        Reject {
            label,
            reason: reason.into(),
        }
    }
}

/// A rejected element of a batch, as reported to the client.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Rejected {
    pub index: usize,
    /// Stable reason code (`malformed`, `time_ahead`, ...; the metrics label).
    pub code: String,
    pub reason: String,
}

/// Checks one element and turns it into an `Update`.
pub fn validate(v: Value, limits: &Limits, lanes: &LaneConfig) -> Result<Update, Reject> {
    let w = parse(v)?;
    let id = check_id(&w.id, limits)?;
    check_position(&w, limits)?;
    let lane = match w.lane {
        Some(l) if (1..=64).contains(&l) => l as i32,
        Some(l) => {
            let why = format!("lane {l} outside 1..=64");
            return Err(Reject::new("out_of_bounds", why));
        }
        None => lane_from_x(w.x, &lanes.edges_m),
    };
    if let Some(len) = w.length {
        if !len.is_finite() || !(0.0..=40.0).contains(&len) {
            let why = "length must be within 0..=40 m";
            return Err(Reject::new("out_of_bounds", why));
        }
    }
    if w.class.as_ref().is_some_and(|c| c.len() > 32) {
        return Err(Reject::new("malformed", "class longer than 32 characters"));
    }
    Ok(Update {
        id,
        t: w.t,
        x: w.x,
        y: w.y,
        lane,
        length: w.length,
        class: w.class,
    })
}

/// The wire form of one element: an object with the known fields only.
fn parse(v: Value) -> Result<WireUpdate, Reject> {
    if !v.is_object() {
        return Err(Reject::new("malformed", "an update must be a JSON object"));
    }
    serde_json::from_value(v).map_err(|e| {
        let msg = e.to_string();
        let label = if msg.contains("unknown field") {
            "unknown_field"
        } else {
            "malformed"
        };
        Reject::new(label, msg)
    })
}

fn check_id(id: &WireId, limits: &Limits) -> Result<String, Reject> {
    let id = id.canonical();
    if id.is_empty() || id.len() > limits.max_id_len {
        let why = format!("id must be 1..={} characters", limits.max_id_len);
        return Err(Reject::new("bad_id", why));
    }
    if id.chars().any(|c| c.is_control()) {
        return Err(Reject::new("bad_id", "id contains control characters"));
    }
    Ok(id)
}

/// Time and position finite and within `limits`.
fn check_position(w: &WireUpdate, limits: &Limits) -> Result<(), Reject> {
    for (name, val) in [("t", w.t), ("x", w.x), ("y", w.y)] {
        if !val.is_finite() {
            let why = format!("{name} is not a finite number");
            return Err(Reject::new("non_finite", why));
        }
    }
    let l = limits;
    for (name, unit, v, lo, hi) in [
        ("t", "s", w.t, l.t_min_s, l.t_max_s),
        ("x", "m", w.x, l.x_min_m, l.x_max_m),
        ("y", "m", w.y, l.y_min_m, l.y_max_m),
    ] {
        if !(lo..=hi).contains(&v) {
            let why = format!("{name} = {v} {unit} outside [{lo}, {hi}] (limits.{name}_min_{unit}, limits.{name}_max_{unit})");
            return Err(Reject::new("out_of_bounds", why));
        }
    }
    Ok(())
}

/// Lane (1 = leftmost) from the lateral position and the lane edges; outside the edges: the nearest
/// outer lane. The one lane rule of the daemon and its readers.
pub fn lane_from_x(x: f64, edges: &[f64]) -> i32 {
    let n = edges.len() - 1;
    let k = edges[1..n].partition_point(|&e| e <= x);
    (k + 1) as i32
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn ok(v: Value) -> Result<Update, Reject> {
        validate(v, &Limits::default(), &LaneConfig::default())
    }

    #[test]
    fn accepts_int_and_string_ids_and_derives_lanes() {
        let u = ok(json!({"id": 7, "t": 1.0, "x": 5.0, "y": 10.0})).unwrap();
        assert_eq!((u.id.as_str(), u.lane), ("7", 2));
        let u =
            ok(json!({"id": "car-1", "t": 1.0, "x": 0.5, "y": 10.0, "lane": 4, "class": "car"}))
                .unwrap();
        assert_eq!((u.id.as_str(), u.lane), ("car-1", 4));
    }

    #[test]
    fn lane_edges() {
        let e = LaneConfig::default().edges_m;
        assert_eq!(lane_from_x(-1.0, &e), 1);
        assert_eq!(lane_from_x(3.65, &e), 1);
        assert_eq!(lane_from_x(3.66, &e), 2);
        assert_eq!(lane_from_x(21.0, &e), 6);
        assert_eq!(lane_from_x(22.0, &e), 7);
        assert_eq!(lane_from_x(99.0, &e), 8);
    }

    #[test]
    fn rejects_with_reasons() {
        let cases = [
            (json!({"id": 1, "t": 1.0, "x": 5.0}), "malformed"),
            (
                json!({"id": 1, "t": 1.0, "x": 5.0, "y": 1.0, "speed": 3}),
                "unknown_field",
            ),
            (json!({"id": "", "t": 1.0, "x": 5.0, "y": 1.0}), "bad_id"),
            (
                json!({"id": "x".repeat(65), "t": 1.0, "x": 5.0, "y": 1.0}),
                "bad_id",
            ),
            (
                json!({"id": 1, "t": 1.0, "x": 500.0, "y": 1.0}),
                "out_of_bounds",
            ),
            (
                json!({"id": 1, "t": 1.0, "x": 5.0, "y": 1.0, "lane": 0}),
                "out_of_bounds",
            ),
            (
                json!({"id": 1, "t": "soon", "x": 5.0, "y": 1.0}),
                "malformed",
            ),
            (json!([1, 2]), "malformed"),
        ];
        for (v, label) in cases {
            let r = ok(v.clone()).unwrap_err();
            assert_eq!(r.label, label, "{v}: {}", r.reason);
            assert!(!r.reason.is_empty());
        }
    }

    #[test]
    fn absurd_times_are_out_of_bounds() {
        for t in [1e300, -1e300, -0.5, 4.1e9] {
            let r = ok(json!({"id": 1, "t": t, "x": 5.0, "y": 1.0})).unwrap_err();
            assert_eq!(r.label, "out_of_bounds", "t = {t}");
        }
        assert!(ok(json!({"id": 1, "t": 1.7e9, "x": 5.0, "y": 1.0})).is_ok());
    }
}
