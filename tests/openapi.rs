//! The OpenAPI document: `GET /openapi.json` is `docs/openapi.json` byte for byte (rewrite it with
//! `deeptrack openapi > docs/openapi.json`), and a live daemon's answers to every documented route
//! (successes and refusals alike) carry a status the document lists for that route, with a body
//! that validates against the listed schema (JSON Schema 2020-12, the dialect of OpenAPI 3.1).

mod common;

use std::collections::BTreeSet;

use common::*;
use reqwest::{Client, Method};
use serde_json::{json, Value};

const FEED: &str = "openapi-test-feed-secret-012345678";
const PROM: &str = "openapi-test-prom-secret-012345678";

struct Checker {
    doc: Value,
    base: String,
    client: Client,
    seen: BTreeSet<(String, String)>,
}

impl Checker {
    /// Sends the request and checks its answer against the document's `method path` entry.
    async fn check(
        &mut self,
        method: Method,
        template: &str,
        url: &str,
        token: Option<&str>,
        body: Option<(&str, Vec<u8>)>,
    ) -> (u16, Value) {
        let mut req = self
            .client
            .request(method.clone(), format!("{}{url}", self.base));
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        if let Some((ct, b)) = body {
            req = req.header("content-type", ct).body(b);
        }
        let r = req.send().await.unwrap();
        let status = r.status().as_u16();
        let ct = r
            .headers()
            .get("content-type")
            .map(|v| v.to_str().unwrap().to_string());
        let text = r.text().await.unwrap();
        let m = method.as_str().to_lowercase();
        self.seen.insert((m.clone(), template.to_string()));
        let op = &self.doc["paths"][template][&m];
        assert!(op.is_object(), "{m} {template} is not in the document");
        let resp = &op["responses"][status.to_string()];
        assert!(
            resp.is_object(),
            "{m} {url}: status {status} is not documented: {text}"
        );
        let is_json = ct
            .as_deref()
            .is_some_and(|c| c.starts_with("application/json"));
        let Some(schema) = resp["content"]["application/json"]["schema"].as_object() else {
            assert!(
                !is_json || status == 200,
                "{m} {url}: a JSON body where none is documented"
            );
            return (status, Value::Null);
        };
        assert!(is_json, "{m} {url} {status}: documented JSON, got {ct:?}");
        let value: Value = serde_json::from_str(&text).unwrap();
        let mut root = Value::Object(schema.clone());
        root["$schema"] = json!("https://json-schema.org/draft/2020-12/schema");
        root["components"] = self.doc["components"].clone();
        let v = jsonschema::validator_for(&root).expect("a valid schema");
        let errors: Vec<String> = v
            .iter_errors(&value)
            .map(|e| format!("{e} at {}", e.instance_path()))
            .collect();
        assert!(errors.is_empty(), "{m} {url} {status}: {errors:?}\n{text}");
        (status, value)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_document_is_committed_and_every_live_answer_matches_it() {
    let mut cfg = test_config();
    cfg.auth.tokens = format!("tracker:ingest+clock+read:{FEED};prometheus:metrics:{PROM}");
    let d = start(cfg).await;
    let served = reqwest::get(format!("{}/openapi.json", d.base))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let committed = std::fs::read_to_string(root().join("docs/openapi.json")).unwrap();
    assert!(
        served == committed,
        "docs/openapi.json is stale: run `cargo run -- openapi > docs/openapi.json`"
    );
    let doc: Value = serde_json::from_str(&served).unwrap();
    assert_eq!(doc["openapi"], "3.1.0");
    assert_eq!(
        doc["components"]["securitySchemes"]["bearer"]["scheme"],
        "bearer"
    );

    let mut args = replay_args(&d.base, root().join("tests/fixtures/parity_scene.csv"));
    args.token = Some(FEED.into());
    deeptrack::replay::run(&args).await.unwrap();

    let mut c = Checker {
        doc,
        base: d.base.clone(),
        client: Client::new(),
        seen: BTreeSet::new(),
    };
    let (f, p) = (Some(FEED), Some(PROM));
    let (s, tick) = c
        .check(Method::GET, "/v1/predictions", "/v1/predictions", f, None)
        .await;
    assert_eq!(s, 200);
    let id = tick["predictions"][0]["id"].as_str().unwrap().to_string();
    let cases: Vec<(&str, String, Option<&str>, u16)> = vec![
        (
            "/v1/predictions",
            "/v1/predictions?format=geojson".into(),
            f,
            409,
        ),
        (
            "/v1/predictions",
            "/v1/predictions?format=xml".into(),
            f,
            400,
        ),
        ("/v1/predictions", "/v1/predictions".into(), None, 401),
        ("/v1/predictions", "/v1/predictions".into(), p, 403),
        ("/v1/status", "/v1/status".into(), f, 200),
        ("/v1/quality", "/v1/quality".into(), f, 200),
        ("/v1/alerts", "/v1/alerts".into(), f, 200),
        ("/v1/alerts", "/v1/alerts".into(), None, 401),
        ("/v1/map", "/v1/map".into(), f, 200),
        ("/v1/vehicles/{id}", format!("/v1/vehicles/{id}"), f, 200),
        ("/v1/vehicles/{id}", "/v1/vehicles/nobody".into(), f, 404),
        ("/readyz", "/readyz".into(), f, 200),
        ("/healthz", "/healthz".into(), None, 200),
        ("/metrics", "/metrics".into(), p, 200),
        ("/metrics", "/metrics".into(), f, 403),
        ("/", "/".into(), None, 200),
        ("/openapi.json", "/openapi.json".into(), None, 200),
        ("/v1/ingest", "/v1/ingest".into(), f, 400),
        (
            "/v1/predictions/stream",
            "/v1/predictions/stream?horizons=99".into(),
            f,
            400,
        ),
        (
            "/v1/predictions/stream",
            "/v1/predictions/stream".into(),
            None,
            401,
        ),
    ];
    for (template, url, token, want) in cases {
        let (s, _) = c.check(Method::GET, template, &url, token, None).await;
        assert_eq!(s, want, "GET {url}");
    }
    let t = tick["t0"].as_f64().unwrap() + 0.1;
    let json_ct = "application/json";
    let good = json!([{"id": "openapi-1", "t": t, "x": 5.5, "y": 50.0}]).to_string();
    let mixed = json!([{"id": "openapi-2", "t": t, "x": 5.5, "y": 50.0}, {"id": "x", "t": "soon"}])
        .to_string();
    let posts: Vec<(&str, Vec<u8>, u16)> = vec![
        (json_ct, good.into_bytes(), 200),
        (json_ct, mixed.into_bytes(), 422),
        (json_ct, b"[{\"id\": 1,".to_vec(), 400),
        ("text/plain", b"[]".to_vec(), 415),
    ];
    for (ct, body, want) in posts {
        let (s, v) = c
            .check(
                Method::POST,
                "/v1/tracks",
                "/v1/tracks",
                f,
                Some((ct, body)),
            )
            .await;
        assert_eq!(s, want, "POST {ct}: {v}");
    }
    let (s, _) = c
        .check(
            Method::POST,
            "/v1/tracks",
            "/v1/tracks",
            None,
            Some((json_ct, b"[]".to_vec())),
        )
        .await;
    assert_eq!(s, 401);
    for (token, want) in [(f, 200), (p, 403), (None, 401)] {
        let (s, v) = c
            .check(
                Method::POST,
                "/v1/mixture/reset",
                "/v1/mixture/reset",
                token,
                None,
            )
            .await;
        assert_eq!(s, want, "POST /v1/mixture/reset: {v}");
    }

    // every documented route was exercised
    let documented: BTreeSet<(String, String)> = c.doc["paths"]
        .as_object()
        .unwrap()
        .iter()
        .flat_map(|(path, ops)| {
            ops.as_object()
                .unwrap()
                .keys()
                .map(|m| (m.clone(), path.clone()))
        })
        .collect();
    assert_eq!(documented, c.seen);
}

/// Schemathesis (the dev extra of training/, installed by scripts/setup-python.sh) generates
/// requests from the document for every route, valid and invalid, against a live daemon fed a
/// recording: no answer may be a 5xx, and every status, content type, header and body must be
/// what the document says. Its positive-acceptance check is left out: a schema-valid update can
/// still be refused for what a schema cannot say (a time far from the scene clock, bytes that are
/// no CPM), and such refusals are documented answers.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn schemathesis_finds_no_server_error_and_no_answer_outside_the_document() {
    let st = root().join("training/.venv/bin/schemathesis");
    assert!(
        st.exists(),
        "{} (scripts/setup-python.sh installs it)",
        st.display()
    );
    let all = "schemathesis-test-secret-0123456789";
    let mut cfg = test_config();
    cfg.auth.tokens = format!("schemathesis:ingest+clock+read+metrics:{all}");
    let d = start(cfg).await;
    let mut args = replay_args(&d.base, root().join("tests/fixtures/parity_scene.csv"));
    args.token = Some(all.into());
    deeptrack::replay::run(&args).await.unwrap();
    let run = tokio::process::Command::new(&st)
        .arg("run")
        .arg(format!("{}/openapi.json", d.base))
        .args(["-H", &format!("Authorization: Bearer {all}")])
        .args([
            "--checks",
            "all",
            "--exclude-checks",
            "positive_data_acceptance",
        ])
        .args(["--max-examples", "40", "--seed", "20261217", "--no-color"])
        .env("SCHEMATHESIS_HOOKS", "")
        .kill_on_drop(true)
        .output();
    let out = tokio::time::timeout(std::time::Duration::from_secs(300), run)
        .await
        .expect("schemathesis finished")
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "schemathesis:\n{text}");
    let tested = text
        .lines()
        .find(|l| l.contains("Tested:"))
        .unwrap_or_default();
    // as many operations tested as schemathesis selected from the document ("Selected: N/N")
    let selected = text
        .lines()
        .find(|l| l.contains("Selected:"))
        .and_then(|l| l.split('/').nth(1))
        .map(|n| n.trim().to_string())
        .unwrap_or_default();
    assert!(
        !selected.is_empty() && tested.trim() == format!("Tested: {selected}"),
        "every operation tested: {selected} selected, {tested}\n{text}"
    );
    let cases = text
        .lines()
        .find(|l| l.contains("generated,"))
        .unwrap_or_default();
    eprintln!("schemathesis: {} / {}", tested.trim(), cases.trim());
    assert!(
        cases.contains(" passed") && !cases.contains("failures"),
        "{text}"
    );
}
