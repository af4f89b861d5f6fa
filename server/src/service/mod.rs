//! The transport-independent service: one request pipeline that HTTP, unary gRPC, stream frames and
//! adaptive frames all go through, and the request guard that owns every request's metrics and its
//! one log line from the moment a transport hands it over to its end. Transports parse their own wire
//! format and translate the answer back; they never record a metric and never decide.
//!
//! A request's way through, file by file:
//! - [`Service::begin`] (here) starts its [`guard`]; the transport reads its body meanwhile and hands
//!   over the [`work`] and a decoder with [`Pending::run`];
//! - [`admission`]: readiness and a slot (`--max-inflight`, or a stream frame slot);
//! - [`execute`]: the decoded pair through the [`plan`] (upscale factor, budget rung), the [`memory`]
//!   budget, the mode pipeline under the deadline, rendering, and what the cost model learns;
//! - [`stream`]: what a stream's frames run (adaptive control included);
//! - [`warmup`] runs every head before readiness; [`summary`] is what `/v1/model` says.

mod admission;
pub mod calibration;
mod execute;
mod guard;
mod memory;
mod plan;
mod stream;
mod summary;
mod warmup;
mod work;

use std::sync::Arc;
use std::time::{Duration, Instant};

use bi3d_api::request::Capabilities;
use bi3d_api::{DepthParams, DepthRequest, DepthSummary, ModelSummary};

use crate::budget::CostModel;
use crate::codec::decode::{RgbImage, SizeLimit};
use crate::codec::rectify::Rectifier;
use crate::depth::adaptive::FenceReport;
use crate::depth::DepthResult;
use crate::engine::Engine;
use crate::error::ServiceError;
use crate::metrics::Metrics;
use crate::render::{self, Rendered, Rig};
use bi3d_api::cameras::StereoCameras;

pub use admission::{Admit, StreamSlot};
pub use stream::StreamFrames;
pub use work::Work;

use admission::Admission;
use guard::RequestGuard;
use memory::{HostBudget, MemoryBudget};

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

/// How the answer leaves the service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Output {
    /// Encoded as the request's format says (adaptive frames: 16-bit PNG disparity).
    Encoded,
    /// Not encoded: the transport sends the arrays itself (gRPC raw arrays).
    Arrays,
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

/// What an adaptive frame saw at its fence plane.
pub struct Fence {
    /// Confidence of "closer than the fence", `[H·W]`.
    pub confidence: Vec<f32>,
    pub report: FenceReport,
}

/// A finished request.
pub struct Answer {
    pub result: DepthResult,
    pub summary: DepthSummary,
    /// The encoded answer (`Output::Encoded`).
    pub encoded: Option<Rendered>,
    /// Adaptive frames: the fence plane's confidence and what the frame saw there.
    pub fence: Option<Fence>,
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
    admission: Admission,
    memory: Option<MemoryBudget>,
    /// The host-memory budget and the peak model it predicts with (always there: with no budget
    /// it still measures, and returns memory after requests).
    host: HostBudget,
    /// The pixel limit on the padded network input (`--max-pixels`, the bundle's padding).
    pub size_limit: SizeLimit,
    pub max_body_bytes: usize,
    default_timeout: Option<Duration>,
    pub summary: ModelSummary,
    /// The bundle's model card (markdown), read at start-up.
    card: Option<Arc<str>>,
    pub capabilities: Capabilities,
    /// The latency budget's cost model (learned from every answered request).
    pub cost: Arc<CostModel>,
    /// Rectifies raw pairs (`rectify=true`), keeping their maps.
    rectifier: Arc<Rectifier>,
    /// Where the cost and host-memory models' first points came from (set by the warm-up).
    calibration: std::sync::OnceLock<String>,
}

/// Admission limits of the service.
#[derive(Debug, Clone)]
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
    /// Bytes the server's resident set may reach (0: no budget), and the rule that set it.
    pub memory_budget: u64,
    pub memory_budget_rule: String,
    /// Bytes the cached rectification maps may hold.
    pub rectify_cache_bytes: usize,
}

/// A request handed over by its transport ([`Service::begin`]): its outcome is recorded once,
/// whatever happens — refused before its body is read, answered, failed, or dropped when the client
/// goes away.
pub struct Pending<'a> {
    service: &'a Service,
    call: Call,
    guard: RequestGuard<'a>,
}

impl Pending<'_> {
    /// The request cannot go on (its parameters or its body were wrong): recorded, and returned for
    /// the transport to answer with.
    pub fn refuse(mut self, e: ServiceError) -> ServiceError {
        self.guard.failed(e)
    }

    /// The request's body has arrived: `work` is what the transport made of it, `decode` turns it into
    /// a pair once admitted (on the blocking pool). A latency budget counts from here.
    pub async fn run<D>(
        mut self,
        work: Result<Work, ServiceError>,
        decode: D,
    ) -> Result<Answer, ServiceError>
    where
        D: FnOnce() -> Result<(RgbImage, RgbImage), ServiceError> + Send + 'static,
    {
        let arrived = Instant::now();
        let service = self.service;
        let work = match work {
            Ok(w) => w,
            Err(e) => return Err(self.guard.failed(e)),
        };
        match service
            .admission
            .admit(self.call.transport, self.call.admit)
            .await
        {
            Ok(slot) => self.guard.slot = Some(slot),
            Err(e) => return Err(self.guard.failed(e)),
        }
        let rectify = work.rectify().map(|cameras| Rectify {
            cameras,
            rectifier: service.rectifier.clone(),
            metrics: service.metrics.clone(),
        });
        let pair = match decode_pair(decode, rectify).await {
            Ok(p) => p,
            Err(e) => return Err(self.guard.failed(e)),
        };
        match service
            .execute(
                &work,
                pair,
                self.call.output,
                Some(self.call.admit),
                arrived,
            )
            .await
        {
            Ok(answer) => {
                self.guard.succeeded(&answer);
                Ok(answer)
            }
            Err(e) => Err(self.guard.failed(e)),
        }
    }
}

/// A raw pair's rectification, as the work asks for it.
struct Rectify {
    cameras: Arc<StereoCameras>,
    rectifier: Arc<Rectifier>,
    metrics: Arc<Metrics>,
}

/// Decodes a pair on the blocking pool (image decoding is CPU work), rectifies it when asked, and
/// times both (the decode stage).
async fn decode_pair<F>(decode: F, rectify: Option<Rectify>) -> Result<Pair, ServiceError>
where
    F: FnOnce() -> Result<(RgbImage, RgbImage), ServiceError> + Send + 'static,
{
    let t = Instant::now();
    let (left, right) = tokio::task::spawn_blocking(move || {
        let (left, right) = decode()?;
        let Some(r) = rectify else {
            return Ok((left, right));
        };
        let (left, right, built) = r.rectifier.rectify(&r.cameras, left, right)?;
        r.metrics.rectified(built, r.rectifier.state().bytes);
        Ok::<_, ServiceError>((left, right))
    })
    .await
    .map_err(|e| ServiceError::Internal(format!("decoding failed: {e}")))??;
    Ok(Pair {
        left,
        right,
        decode: t.elapsed(),
    })
}

impl Service {
    pub fn new(engine: Arc<Engine>, metrics: Arc<Metrics>, limits: ServiceLimits) -> Service {
        let capabilities = engine.bundle.capabilities();
        if let Some(rule) = &capabilities.upscale {
            metrics.upscale_factors(rule.max_factor);
        }
        let pad = &engine.bundle.manifest.input.pad;
        let size_limit = SizeLimit {
            max_pixels: limits.max_pixels,
            multiple: pad.multiple,
            min_height: pad.min_height,
            min_width: pad.min_width,
            max_input: limits.max_input,
        };
        let card: Option<Arc<str>> = std::fs::read_to_string(engine.bundle.dir.join(summary::CARD))
            .ok()
            .map(Arc::from);
        let summary = summary::model_summary(&engine, &capabilities, &limits, card.is_some());
        let reserved = metrics.device_memory(limits.device_memory_budget);
        let (host_reserved, host_refusals) = metrics.host_memory(limits.memory_budget);
        Service {
            admission: Admission::new(
                limits.max_inflight,
                limits.stream_frame_slots,
                limits.max_streams,
                engine.admitted.clone(),
                metrics.clone(),
            ),
            memory: MemoryBudget::new(limits.device_memory_budget, reserved),
            host: HostBudget::new(
                engine.clone(),
                limits.memory_budget,
                limits.memory_budget_rule.clone(),
                host_reserved,
                host_refusals,
            ),
            engine,
            metrics,
            size_limit,
            max_body_bytes: limits.max_body_bytes,
            default_timeout: (limits.default_timeout_ms > 0)
                .then(|| Duration::from_millis(limits.default_timeout_ms)),
            summary,
            card,
            capabilities,
            cost: Arc::new(CostModel::default()),
            rectifier: Arc::new(Rectifier::new(limits.rectify_cache_bytes)),
            calibration: std::sync::OnceLock::new(),
        }
    }

    /// A transport hands a request over: from here on its outcome is recorded once (`mode` labels
    /// its metrics). Its body may still be on its way: the transport reads it, then calls
    /// [`Pending::run`] (or [`Pending::refuse`]); a slow upload holds a connection, not a slot.
    pub fn begin(&self, call: Call, mode: &'static str) -> Pending<'_> {
        Pending {
            service: self,
            call,
            guard: RequestGuard::new(&self.metrics, call.transport, mode),
        }
    }

    /// The served bundle's model card (markdown), if it has one.
    pub fn model_card(&self) -> Option<Arc<str>> {
        self.card.clone()
    }

    /// The model summary of `/v1/model` and `GetModel`, with the cost model and the host-memory
    /// model as learned so far.
    pub fn model_summary(&self) -> ModelSummary {
        let mut limits = self.summary.limits.clone();
        limits.memory_idle_bytes = self.host.idle_bytes();
        limits.memory_reserved_bytes = self.host.reserved_bytes();
        ModelSummary {
            limits,
            memory_model: self.host.model.snapshot(),
            cost_model: self.cost.snapshot(),
            queue_factor: (self.cost.queue_factor() * 1e3).round() / 1e3,
            budget_margin: (self.cost.margin() * 1e3).round() / 1e3,
            calibration: self.calibration.get().cloned().unwrap_or_default(),
            ..self.summary.clone()
        }
    }

    /// The served bundle (manifest, graphs, padding rules).
    pub fn bundle(&self) -> &crate::engine::Bundle {
        &self.engine.bundle
    }

    /// The engine the requests run on (benchmarks measure its machine's peaks through it).
    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    pub fn is_ready(&self) -> bool {
        self.admission.is_ready()
    }

    pub fn set_ready(&self, ready: bool) {
        self.admission.set_ready(ready);
    }

    /// A place for one stream among `--max-streams` (see [`StreamSlot`]).
    pub fn open_stream(&self) -> Result<StreamSlot, ServiceError> {
        self.admission.open_stream()
    }

    /// Checks a request's parameters against the model.
    pub fn validate(&self, params: &DepthParams) -> Result<Arc<DepthRequest>, ServiceError> {
        Ok(Arc::new(params.validate(&self.capabilities)?))
    }

    /// Stops the engine's stages after they have run what is queued (blocking).
    pub fn shutdown(&self) {
        self.engine.shutdown();
    }
}

pub fn ms(d: Duration) -> f64 {
    (d.as_secs_f64() * 1e6).round() / 1e3
}
