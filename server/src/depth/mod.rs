//! The mode pipelines: a validated request and a decoded pair in, a cropped result out.
//!
//! FeatNet once per pair -> the plane plan's planes through SegNet (+ SegRefine), batched with other
//! requests by the engine -> the mode head (threshold, CDF bins, or RegNet/AUC/DispRefine) -> crop.

pub mod adaptive;
pub mod aggregate;
pub mod heads;
pub mod input;
pub mod uncertainty;

use std::sync::Arc;
use std::time::{Duration, Instant};

use bi3d_api::aggregate::DepthHead;
use bi3d_api::planes::bin_midpoints;
use bi3d_api::request::Cdf;
use bi3d_api::{DepthRequest, Mode, PlanePlan, PlaneRange};

use crate::batch::StageError;
use crate::codec::decode::RgbImage;
use crate::engine::{ContinuousOutput, Engine, Head, PairTensor, RangeLogits};
use input::{to_network_input, Crop};

/// What a request produced, at the input's size.
#[derive(Debug)]
pub enum DepthMap {
    /// Confidence of "closer than the plane", `[H·W]`.
    Binary { confidence: Vec<f32> },
    /// Level index (0 = farther than every plane) and bin-midpoint disparity.
    Quantized {
        levels: Vec<u8>,
        disparity: Vec<f32>,
    },
    /// Disparity (NaN where selective labels a pixel outside the range) and labels.
    Continuous {
        disparity: Vec<f32>,
        labels: Vec<u8>,
    },
}

#[derive(Debug, Clone, Copy, Default)]
pub struct Timings {
    pub featnet: Duration,
    pub planes: Duration,
    pub head: Duration,
    pub queue: Duration,
}

#[derive(Debug)]
pub struct DepthResult {
    pub mode: Mode,
    pub width: usize,
    pub height: usize,
    /// The planes actually tested, px.
    pub planes: Vec<u32>,
    /// selective/full: [d_min, d_max] px.
    pub range: Option<[u32; 2]>,
    pub map: DepthMap,
    pub timings: Timings,
    /// binary, quantized: the factor the pair ran upsampled by (1: the input's size).
    pub upscale: u32,
    /// quantized, selective, full: each pixel's σ and what the request's bound kept.
    pub uncertainty: Option<Uncertainty>,
    /// binary: `min_confidence`, below which a pixel is undecided.
    pub min_confidence: Option<f32>,
}

/// Each pixel's disparity uncertainty and what a request's bound kept (see [`uncertainty`]).
#[derive(Debug, Clone)]
pub struct Uncertainty {
    /// σ, px, `[H·W]`: NaN where the pixel has no disparity (outside a selective range, or over the
    /// bound: its σ is kept, its disparity is not).
    pub sigma_px: Vec<f32>,
    /// Whether the bundle's scale calibrates σ.
    pub calibrated: bool,
    pub kept: Option<uncertainty::Kept>,
}

/// Normalised, padded network inputs of a pair and where the image sits inside them.
fn prepare(engine: &Engine, left: &RgbImage, right: &RgbImage) -> (PairTensor, Crop) {
    let bundle = &engine.bundle;
    let spec = &bundle.manifest.input;
    let crop = Crop::new(
        left.height,
        left.width,
        bundle.padded_size(left.height, left.width),
    );
    // both views at once (a KITTI-size pair: 2.8 M values)
    let (left, right) = crate::codec::both(
        || to_network_input(left, spec, &crop),
        || to_network_input(right, spec, &crop),
    );
    let pair = PairTensor {
        height: crop.padded_height,
        width: crop.padded_width,
        pad_left: crop.left,
        left,
        right,
    };
    (pair, crop)
}

/// The continuous head's outputs cropped to the image: disparity and labels. Selective labels each
/// pixel in range, closer or farther, and pixels outside the range lose their disparity; full depth
/// has every pixel in range.
fn continuous_map(crop: &Crop, out: ContinuousOutput, full: bool) -> (Vec<f32>, Vec<u8>) {
    let mut disparity = crop.apply(&out.disparity);
    if full {
        let labels = vec![heads::LABEL_IN_RANGE; disparity.len()];
        return (disparity, labels);
    }
    let labels = heads::range_labels(
        &crop.apply(&out.confidence_min),
        &crop.apply(&out.confidence_max),
    );
    for (d, &l) in disparity.iter_mut().zip(&labels) {
        if l != heads::LABEL_IN_RANGE {
            *d = f32::NAN;
        }
    }
    (disparity, labels)
}

/// Runs one request through the engine. Dropping the returned future (client gone) stops its
/// remaining work: queued jobs whose requester went away are discarded before they run.
///
/// `upscale` (binary and quantized; the service chose it, [`bi3d_api::upscale::Upscale::factor`]):
/// the pair runs upsampled that many times, the planes at that many times their disparity, and each
/// plane's confidence is averaged back over the factor's blocks before the head reads it, so the
/// result is at the input's size.
pub async fn estimate(
    engine: &Engine,
    request: &DepthRequest,
    left: &RgbImage,
    right: &RgbImage,
    deadline: Option<Instant>,
    upscale: u32,
) -> Result<DepthResult, StageError> {
    let bundle = &engine.bundle;
    let mode = request.mode();
    if upscale > 1 && mode.uses_continuous_head() {
        return Err(StageError::Runtime(format!(
            "upscale applies to binary and quantized, not {mode}"
        )));
    }
    let (pair, crop) = if upscale > 1 {
        prepare(
            engine,
            &input::upsample(left, upscale),
            &input::upsample(right, upscale),
        )
    } else {
        prepare(engine, left, right)
    };
    let (height, width) = (
        crop.height / upscale as usize,
        crop.width / upscale as usize,
    );
    // a plane's confidence at the input's size
    let at_input = |plane: &[f32]| input::box_down(crop.apply(plane), height, width, upscale);
    let rules = bundle
        .capabilities()
        .rules(mode)
        .copied()
        .ok_or_else(|| StageError::Runtime(format!("the bundle has no head for {mode}")))?;
    let planes = request.plan.planes();
    let stride = bundle.manifest.feature_stride;
    let shifts: Vec<i64> = planes
        .iter()
        .map(|&d| (d * upscale / stride) as i64)
        .collect();
    // the aggregated head reads the binary head's confidences at every plane of the range
    let head = match (&request.plan, request.head) {
        (PlanePlan::Binary { .. } | PlanePlan::Quantized { .. }, _) => Head::Binary,
        (_, DepthHead::Sgm) => Head::Binary,
        (PlanePlan::Selective(_) | PlanePlan::Full(_), _) => Head::Continuous,
    };
    let left_image = pair.left.clone();

    let (features, t_feat) = engine.features(head, pair, deadline).await?;
    let (plane_out, t_planes) = engine.planes(head, &features, &shifts, deadline).await?;
    let mut timings = Timings {
        featnet: t_feat.wall,
        planes: t_planes.wall,
        head: Duration::ZERO,
        queue: t_feat.queue + t_planes.queue,
    };
    let n = planes.len();
    let hw = crop.padded_height * crop.padded_width;
    let px = height * width;
    let max = rules.max_disparity;
    let t = Instant::now();
    let (map, range, uncertainty) = match &request.plan {
        PlanePlan::Binary { .. } => {
            let confidence = at_input(&plane_out.host()?[..hw]);
            timings.head = t.elapsed();
            (DepthMap::Binary { confidence }, None, None)
        }
        PlanePlan::Quantized { planes_px } => {
            let conf = plane_out.host()?;
            // the planes at the input size, one after the other
            let crops = || {
                let mut v = Vec::with_capacity(n * px);
                for i in 0..n {
                    v.extend_from_slice(&at_input(&conf[i * hw..(i + 1) * hw]));
                }
                v
            };
            let mids = bin_midpoints(planes_px, max);
            // the paper's CDF bins the planes as they are, the other heads their monotone curve
            let paper = request.head != DepthHead::Sgm && request.cdf == Cdf::Paper;
            // cropped and made monotone in one pass where no down-sampling comes between; the
            // down-sampled crops made once, whoever reads them
            let (monotone, raw) = match (upscale > 1, paper) {
                (false, _) => (heads::monotone_crop(conf, n, &crop), paper.then(crops)),
                (true, false) => {
                    let mut m = crops();
                    heads::make_monotone(&mut m, n, px);
                    (m, None)
                }
                (true, true) => {
                    let raw = crops();
                    let mut m = raw.clone();
                    heads::make_monotone(&mut m, n, px);
                    (m, Some(raw))
                }
            };
            let (mut levels, mut disparity, head) = if request.head == DepthHead::Sgm {
                let (agg, _) =
                    aggregated(engine, monotone.clone(), planes_px, &mids, left, None, true)
                        .await?;
                let levels: Vec<u8> = agg.bins.iter().map(|&b| b as u8).collect();
                let disparity = levels.iter().map(|&l| mids[l as usize]).collect();
                (levels, disparity, "aggregated")
            } else {
                let (l, d) = heads::argmax_bins(raw.as_deref().unwrap_or(&monotone), n, &mids);
                (l, d, "binary")
            };
            let (scale, calibrated) = bundle.uncertainty_scale(head);
            let sigma = uncertainty::sigma(&monotone, planes_px, max, px, scale);
            let (u, over) = bounded(request, sigma, &mut disparity, calibrated);
            for (l, _) in levels.iter_mut().zip(over).filter(|(_, o)| *o) {
                *l = heads::LEVEL_INVALID;
            }
            timings.head = t.elapsed();
            (DepthMap::Quantized { levels, disparity }, None, Some(u))
        }
        PlanePlan::Selective(r) | PlanePlan::Full(r) if request.head == DepthHead::Sgm => {
            let monotone = heads::monotone_crop(plane_out.host()?, n, &crop);
            let mids = bin_midpoints(&planes, max);
            let full = matches!(request.plan, PlanePlan::Full(_));
            // selective: labelled by where the curve crosses 0.5 over the range, as the learned head
            let labels = if full {
                vec![heads::LABEL_IN_RANGE; px]
            } else {
                heads::range_labels(&monotone[(n - 1) * px..], &monotone[..px])
            };
            let (scale, calibrated) = bundle.uncertainty_scale("aggregated");
            let (agg, sigma) = aggregated(
                engine,
                monotone,
                &planes,
                &mids,
                left,
                Some((max, scale)),
                true,
            )
            .await?;
            let sigma = sigma.unwrap_or_default();
            let (lo, hi) = (r.d_min_px as f32, r.d_max_px as f32);
            let mut disparity: Vec<f32> = agg
                .disparity
                .iter()
                .zip(&labels)
                .map(|(&d, &l)| match l {
                    heads::LABEL_IN_RANGE if full => d,
                    heads::LABEL_IN_RANGE => d.clamp(lo, hi),
                    _ => f32::NAN,
                })
                .collect();
            let (u, _) = bounded(request, sigma, &mut disparity, calibrated);
            timings.head = t.elapsed();
            (
                DepthMap::Continuous { disparity, labels },
                Some([r.d_min_px, r.d_max_px]),
                Some(u),
            )
        }
        PlanePlan::Selective(r) | PlanePlan::Full(r) => {
            // σ from the logits RegNet reads (at feature resolution), where they can be read on the
            // host (a GPU's device-resident logits cannot: no σ there)
            let logits = plane_out.to_host_vec().ok();
            let range = RangeLogits {
                logits: plane_out,
                planes: n,
                d_min: r.d_min_px as f32,
                d_step: r.step_px as f32,
                cdf: request.cdf,
            };
            let (out, t_head) = engine
                .continuous(&features, range, left_image, deadline)
                .await?;
            timings.head = t_head.wall;
            timings.queue += t_head.queue;
            let full = matches!(request.plan, PlanePlan::Full(_));
            let (mut disparity, labels) = continuous_map(&crop, out, full);
            let t_sigma = Instant::now();
            let u = logits.map(|l| {
                let (scale, calibrated) = bundle.uncertainty_scale("continuous");
                let sigma = learned_sigma(&l, &planes, max, stride as usize, &crop, scale);
                bounded(request, sigma, &mut disparity, calibrated).0
            });
            timings.head += t_sigma.elapsed();
            (
                DepthMap::Continuous { disparity, labels },
                Some([r.d_min_px, r.d_max_px]),
                u,
            )
        }
    };
    Ok(DepthResult {
        mode,
        width,
        height,
        planes,
        range,
        map,
        timings,
        upscale,
        uncertainty,
        min_confidence: request.min_confidence.map(|c| c as f32),
    })
}

/// σ of the learned head: its logits `[N][h·w]` at feature resolution (the padded input over the
/// stride), through the sigmoid and made monotone, then each feature pixel's σ over the input pixels
/// it covers, cropped to the image.
fn learned_sigma(
    logits: &[f32],
    planes: &[u32],
    max: u32,
    stride: usize,
    crop: &Crop,
    scale: f32,
) -> Vec<f32> {
    let (fh, fw) = (crop.padded_height / stride, crop.padded_width / stride);
    let n = planes.len();
    let conf: Vec<f32> = logits.iter().map(|&z| 1.0 / (1.0 + (-z).exp())).collect();
    let low = uncertainty::sigma(
        &heads::running_min(&conf, n, fh * fw),
        planes,
        max,
        fh * fw,
        scale,
    );
    let padded: Vec<f32> = (0..crop.padded_height * crop.padded_width)
        .map(|i| {
            let (y, x) = (i / crop.padded_width, i % crop.padded_width);
            low[(y / stride).min(fh - 1) * fw + (x / stride).min(fw - 1)]
        })
        .collect();
    crop.apply(&padded)
}

/// The result's σ (NaN where a pixel has no disparity) and the request's bound on it: the pixels over
/// the bound lose their disparity (NaN), and are returned marked.
fn bounded(
    request: &DepthRequest,
    mut sigma: Vec<f32>,
    disparity: &mut [f32],
    calibrated: bool,
) -> (Uncertainty, Vec<bool>) {
    for (s, d) in sigma.iter_mut().zip(disparity.iter()) {
        if !d.is_finite() {
            *s = f32::NAN;
        }
    }
    let (over, kept) = match request.uncertainty_bound {
        Some(b) => {
            let (over, kept) =
                uncertainty::apply(b, &sigma, disparity, request.calibration.as_ref());
            (over, Some(kept))
        }
        None => (vec![false; sigma.len()], None),
    };
    (
        Uncertainty {
            sigma_px: sigma,
            calibrated,
            kept,
        },
        over,
    )
}

/// The aggregated head over confidences `[N][H·W]` at the image's size, and with `sigma` (the head's
/// largest disparity and σ's scale) their σ
/// ([`uncertainty::sigma`]), on the blocking pool (the aggregation runs its rows on its own threads).
/// `monotone`: the confidences are non-increasing over the planes already (else they are made so).
async fn aggregated(
    engine: &Engine,
    conf: Vec<f32>,
    planes: &[u32],
    mids: &[f32],
    left: &RgbImage,
    sigma: Option<(u32, f32)>,
    monotone: bool,
) -> Result<(aggregate::Aggregated, Option<Vec<f32>>), StageError> {
    let Some(agg) = engine.bundle.capabilities().aggregation else {
        return Err(StageError::Runtime(
            "the bundle has no aggregated head".into(),
        ));
    };
    let params = agg.params;
    let table = aggregate::cost_table(&params);
    let (planes, mids, image) = (planes.to_vec(), mids.to_vec(), left.clone());
    tokio::task::spawn_blocking(move || {
        let px = (image.width * image.height) as usize;
        // a request's confidences arrive monotone already (selective, full) or raw (quantized)
        let conf = if monotone {
            conf
        } else {
            heads::running_min(&conf, planes.len(), px)
        };
        let agg = aggregate::aggregate(&conf, &planes, &mids, &image, &params, &table);
        let sigma = sigma.map(|(max, s)| uncertainty::sigma(&conf, &planes, max, px, s));
        (agg, sigma)
    })
    .await
    .map_err(|e| StageError::Runtime(format!("the aggregation failed: {e}")))
}

/// An adaptive frame: selective depth over `plan`'s range plus the binary fence plane.
pub struct AdaptiveFrame {
    pub result: DepthResult,
    /// Confidence of "closer than the fence", `[H·W]` at the input's size.
    pub fence_confidence: Vec<f32>,
}

pub async fn estimate_adaptive(
    engine: &Engine,
    plan: &adaptive::AdaptivePlan,
    left: &RgbImage,
    right: &RgbImage,
    deadline: Option<Instant>,
) -> Result<AdaptiveFrame, StageError> {
    let bundle = &engine.bundle;
    let (pair, crop) = prepare(engine, left, right);
    let stride = bundle.manifest.feature_stride;
    let left_image = pair.left.clone();
    let shared = engine.same_trunk_features();
    let (features_c, t_feat) = engine
        .features(Head::Continuous, pair.clone(), deadline)
        .await?;
    let features_b = if shared {
        features_c.clone()
    } else {
        engine.features(Head::Binary, pair, deadline).await?.0
    };
    let range = PlaneRange {
        d_min_px: plan.d_min_px,
        d_max_px: plan.d_max_px,
        step_px: plan.step_px,
    };
    let planes = range.planes();
    let shifts: Vec<i64> = planes.iter().map(|&d| (d / stride) as i64).collect();
    let fence_shift = [(plan.fence_px / stride) as i64];
    // the range planes and the fence plane go to the SegNet queue together and batch with each other
    let (range_out, fence_out) = tokio::join!(
        engine.planes(Head::Continuous, &features_c, &shifts, deadline),
        engine.planes(Head::Binary, &features_b, &fence_shift, deadline)
    );
    let (logits, t_planes) = range_out?;
    let (fence, _) = fence_out?;
    let range = RangeLogits {
        logits,
        planes: planes.len(),
        d_min: plan.d_min_px as f32,
        d_step: plan.step_px as f32,
        cdf: Cdf::Monotone,
    };
    let (out, t_head) = engine
        .continuous(&features_c, range, left_image, deadline)
        .await?;
    let (disparity, labels) = continuous_map(&crop, out, false);
    let mut all_planes = vec![plan.fence_px];
    all_planes.extend(&planes);
    Ok(AdaptiveFrame {
        result: DepthResult {
            mode: Mode::Selective,
            width: crop.width,
            height: crop.height,
            planes: all_planes,
            range: Some([plan.d_min_px, plan.d_max_px]),
            map: DepthMap::Continuous { disparity, labels },
            timings: Timings {
                featnet: t_feat.wall,
                planes: t_planes.wall,
                head: t_head.wall,
                queue: t_feat.queue + t_planes.queue + t_head.queue,
            },
            upscale: 1,
            uncertainty: None,
            min_confidence: None,
        },
        fence_confidence: crop.apply(fence.host()?),
    })
}

/// Compile-time check: the pipelines' futures can move between threads (axum and tonic need it).
#[allow(dead_code)]
fn assert_send(
    engine: Arc<Engine>,
    r: DepthRequest,
    l: RgbImage,
    rr: RgbImage,
) -> impl std::future::Future + Send {
    async move {
        let _ = estimate(&engine, &r, &l, &rr, None, 1).await;
        let plan = adaptive::AdaptivePlan {
            d_min_px: 0,
            d_max_px: 3,
            step_px: 3,
            fence_px: 0,
            extended: false,
            near_min_px: 3,
        };
        let _ = estimate_adaptive(&engine, &plan, &l, &rr, None).await;
    }
}
