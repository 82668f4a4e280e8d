//! criterion: resample + grid for 200 vehicles, inference per batch size, and the full tick
//! (resample + grid + inference + publish) for 50/200/500 vehicles.
//!   cargo bench --bench tick

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use deeptrack::config::Config;
use deeptrack::model::Model;
use deeptrack::pipeline::{run_job, Pipeline};
use deeptrack::synth;

fn model_path() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/deeptrack.onnx")
}

fn benches(c: &mut Criterion) {
    let cfg = Config::default();
    let model = Model::load(&model_path(), &cfg.inference.batch_buckets).expect("model");
    let (mut sc, g) = synth::loaded_scene(200, &model.iface);
    c.bench_function("resample_grid_200", |b| b.iter(|| sc.snapshot(g)));
    let job = sc.snapshot(g);
    let mut grp = c.benchmark_group("inference");
    for &bs in &cfg.inference.batch_buckets {
        let inputs: Vec<_> = job.inputs.iter().cycle().take(bs).cloned().collect();
        grp.bench_with_input(BenchmarkId::from_parameter(bs), &inputs, |b, inp| {
            b.iter(|| model.predict(inp).unwrap())
        });
    }
    grp.finish();
    let mut grp = c.benchmark_group("full_tick");
    grp.sample_size(20);
    for n in [50, 200, 500] {
        let (mut sc, g) = synth::loaded_scene(n, &model.iface);
        // live scoring on: each run is the next tick
        let pl = Pipeline::new(&cfg, &model.iface, None, None);
        let mut next = 0;
        grp.bench_function(BenchmarkId::from_parameter(n), |b| {
            b.iter(|| {
                let mut job = sc.snapshot(g);
                job.g += next;
                next += 1;
                let (r, lesson) = run_job(&model, &job, &pl).unwrap();
                let text = serde_json::to_string(&r).unwrap();
                pl.learn(&job, lesson);
                text
            })
        });
    }
    grp.finish();
}

criterion_group!(tick, benches);
criterion_main!(tick);
