//! Train/serve parity: the daemon's resampler and grid builder reproduce the Python builder's inputs
//! from the same NGSIM rows, and tract reproduces the model outputs (tests/fixtures/parity.json).

mod common;

use std::collections::{BTreeMap, HashMap};
use std::time::Instant;

use common::*;
use deeptrack::ingest::{self, Update};
use deeptrack::model::{Gaussian, Model};
use deeptrack::scene::{Scene, TickJob};

fn run_scene(model: &Model) -> BTreeMap<i64, TickJob> {
    let cfg = test_config();
    let mut sc = Scene::new(&cfg, model.iface.clone());
    let mut jobs = BTreeMap::new();
    let now = Instant::now();
    for r in &scene().rows {
        let u = Update {
            id: r.id.to_string(),
            t: r.t,
            x: r.x,
            y: r.y,
            lane: r.lane,
            carriageway: 0,
            length: None,
            class: None,
        };
        sc.apply_one(&u, now).unwrap();
        for j in sc.due_ticks() {
            jobs.insert(j.g, j);
        }
    }
    jobs
}

#[test]
fn fixture_interface_matches_the_model() {
    let fx = fixture();
    let model = Model::load(&model_path(), &[1]).unwrap();
    let i = &fx["interface"];
    assert_eq!(
        i["dt_s"].as_str().unwrap().parse::<f64>().unwrap(),
        model.iface.dt_s
    );
    assert_eq!(
        i["hist_len"].as_str().unwrap().parse::<usize>().unwrap(),
        model.iface.hist_len
    );
    assert_eq!(
        i["cell_m"].as_str().unwrap().parse::<f64>().unwrap(),
        model.iface.cell_m
    );
    let sha = sha256_hex(&std::fs::read(model_path()).unwrap());
    assert_eq!(
        fx["model_sha256"].as_str().unwrap(),
        sha,
        "fixture was made with another model"
    );
}

#[test]
fn daemon_predicts_exactly_the_vehicles_python_would() {
    let fx = fixture();
    let model = Model::load(&model_path(), &[1]).unwrap();
    let jobs = run_scene(&model);
    let parts: HashMap<String, (i64, i64)> = fx["participants"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(id, r)| (id.clone(), (r[0].as_i64().unwrap(), r[1].as_i64().unwrap())))
        .collect();
    let mut checked = 0;
    for (g, job) in &jobs {
        let mut want: Vec<&str> = parts
            .iter()
            .filter(|(_, (a, b))| a <= g && g <= b)
            .map(|(id, _)| id.as_str())
            .collect();
        want.sort_unstable();
        // the observed vehicles are exactly Python's; the others are coasted past their last sample
        // (tracker.coast_s), flagged, and nobody's neighbour
        let mut got: Vec<&str> = job
            .ids
            .iter()
            .zip(&job.coasted_s)
            .filter(|(_, c)| **c == 0.0)
            .map(|(s, _)| s.as_str())
            .collect();
        got.sort_unstable();
        assert_eq!(got, want, "tick {g}");
        for (id, c) in job.ids.iter().zip(&job.coasted_s) {
            assert!(*c <= 1.0 + 1e-6, "{id} coasted {c} s at {g}");
            if *c > 0.0 {
                assert!(!want.contains(&id.as_str()), "{id} is observed at {g}");
            }
        }
        checked += got.len();
    }
    assert!(checked > 500, "only {checked} vehicle-ticks compared");
}

#[test]
fn daemon_inputs_equal_the_python_builder() {
    let fx = fixture();
    let model = Model::load(&model_path(), &[1]).unwrap();
    let jobs = run_scene(&model);
    let mut n = 0;
    for ((g, id), p) in pairs(&fx) {
        let job = jobs.get(&g).unwrap_or_else(|| panic!("tick {g} never ran"));
        let k = job
            .ids
            .iter()
            .position(|x| *x == id)
            .unwrap_or_else(|| panic!("{id} not predicted at {g}"));
        let inp = &job.inputs[k];
        let ego: Vec<f32> = inp.ego.iter().flatten().copied().collect();
        assert!(
            max_abs_diff(&ego, &as_f32s(&p["ego_hist"])) < 1e-4,
            "ego of {id} at {g}"
        );
        let origin = as_f32s(&p["origin"]);
        assert!(
            (job.origins[k].0 as f32 - origin[0]).abs() < 1e-4
                && (job.origins[k].1 as f32 - origin[1]).abs() < 1e-4
        );
        let slots: Vec<usize> = (0..inp.mask.len())
            .filter(|&s| inp.mask[s] == 1.0)
            .collect();
        let mut want: Vec<usize> = p["nbr"]
            .as_object()
            .unwrap()
            .keys()
            .map(|k| k.parse().unwrap())
            .collect();
        want.sort_unstable();
        assert_eq!(slots, want, "occupied slots of {id} at {g}");
        for s in slots {
            let got: Vec<f32> = inp.nbr[s].iter().flatten().copied().collect();
            assert!(
                max_abs_diff(&got, &as_f32s(&p["nbr"][s.to_string()])) < 1e-4,
                "slot {s} of {id} at {g}"
            );
        }
        n += 1;
    }
    assert!(n >= 20, "only {n} pairs");
}

#[test]
fn tract_outputs_equal_the_fixture() {
    let fx = fixture();
    let model = Model::load(&model_path(), &[1, 8, 32]).unwrap();
    let jobs = run_scene(&model);
    let mut inputs = Vec::new();
    let mut want = Vec::new();
    for ((g, id), p) in pairs(&fx) {
        let job = &jobs[&g];
        let k = job.ids.iter().position(|x| *x == id).unwrap();
        inputs.push(job.inputs[k].clone());
        want.extend(as_f32s(&p["pred"]));
    }
    let out = model.predict(&inputs).unwrap();
    let got: Vec<f32> = out.iter().flatten().flat_map(Gaussian::fields).collect();
    let d = max_abs_diff(&got, &want);
    assert!(d < 1e-4, "tract vs fixture: max |diff| {d}");
}

/// The lanes of tests/fixtures/lanes.json (written by the Python reader's `lane_from_x`, checked by
/// training/tests/test_readers.py): a 1 cm grid from -5 to 35 m, every edge and the floats either side.
fn lane_vector() -> Vec<(f64, i32)> {
    let text = std::fs::read_to_string(root().join("tests/fixtures/lanes.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let xs = v["x_m"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap());
    let lanes = v["lane"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l.as_i64().unwrap() as i32);
    xs.zip(lanes).collect()
}

#[test]
fn lanes_match_the_python_reader_for_every_x() {
    let e = deeptrack::config::LaneConfig::default().edges_m;
    let vector = lane_vector();
    assert!(vector.len() > 4000);
    for &(x, lane) in &vector {
        assert_eq!(ingest::lane_from_x(x, &e), lane, "x = {x}");
    }
    // the recording reader (a metric directory has no Lane_ID) gives the same lanes
    let dir = tempfile::tempdir().unwrap();
    let mut csv = String::from("Vehicle_ID,Frame_ID,Total_Frames,Global_Time,Local_X,Local_Y\n");
    for (k, &(x, _)) in vector.iter().enumerate() {
        csv += &format!("{k},1,1,1000000,{x},10.0\n"); // Display: no exponent
    }
    std::fs::write(dir.path().join("v.csv"), csv).unwrap();
    let rec = deeptrack::recording::read(dir.path(), None).unwrap();
    assert_eq!(rec.rows.len(), vector.len());
    for r in &rec.rows {
        assert_eq!(r.lane, vector[r.id as usize].1, "x = {}", r.x);
    }
}

fn sha256_hex(data: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(data)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The idm expert (`src/kinematic/idm.rs`) on the daemon's own inputs gives the trajectories of
/// the evaluation's `idm` baseline (`baselines.py`, `tests/fixtures/idm.json`): the same leader
/// (or none), the same fit, the same rollout.
#[test]
fn the_idm_expert_equals_the_python_baseline() {
    use deeptrack::kinematic::{self, idm, Kind};
    let text =
        std::fs::read_to_string(root().join("tests/fixtures/idm.json")).expect("idm fixture");
    let fx: serde_json::Value = serde_json::from_str(&text).unwrap();
    let model = Model::load(&model_path(), &[1]).unwrap();
    let (dt, fut) = (model.iface.dt_s, model.iface.fut_len);
    let jobs = run_scene(&model);
    let cfg = test_config().kinematic;
    let (mut n, mut led, mut worst, mut braked) = (0, 0, 0.0f64, 0);
    for p in fx["pairs"].as_array().unwrap() {
        let (g, id) = (p["tick"].as_i64().unwrap(), p["id"].as_str().unwrap());
        let job = jobs.get(&g).unwrap_or_else(|| panic!("tick {g} never ran"));
        let k = job.ids.iter().position(|x| x == id).expect("predicted");
        let inp = &job.inputs[k];
        let cv = kinematic::predict(
            Kind::Cv,
            &kinematic::State::of(&inp.ego, dt, &cfg),
            dt,
            fut,
            &cfg,
        );
        let lead = idm::leader(inp, &model.iface);
        assert_eq!(
            lead.is_some(),
            p["leader"].as_bool().unwrap(),
            "{id} at {g}"
        );
        led += usize::from(lead.is_some());
        let cv_end = cv[fut - 1].y;
        let got = idm::predict(cv, &inp.ego, lead, dt);
        let want = p["idm"].as_array().unwrap();
        assert_eq!(want.len(), fut);
        for (q, w) in got.iter().zip(want) {
            let w = as_f32s(w);
            worst = worst.max((q.x - w[0] as f64).abs().max((q.y - w[1] as f64).abs()));
        }
        braked += usize::from(got[fut - 1].y < cv_end - 1.0);
        n += 1;
    }
    assert_eq!(n, 60);
    assert!(
        led >= 50 && braked >= 5,
        "{led} with a leader, {braked} held back by it"
    );
    assert!(worst < 1e-3, "max difference {worst} m");
}
