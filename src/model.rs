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

mod decoder;
mod encoder;
mod interaction;
mod weights;
use decoder::Decoder;
use encoder::Encoder;
use interaction::Interaction;
use weights::Scope;

/// The interface version this daemon implements.
pub const INTERFACE_VERSION: &str = "deeptrack-interface/1";

/// Sampling and grid geometry shared by the model and the daemon (`GET /v1/status` reports it; the
/// time tolerance and the model version are the daemon's own and stay off the wire).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct Interface {
    pub dt_s: f64,
    pub hist_len: usize,
    pub fut_len: usize,
    pub grid_lanes: usize,
    pub grid_cells: usize,
    pub cell_m: f64,
    pub half_range_m: f64,
    #[serde(skip)]
    pub time_eps_s: f64,
    #[serde(skip)]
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

/// Model input for one vehicle: ego history `[hist_len][2]`, neighbour histories `[n_slots][hist_len][2]`
/// and the occupancy mask `[n_slots]`, all relative to the ego's position at t0 (metres). A slot
/// whose mask is 0 may hold an empty history (the graphs read zeros there): a tick's snapshot
/// allocates only the occupied ones, some 6–9 of 39 a vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInput {
    pub ego: Vec<[f32; 2]>,
    pub nbr: Vec<Vec<[f32; 2]>>,
    pub mask: Vec<f32>,
    /// Per slot, the index (in the slice given to [`Model::predict`]) of the input whose ego is this
    /// neighbour, when known (`grid::build_inputs` sets it). A scene-level model (`nbr_frame = own`)
    /// then encodes each vehicle once per tick instead of once per (ego, slot) pair; an index whose
    /// input's history is not this neighbour's is ignored (the pair is then encoded on its own).
    pub nbr_src: Vec<Option<u32>>,
}

impl ModelInput {
    pub fn empty(iface: &Interface) -> ModelInput {
        ModelInput {
            ego: vec![[0.0; 2]; iface.hist_len],
            nbr: vec![Vec::new(); iface.n_slots()],
            mask: vec![0.0; iface.n_slots()],
            nbr_src: vec![None; iface.n_slots()],
        }
    }

    /// Makes a used input [`ModelInput::empty`] again, keeping its allocations (a snapshot fills
    /// the inputs of the tick before, [`crate::spare`]).
    pub fn reset(&mut self, iface: &Interface) {
        let (h, s) = (iface.hist_len, iface.n_slots());
        self.ego.clear();
        self.ego.resize(h, [0.0; 2]);
        self.nbr.resize_with(s, Vec::new);
        self.nbr.iter_mut().for_each(Vec::clear);
        self.mask.clear();
        self.mask.resize(s, 0.0);
        self.nbr_src.clear();
        self.nbr_src.resize(s, None);
    }

    /// The shape the graphs take: `hist_len` ego points, `n_slots` slots, and `hist_len` points
    /// in every occupied slot (an unoccupied one may be empty).
    pub fn fits(&self, iface: &Interface) -> bool {
        let (h, s) = (iface.hist_len, iface.n_slots());
        self.ego.len() == h
            && self.nbr.len() == s
            && self.mask.len() == s
            && (self.nbr.iter().zip(&self.mask)).all(|(n, m)| *m == 0.0 || n.len() == h)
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

type Plan = Arc<TypedRunnableModel>;
/// Plans of one graph, one per batch size, ascending.
type Plans = Vec<(usize, Plan)>;

/// The loaded model: one optimized fixed-batch plan per bucket size, and the split path, which
/// encodes only occupied neighbour slots (about 5 of 39 in dense traffic): from the split graphs
/// exported beside the model, or, when they are missing, the same parts read from the dense
/// graph's own initializers. Both paths compute the same function (`tests/model.rs`).
pub struct Model {
    pub iface: Interface,
    pub metadata: HashMap<String, String>,
    plans: Plans,
    parts: Option<Parts>,
}

/// Which parts of the split path run in Rust rather than in tract. Each does only where its graph
/// has the form the Rust code knows and agrees with tract on a probe at load; otherwise tract runs it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RustParts {
    /// The ego and neighbour encoders (`model/encoder.rs`).
    pub encoders: bool,
    /// The head's LSTM decoder (`model/decoder.rs`).
    pub decoder: bool,
    /// The head's interaction and the decoder's input projection (`model/interaction.rs`); only
    /// with the decoder.
    pub interaction: bool,
}

impl RustParts {
    /// What the daemon serves with.
    pub const ALL: RustParts = RustParts {
        encoders: true,
        decoder: true,
        interaction: true,
    };
}

/// One encoder of the split path ([N,16,2] -> [N,C]): tract's plans of its graph, or the same
/// function in Rust.
enum EncoderRun {
    Tract(Plans),
    Rust(Box<Encoder>),
}

impl EncoderRun {
    fn encode(&self, hists: &[&[[f32; 2]]], h: usize, c: usize) -> Result<Vec<f32>> {
        match self {
            EncoderRun::Rust(e) => e.run(hists),
            EncoderRun::Tract(plans) => run_chunked(plans, hists.len(), c, |st, len, bk| {
                hist_tensor(&hists[st..st + len], h, bk)
            }),
        }
    }
}

/// Histories as the `[bucket, h, 2]` input of an encoder plan, zero rows after the given ones.
fn hist_tensor(hists: &[&[[f32; 2]]], h: usize, bucket: usize) -> Result<TVec<TValue>> {
    let mut data = vec![0f32; bucket * h * 2];
    for (i, r) in hists.iter().enumerate() {
        for (k, pt) in r.iter().enumerate() {
            data[(i * h + k) * 2..(i * h + k) * 2 + 2].copy_from_slice(pt);
        }
    }
    Ok(tvec!(Tensor::from_shape(&[bucket, h, 2], &data)?.into()))
}

/// The head of the split path, as far as its graph has the known form and the Rust parts agreed with
/// tract running the whole graph on the load-time probe (`HeadInputs::probe`).
enum HeadRun {
    /// tract runs the whole head graph.
    Tract(Plans),
    /// tract runs the head up to the decoder's input projection `gx`; the decoder runs in Rust.
    TractToGx(Plans, Decoder),
    /// The interaction and the decoder in Rust.
    Rust(Box<Interaction>, Decoder),
}

/// One graph of the split path, named as in `<stem>.<part>.onnx`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SplitGraph {
    EgoEncoder,
    NbrEncoder,
    Head,
}

impl SplitGraph {
    const ALL: [SplitGraph; 3] = [
        SplitGraph::EgoEncoder,
        SplitGraph::NbrEncoder,
        SplitGraph::Head,
    ];

    /// The part's name in its file name and its `part` metadata.
    fn part(self) -> &'static str {
        match self {
            SplitGraph::EgoEncoder => "ego_encoder",
            SplitGraph::NbrEncoder => "nbr_encoder",
            SplitGraph::Head => "head",
        }
    }

    /// The graph a split-graph file holds and the model file it was exported beside
    /// (`deeptrack.head.onnx`: the head of `deeptrack.onnx`), the inverse of [`part_path`].
    pub fn of_file(path: &Path) -> Option<(SplitGraph, std::path::PathBuf)> {
        let name = path.to_str()?;
        SplitGraph::ALL.into_iter().find_map(|g| {
            let stem = name.strip_suffix(&format!(".{}.onnx", g.part()))?;
            Some((g, std::path::PathBuf::from(format!("{stem}.onnx"))))
        })
    }
}

/// Plans of the split graphs: ego and neighbour encoders ([N,16,2] -> [N,C]) and the head.
struct Parts {
    ego: EncoderRun,
    nbr: EncoderRun,
    head: HeadRun,
    enc_dim: usize,
    /// Scene-level variant: the neighbour encoder takes histories in their own frame and the head a
    /// fourth input, each neighbour's t0 offset from the ego ([B, n_slots, 2]).
    own_frame: bool,
}

/// Batch sizes compiled for the encoders (a tick encodes every ego and every occupied slot). Larger
/// plans run slower per row on this model: at 256 rows the activations outgrow the core's L2 cache
/// (measured 2-3x more time per row than at 64, docs/benchmarks.md), so big batches run as chunks of 64.
const ENCODER_BUCKETS: &[usize] = &[1, 8, 32, 64];

/// Reads an ONNX file's protobuf and its `metadata_props` as a map.
fn read_proto(path: &Path) -> Result<(tract_onnx::pb::ModelProto, HashMap<String, String>)> {
    let proto = tract_onnx::onnx()
        .proto_model_for_path(path)
        .with_context(|| format!("reading ONNX model {}", path.display()))?;
    let md = proto
        .metadata_props
        .iter()
        .map(|e| (e.key.clone(), e.value.clone()))
        .collect();
    Ok((proto, md))
}

/// Where the split graph `part` of the dense graph `dense` lies: `<stem>.<part>.onnx` (the rule of
/// `export.part_path` in training).
fn part_path(dense: &Path, part: &str) -> std::path::PathBuf {
    std::path::PathBuf::from(format!(
        "{}.{part}.onnx",
        dense.with_extension("").display()
    ))
}

/// One split graph as loaded: the graph, its protobuf and metadata, encoding width and frame.
struct Part {
    graph: InferenceModel,
    proto: tract_onnx::pb::ModelProto,
    md: HashMap<String, String>,
    enc_dim: usize,
    own_frame: bool,
}

fn load_part(path: &Path, dense_md: &HashMap<String, String>, part: &str) -> Result<Part> {
    let onnx = tract_onnx::onnx().with_ignore_value_info(true);
    let (proto, md) = read_proto(path)?;
    ensure!(
        md.get("part").map(String::as_str) == Some(part),
        "{} is not the {part} part",
        path.display()
    );
    for k in ["model_version", "training_data_sha256", "model_config"] {
        ensure!(
            md.get(k) == dense_md.get(k),
            "{} was exported from another model ({k} differs)",
            path.display()
        );
    }
    let c: usize = md
        .get("encoding_dim")
        .context("part lacks encoding_dim")?
        .parse()?;
    Ok(Part {
        own_frame: own_frame(&md, path)?,
        graph: onnx.model_for_proto_model(&proto)?,
        proto,
        md,
        enc_dim: c,
    })
}

/// Whether a graph's neighbour encoder takes histories in their own frame (`nbr_frame = own`: the
/// scene-level variant) rather than the ego's.
fn own_frame(md: &HashMap<String, String>, path: &Path) -> Result<bool> {
    match md.get("nbr_frame").map(String::as_str) {
        None | Some("ego") => Ok(false),
        Some("own") => Ok(true),
        Some(other) => bail!("{}: unknown nbr_frame {other:?}", path.display()),
    }
}

fn plans_for(
    model: &InferenceModel,
    buckets: &[usize],
    facts: impl Fn(usize) -> Vec<Vec<usize>>,
) -> Result<Plans> {
    let mut out = Vec::new();
    for &b in buckets {
        let mut m = model.clone();
        for (i, shape) in facts(b).into_iter().enumerate() {
            m = m.with_input_fact(i, f32::fact(shape).into())?;
        }
        out.push((
            b,
            m.into_optimized()
                .with_context(|| format!("optimizing for batch {b}"))?
                .into_runnable()?,
        ));
    }
    Ok(out)
}

/// Runs `n` rows through fixed-batch plans, padding the last chunk; `inputs(start, len, bucket)`
/// builds the input tensors of one chunk; returns the concatenated first output, `out_row` floats a row.
fn run_chunked(
    plans: &[(usize, Plan)],
    n: usize,
    out_row: usize,
    inputs: impl Fn(usize, usize, usize) -> Result<TVec<TValue>>,
) -> Result<Vec<f32>> {
    let mut out = Vec::with_capacity(n * out_row);
    let mut start = 0;
    while start < n {
        let rest = n - start;
        let (b, plan) = plans
            .iter()
            .find(|(b, _)| *b >= rest)
            .unwrap_or_else(|| plans.last().unwrap());
        let len = rest.min(*b);
        let res = plan.run(inputs(start, len, *b)?)?;
        let view = res[0].try_as_plain_ram()?;
        out.extend_from_slice(&view.as_slice::<f32>()?[..len * out_row]);
        start += len;
    }
    Ok(out)
}

/// Reads only the metadata of an ONNX file (fast; used by `replay` and at start).
pub fn read_metadata(path: &Path) -> Result<HashMap<String, String>> {
    Ok(read_proto(path)?.1)
}

impl Model {
    /// Loads and optimizes the model for each batch size in `buckets`.
    pub fn load(path: &Path, buckets: &[usize]) -> Result<Model> {
        Self::load_with(path, buckets, RustParts::ALL)
    }

    /// The same, with only the `rust` parts run in Rust (for comparisons: `bench_infer
    /// --beside-tract`).
    pub fn load_with(path: &Path, buckets: &[usize], rust: RustParts) -> Result<Model> {
        ensure!(
            path.exists(),
            "model file {} does not exist",
            path.display()
        );
        let onnx = tract_onnx::onnx().with_ignore_value_info(true);
        let (proto, metadata) = read_proto(path)?;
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
        let parts = Self::load_parts(path, &metadata, &iface, &buckets, rust)?;
        let mut model = Model {
            iface,
            metadata,
            plans,
            parts,
        };
        if model.parts.is_none() && rust == RustParts::ALL {
            model.parts = model.parts_from_dense(&proto, path)?;
        }
        Ok(model)
    }

    /// The split path read from the dense graph itself, for a model shipped without its split
    /// graphs: the dense graph's initializers are the three parts' under the export's module names
    /// (`ego.`, `nbr.`, `head.`). Served only when every part has the form the Rust code knows and the
    /// whole path agrees with tract running the dense graph on probe inputs (`probe_inputs`); else
    /// tract runs the dense graph, as before.
    fn parts_from_dense(
        &self,
        proto: &tract_onnx::pb::ModelProto,
        path: &Path,
    ) -> Result<Option<Parts>> {
        let (iface, md) = (&self.iface, &self.metadata);
        let scope = |prefix, shared| Scope {
            proto,
            prefix,
            shared,
        };
        let (h, own) = (iface.hist_len, own_frame(md, path)?);
        let (Some(ego), Some(nbr)) = (
            or_tract(Encoder::from_graph(scope("ego.", None), md, h), "encoder"),
            or_tract(
                Encoder::from_graph(scope("nbr.", Some("ego.")), md, h),
                "encoder",
            ),
        ) else {
            return Ok(None);
        };
        let c = ego.out_dim();
        let form = md.get("graph_form").map(String::as_str);
        let Some((dec, _)) = or_tract(
            Decoder::from_head(scope("head.", None), form, iface.fut_len),
            "decoder",
        ) else {
            return Ok(None);
        };
        let grid = (iface.grid_lanes, iface.grid_cells);
        let inter = Interaction::from_head(scope("head.", None), grid, c, own, dec.gx_width());
        let Some(inter) = or_tract(inter, "interaction").filter(|_| nbr.out_dim() == c) else {
            return Ok(None);
        };
        let parts = Parts {
            ego: EncoderRun::Rust(Box::new(ego)),
            nbr: EncoderRun::Rust(Box::new(nbr)),
            head: HeadRun::Rust(Box::new(inter), dec),
            enc_dim: c,
            own_frame: own,
        };
        let probe = probe_inputs(iface);
        let flat = |g: Vec<Vec<Gaussian>>| -> Vec<f32> {
            g.iter().flatten().flat_map(Gaussian::fields).collect()
        };
        let want = flat(self.predict_dense(&probe)?);
        let got = flat(self.predict_split(&parts, &probe)?);
        let worst = worst_difference(&want, &got);
        if worst.is_finite() && worst <= 1e-4 {
            return Ok(Some(parts));
        }
        tracing::warn!(
            worst,
            "the Rust parts read from the dense graph disagree with it on the probe; tract runs it"
        );
        Ok(None)
    }

    /// Loads `<stem>.{ego_encoder,nbr_encoder,head}.onnx` when all three are beside the model.
    fn load_parts(
        path: &Path,
        md: &HashMap<String, String>,
        iface: &Interface,
        buckets: &[usize],
        rust: RustParts,
    ) -> Result<Option<Parts>> {
        let [pe, pn, ph] = SplitGraph::ALL.map(|g| part_path(path, g.part()));
        if !(pe.exists() && pn.exists() && ph.exists()) {
            return Ok(None);
        }
        let ego = load_part(&pe, md, SplitGraph::EgoEncoder.part())?;
        let nbr = load_part(&pn, md, SplitGraph::NbrEncoder.part())?;
        let head = load_part(&ph, md, SplitGraph::Head.part())?;
        let head_run = Self::head_run(&head, iface, buckets, rust)?;
        Ok(Some(Parts {
            ego: Self::encoder_run(&ego, iface, rust.encoders)?,
            nbr: Self::encoder_run(&nbr, iface, rust.encoders)?,
            head: head_run,
            enc_dim: head.enc_dim,
            own_frame: head.own_frame,
        }))
    }

    /// An encoder graph run in Rust when it has the known form and the two agree on probe histories
    /// (`probe_histories`), else tract's plans of it.
    fn encoder_run(part: &Part, iface: &Interface, rust: bool) -> Result<EncoderRun> {
        let h = iface.hist_len;
        let facts = |b: usize| vec![vec![b, h, 2]];
        let rust = match rust {
            true => or_tract(
                Encoder::from_graph(Scope::whole(&part.proto), &part.md, h),
                "encoder",
            ),
            false => None,
        };
        let Some(enc) = rust.filter(|e| e.out_dim() == part.enc_dim) else {
            return Ok(EncoderRun::Tract(plans_for(
                &part.graph,
                ENCODER_BUCKETS,
                facts,
            )?));
        };
        let probe = probe_histories(h, iface.dt_s as f32, 12);
        let hists: Vec<&[[f32; 2]]> = probe.iter().map(Vec::as_slice).collect();
        let whole = EncoderRun::Tract(plans_for(&part.graph, &[hists.len()], facts)?);
        let want = whole.encode(&hists, h, part.enc_dim)?;
        let got = enc.run(&hists)?;
        let worst = worst_difference(&want, &got);
        if worst.is_finite() && worst <= 1e-4 {
            return Ok(EncoderRun::Rust(Box::new(enc)));
        }
        tracing::warn!(
            worst,
            part = part.md.get("part").map(String::as_str).unwrap_or("?"),
            "the Rust encoder disagrees with its graph on the probe; tract runs it"
        );
        Ok(EncoderRun::Tract(plans_for(
            &part.graph,
            ENCODER_BUCKETS,
            facts,
        )?))
    }

    /// The head: all in Rust when its graph has the known form and the Rust interaction and decoder
    /// agree with the whole graph on a probe batch; else tract up to `gx` and the Rust decoder when
    /// that agrees; else the whole graph in tract.
    fn head_run(
        head: &Part,
        iface: &Interface,
        buckets: &[usize],
        rust: RustParts,
    ) -> Result<HeadRun> {
        let (s, c, own) = (iface.n_slots(), head.enc_dim, head.own_frame);
        let facts = |b: usize| {
            let mut f = vec![vec![b, c], vec![b, s, c], vec![b, s]];
            if own {
                f.push(vec![b, s, 2]);
            }
            f
        };
        let form = head
            .md
            .get("graph_form")
            .map(String::as_str)
            .filter(|_| rust.decoder);
        let Some((dec, gx)) = or_tract(
            Decoder::from_head(Scope::whole(&head.proto), form, iface.fut_len),
            "decoder",
        ) else {
            return Ok(HeadRun::Tract(plans_for(&head.graph, buckets, facts)?));
        };
        let probe = HeadInputs::probe(s, c, own, 5);
        let whole = plans_for(&head.graph, &[probe.rows], facts)?;
        let want = run_chunked(&whole, probe.rows, iface.fut_len * 5, |st, len, bk| {
            probe.tensors(s, c, st, len, bk)
        })?;
        let grid = (iface.grid_lanes, iface.grid_cells);
        let inter = match rust.interaction {
            true => or_tract(
                Interaction::from_head(Scope::whole(&head.proto), grid, c, own, dec.gx_width()),
                "interaction",
            ),
            false => None,
        };
        if let Some(inter) = inter {
            let got = dec.run(&mut inter.run(&probe.batch())?, &probe.ego_enc, c)?;
            let worst = worst_difference(&want, &got);
            if worst.is_finite() && worst <= 1e-4 {
                return Ok(HeadRun::Rust(Box::new(inter), dec));
            }
            tracing::warn!(
                worst,
                "the Rust interaction disagrees with the head graph on the probe; tract runs it"
            );
        }
        let cut = head.graph.clone().with_outputs_by_name([gx.as_str()])?;
        let plans = plans_for(&cut, buckets, facts)?;
        let mut got = run_chunked(&plans, probe.rows, dec.gx_width(), |st, len, bk| {
            probe.tensors(s, c, st, len, bk)
        })?;
        let got = dec.run(&mut got, &probe.ego_enc, c)?;
        let worst = worst_difference(&want, &got);
        if worst.is_finite() && worst <= 1e-4 {
            return Ok(HeadRun::TractToGx(plans, dec));
        }
        tracing::warn!(
            worst,
            "the Rust decoder disagrees with the head graph on the probe; tract runs the whole head"
        );
        Ok(HeadRun::Tract(plans_for(&head.graph, buckets, facts)?))
    }

    /// Whether the split (occupied slots only) path is in use.
    pub fn is_split(&self) -> bool {
        self.parts.is_some()
    }

    /// Whether the split path encodes each vehicle once per tick (a model with `nbr_frame = own`).
    pub fn is_scene_level(&self) -> bool {
        self.parts.as_ref().is_some_and(|p| p.own_frame)
    }

    /// Whether the split path runs the head's LSTM decoder in Rust (`model/decoder.rs`) rather than
    /// in tract: the head graph has the known form and agreed with it on the load-time probe.
    pub fn decoder_in_rust(&self) -> bool {
        self.parts
            .as_ref()
            .is_some_and(|p| !matches!(p.head, HeadRun::Tract(_)))
    }

    /// Whether the split path runs the head's interaction in Rust too (`model/interaction.rs`), so
    /// that tract runs nothing of the head.
    pub fn interaction_in_rust(&self) -> bool {
        self.parts
            .as_ref()
            .is_some_and(|p| matches!(p.head, HeadRun::Rust(..)))
    }

    /// Whether the split path runs both encoders in Rust (`model/encoder.rs`): their graphs have the
    /// known form and agreed with tract on the load-time probe.
    pub fn encoders_in_rust(&self) -> bool {
        self.parts.as_ref().is_some_and(|p| {
            matches!(p.ego, EncoderRun::Rust(_)) && matches!(p.nbr, EncoderRun::Rust(_))
        })
    }

    /// The neighbour-encoder rows the split path runs for `inputs`: each occupied slot, or with a
    /// scene-level model each distinct neighbour track once (None: the dense graph, which encodes
    /// every slot). A batch whose neighbours lie outside it encodes them too, so the floor of that
    /// batch counts these rows (`examples/bench_infer`).
    pub fn neighbour_rows(&self, inputs: &[ModelInput]) -> Result<Option<usize>> {
        let Some(p) = &self.parts else {
            return Ok(None);
        };
        let er = encoder_rows(inputs, self.iface.n_slots(), p.own_frame)?;
        Ok(Some(er.rows.len()))
    }

    /// Drops the split graphs: every tick then runs the dense graph (for comparisons).
    pub fn dense_only(mut self) -> Model {
        self.parts = None;
        self
    }

    /// Largest compiled batch size.
    pub fn max_batch(&self) -> usize {
        self.plans.last().map(|p| p.0).unwrap_or(1)
    }

    /// Predicts every input (split path when available, else the dense graph).
    pub fn predict(&self, inputs: &[ModelInput]) -> Result<Vec<Vec<Gaussian>>> {
        match &self.parts {
            Some(p) => self.predict_split(p, inputs),
            None => self.predict_dense(inputs),
        }
    }

    /// Encodes the egos and only the occupied neighbour slots, scatters them into the grid, runs the
    /// head. With a scene-level model each neighbour is encoded once, from its own input's ego history.
    fn predict_split(&self, p: &Parts, inputs: &[ModelInput]) -> Result<Vec<Vec<Gaussian>>> {
        let (h, s, c, f) = (
            self.iface.hist_len,
            self.iface.n_slots(),
            p.enc_dim,
            self.iface.fut_len,
        );
        let b = inputs.len();
        for inp in inputs {
            ensure!(inp.fits(&self.iface), "bad input shape");
        }
        let egos: Vec<&[[f32; 2]]> = inputs.iter().map(|i| i.ego.as_slice()).collect();
        let ego_enc = p.ego.encode(&egos, h, c)?;
        let er = encoder_rows(inputs, s, p.own_frame)?;
        let rows: Vec<&[[f32; 2]]> = er.rows.iter().map(|r| &**r).collect();
        let nbr_enc = p.nbr.encode(&rows, h, c)?;
        let mut grid = vec![0f32; b * s * c];
        for &(o, k) in &er.occupied {
            grid[o * c..(o + 1) * c].copy_from_slice(&nbr_enc[k * c..(k + 1) * c]);
        }
        let head = HeadInputs {
            rows: b,
            ego_enc,
            grid,
            mask: inputs.iter().flat_map(|i| i.mask.iter().copied()).collect(),
            offset: p.own_frame.then_some(er.offset),
        };
        Ok(self
            .run_head(p, &head)?
            .chunks(f * 5)
            .map(|row| row.chunks(5).map(gaussian).collect())
            .collect())
    }

    /// The head on a batch, by the engine chosen at load: `[rows, fut_len * 5]`.
    fn run_head(&self, p: &Parts, head: &HeadInputs) -> Result<Vec<f32>> {
        let (s, c, f) = (self.iface.n_slots(), p.enc_dim, self.iface.fut_len);
        let run = |plans, width| {
            run_chunked(plans, head.rows, width, |st, len, bk| {
                head.tensors(s, c, st, len, bk)
            })
        };
        match &p.head {
            HeadRun::Rust(inter, d) => d.run(&mut inter.run(&head.batch())?, &head.ego_enc, c),
            HeadRun::TractToGx(plans, d) => d.run(&mut run(plans, d.gx_width())?, &head.ego_enc, c),
            HeadRun::Tract(plans) => run(plans, f * 5),
        }
    }

    /// One graph of the split path alone, on that graph's own inputs (flat, in its input order,
    /// `rows` in the batch), run by the engine the daemon serves it with: what `time_graph --engine
    /// daemon` times beside tract and onnxruntime on the same inputs. Returns the graph's output.
    pub fn run_split_graph(
        &self,
        graph: SplitGraph,
        inputs: &[&[f32]],
        rows: usize,
    ) -> Result<Vec<f32>> {
        let p = self
            .parts
            .as_ref()
            .context("the model has no split graphs")?;
        let (h, s, c) = (self.iface.hist_len, self.iface.n_slots(), p.enc_dim);
        let width = |k: usize| inputs.get(k).map_or(0, |v| v.len());
        match graph {
            SplitGraph::EgoEncoder | SplitGraph::NbrEncoder => {
                ensure!(
                    width(0) == rows * h * 2,
                    "an encoder takes [{rows}, {h}, 2]"
                );
                let points: Vec<[f32; 2]> = inputs[0].chunks(2).map(|p| [p[0], p[1]]).collect();
                let hists: Vec<&[[f32; 2]]> = points.chunks(h).collect();
                let enc = if graph == SplitGraph::EgoEncoder {
                    &p.ego
                } else {
                    &p.nbr
                };
                enc.encode(&hists, h, c)
            }
            SplitGraph::Head => {
                let own = p.own_frame;
                ensure!(
                    width(0) == rows * c
                        && width(1) == rows * s * c
                        && width(2) == rows * s
                        && (!own || width(3) == rows * s * 2),
                    "the head's inputs for {rows} rows"
                );
                let head = HeadInputs {
                    rows,
                    ego_enc: inputs[0].to_vec(),
                    grid: inputs[1].to_vec(),
                    mask: inputs[2].to_vec(),
                    offset: own.then(|| inputs[3].to_vec()),
                };
                self.run_head(p, &head)
            }
        }
    }

    /// The dense graph: all 39 slots encoded, chunks of the bucket sizes, the last one padded.
    fn predict_dense(&self, inputs: &[ModelInput]) -> Result<Vec<Vec<Gaussian>>> {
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
            ensure!(inp.fits(&self.iface), "bad input shape");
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
        Ok(flat[..inputs.len() * f * 5]
            .chunks(f * 5)
            .map(|row| row.chunks(5).map(gaussian).collect())
            .collect())
    }
}

/// The head's inputs for a batch: ego encodings [B, c], the grid of neighbour encodings [B, s, c]
/// (zero at empty slots), the mask [B, s] and, own frame only, the t0 offsets [B, s, 2].
struct HeadInputs {
    rows: usize,
    ego_enc: Vec<f32>,
    grid: Vec<f32>,
    mask: Vec<f32>,
    offset: Option<Vec<f32>>,
}

impl HeadInputs {
    /// The batch as the Rust interaction takes it.
    fn batch(&self) -> interaction::Batch<'_> {
        interaction::Batch {
            ego_enc: &self.ego_enc,
            grid: &self.grid,
            mask: &self.mask,
            offset: self.offset.as_deref(),
        }
    }

    /// Tensors of rows `st..st + len`, padded with zero rows to the plan's batch `bk`.
    fn tensors(
        &self,
        s: usize,
        c: usize,
        st: usize,
        len: usize,
        bk: usize,
    ) -> Result<TVec<TValue>> {
        let pad = |src: &[f32], w: usize| {
            let mut v = vec![0f32; bk * w];
            v[..len * w].copy_from_slice(&src[st * w..(st + len) * w]);
            v
        };
        let mut t: TVec<TValue> = tvec!(
            Tensor::from_shape(&[bk, c], &pad(&self.ego_enc, c))?.into(),
            Tensor::from_shape(&[bk, s, c], &pad(&self.grid, s * c))?.into(),
            Tensor::from_shape(&[bk, s], &pad(&self.mask, s))?.into(),
        );
        if let Some(off) = &self.offset {
            t.push(Tensor::from_shape(&[bk, s, 2], &pad(off, s * 2))?.into());
        }
        Ok(t)
    }

    /// Deterministic inputs of the range a tick feeds (encodings in [-1, 1], half the slots
    /// occupied, offsets up to 30 m, zero at empty slots), for the load-time decoder check.
    fn probe(s: usize, c: usize, own: bool, rows: usize) -> HeadInputs {
        let mut next = probe_noise(0x2545_f491);
        let mask: Vec<f32> = (0..rows * s)
            .map(|k| ((k * 7 + k / s) % 2) as f32)
            .collect();
        let ego_enc = (0..rows * c).map(|_| next()).collect();
        let grid = (0..rows * s * c).map(|k| next() * mask[k / c]).collect();
        let offset = own.then(|| {
            (0..rows * s * 2)
                .map(|k| 30.0 * next() * mask[k / 2])
                .collect()
        });
        HeadInputs {
            rows,
            ego_enc,
            grid,
            mask,
            offset,
        }
    }
}

/// A Rust part read from a graph, or `None` (tract runs that part) when the graph declares the known
/// form but its weights do not have the expected names or shapes: a model tract can run is served.
fn or_tract<T>(part: Result<Option<T>>, what: &str) -> Option<T> {
    part.unwrap_or_else(|e| {
        tracing::warn!(error = %format!("{e:#}"), "the Rust {what} cannot read its graph; tract runs it");
        None
    })
}

/// The largest difference of `got` from `want`, relative to 1 + |want| (the load-time probes' measure).
fn worst_difference(want: &[f32], got: &[f32]) -> f32 {
    if want.len() != got.len() {
        return f32::INFINITY;
    }
    want.iter()
        .zip(got)
        .map(|(a, b)| (a - b).abs() / (1.0 + a.abs()))
        .fold(0f32, f32::max)
}

/// The load-time probes' numbers: a xorshift sequence from `seed`, uniform in [-1, 1].
fn probe_noise(mut state: u32) -> impl FnMut() -> f32 {
    move || {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        state as f32 / u32::MAX as f32 * 2.0 - 1.0
    }
}

/// Deterministic histories of the kind the encoders see, for the load-time encoder check: `rows`
/// tracks of `h` points `dt` apart ending at the origin (own frame) or, every third one, at an
/// offset of up to 60 m (ego frame), at speeds of -5 to 45 m/s with lateral drift, acceleration and
/// 10 cm of jitter; one is a stopped vehicle.
fn probe_histories(h: usize, dt: f32, rows: usize) -> Vec<Vec<[f32; 2]>> {
    let mut next = probe_noise(0x9e37_79b9);
    (0..rows)
        .map(|r| {
            let (vy, vx, ay) = (20.0 + 25.0 * next(), 1.5 * next(), 3.0 * next());
            let off = match r % 3 {
                2 => [7.0 * next(), 60.0 * next()],
                _ => [0.0, 0.0],
            };
            let moving = if r == 0 { 0.0 } else { 1.0 };
            (0..h)
                .map(|k| {
                    let t = (k as f32 - (h - 1) as f32) * dt;
                    let jitter = if k + 1 == h { 0.0 } else { 0.1 };
                    [
                        off[0] + moving * (vx * t + jitter * next()),
                        off[1] + moving * (vy * t + 0.5 * ay * t * t + jitter * next()),
                    ]
                })
                .collect()
        })
        .collect()
}

/// Whole inputs for the dense graph's load-time probe: four egos (`probe_histories`' rows without
/// an offset, which end at the origin as an ego's must) with 2, 5, 8 and 11 occupied slots, each
/// holding one of the offset rows; the ego's own slot stays empty.
fn probe_inputs(iface: &Interface) -> Vec<ModelInput> {
    let (s, rows) = (
        iface.n_slots(),
        probe_histories(iface.hist_len, iface.dt_s as f32, 12),
    );
    (0..4)
        .map(|i| {
            let mut m = ModelInput::empty(iface);
            m.ego = rows[3 * i].clone();
            for k in 0..2 + 3 * i {
                let slot = (7 * k + i) % s;
                if slot != iface.ego_slot() {
                    m.nbr[slot] = rows[(3 * k + 2) % rows.len()].clone();
                    m.mask[slot] = 1.0;
                }
            }
            m
        })
        .collect()
}

/// What the neighbour encoder runs on for one batch of inputs.
struct EncoderRows<'a> {
    /// Histories to encode, each once.
    rows: Vec<std::borrow::Cow<'a, [[f32; 2]]>>,
    /// For every occupied slot (`ego * n_slots + slot`), the row holding its encoding.
    occupied: Vec<(usize, usize)>,
    /// Own frame only: each occupied slot's t0 offset from the ego, [B * n_slots * 2] (else empty).
    offset: Vec<f32>,
}

/// Whether `own` (a history relative to its own t0 position) is `pair` (the same history relative to
/// some ego) shifted by `last`, the pair's t0 point: guards the scene-level path against a source index
/// that does not belong to the slice it was given.
fn same_track(own: &[[f32; 2]], pair: &[[f32; 2]], last: [f32; 2]) -> bool {
    own.len() == pair.len()
        && own.iter().zip(pair).all(|(p, q)| {
            (p[0] - (q[0] - last[0])).abs() < 1e-3 && (p[1] - (q[1] - last[1])).abs() < 1e-3
        })
}

/// Plans the neighbour encoder's rows. Ego frame: one row per occupied (ego, slot) pair. Own frame
/// (scene-level model): a neighbour whose source input is in the batch is the ego history of that
/// input — its history relative to its own t0 position — so it is encoded once however many egos
/// see it. A neighbour whose source lies outside the batch (a caller predicting a scene in chunks)
/// gets its own-frame history computed from the pair, and is encoded once too: later pairs naming
/// the same source share that row where their own-frame history is the same. A neighbour without a
/// source gets a row of its own.
fn encoder_rows(inputs: &[ModelInput], s: usize, own: bool) -> Result<EncoderRows<'_>> {
    use std::borrow::Cow;
    let b = inputs.len();
    let mut rows: Vec<Cow<'_, [[f32; 2]]>> = Vec::new();
    let mut occupied = Vec::new();
    let mut offset = vec![0f32; if own { b * s * 2 } else { 0 }];
    let mut row_of_src: Vec<Option<usize>> = vec![None; if own { b } else { 0 }];
    // sources outside the batch: at most one entry per occupied slot of the batch
    let mut row_of_outside: HashMap<u32, usize> = HashMap::new();
    for (i, inp) in inputs.iter().enumerate() {
        for (j, m) in inp.mask.iter().enumerate() {
            if *m == 0.0 {
                continue;
            }
            let o = i * s + j;
            if !own {
                occupied.push((o, rows.len()));
                rows.push(Cow::Borrowed(inp.nbr[j].as_slice()));
                continue;
            }
            let last = *inp.nbr[j].last().context("empty history")?;
            offset[o * 2..o * 2 + 2].copy_from_slice(&last);
            let src = inp.nbr_src.get(j).copied().flatten();
            let inside = src
                .map(|k| k as usize)
                .filter(|&k| k < b && same_track(&inputs[k].ego, &inp.nbr[j], last));
            let r = if let Some(k) = inside {
                *row_of_src[k].get_or_insert_with(|| {
                    rows.push(Cow::Borrowed(inputs[k].ego.as_slice()));
                    rows.len() - 1
                })
            } else {
                let shared = src
                    .filter(|&k| k as usize >= b)
                    .and_then(|k| row_of_outside.get(&k))
                    .copied()
                    .filter(|&r| same_track(&rows[r], &inp.nbr[j], last));
                match shared {
                    Some(r) => r,
                    None => {
                        let hist = inp.nbr[j]
                            .iter()
                            .map(|q| [q[0] - last[0], q[1] - last[1]])
                            .collect::<Vec<_>>();
                        rows.push(Cow::Owned(hist));
                        if let Some(k) = src.filter(|&k| k as usize >= b) {
                            row_of_outside.entry(k).or_insert(rows.len() - 1);
                        }
                        rows.len() - 1
                    }
                }
            };
            occupied.push((o, r));
        }
    }
    Ok(EncoderRows {
        rows,
        occupied,
        offset,
    })
}

fn gaussian(o: &[f32]) -> Gaussian {
    Gaussian {
        mu_x: o[0],
        mu_y: o[1],
        sigma_x: o[2],
        sigma_y: o[3],
        rho: o[4],
    }
}

impl Gaussian {
    /// The five numbers in the graphs' order (`pred_fields`: mu_x, mu_y, sigma_x, sigma_y, rho),
    /// the inverse of reading a `pred` row.
    pub fn fields(&self) -> [f32; 5] {
        [self.mu_x, self.mu_y, self.sigma_x, self.sigma_y, self.rho]
    }
}

/// The sha-256 of a file, in hex.
pub fn sha256_file(path: &Path) -> Result<String> {
    use sha2::{Digest, Sha256};
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::{build_inputs, Resampled};

    /// Three vehicles side by side in three lanes at constant speed: each is the others' neighbour.
    fn three(iface: &Interface) -> Vec<ModelInput> {
        let ids = ["a", "b", "c"];
        let parts: Vec<Resampled<'_>> = ids
            .iter()
            .enumerate()
            .map(|(k, id)| Resampled {
                id,
                lane: k as i32 + 1,
                carriageway: 0,
                hist: (0..iface.hist_len)
                    .map(|t| {
                        (
                            3.7 * k as f64 + 1.85,
                            100.0 + 5.0 * k as f64 + (4.0 + k as f64) * t as f64,
                        )
                    })
                    .collect(),
                coasted_s: 0.0,
            })
            .collect();
        build_inputs(&parts, iface, &mut Default::default())
    }

    /// A snapshot allocates only the occupied slots' histories, and an input fits the graphs
    /// only with a whole history in each occupied slot.
    #[test]
    fn only_occupied_slots_hold_a_history_and_each_must_be_whole() {
        let iface = crate::grid::tests_support::iface();
        let inputs = three(&iface);
        for inp in &inputs {
            assert!(inp.fits(&iface));
            for (n, m) in inp.nbr.iter().zip(&inp.mask) {
                assert_eq!(n.len(), if *m == 0.0 { 0 } else { iface.hist_len });
            }
        }
        let mut short = inputs[1].clone();
        let slot = short.mask.iter().position(|m| *m != 0.0).unwrap();
        short.nbr[slot].pop();
        assert!(!short.fits(&iface));
        short.mask[slot] = 0.0;
        assert!(
            short.fits(&iface),
            "an unoccupied slot's history is not read"
        );
    }

    /// The load-time probe guards the Rust head: the shipped head passes it whole; a head whose
    /// interaction weights differ from what its graph computes (a first-convolution bias moved by
    /// 0.01) keeps only the Rust decoder; one whose decoder differs (an output bias moved by 1 cm),
    /// or a head of another graph form, gets tract for the whole head.
    #[test]
    fn the_rust_head_serves_only_a_graph_it_agrees_with() {
        let dense = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/deeptrack.onnx");
        let md = read_metadata(&dense).unwrap();
        let iface = Interface::from_metadata(&md).unwrap();
        let head_path = part_path(&dense, "head");
        let run =
            |part: &Part, rust: RustParts| Model::head_run(part, &iface, &[1, 8], rust).unwrap();
        let head = load_part(&head_path, &md, "head").unwrap();
        assert!(
            matches!(run(&head, RustParts::ALL), HeadRun::Rust(..)),
            "the shipped head has the known form"
        );
        let no_inter = RustParts {
            interaction: false,
            ..RustParts::ALL
        };
        assert!(matches!(run(&head, no_inter), HeadRun::TractToGx(p, _) if p.len() == 2));

        let moved = |name: &str, by: f32| {
            let mut part = load_part(&head_path, &md, "head").unwrap();
            let graph = part.proto.graph.as_mut().unwrap();
            let t = graph
                .initializer
                .iter_mut()
                .find(|t| t.name == name)
                .unwrap();
            let x = f32::from_le_bytes(t.raw_data[..4].try_into().unwrap()) + by;
            t.raw_data[..4].copy_from_slice(&x.to_le_bytes());
            part
        };
        assert!(
            matches!(
                run(&moved("inter.b1", 0.01), RustParts::ALL),
                HeadRun::TractToGx(..)
            ),
            "an interaction that disagrees with its graph is not served"
        );
        assert!(
            matches!(run(&moved("op_b", 0.01), RustParts::ALL), HeadRun::Tract(_)),
            "a decoder that disagrees with its graph is not served"
        );

        let mut other = load_part(&head_path, &md, "head").unwrap();
        other.md.insert("graph_form".into(), "torch".into());
        assert!(matches!(run(&other, RustParts::ALL), HeadRun::Tract(p) if p.len() == 2));
    }

    /// The load-time probe guards the Rust encoders: both shipped encoders pass it; an encoder
    /// graph whose weights differ from what the Rust code computes (one bias of the last block moved
    /// by 0.01), a graph of another form or one lacking a weight the Rust code reads is run by tract.
    #[test]
    fn the_rust_encoder_serves_only_a_graph_it_agrees_with() {
        let dense = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/deeptrack.onnx");
        let md = read_metadata(&dense).unwrap();
        let iface = Interface::from_metadata(&md).unwrap();
        let rust = |part: &Part| {
            matches!(
                Model::encoder_run(part, &iface, true).unwrap(),
                EncoderRun::Rust(_)
            )
        };
        for name in ["ego_encoder", "nbr_encoder"] {
            let path = part_path(&dense, name);
            assert!(
                rust(&load_part(&path, &md, name).unwrap()),
                "{name} has the known form"
            );

            let mut moved = load_part(&path, &md, name).unwrap();
            let graph = moved.proto.graph.as_mut().unwrap();
            let b = graph
                .initializer
                .iter_mut()
                .find(|t| t.name == "h2.pw2.b")
                .unwrap();
            let x = f32::from_le_bytes(b.raw_data[..4].try_into().unwrap()) + 0.01;
            b.raw_data[..4].copy_from_slice(&x.to_le_bytes());
            assert!(
                !rust(&moved),
                "{name}: an encoder that disagrees with its graph is not served"
            );

            let mut other = load_part(&path, &md, name).unwrap();
            other.md.insert("graph_form".into(), "torch".into());
            assert!(!rust(&other), "{name}: another graph form is left to tract");
            let mut lacking = load_part(&path, &md, name).unwrap();
            let graph = lacking.proto.graph.as_mut().unwrap();
            graph.initializer.retain(|t| t.name != "h1.dw.b");
            assert!(
                !rust(&lacking),
                "{name}: a graph without a known weight is left to tract, not refused"
            );
            let mut swish = load_part(&path, &md, name).unwrap();
            swish
                .md
                .insert("model_config".into(), r#"{"activation": "swish"}"#.into());
            assert!(!rust(&swish), "{name}: another activation is left to tract");
        }
    }

    /// The dense graph's Rust parts are served only as the graph tract runs: read from a graph
    /// whose weight differs from the plans' (a decoder bias moved by 0.01), that lacks a weight the
    /// Rust code reads, or without the encoders' shared velocity kernel, they are refused (tract
    /// then runs the dense graph), not served and not an error.
    #[test]
    fn the_dense_graphs_rust_parts_serve_only_what_agrees_with_it() {
        let dense = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/deeptrack.onnx");
        let model = Model::load(&dense, &[1, 8]).unwrap().dense_only();
        let (proto, _) = read_proto(&dense).unwrap();
        let served =
            |p: &tract_onnx::pb::ModelProto| model.parts_from_dense(p, &dense).unwrap().is_some();
        assert!(served(&proto), "the shipped dense graph has the known form");
        let mut moved = proto.clone();
        let t = (moved.graph.as_mut().unwrap().initializer.iter_mut())
            .find(|t| t.name == "head.op_b")
            .unwrap();
        let x = f32::from_le_bytes(t.raw_data[..4].try_into().unwrap()) + 0.01;
        t.raw_data[..4].copy_from_slice(&x.to_le_bytes());
        assert!(!served(&moved), "parts that disagree with the graph");
        for gone in ["nbr.h1.dw.b", "ego.kin_w", "head.w_hh", "head.inter.w1"] {
            let mut lacking = proto.clone();
            (lacking.graph.as_mut().unwrap().initializer).retain(|t| t.name != gone);
            assert!(!served(&lacking), "a dense graph without {gone}");
        }
    }

    /// A split graph's file names its part and the model beside it: the inverse of `part_path`.
    #[test]
    fn a_split_graph_file_names_its_part_and_model() {
        let dense = Path::new("models/faithful/deeptrack.onnx");
        for g in SplitGraph::ALL {
            let (got, model) = SplitGraph::of_file(&part_path(dense, g.part())).unwrap();
            assert_eq!((got, model.as_path()), (g, dense));
        }
        assert!(
            SplitGraph::of_file(dense).is_none(),
            "the dense graph is no part"
        );
        assert!(SplitGraph::of_file(Path::new("models/deeptrack.tail.onnx")).is_none());
    }

    /// A chunk of a tick's inputs (a caller predicting a scene in parts): a neighbour outside the
    /// chunk seen by several egos inside it is encoded once, from the first pair, as its own-frame
    /// history; a source index whose pairs disagree is not trusted.
    #[test]
    fn a_chunk_encodes_each_outside_neighbour_once() {
        let iface = crate::grid::tests_support::iface();
        let s = iface.n_slots();
        // 300 vehicles on 600 m of 6 lanes: 12 m apart in a lane, so the chunk's front row sees
        // vehicles outside it, each from up to three egos
        let (mut sc, g) = crate::synth::loaded_scene(300, &iface);
        let inputs = sc.snapshot(g).inputs;
        let chunk = &inputs[..36];
        let srcs: Vec<u32> = chunk
            .iter()
            .flat_map(|i| i.mask.iter().zip(&i.nbr_src))
            .filter(|(m, _)| **m != 0.0)
            .map(|(_, k)| k.expect("the daemon's inputs name each neighbour's source"))
            .collect();
        let outside: std::collections::HashSet<u32> =
            srcs.iter().copied().filter(|&k| k >= 36).collect();
        let inside: std::collections::HashSet<u32> =
            srcs.iter().copied().filter(|&k| k < 36).collect();
        let outside_pairs = srcs.iter().filter(|&&k| k >= 36).count();
        assert!(
            outside_pairs >= outside.len() + 6,
            "neighbours outside the chunk seen by several egos: {outside_pairs} pairs, {} vehicles",
            outside.len()
        );
        let rows = encoder_rows(chunk, s, true).unwrap();
        assert_eq!(rows.rows.len(), inside.len() + outside.len());
        assert_eq!(rows.occupied.len(), srcs.len());
        for &(o, r) in &rows.occupied {
            let n = &chunk[o / s].nbr[o % s];
            let last = n[n.len() - 1];
            assert!(
                same_track(&rows.rows[r], n, last),
                "slot {o} gets its own history"
            );
        }
        // the same source index on two different tracks: each gets its own row
        let mut wrong = chunk.to_vec();
        let k = outside.iter().next().copied().unwrap();
        for i in &mut wrong {
            for (src, m) in i.nbr_src.iter_mut().zip(&i.mask) {
                if *m != 0.0 && src.is_some_and(|q| q >= 36) {
                    *src = Some(k);
                }
            }
        }
        let mixed = encoder_rows(&wrong, s, true).unwrap();
        assert!(
            mixed.rows.len() > rows.rows.len(),
            "fewer shared rows, none wrong"
        );
        for &(o, r) in &mixed.occupied {
            let n = &wrong[o / s].nbr[o % s];
            assert!(same_track(&mixed.rows[r], n, n[n.len() - 1]));
        }
    }

    #[test]
    fn own_frame_encodes_each_neighbour_once_from_its_ego_history() {
        let iface = crate::grid::tests_support::iface();
        let inputs = three(&iface);
        let s = iface.n_slots();
        // a sees b, b sees a and c, c sees b: 4 pairs
        let pairs: usize = inputs
            .iter()
            .map(|i| i.mask.iter().filter(|m| **m != 0.0).count())
            .sum();
        assert_eq!(pairs, 4);
        let ego = encoder_rows(&inputs, s, false).unwrap();
        assert_eq!((ego.rows.len(), ego.occupied.len()), (4, 4));
        assert!(ego.offset.is_empty());
        let own = encoder_rows(&inputs, s, true).unwrap();
        assert_eq!(own.rows.len(), 3, "a, b and c once each");
        assert_eq!(own.occupied.len(), 4);
        for &(o, r) in &own.occupied {
            let (i, j) = (o / s, o % s);
            let n = &inputs[i].nbr[j];
            let last = n[n.len() - 1];
            // the encoded row is the neighbour's history relative to its own t0 position ...
            for (p, q) in own.rows[r].iter().zip(n) {
                assert!(
                    (p[0] - (q[0] - last[0])).abs() < 1e-4
                        && (p[1] - (q[1] - last[1])).abs() < 1e-4
                );
            }
            // ... and the offset its t0 position relative to the ego
            assert_eq!(&own.offset[o * 2..o * 2 + 2], &last);
        }
        // without sources (inputs built elsewhere) every pair is encoded, with the same rows
        let mut bare = inputs.clone();
        for i in &mut bare {
            i.nbr_src.iter_mut().for_each(|x| *x = None);
        }
        let fallback = encoder_rows(&bare, s, true).unwrap();
        // a source that is not the neighbour (a sub-slice of a tick's inputs) is not trusted
        let mut wrong = inputs.clone();
        wrong[0].nbr_src.iter_mut().flatten().for_each(|k| *k = 0);
        assert_eq!(encoder_rows(&wrong, s, true).unwrap().rows.len(), 4);
        assert_eq!(fallback.rows.len(), 4);
        assert_eq!(fallback.offset, own.offset);
        for (&(o1, r1), &(o2, r2)) in own.occupied.iter().zip(&fallback.occupied) {
            assert_eq!(o1, o2);
            for (p, q) in own.rows[r1].iter().zip(fallback.rows[r2].iter()) {
                assert!((p[0] - q[0]).abs() < 1e-4 && (p[1] - q[1]).abs() < 1e-4);
            }
        }
    }
}
