//! Live self-scoring, the kinematic fallback, plausible outputs and tracker faults, end to end: a real
//! daemon, recordings replayed through `deeptrack replay`, the daemon's own `/v1/quality` read back.

mod common;

use common::*;
use deeptrack::api::QualityReport;
use deeptrack::config::{Config, FallbackModel};
use deeptrack::replay::{self, ReplayArgs, Report};

fn args(url: &str, path: std::path::PathBuf) -> ReplayArgs {
    replay_args(url, path)
}

fn parity_scene() -> std::path::PathBuf {
    root().join("tests/fixtures/parity_scene.csv")
}

/// `GET /v1/quality`, read as the typed reply clients share with the daemon.
async fn quality(base: &str) -> QualityReport {
    reqwest::get(format!("{base}/v1/quality"))
        .await
        .unwrap()
        .json()
        .await
        .expect("the answer is a QualityReport")
}

async fn metrics(base: &str) -> String {
    metrics_text(base).await
}

/// A synthetic vehicle: id, lane, position along the road (m) at time t (s).
type Vehicle = (i64, i32, Box<dyn Fn(f64) -> f64>);

/// Writes vehicles given as (id, lane, y(t) in metres) sampled at 10 Hz over `seconds` as a raw
/// NGSIM file (feet), the format `deeptrack replay` reads.
/// The file is removed when the returned handle drops, whether the test passes or panics.
fn write_ngsim(name: &str, seconds: f64, vehicles: &[Vehicle]) -> tempfile::TempPath {
    let path = tempfile::Builder::new()
        .prefix(name)
        .suffix(".csv")
        .tempfile()
        .unwrap()
        .into_temp_path();
    let ft = 1.0 / 0.3048;
    let mut s = String::new();
    let frames = (seconds * 10.0).round() as i64;
    for k in 0..=frames {
        let t = k as f64 * 0.1;
        for (id, lane, y) in vehicles {
            let x = (*lane as f64 - 0.5) * 3.66;
            s += &format!(
                "{id},{k},{},{},{:.4},{:.4},0,0,15,6,2,0,0,{lane},0,0,0,0\n",
                frames + 1,
                1_000_000_000_000i64 + k * 100,
                x * ft,
                y(t) * ft
            );
        }
    }
    std::fs::write(&path, s).unwrap();
    path
}

/// Thirty vehicles in three lanes at exactly constant speeds: constant velocity is exact, and the
/// network (which has never seen such traffic) is worse.
fn constant_speed() -> Vec<Vehicle> {
    (0..30)
        .map(|k| {
            let v = 20.0 + (k % 7) as f64;
            let y0 = 40.0 * (k / 3) as f64;
            (
                k as i64 + 1,
                (k % 3) + 1,
                Box::new(move |t: f64| y0 + v * t) as Box<dyn Fn(f64) -> f64>,
            )
        })
        .collect()
}

/// Stop-and-go: each vehicle's speed is max(0, 8 + 9 sin(...)), so it stands still for a while in
/// every cycle.
fn stop_and_go() -> Vec<Vehicle> {
    (0..18)
        .map(|k| {
            let phase = k as f64 * 0.7;
            let y0 = 30.0 * (k / 3) as f64;
            let f = move |t: f64| {
                // integral of max(0, 8 + 9 sin(w t + phase)) by small steps
                let (w, n) = (2.0 * std::f64::consts::PI / 25.0, (t / 0.01).round() as i64);
                y0 + (0..n)
                    .map(|i| (8.0 + 9.0 * (w * i as f64 * 0.01 + phase).sin()).max(0.0) * 0.01)
                    .sum::<f64>()
            };
            (
                k as i64 + 1,
                (k % 3) + 1,
                Box::new(f) as Box<dyn Fn(f64) -> f64>,
            )
        })
        .collect()
}

fn untimed(r: &Report) -> (Vec<f64>, usize) {
    (r.rmse_m.clone(), r.n_scored)
}

/// The daemon's live score of a replayed stream and the replay's own score: one scorer
/// (`quality::score`), the same vehicles and ticks, the same interpolation of the truth, so they
/// agree to the rounding of the published JSON.
fn live_equals_replay(r: &Report) -> deeptrack::replay::Live {
    let live = r.live.clone().expect("live scores read from /v1/quality");
    assert_eq!(live.n_scored, r.n_observed, "{r:?}");
    assert!(r.n_observed > 300, "{r:?}");
    for h in 0..5 {
        let (a, b) = (live.rmse_m[h], r.observed_rmse_m[h]);
        assert!(
            (a - b).abs() <= 1e-5 * b.max(1.0),
            "RMSE at {} s: live {a}, replay {b}",
            h + 1
        );
        let (a, b) = (live.inside_95[h], r.observed_inside_95[h]);
        assert!(
            (a - b).abs() <= 1e-5,
            "inside 95 % at {} s: live {a}, replay {b}",
            h + 1
        );
    }
    live
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn live_scores_equal_the_replay_on_real_us101_tracks() {
    assert!(us101().is_dir(), "{} is missing", us101().display());
    let d = start(test_config()).await;
    let r = replay::run(&args(&d.base, us101())).await.unwrap();
    // the recording pauses five times for 50-80 s: closed and waited at, so the daemon takes
    // every update (2,180 were refused after the pauses before)
    assert_eq!(r.n_rejected, 0, "{r:?}");
    live_equals_replay(&r);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn live_scores_equal_the_replay_of_the_same_stream() {
    let d = start(test_config()).await;
    let r = replay::run(&args(&d.base, parity_scene())).await.unwrap();
    let live = live_equals_replay(&r);
    // a clean scene the daemon takes whole: the recording's score is the observed one
    assert_eq!(
        (r.n_scored as u64, &r.rmse_m),
        (r.n_observed, &r.observed_rmse_m)
    );
    // the network is far better than a straight line here: it is served throughout
    assert_eq!(r.served_by.get("network").copied(), Some(r.n_predictions));
    assert!(live.cv_rmse_m[4] > 1.5 * live.network_rmse_m[4], "{live:?}");
    assert_eq!(r.n_backwards_points, 0);
    let q = quality(&d.base).await;
    let st = &q.fallback.states[0];
    assert_eq!(st.switches, 0, "{q:?}");
    assert_eq!(st.serving, "network");
    // the same figures in Prometheus, without per-vehicle labels
    let m = metrics(&d.base).await;
    let served_5s = |series: &str| -> f64 {
        m.lines()
            .filter(|l| {
                l.starts_with(series)
                    && l.contains("model=\"served\"")
                    && l.contains("horizon_s=\"5\"")
            })
            .map(|l| l.rsplit(' ').next().unwrap().parse::<f64>().unwrap())
            .sum()
    };
    let n5 = served_5s("deeptrack_prediction_error_meters_count{");
    assert_eq!(n5 as usize, r.n_scored);
    // the series are added up per tick and handed over at its end: nothing is left behind
    let in95 = served_5s("deeptrack_prediction_inside_95_total{");
    assert_eq!(in95, (live.inside_95[4] * live.n_scored as f64).round());
    assert!(!m
        .lines()
        .any(|l| l.starts_with("deeptrack_prediction") && l.contains("id=")));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_fallback_serves_constant_velocity_where_the_network_is_worse() {
    let mut cfg = test_config();
    cfg.quality.window_s = 20.0;
    cfg.fallback.window_s = 20.0;
    cfg.fallback.min_samples = 300;
    cfg.fallback.min_hold_s = 5.0;
    let d = start(cfg).await;
    let path = write_ngsim("constant.csv", 120.0, &constant_speed());
    let r = replay::run(&args(&d.base, path.to_path_buf()))
        .await
        .unwrap();
    let q = quality(&d.base).await;
    let st = &q.fallback.states[0];
    assert_eq!(st.switches, 1, "one switch, no flapping: {st:?}");
    assert_ne!(st.serving, "network", "{st:?}");
    // after the first window, what is served is as good as the better of network and cv
    let w = &q.window.models;
    for h in 0..5 {
        let served = w.served.rmse_m[h].unwrap();
        let net = w.network.rmse_m[h].unwrap();
        let cv = w.cv.rmse_m[h].unwrap();
        assert!(
            net > cv,
            "the network is worse here ({net} vs {cv} at {} s)",
            h + 1
        );
        assert!(
            served <= 1.05 * net.min(cv) + 1e-6,
            "{} s: served {served}, network {net}, cv {cv}",
            h + 1
        );
    }
    // each prediction names its model; most of the run was served by the fallback
    let kinematic = r.served_by.get("cv").copied().unwrap_or(0)
        + r.served_by.get("decay").copied().unwrap_or(0);
    assert!(
        kinematic as f64 > 0.6 * r.n_predictions as f64,
        "{:?}",
        r.served_by
    );
    let m = metrics(&d.base).await;
    assert_eq!(metric(&m, "deeptrack_fallback_active"), 1.0);
    assert!(
        m.contains("deeptrack_fallback_switches_total{scope=\"scene\",to=\"kinematic\"} 1"),
        "{m}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_the_fallback_the_network_is_served_whatever_it_scores() {
    let mut cfg = test_config();
    cfg.fallback.enabled = false;
    cfg.fallback.model = FallbackModel::Cv;
    let d = start(cfg).await;
    let path = write_ngsim("constant-off.csv", 40.0, &constant_speed());
    let r = replay::run(&args(&d.base, path.to_path_buf()))
        .await
        .unwrap();
    assert_eq!(r.served_by.get("network").copied(), Some(r.n_predictions));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_served_point_runs_backwards_in_stop_and_go_traffic() {
    let d = start(test_config()).await;
    let path = write_ngsim("stopgo.csv", 60.0, &stop_and_go());
    let clean = replay::run(&args(&d.base, path.to_path_buf()))
        .await
        .unwrap();
    assert!(clean.n_scored > 1000, "{clean:?}");
    assert_eq!(clean.n_backwards_points, 0);
    let mut a = args(&d.base, path.to_path_buf());
    a.faults = Some(
        "drop=0.1,swap=0.01,jitter_ms=50,delay_ms=300"
            .parse()
            .unwrap(),
    );
    let faulty = replay::run(&a).await.unwrap();
    assert!(faulty.n_scored > 1000, "{faulty:?}");
    assert_eq!(faulty.n_backwards_points, 0);
    // and none of them came from a trajectory the network could not give (served kinematic instead)
    let m = metrics(&d.base).await;
    assert_eq!(
        metric(
            &m,
            "deeptrack_plausibility_clamps_total{kind=\"non_finite\"}"
        ),
        0.0
    );
}

/// The real US-101 tracks of ../shared (79 vehicles over 30 minutes).
fn us101() -> std::path::PathBuf {
    root().join("../shared/data/ngsim-real/us101-0805-0835")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tracker_faults_are_ridden_out() {
    assert!(us101().is_dir(), "{} is missing", us101().display());
    let d = start(test_config()).await;
    let clean = replay::run(&args(&d.base, us101())).await.unwrap();
    let mut a = args(&d.base, us101());
    a.faults = Some("drop=0.1,swap=0.01,jitter_ms=50".parse().unwrap());
    let faulty = replay::run(&a).await.unwrap();
    let st = faulty.fault_stats.clone().unwrap();
    assert!(st.dropped > 4000 && st.swaps > 50, "{st:?}");
    assert!(faulty.coverage >= 0.95, "coverage {}", faulty.coverage);
    assert!(
        faulty.inside_95.iter().all(|&c| c >= 0.95),
        "{:?}",
        faulty.inside_95
    );
    let (rc, _) = untimed(&clean);
    for (h, (f, c)) in faulty.rmse_m.iter().zip(&rc).enumerate() {
        assert!(f <= &(1.10 * c), "{} s: faulty {f} vs clean {c}", h + 1);
    }
    let m = metrics(&d.base).await;
    assert!(
        metric(&m, "deeptrack_track_restitches_total{kind=\"swap\"}") > 0.0,
        "swaps re-stitched"
    );
    assert!(metric(&m, "deeptrack_coasted_predictions_total") > 0.0);
    assert!(metric(&m, "deeptrack_sample_age_seconds_count") > 0.0);
}

#[test]
fn the_default_config_documents_every_new_section() {
    let text = std::fs::read_to_string(root().join("config/default.toml")).unwrap();
    let cfg: Config = toml::from_str(&text).unwrap();
    assert_eq!(
        cfg,
        Config {
            listen: cfg.listen.clone(),
            ..Config::default()
        }
    );
    for s in [
        "[tracker]",
        "[kinematic]",
        "[plausibility]",
        "[quality]",
        "[fallback]",
        "[site]",
    ] {
        assert!(text.contains(s), "{s}");
    }
}

/// The served mixture on the real US-101 tracks: every prediction is the mixture's and names its
/// dominant expert, none runs backwards; after 600 s of learning from a fresh start, the next
/// 300 s are served within 3 % of the best expert at every horizon and below constant velocity,
/// with the live 95 % ellipse holding 0.92-0.98 of the points. The state is written to its file
/// and a restarted daemon takes it back; `POST /v1/mixture/reset` forgets it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_served_mixture_learns_the_road_and_keeps_what_it_learned() {
    assert!(us101().is_dir(), "{} is missing", us101().display());
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = test_config();
    cfg.mixture.enabled = true;
    cfg.mixture.state_file = dir.path().join("mixture.json").display().to_string();
    let d = start(cfg.clone()).await;
    let mut a = args(&d.base, us101());
    (a.fresh, a.duration_s) = (true, Some(600.0));
    let warmup = replay::run(&a).await.unwrap();
    (a.fresh, a.from_s, a.duration_s) = (false, 600.0, Some(300.0));
    let r = replay::run(&a).await.unwrap();
    for rep in [&warmup, &r] {
        assert_eq!(
            rep.served_by.keys().collect::<Vec<_>>(),
            ["mixture"],
            "{:?}",
            rep.served_by
        );
        assert_eq!(rep.n_backwards_points, 0);
    }
    let live = r.live.clone().unwrap();
    eprintln!("US-101 600-900 s after 600 s of learning: {live:?}");
    for h in 0..5 {
        let best = live.network_rmse_m[h]
            .min(live.cv_rmse_m[h])
            .min(live.decay_rmse_m[h])
            .min(live.idm_rmse_m[h]);
        assert!(
            live.rmse_m[h] <= 1.03 * best,
            "{} s: served {} best {best}",
            h + 1,
            live.rmse_m[h]
        );
        assert!(live.rmse_m[h] < live.cv_rmse_m[h], "{} s: {live:?}", h + 1);
        assert!(
            (0.92..=0.98).contains(&live.inside_95[h]),
            "{} s: {live:?}",
            h + 1
        );
    }
    let q = quality(&d.base).await;
    let m = q.mixture.clone().unwrap();
    assert!(
        m.steps > 1000 && m.sigma_scale.iter().all(|&s| s != 1.0),
        "{m:?}"
    );
    let saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cfg.mixture.state_file).unwrap()).unwrap();
    assert_eq!(saved["version"], 4, "the format of weights per axis");
    // a restart on the same model and config takes the saved state back
    let again = start(cfg.clone()).await;
    let restored = quality(&again.base).await.mixture.unwrap();
    let saved_steps = saved["learned"]["steps"].as_u64().unwrap();
    assert_eq!(restored.steps, saved_steps);
    assert!(saved_steps > 0);
    let client = reqwest::Client::new();
    let reset: deeptrack::api::MixtureReset = client
        .post(format!("{}/v1/mixture/reset", again.base))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(reset.steps_forgotten, saved_steps);
    let fresh = quality(&again.base).await.mixture.unwrap();
    assert_eq!(fresh.steps, 0);
    assert!(fresh
        .regimes
        .iter()
        .all(|r| r.network.iter().all(|&w| w == 0.25)));
}
