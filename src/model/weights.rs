//! What the Rust parts of the model read from a graph, and the one product they run.
//!
//! The decoder (`decoder.rs`) and the encoders (`encoder.rs`) run a split graph's function outside
//! tract from the graph's own initializers, read here by name; their numbers never come from
//! anywhere but the shipped file: a split graph or, when only it is shipped, the dense graph
//! ([`Scope`]). `sgemm_acc` is the checked wrapper of `matrixmultiply`'s sgemm
//! (the reference the floor bench measures) that both use.
use anyhow::{bail, ensure, Context, Result};
use tract_onnx::pb::{ModelProto, NodeProto, TensorProto};

/// One part's names in a graph. A split graph's initializers are its own (`prefix` ""); the dense
/// graph holds all three parts' under the export's module names (`ego.`, `nbr.`, `head.`), so the
/// Rust parts can be read from either file.
/// The exporter stores a constant that two parts share (the encoders' velocity kernel `kin_w`)
/// once, under the first part's name: `shared` is where to look for a name this part lacks.
#[derive(Clone, Copy)]
pub struct Scope<'a> {
    pub proto: &'a ModelProto,
    pub prefix: &'a str,
    pub shared: Option<&'a str>,
}

impl<'a> Scope<'a> {
    /// A split graph's own initializers.
    pub fn whole(proto: &'a ModelProto) -> Scope<'a> {
        Scope {
            proto,
            prefix: "",
            shared: None,
        }
    }

    /// The full name of this part's `name`.
    pub fn name(&self, name: &str) -> String {
        format!("{}{name}", self.prefix)
    }

    /// The graph's nodes (of every part).
    pub fn nodes(&self) -> Result<&'a [NodeProto]> {
        let graph = self
            .proto
            .graph
            .as_ref()
            .context("ONNX model without a graph")?;
        Ok(&graph.node)
    }

    /// A float initializer of this part by name, with its dims.
    pub fn initializer(&self, name: &str) -> Result<Option<(Vec<usize>, Vec<f32>)>> {
        let graph = self
            .proto
            .graph
            .as_ref()
            .context("ONNX model without a graph")?;
        let find = |prefix: &str| {
            let full = format!("{prefix}{name}");
            graph.initializer.iter().find(|t| t.name == full)
        };
        let Some(t) = find(self.prefix).or_else(|| self.shared.and_then(find)) else {
            return Ok(None);
        };
        Ok(Some((
            t.dims.iter().map(|&d| d as usize).collect(),
            floats(t)?,
        )))
    }

    /// The initializer `name` with exactly the dims `dims`.
    pub fn weight(&self, name: &str, dims: &[usize]) -> Result<Vec<f32>> {
        match self.initializer(name)? {
            Some((d, v)) if d == dims && v.len() == dims.iter().product::<usize>() => Ok(v),
            Some((d, _)) => bail!(
                "initializer {} has dims {d:?}, expected {dims:?}",
                self.name(name)
            ),
            None => bail!("the graph lacks the initializer {}", self.name(name)),
        }
    }

    /// The integer attribute `attr` of the only node of type `op` that takes this part's input
    /// `input`, or `default` when that node does not set it (ONNX defaults, e.g. a convolution's
    /// dilation 1).
    pub fn node_int_attr(
        &self,
        op: &str,
        input: &str,
        attr: &str,
        default: i64,
    ) -> Result<Vec<i64>> {
        let full = self.name(input);
        let nodes: Vec<_> = self
            .nodes()?
            .iter()
            .filter(|n| n.op_type == op && n.input.contains(&full))
            .collect();
        ensure!(
            nodes.len() == 1,
            "{} {op} nodes take {full}, expected one",
            nodes.len()
        );
        Ok(nodes[0]
            .attribute
            .iter()
            .find(|a| a.name == attr)
            .map(|a| a.ints.clone())
            .unwrap_or_else(|| vec![default]))
    }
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
