//! The real server on a loopback port: the parity scene over HTTP and WebSocket, a synthetic scene,
//! and bad input.

mod common;

use std::collections::HashMap;

use common::*;
use deeptrack::publish::TickResult;
use futures::{SinkExt, StreamExt};
use serde_json::{json, Value};
use tokio_tungstenite::tungstenite::Message;

async fn post(d: &Daemon, body: impl Into<reqwest::Body>, ctype: &str) -> (u16, Value) {
    let r = reqwest::Client::new()
        .post(format!("{}/v1/tracks", d.base))
        .header("content-type", ctype)
        .body(body)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    let text = r.text().await.unwrap();
    let v = serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("answer {status} is not JSON ({e}): {text:?}"));
    (status, v)
}

async fn get(d: &Daemon, path: &str) -> (u16, Value) {
    let r = reqwest::get(format!("{}{path}", d.base)).await.unwrap();
    let status = r.status().as_u16();
    let text = r.text().await.unwrap();
    let v = serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("GET {path}: answer {status} is not JSON ({e}): {text:?}"));
    (status, v)
}

async fn metrics(d: &Daemon) -> String {
    metrics_text(&d.base).await
}

fn check_against_fixture(ticks: &[TickResult]) {
    let fx = fixture();
    let by_tick: HashMap<i64, &TickResult> = ticks.iter().map(|t| (t.tick, t)).collect();
    let mut n = 0;
    for ((g, id), p) in pairs(&fx) {
        let tick = by_tick
            .get(&g)
            .unwrap_or_else(|| panic!("tick {g} not streamed"));
        let pred = tick
            .predictions
            .iter()
            .find(|q| q.id == id)
            .unwrap_or_else(|| panic!("{id} missing at {g}"));
        assert!((pred.t0 - p["t0"].as_f64().unwrap()).abs() < 1e-9);
        let want = as_f32s(&p["pred"]);
        let mut got = Vec::new();
        for (k, pt) in pred.points.iter().enumerate() {
            assert!((pt.t - (pred.t0 + (k + 1) as f64 * 0.2)).abs() < 1e-9);
            got.extend([
                (pt.x - pred.x0) as f32,
                (pt.y - pred.y0) as f32,
                pt.sigma_x as f32,
                pt.sigma_y as f32,
                pt.rho as f32,
            ]);
        }
        let diff = max_abs_diff(&got, &want);
        assert!(diff < 1e-4, "{id} at {g}: max |diff| {diff}");
        n += 1;
    }
    assert!(n >= 20);
    for t in ticks {
        for p in &t.predictions {
            assert_eq!(p.points.len(), 25);
            assert!(p.points.iter().all(|q| q.x.is_finite()
                && q.y.is_finite()
                && q.sigma_x > 0.0
                && q.rho.abs() < 1.0));
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http_ingest_reproduces_the_fixture() {
    let d = start(test_config()).await;
    let stream = subscribe(&d).await;
    for (_, frame) in frames(&scene()) {
        let (status, resp) = post(&d, frame.to_string(), "application/json").await;
        assert_eq!(status, 200, "{resp}");
    }
    let last = settle(&d).await;
    let ticks = stream.until(last).await;
    assert!(ticks.len() > 100, "{} ticks", ticks.len());
    check_against_fixture(&ticks);
    let m = metrics(&d).await;
    assert_eq!(metric(&m, "deeptrack_ws_dropped_messages_total"), 0.0);
    assert!(metric(&m, "deeptrack_tick_duration_seconds_count") > 100.0);
    assert!(metric(&m, "deeptrack_update_to_prediction_seconds_count") > 1000.0);
    assert!(metric(&m, "deeptrack_inference_batch_size_sum") > 0.0);
    assert!(metric(&m, "deeptrack_predictions_total") > 100.0);
    // the stages split every tick: each is observed once a tick (the model where it predicts) and
    // together they are the tick's time, less the few observations between them (a tick in
    // flight during the scrape may have observed its first stages only)
    let ticks = metric(&m, "deeptrack_tick_duration_seconds_count");
    let stage = |s: &str, what: &str| {
        metric(
            &m,
            &format!("deeptrack_tick_stage_duration_seconds_{what}{{stage=\"{s}\"}}"),
        )
    };
    let stages = [
        "snapshot",
        "queue",
        "model",
        "candidates",
        "choose",
        "alerts",
        "publication",
        "store",
    ];
    for s in stages.iter().filter(|s| **s != "model") {
        let n = stage(s, "count");
        assert!(n == ticks || n == ticks + 1.0, "{s}: {n} of {ticks} ticks");
    }
    // what a tick leaves to learn is learned once each tick, after its publication (outside the
    // stages: a tick may be published and not yet learned from when scraped)
    let learned = metric(&m, "deeptrack_learning_duration_seconds_count");
    assert!(
        learned == ticks || learned + 1.0 == ticks,
        "learned from {learned} of {ticks} ticks"
    );
    let predicting = metric(&m, "deeptrack_inference_duration_seconds_count");
    assert_eq!(stage("model", "count"), predicting);
    assert!(
        predicting > 0.5 * ticks,
        "{predicting} of {ticks} ticks predicted"
    );
    let sum: f64 = stages.iter().map(|s| stage(s, "sum")).sum();
    let tick_s = metric(&m, "deeptrack_tick_duration_seconds_sum");
    assert!(
        sum <= tick_s * (1.0 + 2.0 / ticks) && sum >= 0.9 * tick_s,
        "stages {sum} s against ticks {tick_s} s"
    );
    for name in [
        "deeptrack_inference_duration_seconds_bucket",
        "deeptrack_tracked_vehicles",
        "deeptrack_ws_clients",
        "deeptrack_build_info",
        "deeptrack_track_updates_total",
    ] {
        assert!(m.contains(name), "{name} missing");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_ingest_reproduces_the_fixture() {
    let d = start(test_config()).await;
    let stream = subscribe(&d).await;
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("{}/v1/ingest", d.ws))
        .await
        .unwrap();
    for (_, frame) in frames(&scene()) {
        ws.send(Message::Text(frame.to_string().into()))
            .await
            .unwrap();
        let ack: Value = match ws.next().await.unwrap().unwrap() {
            Message::Text(t) => serde_json::from_str(&t).unwrap(),
            m => panic!("unexpected {m:?}"),
        };
        assert_eq!(ack["rejected"].as_array().unwrap().len(), 0, "{ack}");
    }
    let last = settle(&d).await;
    check_against_fixture(&stream.until(last).await);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ndjson_is_accepted() {
    let d = start(test_config()).await;
    let body = "{\"id\": 1, \"t\": 0.0, \"x\": 5.5, \"y\": 10.0}\n{\"id\": \"b\", \"t\": 0.0, \"x\": 9.1, \"y\": 20.0}\n";
    let (status, resp) = post(&d, body, "application/x-ndjson").await;
    assert_eq!((status, resp["accepted"].as_u64()), (200, Some(2)));
    let (status, v) = get(&d, "/v1/vehicles/b").await;
    assert_eq!(status, 200);
    assert_eq!(v["track"]["last"]["lane"], 3);
}

/// 4 s of a synthetic scene: every vehicle with 3 s of history gets finite predictions, and a vehicle
/// at constant speed in an empty lane gets a straight-line prediction.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn synthetic_scene_gives_sane_predictions() {
    let d = start(test_config()).await;
    let lane_x = |lane: i32| (lane as f64 - 0.5) * 3.66;
    for k in 0..=40 {
        let t = k as f64 * 0.1;
        let mut batch =
            vec![json!({"id": "solo", "t": t, "x": lane_x(1), "y": 100.0 + 25.0 * t, "lane": 1})];
        for (j, lane) in [3, 3, 4, 4, 5].iter().enumerate() {
            let y = 60.0 + 30.0 * j as f64 + 15.0 * t;
            batch.push(
                json!({"id": format!("c{j}"), "t": t, "x": lane_x(*lane), "y": y, "lane": lane}),
            );
        }
        if k >= 20 {
            batch.push(
                json!({"id": "late", "t": t, "x": lane_x(2), "y": 150.0 + 20.0 * t, "lane": 2}),
            );
        }
        let (status, _) = post(&d, Value::Array(batch).to_string(), "application/json").await;
        assert_eq!(status, 200);
    }
    settle(&d).await;
    let (_, tick) = get(&d, "/v1/predictions").await;
    assert!(
        (tick["t0"].as_f64().unwrap() - 3.8).abs() < 1e-9,
        "{}",
        tick["t0"]
    );
    let preds = tick["predictions"].as_array().unwrap();
    assert_eq!(preds.len(), 6, "solo and c0..c4");
    for p in preds {
        for q in p["points"].as_array().unwrap() {
            assert!(q["x"].as_f64().unwrap().is_finite() && q["y"].as_f64().unwrap().is_finite());
        }
    }
    let solo = preds.iter().find(|p| p["id"] == "solo").unwrap();
    let last = &solo["points"][24];
    let (x, y, t) = (
        last["x"].as_f64().unwrap(),
        last["y"].as_f64().unwrap(),
        last["t"].as_f64().unwrap(),
    );
    let err = ((x - lane_x(1)).powi(2) + (y - (100.0 + 25.0 * t)).powi(2)).sqrt();
    assert!(err < 2.0, "constant-speed vehicle: 5 s error {err:.2} m");
    let (status, late) = get(&d, "/v1/vehicles/late").await;
    assert_eq!(status, 200);
    assert!(late["prediction"].is_null());
    assert!(
        late["not_predicted_reason"]
            .as_str()
            .unwrap()
            .contains("history"),
        "{late}"
    );
}

/// The same 4 s posted as one batch ordered by vehicle: every vehicle is in the last tick.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_batch_in_any_order_predicts_every_vehicle() {
    let d = start(test_config()).await;
    let mut batch = Vec::new();
    for v in 0..8 {
        for k in 0..=40 {
            let u = deeptrack::synth::update(v, 8, 4, k as f64 * 0.1);
            batch.push(json!({"id": u.id, "t": u.t, "x": u.x, "y": u.y, "lane": u.lane}));
        }
    }
    let (status, r) = post(&d, Value::Array(batch).to_string(), "application/json").await;
    assert_eq!(status, 200, "{r}");
    settle(&d).await;
    let (_, tick) = get(&d, "/v1/predictions").await;
    assert!((tick["t0"].as_f64().unwrap() - 3.8).abs() < 1e-9);
    assert_eq!(
        tick["predictions"].as_array().unwrap().len(),
        8,
        "{}",
        tick["not_predicted"]
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_gets_4xx_with_a_reason_and_valid_data_is_kept() {
    let mut cfg = test_config();
    cfg.limits.max_body_bytes = 4096;
    cfg.scene.max_vehicles = 3;
    let d = start(cfg).await;
    let ok = |id: &str, t: f64| json!({"id": id, "t": t, "x": 5.0, "y": 10.0 + t});
    // malformed JSON
    let (s, r) = post(&d, "[{\"id\": 1, \"t\": ", "application/json").await;
    assert_eq!(s, 400);
    assert!(r["reason"].as_str().unwrap().contains("malformed"), "{r}");
    // NaN is not JSON: that element alone is refused, the valid one beside it is kept
    let (s, r) = post(
        &d,
        "[{\"id\": 1, \"t\": NaN, \"x\": 1, \"y\": 1}, {\"id\": \"n\", \"t\": 0.5, \"x\": 1, \"y\": 1}]",
        "application/json",
    )
    .await;
    assert_eq!((s, r["accepted"].as_u64()), (422, Some(1)), "{r}");
    assert_eq!(r["rejected"][0]["code"], "malformed", "{r}");
    // oversize body
    let big = Value::Array((0..200).map(|k| ok("big", k as f64)).collect()).to_string();
    let (s, r) = post(&d, big, "application/json").await;
    assert_eq!(
        (s, r["code"].as_str()),
        (413, Some("body_too_large")),
        "{r}"
    );
    // wrong content type
    let (s, r) = post(&d, "x", "text/plain").await;
    assert_eq!(s, 415, "{r}");
    // a valid batch, then time going backwards beside a valid update
    let (s, _) = post(
        &d,
        json!([ok("a", 1.0), ok("a", 2.0)]).to_string(),
        "application/json",
    )
    .await;
    assert_eq!(s, 200);
    let (s, r) = post(
        &d,
        json!([ok("a", 1.5), ok("b", 2.0)]).to_string(),
        "application/json",
    )
    .await;
    assert_eq!(s, 422);
    assert_eq!(r["accepted"], 1);
    assert_eq!(r["rejected"][0]["index"], 0);
    assert!(
        r["rejected"][0]["reason"]
            .as_str()
            .unwrap()
            .contains("not after"),
        "{r}"
    );
    let (_, a) = get(&d, "/v1/vehicles/a").await;
    assert_eq!(a["track"]["samples"], 2, "the buffer of a is intact: {a}");
    assert_eq!(a["track"]["last"]["t"], 2.0);
    let (s, _) = get(&d, "/v1/vehicles/b").await;
    assert_eq!(s, 200, "the valid update beside the bad one was kept");
    // unknown fields, non-finite after parsing (1e999 overflows), out of bounds, bad id
    let bad = json!([
        {"id": "c", "t": 2.0, "x": 5.0, "y": 1.0, "velocity": 3.0},
        {"id": "c", "t": 2.0, "x": 500.0, "y": 1.0},
        {"id": "", "t": 2.0, "x": 5.0, "y": 1.0},
        ok("c", 2.0)
    ]);
    let (s, r) = post(&d, bad.to_string(), "application/json").await;
    assert_eq!(s, 422);
    assert_eq!(r["accepted"], 1);
    let reasons: Vec<&str> = r["rejected"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x["reason"].as_str().unwrap())
        .collect();
    assert!(reasons[0].contains("unknown field"), "{reasons:?}");
    assert!(reasons[1].contains("outside"), "{reasons:?}");
    assert!(reasons[2].contains("id"), "{reasons:?}");
    let (s, r) = post(
        &d,
        "[{\"id\": \"z\", \"t\": 1e999, \"x\": 1, \"y\": 1}]",
        "application/json",
    )
    .await;
    assert_eq!(
        (s, r["rejected"][0]["code"].as_str()),
        (422, Some("malformed")),
        "{r}"
    );
    // over the vehicle cap (3): a, b, c are current, so d is refused and the others stay
    let (s, r) = post(
        &d,
        json!([ok("d", 2.05), ok("a", 2.1)]).to_string(),
        "application/json",
    )
    .await;
    assert_eq!(s, 422, "{r}");
    assert!(
        r["rejected"][0]["reason"].as_str().unwrap().contains("cap"),
        "{r}"
    );
    assert_eq!(r["accepted"], 1);
    let (_, a) = get(&d, "/v1/vehicles/a").await;
    assert_eq!(a["track"]["samples"], 3);
    // the daemon still serves, and every rejection was counted
    let (s, _) = get(&d, "/healthz").await;
    assert_eq!(s, 200);
    let m = metrics(&d).await;
    for (label, min) in [
        ("not_newer", 1.0),
        ("unknown_field", 1.0),
        ("out_of_bounds", 1.0),
        ("bad_id", 1.0),
        ("vehicle_cap", 1.0),
        ("malformed", 2.0),
    ] {
        let line = format!("deeptrack_track_updates_total{{result=\"{label}\"}}");
        assert!(metric(&m, &line) >= min, "{label}");
    }
    // whole bodies refused: malformed JSON, the oversize body, the wrong content type
    for (code, n) in [
        ("malformed", 1.0),
        ("body_too_large", 1.0),
        ("unsupported_media_type", 1.0),
    ] {
        let line = format!("deeptrack_http_refusals_total{{code=\"{code}\"}}");
        assert_eq!(metric(&m, &line), n, "{code}");
    }
    let (s, _) = get(&d, "/v1/vehicles/nobody").await;
    assert_eq!(s, 404);
}
