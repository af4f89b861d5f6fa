//! The transport-independent service: one request pipeline that HTTP, unary gRPC, stream frames and
//! adaptive frames all go through ([`Service::call`]: admission, decoding, the deadline, the mode
//! pipelines, rendering), and the request guard that owns every request's metrics and its one log
//! line from the moment a transport hands it over to its end. Transports parse their own wire format
//! and translate the answer back; they never record a metric.

use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use bi3d_api::request::Capabilities;
use bi3d_api::response::{BudgetReport, GuidedFilterSummary, HeadSummary, Limits, StageTimings};
use bi3d_api::upscale::Upscale;
use bi3d_api::{
    Calibration, DepthParams, DepthRequest, DepthSummary, Encoding, Mode, ModelSummary,
    RequestError,
};
use prometheus_client::metrics::gauge::Gauge;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::budget::{CostModel, Reservation};
use crate::codec::decode::{RgbImage, SizeLimit};
use crate::depth::adaptive::{Adaptive, AdaptivePlan, AdaptivePolicy};
use crate::depth::{self, DepthResult};
use crate::engine::{BatchConfig, Engine, Head};
use crate::error::ServiceError;
use crate::metrics::Metrics;
use crate::render::{self, Metric, Rendered, Rig};

/// The transport a request came by (the `transport` label of the request metrics).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    Http,
    Grpc,
}

impl Transport {
    pub fn as_str(self) -> &'static str {
        match self {
            Transport::Http => "http",
            Transport::Grpc => "grpc",
        }
    }
}

/// What a request runs.
#[derive(Debug, Clone)]
pub enum Work {
    /// A validated request of one of the four modes.
    Depth(Arc<DepthRequest>),
    /// One adaptive stream frame: selective depth over the plan's range plus its fence plane.
    Adaptive {
        plan: AdaptivePlan,
        calibration: Option<Calibration>,
        /// The stream's frame budget, ms: the range keeps its span and coarsens its step to fit.
        budget_ms: Option<f64>,
    },
}

impl Work {
    /// The `mode` label.
    pub fn mode_label(&self) -> &'static str {
        match self {
            Work::Depth(r) => r.mode().as_str(),
            Work::Adaptive { .. } => "adaptive",
        }
    }

    /// The plane spacing of a continuous range, px (0 for binary and quantized).
    pub fn step_px(&self) -> u32 {
        match self {
            Work::Depth(r) => r.plan.range().map_or(0, |r| r.step_px),
            Work::Adaptive { plan, .. } => plan.step_px,
        }
    }

    /// The head whose trunk runs the planes (the cost model's head).
    fn head(&self) -> Head {
        match self {
            Work::Depth(r) if !r.mode().uses_continuous_head() => Head::Binary,
            _ => Head::Continuous,
        }
    }

    /// Runs on a pair upsampled by `upscale=` (binary and quantized).
    fn upscales(&self) -> bool {
        matches!(self, Work::Depth(_)) && self.head() == Head::Binary
    }

    fn calibration(&self) -> Option<Calibration> {
        match self {
            Work::Depth(r) => r.calibration,
            Work::Adaptive { calibration, .. } => *calibration,
        }
    }

    fn budget_ms(&self) -> Option<f64> {
        match self {
            Work::Depth(r) => r.budget_ms,
            Work::Adaptive { budget_ms, .. } => *budget_ms,
        }
    }

    /// The heads it runs, its binary planes and its continuous range's planes.
    fn footprint(&self) -> (Vec<Head>, usize, usize) {
        match self {
            Work::Depth(r) if self.head() == Head::Binary => {
                (vec![Head::Binary], r.plan.planes().len(), 0)
            }
            Work::Depth(r) => (vec![Head::Continuous], 0, r.plan.planes().len()),
            Work::Adaptive { plan, .. } => (
                vec![Head::Continuous, Head::Binary],
                1,
                range_of(plan).planes().len(),
            ),
        }
    }

    /// Planes SegNet runs (adaptive frames: the range and the fence).
    fn plane_count(&self) -> usize {
        match self {
            Work::Depth(r) => r.plan.planes().len(),
            Work::Adaptive { plan, .. } => range_of(plan).planes().len() + 1,
        }
    }

    /// What a budget may answer this work with, finest first (the work itself first).
    fn ladder(&self, caps: &Capabilities) -> Vec<Work> {
        match self {
            Work::Depth(r) => {
                let Some(rules) = caps.rules(r.mode()) else {
                    return vec![self.clone()];
                };
                r.plan
                    .ladder(rules, caps.coarser_steps)
                    .into_iter()
                    .map(|plan| {
                        Work::Depth(Arc::new(DepthRequest {
                            plan,
                            ..(**r).clone()
                        }))
                    })
                    .collect()
            }
            Work::Adaptive {
                plan,
                calibration,
                budget_ms,
            } => {
                let ranges = match (&caps.continuous, caps.coarser_steps) {
                    (Some(rules), true) => rules.step_ladder(range_of(plan)),
                    _ => vec![range_of(plan)],
                };
                ranges
                    .into_iter()
                    .map(|r| Work::Adaptive {
                        plan: AdaptivePlan {
                            d_min_px: r.d_min_px,
                            d_max_px: r.d_max_px,
                            step_px: r.step_px,
                            ..*plan
                        },
                        calibration: *calibration,
                        budget_ms: *budget_ms,
                    })
                    .collect()
            }
        }
    }
}

fn range_of(plan: &AdaptivePlan) -> bi3d_api::PlaneRange {
    bi3d_api::PlaneRange {
        d_min_px: plan.d_min_px,
        d_max_px: plan.d_max_px,
        step_px: plan.step_px,
    }
}

/// What a budget granted a request, before it ran.
#[derive(Debug, Clone, Copy)]
struct Grant {
    budget_ms: f64,
    predicted_ms: f64,
    queued_ms: f64,
    planes_asked: usize,
    /// binary / quantized: the factor the request's `upscale` came to before the budget.
    upscale_asked: Option<u32>,
}

/// The plan a request runs: its work (the rung a budget chose), the factor its pair runs upsampled
/// by, the padded network input at that factor, what a budget granted, and its place in the queue.
struct Planned {
    work: Work,
    upscale: u32,
    padded: (u32, u32),
    grant: Option<Grant>,
    reservation: Reservation,
}

/// How the answer leaves the service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Output {
    /// Encoded as the request's format says (adaptive frames: 16-bit PNG disparity).
    Encoded,
    /// Not encoded: the transport sends the arrays itself (gRPC raw arrays).
    Arrays,
}

/// Which slots a request takes, and what happens when every one is taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admit {
    /// One of `--max-inflight`, or refused at once (429 / RESOURCE_EXHAUSTED): HTTP and unary calls.
    Refuse,
    /// One of the stream-wide `--stream-frame-slots`, waiting for it: stream frames apply
    /// backpressure instead of failing, and never take the slots HTTP and unary calls need.
    StreamFrame,
}

/// How a transport hands a request to the service.
#[derive(Debug, Clone, Copy)]
pub struct Call {
    pub transport: Transport,
    pub output: Output,
    pub admit: Admit,
}

/// A decoded pair and what decoding it cost.
struct Pair {
    left: RgbImage,
    right: RgbImage,
    decode: Duration,
}

/// Decodes a pair on the blocking pool (image decoding is CPU work) and times it.
async fn decode_pair<F>(decode: F) -> Result<Pair, ServiceError>
where
    F: FnOnce() -> Result<(RgbImage, RgbImage), ServiceError> + Send + 'static,
{
    let t = Instant::now();
    let (left, right) = tokio::task::spawn_blocking(decode)
        .await
        .map_err(|e| ServiceError::Internal(format!("decoding failed: {e}")))??;
    Ok(Pair {
        left,
        right,
        decode: t.elapsed(),
    })
}

/// A finished request.
pub struct Answer {
    pub result: DepthResult,
    pub summary: DepthSummary,
    /// The encoded answer (`Output::Encoded`).
    pub encoded: Option<Rendered>,
    /// Adaptive frames: confidence of "closer than the fence", `[H·W]`.
    pub fence: Option<Vec<f32>>,
    /// The work that ran: the request's own, or what its latency budget chose.
    pub ran: Work,
    /// The calibration as resolved for the image (metric outputs), when the request had one.
    pub rig: Option<Rig>,
    /// gRPC `point_cloud`: points (metres, left camera frame) and their colours.
    pub cloud: Option<render::Cloud>,
    decode: Duration,
    encode: Duration,
    /// decode + run + encode
    total: Duration,
}

pub struct Service {
    engine: Arc<Engine>,
    pub metrics: Arc<Metrics>,
    ready: AtomicBool,
    admission: Arc<Semaphore>,
    max_inflight: usize,
    memory: Option<MemoryBudget>,
    stream_frames: Arc<Semaphore>,
    streams: Arc<Semaphore>,
    /// The pixel limit on the padded network input (`--max-pixels`, the bundle's padding).
    pub size_limit: SizeLimit,
    pub max_body_bytes: usize,
    default_timeout: Option<Duration>,
    pub summary: ModelSummary,
    pub capabilities: Capabilities,
    /// The latency budget's cost model (learned from every answered request).
    pub cost: Arc<CostModel>,
}

/// Admission limits of the service.
#[derive(Debug, Clone, Copy)]
pub struct ServiceLimits {
    pub max_inflight: usize,
    /// Stream frames in flight over all streams.
    pub stream_frame_slots: usize,
    /// Open streams.
    pub max_streams: usize,
    pub max_pixels: u64,
    pub max_body_bytes: usize,
    /// 0: no default deadline.
    pub default_timeout_ms: u64,
    /// The largest padded input (height, width) the engines take (TensorRT), if bounded.
    pub max_input: Option<(u32, u32)>,
    /// Bytes the stage tensors of requests in flight may hold (0: no budget).
    pub device_memory_budget: u64,
}

/// The stage-tensor memory budget: permits of 1 KiB.
struct MemoryBudget {
    permits: Arc<Semaphore>,
    kib: u32,
    reserved: Gauge,
}

/// A request's reservation of the memory budget, returned when it ends.
struct MemoryHold {
    _permit: OwnedSemaphorePermit,
    bytes: i64,
    reserved: Gauge,
}

impl Drop for MemoryHold {
    fn drop(&mut self) {
        self.reserved.dec_by(self.bytes);
    }
}

/// Holds one admitted request's slot and its in-flight gauge.
struct Slot {
    _permit: OwnedSemaphorePermit,
    gauge: Gauge,
}

impl Drop for Slot {
    fn drop(&mut self) {
        self.gauge.dec();
    }
}

/// An open stream's place (see [`Service::open_stream`]); its events go to the stream metrics.
pub struct StreamSlot {
    _permit: OwnedSemaphorePermit,
    metrics: Arc<Metrics>,
    answered: u64,
}

impl StreamSlot {
    /// A frame's answer was sent.
    pub fn answered(&mut self) {
        self.answered += 1;
    }

    /// The latest-frame policy dropped a waiting frame.
    pub fn dropped(&self) {
        self.metrics.stream_dropped(1);
    }

    /// An adaptive stream extended its range.
    pub fn extended(&self) {
        self.metrics.adaptive_extended();
    }

    pub fn answered_frames(&self) -> u64 {
        self.answered
    }
}

impl Drop for StreamSlot {
    fn drop(&mut self) {
        self.metrics.stream_closed(self.answered);
    }
}

/// One request's metric lifecycle: created when a transport hands the request over, it records
/// exactly one outcome — success with its stage times, a failure with its reason, or, when dropped
/// unfinished (the client went away and the transport dropped the future), a cancellation — and
/// logs it once, inside the request's span (which carries the request id).
struct RequestGuard<'a> {
    metrics: &'a Metrics,
    transport: Transport,
    mode: &'static str,
    started: Instant,
    slot: Option<Slot>,
    finished: bool,
}

impl<'a> RequestGuard<'a> {
    fn new(metrics: &'a Metrics, transport: Transport, mode: &'static str) -> Self {
        RequestGuard {
            metrics,
            transport,
            mode,
            started: Instant::now(),
            slot: None,
            finished: false,
        }
    }

    fn succeeded(&mut self, a: &Answer) {
        self.finished = true;
        let m = self.metrics;
        let t = &a.result.timings;
        m.request_stage("decode", a.decode);
        m.request_stage("featnet", t.featnet);
        m.request_stage("planes", t.planes);
        m.request_stage("head", t.head);
        m.request_stage("encode", a.encode);
        m.request_done(
            self.mode,
            self.transport.as_str(),
            a.total.as_secs_f64(),
            a.result.planes.len(),
            t.planes.as_secs_f64(),
        );
        tracing::info!(
            mode = self.mode,
            transport = self.transport.as_str(),
            planes = a.result.planes.len(),
            ms = ms(self.started.elapsed()),
            "answered"
        );
    }

    fn failed(&mut self, e: ServiceError) -> ServiceError {
        self.finished = true;
        self.metrics
            .request_failed(self.mode, self.transport.as_str(), e.reason());
        let (mode, transport, code) = (self.mode, self.transport.as_str(), e.code());
        if e.http_status().is_server_error() {
            tracing::warn!(mode, transport, code, error = %e, "request failed");
        } else {
            tracing::info!(mode, transport, code, error = %e, "request refused");
        }
        e
    }
}

impl Drop for RequestGuard<'_> {
    fn drop(&mut self) {
        if !self.finished {
            self.metrics
                .request_failed(self.mode, self.transport.as_str(), "cancelled");
            tracing::info!(
                mode = self.mode,
                transport = self.transport.as_str(),
                ms = ms(self.started.elapsed()),
                "the client went away before the answer; its queued work is dropped"
            );
        }
    }
}

impl Service {
    pub fn new(engine: Arc<Engine>, metrics: Arc<Metrics>, limits: ServiceLimits) -> Service {
        let bundle = &engine.bundle;
        let m = &bundle.manifest;
        let capabilities = bundle.capabilities();
        if let Some(rule) = &capabilities.upscale {
            metrics.upscale_factors(rule.max_factor);
        }
        let head = |h: &Option<crate::engine::bundle::HeadSpec>, binary: bool| {
            h.as_ref().map(|h| {
                let r = h.rules();
                HeadSummary {
                    plane_step_px: r.plane_step,
                    max_disparity_px: r.max_disparity,
                    range_multiple_px: r.range_multiple,
                    regularization: h.regularization.clone(),
                    max_levels: binary.then(|| r.max_levels()),
                    guided_filter: h.guided_filter.as_ref().map(|g| GuidedFilterSummary {
                        radius_px: g.radius,
                        eps: g.eps,
                        subsample: g.subsample,
                    }),
                    upscale: h.upscale,
                }
            })
        };
        let size_limit = SizeLimit {
            max_pixels: limits.max_pixels,
            multiple: m.input.pad.multiple,
            min_height: m.input.pad.min_height,
            min_width: m.input.pad.min_width,
            max_input: limits.max_input,
        };
        let summary = ModelSummary {
            name: m.name.clone(),
            description: m.description.clone(),
            modes: capabilities.modes().iter().map(|m| m.to_string()).collect(),
            shared_trunk: m.shared_trunk,
            feature_stride: m.feature_stride,
            max_disparity_px: m.max_disparity,
            pad_multiple: m.input.pad.multiple,
            min_input: [m.input.pad.min_height, m.input.pad.min_width],
            binary: head(&m.heads.binary, true),
            continuous: head(&m.heads.continuous, false),
            execution_provider: engine.provider.as_str().to_string(),
            inference_precision: engine.precision.as_str().to_string(),
            stage_io: crate::engine::resident::StageIo::as_str(engine.device_resident).to_string(),
            onnxruntime: crate::engine::runtime::library_version(),
            provenance: m.provenance.clone(),
            metrics: m.metrics.clone(),
            limits: Limits {
                max_pixels: limits.max_pixels,
                max_body_bytes: limits.max_body_bytes as u64,
                device_memory_budget_bytes: limits.device_memory_budget,
            },
            formats: capabilities
                .modes()
                .iter()
                .map(|mode| {
                    let formats = mode
                        .formats()
                        .iter()
                        .map(|f| bi3d_api::response::FormatSummary {
                            format: f.as_str().to_string(),
                            content_type: f.content_type().to_string(),
                            extension: f.extension().to_string(),
                            metric: mode.encoding(*f).is_some_and(|e| e.metric()),
                        })
                        .collect();
                    (mode.to_string(), formats)
                })
                .collect(),
            color_ramp: crate::codec::encode::RAMP
                .iter()
                .map(|&(at, c)| bi3d_api::response::RampStop {
                    at,
                    rgb: c.map(|v| v as u8),
                })
                .collect(),
            cost_model: Vec::new(),
            queue_factor: 1.0,
            budget_margin: 1.1,
        };
        let reserved = metrics.device_memory(limits.device_memory_budget);
        let memory = (limits.device_memory_budget > 0).then(|| {
            let kib = (limits.device_memory_budget >> 10).min(u32::MAX as u64) as u32;
            MemoryBudget {
                permits: Arc::new(Semaphore::new(kib as usize)),
                kib,
                reserved,
            }
        });
        Service {
            engine,
            metrics,
            ready: AtomicBool::new(false),
            admission: Arc::new(Semaphore::new(limits.max_inflight)),
            max_inflight: limits.max_inflight,
            memory,
            stream_frames: Arc::new(Semaphore::new(limits.stream_frame_slots)),
            streams: Arc::new(Semaphore::new(limits.max_streams)),
            size_limit,
            max_body_bytes: limits.max_body_bytes,
            default_timeout: (limits.default_timeout_ms > 0)
                .then(|| Duration::from_millis(limits.default_timeout_ms)),
            summary,
            capabilities,
            cost: Arc::new(CostModel::default()),
        }
    }

    /// The model summary of `/v1/model` and `GetModel`, with the cost model as learned so far.
    pub fn model_summary(&self) -> ModelSummary {
        ModelSummary {
            cost_model: self.cost.snapshot(),
            queue_factor: (self.cost.queue_factor() * 1e3).round() / 1e3,
            budget_margin: (self.cost.margin() * 1e3).round() / 1e3,
            ..self.summary.clone()
        }
    }

    /// The served bundle (manifest, graphs, padding rules).
    pub fn bundle(&self) -> &crate::engine::Bundle {
        &self.engine.bundle
    }

    pub fn is_ready(&self) -> bool {
        self.ready.load(Ordering::Acquire)
    }

    pub fn set_ready(&self, ready: bool) {
        self.ready.store(ready, Ordering::Release);
        self.metrics.set_ready(ready);
    }

    /// Checks a request's parameters against the model.
    pub fn validate(&self, params: &DepthParams) -> Result<Arc<DepthRequest>, ServiceError> {
        Ok(Arc::new(params.validate(&self.capabilities)?))
    }

    /// The controller of an adaptive stream, for a policy validated by `bi3d_api::adaptive::policy`.
    pub fn adaptive(&self, policy: AdaptivePolicy) -> Result<Adaptive, ServiceError> {
        let rules = self.capabilities.continuous.ok_or_else(|| {
            bi3d_api::RequestError::Planes(
                "adaptive depth needs a model with a continuous head".into(),
            )
        })?;
        Ok(Adaptive::new(
            policy,
            &rules,
            self.capabilities.coarser_steps,
        )?)
    }

    /// The request pipeline. `work` is what the transport parsed (or why it could not), finished once
    /// the request's body is there (an HTTP upload may carry its calibration file); `mode` labels the
    /// request's metrics. `read` receives the request's images (an upload's body: before admission,
    /// so a slow or stalled upload holds a connection, not a compute slot) and `decode` turns them
    /// into a pair, once admitted, on the blocking pool. Every outcome, including a refusal before
    /// admission and a client that goes away, is recorded once by the request's guard.
    pub async fn call<R, U, W, D>(
        &self,
        call: Call,
        mode: &'static str,
        work: Result<W, ServiceError>,
        read: R,
        decode: D,
    ) -> Result<Answer, ServiceError>
    where
        R: Future<Output = Result<U, ServiceError>>,
        U: Send + 'static,
        W: FnOnce(&U) -> Result<Work, ServiceError>,
        D: FnOnce(U) -> Result<(RgbImage, RgbImage), ServiceError> + Send + 'static,
    {
        let mut guard = RequestGuard::new(&self.metrics, call.transport, mode);
        let work = match work {
            Ok(w) => w,
            Err(e) => return Err(guard.failed(e)),
        };
        let input = match read.await {
            Ok(u) => u,
            Err(e) => return Err(guard.failed(e)),
        };
        // a budget counts from here: the images have arrived
        let arrived = Instant::now();
        let work = match work(&input) {
            Ok(w) => w,
            Err(e) => return Err(guard.failed(e)),
        };
        match self.admit(call.transport, call.admit).await {
            Ok(slot) => guard.slot = Some(slot),
            Err(e) => return Err(guard.failed(e)),
        }
        let pair = match decode_pair(move || decode(input)).await {
            Ok(p) => p,
            Err(e) => return Err(guard.failed(e)),
        };
        match self
            .execute(&work, pair, call.output, Some(call.admit), arrived)
            .await
        {
            Ok(answer) => {
                guard.succeeded(&answer);
                Ok(answer)
            }
            Err(e) => {
                if let ServiceError::BudgetTooSmall { .. } = e {
                    self.metrics.budget_rejected(mode);
                }
                Err(guard.failed(e))
            }
        }
    }

    /// Chooses the plan a request runs and puts its predicted work in the queue. Without a budget
    /// the work as asked, at `upscale`; with one, the first option predicted to finish within the
    /// budget (from `arrived`), or `BudgetTooSmall` with the cheapest option's prediction. The options,
    /// best first: the rungs of the work's ladder at `upscale`; under `upscale=auto` instead the
    /// planes asked at `upscale` and at each smaller factor, then the ladder at the input's size (a
    /// budget gives up resolution before it gives up planes).
    fn plan(
        &self,
        work: &Work,
        (height, width): (u32, u32),
        upscale: u32,
        arrived: Instant,
    ) -> Result<Planned, ServiceError> {
        let head = work.head();
        let padded_at = |s: u32| self.engine.bundle.padded_size(height * s, width * s);
        let padded = padded_at(upscale);
        let Some(budget_ms) = work.budget_ms() else {
            let n = work.plane_count();
            let ((), reservation) = self
                .cost
                .reserve::<_, ServiceError>(padded, head, |p| Ok(((), p.work_ms(n))))?;
            return Ok(Planned {
                work: work.clone(),
                upscale,
                padded,
                grant: None,
                reservation,
            });
        };
        let ladder = work.ladder(&self.capabilities);
        let auto = matches!(work, Work::Depth(r) if r.upscale == Upscale::Auto);
        let mut options: Vec<(u32, &Work)> = Vec::new();
        if auto {
            options.extend((2..=upscale).rev().map(|s| (s, &ladder[0])));
        }
        let base = if auto { 1 } else { upscale };
        options.extend(ladder.iter().map(|rung| (base, rung)));
        let planes_asked = work.plane_count();
        let upscale_asked = work.upscales().then_some(upscale);
        let spent_ms = arrived.elapsed().as_secs_f64() * 1e3;
        let grant = |predicted_ms, queued_ms| Grant {
            budget_ms,
            predicted_ms,
            queued_ms,
            planes_asked,
            upscale_asked,
        };
        let ((chosen, s, grant), reservation) = self.cost.reserve(padded, head, |p| {
            let queued_ms = p.queued_ms;
            let mut cheapest = None;
            for &(s, rung) in &options {
                let Some(work_ms) = p.work_ms_at(padded_at(s), rung.plane_count()) else {
                    break;
                };
                // fits when it would nine times in ten (the margin), not on average
                let needed_ms = spent_ms + (queued_ms + work_ms) * p.margin;
                if needed_ms <= budget_ms {
                    let g = grant(spent_ms + queued_ms + work_ms, queued_ms);
                    return Ok(((rung.clone(), s, g), Some(work_ms)));
                }
                cheapest = Some((rung, s, needed_ms, work_ms));
            }
            match cheapest {
                Some((rung, s, predicted_ms, work_ms)) => Err(ServiceError::BudgetTooSmall {
                    message: bi3d_api::budget::too_small_message(
                        budget_ms,
                        predicted_ms,
                        &describe(rung, padded_at(s)),
                        work_ms,
                        queued_ms,
                        spent_ms,
                    ),
                    predicted_min_ms: (predicted_ms * 10.0).round() / 10.0,
                }),
                // nothing measured for this head yet (no warm-up): the cheapest option, unpredicted
                None => {
                    let &(s, rung) = options.last().expect("a ladder has a rung");
                    Ok((
                        (rung.clone(), s, grant(spent_ms + queued_ms, queued_ms)),
                        None,
                    ))
                }
            }
        })?;
        Ok(Planned {
            work: chosen,
            upscale: s,
            padded: padded_at(s),
            grant: Some(grant),
            reservation,
        })
    }

    /// A slot for one request: at once or refused (`Admit::Refuse`), or when one frees (`Admit::Wait`).
    async fn admit(&self, transport: Transport, admit: Admit) -> Result<Slot, ServiceError> {
        // a stream was admitted when it opened: its frames still run while the server drains
        if admit == Admit::Refuse && !self.is_ready() {
            return Err(ServiceError::Unavailable(
                "the model is warming up or the server is shutting down".into(),
            ));
        }
        let permit = match admit {
            Admit::Refuse => self.admission.clone().try_acquire_owned().map_err(|_| {
                ServiceError::Overloaded(format!(
                    "{} requests in flight, the configured maximum (--max-inflight)",
                    self.max_inflight
                ))
            })?,
            Admit::StreamFrame => self
                .stream_frames
                .clone()
                .acquire_owned()
                .await
                .map_err(|_| ServiceError::Unavailable("the server is shutting down".into()))?,
        };
        let gauge = self.metrics.inflight(transport.as_str());
        gauge.inc();
        Ok(Slot {
            _permit: permit,
            gauge,
        })
    }

    /// Reserves what `work`'s stage tensors hold at `padded` size against the memory budget:
    /// refused when it alone is over the budget (413), or when requests in flight hold the rest
    /// and `admit` refuses (429); stream frames wait for it (the caller bounds the wait by the
    /// request's deadline).
    async fn reserve_memory(
        &self,
        work: &Work,
        padded: (u32, u32),
        admit: Admit,
    ) -> Result<Option<MemoryHold>, ServiceError> {
        let Some(budget) = &self.memory else {
            return Ok(None);
        };
        let (heads, binary_planes, range_planes) = work.footprint();
        let bytes = self
            .engine
            .request_bytes(&heads, padded, binary_planes, range_planes)
            .map_err(|e| ServiceError::Internal(format!("stage tensor sizes: {e}")))?;
        let kib = bytes.div_ceil(1024);
        let mib = |k: u64| k as f64 / 1024.0;
        if kib > budget.kib as u64 {
            return Err(ServiceError::OverMemoryBudget {
                height: padded.0,
                width: padded.1,
                planes: work.plane_count(),
                need_mib: mib(kib),
                budget_mib: mib(budget.kib as u64),
            });
        }
        let n = kib as u32;
        let permit = match admit {
            Admit::Refuse => budget
                .permits
                .clone()
                .try_acquire_many_owned(n)
                .map_err(|_| {
                    let free = budget.permits.available_permits() as u64;
                    ServiceError::Overloaded(format!(
                        "requests in flight hold {:.1} of the {:.1} MiB stage-tensor budget \
                     (--device-memory-budget-mb) and this one needs {:.1}",
                        mib(budget.kib as u64 - free.min(budget.kib as u64)),
                        mib(budget.kib as u64),
                        mib(kib)
                    ))
                })?,
            Admit::StreamFrame => budget
                .permits
                .clone()
                .acquire_many_owned(n)
                .await
                .map_err(|_| ServiceError::Unavailable("the server is shutting down".into()))?,
        };
        let bytes = (kib << 10) as i64;
        budget.reserved.inc_by(bytes);
        Ok(Some(MemoryHold {
            _permit: permit,
            bytes,
            reserved: budget.reserved.clone(),
        }))
    }

    /// A place for one stream among `--max-streams`, from the moment the call arrives (before its
    /// config) to its end, counted in the open-streams gauge.
    pub fn open_stream(&self) -> Result<StreamSlot, ServiceError> {
        if !self.is_ready() {
            return Err(ServiceError::Unavailable(
                "the model is warming up or the server is shutting down".into(),
            ));
        }
        let permit = self.streams.clone().try_acquire_owned().map_err(|_| {
            ServiceError::Overloaded(
                "the server's limit of open streams (--max-streams) is reached".into(),
            )
        })?;
        self.metrics.stream_opened();
        Ok(StreamSlot {
            _permit: permit,
            metrics: self.metrics.clone(),
            answered: 0,
        })
    }

    /// The factor a request's pair runs upsampled by (`upscale=`): the request's fixed factor, or
    /// `auto`'s from the bundle's rule, lowered until the largest plane fits the head and the
    /// upsampled pair fits the server's input limits (`--max-pixels`, TensorRT's profiles); a fixed
    /// factor over those limits is refused with the reason.
    fn upscale_factor(&self, work: &Work, height: u32, width: u32) -> Result<u32, ServiceError> {
        let Work::Depth(r) = work else {
            return Ok(1);
        };
        let Some(rules) = self.capabilities.rules(r.mode()) else {
            return Ok(1);
        };
        let max_plane = r.plan.planes().last().copied().unwrap_or(0);
        let rule = self.capabilities.upscale.as_ref();
        let fits = |s: u32| {
            self.size_limit
                .check("upscale", width * s, height * s)
                .is_ok()
        };
        let s = r
            .upscale
            .factor(rule, height, width, max_plane, rules.max_disparity, fits);
        // only a fixed factor comes back over the limits
        if s > 1 && !fits(s) {
            return Err(RequestError::Upscale(format!(
                "upscale {s} makes the {width}x{height} pair {}x{}, over the server's input limit \
                 ({} pixels of padded network input, --max-pixels, or the TensorRT profiles); \
                 use a smaller factor or upscale=auto",
                width * s,
                height * s,
                self.size_limit.max_pixels
            ))
            .into());
        }
        Ok(s)
    }

    fn deadline(&self, work: &Work) -> Option<Duration> {
        match work {
            Work::Depth(r) => r.timeout_ms.map(Duration::from_millis),
            Work::Adaptive { .. } => None,
        }
        .or(self.default_timeout)
    }

    /// Runs admitted work on a decoded pair: the mode pipeline under the deadline, then the summary
    /// and the encoding on the blocking pool. Unmetered: [`Service::call`] records it.
    async fn execute(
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
        let rig = match work.calibration() {
            Some(cal) => {
                let (cx, cy) = cal
                    .for_image(pair.left.width, pair.left.height)
                    .map_err(ServiceError::from)?;
                Some(Rig { cal, cx, cy })
            }
            None => None,
        };
        // everything the request's stages hold and cost is at the size they run at (`padded`: the
        // network input at the factor the plan runs at)
        let Planned {
            work: planned,
            upscale,
            padded,
            grant,
            reservation,
        } = self.plan(work, (height, width), upscale, arrived)?;
        let work = &planned;
        // the deadline covers a stream frame's wait for the memory budget as well as the run
        let started = Instant::now();
        let timeout = self.deadline(work);
        let limit = timeout.map(|t| (t, started + t));
        let deadline = limit.map(|(_, at)| at);
        let _memory = match admit {
            Some(a) => within(limit, self.reserve_memory(work, padded, a)).await??,
            None => None,
        };
        let Pair {
            left,
            right,
            decode,
        } = pair;
        let run = async {
            match work {
                Work::Depth(r) => {
                    depth::estimate(&self.engine, r, &left, &right, deadline, upscale)
                        .await
                        .map(|result| (result, None))
                }
                Work::Adaptive { plan, .. } => {
                    depth::estimate_adaptive(&self.engine, plan, &left, &right, deadline)
                        .await
                        .map(|f| (f.result, Some(f.fence_confidence)))
                }
            }
        };
        let (result, fence) =
            within(limit, run)
                .await?
                .map_err(|e| match ServiceError::from(e) {
                    ServiceError::Timeout(_) => ServiceError::Timeout(timeout.unwrap_or_default()),
                    other => other,
                })?;
        drop(right);
        if upscale > 1 {
            self.metrics.upscaled(work.mode_label(), upscale);
        }
        let (encoding, cdf) = match work {
            Work::Depth(r) => (
                r.encoding,
                (r.mode() != Mode::Binary).then(|| r.cdf.as_str().to_string()),
            ),
            Work::Adaptive { .. } => (Encoding::Disparity16, None),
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
        let encoding = (output == Output::Encoded).then_some(encoding);
        let t_enc = Instant::now();
        let model = self.summary.name.clone();
        let max_disp = self.summary.max_disparity_px;
        let timings = stage_timings(decode, &result);
        let (result, mut summary, encoded, cloud) = tokio::task::spawn_blocking(move || {
            let mut summary =
                render::summarize(&result, &model, calibration, rig.as_ref(), timings);
            summary.cdf = cdf;
            let colours =
                matches!(encoding, Some(Encoding::FenceOverlay | Encoding::Ply)) || want_cloud;
            let rgb8 = if colours { left.to_rgb8() } else { Vec::new() };
            // JSON is serialised below, once the timings are final
            let encoded = encoding
                .filter(|e| *e != Encoding::Json)
                .map(|e| render::render(&result, e, &rgb8, max_disp, &summary, metric.as_ref()));
            let cloud = metric
                .filter(|_| want_cloud)
                .map(|m| render::point_cloud(&result, &m.rig, &rgb8, m.cloud_max_depth_m));
            (result, summary, encoded, cloud)
        })
        .await
        .map_err(|e| ServiceError::Internal(format!("encoding failed: {e}")))?;
        let mut encoded = encoded.transpose().map_err(ServiceError::Internal)?;
        let encode = t_enc.elapsed();
        let run = started.elapsed();
        let total = decode + run;
        summary.timings.encode_ms = ms(encode);
        summary.timings.total_ms = ms(total);
        // the cost model learns from every answer (own work when it ran alone, else the queue factor)
        self.cost
            .observe(&reservation, padded, work.head(), work.plane_count(), run);
        drop(reservation);
        if let Some(g) = grant {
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
            if g.upscale_asked.is_some_and(|s| s > upscale) {
                self.metrics.budget_lowered_upscale(work.mode_label());
            }
            summary.budget = Some(BudgetReport {
                budget_ms: g.budget_ms,
                predicted_ms: round1(g.predicted_ms),
                queued_ms: round1(g.queued_ms),
                actual_ms: round1(actual_ms),
                planes_asked: g.planes_asked as u32,
                planes_used: planes_used as u32,
                upscale_asked: g.upscale_asked,
                step_px: (work.step_px() > 0).then(|| work.step_px()),
            });
        }
        if encoding == Some(Encoding::Json) {
            encoded = Some(Rendered {
                body: serde_json::to_vec_pretty(&summary).expect("summary serialises"),
                content_type: "application/json",
                color_range: None,
            });
        }
        Ok(Answer {
            ran: planned.clone(),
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

    /// Runs every head at each warm-up size before the server reports ready, with every stage at its
    /// largest batch: the first client does not pay for ONNX Runtime's (or TensorRT's) first-run cost,
    /// and ONNX Runtime's memory arena reaches its working size before ready, so the server's memory
    /// stays flat under load afterwards (the arena grows in doublings, so a first large batch in the
    /// middle of serving would show as a step of hundreds of MB). Outside admission and the request
    /// metrics. With `upscale` (`--warmup-upscale`), a size `upscale=auto` would upsample is warmed
    /// up at that factor too (binary head only).
    pub async fn warm_up(
        &self,
        sizes: &[(u32, u32)],
        upscale: bool,
        batching: &BatchConfig,
    ) -> anyhow::Result<()> {
        let sizes = self.warm_up_sizes(sizes, upscale);
        for &((h, w), upscaled) in &sizes {
            let img = RgbImage {
                width: w,
                height: h,
                pixels: vec![0.5; (w * h * 3) as usize],
            };
            let mut queries = Vec::new();
            if let Some(rules) = self.capabilities.binary {
                // FeatNet's largest batch of pairs, carrying together SegNet's largest batch of planes
                let pairs = batching.featnet_max_batch;
                let planes = batching.segnet_max_batch.div_ceil(pairs) as u32;
                let levels = (planes + 1).clamp(2, rules.max_levels());
                queries.extend((0..pairs).map(|_| DepthParams {
                    mode: Some("quantized".into()),
                    levels: Some(levels),
                    ..Default::default()
                }));
            }
            if let Some(rules) = self.capabilities.continuous.filter(|_| !upscaled) {
                // the smallest legal range: exercises SegNet logits and the continuous head at this size
                queries.extend((0..batching.regnet_max_batch).map(|_| DepthParams {
                    mode: Some("selective".into()),
                    min: Some(0.0),
                    max: Some(rules.range_multiple as f64),
                    ..Default::default()
                }));
            }
            let run = |q: DepthParams| {
                let img = img.clone();
                async move {
                    let work = Work::Depth(self.validate(&q)?);
                    let pair = Pair {
                        left: img.clone(),
                        right: img,
                        decode: Duration::ZERO,
                    };
                    self.execute(&work, pair, Output::Arrays, None, Instant::now())
                        .await
                        .map_err(|e| anyhow::anyhow!("warm-up {h}x{w} {q:?}: {e}"))?;
                    anyhow::Ok(())
                }
            };
            let t = Instant::now();
            let n = queries.len();
            for r in futures::future::join_all(queries.into_iter().map(run)).await {
                r?;
            }
            tracing::info!(size = %format!("{h}x{w}"), requests = n, ms = t.elapsed().as_millis() as u64, "warmed up at the largest batches");
        }
        self.calibrate(&sizes).await
    }

    /// The warm-up sizes, then (marked true) the size `upscale=auto` runs each at, where the bundle's
    /// rule upsamples it and the upsampled pair fits the input limits: a pair upsampled S
    /// times has the same network inputs as a request at that factor, so the first such request pays
    /// no first-run cost and the latency budget knows its cost.
    fn warm_up_sizes(&self, sizes: &[(u32, u32)], upscale: bool) -> Vec<((u32, u32), bool)> {
        let mut out: Vec<((u32, u32), bool)> = sizes.iter().map(|&s| (s, false)).collect();
        let rule = self.capabilities.upscale;
        let Some(rule) = rule.filter(|_| upscale && self.capabilities.binary.is_some()) else {
            return out;
        };
        for &(h, w) in sizes {
            let s = rule.auto_factor(h, w);
            let up = (h * s, w * s);
            if s > 1
                && self.size_limit.check("--warmup", up.1, up.0).is_ok()
                && !out.iter().any(|(size, _)| *size == up)
            {
                out.push((up, true));
            }
        }
        out
    }

    /// Seeds the latency budget's cost model: after the warm-up's one-off costs are forgotten, each
    /// head runs alone at two plane counts at each warm-up size (the batched warm-up paid the first-run
    /// costs); at an upsampled size (marked true), the binary head only.
    async fn calibrate(&self, sizes: &[((u32, u32), bool)]) -> anyhow::Result<()> {
        self.cost.forget();
        let mut queries = Vec::new();
        if let Some(rules) = self.capabilities.binary {
            queries.push(DepthParams {
                mode: Some("binary".into()),
                disparity: Some(rules.max_disparity as f64 / 2.0),
                ..Default::default()
            });
            queries.push(DepthParams {
                mode: Some("quantized".into()),
                levels: Some(5.min(rules.max_levels())),
                ..Default::default()
            });
        }
        let binary = queries.len();
        if let Some(rules) = self.capabilities.continuous {
            for span in [rules.range_multiple, 8 * rules.plane_step] {
                queries.push(DepthParams {
                    mode: Some("selective".into()),
                    min: Some(0.0),
                    max: Some(span.min(rules.max_disparity) as f64),
                    ..Default::default()
                });
            }
        }
        for &((h, w), upscaled) in sizes {
            let t = Instant::now();
            let img = RgbImage {
                width: w,
                height: h,
                pixels: vec![0.5; (w * h * 3) as usize],
            };
            let queries = if upscaled {
                &queries[..binary]
            } else {
                &queries[..]
            };
            for q in queries {
                let work = Work::Depth(self.validate(q)?);
                let pair = Pair {
                    left: img.clone(),
                    right: img.clone(),
                    decode: Duration::ZERO,
                };
                self.execute(&work, pair, Output::Arrays, None, Instant::now())
                    .await
                    .map_err(|e| anyhow::anyhow!("calibrating {h}x{w} {q:?}: {e}"))?;
            }
            tracing::info!(size = %format!("{h}x{w}"), ms = t.elapsed().as_millis() as u64, "measured the cost model's first points");
        }
        Ok(())
    }

    /// Stops the engine's stages after they have run what is queued (blocking).
    pub fn shutdown(&self) {
        self.engine.shutdown();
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

/// "quantized depth with 3 planes at 384x1248 (padded)", for budget messages.
fn describe(work: &Work, padded: (u32, u32)) -> String {
    let n = work.plane_count();
    let planes = if n == 1 {
        "1 plane".to_string()
    } else {
        format!("{n} planes")
    };
    let step = match work.step_px() {
        0 => String::new(),
        s => format!(" {s} px apart"),
    };
    format!(
        "{} depth with {planes}{step} at {}x{} (padded)",
        work.mode_label(),
        padded.0,
        padded.1
    )
}

pub fn ms(d: Duration) -> f64 {
    (d.as_secs_f64() * 1e6).round() / 1e3
}
