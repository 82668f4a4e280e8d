//! Inference and tick timings on one core, for docs/benchmarks.md (run by scripts/bench.sh):
//! tract with the dense graph and with the split graphs per batch size, and the daemon's full tick
//! (resample + grid + inference + publication) for 50/200/500 vehicles. Writes the inputs it used so
//! that onnxruntime and torch are timed on the very same ones (training/deeptrack_train/bench.py).
//!   cargo run --release --example bench_infer -- --inputs /tmp/bench_inputs.bin > /tmp/tract.jsonl
//! It first measures the floor in the same run (examples/common/floor.rs: the graphs' multiply-adds
//! per vehicle over this core's best single-thread product throughput) and gives every per-vehicle
//! time also as a multiple of it (`x_floor`). A batch of the jam brings neighbours from outside it,
//! which the split path encodes too; its lines also give those rows (`nbr_rows_per_vehicle`) and
//! the time as a multiple of the floor of the rows that batch runs (`x_floor_of_batch`: its egos, its
//! neighbour rows and its head rows). `--beside OTHER.onnx` also times the split tick of
//! another build's graphs alternately with this one's (`tick_beside`: the ratio of the two; with
//! `--beside-only`, only that after the floor and the per-batch lines). `--beside-tract PARTS` does the
//! same with these graphs run by tract where the daemon runs them in Rust, PARTS a comma list of
//! `encoders` (`model/encoder.rs`), `interaction` (`model/interaction.rs`), `head` (interaction and
//! decoder, `model/decoder.rs`; `--beside-tract-head` is the same) or `all`, and also prints the
//! per-batch ratio (`infer_beside`).

use std::io::Write;

use deeptrack::model::{Model, ModelInput, RustParts};
use deeptrack::pipeline::{run_job, Pipeline};
use deeptrack::synth;

#[path = "common/args.rs"]
mod args;
use args::arg;
#[path = "common/floor.rs"]
mod floor;
#[path = "common/measure.rs"]
mod measure;
use measure::{median, median_after_idle, median_pair};

fn write_inputs(path: &str, inputs: &[ModelInput]) -> std::io::Result<()> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    f.write_all(&(inputs.len() as u32).to_le_bytes())?;
    for i in inputs {
        for p in &i.ego {
            f.write_all(&p[0].to_le_bytes())?;
            f.write_all(&p[1].to_le_bytes())?;
        }
    }
    // an unoccupied slot may hold no history: zeros, as the graphs read it
    let zeros = vec![[0f32; 2]; inputs.first().map_or(0, |i| i.ego.len())];
    for i in inputs {
        for h in &i.nbr {
            for p in if h.is_empty() { &zeros } else { h } {
                f.write_all(&p[0].to_le_bytes())?;
                f.write_all(&p[1].to_le_bytes())?;
            }
        }
    }
    for i in inputs {
        for m in &i.mask {
            f.write_all(&m.to_le_bytes())?;
        }
    }
    // the scene-level model's source indices (-1: none), so that onnxruntime shares encodings alike
    for i in inputs {
        for k in &i.nbr_src {
            f.write_all(&k.map(|k| k as i32).unwrap_or(-1).to_le_bytes())?;
        }
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let path = std::path::PathBuf::from(arg("--model", "models/deeptrack.onnx"));
    let batches: Vec<usize> = arg("--batches", "1,8,32,64,256")
        .split(',')
        .map(|s| s.parse().unwrap())
        .collect();
    let budget: f64 = arg("--seconds", "2").parse()?;
    let split = Model::load(&path, &batches)?;
    anyhow::ensure!(
        split.is_split(),
        "the split graphs are missing beside {}",
        path.display()
    );
    let dense = Model::load(&path, &batches)?.dense_only();
    let floor = print_floor(&path, budget / 2.0)?;
    let floor_us = floor.per_vehicle_us();
    let (mut sc, g) = synth::loaded_scene(500, &split.iface);
    let job = sc.snapshot(g);
    let max_b = *batches.iter().max().unwrap();
    let inputs: Vec<ModelInput> = job.inputs.iter().cycle().take(max_b).cloned().collect();
    let occ = inputs
        .iter()
        .map(|i| i.mask.iter().filter(|m| **m != 0.0).count())
        .sum::<usize>() as f64
        / max_b as f64;
    write_inputs(&arg("--inputs", "/tmp/bench_inputs.bin"), &inputs)?;
    println!("{{\"kind\": \"meta\", \"occupied_slots_per_vehicle\": {occ:.2}}}");
    for &b in &batches {
        for (name, m) in [("tract_dense", &dense), ("tract_split", &split)] {
            let t = median(budget, || {
                m.predict(&inputs[..b]).unwrap();
            });
            let us = t * 1e6 / b as f64;
            let batch_floor = match m.neighbour_rows(&inputs[..b])? {
                Some(rows) => {
                    let per = rows as f64 / b as f64;
                    format!(
                        ", \"nbr_rows_per_vehicle\": {per:.2}, \"x_floor_of_batch\": {:.2}",
                        us / floor.batch_us(per)
                    )
                }
                None => String::new(),
            };
            println!("{{\"kind\": \"infer\", \"engine\": \"{name}\", \"batch\": {b}, \"us_per_vehicle\": {us:.1}, \"x_floor\": {:.2}{batch_floor}}}", us / floor_us);
        }
    }
    let beside = arg("--beside", "");
    let tract = match std::env::args().any(|a| a == "--beside-tract-head") {
        true => "head".to_string(),
        false => arg("--beside-tract", ""),
    };
    if !beside.is_empty() || !tract.is_empty() {
        // another build's graphs, or these graphs with tract running what the daemon runs in Rust
        let (other, label) = if !tract.is_empty() {
            let mut rust = RustParts::ALL;
            for part in tract.split(',') {
                match part {
                    "encoders" => rust.encoders = false,
                    "interaction" => rust.interaction = false,
                    // the interaction runs in Rust only with the decoder
                    "head" | "decoder" => (rust.decoder, rust.interaction) = (false, false),
                    "all" => {
                        (rust.encoders, rust.decoder, rust.interaction) = (false, false, false)
                    }
                    other => anyhow::bail!(
                        "--beside-tract takes encoders, interaction, head or all, not {other:?}"
                    ),
                }
            }
            (
                Model::load_with(&path, &batches, rust)?,
                format!("tract-{tract}"),
            )
        } else {
            (
                Model::load(std::path::Path::new(&beside), &batches)?,
                beside,
            )
        };
        for &b in &batches {
            let ms = [&split, &other];
            let (t, t_other) = median_pair(budget, |which| {
                std::hint::black_box(ms[which].predict(&inputs[..b]).unwrap());
            });
            let us = |t: f64| t * 1e6 / b as f64;
            println!(
                "{{\"kind\": \"infer_beside\", \"batch\": {b}, \"beside\": {}, \"us_per_vehicle\": {:.1}, \"beside_us_per_vehicle\": {:.1}, \"ratio\": {:.3}}}",
                serde_json::to_string(&label)?,
                us(t),
                us(t_other),
                t / t_other
            );
        }
        tick_beside(&split, &other, &label, budget, floor_us)?;
        if std::env::args().any(|a| a == "--beside-only") {
            return Ok(());
        }
    }
    for n in [50, 200, 500] {
        for (name, m) in [("dense", &dense), ("split", &split)] {
            let (mut sc, g) = synth::loaded_scene(n, &m.iface);
            let mut n_pred = 0;
            // live scoring on: each run is the next tick, so every horizon finds its records
            let pl = Pipeline::new(&deeptrack::config::Config::default(), &m.iface, None, None);
            // and with the alerts off (the mixture on): what the alerts cost a tick, the two
            // ticks alternating
            let mut quiet = deeptrack::config::Config::default();
            quiet.alerts.enabled = false;
            let pl_quiet = Pipeline::new(&quiet, &m.iface, None, None);
            let mut next = 0;
            let (t, t_quiet) = median_pair(budget, |which| {
                let mut job = sc.snapshot(g);
                job.g += next / 2;
                next += 1;
                n_pred = job.inputs.len();
                let pl = [&pl, &pl_quiet][which];
                let (r, lesson) = run_job(m, &job, pl).unwrap();
                std::hint::black_box(serde_json::to_string(&r).unwrap());
                pl.learn(&job, lesson);
            });
            let t_grid = median(budget / 2.0, || {
                std::hint::black_box(sc.snapshot(g));
            });
            let job = sc.snapshot(g);
            let occ = job
                .inputs
                .iter()
                .map(|i| i.mask.iter().filter(|m| **m != 0.0).count())
                .sum::<usize>() as f64
                / job.inputs.len().max(1) as f64;
            let t_infer = median(budget / 2.0, || {
                std::hint::black_box(m.predict(&job.inputs).unwrap());
            });
            // the same after the idle time between two of the daemon's ticks
            let t_infer_idle = median_after_idle(15, 0.09, || {
                std::hint::black_box(m.predict(&job.inputs).unwrap());
            });
            let (r, _) = run_job(m, &job, &pl).unwrap();
            // what follows inference (kinematic baselines, clamps, the mixture, alerts, and the
            // learning after publication), alone
            let preds = m.predict(&job.inputs).unwrap();
            let mut job2 = sc.snapshot(g);
            let t_pipeline = median(budget / 2.0, || {
                job2.g += 1;
                let (r, lesson) = deeptrack::pipeline::serve(&m.iface, &job2, &preds, &pl);
                pl.learn(&job2, lesson);
                std::hint::black_box(r);
            });
            let stages = pipeline_stages(&m.iface, &mut job2, &preds, &pl, budget / 4.0);
            let t_json = median(budget / 2.0, || {
                std::hint::black_box(serde_json::to_string(&r).unwrap());
            });
            // the same with the mixture off (the network served, the fallback deciding): side by
            // side in the same run
            let mut off = deeptrack::config::Config::default();
            off.mixture.enabled = false;
            let pl_off = Pipeline::new(&off, &m.iface, None, None);
            let t_pipeline_off = median(budget / 2.0, || {
                job2.g += 1;
                let (r, lesson) = deeptrack::pipeline::serve(&m.iface, &job2, &preds, &pl_off);
                pl_off.learn(&job2, lesson);
                std::hint::black_box(r);
            });
            let t_pipeline_quiet = median(budget / 2.0, || {
                job2.g += 1;
                let (r, lesson) = deeptrack::pipeline::serve(&m.iface, &job2, &preds, &pl_quiet);
                pl_quiet.learn(&job2, lesson);
                std::hint::black_box(r);
            });
            println!(
                "{{\"kind\": \"tick\", \"graph\": \"{name}\", \"vehicles\": {n}, \"predicted\": {n_pred}, \"tick_ms\": {:.2}, \"tick_no_alerts_ms\": {:.2}, \"resample_grid_ms\": {:.3}, \"inference_ms\": {:.2}, \"inference_after_idle_ms\": {:.2}, \"json_ms\": {:.2}, \"pipeline_ms\": {:.3}, \"pipeline_no_mixture_ms\": {:.3}, \"pipeline_no_alerts_ms\": {:.3}, \"pipeline_stages_ms\": {stages}, \"occupied_slots_per_vehicle\": {occ:.2}, \"tick_x_floor\": {:.2}, \"inference_x_floor\": {:.2}}}",
                t * 1e3,
                t_quiet * 1e3,
                t_grid * 1e3,
                t_infer * 1e3,
                t_infer_idle * 1e3,
                t_json * 1e3,
                t_pipeline * 1e3,
                t_pipeline_off * 1e3,
                t_pipeline_quiet * 1e3,
                t * 1e6 / n_pred as f64 / floor_us,
                t_infer * 1e6 / job.inputs.len() as f64 / floor_us,
            );
        }
    }
    Ok(())
}

/// What follows inference, stage by stage (`pipeline::serve` runs them in this order), as a JSON
/// object of milliseconds: each vehicle's experts and clamps, live scoring with the mixture's
/// choice, the alerts, the published tick.
fn pipeline_stages(
    iface: &deeptrack::model::Interface,
    job: &mut deeptrack::scene::TickJob,
    preds: &[Vec<deeptrack::model::Gaussian>],
    pl: &Pipeline,
    budget: f64,
) -> String {
    use deeptrack::pipeline::{candidates, publication};
    let dt = iface.dt_s;
    let t_candidates = median(budget, || {
        std::hint::black_box(candidates(iface, job, preds, pl));
    });
    let c = candidates(iface, job, preds, pl);
    let t_choose = median(budget, || {
        job.g += 1;
        std::hint::black_box(pl.choose(job, &c, dt));
    });
    let served = pl.choose(job, &c, dt);
    let t_alerts = median(budget, || {
        std::hint::black_box(pl.raise(job, &c, &served, dt));
    });
    let t_publication = median(budget, || {
        std::hint::black_box(publication(iface, job, &served, None, Vec::new()));
    });
    let (_, lesson) = deeptrack::pipeline::serve(iface, job, preds, pl);
    // after the tick: each run is the next tick, so every horizon finds its records
    let t_learn = median(budget, || {
        job.g += 1;
        pl.learn_holding(&mut deeptrack::sync::lock(&pl.quality), job, &lesson);
    });
    format!(
        "{{\"candidates\": {:.3}, \"choose\": {:.3}, \"alerts\": {:.3}, \"publication\": {:.3}, \"learn_after\": {:.3}}}",
        t_candidates * 1e3,
        t_choose * 1e3,
        t_alerts * 1e3,
        t_publication * 1e3,
        t_learn * 1e3
    )
}

/// The split tick and inference of this model and of `other` (another build's graphs, `--beside
/// PATH`), alternately on the same scenes: this machine's speed drifts by 2x within minutes, so only
/// a ratio measured side by side shows what a change of graph form buys.
fn tick_beside(
    m: &Model,
    other: &Model,
    other_path: &str,
    budget: f64,
    floor_us: f64,
) -> anyhow::Result<()> {
    let models = [m, other];
    for n in [50, 200, 500] {
        let (mut sc, g) = synth::loaded_scene(n, &m.iface);
        let cfg = deeptrack::config::Config::default();
        let pls = models.map(|x| Pipeline::new(&cfg, &x.iface, None, None));
        let mut next = 0;
        let (t, t_other) = median_pair(budget * 2.0, |which| {
            let mut job = sc.snapshot(g);
            job.g += next / 2;
            next += 1;
            let (r, lesson) = run_job(models[which], &job, &pls[which]).unwrap();
            std::hint::black_box(serde_json::to_string(&r).unwrap());
            pls[which].learn(&job, lesson);
        });
        let job = sc.snapshot(g);
        let (i, i_other) = median_pair(budget, |which| {
            std::hint::black_box(models[which].predict(&job.inputs).unwrap());
        });
        let per = |t: f64| t * 1e6 / job.inputs.len().max(1) as f64 / floor_us;
        println!(
            "{{\"kind\": \"tick_beside\", \"vehicles\": {n}, \"beside\": {}, \"tick_ms\": {:.2}, \"beside_tick_ms\": {:.2}, \"tick_ratio\": {:.3}, \"inference_ms\": {:.2}, \"beside_inference_ms\": {:.2}, \"inference_ratio\": {:.3}, \"inference_x_floor\": {:.2}, \"beside_inference_x_floor\": {:.2}}}",
            serde_json::to_string(other_path)?,
            t * 1e3,
            t_other * 1e3,
            t / t_other,
            i * 1e3,
            i_other * 1e3,
            i / i_other,
            per(i),
            per(i_other),
        );
    }
    Ok(())
}

/// Prints the floor line (multiply-adds per vehicle by graph and stage, the products measured on
/// this core) and returns the floor: microseconds a vehicle at the best throughput measured.
/// The multiply-adds of one row of each split graph, and the best rate measured (G/s).
struct Floor {
    rows: [f64; 3],
    gmacs: f64,
}

impl Floor {
    /// One vehicle: one row of each graph (its own history encoded twice, as ego and as a
    /// neighbour: a scene-level model encodes each vehicle once as a neighbour) and one head row.
    fn per_vehicle_us(&self) -> f64 {
        self.batch_us(1.0)
    }

    /// One vehicle of a batch that runs `nbr_rows` neighbour rows a vehicle.
    fn batch_us(&self, nbr_rows: f64) -> f64 {
        let [ego, nbr, head] = self.rows;
        (ego + nbr_rows * nbr + head) / (self.gmacs * 1e9) * 1e6
    }
}

fn print_floor(model: &std::path::Path, budget: f64) -> anyhow::Result<Floor> {
    let stem = model.with_extension("");
    let mut graphs = Vec::new();
    let mut rows = [0.0; 3];
    for (part, row) in ["ego_encoder", "nbr_encoder", "head"].iter().zip(&mut rows) {
        let stages = floor::macs_per_row(&std::path::PathBuf::from(format!(
            "{}.{part}.onnx",
            stem.display()
        )))?;
        let sum: f64 = stages.values().sum();
        *row = sum;
        let list: Vec<String> = stages
            .iter()
            .map(|(k, v)| format!("\"{k}\": {v:.0}"))
            .collect();
        graphs.push(format!(
            "\"{part}\": {{\"total\": {sum:.0}, {}}}",
            list.join(", ")
        ));
    }
    let measured = floor::throughputs(budget)?;
    let best = measured.iter().map(|t| t.gmacs).fold(0.0, f64::max);
    let list: Vec<String> = measured
        .iter()
        .map(|t| {
            format!(
                "{{\"engine\": \"{}\", \"m\": {}, \"k\": {}, \"n\": {}, \"gmacs\": {:.2}}}",
                t.engine, t.m, t.k, t.n, t.gmacs
            )
        })
        .collect();
    let floor = Floor { rows, gmacs: best };
    let (total, floor_us) = (rows.iter().sum::<f64>(), floor.per_vehicle_us());
    println!(
        "{{\"kind\": \"floor\", \"macs_per_vehicle\": {total:.0}, \"graphs\": {{{}}}, \"products\": [{}], \"best_gmacs\": {best:.2}, \"floor_us_per_vehicle\": {floor_us:.2}}}",
        graphs.join(", "),
        list.join(", ")
    );
    Ok(floor)
}
