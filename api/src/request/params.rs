//! The parameters of a request as a client sends them, read from `key=value` pairs (an HTTP
//! query) into [`DepthParams`], typed but not yet checked against each other or the model.

use super::*;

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
    /// The rig's raw cameras, from the transport (HTTP `calib_left`/`calib_right` parts or a `calib`
    /// file with stereoRectify's matrices; gRPC `calibration.left_camera`/`right_camera` or `file`):
    /// their rectified projections are the calibration, and `rectify` resamples the pair with them.
    pub cameras: Option<std::sync::Arc<crate::cameras::StereoCameras>>,
    /// Rectify the raw pair with `cameras` before it runs.
    pub rectify: bool,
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

/// What a query parameter's value is (its schema in the OpenAPI document).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ParamKind {
    /// A finite number.
    Number,
    /// A whole number.
    Integer,
    /// Comma-separated numbers, no empty entries.
    List,
    /// `true` or `false` (also `1` or `0`).
    Boolean,
    /// A word from a fixed set (the modes, formats, heads ...) or, for `upscale`, a word or a factor.
    Word,
}

/// One query parameter of `POST /depth`: its name, what its value is, and what it does (the gRPC
/// `DepthParams` message has a field for each).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Parameter {
    pub name: &'static str,
    pub kind: ParamKind,
    pub doc: &'static str,
}

const fn param(name: &'static str, kind: ParamKind, doc: &'static str) -> Parameter {
    Parameter { name, kind, doc }
}

/// Every query parameter [`DepthParams::from_pairs`] accepts (and the OpenAPI document lists).
pub const PARAMETERS: &[Parameter] = {
    use ParamKind::*;
    &[
        param("mode", Word, "Required: binary, quantized, selective or full."),
        param("format", Word, "The answer's format (default png); which ones each mode offers is in /v1/model."),
        param("disparity", Number, "binary: the plane, in px."),
        param("depth_m", Number, "binary: the plane, in metres (needs a calibration)."),
        param("levels", Integer, "quantized: N levels, from N-1 uniform planes over the model's range."),
        param("planes", List, "quantized: explicit ascending planes, in px."),
        param("depths_m", List, "quantized: explicit planes in metres, any order (needs a calibration)."),
        param("min", Number, "selective: the range's near end, in px."),
        param("max", Number, "selective: the range's far end, in px."),
        param("min_depth_m", Number, "selective: the range's near end, in metres (needs a calibration)."),
        param("max_depth_m", Number, "selective: the range's far end, in metres (needs a calibration)."),
        param("focal_px", Number, "Calibration: the focal length, px (1 to 1e6)."),
        param("baseline_m", Number, "Calibration: the baseline, metres (0.1 mm to 10 m)."),
        param("cx", Number, "Calibration: the principal point's x, px (default: the image centre)."),
        param("cy", Number, "Calibration: the principal point's y, px (default: the image centre)."),
        param("doffs", Number, "Calibration: the disparity offset, px (default 0)."),
        param("rectify", Boolean, "Rectify the raw pair with both cameras' calibration (calib_left and calib_right parts, or a calib file with stereoRectify's matrices) before it runs; the answer is in the rectified left camera."),
        param("timeout_ms", Integer, "The request's deadline, ms (default: the server's --default-timeout-ms; 504 past it)."),
        param("cdf", Word, "quantized, selective, full: monotone (default) or paper."),
        param("budget_ms", Number, "A latency budget, ms from the images' arrival: the planes are thinned to fit it."),
        param("upscale", Word, "binary, quantized: auto, 1 (default) or a whole factor the pair is enlarged by before it runs."),
        param("head", Word, "quantized: argmax or sgm; selective, full: sgm or regnet (default: the bundle's)."),
        param("max_uncertainty_px", Number, "quantized, selective, full: pixels whose sigma is over this many px become invalid."),
        param("max_uncertainty_m", Number, "quantized, selective, full: pixels whose depth's sigma is over this many metres become invalid (needs a calibration)."),
        param("keep", Number, "quantized, selective, full: keep only this fraction (0, 1] of the pixels with a disparity, the most certain."),
        param("min_confidence", Number, "binary: pixels whose confidence in their side is below this (0.5 to 1) are undecided."),
    ]
};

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
            let Some(name) = PARAMETERS.iter().map(|p| p.name).find(|&n| n == k) else {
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
                "rectify" => {
                    p.rectify = match v.trim() {
                        "true" | "1" => true,
                        "false" | "0" => false,
                        _ => {
                            return Err(RequestError::BadParameter {
                                name: name.into(),
                                expected: "true or false",
                                value: v.to_string(),
                            })
                        }
                    }
                }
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
}
