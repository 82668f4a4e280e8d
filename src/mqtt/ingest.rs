//! Ingest from trackers that publish to the broker (`[[mqtt.ingest]]`): every message on a
//! subscribed topic is one POST /v1/tracks body of that topic's source, read by the same rules
//! ([`crate::ingest::json_messages`] and the CPM reader), charged to the same per-source rate budget
//! and applied through the same [`crate::feed::Feed::ingest`], so its updates are checked, counted
//! and predicted exactly like HTTP ones. MQTT has no answer to a publish: each message's outcome is
//! counted (`deeptrack_mqtt_ingest_messages_total{result}`) and a refusal logged at debug level.
//!
//! The connection task hands messages over a bounded queue (`mqtt.ingest_queue`) with `try_send`,
//! so a tracker publishing faster than the scene takes updates loses messages, counted as
//! `queue_full`, instead of growing the daemon's memory or stalling the broker connection.

use std::sync::Arc;

use bytes::Bytes;
use tokio::sync::mpsc;

use crate::config::{IngestFormat, MqttIngest};
use crate::http::routes::AppState;
use crate::ingest::{self, split::BodyError, Message};
use crate::metrics::Metrics;
use crate::scene::Source;

/// A message taken from the broker: the index of its `[[mqtt.ingest]]` entry and its payload.
pub struct Delivery {
    pub entry: usize,
    pub payload: Bytes,
}

/// The subscribed topics, and where their messages go.
pub struct Subscriptions {
    entries: Vec<MqttIngest>,
    queue: mpsc::Sender<Delivery>,
    metrics: Arc<Metrics>,
}

impl Subscriptions {
    pub fn topics(&self) -> impl Iterator<Item = &str> {
        self.entries.iter().map(|e| e.topic.as_str())
    }

    /// Hands a message of `topic` to the ingest task; a message of a topic not subscribed (the
    /// broker may still deliver one from before a reconnect) is ignored.
    pub fn deliver(&self, topic: &str, payload: Bytes) {
        let Some(entry) = self.entries.iter().position(|e| e.topic == topic) else {
            return;
        };
        if self.queue.try_send(Delivery { entry, payload }).is_err() {
            self.count("queue_full");
        }
    }

    fn count(&self, result: &str) {
        self.metrics.mqtt_ingest.with_label_values(&[result]).inc();
    }
}

/// The subscriptions of the config and the task that applies their messages (None without any).
pub fn start(state: &Arc<AppState>) -> Option<(Subscriptions, tokio::task::JoinHandle<()>)> {
    let m = &state.cfg.mqtt;
    if m.ingest.is_empty() {
        return None;
    }
    let (tx, rx) = mpsc::channel(m.ingest_queue);
    let subs = Subscriptions {
        entries: m.ingest.clone(),
        queue: tx,
        metrics: state.metrics.clone(),
    };
    let task = tokio::spawn(apply(state.clone(), m.ingest.clone(), rx));
    Some((subs, task))
}

/// The messages of one payload in the entry's format (the rules of POST /v1/tracks).
fn read(
    format: IngestFormat,
    payload: &[u8],
    l: &crate::config::Limits,
) -> Result<Vec<Message>, BodyError> {
    match format {
        IngestFormat::Json => ingest::json_messages(payload, false, l),
        IngestFormat::Ndjson => ingest::json_messages(payload, true, l),
        IngestFormat::Cpm => ingest::cpm_messages(payload, l),
    }
}

async fn apply(state: Arc<AppState>, entries: Vec<MqttIngest>, mut rx: mpsc::Receiver<Delivery>) {
    let count = |r: &str| state.metrics.mqtt_ingest.with_label_values(&[r]).inc();
    while let Some(d) = rx.recv().await {
        let e = &entries[d.entry];
        let messages = match read(e.format, &d.payload, &state.cfg.limits) {
            Ok(m) => m,
            Err(err) => {
                tracing::debug!(topic = %e.topic, code = err.code(), "MQTT ingest message refused");
                count("refused");
                continue;
            }
        };
        // the source's budget is shared with its HTTP and WebSocket ingest, if it has a token too
        if !state.take_budget(&e.source, ingest::cost(&messages)) {
            count("rate_limited");
            continue;
        }
        let src = Source {
            name: &e.source,
            drives_clock: e.clock,
        };
        let resp = state.feed.ingest(src, messages).await;
        count(if resp.rejected.is_empty() {
            "accepted"
        } else {
            "rejected"
        });
    }
}
