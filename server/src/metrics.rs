//! Prometheus metrics: every name is a constant here, described once at start-up, and recorded
//! through one method per event. Histograms use one bucket layout that resolves both a GPU
//! (sub-millisecond per plane) and a CPU (tens to thousands of milliseconds).

use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::registry::{Registry, Unit};

/// Metric names (without the `_total` / unit suffixes the encoder appends).
pub mod names {
    pub const REQUESTS: &str = "bi3d_requests";
    pub const REQUEST_FAILURES: &str = "bi3d_request_failures";
    pub const REQUEST_DURATION: &str = "bi3d_request_duration";
    pub const REQUEST_STAGE_DURATION: &str = "bi3d_request_stage_duration";
    pub const PLANE_LATENCY: &str = "bi3d_plane_latency";
    pub const PLANE_COMPUTE: &str = "bi3d_plane_compute";
    pub const PLANES: &str = "bi3d_planes";
    pub const QUEUE_WAIT: &str = "bi3d_queue_wait";
    pub const STAGE_COMPUTE: &str = "bi3d_stage_compute";
    pub const BATCH_SIZE: &str = "bi3d_batch_size";
    pub const DROPPED_JOBS: &str = "bi3d_dropped_jobs";
    pub const QUEUE_DEPTH: &str = "bi3d_queue_depth";
    pub const INFLIGHT: &str = "bi3d_inflight_requests";
    pub const SESSIONS_BUSY: &str = "bi3d_sessions_busy";
    pub const READY: &str = "bi3d_ready";
    pub const MODEL_INFO: &str = "bi3d_model_info";
    pub const OPEN_STREAMS: &str = "bi3d_grpc_open_streams";
    pub const DEVICE_MEMORY_RESERVED: &str = "bi3d_device_memory_reserved";
    pub const DEVICE_MEMORY_BUDGET: &str = "bi3d_device_memory_budget";
    pub const STREAM_FRAMES: &str = "bi3d_grpc_stream_frames";
    pub const STREAM_DROPPED_FRAMES: &str = "bi3d_grpc_stream_dropped_frames";
    pub const ADAPTIVE_EXTENSIONS: &str = "bi3d_adaptive_range_extensions";
    pub const BUDGET_ERROR: &str = "bi3d_budget_error";
    pub const BUDGET_REQUESTS: &str = "bi3d_budget_requests";
    pub const BUDGET_PLANES_ASKED: &str = "bi3d_budget_planes_asked";
    pub const BUDGET_PLANES_GRANTED: &str = "bi3d_budget_planes_granted";
    pub const BUDGET_REJECTIONS: &str = "bi3d_budget_rejections";
    pub const BUDGET_OVERRUNS: &str = "bi3d_budget_overruns";
    pub const BUDGET_UPSCALE_LOWERED: &str = "bi3d_budget_upscale_lowered";
    pub const UPSCALED: &str = "bi3d_upscaled_requests";
    pub const OPEN_CONNECTIONS: &str = "bi3d_open_connections";
    pub const CONNECTION_TIMEOUTS: &str = "bi3d_connection_timeouts";
    pub const HOST_MEMORY_BUDGET: &str = "bi3d_host_memory_budget";
    pub const HOST_MEMORY_RESERVED: &str = "bi3d_host_memory_reserved";
    pub const HOST_MEMORY_REFUSALS: &str = "bi3d_host_memory_refusals";
    pub const RECTIFIED_PAIRS: &str = "bi3d_rectified_pairs";
    pub const RECTIFY_MAPS_BUILT: &str = "bi3d_rectify_maps_built";
    pub const RECTIFY_CACHE: &str = "bi3d_rectify_cache";

    /// The series names as they appear on /metrics (with suffixes), for dashboards, alerts and tests.
    pub const EXPORTED: &[&str] = &[
        "bi3d_requests_total",
        "bi3d_request_failures_total",
        "bi3d_request_duration_seconds",
        "bi3d_request_stage_duration_seconds",
        "bi3d_plane_latency_seconds",
        "bi3d_plane_compute_seconds",
        "bi3d_planes_total",
        "bi3d_queue_wait_seconds",
        "bi3d_stage_compute_seconds",
        "bi3d_batch_size",
        "bi3d_dropped_jobs_total",
        "bi3d_queue_depth",
        "bi3d_inflight_requests",
        "bi3d_sessions_busy",
        "bi3d_ready",
        "bi3d_model_info",
        "bi3d_grpc_open_streams",
        "bi3d_device_memory_reserved_bytes",
        "bi3d_device_memory_budget_bytes",
        "bi3d_grpc_stream_frames",
        "bi3d_grpc_stream_dropped_frames_total",
        "bi3d_adaptive_range_extensions_total",
        "bi3d_budget_error_seconds",
        "bi3d_budget_requests_total",
        "bi3d_budget_planes_asked_total",
        "bi3d_budget_planes_granted_total",
        "bi3d_budget_rejections_total",
        "bi3d_budget_overruns_total",
        "bi3d_budget_upscale_lowered_total",
        "bi3d_upscaled_requests_total",
        "bi3d_open_connections",
        "bi3d_connection_timeouts_total",
        "bi3d_host_memory_budget_bytes",
        "bi3d_host_memory_reserved_bytes",
        "bi3d_host_memory_refusals_total",
        "bi3d_rectified_pairs_total",
        "bi3d_rectify_maps_built_total",
        "bi3d_rectify_cache_bytes",
    ];
}

/// Label values, bounded so that the series count stays bounded.
pub const TRANSPORTS: [&str; 2] = ["http", "grpc"];
pub const MODES: [&str; 6] = [
    "binary",
    "quantized",
    "selective",
    "full",
    "adaptive",
    "unknown",
];
/// The modes that run on the binary head, the only ones `upscale=` applies to.
pub const UPSCALE_MODES: [&str; 2] = ["binary", "quantized"];
pub const STAGES: [&str; 3] = ["featnet", "segnet", "regnet"];
/// The parts of a request's time (`bi3d_request_stage_duration_seconds{stage}`).
pub const REQUEST_STAGES: [&str; 5] = ["decode", "featnet", "planes", "head", "encode"];
/// The listeners (`listener` label of the connection metrics).
pub const LISTENERS: [&str; 2] = ["http", "grpc"];
/// Why a connection was closed before it was useful, in the order of `net::Expiry`.
pub const CONNECTION_TIMEOUTS: [&str; 3] = ["handshake", "header", "idle"];
/// Why the host-memory budget refused a request: its predicted peak alone is over what the budget
/// leaves for requests (413), or requests in flight hold too much of it now (429).
pub const HOST_MEMORY_REFUSALS: [&str; 2] = ["over_budget", "held"];
pub const FAILURE_REASONS: [&str; 8] = [
    "bad_request",
    "budget_too_small",
    "too_large",
    "overloaded",
    "timeout",
    "cancelled",
    "unavailable",
    "internal",
];

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ModeLabels {
    pub mode: &'static str,
    pub transport: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct FailureLabels {
    pub mode: &'static str,
    pub transport: &'static str,
    pub reason: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct StageLabels {
    pub stage: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct DropLabels {
    pub stage: &'static str,
    pub reason: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ListenerLabels {
    pub listener: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct TimeoutLabels {
    pub listener: &'static str,
    pub reason: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ReasonLabels {
    pub reason: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct TransportLabels {
    pub transport: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ModelLabels {
    pub model: String,
    pub execution_provider: String,
    pub precision: String,
    pub version: String,
    pub onnxruntime: String,
}

fn latency_buckets() -> Histogram {
    // 50 µs .. ~105 s
    Histogram::new(exponential_buckets(0.00005, 2.0, 22))
}

/// Actual minus predicted completion, seconds: negative when the answer came early.
fn error_buckets() -> Histogram {
    let pos = [0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0];
    let mut b: Vec<f64> = pos.iter().rev().map(|v| -v).collect();
    b.push(0.0);
    b.extend(pos);
    Histogram::new(b)
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct BudgetLabels {
    pub mode: &'static str,
}

/// `factor` is bounded by the bundle's `max_factor` (at most 8).
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct UpscaleLabels {
    pub mode: &'static str,
    pub factor: u32,
}

fn batch_buckets() -> Histogram {
    Histogram::new([
        1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0, 48.0, 64.0, 128.0,
    ])
}

fn frame_buckets() -> Histogram {
    Histogram::new(exponential_buckets(1.0, 4.0, 10))
}

type HistFamily<L> = Family<L, Histogram, fn() -> Histogram>;

pub struct Metrics {
    registry: Registry,
    requests: Family<ModeLabels, Counter>,
    failures: Family<FailureLabels, Counter>,
    request_duration: HistFamily<ModeLabels>,
    request_stage: HistFamily<StageLabels>,
    plane_latency: HistFamily<ModeLabels>,
    plane_compute: HistFamily<StageLabels>,
    planes: Family<StageLabels, Counter>,
    queue_wait: HistFamily<StageLabels>,
    stage_compute: HistFamily<StageLabels>,
    batch_size: HistFamily<StageLabels>,
    dropped: Family<DropLabels, Counter>,
    queue_depth: Family<StageLabels, Gauge>,
    inflight: Family<TransportLabels, Gauge>,
    sessions_busy: Family<StageLabels, Gauge>,
    ready: Gauge,
    model_info: Family<ModelLabels, Gauge>,
    open_streams: Gauge,
    device_reserved: Gauge,
    device_budget: Gauge,
    stream_frames: Histogram,
    stream_dropped: Counter,
    adaptive_extensions: Counter,
    budget_error: HistFamily<BudgetLabels>,
    budget_requests: Family<BudgetLabels, Counter>,
    budget_asked: Family<BudgetLabels, Counter>,
    budget_granted: Family<BudgetLabels, Counter>,
    budget_rejections: Family<BudgetLabels, Counter>,
    budget_overruns: Family<BudgetLabels, Counter>,
    budget_upscale_lowered: Family<BudgetLabels, Counter>,
    upscaled: Family<UpscaleLabels, Counter>,
    open_connections: Family<ListenerLabels, Gauge>,
    connection_timeouts: Family<TimeoutLabels, Counter>,
    host_budget: Gauge,
    host_reserved: Gauge,
    host_refusals: Family<ReasonLabels, Counter>,
    rectified: Counter,
    rectify_built: Counter,
    rectify_cache: Gauge,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    pub fn new() -> Metrics {
        use names::*;
        let mut r = Registry::default();
        let m = Metrics {
            requests: Family::default(),
            failures: Family::default(),
            request_duration: Family::new_with_constructor(latency_buckets),
            request_stage: Family::new_with_constructor(latency_buckets),
            plane_latency: Family::new_with_constructor(latency_buckets),
            plane_compute: Family::new_with_constructor(latency_buckets),
            planes: Family::default(),
            queue_wait: Family::new_with_constructor(latency_buckets),
            stage_compute: Family::new_with_constructor(latency_buckets),
            batch_size: Family::new_with_constructor(batch_buckets),
            dropped: Family::default(),
            queue_depth: Family::default(),
            inflight: Family::default(),
            sessions_busy: Family::default(),
            ready: Gauge::default(),
            model_info: Family::default(),
            open_streams: Gauge::default(),
            device_reserved: Gauge::default(),
            device_budget: Gauge::default(),
            stream_frames: frame_buckets(),
            stream_dropped: Counter::default(),
            adaptive_extensions: Counter::default(),
            budget_error: Family::new_with_constructor(error_buckets),
            budget_requests: Family::default(),
            budget_asked: Family::default(),
            budget_granted: Family::default(),
            budget_rejections: Family::default(),
            budget_overruns: Family::default(),
            budget_upscale_lowered: Family::default(),
            upscaled: Family::default(),
            open_connections: Family::default(),
            connection_timeouts: Family::default(),
            host_budget: Gauge::default(),
            host_reserved: Gauge::default(),
            host_refusals: Family::default(),
            rectified: Counter::default(),
            rectify_built: Counter::default(),
            rectify_cache: Gauge::default(),
            registry: Registry::default(),
        };
        r.register(
            REQUESTS,
            "Depth requests answered, by mode and transport",
            m.requests.clone(),
        );
        r.register(
            REQUEST_FAILURES,
            "Depth requests that failed, by reason",
            m.failures.clone(),
        );
        r.register_with_unit(
            REQUEST_DURATION,
            "End-to-end request latency (decode to encode), by mode and transport",
            Unit::Seconds,
            m.request_duration.clone(),
        );
        r.register_with_unit(
            REQUEST_STAGE_DURATION,
            "Per-request time in each stage (decode, featnet, planes, head, encode), queue waits included",
            Unit::Seconds,
            m.request_stage.clone(),
        );
        r.register_with_unit(
            PLANE_LATENCY,
            "Per-plane latency as the client sees it: a request's plane phase divided by its planes",
            Unit::Seconds,
            m.plane_latency.clone(),
        );
        r.register_with_unit(
            PLANE_COMPUTE,
            "Per-plane compute: a SegNet(+SegRefine) batch's run time divided over its planes",
            Unit::Seconds,
            m.plane_compute.clone(),
        );
        r.register(
            PLANES,
            "Planes run through SegNet, by stage",
            m.planes.clone(),
        );
        r.register_with_unit(
            QUEUE_WAIT,
            "Time a job waited in a stage queue",
            Unit::Seconds,
            m.queue_wait.clone(),
        );
        r.register_with_unit(
            STAGE_COMPUTE,
            "Run time of one batch of a stage",
            Unit::Seconds,
            m.stage_compute.clone(),
        );
        r.register(
            BATCH_SIZE,
            "Batch size per stage run (image pairs for featnet, planes for segnet, requests for regnet)",
            m.batch_size.clone(),
        );
        r.register(
            DROPPED_JOBS,
            "Jobs taken out of a queue without running (client gone, deadline passed, shutdown)",
            m.dropped.clone(),
        );
        r.register(
            QUEUE_DEPTH,
            "Work waiting in each stage queue (its batch unit)",
            m.queue_depth.clone(),
        );
        r.register(
            INFLIGHT,
            "Requests (and stream frames) admitted and not yet answered",
            m.inflight.clone(),
        );
        r.register(
            SESSIONS_BUSY,
            "ONNX Runtime sessions running a batch now, per stage",
            m.sessions_busy.clone(),
        );
        r.register(
            READY,
            "1 when the model is loaded and warmed up and the server takes requests",
            m.ready.clone(),
        );
        r.register(
            MODEL_INFO,
            "The model served and how (value is always 1)",
            m.model_info.clone(),
        );
        r.register_with_unit(
            DEVICE_MEMORY_RESERVED,
            "Stage tensors reserved by requests in flight against --device-memory-budget-mb",
            Unit::Bytes,
            m.device_reserved.clone(),
        );
        r.register_with_unit(
            DEVICE_MEMORY_BUDGET,
            "The stage-tensor memory budget requests are admitted against (0: none)",
            Unit::Bytes,
            m.device_budget.clone(),
        );
        r.register(
            OPEN_STREAMS,
            "Open gRPC StreamEstimate streams",
            m.open_streams.clone(),
        );
        r.register(
            STREAM_FRAMES,
            "Frames answered per gRPC stream, observed when the stream ends",
            m.stream_frames.clone(),
        );
        r.register(
            STREAM_DROPPED_FRAMES,
            "Frames dropped by the latest-frame overflow policy",
            m.stream_dropped.clone(),
        );
        r.register(
            ADAPTIVE_EXTENSIONS,
            "Adaptive streams that extended their range because something crossed the fence",
            m.adaptive_extensions.clone(),
        );
        r.register_with_unit(
            BUDGET_ERROR,
            "Requests with a latency budget: actual minus predicted completion (negative: early)",
            Unit::Seconds,
            m.budget_error.clone(),
        );
        r.register(
            BUDGET_REQUESTS,
            "Requests with a latency budget that were answered",
            m.budget_requests.clone(),
        );
        r.register(
            BUDGET_PLANES_ASKED,
            "Planes that answered requests with a budget asked for",
            m.budget_asked.clone(),
        );
        r.register(
            BUDGET_PLANES_GRANTED,
            "Planes that answered requests with a budget ran",
            m.budget_granted.clone(),
        );
        r.register(
            BUDGET_REJECTIONS,
            "Requests refused because not even their cheapest plan was predicted to fit the budget",
            m.budget_rejections.clone(),
        );
        r.register(
            BUDGET_OVERRUNS,
            "Requests with a budget answered later than the budget",
            m.budget_overruns.clone(),
        );
        r.register(
            BUDGET_UPSCALE_LOWERED,
            "Binary and quantized requests with a budget that ran at a smaller factor than upscale=auto chose",
            m.budget_upscale_lowered.clone(),
        );
        r.register(
            UPSCALED,
            "Binary and quantized requests answered on their pair upsampled (upscale=), by factor",
            m.upscaled.clone(),
        );
        r.register(
            OPEN_CONNECTIONS,
            "Open connections per listener (each holds one of --max-connections)",
            m.open_connections.clone(),
        );
        r.register(
            CONNECTION_TIMEOUTS,
            "Connections closed before they were useful: nothing sent (handshake), no request (header), none since the last answer (idle)",
            m.connection_timeouts.clone(),
        );
        r.register(
            RECTIFIED_PAIRS,
            "Raw pairs rectified with their cameras' calibration (rectify=true)",
            m.rectified.clone(),
        );
        r.register(
            RECTIFY_MAPS_BUILT,
            "Rectification map pairs built (a calibration and size not in the cache)",
            m.rectify_built.clone(),
        );
        r.register_with_unit(
            RECTIFY_CACHE,
            "Memory the cached rectification maps hold (--rectify-cache-mb at most)",
            Unit::Bytes,
            m.rectify_cache.clone(),
        );
        r.register_with_unit(
            HOST_MEMORY_BUDGET,
            "The host-memory budget (--memory-budget-mb or its default): what the resident set may reach (0: none)",
            Unit::Bytes,
            m.host_budget.clone(),
        );
        r.register_with_unit(
            HOST_MEMORY_RESERVED,
            "Predicted peak host memory reserved by requests in flight against the host-memory budget",
            Unit::Bytes,
            m.host_reserved.clone(),
        );
        r.register(
            HOST_MEMORY_REFUSALS,
            "Requests the host-memory budget refused: over_budget (could never fit, 413), held (others hold it, 429)",
            m.host_refusals.clone(),
        );
        let m = Metrics { registry: r, ..m };
        for reason in crate::metrics::HOST_MEMORY_REFUSALS {
            let _ = m.host_refusals.get_or_create(&ReasonLabels { reason });
        }
        // Series that alerts, dashboards and the autoscaler read exist from the start at 0, so rate()
        // and ratios work before the first event and an idle pod reports 0 in flight, not nothing.
        for transport in TRANSPORTS {
            m.inflight
                .get_or_create(&TransportLabels { transport })
                .set(0);
            for mode in MODES {
                let _ = m.requests.get_or_create(&ModeLabels { mode, transport });
                let _ = m
                    .request_duration
                    .get_or_create(&ModeLabels { mode, transport });
                let _ = m
                    .plane_latency
                    .get_or_create(&ModeLabels { mode, transport });
                for reason in FAILURE_REASONS {
                    let _ = m.failures.get_or_create(&FailureLabels {
                        mode,
                        transport,
                        reason,
                    });
                }
            }
        }
        for stage in REQUEST_STAGES {
            let _ = m.request_stage.get_or_create(&StageLabels { stage });
        }
        for listener in LISTENERS {
            let _ = m.connections(listener);
        }
        for mode in &MODES[..5] {
            let l = BudgetLabels { mode };
            let _ = m.budget_error.get_or_create(&l);
            let _ = m.budget_requests.get_or_create(&l);
            let _ = m.budget_asked.get_or_create(&l);
            let _ = m.budget_granted.get_or_create(&l);
            let _ = m.budget_rejections.get_or_create(&l);
            let _ = m.budget_overruns.get_or_create(&l);
        }
        for mode in UPSCALE_MODES {
            let _ = m
                .budget_upscale_lowered
                .get_or_create(&BudgetLabels { mode });
        }
        for stage in STAGES {
            for reason in ["abandoned", "deadline"] {
                let _ = m.dropped.get_or_create(&DropLabels { stage, reason });
            }
        }
        m
    }

    /// Prometheus text exposition format 0.0.4.
    pub fn encode(&self) -> String {
        let mut s = String::new();
        prometheus_client::encoding::prometheus_text::encode(&mut s, &self.registry)
            .expect("writing to a String cannot fail");
        s
    }

    pub fn model_info(&self, model: &str, provider: &str, precision: &str, onnxruntime: &str) {
        self.model_info
            .get_or_create(&ModelLabels {
                model: model.to_string(),
                execution_provider: provider.to_string(),
                precision: precision.to_string(),
                version: env!("CARGO_PKG_VERSION").to_string(),
                onnxruntime: onnxruntime.to_string(),
            })
            .set(1);
    }

    pub fn set_ready(&self, ready: bool) {
        self.ready.set(ready as i64);
    }

    pub fn request_done(
        &self,
        mode: &'static str,
        transport: &'static str,
        seconds: f64,
        planes: usize,
        planes_seconds: f64,
    ) {
        let l = ModeLabels { mode, transport };
        self.requests.get_or_create(&l).inc();
        self.request_duration.get_or_create(&l).observe(seconds);
        if planes > 0 {
            let per = planes_seconds / planes as f64;
            let h = self.plane_latency.get_or_create(&l);
            for _ in 0..planes {
                h.observe(per);
            }
        }
    }

    pub fn request_stage(&self, stage: &'static str, d: Duration) {
        self.request_stage
            .get_or_create(&StageLabels { stage })
            .observe(d.as_secs_f64());
    }

    pub fn request_failed(
        &self,
        mode: &'static str,
        transport: &'static str,
        reason: &'static str,
    ) {
        self.failures
            .get_or_create(&FailureLabels {
                mode,
                transport,
                reason,
            })
            .inc();
    }

    /// The in-flight gauge of a transport (inc on admission, dec when answered).
    pub fn inflight(&self, transport: &'static str) -> Gauge {
        self.inflight
            .get_or_create_owned(&TransportLabels { transport })
    }

    pub fn queue_wait(&self, stage: &'static str, d: Duration) {
        self.queue_wait
            .get_or_create(&StageLabels { stage })
            .observe(d.as_secs_f64());
    }

    pub fn batch_run(&self, stage: &'static str, size: usize, d: Duration, planes: usize) {
        let l = StageLabels { stage };
        self.batch_size.get_or_create(&l).observe(size as f64);
        self.stage_compute
            .get_or_create(&l)
            .observe(d.as_secs_f64());
        if planes > 0 {
            self.planes.get_or_create(&l).inc_by(planes as u64);
            let per = d.as_secs_f64() / planes as f64;
            let h = self.plane_compute.get_or_create(&l);
            for _ in 0..planes {
                h.observe(per);
            }
        }
    }

    pub fn dropped(&self, stage: &'static str, reason: &'static str, jobs: u64) {
        self.dropped
            .get_or_create(&DropLabels { stage, reason })
            .inc_by(jobs);
    }

    pub fn queue_depth(&self, stage: &'static str, depth: usize) {
        self.queue_depth
            .get_or_create(&StageLabels { stage })
            .set(depth as i64);
    }

    pub fn sessions_busy(&self, stage: &'static str, delta: i64) {
        self.sessions_busy
            .get_or_create(&StageLabels { stage })
            .inc_by(delta);
    }

    /// The stage-tensor memory budget and a gauge of what requests in flight hold of it.
    pub fn device_memory(&self, budget: u64) -> Gauge {
        self.device_budget.set(budget as i64);
        self.device_reserved.clone()
    }

    /// The host-memory budget, the gauge of what requests in flight reserve of it and the refusal
    /// counters (`HOST_MEMORY_REFUSALS` order).
    pub fn host_memory(&self, budget: u64) -> (Gauge, [Counter; 2]) {
        self.host_budget.set(budget as i64);
        let refusals = HOST_MEMORY_REFUSALS.map(|reason| {
            self.host_refusals
                .get_or_create_owned(&ReasonLabels { reason })
        });
        (self.host_reserved.clone(), refusals)
    }

    /// A pair was rectified: its maps built (or taken from the cache, which now holds `cache_bytes`).
    pub fn rectified(&self, built: bool, cache_bytes: usize) {
        self.rectified.inc();
        if built {
            self.rectify_built.inc();
        }
        self.rectify_cache.set(cache_bytes as i64);
    }

    /// A listener's open-connections gauge and its timeout counters (`net::Expiry` order).
    pub fn connections(&self, listener: &'static str) -> (Gauge, [Counter; 3]) {
        let open = self
            .open_connections
            .get_or_create_owned(&ListenerLabels { listener });
        let timeouts = CONNECTION_TIMEOUTS.map(|reason| {
            self.connection_timeouts
                .get_or_create_owned(&TimeoutLabels { listener, reason })
        });
        (open, timeouts)
    }

    pub fn stream_opened(&self) {
        self.open_streams.inc();
    }

    pub fn stream_closed(&self, frames: u64) {
        self.open_streams.dec();
        self.stream_frames.observe(frames as f64);
    }

    pub fn stream_dropped(&self, frames: u64) {
        self.stream_dropped.inc_by(frames);
    }

    pub fn adaptive_extended(&self) {
        self.adaptive_extensions.inc();
    }

    /// A request with a budget was answered: its prediction against the time it took, in seconds.
    pub fn budget_answered(
        &self,
        mode: &'static str,
        asked: usize,
        granted: usize,
        predicted: f64,
        actual: f64,
        budget: f64,
    ) {
        let l = BudgetLabels { mode };
        self.budget_requests.get_or_create(&l).inc();
        self.budget_asked.get_or_create(&l).inc_by(asked as u64);
        self.budget_granted.get_or_create(&l).inc_by(granted as u64);
        self.budget_error
            .get_or_create(&l)
            .observe(actual - predicted);
        if actual > budget {
            self.budget_overruns.get_or_create(&l).inc();
        }
    }

    /// A budget ran a request at a smaller factor than `upscale=auto` chose for it.
    pub fn budget_lowered_upscale(&self, mode: &'static str) {
        self.budget_upscale_lowered
            .get_or_create(&BudgetLabels { mode })
            .inc();
    }

    pub fn budget_rejected(&self, mode: &'static str) {
        self.budget_rejections
            .get_or_create(&BudgetLabels { mode })
            .inc();
    }

    /// The upscale series at 0 for every factor the model allows (binary and quantized), so that
    /// rate() works before the first upsampled request.
    pub fn upscale_factors(&self, max_factor: u32) {
        for mode in UPSCALE_MODES {
            for factor in 2..=max_factor {
                self.upscaled
                    .get_or_create(&UpscaleLabels { mode, factor })
                    .inc_by(0);
            }
        }
    }

    /// A request answered on its pair upsampled `factor` (> 1) times.
    pub fn upscaled(&self, mode: &'static str, factor: u32) {
        self.upscaled
            .get_or_create(&UpscaleLabels { mode, factor })
            .inc();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exported_names_match_what_is_encoded() {
        let m = Metrics::new();
        m.model_info("m", "cpu", "f32", "1.31.1");
        m.request_done("binary", "http", 0.01, 1, 0.005);
        m.request_failed("binary", "http", "bad_request");
        m.request_stage("decode", Duration::from_millis(1));
        m.batch_run("segnet", 3, Duration::from_millis(3), 3);
        m.queue_wait("segnet", Duration::from_millis(1));
        m.dropped("segnet", "abandoned", 1);
        m.queue_depth("segnet", 0);
        m.sessions_busy("segnet", 0);
        let _ = m.inflight("http");
        m.stream_opened();
        m.stream_closed(3);
        m.stream_dropped(1);
        m.adaptive_extended();
        m.budget_answered("quantized", 7, 3, 0.2, 0.25, 0.3);
        m.budget_rejected("binary");
        m.upscaled("binary", 2);
        let text = m.encode();
        assert!(text.contains("bi3d_upscaled_requests_total{mode=\"binary\",factor=\"2\"} 1"));
        for name in names::EXPORTED {
            assert!(
                text.contains(&format!("# TYPE {name} ")),
                "{name} missing from:\n{text}"
            );
        }
        assert!(text.contains("bi3d_plane_compute_seconds_count{stage=\"segnet\"} 3"));
    }
}
