//! A/B timing of graph forms, interleaved: this machine's speed drifts by 2x within minutes, so two
//! forms timed one after the other in separate runs (`time_graph`) cannot show a 10 % difference.
//! Here every form runs a short burst in turn, for many rounds, and each round's time is divided by
//! the first form's time of the same round: the median of those ratios is what a drift cannot move.
//!   cargo run --release --example ab_graphs -- 64 models/deeptrack.head.onnx /tmp/head_b.onnx
//! A form may be `PATH@b=8` (its own batch size; the ratios are per row) or `PATH@skip=Pass1,Pass2`:
//! optimized without those declutter passes (named as their Debug form begins, as `TRACT_SKIP` in
//! `time_graph`). Inputs as in `time_graph`.

use std::time::Instant;

use anyhow::Context;
use tract_onnx::prelude::*;

#[path = "common/floor.rs"]
mod floor;
#[path = "common/measure.rs"]
mod measure;

type Plan = Arc<TypedRunnableModel>;

fn plan(spec: &str, batch: usize) -> anyhow::Result<(Plan, TVec<TValue>, usize)> {
    let (spec, batch) = match spec.split_once("@b=") {
        Some((s, b)) => (s, b.parse()?),
        None => (spec, batch),
    };
    let (path, skip) = match spec.split_once("@skip=") {
        Some((p, s)) => (p, Some(s)),
        None => (spec, None),
    };
    let proto = tract_onnx::onnx().proto_model_for_path(path)?;
    let (m, inputs) = floor::fixed_batch(&proto, batch)?;
    let plan = match skip {
        Some(skip) => floor::optimized_skipping(m, skip)?,
        None => m.into_optimized()?.into_runnable()?,
    };
    Ok((plan, inputs, batch))
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let batch: usize = args
        .get(1)
        .context("usage: ab_graphs BATCH FORM FORM ...")?
        .parse()?;
    let forms: Vec<&String> = args[2..].iter().collect();
    anyhow::ensure!(forms.len() >= 2, "give at least two forms");
    let plans = forms
        .iter()
        .map(|f| plan(f, batch))
        .collect::<anyhow::Result<Vec<_>>>()?;
    // seconds per row of a burst of n runs
    let burst = |(p, i, b): &(Plan, TVec<TValue>, usize), n: usize| -> anyhow::Result<f64> {
        let t = Instant::now();
        for _ in 0..n {
            p.run(i.clone())?;
        }
        Ok(t.elapsed().as_secs_f64() / (n * b) as f64)
    };
    // bursts of about 20 ms each
    let runs = plans
        .iter()
        .map(|p| Ok(((0.02 / (burst(p, 3)? * p.2 as f64)).ceil() as usize).max(1)))
        .collect::<anyhow::Result<Vec<usize>>>()?;
    let rounds = 60;
    let mut times = vec![Vec::with_capacity(rounds); plans.len()];
    for _ in 0..rounds {
        for (k, p) in plans.iter().enumerate() {
            times[k].push(burst(p, runs[k])?);
        }
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    for (k, f) in forms.iter().enumerate() {
        let ratio = median(times[k].iter().zip(&times[0]).map(|(t, a)| t / a).collect());
        let t = median(times[k].clone());
        println!(
            "{f} B={} {:.2} us per row, {ratio:.3}x the first per row (median of {rounds} rounds)",
            plans[k].2,
            t * 1e6
        );
    }
    Ok(())
}
