//! Execution of admitted work on a decoded pair, in named steps: the calibration checked against the
//! image, the plan (upscale factor, budget rung), the memory reservation, the mode pipeline under the
//! deadline, the rendering on the blocking pool, and what the cost model and the budget metrics learn.

use std::future::Future;
use std::time::{Duration, Instant};

use bi3d_api::response::{BudgetReport, StageTimings};
use bi3d_api::{DepthSummary, Encoding, Mode};

use super::plan::{Grant, Planned};
use super::{ms, Admit, Answer, Fence, Output, Pair, Service, Work};
use crate::depth::adaptive::fence_report;
use crate::depth::{self, DepthMap, DepthResult};
use crate::error::ServiceError;
use crate::render::{self, Metric, Rendered, Rig};

/// What the mode pipeline gave: the result, and for adaptive frames the fence's confidence.
struct Ran {
    result: DepthResult,
    fence: Option<Vec<f32>>,
}

/// The rendered answer before the timings are final.
struct Rendering {
    result: DepthResult,
    summary: DepthSummary,
    /// The encoding, or why it failed.
    encoded: Option<Result<Rendered, String>>,
    cloud: Option<render::Cloud>,
}

impl Service {
    /// Runs admitted work on a decoded pair: the mode pipeline under the deadline, then the summary
    /// and the encoding on the blocking pool. Unmetered: the request's guard records it.
    pub(super) async fn execute(
        &self,
        work: &Work,
        pair: Pair,
        output: Output,
        // None: outside admission (warm-up), no memory reservation
        admit: Option<Admit>,
        arrived: Instant,
    ) -> Result<Answer, ServiceError> {
        let (height, width) = (pair.left.height, pair.left.width);
        let upscale = self.upscale_factor(work, height, width)?;
        // the calibration must describe the image as sent: checked before any planes run
        let rig = rig_for(work, width, height)?;
        // everything the request's stages hold and cost is at the size they run at (`padded`: the
        // network input at the factor the plan runs at)
        let planned = self.plan(work, (height, width), upscale, arrived)?;
        let work = &planned.work;
        // the deadline covers a stream frame's wait for the memory budget as well as the run
        let started = Instant::now();
        let timeout = self.deadline(work);
        let limit = timeout.map(|t| (t, started + t));
        let _memory = match (admit, &self.memory) {
            (Some(a), Some(budget)) => {
                Some(within(limit, budget.reserve(&self.engine, work, planned.padded, a)).await??)
            }
            _ => None,
        };
        // the host-memory budget: its predicted peak (at least its stage tensors) and its decoded
        // pair, which was allocated before its measurement starts
        let (heads, binary_planes, range_planes) = work.footprint();
        let floor = self
            .engine
            .request_bytes(&heads, planned.padded, binary_planes, range_planes)
            .unwrap_or(0);
        let held = ((pair.left.pixels.len() + pair.right.pixels.len()) * 4) as u64;
        let _host = within(
            limit,
            self.host.begin(work, planned.padded, floor, held, admit),
        )
        .await??;
        let Pair {
            left,
            right,
            decode,
        } = pair;
        let ran = within(
            limit,
            self.run_pipeline(work, &left, &right, limit, planned.upscale),
        )
        .await?
        .map_err(|e| match e {
            ServiceError::Timeout(_) => ServiceError::Timeout(timeout.unwrap_or_default()),
            other => other,
        })?;
        drop(right);
        if planned.upscale > 1 {
            self.metrics.upscaled(work.mode_label(), planned.upscale);
        }
        let t_enc = Instant::now();
        let encoding = (output == Output::Encoded).then_some(encoding_of(work));
        let rendering = self
            .render(work, ran.result, left, rig, encoding, output, decode)
            .await?;
        let Rendering {
            result,
            mut summary,
            encoded,
            cloud,
        } = rendering;
        let mut encoded = encoded.transpose().map_err(ServiceError::Internal)?;
        let encode = t_enc.elapsed();
        let run = started.elapsed();
        let total = decode + run;
        summary.timings.encode_ms = ms(encode);
        summary.timings.total_ms = ms(total);
        summary.budget = self.account(&planned, run, arrived);
        if encoding == Some(Encoding::Json) {
            encoded = Some(Rendered {
                body: serde_json::to_vec_pretty(&summary).expect("summary serialises"),
                content_type: "application/json",
                color_range: None,
            });
        }
        let fence = ran.fence.map(|confidence| {
            let report = match (&result.map, work) {
                (DepthMap::Continuous { disparity, labels }, Work::Adaptive { plan, .. }) => {
                    fence_report(
                        plan,
                        result.width,
                        result.height,
                        &confidence,
                        labels,
                        disparity,
                    )
                }
                _ => Default::default(),
            };
            Fence { confidence, report }
        });
        Ok(Answer {
            ran: planned.work,
            rig,
            cloud,
            result,
            summary,
            encoded,
            fence,
            decode,
            encode,
            total,
        })
    }

    fn deadline(&self, work: &Work) -> Option<Duration> {
        match work {
            Work::Depth(r) => r.timeout_ms.map(Duration::from_millis),
            Work::Adaptive { .. } => None,
        }
        .or(self.default_timeout)
    }

    /// The mode pipeline (`depth`) for the planned work.
    async fn run_pipeline(
        &self,
        work: &Work,
        left: &crate::codec::decode::RgbImage,
        right: &crate::codec::decode::RgbImage,
        limit: Option<(Duration, Instant)>,
        upscale: u32,
    ) -> Result<Ran, ServiceError> {
        let deadline = limit.map(|(_, at)| at);
        Ok(match work {
            Work::Depth(r) => Ran {
                result: depth::estimate(&self.engine, r, left, right, deadline, upscale).await?,
                fence: None,
            },
            Work::Adaptive { plan, .. } => {
                let f = depth::estimate_adaptive(&self.engine, plan, left, right, deadline).await?;
                Ran {
                    result: f.result,
                    fence: Some(f.fence_confidence),
                }
            }
        })
    }

    /// The summary, the encoding and the point cloud, on the blocking pool.
    #[allow(clippy::too_many_arguments)]
    async fn render(
        &self,
        work: &Work,
        result: DepthResult,
        left: crate::codec::decode::RgbImage,
        rig: Option<Rig>,
        encoding: Option<Encoding>,
        output: Output,
        decode: Duration,
    ) -> Result<Rendering, ServiceError> {
        let (cdf, head) = match work {
            Work::Depth(r) if r.mode() != Mode::Binary => (
                Some(r.cdf.as_str().to_string()),
                Some(r.head.as_str().to_string()),
            ),
            _ => (None, None),
        };
        // the calibration as read (and checked against the image) before the planes ran
        let calibration = rig.as_ref().map(|r| r.cal);
        let (cloud_max_depth_m, want_cloud) = match work {
            Work::Depth(r) => (
                r.cloud_max_depth_m,
                r.point_cloud && output == Output::Arrays,
            ),
            Work::Adaptive { .. } => (None, false),
        };
        let metric = rig.map(|rig| Metric {
            rig,
            cloud_max_depth_m,
        });
        let rectified = work.rectify().is_some();
        let model = self.summary.name.clone();
        let max_disp = self.summary.max_disparity_px;
        let timings = stage_timings(decode, &result);
        tokio::task::spawn_blocking(move || {
            let mut summary =
                render::summarize(&result, &model, calibration, rig.as_ref(), timings);
            summary.cdf = cdf;
            summary.head = head;
            if let Some(c) = summary.calibration.as_mut() {
                c.rectified = rectified;
            }
            let colours =
                matches!(encoding, Some(Encoding::FenceOverlay | Encoding::Ply)) || want_cloud;
            let rgb8 = if colours { left.to_rgb8() } else { Vec::new() };
            // JSON is serialised once the timings are final
            let encoded = encoding
                .filter(|e| *e != Encoding::Json)
                .map(|e| render::render(&result, e, &rgb8, max_disp, &summary, metric.as_ref()));
            let cloud = metric
                .filter(|_| want_cloud)
                .map(|m| render::point_cloud(&result, &m.rig, &rgb8, m.cloud_max_depth_m));
            Rendering {
                result,
                summary,
                encoded,
                cloud,
            }
        })
        .await
        .map_err(|e| ServiceError::Internal(format!("encoding failed: {e}")))
    }

    /// What the answer teaches: the cost model learns from every answer (own work when it ran
    /// alone, else the queue factor); a budgeted request's grant goes to the budget metrics and
    /// comes back as the summary's budget report.
    fn account(&self, planned: &Planned, run: Duration, arrived: Instant) -> Option<BudgetReport> {
        let work = &planned.work;
        self.cost.observe(
            &planned.reservation,
            planned.padded,
            work.cost_head(),
            work.plane_count(),
            run,
        );
        let g: Grant = planned.grant?;
        let actual_ms = arrived.elapsed().as_secs_f64() * 1e3;
        let planes_used = work.plane_count();
        self.metrics.budget_answered(
            work.mode_label(),
            g.planes_asked,
            planes_used,
            g.predicted_ms / 1e3,
            actual_ms / 1e3,
            g.budget_ms / 1e3,
        );
        if g.upscale_asked.is_some_and(|s| s > planned.upscale) {
            self.metrics.budget_lowered_upscale(work.mode_label());
        }
        Some(BudgetReport {
            budget_ms: g.budget_ms,
            predicted_ms: round1(g.predicted_ms),
            queued_ms: round1(g.queued_ms),
            actual_ms: round1(actual_ms),
            planes_asked: g.planes_asked as u32,
            planes_used: planes_used as u32,
            upscale_asked: g.upscale_asked,
            step_px: (work.step_px() > 0).then(|| work.step_px()),
        })
    }
}

/// The request's calibration resolved for an image of this size (its principal point), or why it
/// does not describe it.
fn rig_for(work: &Work, width: u32, height: u32) -> Result<Option<Rig>, ServiceError> {
    work.calibration()
        .map(|cal| {
            let (cx, cy) = cal.for_image(width, height)?;
            Ok(Rig { cal, cx, cy })
        })
        .transpose()
}

/// How the answer is encoded when it is (adaptive frames: 16-bit PNG disparity).
fn encoding_of(work: &Work) -> Encoding {
    match work {
        Work::Depth(r) => r.encoding,
        Work::Adaptive { .. } => Encoding::Disparity16,
    }
}

/// `fut` bounded by a request's deadline, `(its timeout, the instant it ends)`: past it,
/// `ServiceError::Timeout` with the timeout; no deadline, unbounded.
async fn within<T>(
    limit: Option<(Duration, Instant)>,
    fut: impl Future<Output = T>,
) -> Result<T, ServiceError> {
    match limit {
        Some((t, at)) => tokio::time::timeout_at(at.into(), fut)
            .await
            .map_err(|_| ServiceError::Timeout(t)),
        None => Ok(fut.await),
    }
}

/// The request's stage times so far (encode and total are filled in last).
fn stage_timings(decode: Duration, result: &DepthResult) -> StageTimings {
    StageTimings {
        decode_ms: ms(decode),
        featnet_ms: ms(result.timings.featnet),
        planes_ms: ms(result.timings.planes),
        head_ms: ms(result.timings.head),
        encode_ms: 0.0,
        queue_ms: ms(result.timings.queue),
        total_ms: 0.0,
    }
}

fn round1(v: f64) -> f64 {
    (v * 10.0).round() / 10.0
}
