//! The aggregated head's parameters (semi-global aggregation over the binary head's plane
//! confidences; the server's `depth::aggregate`, the reference `bi3d_model.aggregate`). They come from
//! the bundle's manifest (`heads.aggregated`), chosen on generated scenes; `/v1/model` shows them.

use serde::{Deserialize, Serialize};

/// Which head reads the plane confidences (`head=`): quantized takes `argmax` or `sgm`, selective and
/// full `sgm` or `regnet`; the defaults are the bundle's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DepthHead {
    /// Quantized: the argmax of the CDF bins at each pixel (paper eqs. 5-6).
    Argmax,
    /// Semi-global aggregation over the binary head's monotone plane confidences.
    Sgm,
    /// Selective, full: the learned head, RegNet's area under the curve (DispRefine for `cdf=paper`).
    Regnet,
}

impl DepthHead {
    pub const ALL: [DepthHead; 3] = [DepthHead::Argmax, DepthHead::Sgm, DepthHead::Regnet];

    pub fn as_str(&self) -> &'static str {
        match self {
            DepthHead::Argmax => "argmax",
            DepthHead::Sgm => "sgm",
            DepthHead::Regnet => "regnet",
        }
    }

    pub fn parse(s: &str) -> Option<DepthHead> {
        Self::ALL.into_iter().find(|h| h.as_str() == s)
    }
}

/// A bundle's aggregated head: its parameters and which modes read it unless asked otherwise.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Aggregation {
    pub params: SgmParams,
    /// Quantized reads the aggregated bins by default (else the argmax).
    pub default_quantized: bool,
    /// Selective and full read the aggregated head by default (else RegNet).
    pub default_continuous: bool,
}

/// How pixels that fail a check get their disparity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Fill {
    /// The area under the monotone curve of the same confidences.
    Auc,
    /// The smaller of the nearest valid neighbours on the row (the KITTI devkit's rule).
    Background,
}

/// Semi-global aggregation over the plane bins (penalties in nats, costs in integer units).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SgmParams {
    /// Penalty of a one-bin change between neighbours, nats.
    pub p1: f64,
    /// Penalty of a larger jump, nats (lowered across colour edges by `tau`).
    pub p2: f64,
    /// 4 (left, right, up, down) or 8 (and the diagonals).
    pub paths: u32,
    /// The gradient rule: P2 / (1 + g / tau) for a step across a colour difference g (0..255), never
    /// below P1; 0 keeps P2 everywhere.
    #[serde(default)]
    pub tau: f64,
    /// Cost units per nat.
    pub scale: u32,
    /// The cost of a bin of (nearly) no mass, nats.
    pub max_cost: f64,
    /// Uniqueness check: a bin two or more from the winner within this many percent of its
    /// aggregated cost makes the pixel invalid (0: no check).
    #[serde(default)]
    pub uniqueness: u32,
    /// Left-right check: the right view's winner more than this many px off makes the pixel invalid
    /// (0: no check).
    #[serde(default)]
    pub lr_max_diff: f64,
    /// What invalid pixels take.
    #[serde(default = "default_fill")]
    pub fill: Fill,
}

fn default_fill() -> Fill {
    Fill::Auc
}

/// Aggregated costs are 16-bit signed: the sum over the paths of (largest cost + P1 + P2) must fit.
pub const MAX_AGGREGATED: u32 = i16::MAX as u32;

impl SgmParams {
    /// `nats` in cost units: floor(nats * scale + 0.5).
    pub fn units(&self, nats: f64) -> u32 {
        (nats * self.scale as f64 + 0.5).floor().max(0.0) as u32
    }

    /// Whether the parameters make sense and their arithmetic fits 16 bits.
    pub fn check(&self) -> Result<(), String> {
        if self.paths != 4 && self.paths != 8 {
            return Err(format!("paths must be 4 or 8, got {}", self.paths));
        }
        if !(self.p1.is_finite() && self.p2.is_finite() && 0.0 <= self.p1 && self.p1 <= self.p2) {
            return Err(format!(
                "need 0 <= p1 <= p2, got p1 {} and p2 {}",
                self.p1, self.p2
            ));
        }
        if self.scale == 0 || !(self.max_cost.is_finite() && self.max_cost > 0.0) {
            return Err("scale and max_cost must be positive".into());
        }
        if !(self.tau.is_finite() && self.tau >= 0.0) {
            return Err(format!("tau must be >= 0, got {}", self.tau));
        }
        let per_path = self.units(self.max_cost) + self.units(self.p1) + self.units(self.p2);
        if self.paths * per_path > MAX_AGGREGATED {
            return Err(format!(
                "paths x (max_cost + p1 + p2) = {} cost units, over {MAX_AGGREGATED}: lower the scale",
                self.paths * per_path
            ));
        }
        if !(self.lr_max_diff.is_finite() && self.lr_max_diff >= 0.0) || self.uniqueness > 100 {
            return Err("lr_max_diff must be >= 0 and uniqueness a percentage".into());
        }
        Ok(())
    }
}
