//! What the Rust parts of the model read from a graph, and the one product they run.
//!
//! The decoder (`decoder.rs`) and the encoders (`encoder.rs`) run a split graph's function outside
//! tract from the graph's own initializers, read here by name; their numbers never come from
//! anywhere but the shipped file. `sgemm_acc` is the checked wrapper of `matrixmultiply`'s sgemm
//! (the reference the floor bench measures) that both use.
use anyhow::{bail, ensure, Context, Result};
use tract_onnx::pb::{ModelProto, TensorProto};

/// A float initializer of the graph by name, with its dims.
pub fn initializer(proto: &ModelProto, name: &str) -> Result<Option<(Vec<usize>, Vec<f32>)>> {
    let graph = proto.graph.as_ref().context("ONNX model without a graph")?;
    let Some(t) = graph.initializer.iter().find(|t| t.name == name) else {
        return Ok(None);
    };
    Ok(Some((
        t.dims.iter().map(|&d| d as usize).collect(),
        floats(t)?,
    )))
}

fn floats(t: &TensorProto) -> Result<Vec<f32>> {
    ensure!(t.data_type == 1, "initializer {} is not float32", t.name);
    if !t.float_data.is_empty() {
        return Ok(t.float_data.clone());
    }
    ensure!(
        t.raw_data.len().is_multiple_of(4),
        "initializer {}: bad raw data",
        t.name
    );
    Ok(t.raw_data
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect())
}

/// The initializer `name` with exactly the dims `dims`.
pub fn weight(proto: &ModelProto, name: &str, dims: &[usize]) -> Result<Vec<f32>> {
    match initializer(proto, name)? {
        Some((d, v)) if d == dims && v.len() == dims.iter().product::<usize>() => Ok(v),
        Some((d, _)) => bail!("initializer {name} has dims {d:?}, expected {dims:?}"),
        None => bail!("the graph lacks the initializer {name}"),
    }
}

/// The integer attribute `attr` of the only node of type `op` that takes the input `input`, or
/// `default` when that node does not set it (ONNX defaults, e.g. a convolution's dilation 1).
pub fn node_int_attr(
    proto: &ModelProto,
    op: &str,
    input: &str,
    attr: &str,
    default: i64,
) -> Result<Vec<i64>> {
    let graph = proto.graph.as_ref().context("ONNX model without a graph")?;
    let nodes: Vec<_> = graph
        .node
        .iter()
        .filter(|n| n.op_type == op && n.input.iter().any(|i| i == input))
        .collect();
    ensure!(
        nodes.len() == 1,
        "{} {op} nodes take {input}, expected one",
        nodes.len()
    );
    Ok(nodes[0]
        .attribute
        .iter()
        .find(|a| a.name == attr)
        .map(|a| a.ints.clone())
        .unwrap_or_else(|| vec![default]))
}

/// `c += a b` for row-major `a` [m, k] (row stride `rsa`; rows may overlap, `a` is only read), `b`
/// [k, n] (contiguous) and `c` [m, n] (row stride `rsc`, rows apart), checked to fit.
pub fn sgemm_acc(
    (m, k, n): (usize, usize, usize),
    (a, rsa): (&[f32], usize),
    b: &[f32],
    (c, rsc): (&mut [f32], usize),
) {
    assert!(m > 0 && rsa > 0 && a.len() >= (m - 1) * rsa + k);
    assert!(b.len() >= k * n && rsc >= n && c.len() >= (m - 1) * rsc + n);
    // SAFETY: the asserts keep every element sgemm reads or writes inside a, b and c.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            rsa as isize,
            1,
            b.as_ptr(),
            n as isize,
            1,
            1.0,
            c.as_mut_ptr(),
            rsc as isize,
            1,
        )
    }
}
