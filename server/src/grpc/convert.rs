//! Between the protobuf messages and the service's types.

use bi3d_api::cameras::{Camera, DistortionModel, StereoCameras};
use bi3d_api::proto as pb;
use bi3d_api::response::StageTimings;
use bi3d_api::{DepthParams, Mode, RequestError};

use crate::codec::decode::{
    both_views, decode_encoded, decode_raw, DecodeError, RawFormat, RgbImage, SizeLimit,
};
use crate::depth::uncertainty::sigma_metres;
use crate::depth::DepthMap;
use crate::error::ServiceError;
use crate::service::Answer;

pub fn mode_name(m: i32) -> Result<&'static str, RequestError> {
    match pb::Mode::try_from(m) {
        Ok(pb::Mode::Binary) => Ok("binary"),
        Ok(pb::Mode::Quantized) => Ok("quantized"),
        Ok(pb::Mode::Selective) => Ok("selective"),
        Ok(pb::Mode::Full) => Ok("full"),
        Ok(pb::Mode::Unspecified) => Err(RequestError::MissingParameter(
            "mode",
            "set params.mode to MODE_BINARY, MODE_QUANTIZED, MODE_SELECTIVE or MODE_FULL",
        )),
        Err(_) => Err(RequestError::UnknownMode(format!("enum value {m}"))),
    }
}

pub fn mode_enum(m: Mode) -> pb::Mode {
    match m {
        Mode::Binary => pb::Mode::Binary,
        Mode::Quantized => pb::Mode::Quantized,
        Mode::Selective => pb::Mode::Selective,
        Mode::Full => pb::Mode::Full,
    }
}

/// `params` -> the same typed parameters an HTTP query gives. `output` maps to the HTTP `format`
/// of the same content (raw arrays to `format=npy`, the same float32 values).
pub fn params(p: &pb::DepthParams) -> Result<DepthParams, RequestError> {
    check_output(p)?;
    let list = |v: &Vec<f64>| (!v.is_empty()).then(|| v.clone());
    let mut d = DepthParams {
        mode: Some(mode_name(p.mode)?.to_string()),
        format: Some(output_format(p).to_string()),
        disparity: p.disparity,
        depth_m: p.depth_m,
        levels: p.levels,
        planes: list(&p.planes),
        depths_m: list(&p.depths_m),
        min: p.min,
        max: p.max,
        min_depth_m: p.min_depth_m,
        max_depth_m: p.max_depth_m,
        timeout_ms: (p.timeout_ms > 0).then_some(p.timeout_ms),
        cdf: p.cdf.clone(),
        upscale: p.upscale.clone(),
        head: p.head.clone(),
        max_uncertainty_px: p.max_uncertainty_px,
        max_uncertainty_m: p.max_uncertainty_m,
        keep: p.keep,
        min_confidence: p.min_confidence,
        budget_ms: p.budget_ms,
        point_cloud: p.point_cloud,
        ..Default::default()
    };
    with_calibration(&mut d, p)?;
    Ok(d)
}

/// Only the calibration and rectification of `p` (adaptive streams: the mode is the stream's own).
pub fn calibration_params(p: &pb::DepthParams) -> Result<DepthParams, RequestError> {
    let mut d = DepthParams::default();
    with_calibration(&mut d, p)?;
    Ok(d)
}

/// `p`'s calibration (fields, a file or the raw cameras) and `rectify`, into `d`.
fn with_calibration(d: &mut DepthParams, p: &pb::DepthParams) -> Result<(), RequestError> {
    d.rectify = p.rectify;
    if let Some(c) = &p.calibration {
        if let Some(cameras) = typed_cameras(c)? {
            d.cameras = Some(std::sync::Arc::new(cameras));
        } else if c.file.is_empty() {
            d.focal_px = Some(c.focal_px);
            d.baseline_m = Some(c.baseline_m);
            d.cx = c.cx;
            d.cy = c.cy;
            d.doffs = c.doffs;
        } else {
            let file = calibration_file(c)?;
            d.calibration_file = Some(file.calibration);
            d.cameras = file.cameras.map(std::sync::Arc::new);
        }
    }
    Ok(())
}

/// Whether a `Calibration` message has any of its number fields set.
fn has_fields(c: &pb::Calibration) -> bool {
    c.focal_px != 0.0
        || c.baseline_m != 0.0
        || c.cx.is_some()
        || c.cy.is_some()
        || c.doffs.is_some()
}

/// The raw cameras of a `Calibration` message's camera fields (both or neither), with nothing
/// else beside them.
fn typed_cameras(c: &pb::Calibration) -> Result<Option<StereoCameras>, RequestError> {
    let cameras = match (&c.left_camera, &c.right_camera) {
        (None, None) => return Ok(None),
        (Some(l), Some(r)) => StereoCameras::new(
            camera("calibration.left_camera", l)?,
            camera("calibration.right_camera", r)?,
        )?,
        (Some(_), None) | (None, Some(_)) => {
            return Err(RequestError::Calibration(
                "give both calibration.left_camera and calibration.right_camera, or neither".into(),
            ))
        }
    };
    if has_fields(c) {
        return Err(RequestError::Conflict(
            "calibration.left_camera/right_camera",
            "calibration.focal_px/baseline_m/cx/cy/doffs",
        ));
    }
    if !c.file.is_empty() {
        return Err(RequestError::Conflict(
            "calibration.left_camera/right_camera",
            "calibration.file",
        ));
    }
    Ok(Some(cameras))
}

/// A `CameraInfo` message as a camera.
fn camera(which: &str, c: &pb::CameraInfo) -> Result<Camera, RequestError> {
    let model = DistortionModel::parse(&c.distortion_model, &c.d)
        .map_err(|e| RequestError::Calibration(format!("{which}: {e}")))?;
    Camera::new(which, (c.width, c.height), model, &c.d, &c.k, &c.r, &c.p)
}

/// The standard file a `Calibration` message carries, read, with no number field beside it.
fn calibration_file(c: &pb::Calibration) -> Result<bi3d_api::calib::CalibFile, RequestError> {
    if has_fields(c) {
        return Err(RequestError::Conflict(
            "calibration.file",
            "calibration.focal_px/baseline_m/cx/cy/doffs",
        ));
    }
    bi3d_api::calib::read(&c.file)
}

/// The HTTP `format` of an `output` encoding.
fn output_format(p: &pb::DepthParams) -> &'static str {
    match pb::OutputEncoding::try_from(p.output) {
        Ok(pb::OutputEncoding::Png) => "png",
        Ok(pb::OutputEncoding::Depth) => "depth",
        Ok(pb::OutputEncoding::Depth16) => "depth16",
        Ok(pb::OutputEncoding::Pfm) => "pfm",
        Ok(pb::OutputEncoding::Ply) => "ply",
        _ => "npy",
    }
}

/// Whether the answer is encoded bytes (PNG, depth, depth16, PFM, PLY) rather than raw arrays.
pub fn encoded_output(p: &pb::DepthParams) -> bool {
    !matches!(
        pb::OutputEncoding::try_from(p.output),
        Ok(pb::OutputEncoding::Unspecified | pb::OutputEncoding::Raw) | Err(_)
    )
}

/// `params.output` must be a value the proto defines.
fn check_output(p: &pb::DepthParams) -> Result<(), RequestError> {
    pb::OutputEncoding::try_from(p.output)
        .map(|_| ())
        .map_err(|_| RequestError::BadParameter {
            name: "params.output".into(),
            expected: "OUTPUT_ENCODING_UNSPECIFIED, _RAW, _PNG, _DEPTH, _DEPTH16, _PFM or _PLY",
            value: p.output.to_string(),
        })
}

pub fn image(
    img: Option<&pb::Image>,
    field: &'static str,
    limit: SizeLimit,
) -> Result<RgbImage, ServiceError> {
    let missing = || ServiceError::Upload {
        code: "missing_part",
        message: format!("{field} image is missing"),
    };
    let img = img.ok_or_else(missing)?;
    match &img.data {
        Some(pb::image::Data::Encoded(bytes)) => Ok(decode_encoded(bytes, field, limit)?),
        Some(pb::image::Data::Raw(raw)) => {
            let format = match pb::PixelFormat::try_from(raw.format) {
                Ok(pb::PixelFormat::Gray8) => RawFormat::Gray8,
                Ok(pb::PixelFormat::Rgb8) => RawFormat::Rgb8,
                Ok(pb::PixelFormat::Bgr8) => RawFormat::Bgr8,
                _ => {
                    return Err(DecodeError::PixelType {
                        field,
                        detail: format!("raw format {}", raw.format),
                    }
                    .into());
                }
            };
            Ok(decode_raw(
                &raw.data,
                field,
                raw.width,
                raw.height,
                format,
                raw.row_stride as usize,
                limit,
            )?)
        }
        None => Err(missing()),
    }
}

pub fn pair(
    left: Option<&pb::Image>,
    right: Option<&pb::Image>,
    limit: SizeLimit,
) -> Result<(RgbImage, RgbImage), ServiceError> {
    both_views(
        || image(left, "left", limit),
        || image(right, "right", limit),
    )
}

fn f32_array(h: usize, w: usize, v: &[f32]) -> pb::Array {
    let mut data = Vec::with_capacity(v.len() * 4);
    for x in v {
        data.extend_from_slice(&x.to_le_bytes());
    }
    pb::Array {
        shape: vec![h as u32, w as u32],
        dtype: pb::ElementType::Float32 as i32,
        data,
    }
}

fn u8_array(h: usize, w: usize, v: Vec<u8>) -> pb::Array {
    pb::Array {
        shape: vec![h as u32, w as u32],
        dtype: pb::ElementType::Uint8 as i32,
        data: v,
    }
}

pub fn timings(t: &StageTimings) -> pb::Timings {
    pb::Timings {
        decode_ms: t.decode_ms,
        featnet_ms: t.featnet_ms,
        planes_ms: t.planes_ms,
        head_ms: t.head_ms,
        encode_ms: t.encode_ms,
        queue_ms: t.queue_ms,
        total_ms: t.total_ms,
    }
}

/// The response of one estimate: arrays, or the PNG the HTTP API would send.
pub fn response(answer: &Answer) -> pb::EstimateResponse {
    let (result, summary) = (&answer.result, &answer.summary);
    let step_px = answer.ran.step_px();
    let png = answer.encoded.as_ref().map(|e| e.body.clone());
    let (h, w) = (result.height, result.width);
    let mut r = pb::EstimateResponse {
        mode: mode_enum(result.mode) as i32,
        width: w as u32,
        height: h as u32,
        planes_px: result.planes.clone(),
        range: result.range.map(|[a, b]| pb::Range {
            min_px: a,
            max_px: b,
            step_px,
        }),
        timings: Some(timings(&summary.timings)),
        planes: summary
            .planes
            .iter()
            .map(|p| pb::PlaneStat {
                disparity_px: p.disparity_px,
                depth_m: p.depth_m,
                fraction_closer: p.fraction_closer,
            })
            .collect(),
        model: summary.model.clone(),
        rectified: answer.ran.rectify().is_some(),
        budget: summary.budget.as_ref().map(|b| pb::Budget {
            budget_ms: b.budget_ms,
            predicted_ms: b.predicted_ms,
            queued_ms: b.queued_ms,
            actual_ms: b.actual_ms,
            planes_asked: b.planes_asked,
            planes_used: b.planes_used,
            step_px: b.step_px.unwrap_or(0),
            upscale_asked: b.upscale_asked.unwrap_or(0),
        }),
        upscale: summary.upscale.unwrap_or(0),
        head: summary.head.clone().unwrap_or_default(),
        ..Default::default()
    };
    if let Some(bytes) = png {
        let is_png = match &answer.ran {
            crate::service::Work::Depth(req) => req.format == bi3d_api::OutputFormat::Png,
            crate::service::Work::Adaptive { .. } => true,
        };
        if is_png {
            r.png = bytes;
        } else {
            r.encoded = bytes;
            r.content_type = answer
                .encoded
                .as_ref()
                .map_or("", |e| e.content_type)
                .to_string();
        }
        return r;
    }
    if let Some(rig) = &answer.rig {
        if result.mode != Mode::Binary {
            r.depth_m = Some(f32_array(h, w, &crate::render::depth_map(result, rig)));
        }
    }
    if let Some(u) = &result.uncertainty {
        r.uncertainty = Some(f32_array(h, w, &u.sigma_px));
        r.density = u.kept.map_or(1.0, |k| k.density);
        if let (
            Some(rig),
            DepthMap::Quantized { disparity, .. } | DepthMap::Continuous { disparity, .. },
        ) = (&answer.rig, &result.map)
        {
            let metres: Vec<f32> = u
                .sigma_px
                .iter()
                .zip(disparity)
                .map(|(&s, &d)| sigma_metres(s, d, &rig.cal).unwrap_or(f32::NAN))
                .collect();
            r.uncertainty_m = Some(f32_array(h, w, &metres));
        }
    }
    if let Some((points, colors)) = &answer.cloud {
        let flat: Vec<f32> = points.iter().flatten().copied().collect();
        r.points = Some(pb::Array {
            shape: vec![points.len() as u32, 3],
            ..f32_array(1, flat.len(), &flat)
        });
        r.colors = Some(pb::Array {
            shape: vec![colors.len() as u32, 3],
            dtype: pb::ElementType::Uint8 as i32,
            data: colors.iter().flatten().copied().collect(),
        });
    }
    match &result.map {
        DepthMap::Binary { confidence } => {
            r.confidence = Some(f32_array(h, w, confidence));
            // 1 closer, 0 farther, 2 undecided (min_confidence)
            let side = |c| match crate::render::side(c, result.min_confidence) {
                Some(closer) => closer as u8,
                None => 2,
            };
            r.labels = Some(u8_array(
                h,
                w,
                confidence.iter().map(|&c| side(c)).collect(),
            ));
        }
        DepthMap::Quantized { levels, disparity } => {
            r.disparity = Some(f32_array(h, w, disparity));
            r.labels = Some(u8_array(h, w, levels.clone()));
        }
        DepthMap::Continuous { disparity, labels } => {
            r.disparity = Some(f32_array(h, w, disparity));
            r.labels = Some(u8_array(h, w, labels.clone()));
        }
    }
    r
}

/// Little-endian float32 array contents (for clients and tests).
pub fn read_f32(a: &pb::Array) -> Vec<f32> {
    a.data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}
