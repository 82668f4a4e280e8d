//! The operator's command line, run as the binary: `version`, `check-config`, and the refusal to
//! start without tokens where tokens are required (the container image).

mod common;

use std::process::{Command, Output};
use std::time::{Duration, Instant};

use common::root;
use serde_json::Value;
use sha2::{Digest, Sha256};

/// Arguments, environment, and what the refusal must name.
type Case<'a> = (&'a [&'a str], &'a [(&'a str, &'a str)], &'a str);

const SECRET: &str = "cli-test-secret-0123456789abcdef";

/// The binary, in the repository root, with no DEEPTRACK_* variable of the caller's.
fn deeptrack(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_deeptrack"));
    c.args(args).current_dir(root());
    for (k, _) in std::env::vars().filter(|(k, _)| k.starts_with("DEEPTRACK_")) {
        c.env_remove(k);
    }
    c.envs(env.iter().copied());
    c.output().expect("runs")
}

fn json_out(o: &Output) -> Value {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).expect("JSON on stdout")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn version_names_the_binary_its_build_and_the_model_by_sha256() {
    let v = json_out(&deeptrack(&["version"], &[]));
    assert_eq!(v["build"]["version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(v["build"]["model_interface"], "deeptrack-interface/1");
    assert!(
        v["build"]["rustc"]
            .as_str()
            .unwrap()
            .starts_with("rustc 1."),
        "{v}"
    );
    assert!(v["build"]["target"].as_str().unwrap().contains('-'), "{v}");
    let bytes = std::fs::read(common::model_path()).unwrap();
    let sha: String = Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    assert_eq!(v["model"]["sha256"], sha.as_str());
    assert_eq!(v["model"]["version"], "deeptrack-sumo-0.3.1");
    assert_eq!(v["model"]["interface"]["hist_len"], 16);
    assert_eq!(v["model"]["interface"]["fut_len"], 25);
    // a missing model is reported, not fatal: the binary's own facts still print
    let v = json_out(&deeptrack(&["version", "--model", "models/none.onnx"], &[]));
    assert!(v["model"].is_null());
    assert!(
        v["model_error"]
            .as_str()
            .unwrap()
            .contains("models/none.onnx"),
        "{v}"
    );
}

#[test]
fn check_config_prints_what_the_default_config_would_run() {
    let p = json_out(&deeptrack(&["check-config"], &[]));
    assert_eq!(p["ok"], true);
    // no token: the configured 0.0.0.0 becomes loopback, as `serve` binds it
    assert_eq!(p["listen"]["configured"], "0.0.0.0:8080");
    assert_eq!(p["listen"]["bound"], "127.0.0.1:8080");
    assert_eq!(p["listen"]["authenticated"], false);
    assert_eq!(p["serving"]["graphs"], "split");
    assert_eq!(p["serving"]["scene_level"], true);
    assert_eq!(
        p["serving"]["batch_buckets"],
        serde_json::json!([1, 8, 32, 64])
    );
    assert_eq!(p["serving"]["tick_period_s"], 0.2);
    assert!(p["site"].is_null());

    let tokens = format!("tmc:read:{SECRET}");
    let o = deeptrack(&["check-config"], &[("DEEPTRACK_AUTH_TOKENS", &tokens)]);
    let p = json_out(&o);
    assert_eq!(p["listen"]["bound"], "0.0.0.0:8080");
    assert_eq!(
        p["listen"]["tokens"],
        serde_json::json!([{"name": "tmc", "roles": ["read"]}])
    );
    assert!(
        !String::from_utf8_lossy(&o.stdout).contains(SECRET),
        "a secret was printed"
    );
}

#[test]
fn check_config_shows_the_site_map_and_fails_with_the_reason() {
    let p = json_out(&deeptrack(
        &["check-config", "--config", "deploy/site/config.toml"],
        &[],
    ));
    let cws = p["site"]["carriageways"].as_array().unwrap();
    assert_eq!(cws.len(), 2, "{p}");
    assert_eq!(p["site"]["georeferenced"], true);
    assert!(p["mqtt"].is_null());
    // with a broker: one topic a carriageway of the map, and the alerts
    let env = [
        ("DEEPTRACK_MQTT_HOST", "broker.local"),
        ("DEEPTRACK_MQTT_SITE", "a9"),
    ];
    let p = json_out(&deeptrack(
        &["check-config", "--config", "deploy/site/config.toml"],
        &env,
    ));
    assert_eq!(p["mqtt"]["broker"], "broker.local:1883");
    let topics: Vec<String> = cws
        .iter()
        .map(|c| format!("deeptrack/a9/{}/predictions", c[0].as_str().unwrap()))
        .chain(["deeptrack/a9/alerts".to_string()])
        .collect();
    assert_eq!(p["mqtt"]["topics"], serde_json::json!(topics));

    let cases: [Case; 4] = [
        (
            &["check-config", "--model", "models/none.onnx"],
            &[],
            "models/none.onnx",
        ),
        (
            &["check-config"],
            &[("DEEPTRACK_SITE_MAP_FILE", "deploy/none.geojson")],
            "deploy/none.geojson",
        ),
        (
            &["check-config"],
            &[("DEEPTRACK_SCENE_TICK_PERIOD_S", "0.1")],
            "tick_period_s",
        ),
        (
            &["check-config"],
            &[("DEEPTRACK_AUTH_TOKENS", "tmc:read:short")],
            "16 or more",
        ),
    ];
    for (args, env, why) in cases {
        let o = deeptrack(args, env);
        assert!(!o.status.success(), "{args:?} {env:?} passed");
        let e = stderr(&o);
        assert!(
            e.contains(why) && e.starts_with("deeptrack: "),
            "{args:?}: {e}"
        );
        assert_eq!(e.lines().count(), 1, "one line, no backtrace: {e}");
    }
}

#[test]
fn a_daemon_that_requires_tokens_exits_at_once_saying_how_to_pass_them() {
    let t = Instant::now();
    let o = deeptrack(&["serve"], &[("DEEPTRACK_AUTH_REQUIRE_TOKENS", "true")]);
    assert_eq!(o.status.code(), Some(1));
    // before the model loads (seconds) and before binding
    assert!(t.elapsed() < Duration::from_secs(3), "{:?}", t.elapsed());
    let e = stderr(&o);
    for how in [
        "DEEPTRACK_AUTH_TOKENS=",
        "DEEPTRACK_AUTH_TOKENS_FILE=",
        "docker run -p 8080:8080",
    ] {
        assert!(e.contains(how), "{e}");
    }
    // check-config says the same
    let o = deeptrack(
        &["check-config"],
        &[("DEEPTRACK_AUTH_REQUIRE_TOKENS", "true")],
    );
    assert!(!o.status.success() && stderr(&o).contains("auth.require_tokens"));
    // with a token it would serve the network address
    let tokens = format!("tracker:ingest+clock:{SECRET}");
    let p = json_out(&deeptrack(
        &["check-config"],
        &[
            ("DEEPTRACK_AUTH_REQUIRE_TOKENS", "true"),
            ("DEEPTRACK_AUTH_TOKENS", &tokens),
        ],
    ));
    assert_eq!(p["listen"]["bound"], "0.0.0.0:8080");
}
