//! SAE J3224 Sensor Data Sharing Messages, in the JSON form roadside stacks emit (CARMA Streets'
//! `sensor_data_sharing_msg`): a reference position (J2735 units: 1e-7 degree), a time stamp
//! (DDateTime: year … second in milliseconds, offset in minutes), and per object its id, type,
//! position offset east/north of the reference (0.1 m), measurement time offset (ms), heading
//! (0.0125 degree), speed (0.02 m/s) and position confidence (J2735 PositionConfidence).
//!
//! Each object becomes one update in WGS84 (the offsets are east/north on the tangent plane at the
//! reference, [`map_3d`]); its sample time is the message time plus its own measurement offset, in
//! seconds since the Unix epoch, so the scene clock runs on the sender's time. An object's id is
//! `source_id:object_id`. A message is recognised by its `sdsm_time_stamp` and `objects`.

use serde::Deserialize;
use serde_json::Value;

use super::{check_motion, check_time, offset_position, sigma_of_95, Message, Observed, Reject};
use crate::config::Limits;

/// J3224 allows 255 objects a message.
pub const MAX_OBJECTS: usize = 255;

#[derive(Deserialize)]
struct Sdsm {
    source_id: String,
    ref_pos: RefPos,
    sdsm_time_stamp: DDateTime,
    objects: Vec<Object>,
}

#[derive(Deserialize)]
struct RefPos {
    lat: i64,
    long: i64,
}

#[derive(Deserialize)]
struct DDateTime {
    year: i32,
    month: u8,
    day: u8,
    hour: u8,
    minute: u8,
    /// Milliseconds within the minute (0..=60999: a leap second).
    second: u32,
    /// Minutes from UTC.
    #[serde(default)]
    offset: i32,
}

#[derive(Deserialize)]
struct Object {
    detected_object_data: ObjectData,
}

#[derive(Deserialize)]
struct ObjectData {
    detected_object_common_data: Common,
}

#[derive(Deserialize)]
struct Common {
    object_id: u16,
    #[serde(default)]
    obj_type: u8,
    measurement_time: i32,
    pos: Offset,
    heading: Option<u32>,
    speed: Option<u32>,
    pos_confidence: Option<PosConfidence>,
}

/// J2735 PositionConfidenceSet; `pos` is the PositionConfidence enumeration (0 unavailable, 1 =
/// 500 m … 15 = 1 cm).
#[derive(Deserialize)]
struct PosConfidence {
    pos: u8,
}

/// PositionConfidence 1..=15 in metres.
const POSITION_CONFIDENCE_M: [f64; 15] = [
    500.0, 200.0, 100.0, 50.0, 20.0, 10.0, 5.0, 2.0, 1.0, 0.5, 0.2, 0.1, 0.05, 0.02, 0.01,
];

/// The 1-sigma position error an object's confidence stands for, read as a 95 % bound like every
/// J2735 confidence (none when unavailable or out of the enumeration).
fn sigma(c: Option<&PosConfidence>) -> Option<f64> {
    let k = c?.pos as usize;
    let m = POSITION_CONFIDENCE_M.get(k.checked_sub(1)?)?;
    Some(sigma_of_95(*m))
}

#[derive(Deserialize)]
struct Offset {
    offset_x: i32,
    offset_y: i32,
}

/// Whether a body element is an SDSM rather than one update.
pub fn is_sdsm(v: &Value) -> bool {
    v.get("sdsm_time_stamp").is_some() && v.get("objects").is_some()
}

/// The updates of one SDSM: one per object, each checked on its own; and the message's own time
/// stamp (Unix seconds).
pub fn message(v: Value, limits: &Limits) -> Message {
    let m: Sdsm = match serde_json::from_value(v) {
        Ok(m) => m,
        Err(e) => return Message::refused(Reject::new("malformed", format!("SDSM: {e}"))),
    };
    match header(&m) {
        Ok((t0, ref_pos)) => {
            let objects = m.objects.iter().map(|o| {
                let c = &o.detected_object_data.detected_object_common_data;
                object(&m.source_id, t0, ref_pos, c, limits)
            });
            Message {
                sent: Some(t0),
                updates: objects.collect(),
            }
        }
        Err(r) => Message::refused(r),
    }
}

/// The message time (Unix seconds) and reference position (degrees).
fn header(m: &Sdsm) -> Result<(f64, (f64, f64)), Reject> {
    if m.objects.len() > MAX_OBJECTS {
        let why = format!(
            "SDSM: {} objects, J3224 allows {MAX_OBJECTS}",
            m.objects.len()
        );
        return Err(Reject::new("malformed", why));
    }
    if m.source_id.is_empty()
        || m.source_id.len() > 32
        || m.source_id.chars().any(|c| c.is_control())
    {
        return Err(Reject::new(
            "bad_id",
            "SDSM: source_id must be 1..=32 printable characters",
        ));
    }
    let (lat, lon) = (m.ref_pos.lat as f64 * 1e-7, m.ref_pos.long as f64 * 1e-7);
    if !(-90.0..=90.0).contains(&lat) || !(-180.0..=180.0).contains(&lon) {
        return Err(Reject::new(
            "out_of_bounds",
            "SDSM: ref_pos is not a position (J2735 lat/long, 1e-7 degree)",
        ));
    }
    Ok((unix_seconds(&m.sdsm_time_stamp)?, (lat, lon)))
}

fn unix_seconds(d: &DDateTime) -> Result<f64, Reject> {
    let bad = |what: &str| Reject::new("malformed", format!("SDSM: sdsm_time_stamp {what}"));
    let month = time::Month::try_from(d.month).map_err(|_| bad("month"))?;
    let date = time::Date::from_calendar_date(d.year, month, d.day).map_err(|_| bad("date"))?;
    let t = time::Time::from_hms(d.hour, d.minute, 0).map_err(|_| bad("time"))?;
    if d.second > 60_999 || !(-840..=840).contains(&d.offset) {
        return Err(bad("second or offset"));
    }
    let minute = time::PrimitiveDateTime::new(date, t)
        .assume_utc()
        .unix_timestamp();
    Ok((minute - d.offset as i64 * 60) as f64 + d.second as f64 / 1000.0)
}

fn object(
    source: &str,
    t0: f64,
    ref_pos: (f64, f64),
    c: &Common,
    limits: &Limits,
) -> Result<Observed, Reject> {
    if !(-1500..=1500).contains(&c.measurement_time) {
        let why = "SDSM: measurement_time must be within -1500..=1500 ms";
        return Err(Reject::new("out_of_bounds", why));
    }
    let t = t0 + c.measurement_time as f64 / 1000.0;
    check_time(t, limits)?;
    let (e, n) = (c.pos.offset_x as f64 / 10.0, c.pos.offset_y as f64 / 10.0);
    // J2735: heading 28800 and speed 8191 are "unavailable"
    let heading = c.heading.filter(|&h| h < 28_800).map(|h| h as f64 * 0.0125);
    let speed = c.speed.filter(|&v| v < 8_191).map(|v| v as f64 * 0.02);
    let class = match c.obj_type {
        1 => "vehicle",
        2 => "vru",
        3 => "animal",
        _ => "unknown",
    };
    let o = Observed {
        id: format!("{source}:{}", c.object_id),
        t,
        pos: offset_position(ref_pos, e, n),
        heading,
        speed,
        length: None,
        class: Some(class.into()),
        pos_sigma_m: sigma(c.pos_confidence.as_ref()),
    };
    check_motion(&o, limits)?;
    Ok(o)
}

/// An SDSM of source `source` at `ref_pos` (degrees, written in 1e-7 degree: give a rounded one
/// for exact offsets) and time `t0` (Unix s, written in ms), in the JSON form this module reads;
/// each object's offsets in 0.1 m and measurement time in ms. An error where the objects do not
/// fit an SDSM (more than 255, an offset beyond ±3276.7 m, a time beyond ±1.5 s of `t0`).
pub fn encode(
    source: &str,
    t0: f64,
    ref_pos: (f64, f64),
    objects: &[super::cpm::Object],
) -> anyhow::Result<Value> {
    anyhow::ensure!(
        objects.len() <= MAX_OBJECTS,
        "an SDSM holds at most {MAX_OBJECTS} objects"
    );
    let t_ms = (t0 * 1000.0).round() as i64;
    let at = time::OffsetDateTime::from_unix_timestamp(t_ms.div_euclid(1000))?;
    let second_ms = at.second() as i64 * 1000 + t_ms.rem_euclid(1000);
    let objs = objects
        .iter()
        .map(|o| {
            let dt = (o.t * 1000.0).round() as i64 - t_ms;
            let dm = |m: f64| (m * 10.0).round();
            anyhow::ensure!(
                (-1500..=1500).contains(&dt)
                    && dm(o.east).abs() <= 32_767.0
                    && dm(o.north).abs() <= 32_767.0,
                "object {} is beyond an SDSM's ±3276.7 m and ±1.5 s of its reference",
                o.id
            );
            let mut c = serde_json::json!({
                "object_id": o.id, "obj_type": 1, "measurement_time": dt,
                "pos": {"offset_x": dm(o.east) as i32, "offset_y": dm(o.north) as i32, "offset_z": 0},
            });
            if let Some((ve, vn)) = o.velocity {
                let heading = ve.atan2(vn).to_degrees().rem_euclid(360.0);
                c["heading"] = ((heading / 0.0125).round() as u32 % 28_800).into();
                c["speed"] = ((ve.hypot(vn) / 0.02).round().min(8_190.0) as u32).into();
            }
            Ok(serde_json::json!({"detected_object_data": {"detected_object_common_data": c}}))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(serde_json::json!({
        "msg_cnt": 1, "source_id": source, "equipment_type": 1,
        "ref_pos": {"lat": (ref_pos.0 * 1e7).round() as i64,
                    "long": (ref_pos.1 * 1e7).round() as i64, "elevation": 0},
        "sdsm_time_stamp": {"year": at.year(), "month": at.month() as u8, "day": at.day(),
                            "hour": at.hour(), "minute": at.minute(), "second": second_ms,
                            "offset": 0},
        "objects": objs,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ingest::Position;
    use serde_json::json;

    fn sdsm(objects: Value) -> Value {
        json!({
            "equipment_type": 1, "msg_cnt": 1, "source_id": "01020304",
            "ref_pos": {"lat": 378367000, "long": -1222994000, "elevation": 30},
            "sdsm_time_stamp": {"year": 2026, "month": 12, "day": 16, "hour": 13,
                                "minute": 5, "second": 7250, "offset": 0},
            "objects": objects,
        })
    }

    fn obj(id: u16, dt_ms: i32, x: i32, y: i32) -> Value {
        json!({"detected_object_data": {"detected_object_common_data": {
            "object_id": id, "obj_type": 1, "measurement_time": dt_ms,
            "pos": {"offset_x": x, "offset_y": y, "offset_z": 0},
            "heading": 7200, "speed": 1250, "time_confidence": 2}}})
    }

    /// The position lies 100 m east and 5.5 m south of the tests' reference position.
    fn assert_at_100_east_5_5_south(pos: &Position) {
        let Position::Wgs84 { lat, lon } = *pos else {
            panic!("{pos:?} is not WGS84")
        };
        let f = crate::site::Frame::new(Some((37.8367, -122.2994)), 0.0);
        let (e, n) = f.local_of_wgs84(lat, lon).unwrap();
        assert!(
            (e - 100.0).abs() < 1e-6 && (n + 5.5).abs() < 1e-6,
            "{e} {n}"
        );
    }

    #[test]
    fn objects_become_updates_at_their_measurement_time() {
        let v = sdsm(json!([obj(7, -100, 1000, -55), obj(8, 0, 0, 0)]));
        assert!(is_sdsm(&v));
        let Message { sent, updates: out } = message(v, &Limits::default());
        assert_eq!(sent, Some(1_797_426_307.25));
        let a = out[0].as_ref().unwrap();
        // 2026-12-16 13:05:07.250 UTC
        assert!((a.t - (1_797_426_307.25 - 0.1)).abs() < 1e-6, "{}", a.t);
        assert_eq!(a.id, "01020304:7");
        assert_eq!((a.heading, a.speed), (Some(90.0), Some(25.0)));
        assert_eq!(a.class.as_deref(), Some("vehicle"));
        // 100 m east, 5.5 m south of the reference
        assert_at_100_east_5_5_south(&a.pos);
        let Position::Wgs84 { lat, lon } = out[1].as_ref().unwrap().pos else {
            panic!()
        };
        assert!((lat - 37.8367).abs() < 1e-12 && (lon + 122.2994).abs() < 1e-12);
    }

    #[test]
    fn what_encode_writes_reads_back() {
        let obj = crate::ingest::cpm::Object {
            id: 12,
            t: 1_797_426_307.15,
            east: 100.04,
            north: -5.5,
            velocity: Some((20.0, 0.0)),
        };
        let v = encode("rsu9", 1_797_426_307.25, (37.8367, -122.2994), &[obj]).unwrap();
        let Message { sent, updates } = message(v, &Limits::default());
        assert_eq!(sent, Some(1_797_426_307.25));
        let a = updates[0].as_ref().unwrap();
        assert_eq!(a.id, "rsu9:12");
        assert!((a.t - 1_797_426_307.15).abs() < 1e-6, "{}", a.t);
        assert_eq!((a.heading, a.speed), (Some(90.0), Some(20.0)));
        // 100.04 m east written in 0.1 m units
        assert_at_100_east_5_5_south(&a.pos);
        let far = crate::ingest::cpm::Object {
            east: 3300.0,
            ..obj
        };
        assert!(encode("rsu9", 1_797_426_307.25, (37.8, -122.3), &[far]).is_err());
        let late = crate::ingest::cpm::Object {
            t: 1_797_426_309.0,
            ..obj
        };
        assert!(encode("rsu9", 1_797_426_307.25, (37.8, -122.3), &[late]).is_err());
    }

    #[test]
    fn position_confidence_becomes_a_sigma() {
        let with = |pos: Value| {
            let mut o = obj(1, 0, 0, 0);
            o["detected_object_data"]["detected_object_common_data"]["pos_confidence"] =
                json!({"pos": pos, "elevation": 5});
            message(sdsm(json!([o])), &Limits::default()).updates[0]
                .as_ref()
                .unwrap()
                .pos_sigma_m
        };
        // a1m (9): 1 m at 95 %
        assert!((with(json!(9)).unwrap() - 1.0 / 1.96).abs() < 1e-12);
        assert!((with(json!(15)).unwrap() - 0.01 / 1.96).abs() < 1e-12);
        // a500m (1) is held at the largest sigma matching takes, not refused
        assert_eq!(with(json!(1)), Some(crate::ingest::MAX_POS_SIGMA_M));
        assert_eq!(with(json!(0)), None, "unavailable");
        assert_eq!(with(json!(16)), None, "beyond the enumeration");
        let mut huge = obj(1, 0, 0, 0);
        huge["detected_object_data"]["detected_object_common_data"]["pos_confidence"] =
            json!({"pos": 300});
        let refused = message(sdsm(json!([huge])), &Limits::default()).updates;
        assert_eq!(refused[0].as_ref().unwrap_err().label, "malformed");
        assert_eq!(
            message(sdsm(json!([obj(1, 0, 0, 0)])), &Limits::default()).updates[0]
                .as_ref()
                .unwrap()
                .pos_sigma_m,
            None,
            "no pos_confidence"
        );
    }

    #[test]
    fn bad_messages_and_objects_are_refused_on_their_own() {
        let mut v = sdsm(json!([obj(1, 2000, 0, 0), obj(2, 0, 0, 0)]));
        let out = message(v.clone(), &Limits::default()).updates;
        assert_eq!(out[0].as_ref().unwrap_err().label, "out_of_bounds");
        assert!(out[1].is_ok());
        v["sdsm_time_stamp"]["month"] = json!(13);
        assert_eq!(
            message(v.clone(), &Limits::default()).updates[0]
                .as_ref()
                .unwrap_err()
                .label,
            "malformed"
        );
        v["sdsm_time_stamp"]["month"] = json!(12);
        v["ref_pos"]["lat"] = json!(900_000_001);
        assert_eq!(
            message(v.clone(), &Limits::default()).updates[0]
                .as_ref()
                .unwrap_err()
                .label,
            "out_of_bounds"
        );
        let many = sdsm(Value::Array((0..256).map(|k| obj(k, 0, 0, 0)).collect()));
        assert_eq!(
            message(many, &Limits::default()).updates.len(),
            1,
            "refused whole"
        );
    }
}
