//! From a depth result to what the client asked for: the bytes of a format and the JSON summary.

use bi3d_api::response::{DisparityStats, LabelFractions, PlaneStat, StageTimings};
use bi3d_api::{Calibration, DepthSummary, Mode, OutputFormat};

use crate::codec::encode;
use crate::depth::heads::{LABEL_CLOSER, LABEL_FARTHER, LABEL_IN_RANGE};
use crate::depth::{DepthMap, DepthResult};

pub struct Rendered {
    pub body: Vec<u8>,
    pub content_type: &'static str,
}

/// Encodes `result` in `format` (already validated for its mode). `left_rgb8` is the left view, for
/// the binary overlay picture.
pub fn render(
    result: &DepthResult,
    format: OutputFormat,
    left_rgb8: &[u8],
    max_disparity: u32,
    summary: &DepthSummary,
) -> Rendered {
    let (w, h) = (result.width, result.height);
    let body = match (&result.map, format) {
        (_, OutputFormat::Json) => serde_json::to_vec_pretty(summary).expect("summary serialises"),
        (DepthMap::Binary { confidence }, OutputFormat::Png) => encode::png_gray8(
            w,
            h,
            confidence
                .iter()
                .map(|&c| if c >= 0.5 { 255 } else { 0 })
                .collect(),
        ),
        (DepthMap::Binary { confidence }, OutputFormat::Confidence) => encode::png_gray8(
            w,
            h,
            confidence
                .iter()
                .map(|&c| (c * 255.0).round().clamp(0.0, 255.0) as u8)
                .collect(),
        ),
        (DepthMap::Binary { confidence }, OutputFormat::Color) => {
            let closer: Vec<bool> = confidence.iter().map(|&c| c >= 0.5).collect();
            encode::png_rgb8(w, h, encode::fence_overlay(left_rgb8, &closer))
        }
        (DepthMap::Binary { confidence }, OutputFormat::Npy) => {
            encode::npy_f32(&[h, w], confidence)
        }
        (DepthMap::Quantized { levels, .. }, OutputFormat::Png) => {
            encode::png_gray8(w, h, levels.clone())
        }
        (DepthMap::Quantized { levels, .. }, OutputFormat::Color) => {
            let top = result.planes.len().max(1) as f32;
            let v: Vec<f32> = levels.iter().map(|&l| l as f32).collect();
            encode::png_rgb8(w, h, encode::colorize(&v, 0.0, top))
        }
        (DepthMap::Quantized { disparity, .. }, OutputFormat::Npy) => {
            encode::npy_f32(&[h, w], disparity)
        }
        (DepthMap::Continuous { disparity, .. }, OutputFormat::Png) => {
            encode::png_gray16(w, h, encode::kitti_disparity(disparity))
        }
        (DepthMap::Continuous { disparity, .. }, OutputFormat::Npy) => {
            encode::npy_f32(&[h, w], disparity)
        }
        (DepthMap::Continuous { labels, .. }, OutputFormat::Labels) => {
            encode::png_gray8(w, h, labels.clone())
        }
        (DepthMap::Continuous { disparity, labels }, OutputFormat::Color) => {
            let [lo, hi] = match result.mode {
                Mode::Selective => result
                    .range
                    .map(|[a, b]| [a as f32, b as f32])
                    .unwrap_or([0.0, max_disparity as f32]),
                // full range: colour over what the scene spans, so a far scene is not all one colour
                _ => robust_range(disparity),
            };
            let mut rgb = encode::colorize(disparity, lo, hi);
            for (px, &l) in rgb.chunks_exact_mut(3).zip(labels) {
                match l {
                    LABEL_CLOSER => px.copy_from_slice(&[255, 255, 255]),
                    LABEL_FARTHER => px.copy_from_slice(&[0, 0, 0]),
                    _ => {}
                }
            }
            encode::png_rgb8(w, h, rgb)
        }
        (map, f) => unreachable!(
            "format {f} was validated for mode {:?}: {:?}",
            result.mode,
            std::mem::discriminant(map)
        ),
    };
    Rendered {
        body,
        content_type: format.content_type(),
    }
}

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
        cdf: None,
        timings,
    }
}
