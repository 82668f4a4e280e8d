//! The MQTT broker, for corridors: each roadside unit owns its section and publishes every tick to
//! `<topic_prefix>/<site>/<carriageway>/predictions`; the broker (Mosquitto, or a clustered
//! EMQX/HiveMQ) carries the fan-out to the traffic-management centre, so the TMC holds one broker
//! connection instead of one WebSocket per unit. Trackers that publish their updates to the same
//! broker are subscribed too (`[[mqtt.ingest]]`).
//!
//! Three tasks, none on the tick's path:
//! - the *publisher* (`publish.rs`) reads the same broadcast of published ticks as the stream
//!   clients, cuts each tick by carriageway (one message each, even an empty one, so a subscriber
//!   sees every tick; without a site map one `road` message with the whole tick) and hands the
//!   messages to the client's bounded queue, dropping and counting what does not fit;
//! - the *ingest* task ([`ingest`]) applies the messages of the subscribed topics as POST
//!   /v1/tracks bodies of their sources;
//! - the *connection* drives rumqttc's event loop: it connects, subscribes the ingest topics after
//!   every connection acknowledged (a clean session forgets them), hands their messages to the
//!   ingest queue, resends, answers pings, and after an error waits a backoff (doubling from
//!   `reconnect_min_s` to `reconnect_max_s`, reset by a connection acknowledged).
//!
//! Memory held is bounded by `queue` outgoing messages plus rumqttc's in-flight window (set to the
//! same size), and `ingest_queue` incoming ones of at most `max_ingest_bytes`; a clean session drops
//! what was in flight when a connection is lost rather than piling it up for a broker that may be
//! gone for hours.

use std::sync::Arc;
use std::time::Duration;

use rumqttc::{AsyncClient, Event, EventLoop, MqttOptions, Packet};

use crate::config::MqttConfig;
use crate::http::routes::AppState;
use crate::metrics::Metrics;

pub mod ingest;
mod publish;

pub use publish::Topics;

fn options(cfg: &MqttConfig) -> MqttOptions {
    let mut o = MqttOptions::new(&cfg.client_id, &cfg.host, cfg.port);
    o.set_keep_alive(Duration::from_secs_f64(cfg.keep_alive_s))
        .set_clean_session(true)
        .set_max_packet_size(
            (64 << 10).max(cfg.max_ingest_bytes + 1024),
            cfg.max_message_bytes + 1024,
        )
        .set_inflight(cfg.queue.clamp(1, u16::MAX as usize) as u16);
    if !cfg.username.is_empty() {
        o.set_credentials(&cfg.username, &cfg.password);
    }
    o
}

/// Starts the publisher, the ingest task (with `[[mqtt.ingest]]` topics) and the connection; they
/// run until aborted.
pub fn spawn(state: &Arc<AppState>, carriageways: &[String]) -> Vec<tokio::task::JoinHandle<()>> {
    let cfg = &state.cfg.mqtt;
    let (client, events) = AsyncClient::new(options(cfg), cfg.queue);
    let topics = Topics::new(cfg, carriageways);
    let ingest = ingest::start(state);
    tracing::info!(broker = %format!("{}:{}", cfg.host, cfg.port),
        topics = ?topics.names().collect::<Vec<_>>(), qos = cfg.qos, retain = cfg.retain,
        ingest = ?cfg.ingest.iter().map(|i| &i.topic).collect::<Vec<_>>(),
        "publishing predictions to MQTT");
    let publisher = publish::Publisher {
        client: client.clone(),
        topics,
        qos: publish::qos(cfg.qos),
        retain: cfg.retain,
        max_bytes: cfg.max_message_bytes,
        metrics: state.metrics.clone(),
    };
    let backoff = Backoff::new(cfg.reconnect_min_s, cfg.reconnect_max_s);
    let mut tasks = vec![tokio::spawn(publisher.run(state.stream.subscribe()))];
    let (subs, ingest_task) = match ingest {
        Some((s, t)) => (Some(s), Some(t)),
        None => (None, None),
    };
    let link = Link {
        client,
        qos: publish::qos(cfg.qos),
        subs,
    };
    tasks.extend(ingest_task);
    tasks.push(tokio::spawn(connection(
        events,
        link,
        backoff,
        state.metrics.clone(),
    )));
    tasks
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

/// What the connection does besides keeping the link: subscribing the ingest topics and handing
/// their messages on.
struct Link {
    client: AsyncClient,
    qos: rumqttc::QoS,
    subs: Option<ingest::Subscriptions>,
}

impl Link {
    fn connected(&self) {
        for topic in self.subs.iter().flat_map(|s| s.topics()) {
            if let Err(e) = self.client.try_subscribe(topic, self.qos) {
                tracing::warn!(%topic, error = %e, "MQTT ingest topic not subscribed");
            }
        }
    }

    fn incoming(&self, p: rumqttc::Publish) {
        if let Some(s) = &self.subs {
            s.deliver(&p.topic, p.payload);
        }
    }
}

async fn connection(mut events: EventLoop, link: Link, mut backoff: Backoff, m: Arc<Metrics>) {
    loop {
        match events.poll().await {
            Ok(Event::Incoming(Packet::ConnAck(_))) => {
                backoff.connected();
                m.mqtt_connected.set(1);
                tracing::info!("MQTT broker connected");
                link.connected();
            }
            Ok(Event::Incoming(Packet::Publish(p))) => link.incoming(p),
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
}
