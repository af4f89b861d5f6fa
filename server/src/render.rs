//! From a depth result to what the client asked for: the bytes of its format and the JSON summary.
//! The one place results are rendered, above `depth`; the bytes themselves come from `codec::encode`.

use bi3d_api::response::{
    CalibrationSummary, DepthStats, DisparityStats, LabelFractions, PlaneStat, StageTimings,
};
use bi3d_api::{Calibration, DepthSummary, Encoding, Mode};

use crate::codec::encode;
use crate::depth::heads::{LABEL_CLOSER, LABEL_FARTHER, LABEL_IN_RANGE};
use crate::depth::{DepthMap, DepthResult};

#[derive(Debug)]
pub struct Rendered {
    pub body: Vec<u8>,
    pub content_type: &'static str,
    /// Colour pictures of disparity (`format=color` of selective and full): the disparities, px,
    /// at the two ends of the colour ramp, so a legend can say what a colour means.
    pub color_range: Option<[f32; 2]>,
}

/// A calibration resolved for one image: its principal point known and checked.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rig {
    pub cal: Calibration,
    pub cx: f64,
    pub cy: f64,
}

impl Rig {
    pub fn summary(&self) -> CalibrationSummary {
        CalibrationSummary {
            focal_px: self.cal.focal_px,
            baseline_m: self.cal.baseline_m,
            cx: self.cx,
            cy: self.cy,
            doffs: self.cal.doffs,
        }
    }

    fn depth(&self, d: f32) -> f32 {
        if !d.is_finite() {
            return f32::NAN;
        }
        self.cal
            .depth_m(d as f64)
            .map_or(f32::INFINITY, |z| z as f32)
    }
}

/// Depth in metres per pixel (REP 117): Z = f·B / (d + doffs); NaN where unknown, +Inf beyond
/// infinity (d + doffs ≤ 0) or farther than a selective range, −Inf closer than it. Quantized pixels
/// get their bin midpoint's depth; binary pixels closer than the fence the fence's depth (the bound
/// the answer proves), farther +Inf.
pub fn depth_map(result: &DepthResult, rig: &Rig) -> Vec<f32> {
    match &result.map {
        DepthMap::Binary { confidence } => {
            let fence = rig.depth(result.planes.first().copied().unwrap_or(0) as f32);
            confidence
                .iter()
                .map(|&c| if c >= 0.5 { fence } else { f32::INFINITY })
                .collect()
        }
        DepthMap::Quantized { disparity, .. } => disparity.iter().map(|&d| rig.depth(d)).collect(),
        DepthMap::Continuous { disparity, labels } => disparity
            .iter()
            .zip(labels)
            .map(|(&d, &l)| match l {
                LABEL_FARTHER => f32::INFINITY,
                LABEL_CLOSER => f32::NEG_INFINITY,
                _ => rig.depth(d),
            })
            .collect(),
    }
}

/// Points (metres, left camera frame) and their colours.
pub type Cloud = (Vec<[f32; 3]>, Vec<[u8; 3]>);

/// The point cloud of a result: every pixel with a finite depth (at most `max_depth_m`) as
/// ((u − cx)·Z/f, (v − cy)·Z/f, Z) in the left camera's frame, coloured from the left view.
pub fn point_cloud(
    result: &DepthResult,
    rig: &Rig,
    left_rgb8: &[u8],
    max_depth_m: Option<f64>,
) -> Cloud {
    let depth = depth_map(result, rig);
    let w = result.width;
    let max = max_depth_m.map_or(f32::INFINITY, |m| m as f32);
    let f = rig.cal.focal_px;
    let (mut points, mut colors) = (Vec::new(), Vec::new());
    for (i, &z) in depth.iter().enumerate() {
        if !(z.is_finite() && z > 0.0 && z <= max) {
            continue;
        }
        let (u, v) = ((i % w) as f64, (i / w) as f64);
        let zf = z as f64;
        points.push([
            ((u - rig.cx) * zf / f) as f32,
            ((v - rig.cy) * zf / f) as f32,
            z,
        ]);
        let c = left_rgb8.get(i * 3..i * 3 + 3).unwrap_or(&[0, 0, 0]);
        colors.push([c[0], c[1], c[2]]);
    }
    (points, colors)
}

/// What a metric encoding needs besides the result.
#[derive(Debug, Clone, Copy)]
pub struct Metric {
    pub rig: Rig,
    /// `format=ply`: points farther than this are left out.
    pub cloud_max_depth_m: Option<f64>,
}

/// Encodes `result` as `encoding` says (the table `bi3d_api::request::ENCODINGS`, which validation
/// also read). `left_rgb8` is the left view, for the binary overlay picture and the point cloud's
/// colours; `metric` the calibration of the metric encodings. An encoding that does not fit the
/// result's map, or a metric one without a calibration, is an error, never a panic (validation makes
/// it unreachable; a unit test walks the whole table).
pub fn render(
    result: &DepthResult,
    encoding: Encoding,
    left_rgb8: &[u8],
    max_disparity: u32,
    summary: &DepthSummary,
    metric: Option<&Metric>,
) -> Result<Rendered, String> {
    let (w, h) = (result.width, result.height);
    if encoding.metric() && metric.is_none() {
        return Err(format!("{encoding:?} needs a calibration"));
    }
    let disparity = match &result.map {
        DepthMap::Quantized { disparity, .. } | DepthMap::Continuous { disparity, .. } => {
            Some(disparity)
        }
        DepthMap::Binary { .. } => None,
    };
    let mut color_range = None;
    let (body, content_type) = match (encoding, &result.map, metric) {
        (Encoding::DepthNpy, DepthMap::Quantized { .. } | DepthMap::Continuous { .. }, Some(m)) => {
            (
                encode::npy_f32(&[h, w], &depth_map(result, &m.rig)),
                "application/x-npy",
            )
        }
        (Encoding::Depth16, DepthMap::Quantized { .. } | DepthMap::Continuous { .. }, Some(m)) => (
            encode::png_gray16(w, h, encode::depth_mm(&depth_map(result, &m.rig))),
            PNG,
        ),
        (Encoding::Pfm, _, _) if disparity.is_some() => (
            encode::pfm(w, h, disparity.expect("checked")),
            "image/x-portable-floatmap",
        ),
        (Encoding::Ply, _, Some(m)) => {
            let (points, colors) = point_cloud(result, &m.rig, left_rgb8, m.cloud_max_depth_m);
            let comment = format!(
                "bi3d-serve {} depth, metres, left camera frame (x right, y down, z forward), f={} cx={} cy={}",
                result.mode, m.rig.cal.focal_px, m.rig.cx, m.rig.cy
            );
            (encode::ply(&points, &colors, &comment), "application/x-ply")
        }
        _ => render_image(
            result,
            encoding,
            left_rgb8,
            max_disparity,
            summary,
            &mut color_range,
        )?,
    };
    Ok(Rendered {
        body,
        content_type,
        color_range,
    })
}

fn render_image(
    result: &DepthResult,
    encoding: Encoding,
    left_rgb8: &[u8],
    max_disparity: u32,
    summary: &DepthSummary,
    color_range: &mut Option<[f32; 2]>,
) -> Result<(Vec<u8>, &'static str), String> {
    let (w, h) = (result.width, result.height);
    let (body, content_type) = match (encoding, &result.map) {
        (Encoding::Json, _) => (
            serde_json::to_vec_pretty(summary).expect("summary serialises"),
            "application/json",
        ),
        (Encoding::Npy, map) => {
            let values = match map {
                DepthMap::Binary { confidence } => confidence,
                DepthMap::Quantized { disparity, .. } | DepthMap::Continuous { disparity, .. } => {
                    disparity
                }
            };
            (encode::npy_f32(&[h, w], values), "application/x-npy")
        }
        (Encoding::Mask, DepthMap::Binary { confidence }) => (
            encode::png_gray8(
                w,
                h,
                confidence
                    .iter()
                    .map(|&c| if c >= 0.5 { 255 } else { 0 })
                    .collect(),
            ),
            PNG,
        ),
        (Encoding::Confidence8, DepthMap::Binary { confidence }) => (
            encode::png_gray8(
                w,
                h,
                confidence
                    .iter()
                    .map(|&c| (c * 255.0).round().clamp(0.0, 255.0) as u8)
                    .collect(),
            ),
            PNG,
        ),
        (Encoding::FenceOverlay, DepthMap::Binary { confidence }) => {
            let closer: Vec<bool> = confidence.iter().map(|&c| c >= 0.5).collect();
            (
                encode::png_rgb8(w, h, encode::fence_overlay(left_rgb8, &closer)),
                PNG,
            )
        }
        (Encoding::Levels, DepthMap::Quantized { levels, .. }) => {
            (encode::png_gray8(w, h, levels.clone()), PNG)
        }
        (Encoding::LevelColors, DepthMap::Quantized { levels, .. }) => {
            let top = result.planes.len().max(1) as f32;
            let v: Vec<f32> = levels.iter().map(|&l| l as f32).collect();
            (encode::png_rgb8(w, h, encode::colorize(&v, 0.0, top)), PNG)
        }
        (Encoding::Disparity16, DepthMap::Continuous { disparity, .. }) => (
            encode::png_gray16(w, h, encode::kitti_disparity(disparity)),
            PNG,
        ),
        (Encoding::Labels, DepthMap::Continuous { labels, .. }) => {
            (encode::png_gray8(w, h, labels.clone()), PNG)
        }
        (Encoding::DisparityColors, DepthMap::Continuous { disparity, labels }) => {
            let [lo, hi] = match result.mode {
                Mode::Selective => result
                    .range
                    .map(|[a, b]| [a as f32, b as f32])
                    .unwrap_or([0.0, max_disparity as f32]),
                // full range: colour over what the scene spans, so a far scene is not all one colour
                _ => robust_range(disparity),
            };
            *color_range = Some([lo, hi]);
            let mut rgb = encode::colorize(disparity, lo, hi);
            for (px, &l) in rgb.chunks_exact_mut(3).zip(labels) {
                match l {
                    LABEL_CLOSER => px.copy_from_slice(&[255, 255, 255]),
                    LABEL_FARTHER => px.copy_from_slice(&[0, 0, 0]),
                    _ => {}
                }
            }
            (encode::png_rgb8(w, h, rgb), PNG)
        }
        (e, _) => return Err(format!("a {} result has no {e:?} encoding", result.mode)),
    };
    Ok((body, content_type))
}

const PNG: &str = "image/png";

fn robust_range(d: &[f32]) -> [f32; 2] {
    let mut v: Vec<f32> = d.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return [0.0, 1.0];
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let at = |q: f32| v[((v.len() - 1) as f32 * q) as usize];
    let (lo, hi) = (at(0.01), at(0.99));
    [lo.min(hi - 1.0).max(0.0), hi.max(lo + 1.0)]
}

fn fraction(n: usize, total: usize) -> f64 {
    if total == 0 {
        0.0
    } else {
        n as f64 / total as f64
    }
}

/// The JSON summary (also the source of the response headers).
pub fn summarize(
    result: &DepthResult,
    model: &str,
    calibration: Option<Calibration>,
    rig: Option<&Rig>,
    timings: StageTimings,
) -> DepthSummary {
    let total = result.width * result.height;
    let depth = |d: u32| calibration.and_then(|c| c.depth_m(d as f64));
    let mut level_fractions = None;
    let mut label_fractions = None;
    let mut disparity = None;
    let closer_than: Vec<f64> = match &result.map {
        DepthMap::Binary { confidence } => vec![fraction(
            confidence.iter().filter(|&&c| c >= 0.5).count(),
            total,
        )],
        DepthMap::Quantized { levels, .. } => {
            let n = result.planes.len();
            let mut counts = vec![0usize; n + 1];
            for &l in levels {
                counts[l as usize] += 1;
            }
            level_fractions = Some(counts.iter().map(|&c| fraction(c, total)).collect());
            // closer than plane i = in a level above i
            (0..n)
                .map(|i| fraction(counts[i + 1..].iter().sum(), total))
                .collect()
        }
        DepthMap::Continuous {
            disparity: d,
            labels,
        } => {
            let count = |l: u8| labels.iter().filter(|&&x| x == l).count();
            if result.mode == Mode::Selective {
                label_fractions = Some(LabelFractions {
                    farther: fraction(count(LABEL_FARTHER), total),
                    in_range: fraction(count(LABEL_IN_RANGE), total),
                    closer: fraction(count(LABEL_CLOSER), total),
                });
            }
            let mut valid: Vec<f32> = d.iter().copied().filter(|v| v.is_finite()).collect();
            valid.sort_by(|a, b| a.total_cmp(b));
            if !valid.is_empty() {
                disparity = Some(DisparityStats {
                    min_px: valid[0] as f64,
                    median_px: valid[valid.len() / 2] as f64,
                    max_px: valid[valid.len() - 1] as f64,
                    valid_fraction: fraction(valid.len(), total),
                });
            }
            result
                .planes
                .iter()
                .map(|&p| {
                    let n = d
                        .iter()
                        .zip(labels)
                        .filter(|(v, l)| **l == LABEL_CLOSER || (v.is_finite() && **v > p as f32))
                        .count();
                    fraction(n, total)
                })
                .collect()
        }
    };
    DepthSummary {
        mode: result.mode.to_string(),
        width: result.width as u32,
        height: result.height as u32,
        model: model.to_string(),
        planes_px: result.planes.clone(),
        planes: result
            .planes
            .iter()
            .zip(closer_than)
            .map(|(&p, f)| PlaneStat {
                disparity_px: p,
                depth_m: depth(p),
                fraction_closer: f,
            })
            .collect(),
        range_px: result.range,
        level_fractions,
        label_fractions,
        disparity,
        upscale: (!result.mode.uses_continuous_head()).then_some(result.upscale),
        cdf: None,
        head: None,
        depth: rig
            .filter(|_| result.mode != Mode::Binary)
            .and_then(|rig| depth_stats(&depth_map(result, rig), total)),
        calibration: rig.map(Rig::summary),
        budget: None,
        timings,
    }
}

fn depth_stats(depth: &[f32], total: usize) -> Option<DepthStats> {
    let mut v: Vec<f32> = depth.iter().copied().filter(|z| z.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    Some(DepthStats {
        min_m: v[0] as f64,
        median_m: v[v.len() / 2] as f64,
        max_m: v[v.len() - 1] as f64,
        valid_fraction: fraction(v.len(), total),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::depth::Timings;
    use bi3d_api::request::ENCODINGS;

    fn result(mode: Mode) -> DepthResult {
        let (w, h) = (4, 2);
        let map = match mode {
            Mode::Binary => DepthMap::Binary {
                confidence: vec![0.2, 0.8, 0.5, 0.0, 1.0, 0.4, 0.6, 0.9],
            },
            Mode::Quantized => DepthMap::Quantized {
                levels: vec![0, 1, 2, 3, 3, 2, 1, 0],
                disparity: vec![12.0; 8],
            },
            Mode::Selective | Mode::Full => DepthMap::Continuous {
                disparity: vec![20.0, f32::NAN, 30.0, 40.0, 50.0, 60.0, f32::NAN, 45.0],
                labels: vec![1, 0, 1, 1, 1, 1, 2, 1],
            },
        };
        DepthResult {
            mode,
            width: w,
            height: h,
            planes: vec![24, 48, 96],
            range: mode.uses_continuous_head().then_some([18, 63]),
            map,
            timings: Timings::default(),
            upscale: 1,
        }
    }

    #[test]
    fn every_row_of_the_table_renders_and_says_its_content_type() {
        for &(mode, format, encoding) in ENCODINGS {
            let r = result(mode);
            let rig = Rig {
                cal: Calibration::new(500.0, 0.1).unwrap(),
                cx: 1.5,
                cy: 0.5,
            };
            let metric = Metric {
                rig,
                cloud_max_depth_m: None,
            };
            let summary = summarize(&r, "m", Some(rig.cal), Some(&rig), StageTimings::default());
            let rgb = vec![128u8; r.width * r.height * 3];
            let out = render(&r, encoding, &rgb, 192, &summary, Some(&metric))
                .unwrap_or_else(|e| panic!("{mode} {format}: {e}"));
            assert_eq!(out.content_type, format.content_type(), "{mode} {format}");
            assert!(!out.body.is_empty());
            if out.content_type == PNG {
                let img = image::load_from_memory(&out.body).unwrap();
                assert_eq!((img.width(), img.height()), (4, 2), "{mode} {format}");
            }
        }
    }

    #[test]
    fn an_encoding_of_another_mode_is_an_error_not_a_panic() {
        let r = result(Mode::Binary);
        let summary = summarize(&r, "m", None, None, StageTimings::default());
        let e = render(&r, Encoding::Labels, &[], 192, &summary, None).unwrap_err();
        assert!(e.contains("binary"), "{e}");
        let e = render(&r, Encoding::Ply, &[], 192, &summary, None).unwrap_err();
        assert!(e.contains("calibration"), "{e}");
    }
}
