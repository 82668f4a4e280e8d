//! The monitoring kit of `deploy/` against the real tools: `promtool` checks and unit-tests the
//! rules, and a real Prometheus (Debian's `prometheus`, installed by `scripts/setup-system.sh`)
//! runs the shipped `deploy/prometheus/prometheus.yml` and `rules.yml` against a live daemon fed a
//! recording. Every query of the Grafana dashboard must then return series.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use serde_json::Value;

const METRICS_SECRET: &str = "prometheus-test-secret-0123456789";
const FEED_SECRET: &str = "tracker-test-secret-0123456789ab";

fn deploy(p: &str) -> PathBuf {
    root().join("deploy").join(p)
}

/// Runs a monitoring tool and fails the test with its output when it does not succeed.
fn run_ok(cmd: &mut Command) -> String {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("{cmd:?}: {e} (scripts/setup-system.sh installs prometheus)"));
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{cmd:?} failed:\n{text}");
    text
}

#[test]
fn promtool_accepts_the_rules_and_their_unit_tests_pass() {
    let check = run_ok(
        Command::new("promtool")
            .arg("check")
            .arg("rules")
            .arg(deploy("prometheus/rules.yml")),
    );
    assert!(check.contains("SUCCESS: 18 rules found"), "{check}");
    let tests = run_ok(
        Command::new("promtool")
            .args(["test", "rules", "rules_test.yml"])
            .current_dir(deploy("prometheus")),
    );
    assert!(tests.contains("SUCCESS"), "{tests}");
}

/// A Prometheus server, killed when dropped.
struct Prometheus {
    _child: Killed,
    base: String,
}

/// The shipped scrape config with its target, token and rule paths pointed at this test, scraping
/// and evaluating every second. Each replaced line must exist, so the test follows the file.
fn test_prometheus_config(dir: &Path, target: &str) -> String {
    let shipped = std::fs::read_to_string(deploy("prometheus/prometheus.yml")).unwrap();
    let token = dir.join("deeptrack.token");
    std::fs::write(&token, METRICS_SECRET).unwrap();
    let swaps = [
        ("scrape_interval: 5s", "scrape_interval: 1s".to_string()),
        (
            "evaluation_interval: 15s",
            "evaluation_interval: 1s".to_string(),
        ),
        (
            "/etc/prometheus/rules.yml",
            deploy("prometheus/rules.yml").display().to_string(),
        ),
        (
            "/etc/prometheus/deeptrack.token",
            token.display().to_string(),
        ),
        ("deeptrack:8080", target.to_string()),
    ];
    let mut cfg = shipped;
    for (from, to) in swaps {
        assert!(cfg.contains(from), "prometheus.yml lacks {from:?}");
        cfg = cfg.replace(from, &to);
    }
    cfg
}

fn start_prometheus(dir: &Path, target: &str) -> Prometheus {
    let cfg = dir.join("prometheus.yml");
    std::fs::write(&cfg, test_prometheus_config(dir, target)).unwrap();
    run_ok(
        Command::new("promtool")
            .arg("check")
            .arg("config")
            .arg(&cfg),
    );
    let port = free_port();
    let child = Command::new("prometheus")
        .arg(format!("--config.file={}", cfg.display()))
        .arg(format!(
            "--storage.tsdb.path={}",
            dir.join("data").display()
        ))
        .arg(format!("--web.listen-address=127.0.0.1:{port}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("prometheus (scripts/setup-system.sh installs it)");
    Prometheus {
        _child: Killed(child),
        base: format!("http://127.0.0.1:{port}"),
    }
}

/// An instant query's result vector.
async fn query(client: &reqwest::Client, prom: &str, q: &str) -> Vec<Value> {
    let r: Value = client
        .get(format!("{prom}/api/v1/query"))
        .query(&[("query", q)])
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(r["status"], "success", "{q}: {r}");
    r["data"]["result"].as_array().cloned().unwrap_or_default()
}

/// Polls `q` until it has a sample whose value passes `ok` (30 s at most).
async fn wait_for(client: &reqwest::Client, prom: &str, q: &str, ok: impl Fn(f64) -> bool) {
    let t0 = Instant::now();
    loop {
        if let Ok(r) = client.get(format!("{prom}/-/ready")).send().await {
            if r.status().is_success() {
                let v = query(client, prom, q).await;
                let val = |s: &Value| s["value"][1].as_str().and_then(|x| x.parse().ok());
                if v.iter().filter_map(val).any(&ok) {
                    return;
                }
            }
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "{q} never held");
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
}

/// Every query of the dashboard's panels, with its template variables given the values Grafana
/// gives them when "All" units are selected.
fn dashboard_queries() -> Vec<(String, String)> {
    let text = std::fs::read_to_string(deploy("grafana/dashboards/deeptrack.json")).unwrap();
    let d: Value = serde_json::from_str(&text).unwrap();
    let mut out = Vec::new();
    for p in d["panels"].as_array().unwrap() {
        for t in p["targets"].as_array().unwrap() {
            let q = t["expr"].as_str().unwrap().replace("$instance", ".+");
            assert!(!q.contains('$'), "a variable the test does not know: {q}");
            out.push((p["title"].as_str().unwrap().to_string(), q));
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_dashboard_query_returns_series_from_a_real_prometheus_scraping_a_live_daemon() {
    let mut cfg = test_config();
    cfg.auth.tokens =
        format!("prometheus:metrics:{METRICS_SECRET};tracker:ingest+clock+read:{FEED_SECRET}");
    let d = start(cfg).await;
    let dir = tempfile::tempdir().unwrap();
    let prom = start_prometheus(dir.path(), &d.addr.to_string());
    let client = reqwest::Client::new();
    wait_for(&client, &prom.base, r#"up{job="deeptrack"}"#, |v| v == 1.0).await;

    // 30 s of the parity scene at 5x real time, scraped every second
    let mut args = replay_args(&d.base, root().join("tests/fixtures/parity_scene.csv"));
    args.speed = Some(5.0);
    args.token = Some(FEED_SECRET.into());
    let report = deeptrack::replay::run(&args).await.unwrap();
    assert!(report.n_scored > 0, "{report:?}");
    // the recording rules saw the predictions and the ticks
    wait_for(
        &client,
        &prom.base,
        "instance:deeptrack_predictions:rate1m",
        |v| v > 0.0,
    )
    .await;
    wait_for(
        &client,
        &prom.base,
        "instance:deeptrack_tick_duration_seconds:p99_1m",
        |v| v > 0.0 && v < 2.0,
    )
    .await;

    let queries = dashboard_queries();
    assert!(queries.len() >= 25, "{} queries", queries.len());
    let mut empty = Vec::new();
    for (panel, q) in &queries {
        if query(&client, &prom.base, q).await.is_empty() {
            empty.push(format!("{panel}: {q}"));
        }
    }
    assert!(
        empty.is_empty(),
        "queries without series:\n{}",
        empty.join("\n")
    );

    // the process collector reports the daemon's own memory, and it is the test process's
    let rss = query(
        &client,
        &prom.base,
        r#"process_resident_memory_bytes{job="deeptrack"}"#,
    )
    .await;
    let rss: f64 = rss[0]["value"][1].as_str().unwrap().parse().unwrap();
    assert!(rss > 20e6 && rss < 4e9, "RSS {rss}");
    // a healthy, fed daemon raises none of the alerts that watch a running unit
    let firing = query(&client, &prom.base, r#"ALERTS{alertname=~"Deeptrack.*"}"#).await;
    assert!(firing.is_empty(), "alerts on a healthy daemon: {firing:?}");
}
