//! ETSI Collective Perception Messages (TS 103 324 v2.1.1), UPER-encoded as they leave a roadside
//! ITS station: a management container with the reference time and position, and a perceived
//! object container whose objects each carry their id, a measurement time offset, a position in
//! centimetres east and north of the reference (the CPM's ENU frame), and optionally a velocity, a
//! length and a class.
//!
//! The ASN.1 types and their codec are `c-its-parser`'s (generated from ETSI's modules, decoded by
//! `rasn`); the containers of a CPM are an open type, so the perceived object container is decoded
//! from its wrapper by its container id. Each object becomes one update in WGS84 at its own
//! measurement time (Unix seconds: the reference time is ITS time, milliseconds since 2004 with
//! leap seconds counted); its id is `station_id:object_id`. [`encode`] writes the same form, for
//! `deeptrack replay --send cpm` and the tests.

use c_its_parser::standards::cdd_2_2_1::etsi_its_cdd as cdd;
use c_its_parser::standards::cpm_2_1_1::cpm_pdu_descriptions as pdu;
use c_its_parser::standards::cpm_2_1_1::cpm_perceived_object_container::{
    PerceivedObjectContainer, PerceivedObjects,
};

use super::{check_motion, check_time, offset_position, sigma_of_95, Message, Observed, Reject};
use crate::config::Limits;

/// `messageId` of a CPM (ETSI TS 102 894-2).
const MESSAGE_ID: u8 = 14;
/// `protocolVersion` of TS 103 324 v2.1.1.
const PROTOCOL_VERSION: u8 = 2;
const PERCEIVED_OBJECT_CONTAINER: u8 = 5;
/// 2004-01-01T00:00:00Z, the ITS epoch, in Unix seconds.
pub const ITS_EPOCH_UNIX_S: i64 = 1_072_915_200;
/// The leap seconds inserted since the ITS epoch (IERS Bulletin C), as the Unix second at which each
/// took effect: ITS time counts them, Unix time does not.
const LEAP_SECONDS_UNIX: [i64; 5] = [
    1_136_073_600, // 2006-01-01
    1_230_768_000, // 2009-01-01
    1_341_100_800, // 2012-07-01
    1_435_708_800, // 2015-07-01
    1_483_228_800, // 2017-01-01
];

/// Unix seconds of an ITS time stamp (milliseconds since 2004, leap seconds counted).
pub fn unix_of_its(its_ms: u64) -> f64 {
    let elapsed = its_ms as f64 / 1000.0;
    let leaps = LEAP_SECONDS_UNIX
        .iter()
        .enumerate()
        .filter(|&(k, &u)| elapsed >= (u - ITS_EPOCH_UNIX_S + k as i64 + 1) as f64)
        .count();
    ITS_EPOCH_UNIX_S as f64 + elapsed - leaps as f64
}

/// The ITS time stamp of a Unix time (milliseconds, rounded).
pub fn its_of_unix(unix_s: f64) -> u64 {
    let leaps = LEAP_SECONDS_UNIX
        .iter()
        .filter(|&&u| unix_s >= u as f64)
        .count();
    ((unix_s - ITS_EPOCH_UNIX_S as f64 + leaps as f64) * 1000.0).round() as u64
}

/// The updates of one UPER-encoded CPM: one per perceived object, each checked on its own; and
/// the message's reference time. A message that does not decode is refused as a whole.
pub fn message(bytes: &[u8], limits: &Limits) -> Message {
    match decode(bytes) {
        Ok((station, t0, ref_pos, objects)) => Message {
            sent: Some(t0),
            updates: objects
                .iter()
                .map(|o| object(station, t0, ref_pos, o, limits))
                .collect(),
        },
        Err(r) => Message::refused(r),
    }
}

type Decoded = (u32, f64, (f64, f64), Vec<cdd::PerceivedObject>);

/// The station, reference time (Unix s), reference position (degrees) and objects of a CPM.
fn decode(bytes: &[u8]) -> Result<Decoded, Reject> {
    let bad = |what: String| Reject::new("malformed", format!("CPM: {what}"));
    let cpm: pdu::CollectivePerceptionMessage =
        rasn::uper::decode(bytes).map_err(|e| bad(format!("not a UPER CPM v2.1.1 ({e})")))?;
    let h = &cpm.header;
    if (h.message_id.0, h.protocol_version.0) != (MESSAGE_ID, PROTOCOL_VERSION) {
        return Err(bad(format!(
            "messageId {} protocolVersion {}: a CPM is 14, version 2 (TS 103 324 v2.1.1)",
            h.message_id.0, h.protocol_version.0
        )));
    }
    let mc = &cpm.payload.management_container;
    let (lat, lon) = (
        mc.reference_position.latitude.0,
        mc.reference_position.longitude.0,
    );
    if lat.abs() > 900_000_000 || lon.abs() > 1_800_000_000 {
        let why = "CPM: referencePosition is unavailable or not a position";
        return Err(Reject::new("out_of_bounds", why));
    }
    let mut objects = Vec::new();
    for c in &cpm.payload.cpm_containers.0 .0 {
        if c.container_id.0 == PERCEIVED_OBJECT_CONTAINER {
            let poc: PerceivedObjectContainer = rasn::uper::decode(c.container_data.as_bytes())
                .map_err(|e| bad(format!("perceived object container ({e})")))?;
            objects.extend(poc.perceived_objects.0);
        }
    }
    let t0 = unix_of_its(mc.reference_time.0);
    let ref_pos = (lat as f64 * 1e-7, lon as f64 * 1e-7);
    Ok((h.station_id.0, t0, ref_pos, objects))
}

fn object(
    station: u32,
    t0: f64,
    ref_pos: (f64, f64),
    o: &cdd::PerceivedObject,
    limits: &Limits,
) -> Result<Observed, Reject> {
    let Some(id) = &o.object_id else {
        let why = "CPM: an object without objectId cannot be tracked";
        return Err(Reject::new("bad_id", why));
    };
    let t = t0 + o.measurement_delta_time.0 as f64 / 1000.0;
    check_time(t, limits)?;
    let (x, y) = (
        o.position.x_coordinate.value.0,
        o.position.y_coordinate.value.0,
    );
    // the ends of CartesianCoordinateLarge mean "out of range", not a position
    if [x, y].iter().any(|v| !(-131_071..=131_070).contains(v)) {
        let why = "CPM: object position out of range (beyond ±1310 m of the reference)";
        return Err(Reject::new("out_of_bounds", why));
    }
    let (heading, speed) = motion(o.velocity.as_ref());
    let length = o
        .object_dimension_x
        .as_ref()
        .map(|d| d.value.0 as f64 / 10.0);
    let ob = Observed {
        id: format!("{station}:{}", id.0),
        t,
        pos: offset_position(ref_pos, x as f64 / 100.0, y as f64 / 100.0),
        heading,
        speed,
        length,
        class: Some(class(o.classification.as_ref()).into()),
        pos_sigma_m: sigma(&o.position),
    };
    check_motion(&ob, limits)?;
    Ok(ob)
}

/// The 1-sigma position error of a CPM position, from its larger 95 % confidence (cm; 4095 is "out
/// of range", 4096 "unavailable").
fn sigma(p: &cdd::CartesianPosition3dWithConfidence) -> Option<f64> {
    let c = p.x_coordinate.confidence.0.max(p.y_coordinate.confidence.0);
    (c < 4095).then(|| sigma_of_95(c as f64 / 100.0))
}

/// Below this speed a velocity's direction is noise, not a heading.
const MIN_HEADING_SPEED_MPS: f64 = 1.0;

/// Heading (degrees clockwise from north) and speed (m/s) of a CPM velocity, each when available:
/// a Cartesian velocity is east/north, a polar one counts its direction counter-clockwise from east.
fn motion(v: Option<&cdd::Velocity3dWithConfidence>) -> (Option<f64>, Option<f64>) {
    const UNAVAILABLE: i32 = 16_383;
    let (speed, dir_ccw_east) = match v {
        None => return (None, None),
        Some(cdd::Velocity3dWithConfidence::cartesianVelocity(c)) => {
            let (vx, vy) = (c.x_velocity.value.0 as i32, c.y_velocity.value.0 as i32);
            if vx.abs() >= UNAVAILABLE || vy.abs() >= UNAVAILABLE {
                return (None, None);
            }
            let (vx, vy) = (vx as f64 / 100.0, vy as f64 / 100.0);
            (vx.hypot(vy), Some(vy.atan2(vx).to_degrees()))
        }
        Some(cdd::Velocity3dWithConfidence::polarVelocity(p)) => {
            let s = p.velocity_magnitude.speed_value.0 as i32;
            if s >= UNAVAILABLE {
                return (None, None);
            }
            let a = p.velocity_direction.value.0;
            (s as f64 / 100.0, (a < 3600).then_some(a as f64 / 10.0))
        }
    };
    let heading = dir_ccw_east
        .filter(|_| speed >= MIN_HEADING_SPEED_MPS)
        .map(|a| (90.0 - a).rem_euclid(360.0));
    (heading, Some(speed))
}

/// The class an object travels with, in the names recordings use.
fn class(c: Option<&cdd::ObjectClassDescription>) -> &'static str {
    let Some(best) = c.and_then(|c| c.0.iter().max_by_key(|k| k.confidence.0)) else {
        return "unknown";
    };
    match &best.object_class {
        cdd::ObjectClass::vehicleSubClass(t) => match t.0 {
            0 => "unknown",
            1 | 2 | 12 => "vru",
            3 | 4 => "motorcycle",
            5 => "car",
            6 => "bus",
            7..=9 => "truck",
            13 => "animal",
            _ => "vehicle",
        },
        cdd::ObjectClass::vruSubClass(_) | cdd::ObjectClass::groupSubClass(_) => "vru",
        _ => "unknown",
    }
}

/// One object of a CPM to write: its id, measurement time (Unix s), position east/north of the
/// reference (m) and, when known, velocity east/north (m/s).
#[derive(Debug, Clone, Copy)]
pub struct Object {
    pub id: u16,
    pub t: f64,
    pub east: f64,
    pub north: f64,
    pub velocity: Option<(f64, f64)>,
}

/// A UPER CPM of a roadside station at `ref_pos` (degrees), reference time `t0` (Unix s); an error
/// where the objects do not fit a CPM (more than 255, beyond ±1310 m or ±2 s of the reference).
pub fn encode(
    station: u32,
    t0: f64,
    ref_pos: (f64, f64),
    objects: &[Object],
) -> anyhow::Result<Vec<u8>> {
    anyhow::ensure!(objects.len() <= 255, "a CPM holds at most 255 objects");
    let cm = |m: f64| (-131_072.0..=131_071.0).contains(&(m * 100.0).round());
    for o in objects {
        let ms = ((o.t - t0) * 1000.0).round();
        anyhow::ensure!(
            cm(o.east) && cm(o.north) && (-2048.0..=2047.0).contains(&ms),
            "object {} is beyond a CPM's ±1310 m and ±2 s of its reference",
            o.id
        );
    }
    let cm = |m: f64| {
        let c = cdd::CoordinateConfidence(10);
        cdd::CartesianCoordinateWithConfidence::new(
            cdd::CartesianCoordinateLarge((m * 100.0).round() as i32),
            c,
        )
    };
    let objs: Vec<cdd::PerceivedObject> = objects
        .iter()
        .map(|o| {
            let dt = ((o.t - t0) * 1000.0).round() as i16;
            let pos = cdd::CartesianPosition3dWithConfidence::new(cm(o.east), cm(o.north), None);
            let vel = o.velocity.map(|(ve, vn)| {
                let comp = |v: f64| {
                    cdd::VelocityComponent::new(
                        cdd::VelocityComponentValue((v * 100.0).round() as i16),
                        cdd::SpeedConfidence(10),
                    )
                };
                cdd::Velocity3dWithConfidence::cartesianVelocity(cdd::VelocityCartesian::new(
                    comp(ve),
                    comp(vn),
                    None,
                ))
            });
            perceived(o.id, dt, pos, vel)
        })
        .collect();
    let n = objs.len() as u8;
    let poc = PerceivedObjectContainer::new(cdd::CardinalNumber1B(n), PerceivedObjects(objs));
    let data = rasn::uper::encode(&poc).map_err(|e| anyhow::anyhow!("CPM objects: {e}"))?;
    let wrapped = pdu::WrappedCpmContainer::new(
        pdu::CpmContainerId(PERCEIVED_OBJECT_CONTAINER),
        rasn::types::Any::new(data),
    );
    let header = cdd::ItsPduHeader::new(
        cdd::OrdinalNumber1B(PROTOCOL_VERSION),
        cdd::MessageId(MESSAGE_ID),
        cdd::StationId(station),
    );
    let cpm = pdu::CollectivePerceptionMessage::new(
        header,
        pdu::CpmPayload::new(
            management(t0, ref_pos),
            pdu::ConstraintWrappedCpmContainers(pdu::WrappedCpmContainers(vec![wrapped])),
        ),
    );
    rasn::uper::encode(&cpm).map_err(|e| anyhow::anyhow!("CPM: {e}"))
}

fn management(t0: f64, (lat, lon): (f64, f64)) -> pdu::ManagementContainer {
    let unknown_ellipse = cdd::PosConfidenceEllipse::new(
        cdd::SemiAxisLength(4095),
        cdd::SemiAxisLength(4095),
        cdd::HeadingValue(3601),
    );
    let altitude = cdd::Altitude::new(
        cdd::AltitudeValue(800_001),
        cdd::AltitudeConfidence::unavailable,
    );
    let reference = cdd::ReferencePosition::new(
        cdd::Latitude((lat * 1e7).round() as i32),
        cdd::Longitude((lon * 1e7).round() as i32),
        unknown_ellipse,
        altitude,
    );
    pdu::ManagementContainer::new(cdd::TimestampIts(its_of_unix(t0)), reference, None, None)
}

fn perceived(
    id: u16,
    dt_ms: i16,
    position: cdd::CartesianPosition3dWithConfidence,
    velocity: Option<cdd::Velocity3dWithConfidence>,
) -> cdd::PerceivedObject {
    cdd::PerceivedObject::new(
        Some(cdd::Identifier2B(id)),
        cdd::DeltaTimeMilliSecondSigned(dt_ms),
        position,
        velocity,
        None,
        None,
        None,
        None,
        None,
        None,
        None,
        None,
        None,
        None,
        None,
        None,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ingest::Position;

    const REF: (f64, f64) = (37.8367, -122.2994);

    #[test]
    fn its_time_counts_leap_seconds() {
        // 2026-12-16 13:05:07.250 UTC: five leap seconds since 2004
        let unix = 1_797_426_307.25;
        assert_eq!(
            its_of_unix(unix),
            ((unix - 1_072_915_200.0 + 5.0) * 1000.0) as u64
        );
        assert_eq!(unix_of_its(its_of_unix(unix)), unix);
        // 2005: none yet
        assert_eq!(its_of_unix(1_104_537_600.0), 31_622_400_000);
        for u in [1_136_073_599.0, 1_136_073_600.0, 1_483_228_800.5, 1.9e9] {
            assert_eq!(unix_of_its(its_of_unix(u)), u, "{u}");
        }
    }

    #[test]
    fn objects_become_updates_at_their_measurement_time() {
        let t0 = 1_797_426_307.25;
        let objects = [
            Object {
                id: 7,
                t: t0 - 0.1,
                east: 100.0,
                north: -5.5,
                velocity: Some((25.0, 0.0)),
            },
            Object {
                id: 8,
                t: t0,
                east: 0.0,
                north: 0.0,
                velocity: Some((0.1, 0.1)),
            },
        ];
        let bytes = encode(4242, t0, REF, &objects).unwrap();
        let m = message(&bytes, &Limits::default());
        assert_eq!(m.sent, Some(t0));
        let a = m.updates[0].as_ref().unwrap();
        assert_eq!(a.id, "4242:7");
        assert!((a.t - (t0 - 0.1)).abs() < 1e-6, "{}", a.t);
        assert_eq!((a.heading, a.speed), (Some(90.0), Some(25.0)));
        // encode writes a 10 cm 95 % confidence
        assert!((a.pos_sigma_m.unwrap() - 0.1 / 1.96).abs() < 1e-12);
        let Position::Wgs84 { lat, lon } = a.pos else {
            panic!()
        };
        let f = crate::site::Frame::new(Some(REF), 0.0);
        let (e, n) = f.local_of_wgs84(lat, lon).unwrap();
        assert!(
            (e - 100.0).abs() < 1e-6 && (n + 5.5).abs() < 1e-6,
            "{e} {n}"
        );
        // too slow for its direction to be a heading
        let b = m.updates[1].as_ref().unwrap();
        assert_eq!(b.heading, None);
        assert!((b.speed.unwrap() - 0.1414).abs() < 1e-3);
    }

    #[test]
    fn hostile_bytes_are_refused_not_panicked_on() {
        let l = Limits::default();
        let good = encode(1, 1.8e9, REF, &[]).unwrap();
        let label = |b: &[u8]| {
            let m = message(b, &l);
            m.updates[0].as_ref().map(|_| ()).unwrap_err().label
        };
        assert_eq!(label(b""), "malformed");
        assert_eq!(label(b"{\"id\": 1}"), "malformed");
        for cut in 0..good.len() {
            assert_eq!(label(&good[..cut]), "malformed", "cut at {cut}");
        }
        let mut rng = 0x2545_f491_4f6c_dd1du64;
        for _ in 0..20_000 {
            let n = (rng % 64) as usize;
            let bytes: Vec<u8> = (0..n)
                .map(|_| {
                    rng ^= rng << 13;
                    rng ^= rng >> 7;
                    rng ^= rng << 17;
                    rng as u8
                })
                .collect();
            let m = message(&bytes, &l);
            assert!(m.updates.len() <= 255);
        }
        // protocolVersion 1 is CPM v1 (TR 103 562), another message
        let mut v1: pdu::CollectivePerceptionMessage = rasn::uper::decode(&good).unwrap();
        v1.header.protocol_version = cdd::OrdinalNumber1B(1);
        assert_eq!(label(&rasn::uper::encode(&v1).unwrap()), "malformed");
    }

    #[test]
    fn an_object_without_id_or_out_of_range_is_refused_alone() {
        let t0 = 1.8e9;
        let far = Object {
            id: 1,
            t: t0,
            east: 1310.71,
            north: 0.0,
            velocity: None,
        };
        let near = Object {
            id: 2,
            east: 3.0,
            ..far
        };
        let m = message(
            &encode(1, t0, REF, &[far, near]).unwrap(),
            &Limits::default(),
        );
        let beyond = Object {
            east: 1320.0,
            ..far
        };
        assert!(encode(1, t0, REF, &[beyond]).is_err());
        assert_eq!(m.updates[0].as_ref().unwrap_err().label, "out_of_bounds");
        assert!(m.updates[1].is_ok());
    }
}
