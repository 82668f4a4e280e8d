//! Times one ONNX graph in tract with every input's batch dimension fixed:
//!   cargo run --release --example time_graph -- models/deeptrack.nbr_encoder.onnx 1,64,256 [--json]
//! Used to compare graph forms and engines (docs/benchmarks.md). The inputs are deterministic,
//! element k of each input being ((k * 7919) % 1000) / 500 - 1, so that `deeptrack_train.bench` can
//! time onnxruntime on the very same ones; prints microseconds per run and per row.
//! `TRACT_MODE=declutter` times the decluttered, unoptimized plan instead (to see what tract's
//! optimizer buys on a graph form); `TRACT_SKIP=PushSliceUp,ConcatThenEinsum` optimizes without
//! those declutter passes (named as their Debug form begins). `--profile` also prints, per batch, where a run's time goes:
//! each operator kind's share (summed over its nodes, per row) and the costliest nodes, timed node
//! by node through tract's own evaluation hook (what the `tract` CLI's profiler does).
//! `--engine daemon` also times the graph as the daemon serves it, alternately with tract on the
//! same inputs: a split graph in Rust where the model loads the Rust parts
//! (`Model::run_split_graph`); the dense graph copied alone into a temporary folder, so that the
//! daemon reads its Rust parts from it, and predicted from the same inputs (each slot whose mask is
//! not zero is occupied: nearly all 39 with these inputs, the work the dense graph does).

use std::time::Instant;

use anyhow::Context;
use deeptrack::model::SplitGraph;
use tract_onnx::prelude::*;

#[path = "common/floor.rs"]
mod floor;
#[path = "common/measure.rs"]
mod measure;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let path = args
        .get(1)
        .context("usage: time_graph MODEL.onnx BATCHES")?;
    let batches: Vec<usize> = args
        .get(2)
        .map(String::as_str)
        .unwrap_or("1,64,256")
        .split(',')
        .map(str::parse)
        .collect::<Result<_, _>>()?;
    let json = args.iter().any(|a| a == "--json");
    let daemon = match args.iter().position(|a| a == "--engine") {
        Some(i) if args.get(i + 1).map(String::as_str) == Some("daemon") => {
            Some(Daemon::load(path, &batches)?)
        }
        Some(_) => anyhow::bail!("--engine takes daemon"),
        None => None,
    };
    let proto = tract_onnx::onnx().proto_model_for_path(path)?;
    for b in batches {
        let (m, inputs) = floor::fixed_batch(&proto, b)?;
        let plan = if std::env::var("TRACT_MODE").as_deref() == Ok("declutter") {
            m.into_typed()?.into_decluttered()?.into_runnable()?
        } else if let Ok(skip) = std::env::var("TRACT_SKIP") {
            floor::optimized_skipping(m, &skip)?
        } else {
            m.into_optimized()?.into_runnable()?
        };
        let med = measure::median(1.5, || {
            plan.run(inputs.clone()).unwrap();
        }) * 1e6;
        if args.iter().any(|a| a == "--profile") {
            profile(&plan, &inputs, b)?;
        }
        print_time(json, path, "tract", b, med);
        if let Some(d) = &daemon {
            let owned: Vec<Vec<f32>> = inputs
                .iter()
                .map(|t| Ok(t.try_as_plain_ram()?.as_slice::<f32>()?.to_vec()))
                .collect::<anyhow::Result<_>>()?;
            let flat: Vec<&[f32]> = owned.iter().map(Vec::as_slice).collect();
            let dense_inputs = match d.graph {
                Some(_) => Vec::new(),
                None => model_inputs(&d.model.iface, &flat, b)?,
            };
            // tract and the daemon's engine alternately, so that both see the same machine: the
            // ratio comes from this pair, tract's printed time from its run alone above (two
            // models alternating share the caches, docs/benchmarks.md)
            let (t_tract, t_daemon) = measure::median_pair(1.5, |which| {
                match (which, &d.graph) {
                    (0, _) => drop(plan.run(inputs.clone()).unwrap()),
                    (_, Some(g)) => drop(d.model.run_split_graph(*g, &flat, b).unwrap()),
                    (_, None) => drop(d.model.predict(&dense_inputs).unwrap()),
                };
            });
            print_time(json, path, d.engine, b, t_daemon * 1e6);
            if !json {
                println!(
                    "  daemon / tract in the same run: {:.3}",
                    t_daemon / t_tract
                );
            }
        }
    }
    Ok(())
}

fn print_time(json: bool, path: &str, engine: &str, b: usize, us: f64) {
    if json {
        println!(
            "{{\"kind\": \"graph\", \"graph\": \"{path}\", \"engine\": \"{engine}\", \"batch\": {b}, \"us_per_run\": {us:.1}}}"
        );
    } else {
        println!(
            "{path} B={b:4} {engine:<24} {us:9.1} us  per-row {:8.2} us",
            us / b as f64
        );
    }
}

/// `--engine daemon`: the graph run as the daemon serves it (the Rust encoders, interaction and
/// decoder where the model loaded them, else tract), on the same inputs.
struct Daemon {
    model: deeptrack::model::Model,
    /// The split graph timed, or `None`: the dense graph.
    graph: Option<SplitGraph>,
    engine: &'static str,
}

impl Daemon {
    fn load(path: &str, batches: &[usize]) -> anyhow::Result<Daemon> {
        let file = std::path::Path::new(path);
        let Some((graph, dense)) = SplitGraph::of_file(file) else {
            // the dense graph without its split graphs, as a model shipped alone is served
            let dir = tempfile::tempdir()?;
            let alone = dir.path().join("deeptrack.onnx");
            std::fs::copy(file, &alone)?;
            let model = deeptrack::model::Model::load(&alone, batches)?;
            let engine =
                match model.is_split() && model.encoders_in_rust() && model.interaction_in_rust() {
                    true => "daemon (rust)",
                    false => "daemon (tract)",
                };
            return Ok(Daemon {
                model,
                graph: None,
                engine,
            });
        };
        let model = deeptrack::model::Model::load(&dense, batches)?;
        let engine = match graph {
            SplitGraph::Head if model.interaction_in_rust() => "daemon (rust)",
            SplitGraph::Head if model.decoder_in_rust() => "daemon (tract, rust decoder)",
            SplitGraph::Head => "daemon (tract)",
            _ if model.encoders_in_rust() => "daemon (rust)",
            _ => "daemon (tract)",
        };
        Ok(Daemon {
            model,
            graph: Some(graph),
            engine,
        })
    }
}

/// The dense graph's inputs (`ego_hist`, `nbr_hist`, `nbr_mask`, flat) as the daemon's model inputs:
/// a slot is occupied where its mask is not zero.
fn model_inputs(
    iface: &deeptrack::model::Interface,
    flat: &[&[f32]],
    rows: usize,
) -> anyhow::Result<Vec<deeptrack::model::ModelInput>> {
    let (h, s) = (iface.hist_len, iface.n_slots());
    anyhow::ensure!(
        flat.len() == 3
            && flat[0].len() == rows * h * 2
            && flat[1].len() == rows * s * h * 2
            && flat[2].len() == rows * s,
        "the dense graph's inputs for {rows} rows"
    );
    let hist = |v: &[f32]| -> Vec<[f32; 2]> { v.chunks(2).map(|p| [p[0], p[1]]).collect() };
    Ok((0..rows)
        .map(|r| {
            let mut m = deeptrack::model::ModelInput::empty(iface);
            m.ego = hist(&flat[0][r * h * 2..(r + 1) * h * 2]);
            for k in 0..s {
                let mask = flat[2][r * s + k];
                if mask != 0.0 {
                    let at = (r * s + k) * h * 2;
                    m.nbr[k] = hist(&flat[1][at..at + h * 2]);
                    m.mask[k] = mask;
                }
            }
            m
        })
        .collect())
}

/// Per-node time of `plan` on `inputs`: the median of repeated runs for each node, summed by
/// operator kind, printed per row of the batch with the ten costliest nodes.
fn profile(plan: &Arc<TypedSimplePlan>, inputs: &TVec<TValue>, batch: usize) -> anyhow::Result<()> {
    let mut state = tract_onnx::tract_core::plan::SimpleState::new(plan)?;
    let mut per_node: Vec<Vec<f64>> = vec![Vec::new(); plan.model().nodes().len()];
    for _ in 0..200 {
        state.run_plan_with_eval(inputs.clone(), |ctx, op_state, node, input| {
            let t = Instant::now();
            let out = tract_onnx::tract_core::plan::eval(ctx, op_state, node, input);
            per_node[node.id].push(t.elapsed().as_secs_f64());
            out
        })?;
    }
    let mut nodes: Vec<(f64, usize)> = per_node
        .iter_mut()
        .enumerate()
        .filter(|(_, t)| !t.is_empty())
        .map(|(id, t)| {
            t.sort_by(f64::total_cmp);
            (t[t.len() / 2] * 1e6, id)
        })
        .collect();
    let total: f64 = nodes.iter().map(|n| n.0).sum();
    let mut by_op: std::collections::BTreeMap<String, (f64, usize)> = Default::default();
    for &(us, id) in &nodes {
        let e = by_op
            .entry(plan.model().node(id).op().name().to_string())
            .or_default();
        e.0 += us;
        e.1 += 1;
    }
    let mut ops: Vec<_> = by_op.into_iter().collect();
    ops.sort_by(|a, b| b.1 .0.total_cmp(&a.1 .0));
    println!(
        "  B={batch}: {:.1} us per run summed over {} nodes",
        total,
        nodes.len()
    );
    for (name, (us, n)) in &ops {
        println!(
            "    {name:<24} {n:4} nodes {:9.2} us per row {:5.1} %",
            us / batch as f64,
            100.0 * us / total
        );
    }
    nodes.sort_by(|a, b| b.0.total_cmp(&a.0));
    let shown = if std::env::var("PROFILE_ALL").is_ok() {
        nodes.len()
    } else {
        10
    };
    for &(us, id) in nodes.iter().take(shown) {
        let node = plan.model().node(id);
        println!("    {us:9.1} us  #{id} {} {}", node.name, node.op().name());
    }
    Ok(())
}
