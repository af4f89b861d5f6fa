//! Depth requests: the parameters of each mode as a client sends them (HTTP query or gRPC message),
//! and their validation into a [`DepthRequest`] the server can run.

use std::fmt;

use crate::aggregate::{Aggregation, DepthHead};
use crate::planes::PlaneRange;
use crate::planes::{fmt_fixed, fmt_num};
use crate::upscale::{Upscale, UpscaleRule};
use crate::{Calibration, PlanePlan, PlaneRules, RequestError};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Mode {
    Binary,
    Quantized,
    Selective,
    Full,
}

impl Mode {
    pub const ALL: [Mode; 4] = [Mode::Binary, Mode::Quantized, Mode::Selective, Mode::Full];

    pub fn as_str(&self) -> &'static str {
        match self {
            Mode::Binary => "binary",
            Mode::Quantized => "quantized",
            Mode::Selective => "selective",
            Mode::Full => "full",
        }
    }

    pub fn parse(s: &str) -> Result<Mode, RequestError> {
        match s {
            "binary" => Ok(Mode::Binary),
            "quantized" => Ok(Mode::Quantized),
            "selective" => Ok(Mode::Selective),
            "full" => Ok(Mode::Full),
            other => Err(RequestError::UnknownMode(other.to_string())),
        }
    }

    /// Binary and quantized run on the binary head (SegRefine); selective and full on the continuous head.
    pub fn uses_continuous_head(&self) -> bool {
        matches!(self, Mode::Selective | Mode::Full)
    }

    /// The formats this mode answers in (from [`ENCODINGS`]), in the table's order.
    pub fn formats(&self) -> Vec<OutputFormat> {
        ENCODINGS
            .iter()
            .filter(|(m, _, _)| m == self)
            .map(|(_, f, _)| *f)
            .collect()
    }

    /// How this mode encodes `format`, or None when it does not answer in it.
    pub fn encoding(&self, format: OutputFormat) -> Option<Encoding> {
        ENCODINGS
            .iter()
            .find(|(m, f, _)| m == self && *f == format)
            .map(|(_, _, e)| *e)
    }
}

/// What the bytes of an answer hold, for one mode and format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Encoding {
    /// 8-bit mask, 255 = closer than the plane.
    Mask,
    /// 8-bit 255·P(closer).
    Confidence8,
    /// The left view with the pixels closer than the plane tinted.
    FenceOverlay,
    /// 8-bit level index (0 = farther than every plane).
    Levels,
    /// Levels colour-mapped.
    LevelColors,
    /// 16-bit KITTI disparity (value = d·256, 0 = none).
    Disparity16,
    /// Disparity colour-mapped (selective: closer white, farther black).
    DisparityColors,
    /// 8-bit labels: 0 = farther than the range, 1 = inside, 2 = closer.
    Labels,
    /// float32 H×W `.npy`: binary confidence, quantized bin-midpoint disparity, selective/full
    /// disparity.
    Npy,
    /// The JSON summary alone.
    Json,
    /// float32 H×W `.npy` depth in metres, Z = f·B / (d + doffs): NaN unknown; selective +Inf farther
    /// than the range, −Inf closer (REP 117).
    DepthNpy,
    /// 16-bit PNG depth in millimetres, 0 = invalid (REP 118 16UC1).
    Depth16,
    /// Disparity as a Middlebury PFM (little-endian float32, rows bottom to top).
    Pfm,
    /// Binary little-endian PLY point cloud (x y z metres in the left camera's frame, r g b).
    Ply,
    /// float32 H×W `.npy`: each pixel's disparity uncertainty σ, px (NaN where it has no disparity).
    SigmaNpy,
    /// 16-bit PNG σ·256 px (the KITTI disparity convention), 0 where the pixel has no disparity.
    Sigma16,
    /// float32 H×W `.npy`: the depth's σ in metres, σ_Z = Z²·σ_d / (f·B) (NaN where none).
    SigmaMetresNpy,
}

impl Encoding {
    /// Whether the encoding needs the rig's calibration (metres and geometry).
    pub fn metric(&self) -> bool {
        matches!(
            self,
            Encoding::DepthNpy | Encoding::Depth16 | Encoding::Ply | Encoding::SigmaMetresNpy
        )
    }
}

/// The one table of answers: which formats each mode takes and what each holds. Validation
/// ([`Mode::formats`], [`Mode::encoding`]) and the server's rendering both read it.
pub const ENCODINGS: &[(Mode, OutputFormat, Encoding)] = &[
    (Mode::Binary, OutputFormat::Png, Encoding::Mask),
    (
        Mode::Binary,
        OutputFormat::Confidence,
        Encoding::Confidence8,
    ),
    (Mode::Binary, OutputFormat::Color, Encoding::FenceOverlay),
    (Mode::Binary, OutputFormat::Npy, Encoding::Npy),
    (Mode::Binary, OutputFormat::Json, Encoding::Json),
    (Mode::Binary, OutputFormat::Ply, Encoding::Ply),
    (Mode::Quantized, OutputFormat::Png, Encoding::Levels),
    (Mode::Quantized, OutputFormat::Color, Encoding::LevelColors),
    (Mode::Quantized, OutputFormat::Npy, Encoding::Npy),
    (Mode::Quantized, OutputFormat::Json, Encoding::Json),
    (Mode::Quantized, OutputFormat::Depth, Encoding::DepthNpy),
    (Mode::Quantized, OutputFormat::Depth16, Encoding::Depth16),
    (Mode::Quantized, OutputFormat::Pfm, Encoding::Pfm),
    (Mode::Quantized, OutputFormat::Ply, Encoding::Ply),
    (
        Mode::Quantized,
        OutputFormat::Uncertainty,
        Encoding::SigmaNpy,
    ),
    (
        Mode::Quantized,
        OutputFormat::Uncertainty16,
        Encoding::Sigma16,
    ),
    (
        Mode::Quantized,
        OutputFormat::UncertaintyM,
        Encoding::SigmaMetresNpy,
    ),
    (Mode::Selective, OutputFormat::Png, Encoding::Disparity16),
    (Mode::Selective, OutputFormat::Labels, Encoding::Labels),
    (
        Mode::Selective,
        OutputFormat::Color,
        Encoding::DisparityColors,
    ),
    (Mode::Selective, OutputFormat::Npy, Encoding::Npy),
    (Mode::Selective, OutputFormat::Json, Encoding::Json),
    (Mode::Selective, OutputFormat::Depth, Encoding::DepthNpy),
    (Mode::Selective, OutputFormat::Depth16, Encoding::Depth16),
    (Mode::Selective, OutputFormat::Pfm, Encoding::Pfm),
    (Mode::Selective, OutputFormat::Ply, Encoding::Ply),
    (
        Mode::Selective,
        OutputFormat::Uncertainty,
        Encoding::SigmaNpy,
    ),
    (
        Mode::Selective,
        OutputFormat::Uncertainty16,
        Encoding::Sigma16,
    ),
    (
        Mode::Selective,
        OutputFormat::UncertaintyM,
        Encoding::SigmaMetresNpy,
    ),
    (Mode::Full, OutputFormat::Png, Encoding::Disparity16),
    (Mode::Full, OutputFormat::Color, Encoding::DisparityColors),
    (Mode::Full, OutputFormat::Npy, Encoding::Npy),
    (Mode::Full, OutputFormat::Json, Encoding::Json),
    (Mode::Full, OutputFormat::Depth, Encoding::DepthNpy),
    (Mode::Full, OutputFormat::Depth16, Encoding::Depth16),
    (Mode::Full, OutputFormat::Pfm, Encoding::Pfm),
    (Mode::Full, OutputFormat::Ply, Encoding::Ply),
    (Mode::Full, OutputFormat::Uncertainty, Encoding::SigmaNpy),
    (Mode::Full, OutputFormat::Uncertainty16, Encoding::Sigma16),
    (
        Mode::Full,
        OutputFormat::UncertaintyM,
        Encoding::SigmaMetresNpy,
    ),
];

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// How the answer is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum OutputFormat {
    /// binary: 8-bit mask (255 = closer); quantized: 8-bit level index; selective/full: 16-bit KITTI
    /// disparity (value = d·256, 0 = none).
    Png,
    /// binary: 8-bit 255·P(closer).
    Confidence,
    /// A colour-mapped picture for people.
    Color,
    /// float32 H×W `.npy`: binary confidence, quantized bin-midpoint disparity, selective/full disparity
    /// (NaN where selective labels a pixel closer/farther than the range).
    Npy,
    /// Metadata and summary statistics.
    Json,
    /// selective: 8-bit labels, 0 = farther than the range, 1 = inside, 2 = closer.
    Labels,
    /// float32 `.npy` depth in metres (needs calibration).
    Depth,
    /// 16-bit PNG depth in millimetres, 0 = invalid (needs calibration).
    Depth16,
    /// Disparity as Middlebury PFM.
    Pfm,
    /// Binary PLY point cloud in metres with colours (needs calibration).
    Ply,
    /// float32 `.npy` of each pixel's disparity uncertainty σ, px.
    Uncertainty,
    /// 16-bit PNG of σ·256 px.
    Uncertainty16,
    /// float32 `.npy` of the depth's σ, metres (needs calibration).
    UncertaintyM,
}

impl OutputFormat {
    pub const ALL: [OutputFormat; 13] = [
        OutputFormat::Png,
        OutputFormat::Confidence,
        OutputFormat::Color,
        OutputFormat::Npy,
        OutputFormat::Json,
        OutputFormat::Labels,
        OutputFormat::Depth,
        OutputFormat::Depth16,
        OutputFormat::Pfm,
        OutputFormat::Ply,
        OutputFormat::Uncertainty,
        OutputFormat::Uncertainty16,
        OutputFormat::UncertaintyM,
    ];

    pub fn as_str(&self) -> &'static str {
        match self {
            OutputFormat::Png => "png",
            OutputFormat::Confidence => "confidence",
            OutputFormat::Color => "color",
            OutputFormat::Npy => "npy",
            OutputFormat::Json => "json",
            OutputFormat::Labels => "labels",
            OutputFormat::Depth => "depth",
            OutputFormat::Depth16 => "depth16",
            OutputFormat::Pfm => "pfm",
            OutputFormat::Ply => "ply",
            OutputFormat::Uncertainty => "uncertainty",
            OutputFormat::Uncertainty16 => "uncertainty16",
            OutputFormat::UncertaintyM => "uncertainty_m",
        }
    }

    pub fn parse(s: &str) -> Result<OutputFormat, RequestError> {
        OutputFormat::ALL
            .into_iter()
            .find(|f| f.as_str() == s)
            .ok_or_else(|| {
                RequestError::UnknownFormat(
                    s.to_string(),
                    join(OutputFormat::ALL.iter().map(|f| f.as_str())),
                )
            })
    }

    /// The file name extension of an answer in this format.
    pub fn extension(&self) -> &'static str {
        match self.content_type() {
            "image/png" => "png",
            "application/x-npy" => "npy",
            "application/json" => "json",
            "image/x-portable-floatmap" => "pfm",
            _ => "ply",
        }
    }

    pub fn content_type(&self) -> &'static str {
        match self {
            OutputFormat::Png
            | OutputFormat::Confidence
            | OutputFormat::Color
            | OutputFormat::Labels
            | OutputFormat::Depth16
            | OutputFormat::Uncertainty16 => "image/png",
            OutputFormat::Npy
            | OutputFormat::Depth
            | OutputFormat::Uncertainty
            | OutputFormat::UncertaintyM => "application/x-npy",
            OutputFormat::Json => "application/json",
            OutputFormat::Pfm => "image/x-portable-floatmap",
            OutputFormat::Ply => "application/x-ply",
        }
    }
}

impl fmt::Display for OutputFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

fn join<'a>(items: impl Iterator<Item = &'a str>) -> String {
    items.collect::<Vec<_>>().join(", ")
}

/// What a bundle can answer: the plane rules of each head it has (from its manifest).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Capabilities {
    pub binary: Option<PlaneRules>,
    pub continuous: Option<PlaneRules>,
    /// The continuous head accepts plane spacings coarser than its trained step (adaptive ranges).
    pub coarser_steps: bool,
    /// The continuous head has the paper's graph, so `cdf=paper` works for selective and full.
    pub paper_cdf: bool,
    /// The binary head's rule for `upscale=auto` (and the largest factor `upscale=` accepts).
    pub upscale: Option<UpscaleRule>,
    /// The aggregated head (`head=sgm`), where the bundle has one.
    pub aggregation: Option<Aggregation>,
}

impl Capabilities {
    pub fn modes(&self) -> Vec<Mode> {
        Mode::ALL
            .into_iter()
            .filter(|m| {
                if m.uses_continuous_head() {
                    self.continuous.is_some()
                } else {
                    self.binary.is_some()
                }
            })
            .collect()
    }

    pub fn rules(&self, mode: Mode) -> Option<&PlaneRules> {
        if mode.uses_continuous_head() {
            self.continuous.as_ref()
        } else {
            self.binary.as_ref()
        }
    }
}

/// A validated request.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthRequest {
    /// The mode and its planes, as one value.
    pub plan: PlanePlan,
    /// How the quantized, selective and full heads read the plane confidences (`cdf=`).
    pub cdf: Cdf,
    /// Which head reads them (`head=`; binary: `Argmax`, unused).
    pub head: DepthHead,
    /// quantized, selective, full: the bound that marks uncertain pixels invalid.
    pub uncertainty_bound: Option<UncertaintyBound>,
    /// binary: the confidence below which a pixel is undecided (a third label).
    pub min_confidence: Option<f64>,
    pub format: OutputFormat,
    /// What `format` holds for this mode (from [`ENCODINGS`]).
    pub encoding: Encoding,
    pub calibration: Option<Calibration>,
    pub timeout_ms: Option<u64>,
    /// The latency budget: the plane plan is a ceiling, and the server answers with the finest of
    /// its coarser plans ([`PlanePlan::ladder`]) predicted to finish in time.
    pub budget_ms: Option<f64>,
    /// `format=ply` in binary, quantized and full mode: points farther than this are left out.
    pub cloud_max_depth_m: Option<f64>,
    /// gRPC raw answers: include the point cloud (needs calibration).
    pub point_cloud: bool,
    /// binary, quantized: run on the pair upsampled (`upscale=`; the factor is chosen once the
    /// image's size is known, [`Upscale::factor`]).
    pub upscale: Upscale,
}

impl DepthRequest {
    pub fn mode(&self) -> Mode {
        self.plan.mode()
    }
}

/// Which pixels a request keeps by their uncertainty (the rest are invalid in every format).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum UncertaintyBound {
    /// σ of the disparity at most this many px.
    MaxPx(f64),
    /// σ of the depth at most this many metres (the request has a calibration).
    MaxMetres(f64),
    /// The most certain fraction (0, 1] of the pixels with a disparity.
    Keep(f64),
}

/// How the heads read the confidences of "closer than d_i" over the planes (quantized bins, selective
/// labels, continuous depth).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Cdf {
    /// The default: confidences made non-increasing over ascending planes first (a running minimum
    /// from the nearest plane: a pixel farther than d_i is farther than every plane beyond), then the
    /// CDF bins, or for selective/full the area under that curve and labels read off it. Chosen by
    /// measurement over the raw form, pool-adjacent-violators and the running maximum from the far
    /// end (README, "Monotone confidences").
    #[default]
    Monotone,
    /// The paper's heads on the raw confidences: eqs. 5-6 for quantized (a non-monotone pixel can land
    /// in a far-off bin), AUC + DispRefine for selective/full.
    Paper,
}

impl Cdf {
    pub fn parse(s: &str) -> Result<Cdf, RequestError> {
        match s {
            "monotone" => Ok(Cdf::Monotone),
            "paper" => Ok(Cdf::Paper),
            other => Err(RequestError::BadParameter {
                name: "cdf".into(),
                expected: "monotone or paper",
                value: other.to_string(),
            }),
        }
    }

    pub fn as_str(&self) -> &'static str {
        match self {
            Cdf::Monotone => "monotone",
            Cdf::Paper => "paper",
        }
    }
}

/// Parameters as sent, typed but not yet checked against each other or against the model.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DepthParams {
    pub mode: Option<String>,
    pub format: Option<String>,
    /// binary: the plane, in px ...
    pub disparity: Option<f64>,
    /// ... or in metres (needs calibration)
    pub depth_m: Option<f64>,
    /// quantized: N levels = N−1 uniform planes ...
    pub levels: Option<u32>,
    /// ... or explicit ascending planes in px ...
    pub planes: Option<Vec<f64>>,
    /// ... or in metres, any order
    pub depths_m: Option<Vec<f64>>,
    /// selective: range in px ...
    pub min: Option<f64>,
    pub max: Option<f64>,
    /// ... or in metres
    pub min_depth_m: Option<f64>,
    pub max_depth_m: Option<f64>,
    pub focal_px: Option<f64>,
    pub baseline_m: Option<f64>,
    /// Principal point (default: the image centre) and disparity offset (default 0), px.
    pub cx: Option<f64>,
    pub cy: Option<f64>,
    pub doffs: Option<f64>,
    /// A calibration read from a standard file (the HTTP `calib` part, gRPC `calibration.file`):
    /// instead of focal_px, baseline_m, cx, cy and doffs.
    pub calibration_file: Option<Calibration>,
    pub timeout_ms: Option<u64>,
    /// quantized, selective, full: `monotone` (default) or `paper`
    pub cdf: Option<String>,
    /// Latency budget in milliseconds, from the moment the images have arrived to the answer.
    pub budget_ms: Option<f64>,
    /// binary, quantized: `auto`, `1` (default: the input's size) or a whole factor
    pub upscale: Option<String>,
    /// gRPC: raw answers carry the point cloud too.
    pub point_cloud: bool,
    /// quantized: `argmax` or `sgm`; selective, full: `sgm` or `regnet` (default: the bundle's)
    pub head: Option<String>,
    /// quantized, selective, full: pixels whose σ is over this many px become invalid ...
    pub max_uncertainty_px: Option<f64>,
    /// ... or whose depth's σ is over this many metres (needs calibration) ...
    pub max_uncertainty_m: Option<f64>,
    /// ... or all but this fraction of the pixels with a disparity, the most certain kept.
    pub keep: Option<f64>,
    /// binary: pixels whose confidence in their side is below this (0.5..1) are undecided.
    pub min_confidence: Option<f64>,
}

/// Every query parameter [`DepthParams::from_pairs`] accepts.
pub const PARAMETERS: &[&str] = &[
    "mode",
    "format",
    "disparity",
    "depth_m",
    "levels",
    "planes",
    "depths_m",
    "min",
    "max",
    "min_depth_m",
    "max_depth_m",
    "focal_px",
    "baseline_m",
    "cx",
    "cy",
    "doffs",
    "timeout_ms",
    "cdf",
    "budget_ms",
    "upscale",
    "head",
    "max_uncertainty_px",
    "max_uncertainty_m",
    "keep",
    "min_confidence",
];

fn parse_f64(name: &str, v: &str) -> Result<f64, RequestError> {
    let x: f64 = v.trim().parse().map_err(|_| RequestError::BadParameter {
        name: name.to_string(),
        expected: "a number",
        value: v.to_string(),
    })?;
    if !x.is_finite() {
        return Err(RequestError::BadParameter {
            name: name.to_string(),
            expected: "a finite number",
            value: v.to_string(),
        });
    }
    Ok(x)
}

/// `d1,d2,…`: every entry a number, none empty (`planes=,9,,12,` is refused, not read as 9,12: a
/// list the client wrote wrong is not guessed at).
fn parse_list(name: &str, v: &str) -> Result<Vec<f64>, RequestError> {
    let entries: Vec<&str> = v.split(',').collect();
    if entries.iter().any(|s| s.trim().is_empty()) {
        return Err(RequestError::BadParameter {
            name: name.to_string(),
            expected: "a comma-separated list of numbers with no empty entries",
            value: v.to_string(),
        });
    }
    entries.iter().map(|s| parse_f64(name, s)).collect()
}

impl DepthParams {
    /// From `key=value` pairs (an HTTP query string). Unknown keys and repeated keys are errors, so a
    /// typo never silently falls back to a default.
    pub fn from_pairs<'a>(
        pairs: impl IntoIterator<Item = (&'a str, &'a str)>,
    ) -> Result<Self, RequestError> {
        let mut p = DepthParams::default();
        let mut seen: Vec<&str> = Vec::new();
        for (k, v) in pairs {
            let Some(&name) = PARAMETERS.iter().find(|&&n| n == k) else {
                return Err(RequestError::UnknownParameter(k.to_string()));
            };
            if seen.contains(&name) {
                return Err(RequestError::BadParameter {
                    name: name.to_string(),
                    expected: "given once",
                    value: v.to_string(),
                });
            }
            seen.push(name);
            match name {
                "mode" => p.mode = Some(v.to_string()),
                "format" => p.format = Some(v.to_string()),
                "disparity" => p.disparity = Some(parse_f64(name, v)?),
                "depth_m" => p.depth_m = Some(parse_f64(name, v)?),
                "levels" => {
                    p.levels = Some(v.trim().parse().map_err(|_| RequestError::BadParameter {
                        name: name.into(),
                        expected: "a whole number",
                        value: v.to_string(),
                    })?)
                }
                "planes" => p.planes = Some(parse_list(name, v)?),
                "depths_m" => p.depths_m = Some(parse_list(name, v)?),
                "min" => p.min = Some(parse_f64(name, v)?),
                "max" => p.max = Some(parse_f64(name, v)?),
                "min_depth_m" => p.min_depth_m = Some(parse_f64(name, v)?),
                "max_depth_m" => p.max_depth_m = Some(parse_f64(name, v)?),
                "focal_px" => p.focal_px = Some(parse_f64(name, v)?),
                "cdf" => p.cdf = Some(v.to_string()),
                "upscale" => p.upscale = Some(v.to_string()),
                "head" => p.head = Some(v.to_string()),
                "max_uncertainty_px" => p.max_uncertainty_px = Some(parse_f64(name, v)?),
                "max_uncertainty_m" => p.max_uncertainty_m = Some(parse_f64(name, v)?),
                "keep" => p.keep = Some(parse_f64(name, v)?),
                "min_confidence" => p.min_confidence = Some(parse_f64(name, v)?),
                "budget_ms" => {
                    p.budget_ms =
                        Some(v.trim().parse().map_err(|_| RequestError::BadParameter {
                            name: name.into(),
                            expected: "a number of milliseconds",
                            value: v.to_string(),
                        })?)
                }
                "baseline_m" => p.baseline_m = Some(parse_f64(name, v)?),
                "cx" => p.cx = Some(parse_f64(name, v)?),
                "cy" => p.cy = Some(parse_f64(name, v)?),
                "doffs" => p.doffs = Some(parse_f64(name, v)?),
                "timeout_ms" => {
                    p.timeout_ms =
                        Some(v.trim().parse().map_err(|_| RequestError::BadParameter {
                            name: name.into(),
                            expected: "a whole number of milliseconds",
                            value: v.to_string(),
                        })?)
                }
                _ => unreachable!("every name in PARAMETERS is handled"),
            }
        }
        Ok(p)
    }

    fn calibration(&self) -> Result<Option<Calibration>, RequestError> {
        let given = [
            ("focal_px", self.focal_px.is_some()),
            ("baseline_m", self.baseline_m.is_some()),
            ("cx", self.cx.is_some()),
            ("cy", self.cy.is_some()),
            ("doffs", self.doffs.is_some()),
        ];
        if let Some(file) = self.calibration_file {
            if let Some((name, _)) = given.iter().find(|(_, g)| *g) {
                return Err(RequestError::Conflict("calib", name));
            }
            return Ok(Some(file));
        }
        match (self.focal_px, self.baseline_m) {
            (Some(f), Some(b)) => {
                Calibration::full(f, b, self.cx, self.cy, self.doffs.unwrap_or(0.0), None).map(Some)
            }
            (None, None) => match given.iter().find(|(_, g)| *g) {
                Some((name, _)) => Err(RequestError::MissingParameter(
                    "focal_px",
                    match *name {
                        "cx" => "cx needs focal_px and baseline_m",
                        "cy" => "cy needs focal_px and baseline_m",
                        _ => "doffs needs focal_px and baseline_m",
                    },
                )),
                None => Ok(None),
            },
            (Some(_), None) => Err(RequestError::MissingParameter(
                "baseline_m",
                "focal_px needs baseline_m (metres)",
            )),
            (None, Some(_)) => Err(RequestError::MissingParameter(
                "focal_px",
                "baseline_m needs focal_px (pixels)",
            )),
        }
    }

    fn need_calibration(cal: Option<Calibration>, what: &str) -> Result<Calibration, RequestError> {
        cal.ok_or_else(|| {
            RequestError::Calibration(format!(
                "{what} is in metres and needs the calibration: add focal_px and baseline_m (or a calib file)"
            ))
        })
    }

    /// Checks everything against the model's capabilities and resolves the plane plan, in steps: the
    /// mode and its format, the calibration and what needs it, the parameters the mode takes, its
    /// planes, then the options every mode shares.
    pub fn validate(&self, caps: &Capabilities) -> Result<DepthRequest, RequestError> {
        let (mode, rules) = self.mode(caps)?;
        let (format, encoding) = self.format(mode)?;
        let cal = self.calibration()?;
        self.check_calibration_needs(cal, format, encoding)?;
        // a point cloud may be cut at a depth (selective: its range does that)
        let cloud = format == OutputFormat::Ply && mode != Mode::Selective;
        self.check_mode_parameters(mode, cloud)?;
        let plan = self.plane_plan(mode, rules, cal)?;
        if self.timeout_ms == Some(0) {
            return Err(RequestError::BadParameter {
                name: "timeout_ms".into(),
                expected: "at least 1",
                value: "0".into(),
            });
        }
        let cloud_max_depth_m = self.cloud_max_depth(cloud)?;
        let budget_ms = self
            .budget_ms
            .map(|b| crate::budget::check_budget("budget_ms", b))
            .transpose()?;
        let cdf = match &self.cdf {
            None => Cdf::default(),
            Some(c) => Cdf::parse(c)?,
        };
        if cdf == Cdf::Paper && mode.uses_continuous_head() && !caps.paper_cdf {
            return Err(RequestError::BadParameter {
                name: "cdf".into(),
                expected: "monotone for this model (its continuous head has no paper graph)",
                value: "paper".into(),
            });
        }
        let head = self.head(mode, caps, cdf)?;
        let uncertainty_bound = self.uncertainty_bound(cal)?;
        let min_confidence = match self.min_confidence {
            Some(c) if !(c > 0.5 && c <= 1.0) => {
                return Err(RequestError::BadParameter {
                    name: "min_confidence".into(),
                    expected: "a confidence above 0.5 and at most 1",
                    value: fmt_num(c),
                })
            }
            c => c,
        };
        let upscale = match &self.upscale {
            None => Upscale::Off,
            Some(u) => Upscale::parse(u)?,
        };
        let max_plane = plan.planes().last().copied().unwrap_or(0);
        upscale.check(caps.upscale.as_ref(), max_plane, rules.max_disparity)?;
        Ok(DepthRequest {
            plan,
            cdf,
            head,
            uncertainty_bound,
            min_confidence,
            format,
            encoding,
            calibration: cal,
            timeout_ms: self.timeout_ms,
            budget_ms,
            cloud_max_depth_m,
            point_cloud: self.point_cloud,
            upscale,
        })
    }

    /// The mode, and the plane rules of the head it runs on.
    fn mode<'c>(&self, caps: &'c Capabilities) -> Result<(Mode, &'c PlaneRules), RequestError> {
        let mode = Mode::parse(self.mode.as_deref().ok_or(RequestError::MissingParameter(
            "mode",
            "use mode=binary, quantized, selective or full",
        ))?)?;
        match caps.rules(mode) {
            Some(rules) => Ok((mode, rules)),
            None => Err(RequestError::ModeNotSupported(
                mode.to_string(),
                join(caps.modes().iter().map(|m| m.as_str())),
            )),
        }
    }

    /// The format (default png) and what it holds for the mode.
    fn format(&self, mode: Mode) -> Result<(OutputFormat, Encoding), RequestError> {
        let format = match &self.format {
            None => OutputFormat::Png,
            Some(f) => OutputFormat::parse(f)?,
        };
        match mode.encoding(format) {
            Some(encoding) => Ok((format, encoding)),
            None => Err(RequestError::FormatNotForMode {
                format: format.to_string(),
                mode: mode.to_string(),
                allowed: join(mode.formats().iter().map(|f| f.as_str())),
            }),
        }
    }

    /// Outputs in metres and point clouds need the calibration.
    fn check_calibration_needs(
        &self,
        cal: Option<Calibration>,
        format: OutputFormat,
        encoding: Encoding,
    ) -> Result<(), RequestError> {
        if self.point_cloud && cal.is_none() {
            return Err(RequestError::Calibration(
                "point_cloud is in metres and needs the calibration (focal_px and baseline_m, or a file)".into(),
            ));
        }
        if encoding.metric() && cal.is_none() {
            return Err(RequestError::Calibration(format!(
                "format={format} is in metres and needs the calibration: add focal_px and baseline_m (and cx, cy, doffs if not the defaults), or send a calib file"
            )));
        }
        Ok(())
    }

    /// Each mode takes only its own plane parameters (`cloud`: a point cloud, which may be cut at a
    /// depth).
    fn check_mode_parameters(&self, mode: Mode, cloud: bool) -> Result<(), RequestError> {
        let present = [
            ("disparity", self.disparity.is_some()),
            ("depth_m", self.depth_m.is_some()),
            ("levels", self.levels.is_some()),
            ("planes", self.planes.is_some()),
            ("depths_m", self.depths_m.is_some()),
            ("min", self.min.is_some()),
            ("max", self.max.is_some()),
            ("min_depth_m", self.min_depth_m.is_some()),
            ("max_depth_m", self.max_depth_m.is_some()),
            ("cdf", self.cdf.is_some()),
            ("upscale", self.upscale.is_some()),
            ("head", self.head.is_some()),
            ("max_uncertainty_px", self.max_uncertainty_px.is_some()),
            ("max_uncertainty_m", self.max_uncertainty_m.is_some()),
            ("keep", self.keep.is_some()),
            ("min_confidence", self.min_confidence.is_some()),
        ];
        let allowed: &[&str] = match (mode, cloud) {
            (Mode::Binary, false) => &["disparity", "depth_m", "upscale", "min_confidence"],
            (Mode::Binary, true) => &[
                "disparity",
                "depth_m",
                "max_depth_m",
                "upscale",
                "min_confidence",
            ],
            (Mode::Quantized, false) => &["levels", "planes", "depths_m", "cdf", "upscale", "head"],
            (Mode::Quantized, true) => &[
                "levels",
                "planes",
                "depths_m",
                "cdf",
                "max_depth_m",
                "upscale",
                "head",
            ],
            (Mode::Selective, _) => &["min", "max", "min_depth_m", "max_depth_m", "cdf", "head"],
            (Mode::Full, false) => &["cdf", "head"],
            (Mode::Full, true) => &["cdf", "max_depth_m", "head"],
        };
        // every mode with a disparity takes an uncertainty bound
        let bounds = ["max_uncertainty_px", "max_uncertainty_m", "keep"];
        let allowed: Vec<&str> = match mode {
            Mode::Binary => allowed.to_vec(),
            _ => allowed.iter().chain(&bounds).copied().collect(),
        };
        match present.iter().find(|(n, p)| *p && !allowed.contains(n)) {
            Some((name, _)) => Err(RequestError::BadParameter {
                name: name.to_string(),
                expected: "absent for this mode",
                value: format!("(mode={mode})"),
            }),
            None => Ok(()),
        }
    }

    /// The planes the mode tests.
    fn plane_plan(
        &self,
        mode: Mode,
        rules: &PlaneRules,
        cal: Option<Calibration>,
    ) -> Result<PlanePlan, RequestError> {
        Ok(match mode {
            Mode::Binary => PlanePlan::Binary {
                plane_px: rules.snap(self.binary_plane(rules, cal)?)?,
            },
            Mode::Quantized => PlanePlan::Quantized {
                planes_px: self.quantized_planes(rules, cal)?,
            },
            Mode::Selective => {
                let (lo, hi) = self.selective_bounds(rules, cal)?;
                let (d_min, d_max) = rules.selective_range(lo, hi)?;
                PlanePlan::Selective(PlaneRange {
                    d_min_px: d_min,
                    d_max_px: d_max,
                    step_px: rules.plane_step,
                })
            }
            Mode::Full => PlanePlan::Full(PlaneRange {
                d_min_px: 0,
                d_max_px: rules.max_disparity,
                step_px: rules.plane_step,
            }),
        })
    }

    /// Binary: the plane, px (given in px or metres).
    fn binary_plane(
        &self,
        rules: &PlaneRules,
        cal: Option<Calibration>,
    ) -> Result<f64, RequestError> {
        match (self.disparity, self.depth_m) {
            (Some(_), Some(_)) => Err(RequestError::Conflict("disparity", "depth_m")),
            (Some(d), None) => Ok(d),
            (None, Some(z)) => metres_to_px(Self::need_calibration(cal, "depth_m")?, "depth_m", z, rules),
            (None, None) => Err(RequestError::MissingParameter(
                "disparity",
                "binary needs the plane: disparity=D (px) or depth_m=Z with focal_px and baseline_m",
            )),
        }
    }

    /// Quantized: uniform levels, explicit planes in px, or depths in metres (any order).
    fn quantized_planes(
        &self,
        rules: &PlaneRules,
        cal: Option<Calibration>,
    ) -> Result<Vec<u32>, RequestError> {
        match (self.levels, &self.planes, &self.depths_m) {
            (Some(n), None, None) => rules.uniform_levels(n),
            (None, Some(p), None) => rules.explicit_planes(p),
            (None, None, Some(z)) => {
                let c = Self::need_calibration(cal, "depths_m")?;
                let mut d = z
                    .iter()
                    .map(|&z| metres_to_px(c, "depths_m", z, rules))
                    .collect::<Result<Vec<_>, _>>()?;
                d.sort_by(|a, b| a.total_cmp(b));
                rules.explicit_planes(&d)
            }
            (None, None, None) => Err(RequestError::MissingParameter(
                "levels",
                "quantized needs levels=N, planes=d1,d2,... (px) or depths_m=z1,z2,...",
            )),
            (Some(_), Some(_), _) => Err(RequestError::Conflict("levels", "planes")),
            (Some(_), _, Some(_)) => Err(RequestError::Conflict("levels", "depths_m")),
            (_, Some(_), Some(_)) => Err(RequestError::Conflict("planes", "depths_m")),
        }
    }

    /// Selective: the range's bounds in px (given in px, or in metres: the far depth is the small
    /// disparity).
    fn selective_bounds(
        &self,
        rules: &PlaneRules,
        cal: Option<Calibration>,
    ) -> Result<(f64, f64), RequestError> {
        let px = self.min.is_some() || self.max.is_some();
        let m = self.min_depth_m.is_some() || self.max_depth_m.is_some();
        if px && m {
            return Err(RequestError::Conflict("min/max", "min_depth_m/max_depth_m"));
        }
        if !m {
            let lo = self.min.ok_or(RequestError::MissingParameter(
                "min",
                "selective needs min=A and max=B (px)",
            ))?;
            let hi = self.max.ok_or(RequestError::MissingParameter(
                "max",
                "selective needs min=A and max=B (px)",
            ))?;
            return Ok((lo, hi));
        }
        let c = Self::need_calibration(cal, "min_depth_m/max_depth_m")?;
        let near = self.min_depth_m.ok_or(RequestError::MissingParameter(
            "min_depth_m",
            "selective in metres needs min_depth_m and max_depth_m",
        ))?;
        let far = self.max_depth_m.ok_or(RequestError::MissingParameter(
            "max_depth_m",
            "selective in metres needs min_depth_m and max_depth_m",
        ))?;
        if near.partial_cmp(&far) != Some(std::cmp::Ordering::Less) {
            return Err(RequestError::Planes(format!(
                "min_depth_m must be smaller than max_depth_m, got {} and {}",
                fmt_num(near),
                fmt_num(far)
            )));
        }
        Ok((
            metres_to_px(c, "max_depth_m", far, rules)?,
            metres_to_px(c, "min_depth_m", near, rules)?,
        ))
    }

    /// `format=ply` outside selective: the depth beyond which points are left out.
    fn cloud_max_depth(&self, cloud: bool) -> Result<Option<f64>, RequestError> {
        match (cloud, self.max_depth_m) {
            (true, Some(z)) if z.is_finite() && z > 0.0 => Ok(Some(z)),
            (true, Some(z)) => Err(RequestError::BadParameter {
                name: "max_depth_m".into(),
                expected: "a positive number of metres",
                value: fmt_num(z),
            }),
            _ => Ok(None),
        }
    }

    /// At most one uncertainty bound, in range (metres need the calibration).
    fn uncertainty_bound(
        &self,
        cal: Option<Calibration>,
    ) -> Result<Option<UncertaintyBound>, RequestError> {
        let given = [
            ("max_uncertainty_px", self.max_uncertainty_px),
            ("max_uncertainty_m", self.max_uncertainty_m),
            ("keep", self.keep),
        ];
        let mut set = given.iter().filter(|(_, v)| v.is_some());
        let Some(&(name, Some(v))) = set.next() else {
            return Ok(None);
        };
        if let Some((other, _)) = set.next() {
            return Err(RequestError::Conflict(name, other));
        }
        let bad = |expected: &'static str| RequestError::BadParameter {
            name: name.into(),
            expected,
            value: fmt_num(v),
        };
        Ok(Some(match name {
            "keep" if v > 0.0 && v <= 1.0 => UncertaintyBound::Keep(v),
            "keep" => return Err(bad("a fraction above 0 and at most 1")),
            _ if v <= 0.0 => return Err(bad("a positive bound")),
            "max_uncertainty_px" => UncertaintyBound::MaxPx(v),
            _ => {
                Self::need_calibration(cal, "max_uncertainty_m")?;
                UncertaintyBound::MaxMetres(v)
            }
        }))
    }

    /// The head that reads the mode's confidences: the one asked (`head=`), or the bundle's default.
    fn head(&self, mode: Mode, caps: &Capabilities, cdf: Cdf) -> Result<DepthHead, RequestError> {
        let agg = caps.aggregation.as_ref();
        let (allowed, default): (&[DepthHead], DepthHead) = match mode {
            Mode::Binary => return Ok(DepthHead::Argmax),
            Mode::Quantized => (
                &[DepthHead::Argmax, DepthHead::Sgm],
                if agg.is_some_and(|a| a.default_quantized) {
                    DepthHead::Sgm
                } else {
                    DepthHead::Argmax
                },
            ),
            Mode::Selective | Mode::Full => (
                &[DepthHead::Sgm, DepthHead::Regnet],
                if agg.is_some_and(|a| a.default_continuous) && cdf == Cdf::Monotone {
                    DepthHead::Sgm
                } else {
                    DepthHead::Regnet
                },
            ),
        };
        let Some(asked) = &self.head else {
            return Ok(default);
        };
        let bad = |expected: &'static str| RequestError::BadParameter {
            name: "head".into(),
            expected,
            value: asked.clone(),
        };
        let head = DepthHead::parse(asked).ok_or_else(|| bad("argmax, sgm or regnet"))?;
        if !allowed.contains(&head) {
            return Err(bad(match mode {
                Mode::Quantized => "argmax or sgm for quantized",
                _ => "sgm or regnet for selective and full",
            }));
        }
        if head == DepthHead::Sgm && agg.is_none() {
            return Err(bad(
                "not sgm for this model (its bundle has no aggregated head)",
            ));
        }
        if head == DepthHead::Sgm && cdf == Cdf::Paper {
            return Err(RequestError::Conflict("head=sgm", "cdf=paper"));
        }
        Ok(head)
    }
}

fn metres_to_px(
    c: Calibration,
    name: &str,
    z: f64,
    rules: &PlaneRules,
) -> Result<f64, RequestError> {
    let d = c.disparity_px(z)?;
    if d > rules.max_disparity as f64 {
        let closest = c.fb() / rules.max_disparity as f64;
        return Err(RequestError::Calibration(format!(
            "{name} {} m is a disparity of {} px, beyond the model's {} px; with this calibration the closest testable depth is {} m",
            fmt_num(z),
            fmt_fixed(d, 1),
            rules.max_disparity,
            fmt_fixed(closest, 3)
        )));
    }
    Ok(d)
}

#[cfg(test)]
mod tests {
    use super::*;

    const RULES: PlaneRules = PlaneRules {
        plane_step: 3,
        max_disparity: 192,
        range_multiple: 3,
    };
    const CAPS: Capabilities = Capabilities {
        binary: Some(RULES),
        continuous: Some(RULES),
        coarser_steps: true,
        paper_cdf: true,
        upscale: Some(UpscaleRule {
            reference_pixels: 290_000,
            max_factor: 3,
        }),
        aggregation: None,
    };

    fn parse(q: &str) -> Result<DepthRequest, RequestError> {
        let pairs: Vec<(&str, &str)> = q
            .split('&')
            .filter(|s| !s.is_empty())
            .map(|kv| kv.split_once('=').unwrap_or((kv, "")))
            .collect();
        DepthParams::from_pairs(pairs)?.validate(&CAPS)
    }

    #[test]
    fn modes() {
        let r = parse("mode=binary&disparity=31").unwrap();
        assert_eq!(r.plan, PlanePlan::Binary { plane_px: 30 });
        assert_eq!(r.format, OutputFormat::Png);
        let r = parse("mode=quantized&levels=4&format=json").unwrap();
        assert_eq!(
            r.plan,
            PlanePlan::Quantized {
                planes_px: vec![48, 96, 144]
            }
        );
        let r = parse("mode=quantized&planes=10,20,40").unwrap();
        assert_eq!(
            r.plan,
            PlanePlan::Quantized {
                planes_px: vec![9, 21, 39]
            }
        );
        let r = parse("mode=selective&min=17&max=61&format=labels").unwrap();
        assert_eq!(
            r.plan,
            PlanePlan::Selective(PlaneRange {
                d_min_px: 15,
                d_max_px: 63,
                step_px: 3
            })
        );
        let r = parse("mode=full&format=npy&timeout_ms=500").unwrap();
        assert_eq!(
            r.plan,
            PlanePlan::Full(PlaneRange {
                d_min_px: 0,
                d_max_px: 192,
                step_px: 3
            })
        );
        assert_eq!(r.timeout_ms, Some(500));
        assert_eq!(r.budget_ms, None);
        let r = parse("mode=quantized&levels=8&budget_ms=99.5").unwrap();
        assert_eq!(r.budget_ms, Some(99.5));
    }

    #[test]
    fn metres() {
        // f·B = 720 * 0.5 = 360 px·m: 10 m is 36 px
        let r = parse("mode=binary&depth_m=10&focal_px=720&baseline_m=0.5").unwrap();
        assert_eq!(r.plan, PlanePlan::Binary { plane_px: 36 });
        let r = parse("mode=selective&min_depth_m=5&max_depth_m=20&focal_px=720&baseline_m=0.5")
            .unwrap();
        assert_eq!(
            r.plan,
            PlanePlan::Selective(PlaneRange {
                d_min_px: 18,
                d_max_px: 72,
                step_px: 3
            })
        );
        let r = parse("mode=quantized&depths_m=20,5,10&focal_px=720&baseline_m=0.5").unwrap();
        assert_eq!(
            r.plan,
            PlanePlan::Quantized {
                planes_px: vec![18, 36, 72]
            }
        );
        assert_eq!(parse("mode=quantized&levels=4").unwrap().cdf, Cdf::Monotone);
        assert_eq!(
            parse("mode=quantized&levels=4&cdf=paper").unwrap().cdf,
            Cdf::Paper
        );
        let e = parse("mode=quantized&levels=4&cdf=cummax").unwrap_err();
        assert_eq!(e.code(), "bad_parameter");
        assert!(e.to_string().contains("monotone or paper"), "{e}");
        // binary (one plane) has no curve to read: there it would be silently meaningless
        assert_eq!(
            parse("mode=binary&disparity=9&cdf=paper")
                .unwrap_err()
                .code(),
            "bad_parameter"
        );
        let e = parse("mode=binary&depth_m=10").unwrap_err();
        assert_eq!(e.code(), "bad_calibration");
        assert!(e.to_string().contains("focal_px and baseline_m"));
        let e = parse("mode=binary&depth_m=1&focal_px=720&baseline_m=0.5").unwrap_err();
        assert!(
            e.to_string().contains("closest testable depth is 1.875 m"),
            "{e}"
        );
        assert_eq!(
            parse("mode=binary&depth_m=1&focal_px=720")
                .unwrap_err()
                .code(),
            "missing_parameter"
        );
    }

    #[test]
    fn bad_requests_say_what_to_fix() {
        let cases = [
            ("", "missing_parameter"),
            ("mode=fast", "unknown_mode"),
            ("mode=binary", "missing_parameter"),
            ("mode=binary&disparity=abc", "bad_parameter"),
            ("mode=binary&disparity=500", "bad_planes"),
            (
                "mode=binary&disparity=10&depth_m=3",
                "conflicting_parameters",
            ),
            (
                "mode=binary&disparity=10&format=labels",
                "format_not_for_mode",
            ),
            ("mode=binary&disparity=10&format=tiff", "unknown_format"),
            ("mode=binary&disparity=10&levels=4", "bad_parameter"),
            ("mode=binary&disparity=10&disparity=12", "bad_parameter"),
            ("mode=binary&dispariti=10", "unknown_parameter"),
            ("mode=quantized&levels=1", "bad_planes"),
            ("mode=quantized&levels=65", "bad_planes"),
            (
                "mode=quantized&levels=4&planes=10",
                "conflicting_parameters",
            ),
            ("mode=quantized&planes=30,20", "bad_planes"),
            ("mode=quantized&planes=", "bad_parameter"),
            ("mode=quantized&planes=,9,,12,", "bad_parameter"),
            ("mode=quantized&planes=9,12,", "bad_parameter"),
            ("mode=quantized&planes=9, ,12", "bad_parameter"),
            (
                "mode=quantized&depths_m=5,,2&focal_px=720&baseline_m=0.5",
                "bad_parameter",
            ),
            (
                "mode=binary&depth_m=10&focal_px=1e-300&baseline_m=0.5",
                "bad_calibration",
            ),
            ("mode=selective&min=40&max=40", "bad_planes"),
            ("mode=selective&min=40", "missing_parameter"),
            ("mode=full&min=3", "bad_parameter"),
            ("mode=full&timeout_ms=0", "bad_parameter"),
            ("mode=full&budget_ms=0", "bad_parameter"),
            ("mode=full&budget_ms=-20", "bad_parameter"),
            ("mode=full&budget_ms=NaN", "bad_parameter"),
            ("mode=full&budget_ms=inf", "bad_parameter"),
            ("mode=full&budget_ms=1e9", "bad_parameter"),
            ("mode=full&budget_ms=soon", "bad_parameter"),
        ];
        for (q, code) in cases {
            let e = parse(q).expect_err(q);
            assert_eq!(e.code(), code, "{q}: {e}");
        }
        assert_eq!(
            parse("mode=quantized&levels=1").unwrap_err().to_string(),
            "levels must be between 2 and 64, got 1"
        );
        // a computed number in a message has a fixed precision, whatever the input made of it
        let e = parse("mode=binary&depth_m=1e-300&focal_px=720&baseline_m=0.5").unwrap_err();
        let m = e.to_string();
        assert!(m.len() < 200 && m.contains("3.600e302 px"), "{m}");
    }

    #[test]
    fn capabilities_limit_modes() {
        let caps = Capabilities {
            continuous: None,
            ..CAPS
        };
        let e = DepthParams {
            mode: Some("full".into()),
            ..Default::default()
        }
        .validate(&caps)
        .unwrap_err();
        assert_eq!(e.code(), "mode_not_supported");
        assert!(e.to_string().contains("binary, quantized"));
    }

    #[test]
    fn upscale_is_for_the_binary_head_and_checked_against_its_rule() {
        assert_eq!(
            parse("mode=binary&disparity=9").unwrap().upscale,
            Upscale::Off
        );
        assert_eq!(
            parse("mode=binary&disparity=9&upscale=auto")
                .unwrap()
                .upscale,
            Upscale::Auto
        );
        assert_eq!(
            parse("mode=quantized&planes=6,12&upscale=3")
                .unwrap()
                .upscale,
            Upscale::Factor(3)
        );
        for (q, code) in [
            ("mode=selective&min=4&max=20&upscale=2", "bad_parameter"),
            ("mode=full&upscale=auto", "bad_parameter"),
            ("mode=binary&disparity=9&upscale=4", "bad_upscale"),
            ("mode=binary&disparity=99&upscale=2", "bad_upscale"),
            ("mode=binary&disparity=9&upscale=0", "bad_parameter"),
        ] {
            assert_eq!(parse(q).unwrap_err().code(), code, "{q}");
        }
        // a model without a rule: only the input's size
        let caps = Capabilities {
            upscale: None,
            ..CAPS
        };
        let pairs = [("mode", "binary"), ("disparity", "9"), ("upscale", "2")];
        let e = DepthParams::from_pairs(pairs)
            .unwrap()
            .validate(&caps)
            .unwrap_err();
        assert!(e.to_string().contains("no upscale rule"), "{e}");
    }

    #[test]
    fn the_head_is_the_bundles_default_or_the_one_asked() {
        use crate::aggregate::{Fill, SgmParams};
        let agg = Aggregation {
            params: SgmParams {
                p1: 0.5,
                p2: 4.0,
                paths: 8,
                tau: 0.0,
                scale: 32,
                max_cost: 9.0,
                uniqueness: 0,
                lr_max_diff: 0.0,
                fill: Fill::Auc,
            },
            default_quantized: false,
            default_continuous: true,
        };
        let caps = Capabilities {
            aggregation: Some(agg),
            ..CAPS
        };
        let p = |q: &str, caps: &Capabilities| {
            let pairs: Vec<(&str, &str)> =
                q.split('&').filter_map(|kv| kv.split_once('=')).collect();
            DepthParams::from_pairs(pairs).unwrap().validate(caps)
        };
        assert_eq!(p("mode=full", &caps).unwrap().head, DepthHead::Sgm);
        assert_eq!(
            p("mode=full&head=regnet", &caps).unwrap().head,
            DepthHead::Regnet
        );
        assert_eq!(
            p("mode=selective&min=3&max=30", &caps).unwrap().head,
            DepthHead::Sgm
        );
        // the paper's reading is the learned head's
        assert_eq!(
            p("mode=full&cdf=paper", &caps).unwrap().head,
            DepthHead::Regnet
        );
        assert_eq!(
            p("mode=full&cdf=paper&head=sgm", &caps).unwrap_err().code(),
            "conflicting_parameters"
        );
        assert_eq!(
            p("mode=quantized&levels=4", &caps).unwrap().head,
            DepthHead::Argmax
        );
        assert_eq!(
            p("mode=quantized&levels=4&head=sgm", &caps).unwrap().head,
            DepthHead::Sgm
        );
        for q in [
            "mode=quantized&levels=4&head=regnet",
            "mode=full&head=argmax",
            "mode=full&head=x",
        ] {
            assert_eq!(p(q, &caps).unwrap_err().code(), "bad_parameter", "{q}");
        }
        let e = p("mode=binary&disparity=9&head=sgm", &caps).unwrap_err();
        assert!(e.to_string().contains("absent for this mode"), "{e}");
        // without an aggregated head: the learned one, and sgm refused with the reason
        assert_eq!(p("mode=full", &CAPS).unwrap().head, DepthHead::Regnet);
        let e = p("mode=full&head=sgm", &CAPS).unwrap_err();
        assert!(e.to_string().contains("no aggregated head"), "{e}");
    }

    #[test]
    fn paper_cdf_needs_the_paper_graph() {
        let caps = Capabilities {
            paper_cdf: false,
            ..CAPS
        };
        let p = |q: &str| {
            let pairs: Vec<(&str, &str)> =
                q.split('&').filter_map(|kv| kv.split_once('=')).collect();
            DepthParams::from_pairs(pairs).unwrap().validate(&caps)
        };
        let e = p("mode=full&cdf=paper").unwrap_err();
        assert_eq!(e.code(), "bad_parameter");
        assert!(e.to_string().contains("no paper graph"), "{e}");
        // quantized reads the binary head, which always has the paper's bins
        assert!(p("mode=quantized&levels=4&cdf=paper").is_ok());
        assert!(p("mode=full").is_ok());
    }

    #[test]
    fn every_mode_offers_json_and_the_table_decides_validation() {
        for m in Mode::ALL {
            assert!(m.formats().contains(&OutputFormat::Json));
            for f in OutputFormat::ALL {
                assert_eq!(m.encoding(f).is_some(), m.formats().contains(&f));
            }
        }
        assert_eq!(Mode::Binary.encoding(OutputFormat::Labels), None);
        assert_eq!(
            Mode::Selective.encoding(OutputFormat::Labels),
            Some(Encoding::Labels)
        );
    }
}
