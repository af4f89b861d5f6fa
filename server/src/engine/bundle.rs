//! The model bundle: `manifest.json` and its graphs. Everything the server knows about a model comes
//! from here (input normalisation, padding, stride, plane rules, which graph feeds which head).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use bi3d_api::aggregate::{Aggregation, SgmParams};
use bi3d_api::request::Capabilities;
use bi3d_api::upscale::UpscaleRule;
use bi3d_api::PlaneRules;
use serde::Deserialize;

use super::EngineError;

pub const FORMAT: &str = "bi3d-bundle";
/// The bundle served when `--model` is not given (shipped in `models/`).
pub const DEFAULT_MODEL: &str = "bi3d-small-synth";

/// The newest bundle format this server reads; it reads every version from 1 up to it.
/// 2: a trunk may name a `pair_graph` run after FeatNet once per pair (the matching cost) and the
/// `pair_inputs` of it SegNet takes; the continuous head may name a `paper_graph` (`cdf=paper`).
pub const FORMAT_VERSION: u32 = 2;

#[derive(Debug, Clone, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub format_version: u32,
    pub name: String,
    #[serde(default)]
    pub description: String,
    pub input: InputSpec,
    pub feature_stride: u32,
    pub feature_channels: u32,
    pub max_disparity: u32,
    #[serde(default)]
    pub shared_trunk: bool,
    pub graphs: BTreeMap<String, GraphSpec>,
    pub trunks: BTreeMap<String, TrunkSpec>,
    pub heads: Heads,
    pub modes: Vec<String>,
    #[serde(default)]
    pub provenance: serde_json::Value,
    #[serde(default)]
    pub metrics: serde_json::Value,
    /// Graphs that stand in for float ones at another precision (`"int8"`: quantized SegNet), with
    /// how they were made and how far they move the answers.
    #[serde(default)]
    pub precisions: BTreeMap<String, PrecisionSpec>,
}

/// A precision's stand-in graphs: each trunk graph named in `graphs` (float name -> stand-in name)
/// runs as its stand-in, which takes and gives the same tensors.
#[derive(Debug, Clone, Deserialize)]
pub struct PrecisionSpec {
    pub graphs: BTreeMap<String, String>,
    /// How the stand-ins were made (tool, data, what stayed float): shown, not read.
    #[serde(default)]
    pub calibration: serde_json::Value,
    /// How far they moved the answers when they were made: shown, not read.
    #[serde(default)]
    pub guard: serde_json::Value,
}

#[derive(Debug, Clone, Deserialize)]
pub struct InputSpec {
    pub color: String,
    pub layout: String,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    pub pad: PadSpec,
}

#[derive(Debug, Clone, Deserialize)]
pub struct PadSpec {
    pub multiple: u32,
    pub side: String,
    pub value: f32,
    pub min_height: u32,
    pub min_width: u32,
}

#[derive(Debug, Clone, Deserialize)]
pub struct TensorSpec {
    pub name: String,
    pub dtype: String,
    pub shape: Vec<serde_json::Value>,
}

impl TensorSpec {
    /// Whether every dimension is a number.
    pub fn is_static(&self) -> bool {
        self.shape.iter().all(|d| d.is_u64())
    }

    /// The shape with each symbolic dimension (`R`, `P`, `H`, …) given by `symbol`.
    pub fn dims(&self, symbol: impl Fn(&str) -> Result<u64, String>) -> Result<Vec<u64>, String> {
        self.shape
            .iter()
            .map(|d| match (d.as_u64(), d.as_str()) {
                (Some(n), _) => Ok(n),
                (None, Some(s)) => symbol(s),
                _ => Err(format!("dimension {d} is neither a number nor a symbol")),
            })
            .collect()
    }
}

#[derive(Debug, Clone, Deserialize)]
pub struct GraphSpec {
    pub file: String,
    pub inputs: Vec<TensorSpec>,
    pub outputs: Vec<TensorSpec>,
    #[serde(default)]
    pub stage: String,
    /// What the graph computes, for a server that has a kernel for it (a per-pair graph's matching
    /// cost: [`super::cost::KernelSpec`]); the graph itself runs where none applies.
    #[serde(default)]
    pub kernel: Option<super::cost::KernelSpec>,
}

impl GraphSpec {
    pub fn has_input(&self, name: &str) -> bool {
        self.inputs.iter().any(|t| t.name == name)
    }
    pub fn has_output(&self, name: &str) -> bool {
        self.outputs.iter().any(|t| t.name == name)
    }
}

#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
pub struct TrunkSpec {
    pub featnet: String,
    pub segnet: String,
    /// The per-pair graph run right after FeatNet on its features (format 2: the matching cost).
    #[serde(default)]
    pub pair_graph: Option<String>,
    /// Its outputs `[R, C, h, w]` that SegNet also takes, computed once per pair (format 2).
    #[serde(default)]
    pub pair_inputs: Vec<String>,
    /// SegNet fills each plane's logits left of its first possible match (+ a margin) from that
    /// column, and takes `plane_pad_left` `[P]` for it: the padding columns left of each plane's image.
    #[serde(default)]
    pub left_border: Option<LeftBorder>,
    /// A graph that gives SegNet's logits from the canvas a server builds (its `kernel`:
    /// `plane_sweep_cues`, [`super::canvas::CanvasKernel`]): `canvas` `[P, Cin, h, w + max_shift]`
    /// (+ `plane_shift` and `plane_pad_left` with a left border) -> `logits`, the `segnet` graph's
    /// network after its gathers.
    #[serde(default)]
    pub segnet_canvas: Option<String>,
}

/// A trunk's left border: the margin past a plane's first possible match, in input pixels (what the
/// graph does with it is in the graph; the server only feeds `plane_pad_left`).
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
pub struct LeftBorder {
    pub margin: u32,
}

#[derive(Debug, Clone, Deserialize)]
pub struct HeadSpec {
    pub trunk: String,
    pub graph: String,
    pub plane_step: u32,
    pub max_disparity: u32,
    #[serde(default)]
    pub min_disparity: u32,
    #[serde(default)]
    pub range_multiple: Option<u32>,
    #[serde(default)]
    pub regularization: Option<String>,
    /// The paper's head (raw confidences + DispRefine), served for `cdf=paper`; same inputs/outputs.
    #[serde(default)]
    pub paper_graph: Option<String>,
    /// The binary head's guided filter, inside its graph.
    #[serde(default)]
    pub guided_filter: Option<GuidedFilterSpec>,
    /// The binary head's rule for upscaling small pairs (`upscale=auto`).
    #[serde(default)]
    pub upscale: Option<UpscaleRule>,
    /// σ's scale for what this head answers (quantized bins, the learned continuous head): fitted on
    /// generated scenes so that 68 % of the pixels are within 1σ (absent: 1, uncalibrated).
    #[serde(default)]
    pub uncertainty_scale: Option<f32>,
}

/// The binary head's guided filter on the left image (in its graph; the server reports it and runs
/// that graph in f32).
#[derive(Debug, Clone, Deserialize)]
pub struct GuidedFilterSpec {
    /// Window radius, px at full resolution.
    pub radius: u32,
    /// Regularisation of the window's colour covariance ([0, 1] colour units).
    pub eps: f64,
    /// The local linear fit's grid is this many times smaller than the image.
    pub subsample: u32,
}

impl HeadSpec {
    pub fn rules(&self) -> PlaneRules {
        PlaneRules {
            plane_step: self.plane_step,
            max_disparity: self.max_disparity,
            range_multiple: self.range_multiple.unwrap_or(self.plane_step),
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
pub struct Heads {
    #[serde(default)]
    pub binary: Option<HeadSpec>,
    #[serde(default)]
    pub continuous: Option<HeadSpec>,
    /// Semi-global aggregation over the binary head's plane confidences (`head=sgm`).
    #[serde(default)]
    pub aggregated: Option<AggregatedSpec>,
}

/// The aggregated head: its parameters (chosen on generated scenes, see the model card) and the modes
/// that read it unless a request asks for another head. It reads the binary head's confidences.
#[derive(Debug, Clone, Deserialize)]
pub struct AggregatedSpec {
    #[serde(flatten)]
    pub params: SgmParams,
    /// "quantized", and "selective" with "full".
    #[serde(default)]
    pub default_modes: Vec<String>,
    /// σ's scale for the aggregated head's answers (see [`HeadSpec::uncertainty_scale`]).
    #[serde(default)]
    pub uncertainty_scale: Option<f32>,
}

/// A loaded, validated bundle.
#[derive(Debug, Clone)]
pub struct Bundle {
    pub dir: PathBuf,
    pub manifest: Manifest,
}

fn bad(dir: &Path, msg: impl std::fmt::Display) -> EngineError {
    EngineError::Bundle(format!("{}: {msg}", dir.display()))
}

impl Bundle {
    pub fn load(dir: &Path) -> Result<Bundle, EngineError> {
        let path = dir.join("manifest.json");
        let text = std::fs::read_to_string(&path)
            .map_err(|e| bad(dir, format!("cannot read manifest.json: {e}")))?;
        let manifest: Manifest =
            serde_json::from_str(&text).map_err(|e| bad(dir, format!("manifest.json: {e}")))?;
        let b = Bundle {
            dir: dir.to_path_buf(),
            manifest,
        };
        b.validate()?;
        Ok(b)
    }

    fn validate(&self) -> Result<(), EngineError> {
        let m = &self.manifest;
        let d = &self.dir;
        if m.format != FORMAT {
            return Err(bad(
                d,
                format!("format is {:?}, expected {FORMAT:?}", m.format),
            ));
        }
        if !(1..=FORMAT_VERSION).contains(&m.format_version) {
            return Err(bad(
                d,
                format!(
                    "format_version {} is not supported (this server reads 1 to {FORMAT_VERSION})",
                    m.format_version
                ),
            ));
        }
        if m.input.color != "RGB" || m.input.layout != "NCHW" {
            return Err(bad(
                d,
                format!(
                    "input must be RGB NCHW, manifest says {} {}",
                    m.input.color, m.input.layout
                ),
            ));
        }
        if m.input.pad.side != "top_left" {
            return Err(bad(
                d,
                format!(
                    "pad side {:?} is not supported (top_left)",
                    m.input.pad.side
                ),
            ));
        }
        if m.input.pad.multiple == 0
            || m.feature_stride == 0
            || !m.input.pad.multiple.is_multiple_of(m.feature_stride)
        {
            return Err(bad(
                d,
                "pad multiple must be a positive multiple of the feature stride",
            ));
        }
        for (name, g) in &m.graphs {
            let f = self.dir.join(&g.file);
            if !f.is_file() {
                return Err(bad(d, format!("graph {name}: file {} is missing", g.file)));
            }
        }
        let graph = |name: &str, what: &str| -> Result<&GraphSpec, EngineError> {
            m.graphs.get(name).ok_or_else(|| {
                bad(
                    d,
                    format!("{what} names graph {name:?}, which the manifest does not list"),
                )
            })
        };
        let need = |g: &GraphSpec,
                    name: &str,
                    inputs: &[&str],
                    outputs: &[&str]|
         -> Result<(), EngineError> {
            for i in inputs {
                if !g.has_input(i) {
                    return Err(bad(d, format!("graph {name} has no input {i:?}")));
                }
            }
            for o in outputs {
                if !g.has_output(o) {
                    return Err(bad(d, format!("graph {name} has no output {o:?}")));
                }
            }
            Ok(())
        };
        for (pname, p) in &m.precisions {
            for (from, to) in &p.graphs {
                let what = format!("precisions.{pname}");
                let (a, b) = (graph(from, &what)?, graph(to, &what)?);
                if !m.trunks.values().any(|t| {
                    &t.featnet == from
                        || &t.segnet == from
                        || t.segnet_canvas.as_ref() == Some(from)
                }) {
                    return Err(bad(
                        d,
                        format!(
                            "{what}: {from} is no trunk's FeatNet, SegNet or SegNet canvas graph"
                        ),
                    ));
                }
                let names = |ts: &[TensorSpec]| {
                    ts.iter()
                        .map(|t| (t.name.clone(), t.dtype.clone()))
                        .collect::<Vec<_>>()
                };
                if names(&a.inputs) != names(&b.inputs)
                    || names(&a.outputs) != names(&b.outputs)
                    || a.stage != b.stage
                {
                    return Err(bad(
                        d,
                        format!("{what}: graph {to} does not take and give what {from} does"),
                    ));
                }
            }
        }
        for (tname, t) in &m.trunks {
            let f = graph(&t.featnet, &format!("trunk {tname}"))?;
            need(
                f,
                &t.featnet,
                &["left", "right"],
                &["left_features", "right_features"],
            )?;
            let s = graph(&t.segnet, &format!("trunk {tname}"))?;
            need(
                s,
                &t.segnet,
                &[
                    "left_features",
                    "right_features",
                    "plane_request",
                    "plane_shift",
                ],
                &["logits"],
            )?;
            // one logit per plane and pixel: the stages size their tensors from this shape
            let logits = s
                .outputs
                .iter()
                .find(|o| o.name == "logits")
                .expect("checked");
            if logits.shape.len() != 4 || logits.shape[1].as_u64() != Some(1) {
                return Err(bad(
                    d,
                    format!(
                        "graph {}: logits must be [P, 1, h, w], manifest says {:?}",
                        t.segnet, logits.shape
                    ),
                ));
            }
            if t.left_border.is_some() != s.has_input("plane_pad_left") {
                return Err(bad(
                    d,
                    format!(
                        "trunk {tname}: a left_border and graph {}'s plane_pad_left input come together",
                        t.segnet
                    ),
                ));
            }
            if (t.pair_graph.is_some() || !t.pair_inputs.is_empty()) && m.format_version < 2 {
                return Err(bad(
                    d,
                    format!("trunk {tname}: pair_graph and pair_inputs need format_version 2"),
                ));
            }
            if t.pair_graph.is_some() == t.pair_inputs.is_empty() {
                return Err(bad(
                    d,
                    format!("trunk {tname}: pair_graph and pair_inputs come together"),
                ));
            }
            if let Some(cg) = &t.segnet_canvas {
                let g = graph(cg, &format!("trunk {tname}"))?;
                need(g, cg, &["canvas"], &["logits"])?;
                let logits = g
                    .outputs
                    .iter()
                    .find(|o| o.name == "logits")
                    .expect("checked");
                if logits.shape.len() != 4
                    || logits.shape[1].as_u64() != Some(1)
                    || g.stage != s.stage
                {
                    return Err(bad(
                        d,
                        format!("graph {cg}: a SegNet canvas graph gives logits [P, 1, h, w] in SegNet's stage, manifest says {:?} in stage {:?}", logits.shape, g.stage),
                    ));
                }
                // the canvas graph reads the planes' shifts only to fill their left borders
                if [g.has_input("plane_pad_left"), g.has_input("plane_shift")]
                    != [t.left_border.is_some(); 2]
                {
                    return Err(bad(
                        d,
                        format!("trunk {tname}: a left_border and graph {cg}'s plane_shift and plane_pad_left inputs come together"),
                    ));
                }
                if let Some(k) = &g.kernel {
                    let kernel =
                        super::canvas::CanvasKernel::from_spec(k, m.feature_channels as usize)
                            .map_err(|e| bad(d, format!("graph {cg}: {e}")))?;
                    if let Some(kernel) = kernel {
                        let canvas = g
                            .inputs
                            .iter()
                            .find(|i| i.name == "canvas")
                            .expect("checked");
                        let cost = match (&t.pair_graph, t.pair_inputs.as_slice()) {
                            (Some(pg), [one]) => Some(self.pair_channels(pg, one)),
                            _ => None,
                        };
                        if canvas.shape.get(1).and_then(|v| v.as_u64())
                            != Some(kernel.channels() as u64)
                            || cost != Some(kernel.cost_channels)
                        {
                            return Err(bad(
                                d,
                                format!(
                                    "graph {cg}: kernel {} builds {} canvas channels from a cost of {}, the graph takes {:?} and the trunk's one pair input has {cost:?}",
                                    k.op, kernel.channels(), kernel.cost_channels, canvas.shape
                                ),
                            ));
                        }
                    }
                }
            }
            if let Some(pg) = &t.pair_graph {
                let p = graph(pg, &format!("trunk {tname}"))?;
                need(p, pg, &["left_features", "right_features"], &[])?;
                if let Some(k) = &p.kernel {
                    let kernel = super::cost::CosineCost::from_spec(k)
                        .map_err(|e| bad(d, format!("graph {pg}: {e}")))?;
                    let channels = p
                        .outputs
                        .iter()
                        .find(|o| o.name == k.output)
                        .and_then(|o| o.shape.get(1))
                        .and_then(|v| v.as_u64());
                    if let Some(kernel) = kernel {
                        if channels != Some(kernel.channels() as u64) {
                            return Err(bad(
                                d,
                                format!(
                                    "graph {pg}: kernel {} of d {}..{} gives {} channels, output {:?} has {channels:?}",
                                    k.op, kernel.d_lo, kernel.d_hi, kernel.channels(), k.output
                                ),
                            ));
                        }
                    }
                }
                for name in &t.pair_inputs {
                    need(p, pg, &[], &[name])?;
                    need(s, &t.segnet, &[name], &[])?;
                    let spec = p.outputs.iter().find(|o| &o.name == name).expect("checked");
                    let fixed = spec
                        .shape
                        .get(1)
                        .and_then(|v| v.as_u64())
                        .is_some_and(|c| c > 0);
                    if spec.shape.len() != 4 || !fixed {
                        return Err(bad(
                            d,
                            format!("graph {pg}: pair input {name} must be [R, C, h, w] with a fixed C, manifest says {:?}", spec.shape),
                        ));
                    }
                }
            }
        }
        if let Some(h) = &m.heads.binary {
            let t = m
                .trunks
                .get(&h.trunk)
                .ok_or_else(|| bad(d, format!("binary head uses unknown trunk {:?}", h.trunk)))?;
            need(
                graph(&t.featnet, "binary trunk")?,
                &t.featnet,
                &[],
                &["left_guide"],
            )?;
            let refine = graph(&h.graph, "binary head")?;
            need(
                refine,
                &h.graph,
                &["logits", "left_guide", "plane_request"],
                &["confidence"],
            )?;
            if let Some(k) = &refine.kernel {
                let kernel = super::refine::RefineKernel::from_spec(k, h.guided_filter.as_ref())
                    .map_err(|e| bad(d, format!("graph {}: {e}", h.graph)))?;
                let guide = refine
                    .inputs
                    .iter()
                    .find(|i| i.name == "left_guide")
                    .and_then(|i| i.shape.get(1))
                    .and_then(|v| v.as_u64());
                if let Some(kernel) = kernel {
                    if k.output != "confidence" || guide != Some(kernel.guide_channels() as u64) {
                        return Err(bad(
                            d,
                            format!(
                                "graph {}: kernel {} takes {} guide channels to output {:?}, the graph takes {guide:?} to \"confidence\"",
                                h.graph, k.op, kernel.guide_channels(), k.output
                            ),
                        ));
                    }
                }
            }
        }
        if let Some(h) = &m.heads.continuous {
            if !m.trunks.contains_key(&h.trunk) {
                return Err(bad(
                    d,
                    format!("continuous head uses unknown trunk {:?}", h.trunk),
                ));
            }
            need(
                graph(&h.graph, "continuous head")?,
                &h.graph,
                &["logits", "left_image", "d_min"],
                &["disparity", "confidence_min", "confidence_max"],
            )?;
            if let Some(pg) = &h.paper_graph {
                let main = graph(&h.graph, "continuous head")?;
                let paper = graph(pg, "continuous head's paper graph")?;
                let names =
                    |ts: &[TensorSpec]| ts.iter().map(|t| t.name.clone()).collect::<Vec<_>>();
                if names(&main.inputs) != names(&paper.inputs)
                    || names(&main.outputs) != names(&paper.outputs)
                {
                    return Err(bad(
                        d,
                        format!("graph {pg} must take and give what {} does", h.graph),
                    ));
                }
            }
            let rm = h.range_multiple.unwrap_or(h.plane_step);
            if rm == 0 || rm % h.plane_step != 0 {
                return Err(bad(
                    d,
                    "continuous range_multiple must be a multiple of its plane_step",
                ));
            }
        }
        for head in [&m.heads.binary, &m.heads.continuous].into_iter().flatten() {
            if head.plane_step == 0 || head.plane_step % m.feature_stride != 0 {
                return Err(bad(
                    d,
                    "a head's plane_step must be a multiple of the feature stride",
                ));
            }
            if head.max_disparity > m.max_disparity || head.max_disparity % head.plane_step != 0 {
                return Err(bad(d, "a head's max_disparity must be a multiple of its plane step within the model's"));
            }
        }
        if m.heads.binary.is_none() && m.heads.continuous.is_none() {
            return Err(bad(d, "the manifest has no head"));
        }
        if let Some(u) = m.heads.binary.as_ref().and_then(|h| h.upscale) {
            // the factor is a metric label and multiplies the pixels: bounded as the exporter bounds it
            if u.reference_pixels == 0 || !(1..=8).contains(&u.max_factor) {
                return Err(bad(
                    d,
                    "the binary head's upscale rule needs reference_pixels >= 1 and max_factor in 1..=8",
                ));
            }
        }
        let scales = [
            m.heads.binary.as_ref().and_then(|h| h.uncertainty_scale),
            m.heads
                .continuous
                .as_ref()
                .and_then(|h| h.uncertainty_scale),
            m.heads
                .aggregated
                .as_ref()
                .and_then(|h| h.uncertainty_scale),
        ];
        if scales
            .iter()
            .flatten()
            .any(|s| !(s.is_finite() && *s > 0.0))
        {
            return Err(bad(d, "an uncertainty_scale must be a positive number"));
        }
        if let Some(a) = &m.heads.aggregated {
            if m.heads.binary.is_none() {
                return Err(bad(d, "the aggregated head reads the binary head's confidences: the manifest has no binary head"));
            }
            a.params
                .check()
                .map_err(|e| bad(d, format!("heads.aggregated: {e}")))?;
            let modes = &a.default_modes;
            if let Some(m) = modes
                .iter()
                .find(|m| !["quantized", "selective", "full"].contains(&m.as_str()))
            {
                return Err(bad(
                    d,
                    format!(
                        "heads.aggregated.default_modes: {m:?} is not quantized, selective or full"
                    ),
                ));
            }
            if modes.iter().any(|m| m == "selective") != modes.iter().any(|m| m == "full") {
                return Err(bad(
                    d,
                    "heads.aggregated.default_modes: selective and full come together",
                ));
            }
        }
        if m.heads
            .continuous
            .as_ref()
            .is_some_and(|h| h.upscale.is_some())
        {
            return Err(bad(
                d,
                "upscale is a rule of the binary head, not the continuous one",
            ));
        }
        Ok(())
    }

    /// σ's scale for answers of `head` ("binary", "continuous" or "aggregated"), and whether the
    /// bundle calibrated it.
    pub fn uncertainty_scale(&self, head: &str) -> (f32, bool) {
        let h = &self.manifest.heads;
        let s = match head {
            "binary" => h.binary.as_ref().and_then(|h| h.uncertainty_scale),
            "continuous" => h.continuous.as_ref().and_then(|h| h.uncertainty_scale),
            _ => h.aggregated.as_ref().and_then(|h| h.uncertainty_scale),
        };
        (s.unwrap_or(1.0), s.is_some())
    }

    pub fn capabilities(&self) -> Capabilities {
        let m = &self.manifest;
        let continuous = m.heads.continuous.as_ref();
        Capabilities {
            binary: m.heads.binary.as_ref().map(HeadSpec::rules),
            continuous: continuous.map(HeadSpec::rules),
            coarser_steps: continuous.is_some_and(|h| m.graphs[&h.graph].has_input("d_step")),
            paper_cdf: continuous.is_some_and(|h| h.paper_graph.is_some()),
            upscale: m.heads.binary.as_ref().and_then(|h| h.upscale),
            aggregation: m.heads.aggregated.as_ref().map(|a| Aggregation {
                params: a.params,
                default_quantized: a.default_modes.iter().any(|m| m == "quantized"),
                default_continuous: a.default_modes.iter().any(|m| m == "full"),
            }),
        }
    }

    /// Channels of a per-pair graph's output (validated at load: `[R, C, h, w]` with a fixed C).
    pub fn pair_channels(&self, pair_graph: &str, name: &str) -> usize {
        self.manifest.graphs[pair_graph]
            .outputs
            .iter()
            .find(|o| o.name == name)
            .and_then(|o| o.shape.get(1))
            .and_then(|v| v.as_u64())
            .unwrap_or(0) as usize
    }

    /// The graphs `precision`'s ("int8") stand-ins replace (`precisions.<p>.graphs`' keys); none
    /// where the bundle carries no stand-in graphs for it.
    pub fn precision_graphs(&self, precision: &str) -> Vec<&str> {
        self.manifest
            .precisions
            .get(precision)
            .map_or(Vec::new(), |p| {
                p.graphs.keys().map(String::as_str).collect()
            })
    }

    /// This bundle with its trunks running `precision`'s stand-in graphs (validated at load to take
    /// and give what the float ones do).
    pub fn at_precision(mut self, precision: &str) -> Result<Bundle, EngineError> {
        let swap = match self.manifest.precisions.get(precision) {
            Some(p) if !p.graphs.is_empty() => p.graphs.clone(),
            _ => {
                return Err(bad(
                    &self.dir,
                    format!(
                        "the bundle has no {precision} graphs (manifest precisions.{precision})"
                    ),
                ))
            }
        };
        for t in self.manifest.trunks.values_mut() {
            // a canvas graph without a stand-in would run float weights: the stand-in SegNet
            // (which builds its canvas itself) runs instead
            if swap.contains_key(&t.segnet)
                && t.segnet_canvas
                    .as_ref()
                    .is_some_and(|c| !swap.contains_key(c))
            {
                t.segnet_canvas = None;
            }
            for g in [&mut t.featnet, &mut t.segnet]
                .into_iter()
                .chain(t.segnet_canvas.as_mut())
            {
                if let Some(to) = swap.get(g.as_str()) {
                    *g = to.clone();
                }
            }
        }
        Ok(self)
    }

    pub fn graph_path(&self, name: &str) -> PathBuf {
        self.dir.join(&self.manifest.graphs[name].file)
    }

    /// The padded network input size for an image (top/left padding up to the multiple and minimum).
    pub fn padded_size(&self, height: u32, width: u32) -> (u32, u32) {
        let p = &self.manifest.input.pad;
        let up = |v: u32, min: u32| (v.div_ceil(p.multiple) * p.multiple).max(min);
        (up(height, p.min_height), up(width, p.min_width))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_bundle_loads_and_pads() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../models")
            .join(DEFAULT_MODEL);
        let b = Bundle::load(&dir).expect("the shipped default bundle is valid");
        assert_eq!(b.padded_size(540, 960), (576, 960));
        assert_eq!(b.padded_size(375, 1242), (384, 1248));
        assert_eq!(
            b.padded_size(10, 10),
            (
                b.manifest.input.pad.min_height,
                b.manifest.input.pad.min_width
            )
        );
        let caps = b.capabilities();
        assert!(caps.binary.is_some() && caps.continuous.is_some());
    }

    #[test]
    fn broken_manifests_are_refused_with_the_reason() {
        let dir = std::env::temp_dir().join(format!("bi3d-bundle-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join("manifest.json"),
            "{\"format\": \"something-else\"}",
        )
        .unwrap();
        let e = Bundle::load(&dir).unwrap_err().to_string();
        assert!(e.contains("manifest.json"), "{e}");
        let src = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../models")
            .join(DEFAULT_MODEL)
            .join("manifest.json");
        let mut m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&src).unwrap()).unwrap();
        m["format_version"] = serde_json::json!(99);
        std::fs::write(dir.join("manifest.json"), m.to_string()).unwrap();
        let e = Bundle::load(&dir).unwrap_err().to_string();
        assert!(e.contains("format_version 99"), "{e}");
        // an upscale rule out of bounds (its factor multiplies the pixels and labels a metric)
        m["format_version"] = serde_json::json!(2);
        let max_factor = m["heads"]["binary"]["upscale"]["max_factor"].clone();
        m["heads"]["binary"]["upscale"]["max_factor"] = serde_json::json!(1000);
        let shipped = src.parent().unwrap();
        for g in m["graphs"].as_object().unwrap().values() {
            let f = g["file"].as_str().unwrap();
            std::os::unix::fs::symlink(shipped.join(f), dir.join(f)).unwrap();
        }
        std::fs::write(dir.join("manifest.json"), m.to_string()).unwrap();
        let e = Bundle::load(&dir).unwrap_err().to_string();
        assert!(e.contains("upscale rule"), "{e}");
        m["heads"]["binary"]["upscale"]["max_factor"] = max_factor;
        // SegNet's logits with a channel count the manifest does not fix
        m["graphs"]["segnet"]["outputs"][0]["shape"][1] = serde_json::json!("logits_dim_1");
        std::fs::write(dir.join("manifest.json"), m.to_string()).unwrap();
        let e = Bundle::load(&dir).unwrap_err().to_string();
        assert!(e.contains("logits must be [P, 1, h, w]"), "{e}");
        m["graphs"]["segnet"]["outputs"][0]["shape"][1] = serde_json::json!(1);
        // a SegNet that takes plane_pad_left under a trunk without a left border (the server would
        // not feed it)
        assert!(m["trunks"]["binary"]["left_border"].is_object());
        m["trunks"]["binary"]
            .as_object_mut()
            .unwrap()
            .remove("left_border");
        std::fs::write(dir.join("manifest.json"), m.to_string()).unwrap();
        let e = Bundle::load(&dir).unwrap_err().to_string();
        assert!(
            e.contains("trunk binary") && e.contains("plane_pad_left"),
            "{e}"
        );
        m["trunks"]["binary"]["left_border"] = serde_json::json!({"margin": 32});
        // a SegRefine kernel whose convolution does not match its weights, or its graph's guide
        let weights = m["graphs"]["segrefine"]["kernel"]["conv1"]["weight"].clone();
        m["graphs"]["segrefine"]["kernel"]["conv1"]["weight"] = serde_json::json!([0.5]);
        std::fs::write(dir.join("manifest.json"), m.to_string()).unwrap();
        let e = Bundle::load(&dir).unwrap_err().to_string();
        assert!(
            e.contains("segrefine conv1") && e.contains("1 weights"),
            "{e}"
        );
        m["graphs"]["segrefine"]["kernel"]["conv1"]["weight"] = weights;
        m["graphs"]["segrefine"]["inputs"][1]["shape"][1] = serde_json::json!(8);
        std::fs::write(dir.join("manifest.json"), m.to_string()).unwrap();
        let e = Bundle::load(&dir).unwrap_err().to_string();
        assert!(e.contains("takes 7 guide channels"), "{e}");
        m["graphs"]["segrefine"]["inputs"][1]["shape"][1] = serde_json::json!(7);
        // a canvas graph that takes other channels than its kernel builds, a kernel that gathers
        // outside the cost, a canvas graph without the border's inputs under a trunk with a border
        let canvas = m["graphs"]["segnet_canvas"].clone();
        m["graphs"]["segnet_canvas"]["inputs"][0]["shape"][1] = serde_json::json!(49);
        std::fs::write(dir.join("manifest.json"), m.to_string()).unwrap();
        let e = Bundle::load(&dir).unwrap_err().to_string();
        assert!(
            e.contains("graph segnet_canvas") && e.contains("builds 50 canvas channels"),
            "{e}"
        );
        m["graphs"]["segnet_canvas"] = canvas.clone();
        m["graphs"]["segnet_canvas"]["kernel"]["d_hi"] = serde_json::json!(127);
        std::fs::write(dir.join("manifest.json"), m.to_string()).unwrap();
        let e = Bundle::load(&dir).unwrap_err().to_string();
        assert!(e.contains("reach outside the cost"), "{e}");
        m["graphs"]["segnet_canvas"] = canvas.clone();
        let canvas8 = m["graphs"]["segnet_canvas_int8"].clone();
        for g in ["segnet_canvas", "segnet_canvas_int8"] {
            m["graphs"][g]["inputs"]
                .as_array_mut()
                .unwrap()
                .retain(|i| i["name"] == "canvas");
        }
        std::fs::write(dir.join("manifest.json"), m.to_string()).unwrap();
        let e = Bundle::load(&dir).unwrap_err().to_string();
        assert!(
            e.contains("trunk binary") && e.contains("plane_shift and plane_pad_left"),
            "{e}"
        );
        m["graphs"]["segnet_canvas"] = canvas;
        m["graphs"]["segnet_canvas_int8"] = canvas8;
        // an int8 stand-in that does not give what its float graph gives, or stands in for no trunk's
        m["graphs"]["segnet_int8"]["outputs"][0]["name"] = serde_json::json!("scores");
        std::fs::write(dir.join("manifest.json"), m.to_string()).unwrap();
        let e = Bundle::load(&dir).unwrap_err().to_string();
        assert!(
            e.contains("precisions.int8") && e.contains("does not take and give"),
            "{e}"
        );
        m["graphs"]["segnet_int8"]["outputs"][0]["name"] = serde_json::json!("logits");
        m["precisions"]["int8"]["graphs"] = serde_json::json!({"regnet": "segnet_int8"});
        std::fs::write(dir.join("manifest.json"), m.to_string()).unwrap();
        let e = Bundle::load(&dir).unwrap_err().to_string();
        assert!(
            e.contains("no trunk's FeatNet, SegNet or SegNet canvas graph"),
            "{e}"
        );
        // a stand-in SegNet without one for the canvas graph: the stand-in builds its own canvas
        m["precisions"]["int8"]["graphs"] = serde_json::json!({"segnet": "segnet_int8"});
        std::fs::write(dir.join("manifest.json"), m.to_string()).unwrap();
        let b = Bundle::load(&dir).unwrap();
        assert!(!b.precision_graphs("int8").is_empty() && b.precision_graphs("fp8").is_empty());
        let b = b.at_precision("int8").unwrap();
        assert!(b
            .manifest
            .trunks
            .values()
            .all(|t| t.segnet == "segnet_int8" && t.segnet_canvas.is_none()));
        // the shipped bundle's: both stand in
        m["precisions"]["int8"]["graphs"] =
            serde_json::json!({"segnet": "segnet_int8", "segnet_canvas": "segnet_canvas_int8"});
        std::fs::write(dir.join("manifest.json"), m.to_string()).unwrap();
        let b = Bundle::load(&dir).unwrap().at_precision("int8").unwrap();
        assert!(b.manifest.trunks.values().all(|t| t.segnet == "segnet_int8"
            && t.segnet_canvas.as_deref() == Some("segnet_canvas_int8")));
        std::fs::remove_dir_all(&dir).ok();
    }
}
