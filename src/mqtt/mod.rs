//! Publishing every tick to an MQTT broker, for corridors: each roadside unit owns its section and
//! publishes to `<topic_prefix>/<site>/<carriageway>/predictions`; the broker (Mosquitto, or a
//! clustered EMQX/HiveMQ) carries the fan-out to the traffic-management centre, so the TMC holds
//! one broker connection instead of one WebSocket per unit.
//!
//! Two tasks, neither on the tick's path:
//! - the *publisher* reads the same broadcast of published ticks as the stream clients. It cuts
//!   each tick by carriageway (one message each, even an empty one, so a subscriber sees every
//!   tick; without a site map one `road` message with the whole tick) and hands the messages to the
//!   client's bounded queue with `try_publish`. A full queue (broker slow or down) drops the message
//!   and counts it; a publisher that falls behind the broadcast loses ticks, counted as `lagging`.
//! - the *connection* drives rumqttc's event loop: it connects, resends, answers pings, and after
//!   an error waits a backoff (doubling from `reconnect_min_s` to `reconnect_max_s`, reset by a
//!   connection acknowledged) before the next attempt.
//!
//! Memory held is bounded by `queue` messages plus rumqttc's in-flight window (set to the same
//! size); a clean session drops what was in flight when a connection is lost rather than piling it
//! up for a broker that may be gone for hours.

use std::sync::Arc;
use std::time::Duration;

use rumqttc::{AsyncClient, Event, EventLoop, MqttOptions, Packet, QoS};
use tokio::sync::broadcast::{self, error::RecvError};

use crate::config::MqttConfig;
use crate::metrics::Metrics;
use crate::view::Published;

/// The topic segment of a carriageway name: MQTT's level separator and wildcards become `_`.
fn level(name: &str) -> String {
    name.chars()
        .map(|c| match c {
            '/' | '+' | '#' | '\0' => '_',
            c => c,
        })
        .collect()
}

/// Where each tick goes: the topics, and the carriageway each one carries (None: the whole tick).
pub struct Topics {
    routes: Vec<(String, Option<String>)>,
}

impl Topics {
    /// One topic per carriageway of the site map, or one `road` topic without a map.
    pub fn new(cfg: &MqttConfig, carriageways: &[String]) -> Topics {
        let topic = |cw: &str| {
            format!(
                "{}/{}/{}/predictions",
                cfg.topic_prefix,
                cfg.site,
                level(cw)
            )
        };
        let routes = match carriageways.is_empty() {
            true => vec![(topic("road"), None)],
            false => carriageways
                .iter()
                .map(|c| (topic(c), Some(c.clone())))
                .collect(),
        };
        Topics { routes }
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.routes.iter().map(|(t, _)| t.as_str())
    }

    /// The tick's messages, one a topic.
    pub fn messages(&self, p: &Published) -> Vec<(&str, Vec<u8>)> {
        self.routes
            .iter()
            .map(|(topic, cw)| {
                let body = match cw {
                    None => p.text.to_vec(),
                    Some(c) => p
                        .subset(|x| x.carriageway.as_deref() == Some(c.as_str()))
                        .concat(),
                };
                (topic.as_str(), body)
            })
            .collect()
    }
}

fn qos(q: u8) -> QoS {
    match q {
        0 => QoS::AtMostOnce,
        1 => QoS::AtLeastOnce,
        _ => QoS::ExactlyOnce,
    }
}

fn options(cfg: &MqttConfig) -> MqttOptions {
    let mut o = MqttOptions::new(&cfg.client_id, &cfg.host, cfg.port);
    o.set_keep_alive(Duration::from_secs_f64(cfg.keep_alive_s))
        .set_clean_session(true)
        .set_max_packet_size(64 << 10, cfg.max_message_bytes + 1024)
        .set_inflight(cfg.queue.clamp(1, u16::MAX as usize) as u16);
    if !cfg.username.is_empty() {
        o.set_credentials(&cfg.username, &cfg.password);
    }
    o
}

/// Starts the publisher and the connection tasks; they run until aborted.
pub fn spawn(
    cfg: &MqttConfig,
    carriageways: &[String],
    ticks: broadcast::Receiver<Arc<Published>>,
    metrics: Arc<Metrics>,
) -> [tokio::task::JoinHandle<()>; 2] {
    let (client, events) = AsyncClient::new(options(cfg), cfg.queue);
    let topics = Topics::new(cfg, carriageways);
    tracing::info!(broker = %format!("{}:{}", cfg.host, cfg.port),
        topics = ?topics.names().collect::<Vec<_>>(), qos = cfg.qos, retain = cfg.retain,
        "publishing predictions to MQTT");
    let publisher = Publisher {
        client,
        topics,
        qos: qos(cfg.qos),
        retain: cfg.retain,
        max_bytes: cfg.max_message_bytes,
        metrics: metrics.clone(),
    };
    let backoff = Backoff::new(cfg.reconnect_min_s, cfg.reconnect_max_s);
    [
        tokio::spawn(publisher.run(ticks)),
        tokio::spawn(connection(events, backoff, metrics)),
    ]
}

struct Publisher {
    client: AsyncClient,
    topics: Topics,
    qos: QoS,
    retain: bool,
    max_bytes: usize,
    metrics: Arc<Metrics>,
}

impl Publisher {
    async fn run(self, mut ticks: broadcast::Receiver<Arc<Published>>) {
        loop {
            match ticks.recv().await {
                Ok(p) => self.publish(&p),
                Err(RecvError::Lagged(n)) => {
                    let lost = n.saturating_mul(self.topics.routes.len() as u64);
                    self.dropped("lagging", lost);
                }
                Err(RecvError::Closed) => return,
            }
        }
    }

    fn publish(&self, p: &Published) {
        for (topic, body) in self.topics.messages(p) {
            if body.len() > self.max_bytes {
                self.dropped("too_big", 1);
                continue;
            }
            match self.client.try_publish(topic, self.qos, self.retain, body) {
                Ok(()) => self.metrics.mqtt_published.inc(),
                Err(_) => self.dropped("queue_full", 1),
            }
        }
    }

    fn dropped(&self, reason: &str, n: u64) {
        let m = self.metrics.mqtt_dropped.with_label_values(&[reason]);
        m.inc_by(n);
    }
}

/// Reconnect delays: doubling from `min` to `max`, back to `min` once a connection is acknowledged.
#[derive(Debug, Clone)]
pub struct Backoff {
    min: Duration,
    max: Duration,
    next: Duration,
}

impl Backoff {
    pub fn new(min_s: f64, max_s: f64) -> Backoff {
        let min = Duration::from_secs_f64(min_s);
        Backoff {
            min,
            max: Duration::from_secs_f64(max_s),
            next: min,
        }
    }

    /// The delay before the next attempt, and doubles the one after.
    pub fn failed(&mut self) -> Duration {
        let d = self.next;
        self.next = (self.next * 2).min(self.max);
        d
    }

    pub fn connected(&mut self) {
        self.next = self.min;
    }
}

async fn connection(mut events: EventLoop, mut backoff: Backoff, m: Arc<Metrics>) {
    loop {
        match events.poll().await {
            Ok(Event::Incoming(Packet::ConnAck(_))) => {
                backoff.connected();
                m.mqtt_connected.set(1);
                tracing::info!("MQTT broker connected");
            }
            Ok(_) => {}
            Err(e) => {
                m.mqtt_connected.set(0);
                m.mqtt_connection_errors.inc();
                let wait = backoff.failed();
                tracing::warn!(error = %e, retry_in_s = wait.as_secs_f64(),
                    "MQTT broker unreachable; predictions go on, messages are dropped and counted");
                tokio::time::sleep(wait).await;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_to_its_cap_and_resets_on_connect() {
        let mut b = Backoff::new(0.5, 3.0);
        let got: Vec<f64> = (0..5).map(|_| b.failed().as_secs_f64()).collect();
        assert_eq!(got, [0.5, 1.0, 2.0, 3.0, 3.0]);
        b.connected();
        assert_eq!(b.failed().as_secs_f64(), 0.5);
    }

    #[test]
    fn each_carriageway_topic_carries_its_own_predictions_every_tick() {
        let mut t = crate::view::tests::tick(6);
        for (i, p) in t.predictions.iter_mut().enumerate() {
            p.carriageway = Some(if i % 3 == 0 { "south" } else { "north" }.into());
        }
        let p = Published::new(Arc::new(t.clone()));
        let cfg = MqttConfig::default();
        let cws = ["north", "south", "ramp"].map(String::from);
        let topics = Topics::new(&cfg, &cws);
        let msgs = topics.messages(&p);
        assert_eq!(
            msgs.len(),
            3,
            "one message a carriageway, the empty one too"
        );
        for ((topic, body), cw) in msgs.iter().zip(&cws) {
            assert_eq!(*topic, format!("deeptrack/default/{cw}/predictions"));
            let got: crate::api::TickResult = serde_json::from_slice(body).unwrap();
            let want: Vec<_> = (t.predictions.iter())
                .filter(|x| x.carriageway.as_ref() == Some(cw))
                .map(|x| x.id.clone())
                .collect();
            let ids: Vec<_> = got.predictions.iter().map(|x| x.id.clone()).collect();
            assert_eq!(ids, want, "{cw}");
            assert_eq!((got.tick, got.tracked), (t.tick, t.tracked));
            assert!(got.not_predicted.is_empty());
        }
        // without a map: the whole tick, not-predicted entries included, as the stream sends it
        let road = Topics::new(&cfg, &[]);
        let road = road.messages(&p);
        assert_eq!(road[0].1, p.text.to_vec());
    }

    #[test]
    fn topics_follow_the_site_map_and_cannot_be_wildcards() {
        let cfg = MqttConfig {
            host: "broker".into(),
            site: "a9-km12".into(),
            ..Default::default()
        };
        let road: Vec<_> = Topics::new(&cfg, &[]).names().map(String::from).collect();
        assert_eq!(road, ["deeptrack/a9-km12/road/predictions"]);
        let cws = ["north".to_string(), "south/#+".to_string()];
        let t: Vec<_> = Topics::new(&cfg, &cws).names().map(String::from).collect();
        assert_eq!(
            t,
            [
                "deeptrack/a9-km12/north/predictions",
                "deeptrack/a9-km12/south___/predictions"
            ]
        );
    }
}
