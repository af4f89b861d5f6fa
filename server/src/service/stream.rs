//! What the frames of a stream run: every frame the same validated request, or an adaptive stream's
//! frames (paper 3.3.1), whose controller moves the range from what each answered frame saw at the
//! fence. The transport only hands frames in and answers out, in order; the decisions are here.

use std::sync::Arc;

use bi3d_api::cameras::StereoCameras;
use bi3d_api::{Calibration, DepthParams, DepthRequest};

use super::{Service, Work};
use crate::depth::adaptive::{Adaptive, AdaptivePolicy, FenceReport};
use crate::error::ServiceError;

pub enum StreamFrames {
    Fixed(Arc<DepthRequest>),
    Adaptive {
        controller: Box<Adaptive>,
        calibration: Option<Calibration>,
        /// Every frame's budget, ms.
        budget_ms: Option<f64>,
        /// The cameras to rectify every frame's raw pair with, if asked.
        rectify: Option<Arc<StereoCameras>>,
    },
}

impl StreamFrames {
    /// The work of the next frame to start (adaptive: the range as the controller has it now; frames
    /// already running keep the plan they started with).
    pub fn next(&self) -> Work {
        match self {
            StreamFrames::Fixed(r) => Work::Depth(r.clone()),
            StreamFrames::Adaptive {
                controller,
                calibration,
                budget_ms,
                rectify,
            } => Work::Adaptive {
                plan: controller.plan(),
                calibration: *calibration,
                budget_ms: *budget_ms,
                rectify: rectify.clone(),
            },
        }
    }

    /// A frame was answered (called in the stream's order): an adaptive stream's controller takes
    /// what it saw at the fence. True when this frame extended the range.
    pub fn answered(&mut self, fence: Option<&FenceReport>) -> bool {
        match (self, fence) {
            (StreamFrames::Adaptive { controller, .. }, Some(report)) => controller.observe(report),
            _ => false,
        }
    }
}

impl Service {
    /// A stream whose every frame runs `params` (checked as every request is).
    pub fn fixed_frames(&self, params: &DepthParams) -> Result<StreamFrames, ServiceError> {
        Ok(StreamFrames::Fixed(self.validate(params)?))
    }

    /// An adaptive stream for a policy validated by `bi3d_api::adaptive::policy`.
    pub fn adaptive_frames(
        &self,
        policy: AdaptivePolicy,
        calibration: Option<Calibration>,
        budget_ms: Option<f64>,
        rectify: Option<Arc<StereoCameras>>,
    ) -> Result<StreamFrames, ServiceError> {
        let rules = self.capabilities.continuous.ok_or_else(|| {
            bi3d_api::RequestError::Planes(
                "adaptive depth needs a model with a continuous head".into(),
            )
        })?;
        let controller = Adaptive::new(policy, &rules, self.capabilities.coarser_steps)?;
        Ok(StreamFrames::Adaptive {
            controller: Box::new(controller),
            calibration,
            budget_ms,
            rectify,
        })
    }
}
