#![allow(dead_code)] // each example uses what it needs
//! The floor an engine is measured against (issue 23): how many multiply-adds the model's graphs ask
//! per vehicle, counted from the graphs themselves, and how many multiply-adds a second this core
//! runs in one thread, measured in the same run. Shared by `bench_infer` (the ratios) and
//! `time_graph` and `ab_graphs` (fixed-batch graphs and inputs, plans without some passes).
//!
//! The count is tract's own cost model (`TypedOp::cost`, `Cost::FMA`) over the products and
//! convolutions of the decluttered graph (`EinSum`, `Conv`): the serving forms as exported, so a
//! product with structural zeros (the first layer's Toeplitz matrix) counts in full. Element-wise
//! work (activations, gates, the additions between products) is left out: the floor is what the
//! matrix units must do at least, and everything else counts against the engine.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::Cost;

/// The shape of each input of an ONNX graph, its symbolic dimensions (the batch) set to `batch`.
pub fn input_shapes(
    proto: &tract_onnx::pb::ModelProto,
    batch: usize,
) -> anyhow::Result<Vec<Vec<usize>>> {
    use tract_onnx::pb::tensor_shape_proto::dimension::Value;
    use tract_onnx::pb::type_proto::Value as Type;
    let graph = proto.graph.as_ref().context("the file has no graph")?;
    graph
        .input
        .iter()
        .enumerate()
        .map(
            |(i, inp)| match inp.r#type.as_ref().and_then(|t| t.value.as_ref()) {
                Some(Type::TensorType(t)) => Ok(t
                    .shape
                    .as_ref()
                    .context("an input without a shape")?
                    .dim
                    .iter()
                    .map(|d| match &d.value {
                        Some(Value::DimValue(v)) => *v as usize,
                        _ => batch,
                    })
                    .collect()),
                _ => anyhow::bail!("input {i} is not a tensor"),
            },
        )
        .collect()
}

/// The graph at `path` with every input's batch fixed to `batch`, typed and decluttered.
fn decluttered(path: &Path, batch: usize) -> anyhow::Result<TypedModel> {
    let proto = tract_onnx::onnx().proto_model_for_path(path)?;
    let mut m = tract_onnx::onnx()
        .with_ignore_value_info(true)
        .model_for_proto_model(&proto)?;
    for (i, shape) in input_shapes(&proto, batch)?.into_iter().enumerate() {
        m = m.with_input_fact(i, f32::fact(&shape).into())?;
    }
    m.into_typed()?.into_decluttered()
}

/// Multiply-adds per row of one graph, by stage: the first segment of the node names the exporter
/// writes (`/inter/...` is the interaction, `/h1/...` an encoder block); products outside a named
/// module are the graph's own (`(top)`: the decoder's steps in the head, the first layer in an
/// encoder).
pub fn macs_per_row(path: &Path) -> anyhow::Result<BTreeMap<String, f64>> {
    const BATCH: usize = 64;
    let m = decluttered(path, BATCH)?;
    let mut stages = BTreeMap::new();
    for node in m.nodes() {
        let kind = node.op.name();
        if !(kind == "EinSum" || kind == "Conv") {
            continue;
        }
        let facts = m.node_input_facts(node.id)?;
        let fma: f64 = node
            .op
            .cost(&facts)?
            .iter()
            .filter(|(c, _)| matches!(c, Cost::FMA(_)))
            .map(|(_, n)| n.to_i64().map(|n| n as f64).map_err(anyhow::Error::from))
            .sum::<anyhow::Result<f64>>()?;
        let stage = match node.name.trim_start_matches('/').split_once('/') {
            Some((first, _)) => first.to_string(),
            None => "(top)".to_string(),
        };
        *stages.entry(stage).or_insert(0.0) += fma / BATCH as f64;
    }
    Ok(stages)
}

/// One single-thread f32 product measured: `[m, k] x [k, n]`, multiply-adds per second.
pub struct Throughput {
    pub engine: &'static str,
    pub m: usize,
    pub k: usize,
    pub n: usize,
    pub gmacs: f64,
}

/// The graph with every input's batch fixed to `batch`, and the deterministic inputs of that shape
/// (`filled`, seed 0): what `time_graph` and `ab_graphs` time.
pub fn fixed_batch(
    proto: &tract_onnx::pb::ModelProto,
    batch: usize,
) -> anyhow::Result<(InferenceModel, TVec<TValue>)> {
    let mut m = tract_onnx::onnx()
        .with_ignore_value_info(true)
        .model_for_proto_model(proto)?;
    let mut inputs = TVec::new();
    for (i, dims) in input_shapes(proto, batch)?.into_iter().enumerate() {
        m = m.with_input_fact(i, f32::fact(&dims).into())?;
        let n: usize = dims.iter().product();
        inputs.push(Tensor::from_shape(&dims, &filled(n, 0))?.into_tvalue());
    }
    Ok((m, inputs))
}

/// The plan optimized as tract optimizes it, without the declutter passes whose Debug form begins
/// with one of the comma-separated names of `skip` (to see what a pass does to a graph form).
pub fn optimized_skipping(
    m: InferenceModel,
    skip: &str,
) -> anyhow::Result<Arc<TypedRunnableModel>> {
    let mut t = m.into_typed()?;
    let mut opt = tract_onnx::tract_core::optim::Optimizer::declutter();
    opt.passes
        .retain(|p| !skip.split(',').any(|s| format!("{p:?}").starts_with(s)));
    opt.session().optimize(&mut t)?;
    t.optimize()?;
    t.into_runnable()
}

/// `len` deterministic floats in [-1, 1): element k is (((k + seed) * 7919) % 1000) / 500 - 1 (with
/// seed 0, the inputs `deeptrack_train.bench` regenerates for `time_graph`).
pub fn filled(len: usize, seed: usize) -> Vec<f32> {
    (0..len)
        .map(|i| (((i + seed) * 7919) % 1000) as f32 / 500.0 - 1.0)
        .collect()
}

/// tract's own kernels: a graph of one product with a constant right-hand side (the form of every
/// product in the shipped graphs), optimized as the daemon optimizes its plans.
fn tract_product(m: usize, k: usize, n: usize, budget: f64) -> anyhow::Result<f64> {
    let mut g = TypedModel::default();
    let a = g.add_source("a", f32::fact([m, k]))?;
    let w = g.add_const("w", Tensor::from_shape(&[k, n], &filled(k * n, 1))?)?;
    let op = EinSum::new("mk,kn->mn".parse()?, f32::datum_type());
    let out = g.wire_node("product", op, &[a, w])?;
    g.select_output_outlets(&out)?;
    let plan = g.into_optimized()?.into_runnable()?;
    let input: TVec<TValue> = tvec![Tensor::from_shape(&[m, k], &filled(m * k, 2))?.into_tvalue()];
    let t = super::measure::median(budget, || {
        std::hint::black_box(plan.run(input.clone()).unwrap());
    });
    Ok((m * k * n) as f64 / t / 1e9)
}

/// The reference: `matrixmultiply`'s sgemm (the BLAS-like kernels ndarray uses, with run-time
/// AVX/FMA dispatch), on the same shapes.
fn reference_product(m: usize, k: usize, n: usize, budget: f64) -> f64 {
    let (a, b) = (filled(m * k, 2), filled(k * n, 1));
    let mut c = vec![0.0f32; m * n];
    let t = super::measure::median(budget, || {
        // SAFETY: a, b and c are m*k, k*n and m*n floats, row-major with the strides given.
        unsafe {
            matrixmultiply::sgemm(
                m,
                k,
                n,
                1.0,
                a.as_ptr(),
                k as isize,
                1,
                b.as_ptr(),
                n as isize,
                1,
                0.0,
                c.as_mut_ptr(),
                n as isize,
                1,
            )
        }
        std::hint::black_box(&c);
    });
    (m * k * n) as f64 / t / 1e9
}

/// The shapes measured: the decoder's recurrent product at batch 64 (the head's largest share), the
/// interaction's first convolution as a product, and a large square product (what the core can do
/// when the kernels are not starved).
pub const SHAPES: &[(usize, usize, usize)] = &[(64, 64, 256), (704, 594, 16), (512, 512, 512)];

pub fn throughputs(budget: f64) -> anyhow::Result<Vec<Throughput>> {
    let mut out = Vec::new();
    for &(m, k, n) in SHAPES {
        for engine in ["tract", "matrixmultiply"] {
            let gmacs = match engine {
                "tract" => tract_product(m, k, n, budget)?,
                _ => reference_product(m, k, n, budget),
            };
            out.push(Throughput {
                engine,
                m,
                k,
                n,
                gmacs,
            });
        }
    }
    Ok(out)
}
