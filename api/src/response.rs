//! What the server answers besides the pixels: the JSON summary of a depth request and the model
//! summary of `GET /v1/model` (the same fields travel in the gRPC messages).

use serde::{Deserialize, Serialize};

/// Per-stage wall times of one request, in milliseconds.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimings {
    pub decode_ms: f64,
    /// FeatNet, including its queue wait.
    pub featnet_ms: f64,
    /// All SegNet (+ SegRefine) planes, including queue waits.
    pub planes_ms: f64,
    /// Mode head: CDF bins, labels or RegNet/AUC/DispRefine.
    pub head_ms: f64,
    pub encode_ms: f64,
    /// Time spent waiting in stage queues behind other work (part of featnet_ms, planes_ms and
    /// head_ms; a request's plane chunks are not counted as waiting for each other).
    pub queue_ms: f64,
    pub total_ms: f64,
}

/// One tested plane and how much of the image is closer than it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlaneStat {
    pub disparity_px: u32,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub depth_m: Option<f64>,
    pub fraction_closer: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DisparityStats {
    pub min_px: f64,
    pub median_px: f64,
    pub max_px: f64,
    /// Pixels that carry a disparity (selective: inside the range).
    pub valid_fraction: f64,
}

/// The distribution of σ over the pixels with a disparity (before a bound), px (and metres with a
/// calibration), and what the request's bound kept.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UncertaintySummary {
    pub p10_px: f64,
    pub p50_px: f64,
    pub p90_px: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p50_m: Option<f64>,
    /// The bound in force, px (`keep=`: the σ of the last pixel kept; metres: per pixel, absent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bound_px: Option<f64>,
    /// Of the pixels that had a disparity, the share the bound kept (1 without a bound).
    pub density: f64,
    /// Whether the bundle's scale calibrates σ (1σ ≈ 68 % on its generated scenes).
    pub calibrated: bool,
}

/// `format=json`: everything about a result except its pixels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthSummary {
    pub mode: String,
    pub width: u32,
    pub height: u32,
    pub model: String,
    /// The planes actually tested (snapped to what the model can test), ascending, px.
    pub planes_px: Vec<u32>,
    pub planes: Vec<PlaneStat>,
    /// selective/full: the range actually covered, px.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub range_px: Option<[u32; 2]>,
    /// quantized: fraction of pixels in each level (level 0 is farther than every plane).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub level_fractions: Option<Vec<f64>>,
    /// selective: fractions farther than the range, inside it, closer than it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub label_fractions: Option<LabelFractions>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub disparity: Option<DisparityStats>,
    /// binary, quantized: the factor the pair was upsampled by before the planes ran (`upscale=`;
    /// 1: the input's size).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub upscale: Option<u32>,
    /// quantized, selective, full: how the plane confidences were read, "monotone" or "paper".
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cdf: Option<String>,
    /// quantized, selective, full: the head that read them: "argmax", "sgm" or "regnet".
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub head: Option<String>,
    /// quantized, selective, full: the pixels' disparity uncertainty and what a bound kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub uncertainty: Option<UncertaintySummary>,
    /// binary with `min_confidence`: the share of pixels left undecided.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub undecided_fraction: Option<f64>,
    /// With a calibration: depth statistics in metres over the pixels with a depth.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth: Option<DepthStats>,
    /// The calibration used, as the server read it (from the query or a file).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<CalibrationSummary>,
    /// Requests with `budget_ms`: what the budget granted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub budget: Option<BudgetReport>,
    pub timings: StageTimings,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthStats {
    pub min_m: f64,
    pub median_m: f64,
    pub max_m: f64,
    /// Pixels with a finite depth.
    pub valid_fraction: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationSummary {
    pub focal_px: f64,
    pub baseline_m: f64,
    pub cx: f64,
    pub cy: f64,
    pub doffs: f64,
    /// The raw pair was rectified (`rectify=true`): this is the rectified left camera's calibration,
    /// and every map is in that camera.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub rectified: bool,
}

/// What a latency budget did to a request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BudgetReport {
    pub budget_ms: f64,
    /// The predicted completion of the plan chosen, from the images' arrival.
    pub predicted_ms: f64,
    /// Of the prediction: the work of other requests predicted to run before this one.
    pub queued_ms: f64,
    /// The completion measured, from the images' arrival to the encoded answer.
    pub actual_ms: f64,
    /// Planes the request asked for, and the planes run.
    pub planes_asked: u32,
    pub planes_used: u32,
    /// binary / quantized: the factor `upscale=` came to before the budget (the factor run is the
    /// summary's `upscale`: under `upscale=auto` a budget lowers it before it drops planes).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub upscale_asked: Option<u32>,
    /// selective / full: the plane spacing used, px.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub step_px: Option<u32>,
}

/// The cost model of one padded input size and head, as the server has learned it: the predicted
/// work of `n` planes is `fixed_ms + n * per_plane_ms` (a least-squares line through the plane counts
/// seen), excluding waits for other requests.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CostEntry {
    /// The padded network input, `[height, width]`.
    pub padded: [u32; 2],
    /// "binary" (binary, quantized) or "continuous" (selective, full, adaptive).
    pub head: String,
    pub fixed_ms: f64,
    pub per_plane_ms: f64,
    /// The plane counts measured at this size, with the smoothed time of each, ms.
    pub measured: Vec<[f64; 2]>,
    pub samples: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelFractions {
    pub farther: f64,
    pub in_range: f64,
    pub closer: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeadSummary {
    pub plane_step_px: u32,
    pub max_disparity_px: u32,
    pub range_multiple_px: u32,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub regularization: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_levels: Option<u32>,
    /// The binary head's edge-aware refinement, where the model has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub guided_filter: Option<GuidedFilterSummary>,
    /// The binary head's rule for `upscale=auto`, where the model has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub upscale: Option<crate::upscale::UpscaleRule>,
}

/// A colour guided filter with the left image as guide, applied to every plane's confidence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GuidedFilterSummary {
    pub radius_px: u32,
    pub eps: f64,
    pub subsample: u32,
}

/// One answer format of a mode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FormatSummary {
    pub format: String,
    pub content_type: String,
    pub extension: String,
    /// Needs the rig's calibration (metres, points).
    pub metric: bool,
}

/// A stop of the colour ramp.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RampStop {
    pub at: f32,
    pub rgb: [u8; 3],
}

/// `GET /v1/model`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelSummary {
    pub name: String,
    pub description: String,
    pub modes: Vec<String>,
    pub shared_trunk: bool,
    pub feature_stride: u32,
    pub max_disparity_px: u32,
    pub pad_multiple: u32,
    pub min_input: [u32; 2],
    #[serde(skip_serializing_if = "Option::is_none")]
    pub binary: Option<HeadSummary>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub continuous: Option<HeadSummary>,
    /// The aggregated head (`head=sgm`): its parameters and the modes that read it by default.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub aggregated: Option<crate::aggregate::Aggregation>,
    pub execution_provider: String,
    /// Arithmetic precision in effect: "f32", "bf16" or "int8" (the bundle's int8 SegNet).
    pub inference_precision: String,
    /// Why that precision: the flag as given, or what `auto` read of this CPU (and, where the bundle
    /// has int8 graphs, why auto left them off).
    #[serde(default)]
    pub inference_precision_rule: String,
    /// Where stage tensors live between stages: "device" (kept where the provider computed them;
    /// only what the answer needs is copied back) or "host".
    #[serde(default)]
    pub stage_io: String,
    /// Who computes the per-pair matching cost: "kernel" (the server's own, on host memory),
    /// "graph" (the bundle's graph on the provider) or "none" (the bundle has none).
    #[serde(default)]
    pub pair_cost: String,
    /// Who computes the binary head's SegRefine: "kernel" (the server's own, on host memory),
    /// "graph" (the bundle's graph) or "none" (the bundle has no binary head).
    #[serde(default)]
    pub segrefine: String,
    /// Who builds SegNet's input, the plane-sweep canvas and its matching cues: "kernel" (the
    /// server's own, on host memory; the bundle's canvas graph runs the network), "graph" (the
    /// bundle's SegNet graph) or "none" (the bundle has no canvas graph).
    #[serde(default)]
    pub segnet_canvas: String,
    /// The ONNX Runtime library's version.
    pub onnxruntime: String,
    pub provenance: serde_json::Value,
    /// Where the model card is (its training data, evaluation tables and limits): `/v1/model/card`
    /// on the HTTP port, when the bundle has one (`README.md` beside its weights).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub card: Option<String>,
    pub limits: Limits,
    /// Each mode's answer formats, in the docs' order (what `format=` takes for that mode).
    #[serde(default)]
    pub formats: std::collections::BTreeMap<String, Vec<FormatSummary>>,
    /// The colour ramp of `format=color` answers: stops at 0..1 of the colour range (`x-bi3d-color-range`;
    /// far / low first), RGB, linear between stops.
    #[serde(default)]
    pub color_ramp: Vec<RampStop>,
    /// The latency budget's cost model, per padded size and head (learned while serving).
    #[serde(default)]
    pub cost_model: Vec<CostEntry>,
    /// How much longer than its own work a request waits per ms of work queued ahead of it.
    #[serde(default)]
    pub queue_factor: f64,
    /// A budgeted plan fits when (work ahead × queue factor + its own work) × this margin fits: the
    /// 90th percentile of (time taken / time predicted) so far.
    #[serde(default)]
    pub budget_margin: f64,
    /// The host-memory budget's model: each measured peak growth of the resident set.
    #[serde(default)]
    pub memory_model: Vec<MemoryEntry>,
    /// Where the two models' first points came from: "measured" (this start's calibration runs),
    /// "measured, saved: FILE" (and kept in `--calibration-cache`), "reused: FILE (measured at T s
    /// since the epoch)" (an earlier start's, from the cache); empty before ready.
    #[serde(default)]
    pub calibration: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Limits {
    pub max_pixels: u64,
    pub max_body_bytes: u64,
    /// The memory budget requests' stage tensors are admitted against (0: none).
    #[serde(default)]
    pub device_memory_budget_bytes: u64,
    /// The host-memory budget (`--memory-budget-mb`, else the default rule): what the server's
    /// resident set may reach, the idle server's included (0: none).
    #[serde(default)]
    pub memory_budget_bytes: u64,
    /// How the host-memory budget was set: the flag, or the default rule with the limit it read.
    #[serde(default)]
    pub memory_budget_rule: String,
    /// The warmed-up server's resident set at ready: requests reserve their predicted peaks from
    /// the budget less this (0 until ready).
    #[serde(default)]
    pub memory_idle_bytes: u64,
    /// Bytes requests in flight have reserved of the host-memory budget now.
    #[serde(default)]
    pub memory_reserved_bytes: u64,
}

/// One point of the host-memory model: the peak growth of the server's resident set measured for
/// work of one head at one padded size and plane count (requests that ran alone; a larger peak is
/// taken at once, a smaller one a quarter of the way).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MemoryEntry {
    /// "binary", "continuous" or "aggregated", as the cost model's lines.
    pub head: String,
    /// The padded network input, `[height, width]`.
    pub padded: [u32; 2],
    pub planes: u32,
    pub peak_mib: f64,
    pub samples: u64,
}
