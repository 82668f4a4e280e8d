//! Track updates from the tracker: parsing and validation.
//!
//! A body is a JSON array of updates, one JSON object, or NDJSON (one update a line), split by
//! [`split`] so that each element is parsed and checked on its own: one bad update never costs the
//! valid ones beside it. An element may be an SAE J3224 SDSM ([`sdsm`]); a binary body is an ETSI
//! CPM in UPER ([`cpm`]). Each becomes a [`Message`] of checked updates before the scene is locked.
//! Every refusal carries a stable reason code (the metrics label).

pub mod cpm;
pub mod sdsm;
pub mod split;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::config::Limits;
use split::BodyError;

/// The messages of a JSON (or NDJSON) body, each element checked on its own; the body refused as
/// a whole when its structure is broken or it holds more than `max_batch` updates (an SDSM counts
/// its objects).
pub fn json_messages(body: &[u8], ndjson: bool, l: &Limits) -> Result<Vec<Message>, BodyError> {
    let items = if ndjson {
        split::split_ndjson(body, l.max_batch, l.max_json_depth)
    } else {
        split::split_json(body, l.max_batch, l.max_json_depth)
    }?;
    split::updates(&items, l.max_batch)?;
    Ok(items.into_iter().map(|i| message(i, l)).collect())
}

/// The one message of a binary body (a UPER CPM), refused as a whole over `max_batch` objects.
pub fn cpm_messages(body: &[u8], l: &Limits) -> Result<Vec<Message>, BodyError> {
    let m = cpm::message(body, l);
    if m.updates.len() > l.max_batch {
        return Err(BodyError::TooMany(l.max_batch));
    }
    Ok(vec![m])
}

/// What a batch costs of the sender's rate budget: every update it holds, a refused message one.
pub fn cost(messages: &[Message]) -> usize {
    messages.iter().map(|m| m.updates.len().max(1)).sum()
}

/// A validated update, in the straightened frame of its carriageway (metres, seconds): `x` from
/// the carriageway's left edge, `y` along it (the site layer, `src/site`, puts every input frame there).
#[derive(Debug, Clone, PartialEq)]
pub struct Update {
    pub id: String,
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub lane: i32,
    /// Index of the carriageway on the site map (0 without a map).
    pub carriageway: u16,
    pub length: Option<f64>,
    pub class: Option<String>,
}

/// Where an update says its vehicle is: one of three frames, chosen per update.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Position {
    /// NGSIM's road frame: `x` lateral from the left edge, `y` along the direction of travel; the
    /// lane when the tracker knows it.
    Road { x: f64, y: f64, lane: Option<i32> },
    /// The site's local metric frame (metres; `src/site/frames.rs`).
    Local { e: f64, n: f64 },
    /// WGS84 degrees.
    Wgs84 { lat: f64, lon: f64 },
}

/// A checked update before map matching: its position in the frame it came in.
#[derive(Debug, Clone, PartialEq)]
pub struct Observed {
    pub id: String,
    pub t: f64,
    pub pos: Position,
    /// Degrees clockwise from north (optional; used to choose the carriageway).
    pub heading: Option<f64>,
    pub speed: Option<f64>,
    pub length: Option<f64>,
    pub class: Option<String>,
    /// The sender's 1-sigma horizontal position error (m), where it gives one: matching on a map
    /// allows a position that far further off the lanes ([`crate::site::Site::locate_within`]).
    pub pos_sigma_m: Option<f64>,
}

impl Update {
    /// The update as a client sends it (`deeptrack replay`, the examples and the tests use this
    /// instead of writing JSON by hand).
    pub fn wire(&self) -> WireUpdate {
        WireUpdate {
            id: WireId::Str(self.id.clone()),
            t: self.t,
            x: Some(self.x),
            y: Some(self.y),
            lane: Some(self.lane as i64),
            length: self.length,
            class: self.class.clone(),
            ..WireUpdate::default()
        }
    }
}

/// The wire form; unknown fields are rejected so that typos (`"lan": 2`) do not pass silently.
/// The position is `x`/`y` (road frame), `e`/`n` (local metric frame) or `lat`/`lon` (WGS84):
/// exactly one pair.
#[derive(Debug, Deserialize, Serialize, Default, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct WireUpdate {
    pub id: WireId,
    pub t: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub x: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub y: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub e: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lat: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lon: Option<f64>,
    /// Degrees clockwise from north.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading: Option<f64>,
    /// Metres a second.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speed: Option<f64>,
    /// 1-sigma horizontal position error (m).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pos_sigma_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lane: Option<i64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub length: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub class: Option<String>,
}

#[derive(Debug, Deserialize, Serialize, Clone, PartialEq, utoipa::ToSchema)]
#[serde(untagged)]
pub enum WireId {
    Int(i64),
    Str(String),
}

impl Default for WireId {
    fn default() -> WireId {
        WireId::Str(String::new())
    }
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
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct Rejected {
    pub index: usize,
    /// Stable reason code (`malformed`, `time_ahead`, ...; the metrics label).
    pub code: String,
    pub reason: String,
}

/// What one body element (or one binary message) holds: its updates, each checked on its own,
/// and a standard message's own time stamp (Unix seconds), which tells the sender's clock.
#[derive(Debug, Default)]
pub struct Message {
    pub sent: Option<f64>,
    pub updates: Vec<Result<Observed, Reject>>,
}

impl Message {
    /// A message that is refused as a whole.
    pub fn refused(r: Reject) -> Message {
        Message {
            sent: None,
            updates: vec![Err(r)],
        }
    }
}

/// The updates of one body element: one, or every object of a standard message (an SAE J3224
/// SDSM, [`sdsm`]). Checking needs no scene, so it runs before the scene is locked.
pub fn message(item: split::Item, limits: &Limits) -> Message {
    match item {
        Ok(v) if sdsm::is_sdsm(&v) => sdsm::message(v, limits),
        Ok(v) => Message {
            sent: None,
            updates: vec![observe(v, limits)],
        },
        Err(r) => Message::refused(r),
    }
}

/// Checks one element: its fields, its time, its position in whichever frame it came.
pub fn observe(v: Value, limits: &Limits) -> Result<Observed, Reject> {
    let w = parse(v)?;
    let id = check_id(&w.id, limits)?;
    check_time(w.t, limits)?;
    let pos = position(&w, limits)?;
    if w.class.as_ref().is_some_and(|c| c.len() > 32) {
        return Err(Reject::new("malformed", "class longer than 32 characters"));
    }
    let o = Observed {
        id,
        t: w.t,
        pos,
        heading: w.heading,
        speed: w.speed,
        length: w.length,
        class: w.class,
        pos_sigma_m: w.pos_sigma_m,
    };
    check_motion(&o, limits)?;
    Ok(o)
}

/// The largest position error an update may report: past it a position says nothing a map can use.
pub const MAX_POS_SIGMA_M: f64 = 20.0;

/// The 1-sigma error of a 95 % position confidence in metres, as CPM and SDSM give it; a weaker one
/// is held at [`MAX_POS_SIGMA_M`] (matching widens by at most 10 m anyway), not refused.
pub(crate) fn sigma_of_95(confidence_m: f64) -> f64 {
    (confidence_m / 1.96).min(MAX_POS_SIGMA_M)
}

/// Heading, speed, length and position error, where given, are numbers a vehicle can have: the one rule for every
/// input form.
pub(crate) fn check_motion(o: &Observed, limits: &Limits) -> Result<(), Reject> {
    if let Some(h) = o.heading {
        if !h.is_finite() || !(0.0..=360.0).contains(&h) {
            return Err(Reject::new(
                "out_of_bounds",
                "heading must be within 0..=360 degrees",
            ));
        }
    }
    if let Some(v) = o.speed {
        if !v.is_finite() || !(0.0..=limits.max_speed_mps).contains(&v) {
            let why = format!(
                "speed must be within 0..={} m/s (limits.max_speed_mps)",
                limits.max_speed_mps
            );
            return Err(Reject::new("out_of_bounds", why));
        }
    }
    if let Some(len) = o.length {
        if !len.is_finite() || !(0.0..=40.0).contains(&len) {
            let why = "length must be within 0..=40 m";
            return Err(Reject::new("out_of_bounds", why));
        }
    }
    if let Some(s) = o.pos_sigma_m {
        if !s.is_finite() || !(0.0..=MAX_POS_SIGMA_M).contains(&s) {
            let why = format!("pos_sigma_m must be within 0..={MAX_POS_SIGMA_M} m");
            return Err(Reject::new("out_of_bounds", why));
        }
    }
    Ok(())
}

/// The WGS84 position `e` metres east and `n` north of a reference, on the tangent plane there
/// ([`map_3d`]): how SDSM and CPM give their objects.
pub(crate) fn offset_position((lat0, lon0): (f64, f64), e: f64, n: f64) -> Position {
    let (lat, lon, _) = map_3d::enu2geodetic(
        e,
        n,
        0.0,
        lat0.to_radians(),
        lon0.to_radians(),
        0.0,
        map_3d::Ellipsoid::WGS84,
    );
    Position::Wgs84 {
        lat: lat.to_degrees(),
        lon: lon.to_degrees(),
    }
}

/// The one position pair of an update, finite and within bounds.
fn position(w: &WireUpdate, limits: &Limits) -> Result<Position, Reject> {
    let pairs = [(w.x, w.y), (w.e, w.n), (w.lat, w.lon)];
    let given: Vec<usize> = (0..3)
        .filter(|&k| pairs[k].0.is_some() || pairs[k].1.is_some())
        .collect();
    let [k] = given[..] else {
        return Err(Reject::new(
            "malformed",
            "an update has one position: x and y (road frame), e and n (site frame) or lat and lon (WGS84)",
        ));
    };
    let names = [("x", "y"), ("e", "n"), ("lat", "lon")][k];
    let (Some(a), Some(b)) = pairs[k] else {
        return Err(Reject::new(
            "malformed",
            format!("{} and {} go together", names.0, names.1),
        ));
    };
    for (name, val) in [(names.0, a), (names.1, b)] {
        if !val.is_finite() {
            let why = format!("{name} is not a finite number");
            return Err(Reject::new("non_finite", why));
        }
    }
    if k != 0 && w.lane.is_some() {
        return Err(Reject::new(
            "malformed",
            "the lane of an e/n or lat/lon update comes from the site map",
        ));
    }
    let l = limits;
    let (bounds, unit) = match k {
        0 => ([(l.x_min_m, l.x_max_m), (l.y_min_m, l.y_max_m)], "m"),
        1 => ([(-LOCAL_MAX_M, LOCAL_MAX_M); 2], "m"),
        _ => ([(-90.0, 90.0), (-180.0, 180.0)], "deg"),
    };
    for ((name, v), (lo, hi)) in [(names.0, a), (names.1, b)].into_iter().zip(bounds) {
        if !(lo..=hi).contains(&v) {
            let keys = match k {
                0 => format!(" (limits.{name}_min_m, limits.{name}_max_m)"),
                _ => String::new(),
            };
            let why = format!("{name} = {v} {unit} outside [{lo}, {hi}]{keys}");
            return Err(Reject::new("out_of_bounds", why));
        }
    }
    Ok(match k {
        0 => Position::Road {
            x: a,
            y: b,
            lane: road_lane(w.lane)?,
        },
        1 => Position::Local { e: a, n: b },
        _ => Position::Wgs84 { lat: a, lon: b },
    })
}

/// How far from its origin a local position may be: any projected grid (state plane, UTM
/// northings) fits, and squared distances stay far from overflow.
pub const LOCAL_MAX_M: f64 = 1e7;

fn road_lane(lane: Option<i64>) -> Result<Option<i32>, Reject> {
    match lane {
        None => Ok(None),
        Some(l) if (1..=64).contains(&l) => Ok(Some(l as i32)),
        Some(l) => Err(Reject::new(
            "out_of_bounds",
            format!("lane {l} outside 1..=64"),
        )),
    }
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

/// Time finite and within `limits`.
pub(crate) fn check_time(t: f64, limits: &Limits) -> Result<(), Reject> {
    if !t.is_finite() {
        return Err(Reject::new("non_finite", "t is not a finite number"));
    }
    let (lo, hi) = (limits.t_min_s, limits.t_max_s);
    if !(lo..=hi).contains(&t) {
        let why = format!("t = {t} s outside [{lo}, {hi}] (limits.t_min_s, limits.t_max_s)");
        return Err(Reject::new("out_of_bounds", why));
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

    fn ok(v: Value) -> Result<Observed, Reject> {
        observe(v, &Limits::default())
    }

    #[test]
    fn lane_edges() {
        let e = crate::config::ngsim_lane_edges();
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
                json!({"id": 1, "t": 1.0, "x": 5.0, "y": 1.0, "velocity": 3}),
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
    fn one_position_in_one_of_three_frames() {
        let l = Limits::default();
        let pos = |v: Value| observe(v, &l).map(|o| o.pos);
        assert_eq!(
            pos(json!({"id": 1, "t": 1.0, "e": 1.5e6, "n": -2.0})).unwrap(),
            Position::Local { e: 1.5e6, n: -2.0 }
        );
        assert_eq!(
            pos(json!({"id": 1, "t": 1.0, "lat": 37.8, "lon": -122.3, "heading": 350.0})).unwrap(),
            Position::Wgs84 {
                lat: 37.8,
                lon: -122.3
            }
        );
        let refused = [
            (json!({"id": 1, "t": 1.0}), "malformed"),
            (
                json!({"id": 1, "t": 1.0, "x": 1.0, "y": 2.0, "e": 3.0, "n": 4.0}),
                "malformed",
            ),
            (json!({"id": 1, "t": 1.0, "e": 3.0}), "malformed"),
            (
                json!({"id": 1, "t": 1.0, "lat": 91.0, "lon": 0.0}),
                "out_of_bounds",
            ),
            (
                json!({"id": 1, "t": 1.0, "lon": 181.0, "lat": 0.0}),
                "out_of_bounds",
            ),
            (
                json!({"id": 1, "t": 1.0, "e": 1e8, "n": 0.0}),
                "out_of_bounds",
            ),
            (
                json!({"id": 1, "t": 1.0, "e": 1.0, "n": 0.0, "lane": 2}),
                "malformed",
            ),
            (
                json!({"id": 1, "t": 1.0, "e": 1.0, "n": 0.0, "heading": 400.0}),
                "out_of_bounds",
            ),
            (
                json!({"id": 1, "t": 1.0, "e": 1.0, "n": 0.0, "speed": -1.0}),
                "out_of_bounds",
            ),
            (
                json!({"id": 1, "t": 1.0, "e": 1.0, "n": 0.0, "speed": 1e9}),
                "out_of_bounds",
            ),
            (
                json!({"id": 1, "t": 1.0, "e": 1.0, "n": 0.0, "pos_sigma_m": -0.5}),
                "out_of_bounds",
            ),
            (
                json!({"id": 1, "t": 1.0, "e": 1.0, "n": 0.0, "pos_sigma_m": 25.0}),
                "out_of_bounds",
            ),
        ];
        for (v, label) in refused {
            let r = observe(v.clone(), &l).unwrap_err();
            assert_eq!(r.label, label, "{v}: {}", r.reason);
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
