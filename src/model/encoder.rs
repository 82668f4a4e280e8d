//! The TCN encoders (ego and neighbour), run here instead of in tract.
//!
//! Why: an encoder row is 16 time steps of small products (K and N of 16 to 64) between element-wise
//! passes, and tract runs each product, bias, activation, pad, transpose and slice as its own node
//! over the whole batch. At batch 64 tract ran the shipped encoders at about 7 G multiply-adds a
//! second, a ninth of what this core's sgemm does (`docs/benchmarks.md`), and a tick spends more of
//! its inference in the two encoders than in the head. Here the rows are encoded in small chunks
//! whose activations stay in the core's cache, each product is one `matrixmultiply` sgemm, and a
//! block's first pointwise convolution and its residual projection are one product.
//!
//! The graph stays the contract, as for the decoder: the weights are the encoder graph's
//! initializers, read by name (the buffer names of `FastEncoder` in `training/deeptrack_train/
//! fast.py`), the depthwise dilations are read from the graph's `Conv` nodes, and `Model::load`
//! checks this encoder against tract running the whole graph on probe histories before serving
//! with it. A graph of another form (no `graph_form = fast`, an activation other than ReLU, standard
//! convolutions in the blocks) is left to tract.
use anyhow::{ensure, Result};
use tract_onnx::tract_core::tract_linalg::element_wise::ElementWise;
use tract_onnx::tract_core::tract_linalg::routines::Func;

use super::weights::{sgemm_acc, Scope};

/// Histories encoded together: 16 rows are 256 time steps, whose activations (the widest is
/// [256, 128] floats, 128 KiB) stay within the core's L2 cache. Chunks of 8, 16, 32 and 64 rows
/// timed alike in `bench_infer` (within this machine's spread).
const CHUNK: usize = 16;

/// A TCN block: pointwise -> depthwise (dilated, causal) -> pointwise, plus the residual, each
/// followed by ReLU as in `FastBlock` (BatchNorm folded into the weights by the export).
struct Block {
    cin: usize,
    c: usize,
    /// `[cin, 2c]`: the first pointwise convolution's weights beside the residual projection's (the
    /// identity when the graph has none), so one product computes both.
    in_w: Vec<f32>,
    /// `[2c]`: the first pointwise bias, then the residual bias plus the second pointwise bias
    /// (both are added to the same sum).
    in_b: Vec<f32>,
    /// Depthwise taps `[k, c]` (tap-major, so a tap is a contiguous row), bias `[c]`, dilation.
    dw_w: Vec<f32>,
    dw_b: Vec<f32>,
    k: usize,
    d: usize,
    /// The second pointwise convolution `[c, c]`.
    pw2_w: Vec<f32>,
}

/// The additive temporal attention over the last block's steps.
struct Attention {
    /// `[c, c]` each: the steps' projection and its bias, the last step's projection, and the
    /// score vector `[c]`.
    w: Vec<f32>,
    b: Vec<f32>,
    u: Vec<f32>,
    v: Vec<f32>,
}

/// The weights of one encoder graph, laid out for chunks of rows.
pub struct Encoder {
    /// History steps (16).
    steps: usize,
    /// First layer: the causal convolution as its Toeplitz matrix `[steps*2, steps*c0]` (velocity
    /// channels and input scaling folded in by the export) and its bias `[steps*c0]`.
    h0_m: Vec<f32>,
    h0_b: Vec<f32>,
    c0: usize,
    blocks: [Block; 2],
    attention: Option<Attention>,
    /// Kinematic prior: the weights of the last points whose sum is the velocity carried in the
    /// encoding's last two channels.
    kin_w: Option<Vec<f32>>,
    tanh: Box<dyn ElementWise<f32>>,
}

/// Per-chunk buffers, allocated once a call.
struct Scratch {
    a0: Vec<f32>,
    wide: Vec<f32>,
    dw: Vec<f32>,
    h1: Vec<f32>,
    h2: Vec<f32>,
    z: Vec<f32>,
}

/// The graph's declared activation (`model_config.activation`), ReLU when it says none.
fn activation(md: &std::collections::HashMap<String, String>) -> String {
    md.get("model_config")
        .and_then(|s| serde_json::from_str::<serde_json::Value>(s).ok())
        .and_then(|v| v.get("activation")?.as_str().map(str::to_owned))
        .unwrap_or_else(|| "relu".into())
}

impl Block {
    /// Block `name` (`h1`, `h2`) of the graph, or `None` when it has no separable form.
    fn from_graph(g: Scope, name: &str) -> Result<Option<Block>> {
        let Some((pw1_dims, pw1_w)) = g.initializer(&format!("{name}.pw1.w"))? else {
            return Ok(None);
        };
        ensure!(pw1_dims.len() == 2, "{name}.pw1.w dims {pw1_dims:?}");
        let (cin, c) = (pw1_dims[0], pw1_dims[1]);
        let w = |p: &str, dims: &[usize]| g.weight(&format!("{name}.{p}"), dims);
        let (dw_dims, dw) = g
            .initializer(&format!("{name}.dw.w"))?
            .ok_or_else(|| anyhow::anyhow!("{name} lacks its depthwise weights"))?;
        ensure!(
            dw_dims.len() == 3 && dw_dims[0] == c && dw_dims[1] == 1,
            "{name}.dw.w dims {dw_dims:?}"
        );
        let k = dw_dims[2];
        let dil = g.node_int_attr("Conv", &format!("{name}.dw.w"), "dilations", 1)?;
        ensure!(
            dil.len() == 1 && (1..=64).contains(&dil[0]),
            "{name} dilation {dil:?}"
        );
        let res = match g.initializer(&format!("{name}.res.w"))? {
            Some(_) => Some((w("res.w", &[cin, c])?, w("res.b", &[c])?)),
            None => {
                ensure!(
                    cin == c,
                    "{name} changes width without a residual projection"
                );
                None
            }
        };
        let (pw1_b, pw2_w, pw2_b) = (w("pw1.b", &[c])?, w("pw2.w", &[c, c])?, w("pw2.b", &[c])?);
        let mut in_w = vec![0f32; cin * 2 * c];
        for i in 0..cin {
            let row = &mut in_w[i * 2 * c..(i + 1) * 2 * c];
            row[..c].copy_from_slice(&pw1_w[i * c..(i + 1) * c]);
            match &res {
                Some((rw, _)) => row[c..].copy_from_slice(&rw[i * c..(i + 1) * c]),
                None => row[c + i] = 1.0,
            }
        }
        let mut in_b = pw1_b;
        in_b.extend((0..c).map(|j| pw2_b[j] + res.as_ref().map_or(0.0, |(_, rb)| rb[j])));
        let mut dw_w = vec![0f32; k * c];
        for ch in 0..c {
            for j in 0..k {
                dw_w[j * c + ch] = dw[ch * k + j];
            }
        }
        Ok(Some(Block {
            cin,
            c,
            in_w,
            in_b,
            dw_w,
            dw_b: w("dw.b", &[c])?,
            k,
            d: dil[0] as usize,
            pw2_w,
        }))
    }

    /// `x` [rows, cin] -> `out` [rows, c] for `rows = n * steps` (rows of one history consecutive).
    fn run(&self, x: &[f32], steps: usize, wide: &mut [f32], dw: &mut [f32], out: &mut [f32]) {
        let (c, c2) = (self.c, 2 * self.c);
        let rows = x.len() / self.cin;
        let wide = &mut wide[..rows * c2];
        for r in wide.chunks_mut(c2) {
            r.copy_from_slice(&self.in_b);
        }
        sgemm_acc((rows, self.cin, c2), (x, self.cin), &self.in_w, (wide, c2));
        for r in wide.chunks_mut(c2) {
            relu(&mut r[..c]);
        }
        let dw = &mut dw[..rows * c];
        self.depthwise(wide, steps, dw);
        relu(dw);
        // the second pointwise convolution adds onto the residual half of `wide`
        sgemm_acc((rows, c, c), (dw, c), &self.pw2_w, (&mut wide[c..], c2));
        for (o, r) in out.chunks_mut(c).zip(wide.chunks(c2)) {
            for (o, v) in o.iter_mut().zip(&r[c..]) {
                *o = v.max(0.0);
            }
        }
    }

    /// Causal dilated depthwise convolution of the first half of each `wide` row (zero padding
    /// before the first step), written to `dw` [rows, c].
    fn depthwise(&self, wide: &[f32], steps: usize, dw: &mut [f32]) {
        let (c, c2) = (self.c, 2 * self.c);
        for (r, out) in dw.chunks_mut(c).enumerate() {
            let t = r % steps;
            out.copy_from_slice(&self.dw_b);
            for j in 0..self.k {
                let back = (self.k - 1 - j) * self.d;
                if back > t {
                    continue;
                }
                let src = &wide[(r - back) * c2..(r - back) * c2 + c];
                for ((o, w), s) in out.iter_mut().zip(&self.dw_w[j * c..(j + 1) * c]).zip(src) {
                    *o += w * s;
                }
            }
        }
    }
}

fn relu(x: &mut [f32]) {
    x.iter_mut().for_each(|v| *v = v.max(0.0));
}

impl Attention {
    fn from_graph(g: Scope, c: usize) -> Result<Option<Attention>> {
        if g.initializer("att_w.w")?.is_none() {
            return Ok(None);
        }
        Ok(Some(Attention {
            w: g.weight("att_w.w", &[c, c])?,
            b: g.weight("att_w.b", &[c])?,
            u: g.weight("att_u", &[c, c])?,
            v: g.weight("att_v", &[c, 1])?,
        }))
    }
}

impl Encoder {
    /// The encoder of a graph, or `None` when the graph is not of the form this code knows.
    pub fn from_graph(
        g: Scope,
        md: &std::collections::HashMap<String, String>,
        steps: usize,
    ) -> Result<Option<Encoder>> {
        if md.get("graph_form").map(String::as_str) != Some("fast") || activation(md) != "relu" {
            return Ok(None);
        }
        let Some((m_dims, h0_m)) = g.initializer("h0.m")? else {
            return Ok(None);
        };
        ensure!(
            m_dims.len() == 2 && m_dims[0] == steps * 2 && m_dims[1] % steps == 0,
            "h0.m dims {m_dims:?}"
        );
        let c0 = m_dims[1] / steps;
        let (Some(h1), Some(h2)) = (Block::from_graph(g, "h1")?, Block::from_graph(g, "h2")?)
        else {
            return Ok(None);
        };
        ensure!(h1.cin == c0 && h2.cin == h1.c, "block widths do not chain");
        let kin_w = match g.initializer("kin_w")? {
            Some((d, v)) if d.len() == 3 && d[0] == 1 && d[2] == 1 && d[1] <= steps => Some(v),
            Some((d, _)) => anyhow::bail!("kin_w dims {d:?}"),
            None => None,
        };
        Ok(Some(Encoder {
            steps,
            h0_b: g.weight("h0.b", &[steps * c0])?,
            h0_m,
            c0,
            attention: Attention::from_graph(g, h2.c)?,
            blocks: [h1, h2],
            kin_w,
            tanh: Func::Tanh.ew_f32()?,
        }))
    }

    /// Width of an encoding: the last block's channels, plus the prior's velocity.
    pub fn out_dim(&self) -> usize {
        self.blocks[1].c + if self.kin_w.is_some() { 2 } else { 0 }
    }

    /// Encodes histories (`steps` points each, relative to the frame the graph expects) into rows
    /// of `out_dim` floats, exactly the graph's `enc`.
    pub fn run(&self, hists: &[&[[f32; 2]]]) -> Result<Vec<f32>> {
        let t = self.steps;
        ensure!(hists.iter().all(|h| h.len() == t), "history length");
        let (c1, c2) = (self.blocks[0].c, self.blocks[1].c);
        let cw = c1.max(c2);
        let rows = CHUNK * t;
        let mut s = Scratch {
            a0: vec![0.0; rows * self.c0],
            wide: vec![0.0; rows * 2 * cw],
            dw: vec![0.0; rows * cw],
            h1: vec![0.0; rows * c1],
            h2: vec![0.0; rows * c2],
            z: vec![0.0; rows * c2],
        };
        let mut out = vec![0f32; hists.len() * self.out_dim()];
        for (chunk, o) in hists
            .chunks(CHUNK)
            .zip(out.chunks_mut(CHUNK * self.out_dim()))
        {
            self.run_chunk(chunk, &mut s, o)?;
        }
        Ok(out)
    }

    fn run_chunk(&self, hists: &[&[[f32; 2]]], s: &mut Scratch, out: &mut [f32]) -> Result<()> {
        let (t, n) = (self.steps, hists.len());
        let x: Vec<f32> = hists
            .iter()
            .flat_map(|h| h.iter().flatten().copied())
            .collect();
        let w0 = t * self.c0;
        let a0 = &mut s.a0[..n * w0];
        for r in a0.chunks_mut(w0) {
            r.copy_from_slice(&self.h0_b);
        }
        sgemm_acc((n, 2 * t, w0), (&x, 2 * t), &self.h0_m, (a0, w0));
        relu(a0);
        let [b1, b2] = &self.blocks;
        let h1 = &mut s.h1[..n * t * b1.c];
        b1.run(a0, t, &mut s.wide, &mut s.dw, h1);
        let h2 = &mut s.h2[..n * t * b2.c];
        b2.run(h1, t, &mut s.wide, &mut s.dw, h2);
        let od = self.out_dim();
        for (r, o) in out.chunks_mut(od).enumerate() {
            o[..b2.c].copy_from_slice(&h2[(r * t + t - 1) * b2.c..(r * t + t) * b2.c]);
        }
        if let Some(att) = &self.attention {
            self.attend(att, h2, &mut s.z[..n * t * b2.c], out)?;
        }
        if let Some(kin_w) = &self.kin_w {
            for (h, o) in hists.iter().zip(out.chunks_mut(od)) {
                let last = &h[t - kin_w.len()..];
                for (xy, v) in o[b2.c..].iter_mut().enumerate() {
                    *v = last.iter().zip(kin_w).map(|(p, w)| p[xy] * w).sum();
                }
            }
        }
        Ok(())
    }

    /// The attention: scores `v · tanh(W h_t + b + U h_last)` over the steps, softmax, and the
    /// weighted sum of the steps replacing the last step (already in `out`) in each encoding.
    fn attend(&self, att: &Attention, h: &[f32], z: &mut [f32], out: &mut [f32]) -> Result<()> {
        let (t, c, od) = (self.steps, self.blocks[1].c, self.out_dim());
        let n = h.len() / (t * c);
        let mut u = att.b.repeat(n);
        sgemm_acc((n, c, c), (out, od), &att.u, (&mut u, c));
        for (r, zr) in z.chunks_mut(t * c).enumerate() {
            for zt in zr.chunks_mut(c) {
                zt.copy_from_slice(&u[r * c..(r + 1) * c]);
            }
        }
        sgemm_acc((n * t, c, c), (h, c), &att.w, (z, c));
        self.tanh.run(z)?;
        let mut e = vec![0f32; t];
        for (r, o) in out.chunks_mut(od).enumerate() {
            for (s, zt) in e.iter_mut().zip(z[r * t * c..(r + 1) * t * c].chunks(c)) {
                *s = dot(zt, &att.v);
            }
            let max = e.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            e.iter_mut().for_each(|s| *s = (*s - max).exp());
            let total: f32 = e.iter().sum();
            let enc = &mut o[..c];
            enc.fill(0.0);
            for (ht, a) in h[r * t * c..(r + 1) * t * c].chunks(c).zip(&e) {
                let a = a / total;
                enc.iter_mut().zip(ht).for_each(|(o, v)| *o += a * v);
            }
        }
        Ok(())
    }
}

/// `a · b` summed in eight lanes: a plain `sum()` of products is one chain of dependent adds that
/// the compiler may not reorder; eight independent partial sums vectorize.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (a8, b8) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = a8
        .remainder()
        .iter()
        .zip(b8.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in a8.zip(b8) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}
