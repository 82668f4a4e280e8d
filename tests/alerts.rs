//! Alerts end to end: a vehicle closing on a stopped one and a vehicle heading into a closed lane,
//! fed through `POST /v1/tracks`, come out of `GET /v1/alerts`, the prediction stream and the
//! metrics, with the lead time measured when the events happen; alerts need the `read` role.

mod common;

use deeptrack::api::{AlertKind, AlertState, AlertsReply, TickResult};
use deeptrack::config::ZoneConfig;
use serde_json::{json, Value};

fn lane_x(lane: i32) -> f64 {
    (lane as f64 - 0.5) * 3.66
}

/// At time `t`: `stopped` in lane 2 at y = 300 m; `fast` in lane 2 at 25 m/s, 180 m behind it at
/// t = 0 (outside the network's neighbour grid until the last second: it sees no leader, and
/// drives through it at t = 7 s); `merger` in lane 3 at 30 m/s, entering the closed stretch 400..500 m at
/// t = 6.67 s; `calm` in lane 5, far from everything.
fn frame(t: f64) -> Value {
    let v = |id: &str, lane: i32, y: f64| json!({"id": id, "t": t, "x": lane_x(lane), "y": y, "lane": lane});
    json!([
        v("stopped", 2, 300.0),
        v("fast", 2, 120.0 + 25.0 * t),
        v("merger", 3, 200.0 + 30.0 * t),
        v("calm", 5, 100.0 + 20.0 * t),
    ])
}

fn closed_lane() -> ZoneConfig {
    ZoneConfig {
        name: "lane 3 closed".into(),
        kind: "closed_lane".into(),
        carriageway: String::new(),
        polygon: vec![[7.32, 400.0], [10.98, 400.0], [10.98, 500.0], [7.32, 500.0]],
    }
}

async fn alerts(base: &str, token: Option<&str>) -> (u16, Option<AlertsReply>) {
    let mut r = reqwest::Client::new().get(format!("{base}/v1/alerts"));
    if let Some(t) = token {
        r = r.bearer_auth(t);
    }
    let r = r.send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.ok())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_collision_course_and_a_closed_lane_are_alerted_seconds_ahead() {
    let mut cfg = common::test_config();
    cfg.alerts.zones = vec![closed_lane()];
    let d = common::start(cfg).await;
    let stream = common::subscribe(&d).await;
    let client = reqwest::Client::new();
    let mut seen: Vec<AlertsReply> = Vec::new();
    for k in 0..=75 {
        let t = k as f64 * 0.1;
        let r = common::post_updates(&client, &d.base, &frame(t)).await;
        assert_eq!(r.accepted, 4, "{:?}", r.first_reason());
        if k % 2 == 0 {
            common::settle(&d).await;
            let (status, a) = alerts(&d.base, None).await;
            assert_eq!(status, 200);
            seen.push(a.unwrap());
        }
    }
    let last = common::settle(&d).await;
    // the first tick each alert appears in
    let first = |kind: &str| {
        seen.iter()
            .find_map(|s| {
                s.alerts
                    .iter()
                    .find(|a| a.kind.as_str() == kind)
                    .map(|a| (s.t0, a.clone()))
            })
            .unwrap_or_else(|| panic!("no {kind} alert in {seen:?}"))
    };
    let (t_conflict, c) = first("conflict");
    assert_eq!(c.vehicles, ["fast", "stopped"]);
    assert_eq!(c.state, AlertState::Raised);
    assert!(c.probability >= 0.5, "{c:?}");
    // the time to collision falls to 1.5 s at t = 5.52 s (37.5 m from the stopped one's rear at
    // 25 m/s): alerted at least 2 s before, and the alert says when (the network expects the
    // fast one to slow down a little, so a little later)
    assert!(t_conflict <= 3.5, "raised at {t_conflict}");
    let predicted = t_conflict + c.time_to_event_s;
    assert!(
        (5.0..=7.0).contains(&predicted),
        "predicted at {predicted} s: {c:?}"
    );
    let (t_zone, z) = first("zone_intrusion");
    assert_eq!(
        (z.vehicles.as_slice(), z.zone.as_deref()),
        (&["merger".to_string()][..], Some("lane 3 closed"))
    );
    assert!(t_zone + 2.0 <= 6.67, "raised at {t_zone}");
    // one event, one alert: the conflict keeps its id from raise to the end of the run
    let ids: std::collections::HashSet<&str> = seen
        .iter()
        .flat_map(|s| &s.alerts)
        .filter(|a| a.kind == AlertKind::Conflict)
        .map(|a| a.id.as_str())
        .collect();
    assert_eq!(ids.len(), 1, "{ids:?}");
    assert!(seen
        .iter()
        .flat_map(|s| &s.alerts)
        .all(|a| !a.vehicles.contains(&"calm".to_string())));
    // the stream carries the same alerts with each tick
    let ticks: Vec<TickResult> = stream.until(last).await;
    let streamed = ticks
        .iter()
        .find(|t| (t.t0 - t_conflict).abs() < 1e-9)
        .expect("tick streamed");
    assert!(streamed.alerts.iter().any(|a| a.id == c.id));
    // the events happened: counted as alerted, with their lead times
    let m = common::metrics_text(&d.base).await;
    let g = |name: &str| common::metric(&m, name);
    assert_eq!(
        g("deeptrack_alert_events_total{alerted=\"yes\",kind=\"conflict\"}"),
        1.0
    );
    assert_eq!(
        g("deeptrack_alert_events_total{alerted=\"yes\",kind=\"zone_intrusion\"}"),
        1.0
    );
    assert_eq!(
        g("deeptrack_alert_events_total{alerted=\"no\",kind=\"conflict\"}"),
        0.0
    );
    assert_eq!(g("deeptrack_alerts_raised_total{kind=\"conflict\"}"), 1.0);
    // observed at the first tick past 5.52 s
    let lead = g("deeptrack_alert_lead_time_seconds_sum{kind=\"conflict\"}");
    assert!(
        (lead - (5.6 - t_conflict)).abs() < 0.21,
        "lead {lead} s, raised at {t_conflict}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn alerts_need_the_read_role() {
    let mut cfg = common::test_config();
    cfg.auth.tokens =
        "radar:ingest+clock:tracker-secret-0123456789; tmc:read:reader-secret-0123456789".into();
    let d = common::start(cfg).await;
    assert_eq!(alerts(&d.base, None).await.0, 401);
    assert_eq!(
        alerts(&d.base, Some("tracker-secret-0123456789")).await.0,
        403
    );
    let (status, a) = alerts(&d.base, Some("reader-secret-0123456789")).await;
    assert_eq!((status, a.map(|a| a.alerts.len())), (200, Some(0)));
}

/// A source with the ingest role only parks a ghost vehicle in front of another source's car:
/// the conflict it makes names the ghost, with its source; the other source's car that the ghost
/// does not approach is in no alert.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hostile_sources_alerts_name_its_own_vehicles() {
    const TRACKER: &str = "tracker-secret-0123456789";
    const EVIL: &str = "evil-secret-0123456789ab";
    const READER: &str = "reader-secret-0123456789";
    let mut cfg = common::test_config();
    cfg.auth.tokens =
        format!("radar:ingest+clock:{TRACKER}; evil:ingest:{EVIL}; tmc:read:{READER}");
    let d = common::start(cfg).await;
    let client = reqwest::Client::new();
    let post = |token: &'static str, body: Value| {
        client
            .post(format!("{}/v1/tracks", d.base))
            .bearer_auth(token)
            .json(&body)
            .send()
    };
    for k in 0..=50 {
        let t = k as f64 * 0.1;
        let v = |id: &str, lane: i32, y: f64| json!({"id": id, "t": 1000.0 + t, "x": lane_x(lane), "y": y, "lane": lane});
        let r = post(
            TRACKER,
            json!([
                v("car", 2, 100.0 + 25.0 * t),
                v("other", 5, 100.0 + 25.0 * t)
            ]),
        );
        assert_eq!(r.await.unwrap().status(), 200);
        let r = post(EVIL, json!([v("ghost", 2, 260.0)]));
        assert_eq!(r.await.unwrap().status(), 200);
    }
    let mut raised = Vec::new();
    for _ in 0..100 {
        let (status, a) = alerts(&d.base, Some(READER)).await;
        assert_eq!(status, 200);
        raised = a.unwrap().alerts;
        if raised.iter().any(|a| a.kind == AlertKind::Conflict) {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    let conflicts: Vec<_> = raised
        .iter()
        .filter(|a| a.kind == AlertKind::Conflict)
        .collect();
    assert_eq!(conflicts.len(), 1, "{raised:?}");
    assert_eq!(conflicts[0].vehicles, ["radar/car", "evil/ghost"]);
    assert!(
        raised
            .iter()
            .all(|a| !a.vehicles.contains(&"radar/other".to_string())),
        "{raised:?}"
    );
}
