//! `StreamEstimate`: a configured stream of frames, answered in order.
//!
//! - At most `max_inflight` frames of a stream run at once. With the default BLOCK policy the server
//!   stops reading frames while that many run, so HTTP/2 flow control holds the client back (lossless,
//!   memory stays flat). With LATEST the server keeps reading; a frame that cannot start waits as the
//!   one pending frame, and a newer arrival drops it: the dropped frame gets its own response (error
//!   code `dropped`, in order, its sequence number also in `dropped`).
//! - A bad frame gets an error response for its sequence number and the stream goes on; a bad config
//!   ends the stream with INVALID_ARGUMENT.
//! - When the client cancels, the frames still running are dropped, and their queued work with them.
//! - On server shutdown the stream stops reading, finishes its running frames and ends cleanly.
//! - Adaptive streams update their range from each answered frame, in order; frames already running
//!   keep the plan they started with.

use std::collections::VecDeque;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use bi3d_api::proto as pb;
use bi3d_api::{Calibration, DepthRequest, RequestError};
use futures::stream::{FuturesOrdered, StreamExt};
use futures::Stream;
use tokio::sync::{mpsc, OwnedSemaphorePermit};
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Status, Streaming};

use super::convert;
use super::StreamLimits;
use crate::depth::adaptive::{Adaptive, AdaptivePlan, AdaptivePolicy, FenceReport};
use crate::error::ServiceError;
use crate::service::Service;

pub type ResponseStream = Pin<Box<dyn Stream<Item = Result<pb::StreamResponse, Status>> + Send>>;

enum Work {
    Fixed(Arc<DepthRequest>),
    Adaptive(Box<Adaptive>),
}

struct Plan {
    work: Work,
    png: bool,
    calibration: Option<Calibration>,
    inflight: usize,
    latest: bool,
}

fn invalid(e: impl std::fmt::Display) -> Status {
    Status::invalid_argument(format!("invalid stream config: {e}"))
}

fn metres(
    c: Option<Calibration>,
    name: &str,
    px: Option<f64>,
    m: Option<f64>,
) -> Result<Option<f64>, RequestError> {
    match (px, m) {
        (Some(_), Some(_)) => Err(RequestError::Planes(format!(
            "give {name} in px or in metres, not both"
        ))),
        (Some(v), None) => Ok(Some(v)),
        (None, Some(z)) => {
            let c = c.ok_or_else(|| {
                RequestError::Calibration(format!("{name}_depth_m needs params.calibration"))
            })?;
            Ok(Some(c.disparity_px(z)?))
        }
        (None, None) => Ok(None),
    }
}

fn plan(service: &Service, cfg: &pb::StreamConfig, limits: StreamLimits) -> Result<Plan, Status> {
    let params = cfg.params.clone().unwrap_or_default();
    let calibration = match &params.calibration {
        Some(c) => Some(Calibration::new(c.focal_px, c.baseline_m).map_err(invalid)?),
        None => None,
    };
    let inflight = match cfg.max_inflight {
        0 => limits.default_inflight,
        n if n as usize > limits.max_inflight => {
            return Err(invalid(format!(
                "max_inflight {n} is over the server's limit of {} (--stream-max-inflight)",
                limits.max_inflight
            )))
        }
        n => n as usize,
    };
    let latest = match pb::OverflowPolicy::try_from(cfg.overflow) {
        Ok(pb::OverflowPolicy::Latest) => true,
        Ok(_) => false,
        Err(_) => return Err(invalid(format!("unknown overflow policy {}", cfg.overflow))),
    };
    let work = match &cfg.adaptive {
        Some(a) => {
            let rules = service
                .capabilities
                .continuous
                .ok_or_else(|| invalid("adaptive depth needs a model with a continuous head"))?;
            if service.capabilities.binary.is_none() {
                return Err(invalid(
                    "adaptive depth needs a model with a binary head for the fence plane",
                ));
            }
            let near_min =
                metres(calibration, "near_min", a.near_min, a.near_max_depth_m).map_err(invalid)?;
            let near_max =
                metres(calibration, "near_max", a.near_max, a.near_min_depth_m).map_err(invalid)?;
            let fence = metres(calibration, "fence", a.fence, a.fence_depth_m).map_err(invalid)?;
            let (Some(near_min), Some(near_max), Some(fence)) = (near_min, near_max, fence) else {
                return Err(invalid("adaptive needs near_min, near_max and fence (px, or the *_depth_m fields with calibration)"));
            };
            let (a_min, a_max) = rules.selective_range(near_min, near_max).map_err(invalid)?;
            let budget = if a.plane_budget > 0 {
                a.plane_budget
            } else {
                (a_max - a_min) / rules.plane_step + 1
            };
            let trigger = if a.trigger_fraction > 0.0 {
                a.trigger_fraction
            } else {
                0.01
            };
            let policy = AdaptivePolicy {
                near_min_px: near_min,
                near_max_px: near_max,
                fence_px: fence,
                plane_budget: budget,
                trigger_fraction: trigger,
                trigger_area_px: a.trigger_area_px,
                hold_frames: if a.hold_frames > 0 { a.hold_frames } else { 5 },
                release_fraction: if a.release_fraction > 0.0 {
                    a.release_fraction
                } else {
                    trigger / 2.0
                },
            };
            Work::Adaptive(Box::new(
                Adaptive::new(policy, &rules, service.engine.coarser_steps()).map_err(invalid)?,
            ))
        }
        None => Work::Fixed(Arc::new(
            convert::params(&params)
                .and_then(|p| p.validate(&service.capabilities))
                .map_err(invalid)?,
        )),
    };
    Ok(Plan {
        work,
        png: convert::png_output(&params),
        calibration,
        inflight,
        latest,
    })
}

pub async fn start(
    service: Arc<Service>,
    mut inbound: Streaming<pb::StreamRequest>,
    limits: StreamLimits,
    permit: OwnedSemaphorePermit,
    stop: CancellationToken,
) -> Result<ResponseStream, Status> {
    let first = inbound.message().await?;
    let cfg = match first.and_then(|m| m.message) {
        Some(pb::stream_request::Message::Config(c)) => c,
        Some(pb::stream_request::Message::Frame(_)) => {
            return Err(invalid("the first message must be a config, got a frame"))
        }
        None => return Err(invalid("the stream ended before its config")),
    };
    let plan = plan(&service, &cfg, limits)?;
    let (tx, rx) = mpsc::channel(plan.inflight.max(1));
    tokio::spawn(run(service, inbound, plan, tx, permit, stop));
    Ok(Box::pin(ReceiverStream::new(rx)))
}

/// How one frame ended.
struct Done {
    sequence: u64,
    timestamp_ns: i64,
    outcome: Result<(pb::EstimateResponse, Option<FenceReport>), (String, String)>,
}

type Running = FuturesOrdered<Pin<Box<dyn std::future::Future<Output = Done> + Send>>>;

fn frame_error(e: &ServiceError) -> (String, String) {
    (e.code().to_string(), e.to_string())
}

fn launch(service: &Arc<Service>, plan: &Plan, frame: pb::Frame, running: &mut Running) {
    let service = service.clone();
    let png = plan.png;
    let calibration = plan.calibration;
    let (sequence, timestamp_ns) = (frame.sequence, frame.timestamp_ns);
    let (work, mode) = match &plan.work {
        Work::Fixed(r) => (FrameWork::Fixed(r.clone()), r.mode.as_str()),
        Work::Adaptive(a) => (FrameWork::Adaptive(a.plan(), (**a).clone()), "adaptive"),
    };
    running.push_back(Box::pin(async move {
        let outcome = process(&service, work, frame, png, calibration)
            .await
            .map_err(|e| {
                service.record_failure(mode, "grpc", &e);
                frame_error(&e)
            });
        Done {
            sequence,
            timestamp_ns,
            outcome,
        }
    }));
}

enum FrameWork {
    Fixed(Arc<DepthRequest>),
    /// The plan this frame runs with and a snapshot of the controller (to compute its fence report).
    Adaptive(AdaptivePlan, Adaptive),
}

async fn process(
    service: &Arc<Service>,
    work: FrameWork,
    frame: pb::Frame,
    png: bool,
    calibration: Option<Calibration>,
) -> Result<(pb::EstimateResponse, Option<FenceReport>), ServiceError> {
    let _admission = service.admit_wait("grpc").await?;
    let t0 = Instant::now();
    let max_pixels = service.max_pixels;
    let (left, right) = tokio::task::spawn_blocking(move || {
        convert::pair(frame.left.as_ref(), frame.right.as_ref(), max_pixels)
    })
    .await
    .map_err(|e| ServiceError::Internal(e.to_string()))??;
    let decode = t0.elapsed();
    match work {
        FrameWork::Fixed(request) => {
            let answer = service
                .execute("grpc", &request, left, right, decode, png)
                .await?;
            let step = match request.plan {
                bi3d_api::PlanePlan::Range { step_px, .. } => step_px,
                _ => 0,
            };
            Ok((
                convert::response(
                    &answer.result,
                    &answer.summary,
                    answer.rendered.map(|r| r.body),
                    step,
                ),
                None,
            ))
        }
        FrameWork::Adaptive(p, controller) => {
            let (w, h) = (left.width as usize, left.height as usize);
            let (answer, fence) = service
                .execute_adaptive(&p, left, right, decode, png, calibration)
                .await?;
            let report = match &answer.result.map {
                crate::depth::DepthMap::Continuous { disparity, labels } => {
                    controller.report(w, h, &fence, labels, disparity)
                }
                _ => FenceReport::default(),
            };
            let mut r = convert::response(
                &answer.result,
                &answer.summary,
                answer.rendered.map(|r| r.body),
                p.step_px,
            );
            if r.png.is_empty() {
                r.confidence = Some(pb::Array {
                    shape: vec![h as u32, w as u32],
                    dtype: pb::ElementType::Float32 as i32,
                    data: fence.iter().flat_map(|v| v.to_le_bytes()).collect(),
                });
            }
            r.adaptive = Some(pb::AdaptiveState {
                range: Some(pb::Range {
                    min_px: p.d_min_px,
                    max_px: p.d_max_px,
                    step_px: p.step_px,
                }),
                fence_px: p.fence_px,
                crossing_fraction: report.crossing_fraction,
                crossing_area_px: report.crossing_area_px,
                extended: p.extended,
                fence_fraction_closer: report.fence_fraction_closer,
            });
            Ok((r, Some(report)))
        }
    }
}

async fn run(
    service: Arc<Service>,
    mut inbound: Streaming<pb::StreamRequest>,
    mut plan: Plan,
    tx: mpsc::Sender<Result<pb::StreamResponse, Status>>,
    _permit: OwnedSemaphorePermit,
    stop: CancellationToken,
) {
    service.metrics.stream_opened();
    let mut running: Running = FuturesOrdered::new();
    let mut pending: VecDeque<pb::Frame> = VecDeque::new();
    let mut input_open = true;
    let mut answered = 0u64;
    loop {
        while running.len() < plan.inflight {
            match pending.pop_front() {
                Some(f) => launch(&service, &plan, f, &mut running),
                None => break,
            }
        }
        let can_read =
            input_open && !stop.is_cancelled() && (plan.latest || running.len() < plan.inflight);
        if !input_open && running.is_empty() && pending.is_empty() {
            break;
        }
        if stop.is_cancelled() && running.is_empty() {
            // shutting down: frames that never started are answered, not silently lost
            for f in pending.drain(..) {
                let r = pb::StreamResponse {
                    sequence: f.sequence,
                    timestamp_ns: f.timestamp_ns,
                    result: Some(pb::stream_response::Result::Error(pb::FrameError {
                        code: "unavailable".into(),
                        message: "the server is shutting down; this frame was not run".into(),
                    })),
                    dropped: vec![],
                };
                let _ = tx.send(Ok(r)).await;
            }
            break;
        }
        tokio::select! {
            biased;
            done = running.next(), if !running.is_empty() => {
                let Some(done) = done else { continue };
                let result = match done.outcome {
                    Ok((resp, report)) => {
                        if let (Work::Adaptive(a), Some(r)) = (&mut plan.work, report) {
                            if a.observe(&r) {
                                service.metrics.adaptive_extended();
                            }
                        }
                        pb::stream_response::Result::Depth(resp)
                    }
                    Err((code, message)) => pb::stream_response::Result::Error(pb::FrameError { code, message }),
                };
                let dropped = if matches!(&result, pb::stream_response::Result::Error(e) if e.code == "dropped") {
                    vec![done.sequence]
                } else {
                    vec![]
                };
                let r = pb::StreamResponse { sequence: done.sequence, timestamp_ns: done.timestamp_ns, result: Some(result), dropped };
                answered += 1;
                if tx.send(Ok(r)).await.is_err() {
                    break; // the client went away: dropping `running` cancels its frames
                }
            }
            msg = inbound.message(), if can_read => {
                match msg {
                    Ok(Some(pb::StreamRequest { message: Some(pb::stream_request::Message::Frame(f)) })) => {
                        if running.len() < plan.inflight {
                            launch(&service, &plan, f, &mut running);
                        } else if plan.latest {
                            if let Some(old) = pending.pop_front() {
                                service.metrics.stream_dropped(1);
                                let (sequence, timestamp_ns) = (old.sequence, old.timestamp_ns);
                                running.push_back(Box::pin(async move {
                                    Done {
                                        sequence,
                                        timestamp_ns,
                                        outcome: Err(("dropped".into(), "dropped by the latest-frame policy: a newer frame arrived while it waited".into())),
                                    }
                                }));
                            }
                            pending.push_back(f);
                        } else {
                            pending.push_back(f);
                        }
                    }
                    Ok(Some(pb::StreamRequest { message: Some(pb::stream_request::Message::Config(_)) })) => {
                        let _ = tx.send(Err(invalid("a stream takes one config, as its first message"))).await;
                        break;
                    }
                    Ok(Some(pb::StreamRequest { message: None })) => {
                        let _ = tx.send(Err(invalid("empty stream message"))).await;
                        break;
                    }
                    Ok(None) => {
                        tracing::debug!("stream input ended");
                        input_open = false
                    }
                    Err(e) => {
                        tracing::debug!(error = %e, "stream input failed");
                        break; // client cancelled or the connection broke
                    }
                }
            }
            _ = stop.cancelled(), if input_open => {
                input_open = false;
            }
            // the client cancelled (tonic dropped the response stream): stop at once, even while every
            // slot is busy and no frame is being read
            _ = tx.closed() => {
                tracing::debug!("stream output closed by the client");
                break;
            }
        }
    }
    service.metrics.stream_closed(answered);
    tracing::info!(answered, still_running = running.len(), "stream ended");
}
