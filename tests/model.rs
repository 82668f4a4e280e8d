//! The shipped model in tract: loads, matches the exported test vectors, refuses what does not fit.

mod common;
// the floor bench's multiply-add count (examples/common/floor.rs), checked against the architecture
#[path = "../examples/common/floor.rs"]
mod floor;
#[path = "../examples/common/measure.rs"]
mod measure;

use std::collections::HashMap;

use common::*;
use deeptrack::model::{read_metadata, Gaussian, Interface, Model};
use serde_json::Value;

/// Loads `path` and checks it against the test vectors exported beside it, one by one and batched.
fn matches_its_test_vectors(path: &std::path::Path) -> Model {
    assert!(
        std::fs::metadata(path).unwrap().len() <= 1_000_000,
        "model over 1 MB"
    );
    let model = Model::load(path, &[1, 8]).unwrap();
    let tv: Value = serde_json::from_str(
        &std::fs::read_to_string(path.with_file_name("test_vectors.json")).unwrap(),
    )
    .unwrap();
    let cases = tv["cases"].as_array().unwrap();
    assert!(cases.len() >= 8);
    assert!(
        cases.iter().any(|c| c["kind"] == "real") && cases.iter().any(|c| c["kind"] == "random")
    );
    let inputs: Vec<_> = cases
        .iter()
        .map(|c| input_from_json(&model.iface, &c["ego_hist"], &c["nbr"]))
        .collect();
    // one by one (batch 1) and all together (batch 8 with padding) give the same answers, on the
    // split graphs (as served) and on the dense graph
    let want: Vec<f32> = cases.iter().flat_map(|c| as_f32s(&c["pred"])).collect();
    let dense = Model::load(path, &[1, 8]).unwrap().dense_only();
    for m in [&model, &dense] {
        for chunk in [1, inputs.len()] {
            let mut got = Vec::new();
            for part in inputs.chunks(chunk) {
                for steps in m.predict(part).unwrap() {
                    got.extend(steps.iter().flat_map(Gaussian::fields));
                }
            }
            // the vectors hold torch's float64 result. A float32 evaluation cannot be closer to it
            // than float32 rounding of the same function allows, which the file records (torch's
            // own float32 run against float64): within 1e-4 m plus twice that
            let tol = 1e-4 + 2.0 * tv["max_abs_diff_torch32_torch64"].as_f64().unwrap() as f32;
            let d = max_abs_diff(&got, &want);
            assert!(
                d < tol,
                "tract vs torch float64, chunks of {chunk}, split {}: max |diff| {d} (tolerance {tol})",
                m.is_split()
            );
        }
    }
    model
}

#[test]
fn shipped_model_is_small_and_matches_the_test_vectors() {
    let m = matches_its_test_vectors(&model_path());
    assert!(
        m.is_split() && m.is_scene_level(),
        "the default model is the scene-level variant"
    );
}

#[test]
fn faithful_model_is_shipped_too_and_matches_its_test_vectors() {
    let m = matches_its_test_vectors(&faithful_model_path());
    assert!(m.is_split() && !m.is_scene_level());
}

/// Every pair of the parity fixture as a model input.
fn fixture_inputs(iface: &Interface) -> Vec<deeptrack::model::ModelInput> {
    let fx = fixture();
    fx["pairs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| input_from_json(iface, &p["ego_hist"], &p["nbr"]))
        .collect()
}

/// The dense graph alone in a folder: the daemon reads the Rust parts from its own initializers
/// and serves the same numbers as with the split graphs beside it (the same weights, the same code).
#[test]
fn a_dense_graph_shipped_alone_is_served_in_rust_with_the_same_numbers() {
    for (shipped, scene_level) in [(model_path(), true), (faithful_model_path(), false)] {
        let dir = tempfile::tempdir().unwrap();
        let alone = dir.path().join("deeptrack.onnx");
        std::fs::copy(&shipped, &alone).unwrap();
        std::fs::copy(
            shipped.with_file_name("test_vectors.json"),
            dir.path().join("test_vectors.json"),
        )
        .unwrap();
        let m = matches_its_test_vectors(&alone);
        assert!(
            m.is_split() && m.encoders_in_rust() && m.interaction_in_rust(),
            "{}: the Rust parts are read from the dense graph",
            shipped.display()
        );
        assert_eq!(m.is_scene_level(), scene_level);
        let split = Model::load(&shipped, &[1, 8]).unwrap();
        let inputs = fixture_inputs(&m.iface);
        assert_eq!(m.predict(&inputs).unwrap(), split.predict(&inputs).unwrap());
    }
}

#[test]
fn split_graphs_compute_the_dense_function() {
    let split = Model::load(&model_path(), &[1, 8, 32]).unwrap();
    assert!(
        split.is_split(),
        "the split graphs are shipped beside the model"
    );
    let dense = Model::load(&model_path(), &[1, 8, 32])
        .unwrap()
        .dense_only();
    // every pair of the parity fixture, in one batch (mixed neighbour counts, padding)
    let inputs = fixture_inputs(&split.iface);
    let flat = |m: &Model| -> Vec<f32> {
        m.predict(&inputs)
            .unwrap()
            .iter()
            .flatten()
            .flat_map(Gaussian::fields)
            .collect()
    };
    let d = max_abs_diff(&flat(&split), &flat(&dense));
    assert!(d < 1e-4, "split vs dense: max |diff| {d}");
}

#[test]
fn metadata_describes_the_interface() {
    let md = read_metadata(&model_path()).unwrap();
    let i = Interface::from_metadata(&md).unwrap();
    assert_eq!(
        (i.dt_s, i.hist_len, i.fut_len, i.n_slots(), i.ego_slot()),
        (0.2, 16, 25, 39, 19)
    );
    assert!((i.cell_m - 4.572).abs() < 1e-12 && (i.half_range_m - 27.432).abs() < 1e-12);
    assert_eq!(i.training_data_sha256.len(), 64);
}

#[test]
fn interfaces_that_do_not_fit_are_refused_with_a_reason() {
    let md = read_metadata(&model_path()).unwrap();
    let broken = |k: &str, v: Option<&str>| {
        let mut m: HashMap<String, String> = md.clone();
        match v {
            Some(v) => m.insert(k.into(), v.into()),
            None => m.remove(k),
        };
        Interface::from_metadata(&m).unwrap_err().to_string()
    };
    assert!(broken("units", Some("ft")).contains("metres"));
    assert!(broken("dt_s", None).contains("dt_s"));
    assert!(broken("interface_version", Some("other/9")).contains("interface"));
    assert!(broken("grid_lanes", Some("5")).contains("grid_lanes"));
    assert!(broken("pred_fields", Some("mu_x,mu_y")).contains("output"));
    // a config whose tick disagrees with the model's dt
    let mut cfg = test_config();
    cfg.scene.tick_period_s = 0.1;
    let i = Interface::from_metadata(&md).unwrap();
    assert!(deeptrack::server::check_compatible(&cfg, &i)
        .unwrap_err()
        .to_string()
        .contains("0.2"));
}

#[test]
fn missing_or_invalid_model_files_fail_clearly() {
    let e = Model::load(&root().join("models/nope.onnx"), &[1])
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("does not exist"), "{e}");
    // removed when dropped, whether the test passes or panics
    let not_onnx = tempfile::Builder::new().suffix(".onnx").tempfile().unwrap();
    std::fs::write(not_onnx.path(), b"hello").unwrap();
    assert!(Model::load(not_onnx.path(), &[1]).is_err());
}

#[test]
fn a_whole_tick_through_the_split_graphs_equals_the_dense_graph() {
    for path in [model_path(), faithful_model_path()] {
        whole_tick_split_equals_dense(&path);
    }
}

/// A tick's inputs as the daemon builds them (with each neighbour's source input, which a scene-level
/// model uses to encode every vehicle once) against the dense graph on the same inputs.
fn whole_tick_split_equals_dense(path: &std::path::Path) {
    let split = Model::load(path, &[1, 8, 32]).unwrap();
    assert!(
        split.decoder_in_rust(),
        "{}: the head's decoder runs in Rust",
        path.display()
    );
    assert!(
        split.encoders_in_rust(),
        "{}: both encoders run in Rust",
        path.display()
    );
    assert!(
        split.interaction_in_rust(),
        "{}: the head's interaction runs in Rust",
        path.display()
    );
    let dense = Model::load(path, &[1, 8, 32]).unwrap().dense_only();
    // 70 vehicles: more than one chunk of the Rust decoder (64 rows), of the Rust encoders (8 rows,
    // 70 is not a multiple) and of the head's plans (32)
    let (mut sc, g) = deeptrack::synth::loaded_scene(70, &split.iface);
    let job = sc.snapshot(g);
    assert_eq!(job.inputs.len(), 70);
    let occupied: usize = job
        .inputs
        .iter()
        .map(|i| i.mask.iter().filter(|m| **m != 0.0).count())
        .sum();
    assert!(occupied >= 100, "a busy scene: {occupied} occupied slots");
    let flat = |m: &Model, inputs: &[deeptrack::model::ModelInput]| -> Vec<f32> {
        m.predict(inputs)
            .unwrap()
            .iter()
            .flatten()
            .flat_map(Gaussian::fields)
            .collect()
    };
    let want = flat(&dense, &job.inputs);
    let d = max_abs_diff(&flat(&split, &job.inputs), &want);
    assert!(
        d < 1e-3,
        "split (shared encodings) vs dense: max |diff| {d}"
    );
    // the same inputs without sources: every pair encoded on its own, same answers
    let mut bare = job.inputs.clone();
    for i in &mut bare {
        i.nbr_src.iter_mut().for_each(|x| *x = None);
    }
    let d = max_abs_diff(&flat(&split, &bare), &want);
    assert!(d < 1e-3, "split (per pair) vs dense: max |diff| {d}");
    // in chunks (neighbours outside a chunk shared by the egos inside that see them): the same
    let per_vehicle = want.len() / job.inputs.len();
    for chunk in [(0, 16), (16, 50), (50, 70)] {
        let got = flat(&split, &job.inputs[chunk.0..chunk.1]);
        let d = max_abs_diff(&got, &want[chunk.0 * per_vehicle..chunk.1 * per_vehicle]);
        assert!(d < 1e-3, "split, chunk {chunk:?} vs dense: max |diff| {d}");
    }
}

/// The rows the floor of a batch counts (`Model::neighbour_rows`) are the split path's own plan: a
/// whole tick of the scene-level model encodes each vehicle at most once as a neighbour, the same
/// inputs without sources one row per occupied slot, and the dense graph has no such plan.
#[test]
fn neighbour_rows_count_what_the_split_path_encodes() {
    let split = Model::load(&model_path(), &[1, 8]).unwrap();
    assert!(split.is_scene_level());
    let (mut sc, g) = deeptrack::synth::loaded_scene(70, &split.iface);
    let job = sc.snapshot(g);
    let occupied: usize = job
        .inputs
        .iter()
        .map(|i| i.mask.iter().filter(|m| **m != 0.0).count())
        .sum();
    let rows = split.neighbour_rows(&job.inputs).unwrap().unwrap();
    assert!(
        rows > 0 && rows <= 70 && rows < occupied,
        "{rows} rows, {occupied} occupied slots"
    );
    let mut bare = job.inputs.clone();
    for i in &mut bare {
        i.nbr_src.iter_mut().for_each(|x| *x = None);
    }
    assert_eq!(split.neighbour_rows(&bare).unwrap(), Some(occupied));
    let dense = Model::load(&model_path(), &[1]).unwrap().dense_only();
    assert_eq!(dense.neighbour_rows(&job.inputs).unwrap(), None);
}

/// The floor bench counts what the shipped head asks, product by product: the same numbers worked
/// out by hand from its architecture (LSTM of 64 units over 25 steps, encodings of 66 channels, a
/// 32-unit ego projection, the VIAC convolutions over the 3 x 13 grid, the neighbour-offset term
/// folded into the first of them as three more channels: dx, dy and 1).
#[test]
fn the_floor_bench_counts_the_heads_multiply_adds_as_its_architecture_has_them() {
    let stages = floor::macs_per_row(std::path::Path::new("models/deeptrack.head.onnx")).unwrap();
    let (h, c, e) = (64.0, 66.0, 32.0);
    let (pooled, lanes) = (16.0 * 5.0, 3.0);
    // decoder: the input projection once, 24 recurrent products (the first step has no hidden
    // state yet) and the output layer on each of the 25 steps
    let decoder = (e + pooled) * 4.0 * h + 24.0 * h * 4.0 * h + 25.0 * h * 5.0;
    // interaction: 3x3 convolution (16 filters) on 11 cells, 3x1 (16) on 9, the ego projection
    let inter = 11.0 * (3.0 * lanes * (c + 3.0)) * 16.0 + 9.0 * (3.0 * 16.0) * 16.0 + c * e;
    assert_eq!(stages["(top)"], decoder);
    assert_eq!(stages["inter"], inter);
    assert_eq!(stages.len(), 2, "{stages:?}");
}
