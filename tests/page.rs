//! The live map page in real headless Chromium (Debian's `chromium`, installed by
//! `scripts/setup-system.sh`): a daemon with tokens is fed a recording, the page is opened with a
//! read token, and the DOM Chromium built must show every predicted vehicle of the latest tick with
//! its 26-point path at the right positions and five 95 % ellipses, every vehicle not predicted with
//! its reason, and a hostile vehicle id as text, never as markup.

mod common;

use std::collections::BTreeSet;
use std::time::Duration;

use common::*;
use deeptrack::api::{AlertKind, TickResult};

const FEED: &str = "page-test-feed-secret-0123456789";
const READER: &str = "page-test-read-secret-0123456789";
const HOSTILE_ID: &str = "<img src=x onerror=alert(1)>";

/// What headless Chromium made of `url` after its scripts ran: the DOM, or a screenshot.
async fn chromium(url: &str, out: &[&str]) -> String {
    let profile = tempfile::tempdir().unwrap();
    let mut c = tokio::process::Command::new("chromium");
    c.args([
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--hide-scrollbars",
        "--window-size=1400,700",
        "--virtual-time-budget=5000",
    ])
    .arg(format!("--user-data-dir={}", profile.path().display()))
    .args(out)
    .arg(url)
    .kill_on_drop(true);
    let o = tokio::time::timeout(Duration::from_secs(90), c.output())
        .await
        .expect("chromium finished")
        .expect("chromium runs (scripts/setup-system.sh installs it)");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

/// The value of `attr="..."` in `tag` (attribute values as Chromium serializes them).
fn attr<'a>(tag: &'a str, attr: &str) -> Option<&'a str> {
    let key = format!("{attr}=\"");
    let i = tag.find(&key)? + key.len();
    Some(&tag[i..i + tag[i..].find('"')?])
}

/// Each drawn vehicle: its `data-id`, the u coordinates of its path and its ellipse count.
fn vehicles(dom: &str) -> Vec<(String, Vec<f64>, usize)> {
    dom.split("<g class=\"vehicle ")
        .skip(1)
        .map(|g| {
            let g = &g[..g.find("</g>").unwrap()];
            let id = unescape(attr(g, "data-id").unwrap());
            let poly = &g[g.find("<polyline").unwrap()..];
            let us = attr(poly, "points")
                .unwrap()
                .split(' ')
                .map(|p| p.split(',').next().unwrap().parse().unwrap())
                .collect();
            (id, us, g.matches("class=\"e95\"").count())
        })
        .collect()
}

fn unescape(s: &str) -> String {
    s.replace("&lt;", "<")
        .replace("&gt;", ">")
        .replace("&quot;", "\"")
        .replace("&amp;", "&")
}

/// The ids of the not-predicted list.
fn listed(dom: &str) -> BTreeSet<String> {
    dom.split("<li data-id=\"")
        .skip(1)
        .map(|s| unescape(&s[..s.find('"').unwrap()]))
        .collect()
}

async fn latest(base: &str) -> TickResult {
    reqwest::Client::new()
        .get(format!("{base}/v1/predictions"))
        .bearer_auth(READER)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_map_page_in_headless_chromium_shows_every_vehicle_and_its_predicted_path() {
    let mut cfg = test_config();
    cfg.auth.tokens = format!("tracker:ingest+clock+read:{FEED};tmc:read:{READER}");
    // the scene stands still once the replay ends, and a trusted clock follows the latest sample
    cfg.scene.quiet_fallback_s = 3600.0;
    cfg.scene.clock = deeptrack::config::ClockMode::Replay;
    let d = start(cfg).await;
    let mut args = replay_args(&d.base, root().join("tests/fixtures/parity_scene.csv"));
    args.token = Some(FEED.into());
    let r = deeptrack::replay::run(&args).await.unwrap();
    assert!(r.n_scored > 0, "{r:?}");
    // one more tick, with a vehicle whose id is markup
    let before = latest(&d.base).await;
    let t = before.t0;
    let update = serde_json::json!([
        {"id": HOSTILE_ID, "t": t + 0.2, "x": 5.5, "y": 300.0},
        {"id": HOSTILE_ID, "t": t + 0.4, "x": 5.5, "y": 305.0},
    ]);
    let client = reqwest::Client::new();
    let ack = client
        .post(format!("{}/v1/tracks", d.base))
        .bearer_auth(FEED)
        .json(&update)
        .send()
        .await
        .unwrap();
    assert!(ack.status().is_success(), "{:?}", ack.text().await);
    // the ticks those samples make are published; then the scene stands still
    let hostile = format!("tracker/{HOSTILE_ID}");
    let mut tick = latest(&d.base).await;
    for _ in 0..100 {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let next = latest(&d.base).await;
        let listed = next.not_predicted.iter().any(|n| n.id == hostile);
        if listed && next.tick == tick.tick {
            break;
        }
        tick = next;
    }
    assert!(
        tick.not_predicted.iter().any(|n| n.id == hostile),
        "{:?}",
        tick.not_predicted
    );
    assert!(
        tick.predictions.len() >= 5,
        "{} predicted",
        tick.predictions.len()
    );

    let dom = chromium(&format!("{}/#token={READER}", d.base), &["--dump-dom"]).await;
    assert!(
        dom.contains(&format!("data-tick=\"{}\"", tick.tick)),
        "the latest tick is drawn"
    );
    let drawn = vehicles(&dom);
    let ids: BTreeSet<_> = drawn.iter().map(|v| v.0.clone()).collect();
    let want: BTreeSet<_> = tick.predictions.iter().map(|p| p.id.clone()).collect();
    assert_eq!(ids, want, "every predicted vehicle, once");
    assert_eq!(drawn.len(), want.len());
    for (id, us, ellipses) in &drawn {
        let p = tick.predictions.iter().find(|p| &p.id == id).unwrap();
        // the road frame is drawn with y along the screen: the path's u coordinates are the y's
        let ys: Vec<f64> = std::iter::once(p.y0)
            .chain(p.points.iter().map(|q| q.y))
            .collect();
        assert_eq!(
            us.len(),
            26,
            "{id}: the position now and 25 predicted points"
        );
        for (u, y) in us.iter().zip(&ys) {
            assert!((u - y).abs() < 0.006, "{id}: drawn at {u}, predicted {y}");
        }
        assert_eq!(*ellipses, 5, "{id}: 95 % ellipses at 1..5 s");
    }
    let want: BTreeSet<_> = tick.not_predicted.iter().map(|n| n.id.clone()).collect();
    assert_eq!(listed(&dom), want, "every vehicle not predicted");
    // the hostile id is text: escaped in the DOM, no element made of it
    assert!(!dom.contains("<img"), "an id became markup");
    assert!(dom.contains("&lt;img src=x onerror=alert(1)&gt;"));
    assert!(
        dom.contains("less than the model's history"),
        "reasons are shown"
    );
    // the status strip read /v1/status
    assert!(dom.contains("deeptrack-sumo-0.3.1"));

    // without the token the page says what is missing and draws nothing
    let dom = chromium(&format!("{}/", d.base), &["--dump-dom"]).await;
    assert!(vehicles(&dom).is_empty());
    assert!(
        dom.contains("unauthenticated") && dom.contains("#token="),
        "{dom}"
    );

    // and it renders: a screenshot of the page with the token
    let shot = tempfile::tempdir().unwrap();
    let png = shot.path().join("page.png");
    let flag = format!("--screenshot={}", png.display());
    chromium(&format!("{}/#token={READER}", d.base), &[&flag]).await;
    let bytes = std::fs::read(&png).unwrap();
    assert!(
        bytes.starts_with(b"\x89PNG") && bytes.len() > 20_000,
        "{} bytes",
        bytes.len()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_is_served_without_a_token_with_a_strict_content_policy() {
    let mut cfg = test_config();
    cfg.auth.tokens = format!("tmc:read:{READER}");
    let d = start(cfg).await;
    for (path, kind) in [
        ("/", "text/html"),
        ("/page.js", "text/javascript"),
        ("/page.css", "text/css"),
    ] {
        let r = reqwest::get(format!("{}{path}", d.base)).await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
        let h = r.headers();
        assert!(
            h["content-type"].to_str().unwrap().starts_with(kind),
            "{path}"
        );
        let csp = h["content-security-policy"].to_str().unwrap();
        assert!(csp.contains("script-src 'self'") && csp.contains("default-src 'none'"));
        assert_eq!(h["x-content-type-options"], "nosniff");
    }
    // the data behind it is not
    let r = reqwest::get(format!("{}/v1/map", d.base)).await.unwrap();
    assert_eq!(r.status(), 401);
    let m: deeptrack::api::MapView = reqwest::Client::new()
        .get(format!("{}/v1/map", d.base))
        .bearer_auth(READER)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(m.frame, "road");
    assert_eq!(
        m.lane_edges_m,
        deeptrack::config::Config::default().lanes.edges_m
    );
    assert!(m.carriageways.is_empty());

    // on a site map: each carriageway's lane edges in the site frame
    let mut cfg =
        deeptrack::config::Config::from_file(&root().join("deploy/site/config.toml")).unwrap();
    (cfg.listen, cfg.model) = ("127.0.0.1:0".into(), model_path());
    let site = deeptrack::site::Site::load(&cfg.site).unwrap().unwrap();
    let d = start(cfg).await;
    let m: deeptrack::api::MapView = reqwest::get(format!("{}/v1/map", d.base))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(m.frame, "site");
    assert_eq!(m.carriageways.len(), site.carriageways.len());
    for (v, c) in m.carriageways.iter().zip(&site.carriageways) {
        assert_eq!(
            (v.name.as_str(), v.lanes, v.edges.len()),
            (c.name.as_str(), c.lanes.len(), c.lanes.len() + 1)
        );
        // the left edge is the reference line itself
        let first = c.line.points()[0];
        assert!(
            (v.edges[0][0][0] - first.0).abs() < 1e-9 && (v.edges[0][0][1] - first.1).abs() < 1e-9
        );
    }
}

/// A vehicle closing on a stopped one whose id is markup: the page lists the conflict alert with
/// both ids as text, and rings both vehicles where they are drawn, joined by a line.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_map_page_draws_and_lists_the_alerts() {
    let mut cfg = test_config();
    cfg.auth.tokens = format!("tracker:ingest+clock+read:{FEED};tmc:read:{READER}");
    cfg.scene.quiet_fallback_s = 3600.0;
    cfg.scene.clock = deeptrack::config::ClockMode::Replay;
    let d = start(cfg).await;
    let client = reqwest::Client::new();
    let lane_x = (2.0 - 0.5) * 3.66;
    // 25 m/s toward the stopped one 75 m ahead at the end: a time to collision of 3 s
    for k in 0..=40 {
        let t = k as f64 * 0.1;
        let body = serde_json::json!([
            {"id": HOSTILE_ID, "t": t, "x": lane_x, "y": 300.0, "lane": 2},
            {"id": "fast", "t": t, "x": lane_x, "y": 125.0 + 25.0 * t, "lane": 2},
        ]);
        let r = client
            .post(format!("{}/v1/tracks", d.base))
            .bearer_auth(FEED)
            .json(&body)
            .send()
            .await
            .unwrap();
        assert!(r.status().is_success(), "{:?}", r.text().await);
    }
    let mut tick = latest(&d.base).await;
    for _ in 0..100 {
        if tick.alerts.iter().any(|a| a.kind == AlertKind::Conflict) && tick.t0 >= 3.99 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
        tick = latest(&d.base).await;
    }
    let alert = tick
        .alerts
        .iter()
        .find(|a| a.kind == AlertKind::Conflict)
        .unwrap_or_else(|| panic!("no conflict in {:?}", tick.alerts))
        .clone();
    let hostile = format!("tracker/{HOSTILE_ID}");
    assert_eq!(
        alert.vehicles,
        ["tracker/fast".to_string(), hostile.clone()]
    );

    let dom = chromium(&format!("{}/#token={READER}", d.base), &["--dump-dom"]).await;
    assert!(dom.contains(&format!("data-tick=\"{}\"", tick.tick)));
    // the list: the alert with its kind and both ids, as text
    let li = dom
        .split(&format!(
            "<li class=\"{}\" data-alert=\"{}\">",
            alert.severity, alert.id
        ))
        .nth(1)
        .unwrap_or_else(|| panic!("{} not listed: {dom}", alert.id));
    let li = &li[..li.find("</li>").unwrap()];
    assert!(
        li.contains("conflict") && li.contains("tracker/fast"),
        "{li}"
    );
    assert!(
        li.contains("tracker/&lt;img src=x onerror=alert(1)&gt;"),
        "{li}"
    );
    assert!(!dom.contains("<img"), "an id became markup");
    // on the map: one ring a vehicle, where the vehicle is drawn now (u = y in the road frame)
    let g = dom
        .split(&format!(
            "<g class=\"alert {}\" data-alert=\"{}\" data-kind=\"conflict\">",
            alert.severity, alert.id
        ))
        .nth(1)
        .unwrap_or_else(|| panic!("{} not drawn", alert.id));
    let g = &g[..g.find("</g>").unwrap()];
    assert!(g.contains("class=\"link\""), "{g}");
    let rings: Vec<f64> = g
        .split("<circle class=\"ring\"")
        .skip(1)
        .map(|c| attr(c, "cx").unwrap().parse().unwrap())
        .collect();
    let ys: Vec<f64> = alert
        .vehicles
        .iter()
        .map(|v| tick.predictions.iter().find(|p| &p.id == v).unwrap().y0)
        .collect();
    assert_eq!(rings.len(), 2, "{g}");
    for (u, y) in rings.iter().zip(&ys) {
        assert!((u - y).abs() < 0.006, "ring at {u}, vehicle at {y}");
    }
}
