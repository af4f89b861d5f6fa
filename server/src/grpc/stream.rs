//! `StreamEstimate`: a configured stream of frames, answered in order.
//!
//! - The first message is the config; a stream that does not send it within
//!   `--stream-config-timeout-s` ends with DEADLINE_EXCEEDED (and frees its `--max-streams` place).
//! - At most `max_inflight` frames of a stream run at once, each in its own task, on the stream-wide
//!   frame slots (never the ones HTTP and unary calls take). With the default BLOCK policy the server
//!   reads ahead a bounded number of frames (so thousands of small frames do not pile up in the
//!   HTTP/2 layer), then stops reading, so flow control holds the client back (lossless, memory
//!   bounded). With LATEST the server keeps reading; a frame that cannot start waits as the one
//!   pending frame, and a newer arrival drops it: the dropped frame gets its own response (error code
//!   `dropped`, in order, its sequence number also in `dropped`).
//! - A bad frame gets an error response for its sequence number and the stream goes on; a bad config
//!   ends the stream with INVALID_ARGUMENT. A message that cannot be read (over the message limit,
//!   not protobuf) ends the stream, after the frames before it are answered, with that status and the
//!   last answered sequence in its message: a stream never ends OK with frames missing.
//! - When the client cancels, the frames still running are dropped, and their queued work with them.
//! - On server shutdown the stream stops reading and answers every frame it has received; if the
//!   client had not finished sending, it then ends with UNAVAILABLE naming the last answered
//!   sequence, so the client knows where to resume.
//! - A client that stops reading answers holds its own frames' results, never a slot: frames finish
//!   in their tasks whether or not their answers can be sent.
//! - Adaptive streams update their range from each answered frame, in order; frames already running
//!   keep the plan they started with.

use std::collections::VecDeque;
use std::pin::Pin;
use std::sync::Arc;

use bi3d_api::proto as pb;
use bi3d_api::{adaptive, DepthParams};
use futures::stream::{FuturesOrdered, StreamExt};
use futures::Stream;
use prost::Message;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tokio_util::task::AbortOnDropHandle;
use tonic::{Status, Streaming};

use super::convert;
use super::StreamLimits;
use tracing::Instrument;

use crate::depth::adaptive::FenceReport;
use crate::error::ServiceError;
use crate::service::{Admit, Call, Output, Service, StreamFrames, StreamSlot, Transport, Work};

pub type ResponseStream = Pin<Box<dyn Stream<Item = Result<pb::StreamResponse, Status>> + Send>>;

struct Plan {
    frames: StreamFrames,
    output: Output,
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
    let cameras = convert::calibration_params(&params).map_err(invalid)?;
    let calibration = cameras.calibration().map_err(invalid)?;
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
    if params.budget_ms.is_some() && cfg.frame_budget_ms.is_some() {
        return Err(invalid(
            "give the budget once: frame_budget_ms or params.budget_ms, not both",
        ));
    }
    let frame_budget_ms = cfg
        .frame_budget_ms
        .map(|b| bi3d_api::budget::check_budget("frame_budget_ms", b))
        .transpose()
        .map_err(invalid)?;
    let frames = match &cfg.adaptive {
        Some(a) => {
            let policy =
                adaptive::policy(a, &service.capabilities, calibration).map_err(invalid)?;
            let rectify = cameras.rectification().map_err(invalid)?;
            service
                .adaptive_frames(policy, calibration, frame_budget_ms, rectify)
                .map_err(invalid)?
        }
        None => convert::params(&params)
            .map(|p| DepthParams {
                budget_ms: p.budget_ms.or(frame_budget_ms),
                ..p
            })
            .map_err(ServiceError::from)
            .and_then(|p| service.fixed_frames(&p))
            .map_err(invalid)?,
    };
    Ok(Plan {
        frames,
        output: if convert::encoded_output(&params) {
            Output::Encoded
        } else {
            Output::Arrays
        },
        inflight,
        latest,
    })
}

pub async fn start(
    service: Arc<Service>,
    mut inbound: Streaming<pb::StreamRequest>,
    limits: StreamLimits,
    slot: StreamSlot,
    stop: CancellationToken,
) -> Result<ResponseStream, Status> {
    let first = tokio::select! {
        m = inbound.message() => m.map_err(|e| {
            let (code, reason) = read_error(&e);
            Status::new(code, reason)
        })?,
        _ = tokio::time::sleep(limits.config_timeout) => {
            return Err(Status::deadline_exceeded(format!(
                "no StreamConfig within {:?} (--stream-config-timeout-s); send it as the first message",
                limits.config_timeout
            )))
        }
        _ = stop.cancelled() => return Err(Status::unavailable("the server is shutting down")),
    };
    let cfg = match first.and_then(|m| m.message) {
        Some(pb::stream_request::Message::Config(c)) => c,
        Some(pb::stream_request::Message::Frame(_)) => {
            return Err(invalid("the first message must be a config, got a frame"))
        }
        None => return Err(invalid("the stream ended before its config")),
    };
    let plan = plan(&service, &cfg, limits)?;
    let (tx, rx) = mpsc::channel(plan.inflight);
    tokio::spawn(run(service, inbound, plan, tx, slot, stop).in_current_span());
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
    let work = plan.frames.next();
    let call = Call {
        transport: Transport::Grpc,
        output: plan.output,
        admit: Admit::StreamFrame,
    };
    // its own task: the frame finishes (and frees its slot) even while the stream waits to send
    let task = AbortOnDropHandle::new(tokio::spawn(
        async move {
            process(&service, call, work, frame)
                .await
                .map_err(|e| frame_error(&e))
        }
        .in_current_span(),
    ));
    running.push_back(Box::pin(async move {
        let outcome = task
            .await
            .unwrap_or_else(|e| Err(("internal".into(), format!("the frame's task failed: {e}"))));
        Done {
            sequence,
            timestamp_ns,
            outcome,
        }
    }));
}

/// One frame through the service's pipeline, translated; adaptive frames also carry what they saw at
/// the fence, for the stream's controller.
async fn process(
    service: &Arc<Service>,
    call: Call,
    work: Work,
    frame: pb::Frame,
) -> Result<(pb::EstimateResponse, Option<FenceReport>), ServiceError> {
    let limit = service.size_limit;
    let answer = service
        .begin(call, work.mode_label())
        .run(Ok(work), move || {
            convert::pair(frame.left.as_ref(), frame.right.as_ref(), limit)
        })
        .await?;
    let mut r = convert::response(&answer);
    // the plan that ran (a frame budget may have coarsened its step)
    let (Work::Adaptive { plan: p, .. }, Some(fence)) = (&answer.ran, &answer.fence) else {
        return Ok((r, None));
    };
    let (w, h) = (answer.result.width, answer.result.height);
    let report = fence.report;
    if r.png.is_empty() {
        r.confidence = Some(pb::Array {
            shape: vec![h as u32, w as u32],
            dtype: pb::ElementType::Float32 as i32,
            data: fence
                .confidence
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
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

/// Frames a BLOCK stream reads ahead of the ones running, at most (by count and by bytes): enough
/// that small frames never pile up in the HTTP/2 layer (which closes a connection holding too many
/// unread small DATA frames), bounded so a stream's memory is.
const READ_AHEAD_FRAMES: usize = 1024;
const READ_AHEAD_BYTES: usize = 4 << 20;

/// The code and reason a stream ends with when a message could not be read.
fn read_error(e: &Status) -> (tonic::Code, String) {
    let code = match e.code() {
        // tonic's "decoded message length too large"
        tonic::Code::OutOfRange | tonic::Code::ResourceExhausted => tonic::Code::ResourceExhausted,
        tonic::Code::Internal | tonic::Code::InvalidArgument => tonic::Code::InvalidArgument,
        other => other,
    };
    (
        code,
        format!("a stream message could not be read ({})", e.message()),
    )
}

fn answered_so_far(last: Option<u64>) -> String {
    match last {
        Some(s) => format!("frames were answered up to sequence {s}; resend the ones after it"),
        None => "no frame was answered; resend from the first".into(),
    }
}

async fn run(
    service: Arc<Service>,
    mut inbound: Streaming<pb::StreamRequest>,
    mut plan: Plan,
    tx: mpsc::Sender<Result<pb::StreamResponse, Status>>,
    mut slot: StreamSlot,
    stop: CancellationToken,
) {
    let mut running: Running = FuturesOrdered::new();
    let mut pending: VecDeque<pb::Frame> = VecDeque::new();
    let mut pending_bytes = 0usize;
    let mut input_open = true;
    let mut shutting_down = false;
    // the code and reason the stream ends with after its last answer (None: OK); the message adds
    // the last answered sequence when the stream ends
    let mut end: Option<(tonic::Code, String)> = None;
    let mut last_answered: Option<u64> = None;
    let mut client_gone = false;
    loop {
        while running.len() < plan.inflight {
            match pending.pop_front() {
                Some(f) => {
                    pending_bytes -= f.encoded_len();
                    launch(&service, &plan, f, &mut running)
                }
                None => break,
            }
        }
        let reading = input_open && !shutting_down;
        if !reading && running.is_empty() && pending.is_empty() {
            break;
        }
        let can_read = reading
            && (plan.latest
                || (pending.len() < READ_AHEAD_FRAMES && pending_bytes < READ_AHEAD_BYTES));
        tokio::select! {
            biased;
            done = running.next(), if !running.is_empty() => {
                let Some(done) = done else { continue };
                let result = match done.outcome {
                    Ok((resp, report)) => {
                        if plan.frames.answered(report.as_ref()) {
                            slot.extended();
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
                if tx.send(Ok(r)).await.is_err() {
                    client_gone = true;
                    break; // the client went away: dropping `running` aborts its frames
                }
                slot.answered();
                last_answered = Some(done.sequence);
            }
            msg = inbound.message(), if can_read => {
                match msg {
                    Ok(Some(pb::StreamRequest { message: Some(pb::stream_request::Message::Frame(f)) })) => {
                        if plan.latest {
                            if running.len() < plan.inflight {
                                launch(&service, &plan, f, &mut running);
                            } else {
                                if let Some(old) = pending.pop_front() {
                                    pending_bytes -= old.encoded_len();
                                    slot.dropped();
                                    let (sequence, timestamp_ns) = (old.sequence, old.timestamp_ns);
                                    running.push_back(Box::pin(async move {
                                        Done {
                                            sequence,
                                            timestamp_ns,
                                            outcome: Err(("dropped".into(), "dropped by the latest-frame policy: a newer frame arrived while it waited".into())),
                                        }
                                    }));
                                }
                                pending_bytes += f.encoded_len();
                                pending.push_back(f);
                            }
                        } else {
                            pending_bytes += f.encoded_len();
                            pending.push_back(f);
                        }
                    }
                    Ok(Some(pb::StreamRequest { message: Some(pb::stream_request::Message::Config(_)) })) => {
                        input_open = false;
                        end = Some((tonic::Code::InvalidArgument, "invalid stream config: a stream takes one config, as its first message".into()));
                    }
                    Ok(Some(pb::StreamRequest { message: None })) => {
                        input_open = false;
                        end = Some((tonic::Code::InvalidArgument, "empty stream message".into()));
                    }
                    Ok(None) => {
                        tracing::debug!("stream input ended");
                        input_open = false;
                    }
                    Err(e) => {
                        input_open = false;
                        if e.code() == tonic::Code::Cancelled {
                            tracing::debug!(error = %e, "the client cancelled the stream");
                        } else {
                            tracing::info!(error = %e, "a stream message could not be read");
                            end = Some(read_error(&e));
                        }
                    }
                }
            }
            _ = stop.cancelled(), if !shutting_down => {
                shutting_down = true;
            }
            // the client cancelled (tonic dropped the response stream): stop at once, even while every
            // slot is busy and no frame is being read
            _ = tx.closed() => {
                tracing::debug!("stream output closed by the client");
                client_gone = true;
                break;
            }
        }
    }
    if shutting_down && input_open && end.is_none() {
        // the client may have sent frames the server never read
        end = Some((
            tonic::Code::Unavailable,
            "the server is shutting down".into(),
        ));
    }
    if let (Some((code, reason)), false) = (end, client_gone) {
        let status = Status::new(
            code,
            format!("{reason}; {}", answered_so_far(last_answered)),
        );
        tracing::info!(code = ?status.code(), "stream ends: {}", status.message());
        let _ = tx.send(Err(status)).await;
    }
    tracing::info!(
        answered = slot.answered_frames(),
        still_running = running.len(),
        "stream ended"
    );
}
