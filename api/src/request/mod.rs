//! Depth requests: the parameters of each mode as a client sends them (HTTP query or gRPC message),
//! and their validation into a [`DepthRequest`] the server can run.

use std::fmt;

use crate::aggregate::{Aggregation, DepthHead};
use crate::planes::PlaneRange;
use crate::planes::{fmt_fixed, fmt_num};
use crate::upscale::{Upscale, UpscaleRule};
use crate::{Calibration, PlanePlan, PlaneRules, RequestError};

mod formats;
mod params;
#[cfg(test)]
mod tests;
mod validate;

pub use formats::{Encoding, Mode, OutputFormat, ENCODINGS};
pub use params::{DepthParams, ParamKind, Parameter, PARAMETERS};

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
    /// Rectify the raw pair with these cameras before it runs (`rectify=true`).
    pub rectify: Option<std::sync::Arc<crate::cameras::StereoCameras>>,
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
    /// end (docs/http-api.md, "Monotone confidences").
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
