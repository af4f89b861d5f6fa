//! What a request runs ([`Work`]): a validated request of one of the four modes, or one adaptive
//! stream frame; and what the service's other parts read off it (its head, its planes, what a budget
//! may answer it with).

use std::sync::Arc;

use bi3d_api::cameras::StereoCameras;
use bi3d_api::request::Capabilities;
use bi3d_api::{Calibration, DepthRequest, PlaneRange};

use bi3d_api::aggregate::DepthHead;

use crate::budget::CostHead;
use crate::depth::adaptive::AdaptivePlan;
use crate::engine::Head;

/// What a request runs.
#[derive(Debug, Clone)]
pub enum Work {
    /// A validated request of one of the four modes.
    Depth(Arc<DepthRequest>),
    /// One adaptive stream frame: selective depth over the plan's range plus its fence plane.
    Adaptive {
        plan: AdaptivePlan,
        calibration: Option<Calibration>,
        /// The stream's frame budget, ms: the range keeps its span and coarsens its step to fit.
        budget_ms: Option<f64>,
        /// The stream's cameras, when its frames are raw pairs to rectify.
        rectify: Option<Arc<StereoCameras>>,
    },
}

impl Work {
    /// The `mode` label.
    pub fn mode_label(&self) -> &'static str {
        match self {
            Work::Depth(r) => r.mode().as_str(),
            Work::Adaptive { .. } => "adaptive",
        }
    }

    /// The plane spacing of a continuous range, px (0 for binary and quantized).
    pub fn step_px(&self) -> u32 {
        match self {
            Work::Depth(r) => r.plan.range().map_or(0, |r| r.step_px),
            Work::Adaptive { plan, .. } => plan.step_px,
        }
    }

    /// The head whose trunk runs the planes (the aggregated head reads the binary trunk's).
    pub(super) fn head(&self) -> Head {
        match self {
            Work::Depth(r) if !r.mode().uses_continuous_head() || r.head == DepthHead::Sgm => {
                Head::Binary
            }
            _ => Head::Continuous,
        }
    }

    /// What the latency budget's cost model measures this work as.
    pub(super) fn cost_head(&self) -> CostHead {
        match self {
            Work::Depth(r) if r.head == DepthHead::Sgm => CostHead::Aggregated,
            _ if self.head() == Head::Binary => CostHead::Binary,
            _ => CostHead::Continuous,
        }
    }

    /// Runs on a pair upsampled by `upscale=` (binary and quantized).
    pub(super) fn upscales(&self) -> bool {
        matches!(self, Work::Depth(r) if !r.mode().uses_continuous_head())
    }

    pub(super) fn calibration(&self) -> Option<Calibration> {
        match self {
            Work::Depth(r) => r.calibration,
            Work::Adaptive { calibration, .. } => *calibration,
        }
    }

    /// The cameras to rectify the raw pair with, if asked.
    pub fn rectify(&self) -> Option<Arc<StereoCameras>> {
        match self {
            Work::Depth(r) => r.rectify.clone(),
            Work::Adaptive { rectify, .. } => rectify.clone(),
        }
    }

    pub(super) fn budget_ms(&self) -> Option<f64> {
        match self {
            Work::Depth(r) => r.budget_ms,
            Work::Adaptive { budget_ms, .. } => *budget_ms,
        }
    }

    /// The heads it runs, its binary planes and its continuous range's planes.
    pub(super) fn footprint(&self) -> (Vec<Head>, usize, usize) {
        match self {
            Work::Depth(r) if self.head() == Head::Binary => {
                (vec![Head::Binary], r.plan.planes().len(), 0)
            }
            Work::Depth(r) => (vec![Head::Continuous], 0, r.plan.planes().len()),
            Work::Adaptive { plan, .. } => (
                vec![Head::Continuous, Head::Binary],
                1,
                range_of(plan).planes().len(),
            ),
        }
    }

    /// Planes SegNet runs (adaptive frames: the range and the fence).
    pub(super) fn plane_count(&self) -> usize {
        match self {
            Work::Depth(r) => r.plan.planes().len(),
            Work::Adaptive { plan, .. } => range_of(plan).planes().len() + 1,
        }
    }

    /// What a budget may answer this work with, finest first (the work itself first).
    pub(super) fn ladder(&self, caps: &Capabilities) -> Vec<Work> {
        match self {
            Work::Depth(r) => {
                let Some(rules) = caps.rules(r.mode()) else {
                    return vec![self.clone()];
                };
                r.plan
                    .ladder(rules, caps.coarser_steps)
                    .into_iter()
                    .map(|plan| {
                        Work::Depth(Arc::new(DepthRequest {
                            plan,
                            ..(**r).clone()
                        }))
                    })
                    .collect()
            }
            Work::Adaptive {
                plan,
                calibration,
                budget_ms,
                rectify,
            } => {
                let ranges = match (&caps.continuous, caps.coarser_steps) {
                    (Some(rules), true) => rules.step_ladder(range_of(plan)),
                    _ => vec![range_of(plan)],
                };
                ranges
                    .into_iter()
                    .map(|r| Work::Adaptive {
                        plan: AdaptivePlan {
                            d_min_px: r.d_min_px,
                            d_max_px: r.d_max_px,
                            step_px: r.step_px,
                            ..*plan
                        },
                        calibration: *calibration,
                        budget_ms: *budget_ms,
                        rectify: rectify.clone(),
                    })
                    .collect()
            }
        }
    }

    /// "quantized depth with 3 planes at 384x1248 (padded)", for budget messages.
    pub(super) fn describe(&self, padded: (u32, u32)) -> String {
        let n = self.plane_count();
        let planes = if n == 1 {
            "1 plane".to_string()
        } else {
            format!("{n} planes")
        };
        let step = match self.step_px() {
            0 => String::new(),
            s => format!(" {s} px apart"),
        };
        format!(
            "{} depth with {planes}{step} at {}x{} (padded)",
            self.mode_label(),
            padded.0,
            padded.1
        )
    }
}

fn range_of(plan: &AdaptivePlan) -> PlaneRange {
    PlaneRange {
        d_min_px: plan.d_min_px,
        d_max_px: plan.d_max_px,
        step_px: plan.step_px,
    }
}
