//! The gRPC stream clients' parameters (`bi3d-stream`, `bi3d-log`): the HTTP query string a user
//! already knows, turned into the proto's `DepthParams` and `AdaptiveConfig` with the API crate's
//! own validation.

use bi3d_api::proto as pb;
use bi3d_api::DepthParams;

fn pairs(q: &str) -> Vec<(&str, &str)> {
    q.split('&')
        .filter(|s| !s.is_empty())
        .map(|kv| kv.split_once('=').unwrap_or((kv, "")))
        .collect()
}

/// `mode=quantized&levels=8&focal_px=...` as the stream's `DepthParams`, answers in `output`.
pub fn depth_params(q: &str, output: pb::OutputEncoding) -> anyhow::Result<pb::DepthParams> {
    let p = DepthParams::from_pairs(pairs(q))?;
    let mode = match p.mode.as_deref() {
        Some("binary") => pb::Mode::Binary,
        Some("quantized") => pb::Mode::Quantized,
        Some("selective") => pb::Mode::Selective,
        Some("full") => pb::Mode::Full,
        other => {
            anyhow::bail!("--params needs mode=binary|quantized|selective|full, got {other:?}")
        }
    };
    Ok(pb::DepthParams {
        mode: mode as i32,
        disparity: p.disparity,
        depth_m: p.depth_m,
        levels: p.levels,
        planes: p.planes.unwrap_or_default(),
        depths_m: p.depths_m.unwrap_or_default(),
        min: p.min,
        max: p.max,
        min_depth_m: p.min_depth_m,
        max_depth_m: p.max_depth_m,
        cdf: p.cdf,
        upscale: p.upscale,
        head: p.head,
        max_uncertainty_px: p.max_uncertainty_px,
        max_uncertainty_m: p.max_uncertainty_m,
        keep: p.keep,
        min_confidence: p.min_confidence,
        calibration: match (p.focal_px, p.baseline_m) {
            (Some(f), Some(b)) => Some(pb::Calibration {
                focal_px: f,
                baseline_m: b,
                cx: p.cx,
                cy: p.cy,
                doffs: p.doffs,
                file: Vec::new(),
                left_camera: None,
                right_camera: None,
            }),
            _ => None,
        },
        output: output as i32,
        timeout_ms: p.timeout_ms.unwrap_or(0),
        budget_ms: p.budget_ms,
        point_cloud: false,
        rectify: p.rectify,
    })
}

/// `near_min=24&near_max=48&fence=9&...` as the stream's `AdaptiveConfig` (the proto's field
/// names; the server checks the values).
#[allow(dead_code)] // bi3d-log's; bi3d-stream includes this file too
pub fn adaptive_config(q: &str) -> anyhow::Result<pb::AdaptiveConfig> {
    let mut a = pb::AdaptiveConfig::default();
    for (k, v) in pairs(q) {
        let num = || -> anyhow::Result<f64> {
            v.parse::<f64>()
                .map_err(|_| anyhow::anyhow!("--adaptive {k}={v}: not a number"))
        };
        let whole = || -> anyhow::Result<u32> {
            v.parse::<u32>()
                .map_err(|_| anyhow::anyhow!("--adaptive {k}={v}: not a whole number"))
        };
        match k {
            "near_min" => a.near_min = Some(num()?),
            "near_max" => a.near_max = Some(num()?),
            "near_min_depth_m" => a.near_min_depth_m = Some(num()?),
            "near_max_depth_m" => a.near_max_depth_m = Some(num()?),
            "fence" => a.fence = Some(num()?),
            "fence_depth_m" => a.fence_depth_m = Some(num()?),
            "plane_budget" => a.plane_budget = whole()?,
            "trigger_fraction" => a.trigger_fraction = num()?,
            "trigger_area_px" => a.trigger_area_px = whole()?,
            "hold_frames" => a.hold_frames = whole()?,
            "release_fraction" => a.release_fraction = num()?,
            other => anyhow::bail!(
                "--adaptive: unknown parameter {other:?} (near_min, near_max, near_min_depth_m, near_max_depth_m, fence, fence_depth_m, plane_budget, trigger_fraction, trigger_area_px, hold_frames, release_fraction)"
            ),
        }
    }
    Ok(a)
}
