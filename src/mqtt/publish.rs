//! Publication: each tick cut by carriageway into one message a topic, handed to the client's
//! bounded queue with `try_publish`. A full queue (broker slow or down) drops the message and counts
//! it; a publisher that falls behind the broadcast loses ticks, counted as `lagging`.

use std::sync::Arc;

use rumqttc::{AsyncClient, QoS};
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
    /// The alerts of every carriageway: `<prefix>/<site>/alerts`.
    alerts: String,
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
        let alerts = format!("{}/{}/alerts", cfg.topic_prefix, cfg.site);
        Topics { routes, alerts }
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        let alerts = std::iter::once(self.alerts.as_str());
        self.routes.iter().map(|(t, _)| t.as_str()).chain(alerts)
    }

    /// The tick's messages, one a topic; on the alerts topic, the tick's alerts when it has any
    /// (an alert's end is in the list of the tick that clears it).
    pub fn messages(&self, p: &Published) -> Vec<(&str, Vec<u8>)> {
        let t = &p.tick;
        let alerts = (!t.alerts.is_empty()).then(|| {
            let reply = crate::api::AlertsReply {
                tick: t.tick,
                t0: t.t0,
                alerts: t.alerts.clone(),
            };
            let body = serde_json::to_vec(&reply).expect("serializable");
            (self.alerts.as_str(), body)
        });
        self.routes
            .iter()
            .map(|(topic, cw)| {
                let body = match cw {
                    None => p.text().to_vec(),
                    Some(c) => p
                        .subset(|x| x.carriageway.as_deref() == Some(c.as_str()))
                        .concat(),
                };
                (topic.as_str(), body)
            })
            .chain(alerts)
            .collect()
    }
}

pub(super) fn qos(q: u8) -> QoS {
    match q {
        0 => QoS::AtMostOnce,
        1 => QoS::AtLeastOnce,
        _ => QoS::ExactlyOnce,
    }
}

pub(super) struct Publisher {
    pub(super) client: AsyncClient,
    pub(super) topics: Topics,
    pub(super) qos: QoS,
    pub(super) retain: bool,
    pub(super) max_bytes: usize,
    pub(super) metrics: Arc<Metrics>,
}

impl Publisher {
    pub(super) async fn run(self, mut ticks: broadcast::Receiver<Arc<Published>>) {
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

#[cfg(test)]
mod tests {
    use super::*;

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
            4,
            "one message a carriageway, the empty one too, and the alerts"
        );
        let (topic, body) = &msgs[3];
        assert_eq!(*topic, "deeptrack/default/alerts");
        let alerts: crate::api::AlertsReply = serde_json::from_slice(body).unwrap();
        assert_eq!((alerts.tick, &alerts.alerts), (t.tick, &t.alerts));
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
            assert!(got.not_predicted.is_empty() && got.alerts.is_empty());
        }
        // without a map: the whole tick, not-predicted entries included, as the stream sends it
        let road = Topics::new(&cfg, &[]);
        let road = road.messages(&p);
        assert_eq!(road[0].1, p.text().to_vec());
        // a tick without alerts publishes none
        t.alerts.clear();
        let quiet = Published::new(Arc::new(t));
        assert_eq!(Topics::new(&cfg, &[]).messages(&quiet).len(), 1);
    }

    #[test]
    fn topics_follow_the_site_map_and_cannot_be_wildcards() {
        let cfg = MqttConfig {
            host: "broker".into(),
            site: "a9-km12".into(),
            ..Default::default()
        };
        let road: Vec<_> = Topics::new(&cfg, &[]).names().map(String::from).collect();
        assert_eq!(
            road,
            [
                "deeptrack/a9-km12/road/predictions",
                "deeptrack/a9-km12/alerts"
            ]
        );
        let cws = ["north".to_string(), "south/#+".to_string()];
        let t: Vec<_> = Topics::new(&cfg, &cws).names().map(String::from).collect();
        assert_eq!(
            t,
            [
                "deeptrack/a9-km12/north/predictions",
                "deeptrack/a9-km12/south___/predictions",
                "deeptrack/a9-km12/alerts"
            ]
        );
    }
}
