//! The DeepTrack model in tract: interface from the ONNX metadata, fixed-batch plans, inference.
//!
//! The interface (dt, history and future lengths, grid geometry) is never hard-coded here: it is read
//! from the model's `metadata_props` (written by `training/deeptrack_train/export.py`, described in
//! `docs/model-interface.md`) and the daemon refuses a model whose interface it cannot serve.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, ensure, Context, Result};
use tract_onnx::prelude::*;

/// The interface version this daemon implements.
pub const INTERFACE_VERSION: &str = "deeptrack-interface/1";

/// Sampling and grid geometry shared by the model and the daemon.
#[derive(Debug, Clone, PartialEq)]
pub struct Interface {
    pub dt_s: f64,
    pub hist_len: usize,
    pub fut_len: usize,
    pub grid_lanes: usize,
    pub grid_cells: usize,
    pub cell_m: f64,
    pub half_range_m: f64,
    pub time_eps_s: f64,
    pub model_version: String,
    pub training_data_sha256: String,
}

impl Interface {
    pub fn n_slots(&self) -> usize {
        self.grid_lanes * self.grid_cells
    }
    pub fn ego_slot(&self) -> usize {
        (self.grid_lanes / 2) * self.grid_cells + self.grid_cells / 2
    }
    /// Seconds of history the model reads: t0 - history_s ..= t0.
    pub fn history_s(&self) -> f64 {
        (self.hist_len - 1) as f64 * self.dt_s
    }

    /// Parses the metadata map (keys without the `onnx.metadata_props.` prefix).
    pub fn from_metadata(md: &HashMap<String, String>) -> Result<Interface> {
        let get = |k: &str| {
            md.get(k)
                .with_context(|| format!("model metadata lacks {k:?}"))
        };
        let num = |k: &str| -> Result<f64> {
            get(k)?
                .parse::<f64>()
                .with_context(|| format!("model metadata {k:?} is not a number"))
        };
        let int = |k: &str| -> Result<usize> {
            get(k)?
                .parse::<usize>()
                .with_context(|| format!("model metadata {k:?} is not an integer"))
        };
        let version = get("interface_version")?;
        ensure!(
            version == INTERFACE_VERSION,
            "model interface {version:?} is not the one this daemon serves ({INTERFACE_VERSION:?})"
        );
        let units = get("units")?;
        ensure!(
            units == "m",
            "model units {units:?}: this daemon works in metres"
        );
        ensure!(
            get("inputs")? == "ego_hist,nbr_hist,nbr_mask" && get("outputs")? == "pred",
            "model inputs/outputs are not ego_hist,nbr_hist,nbr_mask -> pred"
        );
        ensure!(
            get("pred_fields")? == "mu_x,mu_y,sigma_x,sigma_y,rho",
            "model output fields are not mu_x,mu_y,sigma_x,sigma_y,rho"
        );
        let i = Interface {
            dt_s: num("dt_s")?,
            hist_len: int("hist_len")?,
            fut_len: int("fut_len")?,
            grid_lanes: int("grid_lanes")?,
            grid_cells: int("grid_cells")?,
            cell_m: num("cell_m")?,
            half_range_m: num("half_range_m")?,
            time_eps_s: num("time_eps_s")?,
            model_version: get("model_version")?.clone(),
            training_data_sha256: md.get("training_data_sha256").cloned().unwrap_or_default(),
        };
        ensure!(
            i.dt_s > 0.0 && i.hist_len >= 2 && i.fut_len >= 1,
            "model sampling is degenerate"
        );
        ensure!(
            i.grid_lanes == 3,
            "grid_lanes must be 3 (left, same, right)"
        );
        ensure!(
            i.grid_cells % 2 == 1 && i.cell_m > 0.0,
            "grid cells must be odd in number, > 0 m"
        );
        ensure!(
            i.n_slots() == int("n_slots")?,
            "n_slots disagrees with the grid"
        );
        Ok(i)
    }
}

/// Model input for one vehicle: ego history [hist_len][2], neighbour histories [n_slots][hist_len][2]
/// and the occupancy mask [n_slots], all relative to the ego's position at t0 (metres).
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInput {
    pub ego: Vec<[f32; 2]>,
    pub nbr: Vec<Vec<[f32; 2]>>,
    pub mask: Vec<f32>,
}

impl ModelInput {
    pub fn empty(iface: &Interface) -> ModelInput {
        ModelInput {
            ego: vec![[0.0; 2]; iface.hist_len],
            nbr: vec![vec![[0.0; 2]; iface.hist_len]; iface.n_slots()],
            mask: vec![0.0; iface.n_slots()],
        }
    }
}

/// One predicted step: mean offset from the ego's t0 position and the Gaussian's spread.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gaussian {
    pub mu_x: f32,
    pub mu_y: f32,
    pub sigma_x: f32,
    pub sigma_y: f32,
    pub rho: f32,
}

/// The loaded model: one optimized fixed-batch plan per bucket size.
pub struct Model {
    pub iface: Interface,
    pub metadata: HashMap<String, String>,
    plans: Vec<(usize, Arc<TypedRunnableModel>)>,
}

/// Reads only the metadata of an ONNX file (fast; used by `replay` and at start).
pub fn read_metadata(path: &Path) -> Result<HashMap<String, String>> {
    let proto = tract_onnx::onnx()
        .proto_model_for_path(path)
        .with_context(|| format!("reading ONNX model {}", path.display()))?;
    Ok(proto
        .metadata_props
        .iter()
        .map(|e| (e.key.clone(), e.value.clone()))
        .collect())
}

impl Model {
    /// Loads and optimizes the model for each batch size in `buckets`.
    pub fn load(path: &Path, buckets: &[usize]) -> Result<Model> {
        ensure!(
            path.exists(),
            "model file {} does not exist",
            path.display()
        );
        let onnx = tract_onnx::onnx().with_ignore_value_info(true);
        let proto = onnx
            .proto_model_for_path(path)
            .with_context(|| format!("reading ONNX model {}", path.display()))?;
        let metadata: HashMap<String, String> = proto
            .metadata_props
            .iter()
            .map(|e| (e.key.clone(), e.value.clone()))
            .collect();
        let iface = Interface::from_metadata(&metadata)
            .with_context(|| format!("model {} does not fit this daemon", path.display()))?;
        let inference = onnx
            .model_for_proto_model(&proto)
            .context("parsing the ONNX graph")?;
        let mut buckets = buckets.to_vec();
        buckets.sort_unstable();
        buckets.dedup();
        let mut plans = Vec::new();
        for &b in &buckets {
            let m = inference
                .clone()
                .with_input_fact(0, f32::fact([b, iface.hist_len, 2]).into())?
                .with_input_fact(1, f32::fact([b, iface.n_slots(), iface.hist_len, 2]).into())?
                .with_input_fact(2, f32::fact([b, iface.n_slots()]).into())?
                .into_optimized()
                .with_context(|| format!("optimizing the model for batch {b}"))?;
            let out = m.output_fact(0)?;
            let shape = out
                .shape
                .as_concrete()
                .context("model output shape is not concrete")?;
            if shape != [b, iface.fut_len, 5] {
                bail!(
                    "model output shape {shape:?}, expected [{b}, {}, 5]",
                    iface.fut_len
                );
            }
            plans.push((b, m.into_runnable()?));
        }
        Ok(Model {
            iface,
            metadata,
            plans,
        })
    }

    /// Largest compiled batch size.
    pub fn max_batch(&self) -> usize {
        self.plans.last().map(|p| p.0).unwrap_or(1)
    }

    /// Predicts every input; splits into chunks of the bucket sizes, padding the last chunk.
    pub fn predict(&self, inputs: &[ModelInput]) -> Result<Vec<Vec<Gaussian>>> {
        let mut out = Vec::with_capacity(inputs.len());
        let mut rest = inputs;
        while !rest.is_empty() {
            let (b, plan) = self.pick(rest.len());
            let n = rest.len().min(b);
            out.extend(self.run_chunk(plan, b, &rest[..n])?);
            rest = &rest[n..];
        }
        Ok(out)
    }

    /// The smallest bucket holding `n`, else the largest one.
    fn pick(&self, n: usize) -> (usize, &Arc<TypedRunnableModel>) {
        let p = self
            .plans
            .iter()
            .find(|(b, _)| *b >= n)
            .unwrap_or_else(|| self.plans.last().unwrap());
        (p.0, &p.1)
    }

    fn run_chunk(
        &self,
        plan: &Arc<TypedRunnableModel>,
        b: usize,
        inputs: &[ModelInput],
    ) -> Result<Vec<Vec<Gaussian>>> {
        let (h, s) = (self.iface.hist_len, self.iface.n_slots());
        let mut ego = vec![0f32; b * h * 2];
        let mut nbr = vec![0f32; b * s * h * 2];
        let mut mask = vec![0f32; b * s];
        for (i, inp) in inputs.iter().enumerate() {
            ensure!(
                inp.ego.len() == h && inp.nbr.len() == s && inp.mask.len() == s,
                "bad input shape"
            );
            for (k, p) in inp.ego.iter().enumerate() {
                ego[(i * h + k) * 2..(i * h + k) * 2 + 2].copy_from_slice(p);
            }
            for (j, hist) in inp.nbr.iter().enumerate() {
                if inp.mask[j] == 0.0 {
                    continue;
                }
                mask[i * s + j] = inp.mask[j];
                let base = (i * s + j) * h * 2;
                for (k, p) in hist.iter().enumerate() {
                    nbr[base + k * 2..base + k * 2 + 2].copy_from_slice(p);
                }
            }
        }
        let result = plan.run(tvec!(
            Tensor::from_shape(&[b, h, 2], &ego)?.into(),
            Tensor::from_shape(&[b, s, h, 2], &nbr)?.into(),
            Tensor::from_shape(&[b, s], &mask)?.into(),
        ))?;
        let view = result[0].try_as_plain_ram()?;
        let flat = view.as_slice::<f32>()?;
        let f = self.iface.fut_len;
        Ok((0..inputs.len())
            .map(|i| {
                (0..f)
                    .map(|k| {
                        let o = &flat[(i * f + k) * 5..(i * f + k) * 5 + 5];
                        Gaussian {
                            mu_x: o[0],
                            mu_y: o[1],
                            sigma_x: o[2],
                            sigma_y: o[3],
                            rho: o[4],
                        }
                    })
                    .collect()
            })
            .collect())
    }
}
