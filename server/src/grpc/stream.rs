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

use bi3d_api::proto as pb;
use bi3d_api::{adaptive, Calibration, DepthRequest};
use futures::stream::{FuturesOrdered, StreamExt};
use futures::Stream;
use tokio::sync::{mpsc, OwnedSemaphorePermit};
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Status, Streaming};

use super::convert;
use super::StreamLimits;
use tracing::Instrument;

use crate::depth::adaptive::{Adaptive, FenceReport};
use crate::depth::DepthMap;
use crate::error::ServiceError;
use crate::service::{decode_pair, Admit, Call, Output, Service, Transport, Work};

pub type ResponseStream = Pin<Box<dyn Stream<Item = Result<pb::StreamResponse, Status>> + Send>>;

/// What every frame of a stream runs.
enum Frames {
    Fixed(Arc<DepthRequest>),
    Adaptive(Box<Adaptive>),
}

struct Plan {
    frames: Frames,
    output: Output,
    calibration: Option<Calibration>,
    inflight: usize,
    latest: bool,
}

fn invalid(e: impl std::fmt::Display) -> Status {
    Status::invalid_argument(format!("invalid stream config: {e}"))
}

/// The stream's config, checked by the same validation as every request (`bi3d_api`); this only
/// translates.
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
    let frames = match &cfg.adaptive {
        Some(a) => {
            let policy =
                adaptive::policy(a, &service.capabilities, calibration).map_err(invalid)?;
            Frames::Adaptive(Box::new(service.adaptive(policy).map_err(invalid)?))
        }
        None => Frames::Fixed(
            convert::params(&params)
                .map_err(ServiceError::from)
                .and_then(|p| service.validate(&p))
                .map_err(invalid)?,
        ),
    };
    Ok(Plan {
        frames,
        output: if convert::png_output(&params) {
            Output::Encoded
        } else {
            Output::Arrays
        },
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
    let (tx, rx) = mpsc::channel(plan.inflight);
    tokio::spawn(run(service, inbound, plan, tx, permit, stop).in_current_span());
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
    let (sequence, timestamp_ns) = (frame.sequence, frame.timestamp_ns);
    let (work, controller) = match &plan.frames {
        Frames::Fixed(r) => (Work::Depth(r.clone()), None),
        Frames::Adaptive(a) => (
            Work::Adaptive {
                plan: a.plan(),
                calibration: plan.calibration,
            },
            Some((**a).clone()),
        ),
    };
    let call = Call {
        transport: Transport::Grpc,
        output: plan.output,
        admit: Admit::Wait,
    };
    running.push_back(Box::pin(
        async move {
            let outcome = process(&service, call, work, controller, frame)
                .await
                .map_err(|e| frame_error(&e));
            Done {
                sequence,
                timestamp_ns,
                outcome,
            }
        }
        .in_current_span(),
    ));
}

/// One frame through the service's pipeline; adaptive frames also report what they saw at the fence
/// (`controller`: a snapshot of the stream's controller when the frame started).
async fn process(
    service: &Arc<Service>,
    call: Call,
    work: Work,
    controller: Option<Adaptive>,
    frame: pb::Frame,
) -> Result<(pb::EstimateResponse, Option<FenceReport>), ServiceError> {
    let plan = match &work {
        Work::Adaptive { plan, .. } => Some(*plan),
        Work::Depth(_) => None,
    };
    let step = match &work {
        Work::Depth(r) => r.plan.range().map_or(0, |r| r.step_px),
        Work::Adaptive { plan, .. } => plan.step_px,
    };
    let max_pixels = service.max_pixels;
    let input =
        decode_pair(move || convert::pair(frame.left.as_ref(), frame.right.as_ref(), max_pixels));
    let answer = service.call(call, Ok(work), input).await?;
    let mut r = convert::response(&answer, step);
    let (Some(p), Some(controller)) = (plan, controller) else {
        return Ok((r, None));
    };
    let (w, h) = (answer.result.width, answer.result.height);
    let fence = answer.fence.as_deref().unwrap_or_default();
    let report = match &answer.result.map {
        DepthMap::Continuous { disparity, labels } => {
            controller.report(w, h, fence, labels, disparity)
        }
        _ => FenceReport::default(),
    };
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
                        if let (Frames::Adaptive(a), Some(r)) = (&mut plan.frames, report) {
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
