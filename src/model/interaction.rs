//! The head's interaction (VIAC: two grid convolutions, max-pool, the ego's dense layer) and the
//! decoder's input projection `gx`, run here instead of in tract.
//!
//! Why: tract runs the interaction as the head graph does, over the whole `[B, 3, 13, C]` grid:
//! slices and a concatenation per lane and cell, then one product of `[B*11, 9C] x [9C, 16]`. Most
//! slots are empty (about 9 of 39 are occupied in a 200-vehicle scene, 19 in the bench's jam), and an
//! empty slot's column block is zeros by contract (`docs/model-interface.md`). Here the first
//! convolution is a sum over the occupied slots only: each occupied slot's encoding, as a row of a
//! product per lane with that lane's `[C, 3*16]` weights, adds its three taps to the output cells it
//! reaches. It is the graph's function with the zero terms left out; `Model::load` checks it against
//! the whole head graph on a probe batch before serving with it.
//!
//! The weights are the head graph's initializers, read by name (`FastVIAC` and `FastHead` in
//! `training/deeptrack_train/fast.py`), and the leaky ReLU's slope is read from its nodes.
use anyhow::{ensure, Context, Result};

use super::weights::{sgemm_acc, Scope};

/// The interaction and input projection of one head graph, laid out for sparse grids.
pub struct Interaction {
    lanes: usize,
    cells: usize,
    /// Encoding width and the first convolution's input width (the encoding, plus `(dx, dy, 1)`
    /// times the mask for the scene-level variant).
    c: usize,
    cin: usize,
    /// First convolution: per lane `[cin, 3*o1]` (the taps over three cells side by side), bias.
    w1: Vec<Vec<f32>>,
    b1: Vec<f32>,
    o1: usize,
    /// Second convolution `[3*o1, o2]` over three cells, bias.
    w2: Vec<f32>,
    b2: Vec<f32>,
    o2: usize,
    /// The ego's dense layer `[c, e]`, bias.
    ego_w: Vec<f32>,
    ego_b: Vec<f32>,
    e: usize,
    /// The decoder's input projection: `gx = ego_d · w_ego + pooled · w_soc + b_x`.
    w_ego: Vec<f32>,
    w_soc: Vec<f32>,
    b_x: Vec<f32>,
    gx_width: usize,
    /// The leaky ReLU's negative slope.
    alpha: f32,
}

/// What one batch of the head is fed: `rows` egos' encodings `[rows, c]`, the grid `[rows, s, c]`
/// (zero at empty slots), the mask `[rows, s]` and, scene-level only, the offsets `[rows, s, 2]`.
pub struct Batch<'a> {
    pub ego_enc: &'a [f32],
    pub grid: &'a [f32],
    pub mask: &'a [f32],
    pub offset: Option<&'a [f32]>,
}

/// The negative slope shared by every `LeakyRelu` node of the graph (only the head has them).
fn leaky_alpha(g: Scope) -> Result<Option<f32>> {
    let alphas: Vec<f32> = g
        .nodes()?
        .iter()
        .filter(|n| n.op_type == "LeakyRelu")
        .map(|n| {
            n.attribute
                .iter()
                .find(|a| a.name == "alpha")
                .map_or(0.01, |a| a.f)
        })
        .collect();
    Ok(match alphas.first() {
        Some(&a) if alphas.iter().all(|&b| b == a) => Some(a),
        _ => None,
    })
}

fn leaky(x: &mut [f32], alpha: f32) {
    x.iter_mut()
        .for_each(|v| *v = if *v < 0.0 { *v * alpha } else { *v });
}

impl Interaction {
    /// The interaction of a head graph of `graph_form = fast` (`None` when it lacks the known
    /// initializers), for a grid of `lanes` x `cells` slots of `c`-wide encodings.
    pub fn from_head(
        g: Scope,
        (lanes, cells): (usize, usize),
        c: usize,
        own: bool,
        gx_width: usize,
    ) -> Result<Option<Interaction>> {
        let Some((d1, w1_all)) = g.initializer("inter.w1")? else {
            return Ok(None);
        };
        let Some(alpha) = leaky_alpha(g)? else {
            return Ok(None);
        };
        let cin = c + if own { 3 } else { 0 };
        ensure!(
            d1.len() == 2 && d1[0] == lanes * 3 * cin && cells >= 5,
            "inter.w1 dims {d1:?}"
        );
        let o1 = d1[1];
        // rows of inter.w1 are (lane, tap, channel): one [cin, 3*o1] block a lane
        let w1 = (0..lanes)
            .map(|l| {
                let mut m = vec![0f32; cin * 3 * o1];
                for j in 0..3 {
                    for ch in 0..cin {
                        let src = ((l * 3 + j) * cin + ch) * o1;
                        m[ch * 3 * o1 + j * o1..ch * 3 * o1 + (j + 1) * o1]
                            .copy_from_slice(&w1_all[src..src + o1]);
                    }
                }
                m
            })
            .collect();
        let (d2, w2) = g
            .initializer("inter.w2")?
            .context("the head lacks inter.w2")?;
        ensure!(d2.len() == 2 && d2[0] == 3 * o1, "inter.w2 dims {d2:?}");
        let o2 = d2[1];
        let (de, ego_w) = g
            .initializer("inter.ego.w")?
            .context("the head lacks inter.ego.w")?;
        ensure!(de.len() == 2 && de[0] == c, "inter.ego.w dims {de:?}");
        let e = de[1];
        let pooled = 1 + (cells - 5) / 2;
        Ok(Some(Interaction {
            lanes,
            cells,
            c,
            cin,
            w1,
            b1: g.weight("inter.b1", &[o1])?,
            o1,
            w2,
            b2: g.weight("inter.b2", &[o2])?,
            o2,
            ego_b: g.weight("inter.ego.b", &[e])?,
            ego_w,
            e,
            w_ego: g.weight("w_ego", &[e, gx_width])?,
            w_soc: g.weight("w_soc", &[pooled * o2, gx_width])?,
            b_x: g.weight("b_x", &[gx_width])?,
            gx_width,
            alpha,
        }))
    }

    /// `gx` `[rows, gx_width]` of a batch: what the head graph's node adding `b_x` writes.
    pub fn run(&self, batch: &Batch<'_>) -> Result<Vec<f32>> {
        let (c, s) = (self.c, self.lanes * self.cells);
        let rows = batch.ego_enc.len() / c;
        ensure!(
            batch.ego_enc.len() == rows * c
                && batch.grid.len() == rows * s * c
                && batch.mask.len() == rows * s
                && batch.offset.is_none_or(|o| o.len() == rows * s * 2)
                && batch.offset.is_some() == (self.cin > c),
            "head batch shapes"
        );
        let mut gx = self.b_x.repeat(rows);
        if rows == 0 {
            return Ok(gx);
        }
        let pooled = self.grid_convolutions(batch, rows)?;
        sgemm_acc(
            (rows, pooled.len() / rows, self.gx_width),
            (&pooled, pooled.len() / rows),
            &self.w_soc,
            (&mut gx, self.gx_width),
        );
        let mut ego_d = self.ego_b.repeat(rows);
        sgemm_acc(
            (rows, c, self.e),
            (batch.ego_enc, c),
            &self.ego_w,
            (&mut ego_d, self.e),
        );
        leaky(&mut ego_d, self.alpha);
        sgemm_acc(
            (rows, self.e, self.gx_width),
            (&ego_d, self.e),
            &self.w_ego,
            (&mut gx, self.gx_width),
        );
        Ok(gx)
    }

    /// Both grid convolutions and the max-pool: `[rows, pooled * o2]` in the order `w_soc` takes.
    fn grid_convolutions(&self, batch: &Batch<'_>, rows: usize) -> Result<Vec<f32>> {
        let (o1, o2) = (self.o1, self.o2);
        let n1 = self.cells - 2;
        let mut y1 = self.b1.repeat(rows * n1);
        self.first_convolution(batch, &mut y1);
        leaky(&mut y1, self.alpha);
        // the second convolution over three cells: the columns of output cell p are the 3*o1
        // consecutive floats of y1 from cell p, so y1 is its own im2col at row stride o1 (the two
        // rows a sample that would straddle into the next sample are computed and not read)
        let m = rows * n1 - 2;
        let mut y2 = vec![0f32; rows * n1 * o2];
        for r in y2.chunks_mut(o2) {
            r.copy_from_slice(&self.b2);
        }
        sgemm_acc((m, 3 * o1, o2), (&y1, o1), &self.w2, (&mut y2, o2));
        leaky(&mut y2, self.alpha);
        // MaxPool((2, 1), padding (1, 0)) over the n1 - 2 cells: the first alone, then pairs
        let n2 = n1 - 2;
        let np = 1 + (n2 - 1) / 2;
        let mut out = vec![0f32; rows * np * o2];
        for (r, o) in out.chunks_mut(np * o2).enumerate() {
            let y = &y2[r * n1 * o2..];
            o[..o2].copy_from_slice(&y[..o2]);
            for k in 1..np {
                let (a, b) = (
                    &y[(2 * k - 1) * o2..2 * k * o2],
                    &y[2 * k * o2..(2 * k + 1) * o2],
                );
                for ((o, a), b) in o[k * o2..(k + 1) * o2].iter_mut().zip(a).zip(b) {
                    *o = a.max(*b);
                }
            }
        }
        Ok(out)
    }

    /// Adds the first convolution's terms of every occupied slot to `y1` `[rows, cells - 2, o1]`:
    /// a slot in cell q feeds output cells q - 2 ..= q, tap j to cell q - j.
    fn first_convolution(&self, batch: &Batch<'_>, y1: &mut [f32]) {
        let (c, cin, o1, s) = (self.c, self.cin, self.o1, self.lanes * self.cells);
        let n1 = self.cells - 2;
        for (l, w1) in self.w1.iter().enumerate() {
            // the occupied slots of lane l, as rows of one product
            let mut at = Vec::new();
            let mut a = Vec::new();
            for (k, &m) in batch.mask.iter().enumerate() {
                let (r, slot) = (k / s, k % s);
                if m == 0.0 || slot / self.cells != l {
                    continue;
                }
                let g = &batch.grid[k * c..(k + 1) * c];
                match batch.offset {
                    Some(off) => {
                        a.extend_from_slice(g);
                        a.extend_from_slice(&[off[k * 2] * m, off[k * 2 + 1] * m, m]);
                    }
                    None => a.extend(g.iter().map(|v| v * m)),
                }
                at.push((r, slot % self.cells));
            }
            if at.is_empty() {
                continue;
            }
            let mut p = vec![0f32; at.len() * 3 * o1];
            sgemm_acc((at.len(), cin, 3 * o1), (&a, cin), w1, (&mut p, 3 * o1));
            for (&(r, q), taps) in at.iter().zip(p.chunks(3 * o1)) {
                for j in 0..3 {
                    let Some(i) = q.checked_sub(j).filter(|&i| i < n1) else {
                        continue;
                    };
                    let y = &mut y1[(r * n1 + i) * o1..(r * n1 + i + 1) * o1];
                    y.iter_mut()
                        .zip(&taps[j * o1..(j + 1) * o1])
                        .for_each(|(y, t)| *y += t);
                }
            }
        }
    }
}
