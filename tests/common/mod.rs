//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

use std::time::Duration;

use deeptrack::api::TickResult;
use deeptrack::config::Config;
use deeptrack::recording::{self, Recording};
use futures::StreamExt;
use serde_json::Value;
use tokio_tungstenite::tungstenite::Message;

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn model_path() -> PathBuf {
    root().join("models/deeptrack.onnx")
}

/// The faithful (paper) form of the model, neighbours in the ego's frame, shipped beside the default.
#[allow(dead_code)]
pub fn faithful_model_path() -> PathBuf {
    root().join("models/faithful/deeptrack.onnx")
}

pub fn fixture() -> Value {
    let text =
        std::fs::read_to_string(root().join("tests/fixtures/parity.json")).expect("parity fixture");
    serde_json::from_str(&text).unwrap()
}

pub fn scene() -> Recording {
    recording::read(&root().join("tests/fixtures/parity_scene.csv"), None).expect("parity scene")
}

/// The rows grouped into frames (same t), each as a JSON array of updates.
pub fn frames(rec: &Recording) -> Vec<(f64, Value)> {
    let mut out: Vec<(f64, Vec<Value>)> = Vec::new();
    for r in &rec.rows {
        let u = r.wire(0.0, rec.coords());
        let u = serde_json::to_value(u).expect("json");
        match out.last_mut() {
            Some((t, v)) if *t == r.t => v.push(u),
            _ => out.push((r.t, vec![u])),
        }
    }
    out.into_iter().map(|(t, v)| (t, Value::Array(v))).collect()
}

pub fn as_f32s(v: &Value) -> Vec<f32> {
    fn walk(v: &Value, out: &mut Vec<f32>) {
        match v {
            Value::Array(a) => a.iter().for_each(|x| walk(x, out)),
            Value::Number(n) => out.push(n.as_f64().unwrap() as f32),
            _ => panic!("not numeric: {v}"),
        }
    }
    let mut out = Vec::new();
    walk(v, &mut out);
    out
}

/// Fixture pairs keyed by (tick, id).
pub fn pairs(fx: &Value) -> HashMap<(i64, String), Value> {
    fx["pairs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                (
                    p["tick"].as_i64().unwrap(),
                    p["id"].as_str().unwrap().to_string(),
                ),
                p.clone(),
            )
        })
        .collect()
}

/// `deeptrack replay` of `path` against `url` at full speed, no faults.
pub fn replay_args(url: &str, path: PathBuf) -> deeptrack::replay::ReplayArgs {
    deeptrack::replay::ReplayArgs {
        path,
        format: None,
        url: url.into(),
        speed: None,
        from_s: 0.0,
        duration_s: None,
        progress: false,
        token: None,
        faults: None,
        send: Default::default(),
        fresh: false,
        alert_truth: None,
    }
}

/// The shipped defaults on a loopback port, serving the network itself: most tests compare the
/// served predictions with the network's (the parity fixture); the served mixture has tests of
/// its own that turn it on.
pub fn test_config() -> Config {
    let mut c = Config {
        listen: "127.0.0.1:0".into(),
        model: model_path(),
        ..Default::default()
    };
    c.mixture.enabled = false;
    // replays at full speed: on a fast machine the ticks' bytes a second outrun the default
    // per-source stream budget, and the replay's own reader would skip ticks by its rule (which
    // tests/client_costs.rs checks, with budgets of its own)
    c.server.stream_bytes_per_s = 1e10;
    c.server.stream_bytes_per_s_per_source = 1e10;
    c
}

pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// A model input from the JSON form of the fixture and the test vectors (`ego_hist`, `nbr`: slot -> history).
pub fn input_from_json(
    iface: &deeptrack::model::Interface,
    ego_hist: &Value,
    nbr: &Value,
) -> deeptrack::model::ModelInput {
    let mut inp = deeptrack::model::ModelInput::empty(iface);
    for (k, p) in as_f32s(ego_hist).chunks(2).enumerate() {
        inp.ego[k] = [p[0], p[1]];
    }
    for (slot, h) in nbr.as_object().unwrap() {
        let s: usize = slot.parse().unwrap();
        inp.mask[s] = 1.0;
        inp.nbr[s] = as_f32s(h).chunks(2).map(|p| [p[0], p[1]]).collect();
    }
    inp
}

/// A daemon on a loopback port, stopped when `stop` is sent or dropped.
pub struct Daemon {
    pub addr: std::net::SocketAddr,
    pub base: String,
    pub ws: String,
    pub stop: Option<tokio::sync::oneshot::Sender<()>>,
    pub handle: tokio::task::JoinHandle<anyhow::Result<()>>,
}

pub async fn start(cfg: Config) -> Daemon {
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let r = deeptrack::server::start(cfg, async {
        let _ = rx.await;
    })
    .await
    .expect("server starts");
    Daemon {
        addr: r.addr,
        base: format!("http://{}", r.addr),
        ws: format!("ws://{}", r.addr),
        stop: Some(tx),
        handle: r.handle,
    }
}

/// Posts one body of updates to `POST /v1/tracks` and reads the answer.
pub async fn post_updates<T: serde::Serialize + ?Sized>(
    client: &reqwest::Client,
    base: &str,
    body: &T,
) -> deeptrack::api::IngestResponse {
    client
        .post(format!("{base}/v1/tracks"))
        .json(body)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap()
}

/// `GET /metrics` of a daemon without tokens.
pub async fn metrics_text(base: &str) -> String {
    reqwest::get(format!("{base}/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap()
}

/// The value of a Prometheus sample line (`name` or `name{labels}`).
pub fn metric(text: &str, name: &str) -> f64 {
    text.lines()
        .find(|l| l.starts_with(name) && l[name.len()..].starts_with([' ', '{']))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("metric {name} missing"))
}

/// A prediction-stream client collecting every tick until told where to stop.
pub struct Collector {
    stop_at: tokio::sync::watch::Sender<i64>,
    handle: tokio::task::JoinHandle<Vec<TickResult>>,
}

impl Collector {
    /// Every tick up to and including `last`.
    pub async fn until(self, last: i64) -> Vec<TickResult> {
        self.stop_at.send(last).unwrap();
        tokio::time::timeout(Duration::from_secs(20), self.handle)
            .await
            .expect("stream ended")
            .unwrap()
    }
}

pub async fn subscribe(d: &Daemon) -> Collector {
    subscribe_to(d, "").await
}

/// [`subscribe`] with a stream filter (`?horizons=5,25`).
pub async fn subscribe_to(d: &Daemon, query: &str) -> Collector {
    let url = format!("{}/v1/predictions/stream{query}", d.ws);
    let (mut ws, _) = tokio_tungstenite::connect_async(url).await.unwrap();
    let (tx, rx) = tokio::sync::watch::channel(i64::MAX);
    let handle = tokio::spawn(async move {
        let mut out: Vec<TickResult> = Vec::new();
        while let Some(Ok(m)) = ws.next().await {
            if let Message::Text(t) = m {
                out.push(serde_json::from_str::<TickResult>(&t).unwrap());
            }
            if out.last().is_some_and(|t| t.tick >= *rx.borrow()) {
                break;
            }
        }
        out
    });
    Collector {
        stop_at: tx,
        handle,
    }
}

/// Waits until every tick due so far has been published; returns the last one.
pub async fn settle(d: &Daemon) -> i64 {
    for _ in 0..200 {
        let s: Value = reqwest::get(format!("{}/v1/status", d.base))
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let next = s["next_tick"].as_i64().unwrap();
        if Some(next - 1) == s["last_published_tick"].as_i64() {
            return next - 1;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    panic!("ticks did not settle");
}

/// A server process a test started (Prometheus, Mosquitto), killed when dropped.
pub struct Killed(pub std::process::Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A loopback port free now, for a server process the test starts.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}
