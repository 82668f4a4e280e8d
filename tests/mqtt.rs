//! MQTT publishing against a real broker: Debian's Mosquitto (installed by
//! `scripts/setup-system.sh`), started by the test on a free loopback port. A subscriber gets every
//! tick of a replay, in order, with the same predictions as the WebSocket stream; with the broker
//! down the daemon predicts as before, counts what it dropped, and reconnects once the broker is
//! back.

mod common;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use deeptrack::api::{AlertsReply, TickResult};
use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};

/// A Mosquitto broker, killed when dropped.
struct Broker {
    _child: Killed,
    port: u16,
}

fn mosquitto(port: u16) -> Broker {
    let bin = ["/usr/sbin/mosquitto", "/usr/bin/mosquitto"]
        .into_iter()
        .find(|p| std::path::Path::new(p).exists())
        .expect("mosquitto (scripts/setup-system.sh installs it)");
    let child = Command::new(bin)
        .args(["-p", &port.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("mosquitto starts");
    let t0 = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "mosquitto did not listen"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    Broker {
        _child: Killed(child),
        port,
    }
}

fn mqtt_config(port: u16) -> deeptrack::config::Config {
    let mut cfg = test_config();
    cfg.mqtt.host = "127.0.0.1".into();
    cfg.mqtt.port = port;
    cfg.mqtt.site = "test-site".into();
    cfg.mqtt.reconnect_min_s = 0.1;
    cfg.mqtt.reconnect_max_s = 0.5;
    cfg
}

/// What the test subscriber receives, as it arrives: (topic, tick) of every prediction topic of
/// the test site, and the site's alerts messages.
struct Received {
    ticks: tokio::sync::mpsc::UnboundedReceiver<(String, TickResult)>,
    alerts: tokio::sync::mpsc::UnboundedReceiver<AlertsReply>,
}

async fn subscriber(port: u16) -> Received {
    let mut o = MqttOptions::new("test-subscriber", "127.0.0.1", port);
    o.set_max_packet_size(16 << 20, 64 << 10);
    let (client, mut events) = AsyncClient::new(o, 16);
    client
        .subscribe("deeptrack/test-site/+/predictions", QoS::AtLeastOnce)
        .await
        .unwrap();
    client
        .subscribe("deeptrack/test-site/alerts", QoS::AtLeastOnce)
        .await
        .unwrap();
    let (alerts_tx, alerts) = tokio::sync::mpsc::unbounded_channel();
    let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
    let (subscribed_tx, subscribed) = tokio::sync::oneshot::channel();
    let mut subscribed_tx = Some(subscribed_tx);
    let mut acks = 0;
    tokio::spawn(async move {
        let _client = client;
        while let Ok(ev) = events.poll().await {
            match ev {
                Event::Incoming(Packet::SubAck(_)) => {
                    acks += 1;
                    if acks == 2 {
                        if let Some(s) = subscribed_tx.take() {
                            let _ = s.send(());
                        }
                    }
                }
                Event::Incoming(Packet::Publish(p)) if p.topic.ends_with("/alerts") => {
                    let a: AlertsReply = serde_json::from_slice(&p.payload).expect("alerts");
                    let _ = alerts_tx.send(a);
                }
                Event::Incoming(Packet::Publish(p)) => {
                    let tick: TickResult = serde_json::from_slice(&p.payload).expect("a tick");
                    let _ = tx.send((p.topic.clone(), tick));
                }
                _ => {}
            }
        }
    });
    tokio::time::timeout(Duration::from_secs(10), subscribed)
        .await
        .expect("subscribed")
        .unwrap();
    Received { ticks: rx, alerts }
}

fn parity_replay(base: &str) -> deeptrack::replay::ReplayArgs {
    replay_args(base, root().join("tests/fixtures/parity_scene.csv"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_subscriber_on_a_real_mosquitto_gets_every_tick_in_order() {
    let broker = mosquitto(free_port());
    let mut got = subscriber(broker.port).await;
    let d = start(mqtt_config(broker.port)).await;
    let stream = subscribe(&d).await;
    // at 20 times real time: as fast as the replay goes, a fast machine makes ticks faster than
    // the broker acknowledges them, and the daemon drops what its bounded queue cannot hold
    // (counted; a test of its own below): here every tick is to arrive
    let mut args = parity_replay(&d.base);
    args.speed = Some(20.0);
    let report = deeptrack::replay::run(&args).await.unwrap();
    assert!(report.n_scored > 0 && report.n_rejected == 0, "{report:?}");
    let last = settle(&d).await;
    // (the quiet clock may publish one more tick after `last`: compare up to `last`)
    let mut streamed = stream.until(last).await;
    streamed.retain(|t| t.tick <= last);

    let mut over_mqtt = Vec::new();
    while over_mqtt.last().is_none_or(|t: &TickResult| t.tick < last) {
        let (topic, tick) = tokio::time::timeout(Duration::from_secs(10), got.ticks.recv())
            .await
            .expect("every tick reaches the subscriber")
            .unwrap();
        assert_eq!(topic, "deeptrack/test-site/road/predictions");
        over_mqtt.push(tick);
    }
    let ticks = |v: &[TickResult]| v.iter().map(|t| t.tick).collect::<Vec<_>>();
    // the stream client may have joined a tick or two late; from its first tick on, the same ticks
    let first = streamed[0].tick;
    let from: Vec<_> = over_mqtt
        .iter()
        .filter(|t| t.tick >= first)
        .cloned()
        .collect();
    assert_eq!(ticks(&from), ticks(&streamed), "every tick, in order");
    assert!(
        over_mqtt.windows(2).all(|w| w[1].tick == w[0].tick + 1),
        "no gap"
    );
    let n_pred: usize = over_mqtt.iter().map(|t| t.predictions.len()).sum();
    assert!(n_pred > 1000, "{n_pred} predictions");
    for (m, s) in from.iter().zip(&streamed) {
        let ids = |t: &TickResult| {
            t.predictions
                .iter()
                .map(|p| p.id.clone())
                .collect::<Vec<_>>()
        };
        assert_eq!(ids(m), ids(s), "tick {}", m.tick);
        assert_eq!(
            m.predictions.first().map(|p| &p.points),
            s.predictions.first().map(|p| &p.points)
        );
    }
    // every message the daemon handed to its client arrived (the quiet clock may still be
    // ticking: count until the two agree)
    let mut ticks_after = 0;
    let mut alerts: Vec<AlertsReply> = Vec::new();
    let t0 = Instant::now();
    loop {
        while let Ok(m) = got.ticks.try_recv() {
            // ticks only: an alerts message drained before a later tick does not shift its number
            assert_eq!(m.1.tick, last + 1 + ticks_after as i64, "in order");
            ticks_after += 1;
        }
        while let Ok(a) = got.alerts.try_recv() {
            alerts.push(a);
        }
        let received = over_mqtt.len() + ticks_after + alerts.len();
        let published = metric(
            &metrics_text(&d.base).await,
            "deeptrack_mqtt_published_total",
        );
        if published == received as f64 {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "{published} published, {received} received"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // the alerts topic: a message for each tick with alerts, the same alerts as the stream's
    let with_alerts: Vec<&TickResult> = streamed.iter().filter(|t| !t.alerts.is_empty()).collect();
    assert!(!with_alerts.is_empty(), "the parity scene raises alerts");
    for t in &with_alerts {
        let a = alerts
            .iter()
            .find(|a| a.tick == t.tick)
            .expect("on the alerts topic");
        assert_eq!(a.alerts, t.alerts, "tick {}", t.tick);
    }
    assert!(alerts.iter().all(|a| !a.alerts.is_empty()));
    let text = metrics_text(&d.base).await;
    assert_eq!(
        metric(&text, "deeptrack_mqtt_dropped_total{reason=\"queue_full\"}"),
        0.0
    );
    assert_eq!(
        metric(&text, "deeptrack_mqtt_dropped_total{reason=\"lagging\"}"),
        0.0
    );
    assert_eq!(metric(&text, "deeptrack_mqtt_connected"), 1.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_the_broker_down_predictions_go_on_and_the_drops_are_counted() {
    let port = free_port();
    let d = start(mqtt_config(port)).await;
    let stream = subscribe(&d).await;
    let report = deeptrack::replay::run(&parity_replay(&d.base))
        .await
        .unwrap();
    // the same scores as the replay test without MQTT (tests/replay.rs): nothing waited for a broker
    let off = &fixture()["offline_eval"];
    assert_eq!(report.n_scored as u64, off["n_samples"].as_u64().unwrap());
    let last = settle(&d).await;
    let streamed = stream.until(last).await;
    assert!(streamed.len() > 100, "{} ticks", streamed.len());

    let text = metrics_text(&d.base).await;
    let published = metric(&text, "deeptrack_mqtt_published_total");
    let dropped = metric(&text, "deeptrack_mqtt_dropped_total{reason=\"queue_full\"}");
    let lagging = metric(&text, "deeptrack_mqtt_dropped_total{reason=\"lagging\"}");
    // the client queue (mqtt.queue = 8) holds what it can; every other tick is dropped and counted
    assert_eq!(published, 8.0, "{text}");
    assert!(
        published + dropped + lagging >= streamed.len() as f64,
        "{text}"
    );
    assert!(dropped > 80.0, "{dropped}");
    assert!(metric(&text, "deeptrack_mqtt_connection_errors_total") >= 1.0);
    assert_eq!(metric(&text, "deeptrack_mqtt_connected"), 0.0);

    // the broker comes up: the daemon connects within its backoff (at most 0.5 s here)
    let _broker = mosquitto(port);
    let t0 = Instant::now();
    while metric(&metrics_text(&d.base).await, "deeptrack_mqtt_connected") != 1.0 {
        assert!(t0.elapsed() < Duration::from_secs(10), "never reconnected");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// A tracker's client publishing every frame of the parity scene to its topic, QoS 1, in order.
async fn publish_frames(port: u16, topic: &str, frames: &[String]) {
    let mut o = MqttOptions::new("test-tracker", "127.0.0.1", port);
    o.set_max_packet_size(64 << 10, 1 << 20);
    let (client, mut events) = AsyncClient::new(o, 64);
    let driver = tokio::spawn(async move { while events.poll().await.is_ok() {} });
    for f in frames {
        client
            .publish(topic, QoS::AtLeastOnce, false, f.clone())
            .await
            .unwrap();
    }
    client.disconnect().await.unwrap();
    let _ = tokio::time::timeout(Duration::from_secs(10), driver).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tracker_publishing_to_the_broker_is_predicted_as_over_http() {
    let broker = mosquitto(free_port());
    let mut cfg = mqtt_config(broker.port);
    cfg.mqtt.ingest = vec![deeptrack::config::MqttIngest {
        topic: "test-site/radar/tracks".into(),
        source: "radar".into(),
        clock: true,
        format: deeptrack::config::IngestFormat::Json,
    }];
    cfg.mqtt.ingest_queue = 10_000;
    // no wall-clock ticks while one daemon waits for the other: both tick on their updates only
    cfg.scene.quiet_fallback_s = 3600.0;
    let mut http_cfg = test_config();
    http_cfg.scene.quiet_fallback_s = 3600.0;
    let over_mqtt = start(cfg).await;
    let over_http = start(http_cfg).await;
    let (s_mqtt, s_http) = (subscribe(&over_mqtt).await, subscribe(&over_http).await);
    // the daemon subscribes once connected: a probe that does not parse (counted as refused) is
    // sent until it arrives
    let t0 = Instant::now();
    while metric(
        &metrics_text(&over_mqtt.base).await,
        "deeptrack_mqtt_ingest_messages_total{result=\"refused\"}",
    ) < 1.0
    {
        publish_frames(broker.port, "test-site/radar/tracks", &["not json".into()]).await;
        assert!(t0.elapsed() < Duration::from_secs(10), "never subscribed");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let frames: Vec<String> = frames(&scene())
        .iter()
        .map(|(_, f)| f.to_string())
        .collect();
    let http = reqwest::Client::new();
    for f in &frames {
        let v: serde_json::Value = serde_json::from_str(f).unwrap();
        let r = post_updates(&http, &over_http.base, &v).await;
        assert!(r.rejected.is_empty(), "{r:?}");
    }
    publish_frames(broker.port, "test-site/radar/tracks", &frames).await;
    let t0 = Instant::now();
    let accepted = "deeptrack_mqtt_ingest_messages_total{result=\"accepted\"}";
    while metric(&metrics_text(&over_mqtt.base).await, accepted) < frames.len() as f64 {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "not every frame applied"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let (last_m, last_h) = (settle(&over_mqtt).await, settle(&over_http).await);
    assert_eq!(last_m, last_h, "the same ticks");
    let (m, h) = (s_mqtt.until(last_m).await, s_http.until(last_h).await);
    let from = m[0].tick.max(h[0].tick);
    let (m, h): (Vec<_>, Vec<_>) = (
        m.into_iter()
            .filter(|t| (from..=last_m).contains(&t.tick))
            .collect(),
        h.into_iter()
            .filter(|t| (from..=last_h).contains(&t.tick))
            .collect(),
    );
    let ticks = |v: &[TickResult]| v.iter().map(|t| t.tick).collect::<Vec<_>>();
    let dropped = metric(
        &metrics_text(&over_mqtt.base).await,
        "deeptrack_ws_dropped_messages_total",
    );
    assert!(
        m.len() > 100 && m.len() == h.len(),
        "{:?} vs {:?}, dropped {dropped}",
        ticks(&m),
        ticks(&h)
    );
    let mut n = 0;
    for (a, b) in m.iter().zip(&h) {
        assert_eq!(a.tick, b.tick);
        assert_eq!(a.predictions.len(), b.predictions.len(), "tick {}", a.tick);
        for (p, q) in a.predictions.iter().zip(&b.predictions) {
            assert_eq!(
                p.id,
                format!("radar/{}", q.id),
                "the topic's source names its vehicles"
            );
            assert_eq!(p.points, q.points, "tick {} {}", a.tick, q.id);
            n += 1;
        }
    }
    assert!(n > 1000, "{n} predictions compared");
    let text = metrics_text(&over_mqtt.base).await;
    for r in ["queue_full", "rate_limited", "rejected"] {
        let name = format!("deeptrack_mqtt_ingest_messages_total{{result=\"{r}\"}}");
        assert_eq!(metric(&text, &name), 0.0, "{r}");
    }
}

/// Hostile messages on a tracker's topic: each is refused or rejected with its reason and counted,
/// the valid updates beside a bad one are kept, a batch over `limits.max_batch` or a source over its
/// budget is refused whole, and a packet over `max_ingest_bytes` costs the connection, which the
/// daemon opens again and goes on ingesting.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_ingest_messages_are_refused_counted_and_the_rest_kept() {
    let broker = mosquitto(free_port());
    let mut cfg = mqtt_config(broker.port);
    let topic = "test-site/radar/tracks";
    cfg.mqtt.ingest = vec![deeptrack::config::MqttIngest {
        topic: topic.into(),
        source: "radar".into(),
        clock: true,
        format: deeptrack::config::IngestFormat::Json,
    }];
    cfg.mqtt.max_ingest_bytes = 64 << 10;
    cfg.limits.max_batch = 100;
    cfg.limits.updates_per_s_per_source = 1.0;
    cfg.limits.update_burst_per_source = 300.0;
    let d = start(cfg).await;
    let count = |text: &str, r: &str| {
        metric(
            text,
            &format!("deeptrack_mqtt_ingest_messages_total{{result=\"{r}\"}}"),
        )
    };
    // the daemon subscribes after each connection: a probe that does not parse is sent until one
    // is counted (returns the refusals counted so far)
    let subscribed = async || {
        let before = count(&metrics_text(&d.base).await, "refused");
        let t0 = Instant::now();
        loop {
            publish_frames(broker.port, topic, &["{\"id\": ".into()]).await;
            tokio::time::sleep(Duration::from_millis(50)).await;
            let now = count(&metrics_text(&d.base).await, "refused");
            if now > before {
                return now;
            }
            assert!(t0.elapsed() < Duration::from_secs(10), "never subscribed");
        }
    };
    let until = async |what: &[(&str, f64)]| {
        let t0 = Instant::now();
        loop {
            let text = metrics_text(&d.base).await;
            if what.iter().all(|(r, n)| count(&text, r) >= *n) {
                return text;
            }
            assert!(t0.elapsed() < Duration::from_secs(20), "{text}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    };
    let refused = subscribed().await;
    let at = |id: &str, t: f64, x: f64| {
        format!(
            "{{\"id\": \"{id}\", \"t\": {t}, \"x\": {x}, \"y\": {}}}",
            50.0 + 2.5 * t
        )
    };
    let update = |id: &str, x: f64| at(id, 0.0, x);
    let batch = |n: usize, t: f64| {
        let u: Vec<String> = (0..n).map(|k| at(&format!("b{k}"), t, 5.5)).collect();
        format!("[{}]", u.join(","))
    };
    // absurd values beside valid neighbours (an x far off the road, an empty id, a number JSON cannot
    // hold), then bodies refused whole: null, deep nesting, one update over limits.max_batch
    let bad = [
        format!(
            "[{}, {}, {}, {{\"id\": \"inf\", \"t\": 0.0, \"x\": 1e999, \"y\": 1.0}}, {}]",
            update("ok1", 5.5),
            update("far", 1e12),
            update("", 5.5),
            update("ok2", 9.1)
        ),
        "null".into(),
        format!("{}{}", "[".repeat(200), "]".repeat(200)),
        batch(101, 0.0),
    ];
    publish_frames(broker.port, topic, &bad).await;
    let text = until(&[("rejected", 1.0), ("refused", refused + 3.0)]).await;
    assert_eq!(count(&text, "refused"), refused + 3.0);
    assert_eq!(count(&text, "accepted"), 0.0);
    for reason in ["malformed", "out_of_bounds", "bad_id"] {
        let name = format!("deeptrack_track_updates_total{{result=\"{reason}\"}}");
        assert!(metric(&text, &name) >= 1.0, "{reason}: {text}");
    }
    // a packet over max_ingest_bytes costs the connection; the daemon connects and subscribes again
    let huge = format!("[{}]", vec![update("h", 5.5); 2000].join(","));
    assert!(huge.len() > 64 << 10);
    publish_frames(broker.port, topic, &[huge]).await;
    let t0 = Instant::now();
    while metric(
        &metrics_text(&d.base).await,
        "deeptrack_mqtt_connection_errors_total",
    ) < 1.0
    {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the huge packet was taken"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    subscribed().await;
    // 2 + 200 updates within the burst of 300, then one batch over the budget, refused whole
    publish_frames(
        broker.port,
        topic,
        &[batch(100, 0.1), batch(100, 0.2), batch(100, 0.3)],
    )
    .await;
    let text = until(&[("accepted", 2.0), ("rate_limited", 1.0)]).await;
    assert_eq!(
        (count(&text, "accepted"), count(&text, "rate_limited")),
        (2.0, 1.0)
    );
    assert_eq!(count(&text, "queue_full"), 0.0);
    assert_eq!(metric(&text, "deeptrack_mqtt_connected"), 1.0);
    // the valid neighbours of the bad updates are tracked, and so are the batches
    for id in ["radar/ok1", "radar/ok2", "radar/b0", "radar/b99"] {
        let r = reqwest::get(format!("{}/v1/vehicles/{id}", d.base))
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{id}");
    }
}
