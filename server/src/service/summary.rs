//! What `GET /v1/model` and `GetModel` say about the served model: the bundle's heads and rules, the
//! engine's provider, the limits, the formats of each mode. Built once at start-up; the cost model's
//! live figures are added to each answer ([`super::Service::model_summary`]).

use bi3d_api::request::Capabilities;
use bi3d_api::response::{FormatSummary, GuidedFilterSummary, HeadSummary, Limits, RampStop};
use bi3d_api::ModelSummary;

use super::ServiceLimits;

/// The model card's file in a bundle (served at `GET /v1/model/card`).
pub const CARD: &str = "README.md";
use crate::engine::bundle::HeadSpec;
use crate::engine::Engine;

fn head(h: &Option<HeadSpec>, binary: bool) -> Option<HeadSummary> {
    h.as_ref().map(|h| {
        let r = h.rules();
        HeadSummary {
            plane_step_px: r.plane_step,
            max_disparity_px: r.max_disparity,
            range_multiple_px: r.range_multiple,
            regularization: h.regularization.clone(),
            max_levels: binary.then(|| r.max_levels()),
            guided_filter: h.guided_filter.as_ref().map(|g| GuidedFilterSummary {
                radius_px: g.radius,
                eps: g.eps,
                subsample: g.subsample,
            }),
            upscale: h.upscale,
        }
    })
}

pub(super) fn model_summary(
    engine: &Engine,
    capabilities: &Capabilities,
    limits: &ServiceLimits,
    has_card: bool,
) -> ModelSummary {
    let m = &engine.bundle.manifest;
    ModelSummary {
        name: m.name.clone(),
        description: m.description.clone(),
        modes: capabilities.modes().iter().map(|m| m.to_string()).collect(),
        shared_trunk: m.shared_trunk,
        feature_stride: m.feature_stride,
        max_disparity_px: m.max_disparity,
        pad_multiple: m.input.pad.multiple,
        min_input: [m.input.pad.min_height, m.input.pad.min_width],
        binary: head(&m.heads.binary, true),
        continuous: head(&m.heads.continuous, false),
        aggregated: capabilities.aggregation,
        execution_provider: engine.provider.as_str().to_string(),
        inference_precision: engine.precision.as_str().to_string(),
        inference_precision_rule: engine.precision_rule().to_string(),
        stage_io: crate::engine::resident::StageIo::as_str(engine.device_resident).to_string(),
        pair_cost: engine.pair_cost.as_str().to_string(),
        segrefine: engine.segrefine.as_str().to_string(),
        segnet_canvas: engine.segnet_canvas.as_str().to_string(),
        onnxruntime: crate::engine::runtime::library_version(),
        provenance: m.provenance.clone(),
        card: has_card.then(|| "/v1/model/card".to_string()),
        limits: Limits {
            max_pixels: limits.max_pixels,
            max_body_bytes: limits.max_body_bytes as u64,
            device_memory_budget_bytes: limits.device_memory_budget,
            memory_budget_bytes: limits.memory_budget,
            memory_budget_rule: limits.memory_budget_rule.clone(),
            memory_idle_bytes: 0,
            memory_reserved_bytes: 0,
        },
        formats: capabilities
            .modes()
            .iter()
            .map(|mode| {
                let formats = mode
                    .formats()
                    .iter()
                    .map(|f| FormatSummary {
                        format: f.as_str().to_string(),
                        content_type: f.content_type().to_string(),
                        extension: f.extension().to_string(),
                        metric: mode.encoding(*f).is_some_and(|e| e.metric()),
                    })
                    .collect();
                (mode.to_string(), formats)
            })
            .collect(),
        color_ramp: crate::codec::encode::RAMP
            .iter()
            .map(|&(at, c)| RampStop {
                at,
                rgb: c.map(|v| v as u8),
            })
            .collect(),
        cost_model: Vec::new(),
        queue_factor: 1.0,
        budget_margin: 1.1,
        memory_model: Vec::new(),
        calibration: String::new(),
    }
}
