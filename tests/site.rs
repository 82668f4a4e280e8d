//! The site layer on the example site (deploy/site): map matching on a curved two-direction road
//! with ramps, the map in either frame, predictions back on the map, and bad maps refused.

mod common;

use common::root;
use deeptrack::config::{Config, SiteConfig};
use deeptrack::ingest::cpm;
use deeptrack::site::{self, Site};
use futures::{SinkExt, StreamExt};
use tokio_tungstenite::tungstenite::Message;

fn example_cfg() -> SiteConfig {
    let path = root().join("deploy/site/config.toml");
    let mut c = Config::from_file(&path).expect("example config").site;
    c.map_file = root().join(&c.map_file).display().to_string();
    c
}

fn example() -> Site {
    Site::load(&example_cfg()).expect("loads").expect("a map")
}

/// Where lane `lane` (1 = leftmost) of carriageway `cw` has its centre at arc length `s`.
fn lane_centre(site: &Site, cw: u16, s: f64, lane: usize) -> (f64, f64) {
    let edges = &site.carriageways[cw as usize].edges;
    let d = 0.5 * (edges[lane - 1] + edges[lane]);
    let w = site.world(cw, d, s, (1.0, 1.0, 0.0));
    (w.e, w.n)
}

#[test]
fn every_lane_of_both_directions_matches_back_on_the_curve() {
    let site = example();
    assert_eq!(site.carriageways.len(), 2);
    let (mut n, mut right) = (0, 0);
    for cw in [0u16, 1] {
        let c = &site.carriageways[cw as usize];
        let len = c.line.length();
        assert!(len > 1300.0, "{} is {len} m", c.name);
        for lane in 1..=3 {
            for k in 0..=130 {
                let s = 5.0 + k as f64 * (len - 10.0) / 130.0;
                let p = lane_centre(&site, cw, s, lane);
                let m = site.locate(p, None, None).unwrap();
                n += 1;
                // where the strips of two segments overlap inside a bend, the nearer one wins:
                // the same point, an s a few centimetres apart
                let back = site.world(m.carriageway, m.d, m.s, (1.0, 1.0, 0.0));
                let same_point = (back.e - p.0).hypot(back.n - p.1) < 1e-6;
                if m.carriageway == cw
                    && m.lane == lane as i32
                    && (m.s - s).abs() < 0.2
                    && same_point
                {
                    right += 1;
                }
            }
        }
    }
    assert_eq!(
        right, n,
        "{right} of {n} lane centres matched to their lane and s"
    );
}

#[test]
fn the_ramp_lane_exists_on_its_stretches_only() {
    let site = example();
    let on_ramp = lane_centre(&site, 0, 300.0, 4);
    assert_eq!(site.locate(on_ramp, None, None).unwrap().lane, 4);
    let off_ramp = lane_centre(&site, 0, 1200.0, 4);
    assert_eq!(site.locate(off_ramp, None, None).unwrap().lane, 4);
    let between = lane_centre(&site, 0, 800.0, 4);
    let r = site.locate(between, None, None).unwrap_err();
    assert_eq!(r.label, "off_map", "{}", r.reason);
}

#[test]
fn headings_choose_and_refuse() {
    let site = example();
    let p = lane_centre(&site, 0, 100.0, 2); // eastbound, on the straight: heading 90
    assert_eq!(site.locate(p, Some(95.0), None).unwrap().carriageway, 0);
    let r = site.locate(p, Some(270.0), None).unwrap_err();
    assert_eq!(r.label, "implausible_heading", "{}", r.reason);
    assert!(r.reason.contains("eastbound"), "{}", r.reason);
    // against the road it keeps its place there (the wrong-way alert's); across it, none
    assert_eq!(site.against(p, 270.0, None).map(|m| m.carriageway), Some(0));
    assert!(site.against(p, 0.0, None).is_none() && site.against(p, 95.0, None).is_none());
    // in the median, within both carriageways' tolerance: the heading decides
    let median = {
        let w = site.world(0, -2.0, 200.0, (1.0, 1.0, 0.0));
        (w.e, w.n)
    };
    assert_eq!(
        site.locate(median, Some(90.0), None).unwrap().carriageway,
        0
    );
    assert_eq!(
        site.locate(median, Some(270.0), None).unwrap().carriageway,
        1
    );
    // without one, the vehicle's carriageway so far
    assert_eq!(site.locate(median, None, Some(1)).unwrap().carriageway, 1);
    assert_eq!(site.locate(median, None, Some(0)).unwrap().carriageway, 0);
}

#[test]
fn positions_off_every_carriageway_are_refused_with_the_distance() {
    let site = example();
    for p in [(200.0, -60.0), (-50.0, -5.0), (5000.0, 5000.0)] {
        let r = site.locate(p, None, None).unwrap_err();
        assert_eq!(r.label, "off_map", "{p:?}");
        assert!(r.reason.contains("m off every carriageway"), "{}", r.reason);
    }
}

#[test]
fn road_frame_positions_on_a_map_must_lie_on_its_first_carriageway() {
    let site = example();
    let cw = &site.carriageways[0];
    let (len, width) = (cw.line.length(), cw.edges[3]);
    let m = site.place_on_first(5.0, 100.0, None, None).unwrap();
    assert_eq!((m.carriageway, m.s, m.d, m.lane), (0, 100.0, 5.0, 2));
    // a shoulder within site.max_offset_m is on it; the lane as sent is kept
    let m = site.place_on_first(-1.0, 100.0, Some(1), None).unwrap();
    assert_eq!(m.lane, 1);
    for (x, y) in [
        (5.0, -1.0),
        (5.0, len + 1.0),
        (-site.max_offset_m - 0.5, 100.0),
        (width + 30.0, 100.0),
    ] {
        let r = site.place_on_first(x, y, None, None).unwrap_err();
        assert_eq!(r.label, "off_map", "{x} {y}");
        assert!(
            r.reason.contains("road-frame") && r.reason.contains(&cw.name),
            "{}",
            r.reason
        );
    }
    // a position error widens the tolerance as it does for matched positions
    let x = -site.max_offset_m - 0.5;
    assert!(site.place_on_first(x, 100.0, None, Some(1.0)).is_ok());
    // the ramp lane exists on its stretches only, as on the map
    let ramp = 0.5 * (cw.edges[3] + cw.edges[4]);
    assert_eq!(
        site.place_on_first(ramp, 300.0, None, None).unwrap().lane,
        4
    );
    let r = site.place_on_first(ramp, 800.0, None, None).unwrap_err();
    assert_eq!(r.label, "off_map", "{}", r.reason);
}

#[test]
fn a_lon_lat_map_matches_like_the_local_one() {
    let cfg = example_cfg();
    let local = example();
    // the same map written in lon/lat through the site's own frame
    let text = std::fs::read_to_string(&cfg.map_file).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    for f in v["features"].as_array_mut().unwrap() {
        for c in f["geometry"]["coordinates"].as_array_mut().unwrap() {
            let (e, n) = (c[0].as_f64().unwrap(), c[1].as_f64().unwrap());
            let (lat, lon) = local.frame.wgs84_of_local(e, n).unwrap();
            *c = serde_json::json!([lon, lat]);
        }
    }
    let wcfg = SiteConfig {
        map_frame: "wgs84".into(),
        ..cfg.clone()
    };
    let wgs = Site::from_geojson(&v.to_string(), "lon/lat map", &wcfg).unwrap();
    let mut worst: f64 = 0.0;
    for s in [20.0, 390.0, 650.0, 900.0, 1300.0] {
        let p = lane_centre(&local, 0, s, 2);
        let (a, b) = (
            local.locate(p, None, None).unwrap(),
            wgs.locate(p, None, None).unwrap(),
        );
        assert_eq!((a.carriageway, a.lane), (b.carriageway, b.lane));
        worst = worst.max((a.s - b.s).abs()).max((a.d - b.d).abs());
    }
    assert!(worst < 0.005, "lon/lat map differs by {worst} m");
}

/// A sender that reports its position error gets that much more room: 3.5 m beyond the
/// westbound carriageway's right edge is off the map (the default tolerance is 2 m), but not for a
/// position with a 1 m sigma (2 sigma more), which lands in the outer lane.
#[test]
fn a_reported_position_error_widens_the_tolerance() {
    let site = example();
    let cw = &site.carriageways[1];
    assert!(cw.lanes.iter().all(|l| l.stretches.is_empty()));
    let s = 0.3 * cw.line.length();
    let at = |d: f64| {
        let w = site.world(1, d, s, (1.0, 1.0, 0.0));
        (w.e, w.n)
    };
    let r = site.locate(at(cw.width() + 3.5), None, None).unwrap_err();
    assert_eq!(r.label, "off_map", "{}", r.reason);
    let m = site
        .locate_within(at(cw.width() + 3.5), None, None, Some(1.0))
        .unwrap();
    assert_eq!((m.carriageway, m.lane), (1, 3));
    assert!((m.d - (cw.width() + 3.5)).abs() < 1e-6, "{m:?}");
    let r = site
        .locate_within(at(cw.width() + 12.5), None, None, Some(20.0))
        .unwrap_err();
    assert!(r.reason.contains("plus 10.0 m"), "{}", r.reason);
}

#[test]
fn wgs84_in_and_out_round_trips_within_5_cm() {
    let site = example();
    let obs = |lat: f64, lon: f64| deeptrack::ingest::Observed {
        id: "a".into(),
        t: 1.0,
        pos: deeptrack::ingest::Position::Wgs84 { lat, lon },
        heading: None,
        speed: None,
        length: None,
        class: None,
        pos_sigma_m: None,
    };
    let lanes = Config::default().lanes;
    let mut worst: f64 = 0.0;
    for s in [10.0, 500.0, 700.0, 1250.0] {
        for lane in 1..=3 {
            let w = site.world(1, (lane as f64 - 0.5) * 3.66, s, (1.0, 1.0, 0.0));
            let (lat, lon) = w.lat_lon.unwrap();
            let u = site::place(obs(lat, lon), Some(&site), &lanes, None).unwrap();
            assert_eq!((u.carriageway, u.lane), (1, lane));
            let back = site.world(u.carriageway, u.x, u.y, (1.0, 1.0, 0.0));
            worst = worst.max((back.e - w.e).hypot(back.n - w.n));
            let (lat2, lon2) = back.lat_lon.unwrap();
            let (e2, n2) = site.frame.local_of_wgs84(lat2, lon2).unwrap();
            worst = worst.max((e2 - w.e).hypot(n2 - w.n));
        }
    }
    assert!(worst < 0.05, "round trip off by {worst} m");
}

#[test]
fn the_gaussian_turns_with_the_road() {
    let site = example();
    // on the first straight the road runs east: along-track sigma is sigma_e
    let w = site.world(0, 5.0, 100.0, (0.5, 3.0, 0.0));
    assert!(
        (w.sigma_e - 3.0).abs() < 1e-9 && (w.sigma_n - 0.5).abs() < 1e-9,
        "{w:?}"
    );
    // after the 60 degree curve it runs 60 degrees north of east
    let w = site.world(0, 5.0, 1300.0, (0.5, 3.0, 0.0));
    let (c, s) = (60f64.to_radians().cos(), 60f64.to_radians().sin());
    let cee = (3.0 * c).powi(2) + (0.5 * s).powi(2);
    assert!((w.sigma_e - cee.sqrt()).abs() < 1e-3, "{w:?}");
    assert!(w.rho > 0.5, "along-track spread is north-east: {w:?}");
}

fn refused(text: &str) -> String {
    let cfg = example_cfg();
    format!(
        "{:#}",
        Site::from_geojson(text, "bad.geojson", &cfg).unwrap_err()
    )
}

fn one(coords: &str, lanes: &str) -> String {
    format!(
        r#"{{"type":"FeatureCollection","features":[{{"type":"Feature","properties":{{"carriageway":"a","lanes":{lanes}}},"geometry":{{"type":"LineString","coordinates":{coords}}}}}]}}"#
    )
}

#[test]
fn bad_maps_are_refused_with_the_file_the_feature_and_the_reason() {
    let lanes = r#"[{"width_m":3.66},{"width_m":3.66}]"#;
    let cases = [
        ("{not json".to_string(), "not GeoJSON"),
        (
            r#"{"type":"Feature","properties":{},"geometry":null}"#.into(),
            "FeatureCollection",
        ),
        (
            one("[[0,0],[100,0],[100,50],[50,-20]]", lanes),
            "its reference line crosses itself",
        ),
        (
            one("[[0,0],[100,0],[100,-5],[0,-5]]", lanes),
            "its outline",
        ),
        (one("[[0,0],[100,0]]", r#"[{"width_m":0}]"#), "width_m"),
        (one("[[0,0],[0,0]]", lanes), "two distinct points"),
        (
            one(
                "[[0,0],[100,0]]",
                r#"[{"width_m":3.5,"stretches":[{"from_s":50,"to_s":10}]}]"#,
            ),
            "from_s must be below",
        ),
        (
            one("[[0,0],[100,0]]", r#"[{"width_m":3.5,"speed":3}]"#),
            "properties",
        ),
        (
            r#"{"type":"FeatureCollection","features":[
              {"type":"Feature","properties":{"carriageway":"a","lanes":[{"width_m":3.66}]},"geometry":{"type":"LineString","coordinates":[[0,0],[100,0]]}},
              {"type":"Feature","properties":{"carriageway":"b","lanes":[{"width_m":3.66}]},"geometry":{"type":"LineString","coordinates":[[100,-2],[0,-2]]}}]}"#
                .into(),
            "overlap",
        ),
        (
            one("[[0,0],[100,0]]", r#"[{"width_m":3.66}]"#).replace("LineString", "Point"),
            "",
        ),
        (
            // a huge map: 20,001 vertices on one line
            one(
                &serde_json::to_string(&(0..=20_000).map(|k| [k as f64, 0.0]).collect::<Vec<_>>())
                    .unwrap(),
                r#"[{"width_m":3.66}]"#,
            ),
            "vertices",
        ),
        (
            one("[[0,0],[1e308,1e308]]", r#"[{"width_m":3.66}]"#),
            "outside the local frame",
        ),
    ];
    for (text, why) in cases {
        let e = refused(&text);
        assert!(e.contains("bad.geojson"), "{e}");
        assert!(e.contains(why), "expected {why:?} in: {e}");
    }
    let e = refused(&one("[[0,0],[100,0],[100,50],[50,-20]]", lanes));
    assert!(e.contains("feature 0") && e.contains("\"a\""), "{e}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn geojson_needs_a_georeferenced_map() {
    let d = common::start(common::test_config()).await;
    let r = reqwest::get(format!("{}/v1/predictions?format=geojson", d.base))
        .await
        .unwrap();
    assert_eq!(r.status(), 409);
    let body: deeptrack::api::Refusal = r.json().await.unwrap();
    assert_eq!(body.code, "no_georeference");
}

#[test]
fn the_daemon_refuses_to_start_on_a_bad_map() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("crossing.geojson");
    let lanes = r#"[{"width_m":3.66}]"#;
    std::fs::write(&path, one("[[0,0],[100,0],[100,50],[50,-20]]", lanes)).unwrap();
    let mut cfg = Config::default();
    cfg.site.map_file = path.display().to_string();
    let e = format!("{:#}", Site::load(&cfg.site).unwrap_err());
    assert!(
        e.contains("crossing.geojson") && e.contains("crosses itself"),
        "{e}"
    );
    let rt = tokio::runtime::Runtime::new().unwrap();
    cfg.listen = "127.0.0.1:0".into();
    cfg.model = common::model_path();
    let r = rt.block_on(deeptrack::server::start(cfg, std::future::pending()));
    let e = format!("{:#}", r.err().expect("refused"));
    assert!(e.contains("crosses itself"), "{e}");
}

/// A vehicle at 25 m/s along a lane centre of the example site, as an update in the site frame
/// (eastbound) or in lat/lon (westbound), with or without a heading.
fn on_site(site: &Site, id: &str, cw: u16, lane: usize, s0: f64, t: f64) -> serde_json::Value {
    let s = s0 + 25.0 * t;
    let d = (lane as f64 - 0.5) * 3.66;
    let w = site.world(cw, d, s, (1.0, 1.0, 0.0));
    match cw {
        0 => serde_json::json!({"id": id, "t": t, "e": w.e, "n": w.n}),
        _ => {
            let (lat, lon) = w.lat_lon.unwrap();
            serde_json::json!({"id": id, "t": t, "lat": lat, "lon": lon})
        }
    }
}

async fn predictions_at(base: &str, t0: f64) -> deeptrack::api::TickResult {
    for _ in 0..100 {
        let t: deeptrack::api::TickResult = reqwest::get(format!("{base}/v1/predictions"))
            .await
            .unwrap()
            .json()
            .await
            .unwrap_or_default();
        if (t.t0 - t0).abs() < 1e-6 {
            return t;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    panic!("no tick at t0 = {t0}");
}

/// Feeds 5 s of `vehicles` (id, carriageway, lane, s at t = 0) and returns the tick at 4.8 s.
async fn drive(vehicles: &[(&str, u16, usize, f64)]) -> deeptrack::api::TickResult {
    drive_and_read(vehicles).await.0
}

/// [`drive`], and the same tick as GeoJSON.
async fn drive_and_read(
    vehicles: &[(&str, u16, usize, f64)],
) -> (deeptrack::api::TickResult, serde_json::Value) {
    let site = example();
    let mut cfg = common::test_config();
    cfg.site = example_cfg();
    let d = common::start(cfg).await;
    let client = reqwest::Client::new();
    for k in 0..=50 {
        let t = k as f64 * 0.1;
        let batch: Vec<_> = vehicles
            .iter()
            .map(|&(id, cw, lane, s0)| on_site(&site, id, cw, lane, s0, t))
            .collect();
        let r = common::post_updates(&client, &d.base, &batch).await;
        assert_eq!(r.accepted, batch.len(), "{:?}", r.first_reason());
    }
    let tick = predictions_at(&d.base, 4.8).await;
    let r = reqwest::get(format!("{}/v1/predictions?format=geojson", d.base))
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "application/geo+json");
    (tick, r.json().await.unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn both_directions_in_one_daemon_never_neighbour_each_other() {
    // e1 on the eastbound curve, w1 westbound beside it across the median at an s 5 m ahead in its
    // own frame: one grid over both would make w1 e1's neighbour (lane 1 of each, dy = 5 m)
    let alone = drive(&[("e1", 0, 1, 500.0), ("e2", 0, 2, 520.0)]).await;
    let both = drive(&[
        ("e1", 0, 1, 500.0),
        ("e2", 0, 2, 520.0),
        ("w1", 1, 1, 505.0),
    ])
    .await;
    let pick = |t: &deeptrack::api::TickResult, id: &str| {
        t.predictions.iter().find(|p| p.id == id).unwrap().clone()
    };
    for id in ["e1", "e2"] {
        let (a, b) = (pick(&alone, id), pick(&both, id));
        assert_eq!(
            a.points, b.points,
            "{id}'s prediction changed with westbound traffic"
        );
        assert_eq!(a.carriageway.as_deref(), Some("eastbound"));
    }
    assert_eq!(pick(&both, "w1").carriageway.as_deref(), Some("westbound"));
}

/// The served mixture learns per carriageway: westbound traffic alone moves westbound's weights
/// only, and `/v1/quality` names each regime's carriageway.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_mixture_learns_each_carriageway_on_its_own() {
    let site = example();
    let mut cfg = common::test_config();
    cfg.site = example_cfg();
    cfg.mixture.enabled = true;
    let d = common::start(cfg).await;
    let client = reqwest::Client::new();
    for k in 0..=150 {
        let t = k as f64 * 0.1;
        let batch: Vec<_> = (0..3)
            .map(|v| {
                on_site(
                    &site,
                    &format!("w{v}"),
                    1,
                    v + 1,
                    300.0 + 40.0 * v as f64,
                    t,
                )
            })
            .collect();
        let r = common::post_updates(&client, &d.base, &batch).await;
        assert_eq!(r.accepted, batch.len(), "{:?}", r.first_reason());
    }
    predictions_at(&d.base, 14.8).await;
    let q: deeptrack::api::QualityReport = reqwest::get(format!("{}/v1/quality", d.base))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let m = q.mixture.expect("mixture");
    assert!(m.steps > 0, "nothing learned");
    let of = |name: &str| -> Vec<&deeptrack::api::RegimeWeights> {
        let r: Vec<_> = m
            .regimes
            .iter()
            .filter(|r| r.carriageway.as_deref() == Some(name))
            .collect();
        assert_eq!(r.len(), 12, "{name}: 3 lane bands x 4 speed bands");
        r
    };
    let moved = |r: &&deeptrack::api::RegimeWeights| {
        [&r.network, &r.cv, &r.decay, &r.idm]
            .iter()
            .any(|w| w.iter().any(|x| (x - 0.25).abs() > 1e-3))
    };
    assert_eq!(m.regimes.len(), 24);
    assert!(
        of("westbound").iter().any(moved),
        "westbound learned nothing"
    );
    assert!(
        !of("eastbound").iter().any(moved),
        "eastbound moved without traffic"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn predictions_come_back_on_the_map_and_in_lat_lon() {
    let site = example();
    let (tick, gj) = drive_and_read(&[("e1", 0, 2, 450.0), ("w1", 1, 3, 300.0)]).await;
    assert_eq!(tick.predictions.len(), 2);
    // GeoJSON: a LineString a vehicle, from its position at t0 through its 25 points, in lon/lat
    let features = gj["features"].as_array().unwrap();
    assert_eq!(features.len(), 2);
    for f in features {
        let p = tick
            .predictions
            .iter()
            .find(|p| f["id"] == p.id.as_str())
            .unwrap();
        let line = f["geometry"]["coordinates"].as_array().unwrap();
        assert_eq!(
            (f["geometry"]["type"].as_str(), line.len()),
            (Some("LineString"), 26)
        );
        let m0 = p.map0.unwrap();
        assert_eq!(
            line[0],
            serde_json::json!([m0.lon.unwrap(), m0.lat.unwrap()])
        );
        let last = p.points[24].map.unwrap();
        assert_eq!(
            line[25],
            serde_json::json!([last.lon.unwrap(), last.lat.unwrap()])
        );
        assert_eq!(f["properties"]["points"].as_array().unwrap().len(), 25);
        assert_eq!(
            f["properties"]["carriageway"],
            p.carriageway.as_deref().unwrap()
        );
    }
    let mut worst_geo: f64 = 0.0;
    for p in &tick.predictions {
        let (cw, lane, s0) = if p.id == "e1" {
            (0, 2, 450.0)
        } else {
            (1, 3, 300.0)
        };
        // the first step is 0.2 s ahead: the map point is next to the true position on the curve
        let q = &p.points[0];
        let m = q.map.expect("a map point");
        let truth = site.world(
            cw,
            (lane as f64 - 0.5) * 3.66,
            s0 + 25.0 * q.t,
            (1.0, 1.0, 0.0),
        );
        let err = (m.e - truth.e).hypot(m.n - truth.n);
        assert!(err < 0.5, "{}: 0.2 s ahead {err:.2} m from the truth", p.id);
        for q in &p.points {
            let m = q.map.unwrap();
            let (e, n) = site
                .frame
                .local_of_wgs84(m.lat.unwrap(), m.lon.unwrap())
                .unwrap();
            worst_geo = worst_geo.max((e - m.e).hypot(n - m.n));
            assert!(m.sigma_e > 0.0 && m.sigma_n > 0.0 && m.rho.abs() < 1.0);
        }
    }
    assert!(worst_geo < 0.05, "lat/lon {worst_geo} m from the map point");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn off_map_and_wrong_way_vehicles_are_tracked_not_predicted_with_the_reason_and_counted() {
    let mut cfg = common::test_config();
    cfg.site = example_cfg();
    let d = common::start(cfg).await;
    let client = reqwest::Client::new();
    let mut last = deeptrack::api::IngestResponse::default();
    for k in 0..=10 {
        let t = 1.0 + k as f64 * 0.1;
        let batch = serde_json::json!([
            {"id": "ok", "t": t, "e": 100.0 + 25.0 * t, "n": -5.0, "heading": 90.0},
            {"id": "off", "t": t, "e": 100.0 + 25.0 * t, "n": -80.0},
            {"id": "wrong", "t": t, "e": 100.0 - 25.0 * t, "n": -5.0, "heading": 270.0},
            {"id": "road", "t": t, "x": 5.0, "y": 100.0 + 25.0 * t},
            {"id": "road-off", "t": t, "x": 5.0, "y": 5000.0 + 25.0 * t},
        ]);
        last = common::post_updates(&client, &d.base, &batch).await;
    }
    assert_eq!((last.accepted, last.rejected.len()), (5, 0), "{last:?}");
    let codes: Vec<(usize, &str)> = last
        .unplaced
        .iter()
        .map(|x| (x.index, x.code.as_str()))
        .collect();
    assert_eq!(
        codes,
        vec![(1, "off_map"), (2, "implausible_heading"), (4, "off_map")]
    );
    let tick = predictions_at(&d.base, 1.8).await;
    let why = |id: &str| {
        tick.not_predicted
            .iter()
            .find(|n| n.id == id)
            .map(|n| n.reason.clone())
            .unwrap_or_default()
    };
    assert_eq!(tick.tracked, 5, "{tick:?}");
    assert!(why("off").contains("off every carriageway"), "{tick:?}");
    // a road-frame update is on the first carriageway, and off the map beyond its end
    assert!(
        why("road-off").contains("off every carriageway"),
        "{tick:?}"
    );
    assert!(last.unplaced[2].reason.contains("road-frame"), "{last:?}");
    assert!(why("wrong").contains("heading"), "{tick:?}");
    let v: serde_json::Value = reqwest::get(format!("{}/v1/vehicles/off", d.base))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert!(
        v["not_predicted_reason"]
            .as_str()
            .unwrap()
            .contains("off every"),
        "{v}"
    );
    let r = reqwest::get(format!("{}/v1/predictions?format=kml", d.base))
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    let m = common::metrics_text(&d.base).await;
    for (code, n) in [("off_map", 22.0), ("implausible_heading", 11.0)] {
        let name = format!("deeptrack_track_updates_total{{result=\"{code}\"}}");
        assert_eq!(common::metric(&m, &name), n, "{code}");
    }
    let ok = common::metric(&m, "deeptrack_track_updates_total{result=\"accepted\"}");
    assert_eq!(ok, 22.0, "ok and road only");
}

/// A driver heard for a second with a heading against the eastbound carriageway is a wrong-way
/// alert there (not predicted, the map has no frame for it), at its place on that carriageway; a
/// heading across the road is refused the same way, and raises nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_wrong_way_driver_on_a_site_map_is_alerted_where_it_is() {
    let mut cfg = common::test_config();
    cfg.site = example_cfg();
    let d = common::start(cfg).await;
    let client = reqwest::Client::new();
    for k in 0..=20 {
        let t = 1.0 + k as f64 * 0.1;
        let batch = serde_json::json!([
            {"id": "ok", "t": t, "e": 100.0 + 25.0 * t, "n": -5.0, "heading": 90.0},
            {"id": "wrong", "t": t, "e": 175.0 - 25.0 * t, "n": -5.0, "heading": 270.0},
            {"id": "across", "t": t, "e": 120.0, "n": -5.0, "heading": 0.0},
        ]);
        common::post_updates(&client, &d.base, &batch).await;
    }
    let (mut alerts, mut t0) = (Vec::new(), 0.0);
    for _ in 0..100 {
        let r: deeptrack::api::AlertsReply = reqwest::get(format!("{}/v1/alerts", d.base))
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        alerts = r.alerts;
        // the tick of the last updates (t = 3 s): an earlier one has the alert already, a sample
        // or more behind
        t0 = r.t0;
        if !alerts.is_empty() && t0 >= 3.0 - 1e-6 {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(30)).await;
    }
    assert_eq!(alerts.len(), 1, "{alerts:?}");
    assert!(t0 >= 3.0 - 1e-6, "the latest tick is at {t0} s");
    let a = &alerts[0];
    assert_eq!(
        (a.kind.as_str(), a.vehicles.as_slice()),
        ("wrong_way", &["wrong".to_string()][..])
    );
    let site = example();
    assert_eq!(
        a.carriageway.as_deref(),
        Some(site.carriageways[0].name.as_str())
    );
    // where it was last heard by the latest tick (t = 3 s: e = 100 m; 2.5 m a sample), on the
    // carriageway's straightened frame
    let (e, n) = lane_centre(&site, 0, a.y, 1);
    assert!(
        (e - 100.0).abs() < 3.0 && (n + 5.0).abs() < 6.0,
        "{a:?}: ({e}, {n})"
    );
    assert_eq!((a.probability, a.time_to_event_s), (1.0, 0.0));
}

fn i80_minute() -> std::path::PathBuf {
    root().join(
        "../shared/data/ngsim-real/i80-1600-first-minute/smoothed_trajectories-0400-0415_deli_downsampled_by_4_0-1mins_no_overlap.csv",
    )
}

/// Every tick of the I-80 minute fed to a daemon, each row as `update(row)`, in 0.1 s batches.
async fn feed_i80(
    cfg: Config,
    update: impl Fn(&deeptrack::recording::Row) -> deeptrack::ingest::WireUpdate,
) -> Vec<deeptrack::api::TickResult> {
    let rec = deeptrack::recording::read(&i80_minute(), None).unwrap();
    let mut batches: Vec<Vec<deeptrack::ingest::WireUpdate>> = Vec::new();
    let mut last_k = -1;
    for r in &rec.rows {
        let k = (r.t * 10.0).floor() as i64;
        if k != last_k {
            batches.push(Vec::new());
            last_k = k;
        }
        batches.last_mut().unwrap().push(update(r));
    }
    let bodies: Vec<serde_json::Value> = batches
        .iter()
        .map(|b| serde_json::to_value(b).unwrap())
        .collect();
    ticks_of(cfg, &bodies, "").await
}

/// A body the tests post: JSON, or a UPER CPM (`application/octet-stream`).
trait Body {
    fn post(&self, c: &reqwest::Client, base: &str) -> reqwest::RequestBuilder;
}

impl Body for serde_json::Value {
    fn post(&self, c: &reqwest::Client, base: &str) -> reqwest::RequestBuilder {
        c.post(format!("{base}/v1/tracks")).json(self)
    }
}

impl Body for Vec<u8> {
    fn post(&self, c: &reqwest::Client, base: &str) -> reqwest::RequestBuilder {
        c.post(format!("{base}/v1/tracks"))
            .header("content-type", "application/octet-stream")
            .body(self.clone())
    }
}

/// Posts `bodies` in order to a daemon of `cfg` (none refused) and collects every tick of its
/// stream (`query`: a stream filter).
async fn ticks_of<B: Body>(
    cfg: Config,
    bodies: &[B],
    query: &str,
) -> Vec<deeptrack::api::TickResult> {
    let d = common::start(cfg).await;
    let stream = common::subscribe_to(&d, query).await;
    let client = reqwest::Client::new();
    for b in bodies {
        let r: deeptrack::api::IngestResponse = b
            .post(&client, &d.base)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        assert!(r.rejected.is_empty(), "{:?}", r.first_reason());
    }
    let last = common::settle(&d).await;
    stream.until(last).await
}

fn road_update(r: &deeptrack::recording::Row) -> deeptrack::ingest::WireUpdate {
    deeptrack::ingest::WireUpdate {
        id: deeptrack::ingest::WireId::Int(r.id),
        t: r.t,
        x: Some(r.x),
        y: Some(r.y),
        ..Default::default()
    }
}

fn local_update(
    r: &deeptrack::recording::Row,
    (e, n): (f64, f64),
) -> deeptrack::ingest::WireUpdate {
    deeptrack::ingest::WireUpdate {
        id: deeptrack::ingest::WireId::Int(r.id),
        t: r.t,
        e: Some(e),
        n: Some(n),
        ..Default::default()
    }
}

fn i80_cfg() -> Config {
    let mut cfg = common::test_config();
    cfg.site.map_file = root()
        .join("tests/fixtures/i80-site.geojson")
        .display()
        .to_string();
    cfg
}

/// Point distances between two feeds' predictions of the same (tick, vehicle), sorted.
fn differences(a: &[deeptrack::api::TickResult], b: &[deeptrack::api::TickResult]) -> Vec<f64> {
    let by_key: std::collections::HashMap<(i64, &str), &deeptrack::api::Prediction> = a
        .iter()
        .flat_map(|t| {
            t.predictions
                .iter()
                .map(move |p| ((t.tick, p.id.as_str()), p))
        })
        .collect();
    // compared on the (tick, vehicle) pairs both streams delivered: a stream client that falls
    // behind under the test suite's load may miss a tick
    let mut diffs: Vec<f64> = Vec::new();
    let (mut n_b, mut both) = (0, 0);
    for t in b {
        for p in &t.predictions {
            n_b += 1;
            let Some(q) = by_key.get(&(t.tick, p.id.as_str())) else {
                continue;
            };
            both += 1;
            for (a, b) in p.points.iter().zip(&q.points) {
                diffs.push((a.x - b.x).hypot(a.y - b.y));
            }
        }
    }
    let most = by_key.len().max(n_b);
    assert!(
        both as f64 >= 0.97 * most as f64,
        "{both} of {most} predictions in both feeds"
    );
    diffs.sort_by(f64::total_cmp);
    diffs
}

fn describe(what: &str, d: &[f64]) -> String {
    let q = |f: f64| d[((d.len() - 1) as f64 * f) as usize];
    let within = d.iter().filter(|&&x| x <= 0.1).count() as f64 / d.len() as f64;
    format!(
        "{what}: {} points; difference median {:.4} m, p90 {:.4} m, p99 {:.4} m, max {:.4} m; {:.1} % within 0.1 m",
        d.len(),
        q(0.5),
        q(0.9),
        q(0.99),
        d[d.len() - 1],
        100.0 * within
    )
}

/// The I-80 minute in the road frame, and in state-plane metres two ways: through the map (the
/// site layer's own error: none), and NGSIM's own Global_X/Global_Y columns (the data's error:
/// the file's author smoothed Local_X/Local_Y but not them, so they differ by 0.145 m rms of white
/// noise, which the velocity estimate and 5 s of horizon multiply; `scripts/i80_site_map.py`
/// prints it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_i80_minute_fed_in_state_plane_coordinates_predicts_as_in_the_road_frame() {
    assert!(
        i80_minute().is_file(),
        "{} is missing",
        i80_minute().display()
    );
    let site = Site::load(&i80_cfg().site).unwrap().unwrap();
    let road = feed_i80(common::test_config(), road_update).await;
    let through_map = feed_i80(i80_cfg(), |r| {
        let w = site.world(0, r.x, r.y, (1.0, 1.0, 0.0));
        local_update(r, (w.e, w.n))
    })
    .await;
    let global = feed_i80(i80_cfg(), |r| local_update(r, r.world.expect("Global_X/Y"))).await;
    let exact = differences(&road, &through_map);
    let data = differences(&road, &global);
    eprintln!(
        "{}",
        describe("I-80 minute, road frame vs e/n through the map", &exact)
    );
    eprintln!(
        "{}",
        describe("I-80 minute, road frame vs NGSIM Global_X/Y", &data)
    );
    assert!(exact.len() > 200_000, "{} points compared", exact.len());
    assert!(data.len() > 200_000, "{} points compared", data.len());
    assert!(
        exact[exact.len() - 1] < 0.01,
        "the site layer adds {} m",
        exact[exact.len() - 1]
    );
    let median = data[data.len() / 2];
    assert!(median < 0.3, "Global_X/Y: median difference {median:.3} m");
}

/// The example site's eastbound curve with NGSIM's eight lanes: room for the I-80 minute.
fn eight_lane_site() -> (tempfile::NamedTempFile, SiteConfig) {
    let cfg = example_cfg();
    let text = std::fs::read_to_string(&cfg.map_file).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mut east = v["features"][0].take();
    east["properties"]["lanes"] = serde_json::json!(vec![serde_json::json!({"width_m": 3.66}); 8]);
    let fc = serde_json::json!({"type": "FeatureCollection", "features": [east]});
    let mut f = tempfile::Builder::new()
        .suffix(".geojson")
        .tempfile()
        .unwrap();
    std::io::Write::write_all(&mut f, fc.to_string().as_bytes()).unwrap();
    let cfg = SiteConfig {
        map_file: f.path().display().to_string(),
        ..cfg
    };
    (f, cfg)
}

/// 2026-12-16 13:05:00 UTC: the I-80 minute replayed on the sender's clock.
const T0_UNIX: f64 = 1_797_426_300.0;

/// A row as sent: id, Unix time, offset east/north of the reference in the message's units, and
/// that offset matched back to (x, y).
struct Sent(i64, f64, (i64, i64), (f64, f64));

/// The I-80 minute on the georeferenced curve as a standard message carries it: each row's offset
/// from the reference (the site's origin) rounded to `unit` metres, and matched back.
fn quantized(site: &Site, unit: f64) -> Vec<Sent> {
    let rec = deeptrack::recording::read(&i80_minute(), None).unwrap();
    rec.rows
        .iter()
        .map(|r| {
            let w = site.world(0, r.x, r.y + 100.0, (1.0, 1.0, 0.0));
            let q = ((w.e / unit).round() as i64, (w.n / unit).round() as i64);
            let at = (q.0 as f64 * unit, q.1 as f64 * unit);
            let m = site.locate(at, None, None).unwrap();
            Sent(r.id, T0_UNIX + r.t, q, (m.d, m.s))
        })
        .collect()
}

/// One message a 0.1 s window of rows, stamped with the window's start (Unix ms).
fn windows<T>(rows: &[Sent], f: &dyn Fn(&[Sent], i64) -> T) -> Vec<T> {
    let mut out = Vec::new();
    let mut start = 0;
    while start < rows.len() {
        let k = ((rows[start].1 - T0_UNIX) * 10.0).floor() as i64;
        let mut end = start;
        while end < rows.len() && ((rows[end].1 - T0_UNIX) * 10.0).floor() as i64 == k {
            end += 1;
        }
        out.push(f(&rows[start..end], (T0_UNIX * 1000.0) as i64 + k * 100));
        start = end;
    }
    out
}

/// The same rows in the road frame, as `source:id` (how a standard message names its objects).
fn road_windows(rows: &[Sent], source: &str) -> Vec<serde_json::Value> {
    windows(rows, &|w, _| {
        serde_json::Value::Array(
            w.iter()
                .map(|r| serde_json::json!({"id": format!("{source}:{}", r.0), "t": r.1, "x": r.3 .0, "y": r.3 .1}))
                .collect(),
        )
    })
}

/// One SDSM of objects (id, measurement time in Unix seconds, east/north offsets in 0.1 m),
/// stamped `t_ms` (Unix milliseconds).
fn sdsm(t_ms: i64, objects: &[(i64, f64, (i64, i64))]) -> serde_json::Value {
    let at = time::OffsetDateTime::from_unix_timestamp(t_ms.div_euclid(1000)).unwrap();
    let ms = at.second() as i64 * 1000 + t_ms.rem_euclid(1000);
    let objs: Vec<_> = objects
        .iter()
        .map(|&(id, t, (x, y))| {
            let dt = ((t * 1000.0).round() as i64 - t_ms) as i32;
            serde_json::json!({"detected_object_data": {"detected_object_common_data": {
                "object_id": id, "obj_type": 1, "measurement_time": dt,
                "pos": {"offset_x": x, "offset_y": y, "offset_z": 0}}}})
        })
        .collect();
    serde_json::json!({
        "msg_cnt": 1, "source_id": "rsu1", "equipment_type": 1,
        "ref_pos": {"lat": 378367000, "long": -1222994000, "elevation": 0},
        "sdsm_time_stamp": {"year": at.year(), "month": at.month() as u8, "day": at.day(),
            "hour": at.hour(), "minute": at.minute(), "second": ms, "offset": 0},
        "objects": objs,
    })
}

/// The I-80 minute as sent in a standard message against the same positions in the road frame:
/// every predicted point's distance, and what the message's rounding itself costs against the
/// unrounded road frame.
async fn standard_against_road<B: Body>(
    what: &str,
    site_cfg: &SiteConfig,
    messages: &[B],
    rows: &[Sent],
    source: &str,
) -> Vec<f64> {
    let cfg = || {
        let mut c = common::test_config();
        c.site = site_cfg.clone();
        c
    };
    let exact: std::collections::HashMap<(i64, u64), (f64, f64)> =
        deeptrack::recording::read(&i80_minute(), None)
            .unwrap()
            .rows
            .iter()
            .map(|r| ((r.id, (T0_UNIX + r.t).to_bits()), (r.x, r.y + 100.0)))
            .collect();
    let unrounded = windows(rows, &|w, _| {
        serde_json::Value::Array(
            w.iter()
                .map(|r| {
                    let (x, y) = exact[&(r.0, r.1.to_bits())];
                    serde_json::json!({"id": format!("{source}:{}", r.0), "t": r.1, "x": x, "y": y})
                })
                .collect(),
        )
    });
    let a = ticks_of(cfg(), &road_windows(rows, source), "").await;
    let b = ticks_of(cfg(), messages, "").await;
    let c = ticks_of(cfg(), &unrounded, "").await;
    let same = differences(&a, &b);
    eprintln!(
        "{}",
        describe(&format!("I-80 minute, road frame vs {what}"), &same)
    );
    let rounding = differences(&c, &a);
    let why = format!("I-80 minute, unrounded vs {what} positions (road frame)");
    eprintln!("{}", describe(&why, &rounding));
    assert!(same.len() > 200_000, "{} points compared", same.len());
    same
}

/// The I-80 minute on a georeferenced curve, re-encoded as SAE J3224 SDSMs (0.1 s messages, each
/// object at its own measurement time, offsets in 0.1 m from the reference): the same predictions
/// as the same positions sent in the road frame.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_i80_minute_as_sdsm_messages_predicts_as_in_the_road_frame() {
    let (_map, site_cfg) = eight_lane_site();
    let site = Site::load(&site_cfg).unwrap().unwrap();
    let rows = quantized(&site, 0.1);
    let sdsms = windows(&rows, &|w, t_ms| {
        let objs: Vec<_> = w.iter().map(|r| (r.0, r.1, r.2)).collect();
        sdsm(t_ms, &objs)
    });
    let same = standard_against_road("SDSM", &site_cfg, &sdsms, &rows, "rsu1").await;
    let worst = same[same.len() - 1];
    assert!(worst < 0.1, "SDSM differs by up to {worst} m");
}

/// The I-80 minute re-encoded as ETSI CPMs in UPER (0.1 s messages, positions in centimetres east
/// and north of the reference, each object at its own measurement time), posted as
/// `application/octet-stream`: the same predictions as the same positions in the road frame.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_i80_minute_as_cpm_messages_predicts_as_in_the_road_frame() {
    let (_map, site_cfg) = eight_lane_site();
    let site = Site::load(&site_cfg).unwrap().unwrap();
    let rows = quantized(&site, 0.01);
    let cpms = windows(&rows, &|w, t_ms| cpm_of(w, t_ms));
    let same = standard_against_road("CPM (UPER)", &site_cfg, &cpms, &rows, "4242").await;
    let worst = same[same.len() - 1];
    assert!(worst < 0.1, "CPM differs by up to {worst} m");
}

/// A CPM of station 4242 at the example site's origin: its objects' offsets in centimetres.
fn cpm_of(w: &[Sent], t_ms: i64) -> Vec<u8> {
    let objs: Vec<cpm::Object> = w
        .iter()
        .map(|r| cpm::Object {
            id: u16::try_from(r.0).unwrap(),
            t: r.1,
            east: r.2 .0 as f64 / 100.0,
            north: r.2 .1 as f64 / 100.0,
            velocity: None,
        })
        .collect();
    cpm::encode(4242, t_ms as f64 / 1000.0, (37.8367, -122.2994), &objs).unwrap()
}

/// A CPM arrives as a binary WebSocket message too; one that does not decode is refused with its
/// reason and counted, and its objects count against `limits.max_batch`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cpm_over_the_ingest_socket_is_read_and_a_broken_one_refused() {
    let mut cfg = common::test_config();
    cfg.site = example_cfg();
    cfg.limits.max_batch = 1; // a CPM of two objects is two updates: over the batch limit
    let d = common::start(cfg).await;
    let url = format!("{}/v1/ingest", d.base.replace("http", "ws"));
    let (mut ws, _) = tokio_tungstenite::connect_async(url).await.unwrap();
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();
    // 100 m east, 5.5 m south of the origin: the eastbound carriageway's lane 2
    let obj = cpm::Object {
        id: 9,
        t: now,
        east: 100.0,
        north: -5.5,
        velocity: Some((25.0, 0.0)),
    };
    let good = cpm::encode(7, now, (37.8367, -122.2994), &[obj]).unwrap();
    let mut answers = Vec::new();
    let two = cpm::encode(
        7,
        now,
        (37.8367, -122.2994),
        &[obj, cpm::Object { id: 10, ..obj }],
    )
    .unwrap();
    for msg in [good.clone(), good[..good.len() / 2].to_vec(), two] {
        ws.send(Message::Binary(msg.into())).await.unwrap();
        let Some(Ok(Message::Text(t))) = ws.next().await else {
            panic!("no answer")
        };
        answers.push(serde_json::from_str::<serde_json::Value>(&t).unwrap());
    }
    assert_eq!(answers[0]["accepted"], 1, "{}", answers[0]);
    assert_eq!(
        answers[0]["rejected"],
        serde_json::json!([]),
        "{}",
        answers[0]
    );
    assert_eq!(
        answers[1]["rejected"][0]["code"], "malformed",
        "{}",
        answers[1]
    );
    let v: serde_json::Value = reqwest::get(format!("{}/v1/vehicles/7:9", d.base))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(v["track"]["last"]["lane"], 2, "{v}");
    assert!(
        (v["track"]["last"]["x"].as_f64().unwrap() - 5.5).abs() < 0.01,
        "{v}"
    );
    let m = common::metrics_text(&d.base).await;
    let refused = common::metric(&m, "deeptrack_track_updates_total{result=\"malformed\"}");
    assert!(refused >= 1.0, "{refused}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_senders_clock_is_measured_from_its_messages() {
    let mut cfg = common::test_config();
    cfg.site = example_cfg();
    let d = common::start(cfg).await;
    let now_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as i64;
    // a sender whose clock runs 2 s behind ours; its object 100 m east, 5.5 m south of the origin
    let sent = now_ms - 2000;
    let msg = sdsm(sent, &[(7, sent as f64 / 1000.0, (1000, -55))]);
    let client = reqwest::Client::new();
    let r = common::post_updates(&client, &d.base, &serde_json::json!([msg])).await;
    assert_eq!((r.accepted, r.rejected.len()), (1, 0), "{r:?}");
    let offset = common::metric(
        &common::metrics_text(&d.base).await,
        "deeptrack_sender_clock_offset_seconds",
    );
    assert!((1.9..3.0).contains(&offset), "offset {offset} s");
    let v: serde_json::Value = reqwest::get(format!("{}/v1/vehicles/rsu1:7", d.base))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(v["track"]["class"], "vehicle", "{v}");
    assert!(
        (v["track"]["last"]["x"].as_f64().unwrap() - 5.5).abs() < 1e-6,
        "{v}"
    );
}

/// The curved two-direction SUMO site (`deeptrack_train.sumo_site`, run here with the training
/// venv that scripts/test.sh sets up): its FCD samples, each with SUMO's carriageway and lane.
struct FcdRow {
    t: f64,
    id: String,
    x: f64,
    y: f64,
    angle: f64,
    carriageway: u16,
    lane: i32,
    s_sumo: f64,
}

fn sumo_site() -> (tempfile::TempDir, Vec<FcdRow>) {
    let dir = tempfile::tempdir().unwrap();
    let py = root().join("training/.venv/bin/python");
    assert!(
        py.is_file(),
        "{} is missing: run scripts/test.sh (it creates the venv)",
        py.display()
    );
    let mut cmd = std::process::Command::new(py);
    cmd.current_dir(root().join("training"))
        .args(["-m", "deeptrack_train.sumo_site", "--out"])
        .arg(dir.path());
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rows = fcd_rows(dir.path());
    (dir, rows)
}

/// The samples of `dir/fcd.csv`.
fn fcd_rows(dir: &std::path::Path) -> Vec<FcdRow> {
    let text = std::fs::read_to_string(dir.join("fcd.csv")).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let n = |k: usize| f[k].parse::<f64>().unwrap();
            FcdRow {
                t: n(0),
                id: f[1].to_string(),
                x: n(2),
                y: n(3),
                angle: n(4),
                carriageway: n(6) as u16,
                lane: n(7) as i32,
                s_sumo: n(8),
            }
        })
        .collect()
}

#[test]
fn sumo_lanes_and_positions_match_on_a_curved_two_direction_site() {
    let (dir, rows) = sumo_site();
    let cfg = SiteConfig {
        map_file: dir.path().join("site.geojson").display().to_string(),
        ..SiteConfig::default()
    };
    let site = Site::load(&cfg).unwrap().unwrap();
    lanes_and_positions_match(&site, &rows, "SUMO curved site");
}

/// The curved site's FCD matched on `site`: SUMO's carriageway always, its lane for >= 99 % of
/// the samples outside lane changes, `s` within 0.5 m of SUMO's position.
fn lanes_and_positions_match(site: &Site, rows: &[FcdRow], what: &str) {
    // a lane change (SUMO's lane of a vehicle changes) and 2.5 s around it are left out: SUMO moves
    // a changing vehicle across over lanechange.duration = 2 s and names its lane at some point
    let mut changes: std::collections::HashMap<&str, Vec<f64>> = Default::default();
    let mut last: std::collections::HashMap<&str, (u16, i32)> = Default::default();
    for r in rows {
        if let Some(&prev) = last.get(r.id.as_str()) {
            if prev != (r.carriageway, r.lane) {
                changes.entry(&r.id).or_default().push(r.t);
            }
        }
        last.insert(&r.id, (r.carriageway, r.lane));
    }
    let (mut n, mut same_lane, mut same_cw) = (0usize, 0usize, 0usize);
    let mut ds: Vec<f64> = Vec::new();
    let mut prev: std::collections::HashMap<&str, u16> = Default::default();
    for r in rows {
        let near = changes
            .get(r.id.as_str())
            .is_some_and(|c| c.iter().any(|&t| (t - r.t).abs() <= 2.5));
        let m = site.locate((r.x, r.y), Some(r.angle), prev.get(r.id.as_str()).copied());
        let Ok(m) = m else {
            panic!("{} at t {}: {:?}", r.id, r.t, m.unwrap_err().reason)
        };
        prev.insert(&r.id, m.carriageway);
        if near {
            continue;
        }
        n += 1;
        same_cw += (m.carriageway == r.carriageway) as usize;
        same_lane += (m.carriageway == r.carriageway && m.lane == r.lane) as usize;
        ds.push((m.s - r.s_sumo).abs());
    }
    ds.sort_by(f64::total_cmp);
    let q = |f: f64| ds[((ds.len() - 1) as f64 * f) as usize];
    let share = same_lane as f64 / n as f64;
    eprintln!(
        "{what}: {n} samples outside lane changes; carriageway {:.2} %, lane {:.2} %; \
         |s - SUMO's position| median {:.2} m, p90 {:.2} m, p99 {:.2} m, max {:.2} m",
        100.0 * same_cw as f64 / n as f64,
        100.0 * share,
        q(0.5),
        q(0.9),
        q(0.99),
        ds[ds.len() - 1]
    );
    assert!(n > 40_000, "{n} samples");
    assert_eq!(same_cw, n, "carriageway");
    assert!(share >= 0.99, "lane agreement {share}");
    assert!(
        ds[ds.len() - 1] < 0.5,
        "s off SUMO's position by {} m",
        ds[ds.len() - 1]
    );
}

/// RMSE (m) at 1..5 s of the points `at(point)` of `ticks` against `truth` (id, 0.1 s step) at
/// the same times; and the number of points at 5 s.
fn rmse_against(
    truth: &std::collections::HashMap<(&str, i64), (f64, f64)>,
    ticks: &[deeptrack::api::TickResult],
    at: impl Fn(&deeptrack::api::Point) -> (f64, f64),
) -> ([f64; 5], usize) {
    let (mut se, mut n) = ([0.0f64; 5], [0usize; 5]);
    for t in ticks {
        for p in &t.predictions {
            for (h, q) in p.points.iter().enumerate() {
                let Some(&(x, y)) = truth.get(&(p.id.as_str(), (q.t * 10.0).round() as i64)) else {
                    continue;
                };
                let (px, py) = at(q);
                se[h] += (px - x).powi(2) + (py - y).powi(2);
                n[h] += 1;
            }
        }
    }
    let mut out = [0.0; 5];
    for h in 0..5 {
        out[h] = (se[h] / n[h].max(1) as f64).sqrt();
    }
    (out, n[4])
}

/// Posts 0.1 s frames of updates to a daemon and collects the 1..5 s points of its ticks.
async fn replay_frames(
    cfg: Config,
    frames: Vec<Vec<serde_json::Value>>,
) -> Vec<deeptrack::api::TickResult> {
    let bodies: Vec<serde_json::Value> = frames.into_iter().map(serde_json::Value::Array).collect();
    ticks_of(cfg, &bodies, "?horizons=4,9,14,19,24").await
}

/// The rows of each 0.1 s step, as `update(row)`.
fn by_step(
    rows: &[FcdRow],
    update: impl Fn(&FcdRow) -> serde_json::Value,
) -> Vec<Vec<serde_json::Value>> {
    let mut out: Vec<Vec<serde_json::Value>> = Vec::new();
    let mut last = f64::NAN;
    for r in rows {
        if r.t != last {
            out.push(Vec::new());
            last = r.t;
        }
        out.last_mut().unwrap().push(update(r));
    }
    out
}

/// The SUMO site's traffic twice: in world x/y through the map (scored in world coordinates), and
/// the very same motion straightened onto a straight road in the road frame (each sample's matched
/// s and d; westbound 5 km further on, so that nobody neighbours across), scored there. The site
/// layer's cost on a 500 m curve is the difference.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_curved_road_predicts_as_well_as_the_same_traffic_on_a_straight_one() {
    let (dir, rows) = sumo_site();
    let mut cfg = common::test_config();
    cfg.site.map_file = dir.path().join("site.geojson").display().to_string();
    let site = Site::load(&cfg.site).unwrap().unwrap();
    let world: std::collections::HashMap<(&str, i64), (f64, f64)> = rows
        .iter()
        .map(|r| ((r.id.as_str(), (r.t * 10.0).round() as i64), (r.x, r.y)))
        .collect();
    let matched: std::collections::HashMap<(&str, i64), (f64, f64, i32)> = rows
        .iter()
        .map(|r| {
            let m = site
                .locate((r.x, r.y), Some(r.angle), Some(r.carriageway))
                .unwrap();
            let y = m.s + 5000.0 * m.carriageway as f64;
            (
                (r.id.as_str(), (r.t * 10.0).round() as i64),
                (m.d, y, m.lane),
            )
        })
        .collect();
    let curved = replay_frames(
        cfg,
        by_step(
            &rows,
            |r| serde_json::json!({"id": r.id, "t": r.t, "e": r.x, "n": r.y, "heading": r.angle}),
        ),
    )
    .await;
    let straight = replay_frames(
        common::test_config(),
        by_step(&rows, |r| {
            let (x, y, lane) = matched[&(r.id.as_str(), (r.t * 10.0).round() as i64)];
            serde_json::json!({"id": r.id, "t": r.t, "x": x, "y": y, "lane": lane})
        }),
    )
    .await;
    let truth_road: std::collections::HashMap<(&str, i64), (f64, f64)> =
        matched.iter().map(|(k, v)| (*k, (v.0, v.1))).collect();
    let (c, n_c) = rmse_against(&world, &curved, |q| {
        let m = q.map.expect("a map point");
        (m.e, m.n)
    });
    let (s, n_s) = rmse_against(&truth_road, &straight, |q| (q.x, q.y));
    let f = |r: &[f64; 5]| r.map(|x| format!("{x:.3}")).join("/");
    eprintln!(
        "SUMO site, RMSE 1-5 s: curved in world coordinates {} m ({n_c} points at 5 s); the same traffic straightened, road frame {} m ({n_s})",
        f(&c),
        f(&s)
    );
    assert!(n_c > 10_000 && n_s > 10_000, "{n_c} {n_s}");
    for h in 0..5 {
        assert!(
            c[h] <= s[h] * 1.05,
            "{} s: curved {:.3} m against straight {:.3} m",
            h + 1,
            c[h],
            s[h]
        );
    }
}

/// `deeptrack replay` of SUMO's own FCD (the XML `--fcd-output` writes, ramps and all) against a
/// daemon on a map drawn from the network by `deeptrack_train.net_map` (what an operator does for
/// their own site): every update accepted (the ramps' vehicles tracked off the map), the
/// predictions scored in world coordinates, as well as the same traffic scores in the road frame
/// by the daemon's own live rule.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sumo_fcd_replay_on_its_map_is_scored_in_world_coordinates() {
    let (dir, map) = sumo_site_map();
    let mut cfg = common::test_config();
    cfg.site.map_file = map.display().to_string();
    let d = common::start(cfg).await;
    let r = deeptrack::replay::run(&common::replay_args(&d.base, dir.path().join("fcd.xml")))
        .await
        .unwrap();
    eprint!("{}", deeptrack::replay::table(&r));
    assert_eq!(r.format, "SumoFcd");
    assert_eq!(r.n_rejected, 0, "{r:?}");
    assert!(r.n_scored > 20_000, "{} scored", r.n_scored);
    let live = r.live.as_ref().expect("live scores");
    for h in 0..5 {
        let (world, road) = (r.rmse_m[h], live.rmse_m[h]);
        assert!(
            (world - road).abs() <= 0.1 * road,
            "{} s: {world} m in world coordinates, {road} m live in the road frame",
            h + 1
        );
    }
    assert!(r.rmse_m[4] < 4.5 && r.rmse_m[0] < 0.5, "{:?}", r.rmse_m);
}

/// `deeptrack replay --send sdsm|cpm --site-config`: the same SUMO FCD minute re-encoded as SAE
/// J3224 SDSMs and as ETSI CPMs (UPER, binary messages) through the georeferenced site map scores
/// as the same minute sent as ingest JSON: every update accepted, the same predictions scored; the
/// CPM's RMSE within 1 cm at every horizon, the SDSM's within 0.25 m (its 0.1 m units).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replay_sent_as_sdsm_or_cpm_scores_as_the_same_replay_in_json() {
    let (dir, map) = sumo_site_map();
    let mut cfg = common::test_config();
    cfg.site.map_file = map.display().to_string();
    (cfg.site.origin_lat_deg, cfg.site.origin_lon_deg) = (Some(37.8367), Some(-122.2994));
    let site = Site::load(&cfg.site).unwrap().unwrap();
    let mut reports = Vec::new();
    for form in ["json", "sdsm", "cpm"] {
        let d = common::start(cfg.clone()).await;
        let mut args = common::replay_args(&d.base, dir.path().join("fcd.xml"));
        args.duration_s = Some(60.0);
        args.send = deeptrack::replay::standards::Sender::new(form, Some(site.clone())).unwrap();
        let r = deeptrack::replay::run(&args).await.unwrap();
        eprint!("{}", deeptrack::replay::table(&r));
        assert_eq!((r.sent_as.as_str(), r.n_rejected), (form, 0), "{r:?}");
        reports.push(r);
    }
    let json = &reports[0];
    assert!(json.n_scored > 5_000, "{} scored", json.n_scored);
    // a CPM's centimetres change nothing that shows; an SDSM's 0.1 m steps are velocity noise of
    // up to 1 m/s at 10 Hz, which the network feels (the I-80 SDSM test measures the same)
    let mut apart = Vec::new();
    for (r, tolerance) in reports[1..].iter().zip([0.25, 0.01]) {
        for h in 0..5 {
            let d = (r.rmse_m[h] - json.rmse_m[h]).abs();
            eprintln!(
                "{} s: {} RMSE {:.4} m, json {:.4} m, apart {d:.4} m",
                h + 1,
                r.sent_as,
                r.rmse_m[h],
                json.rmse_m[h]
            );
            apart.push((r.sent_as.clone(), r.n_scored, h + 1, d, tolerance));
        }
    }
    for (form, n, h, d, tolerance) in apart {
        assert_eq!(n, json.n_scored, "{form}");
        assert!(d < tolerance, "{h} s: {form} {d} m from json");
    }
    let no_map = deeptrack::replay::standards::Sender::new("cpm", None);
    assert!(no_map.unwrap_err().to_string().contains("--site-config"));
}

/// The SUMO site of [`sumo_site`] and its map drawn by `deeptrack_train.net_map`.
fn sumo_site_map() -> (tempfile::TempDir, std::path::PathBuf) {
    let (dir, _) = sumo_site();
    let map = dir.path().join("net-map.geojson");
    run_ok(
        std::process::Command::new(root().join("training/.venv/bin/python"))
            .current_dir(root().join("training"))
            .args(["-m", "deeptrack_train.net_map"])
            .arg(dir.path().join("site.net.xml"))
            .args(["--carriageway", "eastbound=e_up,e_acc,e_mid,e_dec,e_out"])
            .args(["--carriageway", "westbound=w_a,w_b", "--out"])
            .arg(&map),
    );
    (dir, map)
}

/// Runs `cmd`, which must succeed (its stderr shown if not).
fn run_ok(cmd: &mut std::process::Command) {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The curved site's network written as OpenDRIVE by netconvert, and its two carriageways as
/// `site.carriageways` (the road ids netconvert gave SUMO's edges, read from its `sumoId`s).
fn sumo_site_xodr(dir: &std::path::Path) -> SiteConfig {
    let xodr = dir.join("site.xodr");
    run_ok(
        std::process::Command::new(root().join("training/.venv/bin/netconvert"))
            .arg("--sumo-net-file")
            .arg(dir.join("site.net.xml"))
            .arg("--opendrive-output")
            .arg(&xodr)
            .args(["--output.original-names", "true"]),
    );
    let text = std::fs::read_to_string(&xodr).unwrap();
    // each <road id=".."> ... <userData code="sumoId" value=".."/> ... </road>
    let mut road_of: std::collections::HashMap<String, String> = Default::default();
    for road in text.split("<road ").skip(1) {
        let attr = |s: &str, key: &str| {
            let at = s.find(&format!("{key}=\"")).map(|k| k + key.len() + 2)?;
            Some(s[at..at + s[at..].find('"')?].to_string())
        };
        let body = &road[..road.find("</road>").unwrap()];
        if let (Some(id), Some(k)) = (attr(road, " id"), body.find("code=\"sumoId\"")) {
            road_of.insert(attr(&body[k..], "value").unwrap(), id);
        }
    }
    let chain = |name: &str, edges: &[&str]| deeptrack::config::RoadChain {
        name: name.into(),
        roads: edges.iter().map(|e| format!("-{}", road_of[*e])).collect(),
    };
    SiteConfig {
        map_file: xodr.display().to_string(),
        carriageways: vec![
            chain("eastbound", &["e_up", "e_acc", "e_mid", "e_dec", "e_out"]),
            chain("westbound", &["w_a", "w_b"]),
        ],
        ..SiteConfig::default()
    }
}

/// The same network read two ways: as OpenDRIVE by the daemon (the `xodr` crate), and as SUMO's
/// own network by `deeptrack_train.net_map`. Both draw the same carriageways: reference lines
/// within 1 cm but at a few junction vertices (within 5 cm), the same lanes and widths, ramps on the same stretches within 0.5 m; and the
/// OpenDRIVE map matches SUMO's lanes and positions as the drawn map does.
#[test]
fn an_opendrive_map_reads_as_the_same_site_as_its_sumo_network() {
    let (dir, map) = sumo_site_map();
    let from_net = Site::load(&SiteConfig {
        map_file: map.display().to_string(),
        ..SiteConfig::default()
    })
    .unwrap()
    .unwrap();
    let cfg = sumo_site_xodr(dir.path());
    let from_xodr = Site::load(&cfg).unwrap().unwrap();
    assert_eq!(from_xodr.carriageways.len(), 2);
    for (a, b) in from_xodr.carriageways.iter().zip(&from_net.carriageways) {
        assert_eq!(a.name, b.name);
        let off = a
            .line
            .points()
            .iter()
            .map(|&p| b.line.project(p).d.abs())
            .fold(0.0, f64::max);
        let len = (a.line.length() - b.line.length()).abs();
        let over_1cm = a
            .line
            .points()
            .iter()
            .filter(|&&p| b.line.project(p).d.abs() > 0.01)
            .count();
        eprintln!(
            "{}: {} vertices ({over_1cm} over 1 cm from the net's line), {:.2} m; farthest {off:.4} m, lengths {len:.3} m apart; lanes {:?}",
            a.name,
            a.line.points().len(),
            a.line.length(),
            a.lanes
        );
        // the two differ only at junctions, where netconvert fits the internal lanes' shapes
        assert!(off < 0.05 && over_1cm <= 10 && len < 0.5, "{off} {len}");
        assert_eq!(a.lanes.len(), b.lanes.len(), "{}", a.name);
        for (la, lb) in a.lanes.iter().zip(&b.lanes) {
            assert!((la.width_m - lb.width_m).abs() < 1e-3);
            assert_eq!(la.stretches.len(), lb.stretches.len(), "{la:?} {lb:?}");
            for (ra, rb) in la.stretches.iter().zip(&lb.stretches) {
                assert_eq!(ra.kind, rb.kind);
                assert!(
                    (ra.from_s - rb.from_s).abs() < 0.5 && (ra.to_s - rb.to_s).abs() < 0.5,
                    "{ra:?} {rb:?}"
                );
            }
        }
    }
    let rows = fcd_rows(dir.path());
    lanes_and_positions_match(&from_xodr, &rows, "SUMO curved site, OpenDRIVE map");
}
