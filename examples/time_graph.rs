//! Times one ONNX graph in tract with every input's batch dimension fixed:
//!   cargo run --release --example time_graph -- models/deeptrack.nbr_encoder.onnx 1,64,256 [--json]
//! Used to compare graph forms and engines (docs/benchmarks.md). The inputs are deterministic,
//! element k of each input being ((k * 7919) % 1000) / 500 - 1, so that `deeptrack_train.bench` can
//! time onnxruntime on the very same ones; prints microseconds per run and per row.
//! `TRACT_MODE=declutter` times the decluttered, unoptimized plan instead (to see what tract's
//! optimizer buys on a graph form).

use std::time::Instant;

use anyhow::Context;
use tract_onnx::prelude::*;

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
    let proto = tract_onnx::onnx().proto_model_for_path(path)?;
    for b in batches {
        let onnx = tract_onnx::onnx().with_ignore_value_info(true);
        let mut m = onnx.model_for_proto_model(&proto)?;
        let mut inputs = TVec::new();
        for (i, inp) in proto.graph.as_ref().unwrap().input.iter().enumerate() {
            let dims: Vec<usize> = match &inp.r#type.as_ref().unwrap().value {
                Some(tract_onnx::pb::type_proto::Value::TensorType(t)) => t
                    .shape
                    .as_ref()
                    .unwrap()
                    .dim
                    .iter()
                    .map(|d| match &d.value {
                        Some(tract_onnx::pb::tensor_shape_proto::dimension::Value::DimValue(v)) => {
                            *v as usize
                        }
                        _ => b,
                    })
                    .collect(),
                _ => anyhow::bail!("input {i} is not a tensor"),
            };
            m = m.with_input_fact(i, f32::fact(&dims).into())?;
            let n: usize = dims.iter().product();
            let data: Vec<f32> = (0..n)
                .map(|k| ((k * 7919) % 1000) as f32 / 500.0 - 1.0)
                .collect();
            inputs.push(Tensor::from_shape(&dims, &data)?.into_tvalue());
        }
        let plan = if std::env::var("TRACT_MODE").as_deref() == Ok("declutter") {
            m.into_typed()?.into_decluttered()?.into_runnable()?
        } else {
            m.into_optimized()?.into_runnable()?
        };
        plan.run(inputs.clone())?;
        let mut times = Vec::new();
        let start = Instant::now();
        while times.len() < 5 || (start.elapsed().as_secs_f64() < 1.5 && times.len() < 300) {
            let t = Instant::now();
            plan.run(inputs.clone())?;
            times.push(t.elapsed().as_secs_f64());
        }
        times.sort_by(f64::total_cmp);
        let med = times[times.len() / 2] * 1e6;
        if args.iter().any(|a| a == "--json") {
            println!(
                "{{\"kind\": \"graph\", \"graph\": \"{path}\", \"batch\": {b}, \"us_per_run\": {med:.1}}}"
            );
        } else {
            println!(
                "{path} B={b:4} tract {med:9.1} us  per-row {:8.2} us",
                med / b as f64
            );
        }
    }
    Ok(())
}
