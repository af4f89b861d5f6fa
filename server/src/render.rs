//! From a depth result to what the client asked for: the bytes of its format and the JSON summary.
//! The one place results are rendered, above `depth`; the bytes themselves come from `codec::encode`.

use bi3d_api::response::{
    CalibrationSummary, DepthStats, DisparityStats, LabelFractions, PlaneStat, StageTimings,
};
use bi3d_api::{Calibration, DepthSummary, Encoding, Mode};

use crate::codec::encode;
use crate::depth::heads::{LABEL_CLOSER, LABEL_FARTHER, LABEL_IN_RANGE, LEVEL_INVALID};
use crate::depth::uncertainty::sigma_metres;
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
            rectified: false,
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
        (
            Encoding::SigmaMetresNpy,
            DepthMap::Quantized { .. } | DepthMap::Continuous { .. },
            Some(m),
        ) => {
            let (sigma, disparity) = (sigma_of(result)?, disparity.expect("checked"));
            let metres: Vec<f32> = sigma
                .iter()
                .zip(disparity)
                .map(|(&s, &d)| sigma_metres(s, d, &m.rig.cal).unwrap_or(f32::NAN))
                .collect();
            (encode::npy_f32(&[h, w], &metres), "application/x-npy")
        }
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
        (Encoding::SigmaNpy, _) => (
            encode::npy_f32(&[h, w], sigma_of(result)?),
            "application/x-npy",
        ),
        (Encoding::Sigma16, _) => (
            encode::png_gray16(w, h, encode::kitti_disparity(sigma_of(result)?)),
            PNG,
        ),
        (Encoding::Mask, DepthMap::Binary { confidence }) => (
            encode::png_gray8(
                w,
                h,
                confidence
                    .iter()
                    .map(|&c| match side(c, result.min_confidence) {
                        Some(true) => 255,
                        Some(false) => 0,
                        None => UNDECIDED,
                    })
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
            let mut rgb = encode::fence_overlay(left_rgb8, &closer);
            // undecided pixels in grey
            for (px, &c) in rgb.chunks_exact_mut(3).zip(confidence) {
                if side(c, result.min_confidence).is_none() {
                    px.copy_from_slice(&[128, 128, 128]);
                }
            }
            (encode::png_rgb8(w, h, rgb), PNG)
        }
        (Encoding::Levels, DepthMap::Quantized { levels, .. }) => {
            (encode::png_gray8(w, h, levels.clone()), PNG)
        }
        (Encoding::LevelColors, DepthMap::Quantized { levels, .. }) => {
            let top = result.planes.len().max(1) as f32;
            let v: Vec<f32> = levels.iter().map(|&l| l as f32).collect();
            let mut rgb = encode::colorize(&v, 0.0, top);
            for (px, &l) in rgb.chunks_exact_mut(3).zip(levels) {
                if l == LEVEL_INVALID {
                    px.copy_from_slice(&NO_DEPTH);
                }
            }
            (encode::png_rgb8(w, h, rgb), PNG)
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
            for ((px, &l), &d) in rgb.chunks_exact_mut(3).zip(labels).zip(disparity) {
                match l {
                    LABEL_CLOSER => px.copy_from_slice(&[255, 255, 255]),
                    LABEL_FARTHER => px.copy_from_slice(&[0, 0, 0]),
                    // in range, its disparity taken by an uncertainty bound
                    _ if !d.is_finite() => px.copy_from_slice(&NO_DEPTH),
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
/// The 8-bit mask's value of an undecided pixel (binary `min_confidence`).
const UNDECIDED: u8 = 128;
/// Colour pictures: a pixel an uncertainty bound left without a depth.
const NO_DEPTH: [u8; 3] = [128, 128, 128];

/// A binary pixel's side, closer (true) or farther, or None when its confidence in either is below
/// `min_confidence`.
pub fn side(c: f32, min_confidence: Option<f32>) -> Option<bool> {
    match min_confidence {
        Some(m) if c.max(1.0 - c) < m => None,
        _ => Some(c >= 0.5),
    }
}

/// The σ map of a result that has one (validation lets only those ask for it).
fn sigma_of(result: &DepthResult) -> Result<&[f32], String> {
    result
        .uncertainty
        .as_ref()
        .map(|u| &u.sigma_px[..])
        .ok_or_else(|| format!("this {} answer has no uncertainty", result.mode))
}

fn robust_range(d: &[f32]) -> [f32; 2] {
    let mut v: Vec<f32> = d.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return [0.0, 1.0];
    }
    let last = v.len() - 1;
    let at = |q: f32| (last as f32 * q) as usize;
    let [lo, hi] = order_stats(&mut v, [at(0.01), at(0.99)]);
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
            for &l in levels.iter().filter(|&&l| l != LEVEL_INVALID) {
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
            if let Some([min, median, max]) = min_median_max(&mut valid) {
                disparity = Some(DisparityStats {
                    min_px: min as f64,
                    median_px: median as f64,
                    max_px: max as f64,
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
        uncertainty: result
            .uncertainty
            .as_ref()
            .and_then(|u| uncertainty_summary(u, result, rig)),
        undecided_fraction: match (&result.map, result.min_confidence) {
            (DepthMap::Binary { confidence }, Some(m)) => Some(fraction(
                confidence
                    .iter()
                    .filter(|&&c| side(c, Some(m)).is_none())
                    .count(),
                total,
            )),
            _ => None,
        },
        depth: rig
            .filter(|_| result.mode != Mode::Binary)
            .and_then(|rig| depth_stats(&depth_map(result, rig), total)),
        calibration: rig.map(Rig::summary),
        budget: None,
        timings,
    }
}

/// σ's quantiles over the pixels that have one, and what the bound kept.
fn uncertainty_summary(
    u: &crate::depth::Uncertainty,
    result: &DepthResult,
    rig: Option<&Rig>,
) -> Option<bi3d_api::response::UncertaintySummary> {
    let mut v: Vec<f32> = u
        .sigma_px
        .iter()
        .copied()
        .filter(|s| s.is_finite())
        .collect();
    if v.is_empty() {
        return None;
    }
    let last = v.len() - 1;
    let at = |q: f64| (last as f64 * q).round() as usize;
    let [p10, p50, p90] = order_stats(&mut v, [at(0.1), at(0.5), at(0.9)]).map(f64::from);
    let p50_m = match (&result.map, rig) {
        (
            DepthMap::Quantized { disparity, .. } | DepthMap::Continuous { disparity, .. },
            Some(r),
        ) => {
            let mut m: Vec<f32> = u
                .sigma_px
                .iter()
                .zip(disparity)
                .filter_map(|(&s, &d)| sigma_metres(s, d, &r.cal))
                .collect();
            let mid = m.len() / 2;
            (!m.is_empty()).then(|| order_stats(&mut m, [mid])[0] as f64)
        }
        _ => None,
    };
    Some(bi3d_api::response::UncertaintySummary {
        p10_px: p10,
        p50_px: p50,
        p90_px: p90,
        p50_m,
        bound_px: u.kept.and_then(|k| k.bound_px).map(|b| b as f64),
        density: u.kept.map_or(1.0, |k| k.density),
        calibrated: u.calibrated,
    })
}

fn depth_stats(depth: &[f32], total: usize) -> Option<DepthStats> {
    let mut v: Vec<f32> = depth.iter().copied().filter(|z| z.is_finite()).collect();
    let [min, median, max] = min_median_max(&mut v)?;
    Some(DepthStats {
        min_m: min as f64,
        median_m: median as f64,
        max_m: max as f64,
        valid_fraction: fraction(v.len(), total),
    })
}

/// The values a sort of `v` in total order would put at the ascending positions `at`, in linear
/// time: each selection partitions only what lies right of the one before (sorting every pixel's σ
/// held a KITTI-size quantized answer's encode at 29-38 ms on a 2-core AVX2 EPYC, 11-15 ms with
/// this). `v` is reordered.
fn order_stats<const K: usize>(v: &mut [f32], at: [usize; K]) -> [f32; K] {
    let mut lo = 0;
    at.map(|i| {
        assert!(i >= lo && i < v.len(), "positions ascend within the slice");
        let x = *v[lo..].select_nth_unstable_by(i - lo, f32::total_cmp).1;
        lo = i;
        x
    })
}

/// Minimum, median (the upper one of an even count) and maximum; None when empty.
fn min_median_max(v: &mut [f32]) -> Option<[f32; 3]> {
    let n = v.len();
    (n > 0).then(|| order_stats(v, [0, n / 2, n - 1]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn order_statistics_are_a_sorts_values() {
        // duplicates, negative zero and a spread of magnitudes; every position and some triples
        let v: Vec<f32> = (0..301)
            .map(|i| match i % 17 {
                0 => -0.0,
                1 => 0.0,
                k => ((i * 7919) % 101) as f32 * if k % 2 == 0 { 1.0 } else { -0.5 },
            })
            .collect();
        let mut sorted = v.clone();
        sorted.sort_by(f32::total_cmp);
        for (i, want) in sorted.iter().enumerate() {
            let got = order_stats(&mut v.clone(), [i]);
            assert_eq!(got[0].to_bits(), want.to_bits(), "position {i}");
        }
        for at in [[0, 150, 300], [3, 3, 299], [10, 200, 201]] {
            let got = order_stats(&mut v.clone(), at);
            assert_eq!(got, at.map(|i| sorted[i]), "{at:?}");
        }
        assert_eq!(min_median_max(&mut []), None);
        assert_eq!(min_median_max(&mut [2.0, 1.0]), Some([1.0, 2.0, 2.0]));
    }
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
            uncertainty: (mode != Mode::Binary).then(|| crate::depth::Uncertainty {
                sigma_px: vec![0.5, f32::NAN, 1.0, 2.0, 0.7, 0.3, f32::NAN, 4.0],
                calibrated: true,
                kept: None,
            }),
            min_confidence: None,
        }
    }

    #[test]
    fn uncertainty_renders_in_px_and_metres_and_binary_marks_undecided_pixels() {
        let r = result(Mode::Full);
        let rig = Rig {
            cal: Calibration::new(500.0, 0.1).unwrap(),
            cx: 1.5,
            cy: 0.5,
        };
        let s = summarize(&r, "m", Some(rig.cal), Some(&rig), StageTimings::default());
        let u = s.uncertainty.clone().unwrap();
        // six pixels have a σ: 0.3 0.5 0.7 1 2 4, the quantiles at the nearest rank
        assert_eq!((u.p10_px, u.p50_px, u.p90_px), (0.5, 1.0, 4.0));
        assert_eq!(u.density, 1.0);
        // σ_Z = σ_d·f·B/d² (f·B = 50): the upper median is 0.5 px at d = 20 (and 2 px at d = 40)
        assert!(
            (u.p50_m.unwrap() - 0.5 * 50.0 / 400.0).abs() < 1e-6,
            "{:?}",
            u.p50_m
        );
        let sixteen = render(&r, Encoding::Sigma16, &[], 192, &s, None).unwrap();
        assert_eq!(sixteen.content_type, "image/png");
        let mut b = result(Mode::Binary);
        b.min_confidence = Some(0.7);
        let s = summarize(&b, "m", None, None, StageTimings::default());
        // 0.5, 0.4 and 0.6 are undecided at 0.7
        assert_eq!(s.undecided_fraction, Some(3.0 / 8.0));
        let mask = render(&b, Encoding::Mask, &[], 192, &s, None).unwrap();
        let img = image::load_from_memory(&mask.body).unwrap().to_luma8();
        assert_eq!(img.as_raw(), &vec![0, 255, 128, 0, 255, 128, 128, 255]);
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
