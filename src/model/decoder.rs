//! The head's LSTM decoder, run here instead of in tract.
//!
//! Why: the decoder is 25 steps of a `[B, 64] x [64, 256]` product followed by six element-wise
//! passes (reshape, slice, sigmoid, tanh, multiply, add), and tract runs each pass as its own node
//! over the whole gate tensor. In tract's profile of the shipped head at batch 64 the recurrent
//! products and the gates were more than half of its time, and the head was the graph where tract
//! was 1.5-1.9x slower than onnxruntime (`docs/benchmarks.md`). Here a step is one product (`matrixmultiply`'s sgemm, the reference the
//! floor bench measures), one sigmoid pass over every gate (tract's own kernel) and one fused loop
//! for the cell update.
//!
//! The graph stays the contract: the weights are the head graph's initializers, read by name, and
//! tract runs the head up to `gx`, the decoder's input projection (the tensor that the node adding
//! `b_x` writes). [`Decoder::from_head`] finds both in a `graph_form = fast` head; `Model::load`
//! then checks this decoder against the whole head graph on a probe batch before serving with it,
//! so a graph of another form falls back to tract for the whole head instead of serving wrong.
use anyhow::{bail, ensure, Context, Result};
use tract_onnx::tract_core::tract_linalg::element_wise::ElementWise;
use tract_onnx::tract_core::tract_linalg::routines::Func;

use super::weights::{sgemm_acc, Scope};

/// Rows decoded together, which bounds the scratch of a call (a chunk's gates are 64 KiB).
const CHUNK: usize = 64;

/// The decoder weights of one head graph, laid out for the recurrence.
pub struct Decoder {
    /// Hidden units (64).
    hidden: usize,
    /// Output steps (25).
    steps: usize,
    /// Recurrent weights `[H, 4H]`, gate blocks (i, f, o, g); the g block is doubled so that one
    /// sigmoid pass covers every gate: tanh(x) = 2 sigmoid(2x) - 1.
    w_hh: Vec<f32>,
    /// Output layer `[H, 5]` and its bias (mu in metres straight out of the product).
    op_w: Vec<f32>,
    op_b: Vec<f32>,
    /// Per step: sigma scale, squared sigma floor and (kinematic prior) the time the ego's velocity
    /// is multiplied by.
    sig_scale: Vec<f32>,
    sig_floor2: Vec<f32>,
    kin_t: Option<Vec<f32>>,
    sigmoid: Box<dyn ElementWise<f32>>,
    tanh: Box<dyn ElementWise<f32>>,
}

/// The name of the tensor written by the only `Add` that takes `b_x`: the input projection `gx`.
fn gx_tensor(g: Scope) -> Result<String> {
    let b_x = g.name("b_x");
    let adds: Vec<_> = g
        .nodes()?
        .iter()
        .filter(|n| n.op_type == "Add" && n.input.contains(&b_x))
        .collect();
    ensure!(
        adds.len() == 1,
        "{} nodes add b_x, expected one",
        adds.len()
    );
    adds[0]
        .output
        .first()
        .cloned()
        .context("the b_x Add has no output")
}

impl Decoder {
    /// The decoder of a head graph and the name of its `gx` tensor, or `None` when the graph is not
    /// of the form this code knows (`graph_form` other than `fast`: tract then runs the whole head).
    pub fn from_head(
        g: Scope,
        graph_form: Option<&str>,
        steps: usize,
    ) -> Result<Option<(Decoder, String)>> {
        if graph_form != Some("fast") {
            return Ok(None);
        }
        let Some((dims, mut w_hh)) = g.initializer("w_hh")? else {
            return Ok(None);
        };
        ensure!(
            dims.len() == 2 && dims[1] == 4 * dims[0] && w_hh.len() == dims[0] * dims[1],
            "w_hh dims {dims:?}"
        );
        let hidden = dims[0];
        for row in w_hh.chunks_mut(4 * hidden) {
            row[3 * hidden..].iter_mut().for_each(|w| *w *= 2.0);
        }
        let per_step = |name: &str| g.weight(name, &[1, steps, 1]);
        let decoder = Decoder {
            hidden,
            steps,
            w_hh,
            op_w: g.weight("op_w", &[hidden, 5])?,
            op_b: g.weight("op_b", &[5])?,
            sig_scale: per_step("sig_scale")?,
            sig_floor2: per_step("sig_floor2")?,
            // present exactly when the model adds the constant-velocity prior
            kin_t: match g.initializer("kin_t")? {
                Some((d, v)) if d == [1, steps, 1] && v.len() == steps => Some(v),
                Some((d, _)) => bail!("head initializer {} has dims {d:?}", g.name("kin_t")),
                None => None,
            },
            sigmoid: Func::Sigmoid.ew_f32()?,
            tanh: Func::Tanh.ew_f32()?,
        };
        Ok(Some((decoder, gx_tensor(g)?)))
    }

    /// Width of a `gx` row (4H).
    pub fn gx_width(&self) -> usize {
        4 * self.hidden
    }

    /// Decodes `gx` ([B, 4H], consumed as scratch) into predictions [B, steps, 5] (mu_x, mu_y,
    /// sigma_x, sigma_y, rho), exactly the head graph's output; `ego_enc` ([B, c]) gives the
    /// kinematic prior its velocity (the encoding's last two channels).
    pub fn run(&self, gx: &mut [f32], ego_enc: &[f32], c: usize) -> Result<Vec<f32>> {
        let w = self.gx_width();
        ensure!(gx.len().is_multiple_of(w), "gx is not [B, {w}]");
        let b = gx.len() / w;
        ensure!(
            ego_enc.len() == b * c && c >= 2,
            "ego encodings are not [B, c]"
        );
        let mut out = vec![0f32; b * self.steps * 5];
        for start in (0..b).step_by(CHUNK) {
            let n = CHUNK.min(b - start);
            let rows = start..start + n;
            self.run_chunk(
                &mut gx[rows.start * w..rows.end * w],
                &ego_enc[rows.start * c..rows.end * c],
                c,
                &mut out[rows.start * self.steps * 5..rows.end * self.steps * 5],
            )?;
        }
        Ok(out)
    }

    fn run_chunk(&self, gx: &mut [f32], ego_enc: &[f32], c: usize, out: &mut [f32]) -> Result<()> {
        let (hd, w, t_n) = (self.hidden, self.gx_width(), self.steps);
        let n = gx.len() / w;
        for row in gx.chunks_mut(w) {
            row[3 * hd..].iter_mut().for_each(|x| *x *= 2.0);
        }
        // every step's hidden state, [n, steps, H]: the output layer runs once over all of them
        let mut hs = vec![0f32; n * t_n * hd];
        let mut cell = vec![0f32; n * hd];
        let mut tanh_c = vec![0f32; n * hd];
        let mut gates = vec![0f32; n * w];
        for t in 0..t_n {
            gates.copy_from_slice(gx);
            if t > 0 {
                // the previous hidden states: rows of hs at stride steps*H
                sgemm_acc(
                    (n, hd, w),
                    (&hs[(t - 1) * hd..], t_n * hd),
                    &self.w_hh,
                    (&mut gates, w),
                );
            }
            self.cell_step(t, &mut gates, &mut cell, &mut tanh_c, &mut hs)?;
        }
        for o in out.chunks_mut(5) {
            o.copy_from_slice(&self.op_b);
        }
        sgemm_acc((n * t_n, hd, 5), (&hs, hd), &self.op_w, (out, 5));
        for (r, row) in out.chunks_mut(t_n * 5).enumerate() {
            let v = &ego_enc[r * c + c - 2..(r + 1) * c];
            for (t, o) in row.chunks_mut(5).enumerate() {
                self.finish(t, o, v);
            }
        }
        Ok(())
    }

    /// One step's cell update from its pre-activation gates [n, 4H]: c = f c + i g, h = o tanh(c),
    /// written to step `t` of `hs` (`tanh_c`: scratch of the cell's size).
    fn cell_step(
        &self,
        t: usize,
        gates: &mut [f32],
        cell: &mut [f32],
        tanh_c: &mut [f32],
        hs: &mut [f32],
    ) -> Result<()> {
        let (hd, w, t_n) = (self.hidden, self.gx_width(), self.steps);
        self.sigmoid.run(gates)?;
        for (g, cr) in gates.chunks(w).zip(cell.chunks_mut(hd)) {
            let (i, f, gg) = (&g[..hd], &g[hd..2 * hd], &g[3 * hd..]);
            for u in 0..hd {
                cr[u] = f[u] * cr[u] + i[u] * (2.0 * gg[u] - 1.0);
            }
        }
        tanh_c.copy_from_slice(cell);
        self.tanh.run(tanh_c)?;
        for (r, (g, tc)) in gates.chunks(w).zip(tanh_c.chunks(hd)).enumerate() {
            let o = &g[2 * hd..3 * hd];
            let h = &mut hs[(r * t_n + t) * hd..(r * t_n + t + 1) * hd];
            for u in 0..hd {
                h[u] = o[u] * tc[u];
            }
        }
        Ok(())
    }

    /// The head graph's last nodes for one step: the kinematic prior, sigma from its logit (clamped
    /// to [-8, 6], scaled, floored) and rho squashed into (-0.999, 0.999) (`fast.py`, `FastHead`).
    fn finish(&self, t: usize, o: &mut [f32], v: &[f32]) {
        if let Some(kin_t) = &self.kin_t {
            o[0] += v[0] * kin_t[t];
            o[1] += v[1] * kin_t[t];
        }
        for s in &mut o[2..4] {
            let sig = s.clamp(-8.0, 6.0).exp() * self.sig_scale[t];
            *s = (sig * sig + self.sig_floor2[t]).sqrt();
        }
        o[4] = o[4].tanh() * 0.999;
    }
}
