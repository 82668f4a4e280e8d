//! `deeptrack replay` against the real daemon: online scores equal the offline Python evaluation of the
//! same model on the same vehicles and anchors, and runs at `--speed max` are reproducible.

mod common;

use common::*;
use deeptrack::replay::{self, ReplayArgs, Report};

async fn daemon() -> (String, tokio::sync::oneshot::Sender<()>) {
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let r = deeptrack::server::start(test_config(), async {
        let _ = rx.await;
    })
    .await
    .unwrap();
    (format!("http://{}", r.addr), tx)
}

fn args(url: &str) -> ReplayArgs {
    replay_args(url, root().join("tests/fixtures/parity_scene.csv"))
}

fn untimed(r: &Report) -> Report {
    Report {
        updates_per_s: 0.0,
        latency_ms: Default::default(),
        wall_s: 0.0,
        ..r.clone()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replay_scores_equal_the_offline_evaluation_and_repeat_exactly() {
    let (url, _stop) = daemon().await;
    let first = replay::run(&args(&url)).await.unwrap();
    let off = &fixture()["offline_eval"];
    assert_eq!(
        first.n_scored as u64,
        off["n_samples"].as_u64().unwrap(),
        "{first:?}"
    );
    assert_eq!(first.coverage, 1.0);
    assert_eq!(first.n_rejected, 0);
    for (k, want) in off["rmse_m"].as_array().unwrap().iter().enumerate() {
        let want = want.as_f64().unwrap();
        let got = first.rmse_m[k];
        assert!(
            (got - want).abs() <= 0.02 * want,
            "RMSE at {} s: replay {got}, offline {want}",
            k + 1
        );
    }
    assert!(
        (first.fde_m - off["fde_m"].as_f64().unwrap()).abs()
            < 0.02 * off["fde_m"].as_f64().unwrap()
    );
    assert!(
        (first.nll - off["nll"].as_f64().unwrap()).abs()
            < 0.02 * off["nll"].as_f64().unwrap().abs() + 1e-3
    );
    // the ellipse coverage, horizon by horizon (one sample in a thousand moves a share by 0.001)
    for (key, got) in [
        ("inside_1sigma", &first.inside_1sigma),
        ("inside_95", &first.inside_95),
    ] {
        for (k, want) in off[key].as_array().unwrap().iter().enumerate() {
            let want = want.as_f64().unwrap();
            assert!(
                (got[k] - want).abs() <= 0.01,
                "{key} at {} s: replay {}, offline {want}",
                k + 1,
                got[k]
            );
        }
    }
    // the same daemon again: the replay shifts its clock past the first run
    let second = replay::run(&args(&url)).await.unwrap();
    assert_eq!(untimed(&first), untimed(&second));
    assert!(first.latency_ms.p50 > 0.0 && first.updates_per_s > 0.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replay_fails_clearly() {
    // unreachable daemon
    let e = replay::run(&args("http://127.0.0.1:9")).await.unwrap_err();
    assert!(format!("{e:#}").contains("not reachable"), "{e:#}");
    // unknown or unreadable file
    let mut a = args("http://127.0.0.1:9");
    a.path = root().join("Cargo.toml");
    let e = replay::run(&a).await.unwrap_err();
    assert!(format!("{e:#}").contains("not a recording"), "{e:#}");
    a.path = root().join("nope.csv");
    assert!(format!("{:#}", replay::run(&a).await.unwrap_err()).contains("does not exist"));
}
