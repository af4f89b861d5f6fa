//! Server configuration: every flag also reads an environment variable (`BI3D_…`), and `--help`,
//! the environment and docs/configuration.md describe the same set (a test checks it).

use std::net::SocketAddr;
use std::path::PathBuf;

use std::time::Duration;

use clap::{Parser, ValueEnum};

use crate::engine::cost::KernelUse;
use crate::engine::profiles::ShapeLimits;
use crate::engine::resident::StageIo;
use crate::engine::runtime::{CpuArena, SessionConfig};
pub use crate::engine::runtime::{CudnnConvSearch, ExecutionProvider, InferencePrecision};
use crate::engine::BatchConfig;
use crate::engine::Bundle;
use crate::memory;
use crate::net::Deadlines;

/// A listener's connection options (`--max-connections`, the deadlines, HTTP/2 keep-alive), the same
/// for the HTTP and the gRPC listener.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionOptions {
    pub max_connections: usize,
    pub deadlines: Deadlines,
    /// HTTP/2 keep-alive pings: the interval (None: off) and how long one may go unanswered.
    pub keepalive: Option<Duration>,
    pub keepalive_timeout: Duration,
}

/// The HTTP listener's options: its connections', and how long a request's headers and body may
/// take (`--header-timeout-s`, `--body-timeout-s`).
#[derive(Debug, Clone, Copy)]
pub struct HttpOptions {
    pub connections: ConnectionOptions,
    pub header_timeout: Duration,
    pub body_timeout: Duration,
}

/// Sizes and counts that must be at least 1: zero is refused on the command line, never clamped.
fn positive() -> clap::builder::RangedU64ValueParser<usize> {
    clap::builder::RangedU64ValueParser::new().range(1..)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines.
    Text,
    /// One JSON object per line, for log collectors.
    Json,
}

#[derive(Debug, Clone, Parser)]
#[command(
    name = "bi3d-server",
    version,
    about = "Bi3D stereo depth over HTTP and gRPC on ONNX Runtime"
)]
pub struct Config {
    /// Address of the HTTP API (POST /depth, /healthz, /readyz, /metrics, /v1/model).
    #[arg(long, env = "BI3D_HTTP_ADDR", default_value = "0.0.0.0:8000")]
    pub http_addr: SocketAddr,

    /// Address of the gRPC API (bi3d.v1.Depth, grpc.health.v1, reflection); "off" disables it.
    #[arg(long, env = "BI3D_GRPC_ADDR", default_value = "0.0.0.0:8001")]
    pub grpc_addr: String,

    /// Model bundle directory (manifest.json + *.onnx). Default: the shipped bundle in models/.
    #[arg(long, env = "BI3D_MODEL")]
    pub model: Option<PathBuf>,

    /// ONNX Runtime shared library. Default: ORT_DYLIB_PATH, then the project's copy: for the
    /// openvino provider libonnxruntime.so.1.24.1 of onnxruntime-openvino (`make ort-openvino`,
    /// .cache/onnxruntime-openvino/, /opt/onnxruntime-openvino/lib), for the others
    /// libonnxruntime.so.1.31.1 (`make ort`, .cache/onnxruntime/, /opt/onnxruntime/lib).
    #[arg(long, env = "BI3D_ORT_LIB")]
    pub ort_lib: Option<PathBuf>,

    /// Execution provider for every graph.
    #[arg(
        long,
        env = "BI3D_EXECUTION_PROVIDER",
        value_enum,
        default_value = "cpu"
    )]
    pub execution_provider: ExecutionProvider,

    /// Precision: auto picks bf16 for OpenVINO on CPUs with AMX / AVX512-BF16 and f32 everywhere
    /// else; bf16 needs --execution-provider openvino; int8 runs the bundle's int8 graphs (OpenVINO
    /// or the CPU provider).
    #[arg(
        long,
        env = "BI3D_INFERENCE_PRECISION",
        value_enum,
        default_value = "auto"
    )]
    pub inference_precision: InferencePrecision,

    /// OpenVINO: inference streams per session (0: OpenVINO's default).
    #[arg(long, env = "BI3D_OPENVINO_STREAMS", default_value_t = 0)]
    pub openvino_streams: u8,

    /// GPU device id for the CUDA and TensorRT providers.
    #[arg(long, env = "BI3D_DEVICE_ID", default_value_t = 0)]
    pub device_id: i32,

    /// With a GPU provider, refuse to start if ONNX Runtime would run any node on the CPU.
    #[arg(long, env = "BI3D_DISALLOW_CPU_FALLBACK", default_value_t = false)]
    pub disallow_cpu_fallback: bool,

    /// TensorRT engine and timing cache directory (mount a volume here so restarts skip engine builds).
    #[arg(
        long,
        env = "BI3D_TRT_CACHE_DIR",
        default_value = "/var/cache/bi3d/tensorrt"
    )]
    pub trt_cache_dir: PathBuf,

    /// TensorRT: build fp16 engines.
    #[arg(long, env = "BI3D_TRT_FP16", default_value_t = true, action = clap::ArgAction::Set)]
    pub trt_fp16: bool,

    /// TensorRT: the largest input (HxW, padded up to the bundle's multiple) its optimisation
    /// profiles cover; larger uploads get 413 image_too_large instead of an engine rebuild.
    #[arg(long, env = "BI3D_TRT_MAX_SIZE", default_value = "1152x1920")]
    pub trt_max_size: String,

    /// TensorRT: a directory of engines built before (by a `--exit-after-warmup` run with the same
    /// image, model, flags and GPU model), copied into --trt-cache-dir at start-up. Only read.
    #[arg(long, env = "BI3D_TRT_CACHE_SEED")]
    pub trt_cache_seed: Option<PathBuf>,

    /// Exit (status 0) once the warm-up has run, without serving: builds the TensorRT engines into
    /// --trt-cache-dir for later pods to seed from.
    #[arg(long, env = "BI3D_EXIT_AFTER_WARMUP", default_value_t = false)]
    pub exit_after_warmup: bool,

    /// CUDA/TensorRT: cuDNN's convolution algorithm search. heuristic: no benchmark on a new
    /// shape's first request (exhaustive pays one per batch, plane count and size).
    #[arg(
        long,
        env = "BI3D_CUDNN_CONV_SEARCH",
        value_enum,
        default_value = "heuristic"
    )]
    pub cudnn_conv_search: CudnnConvSearch,

    /// CUDA/TensorRT: the memory ONNX Runtime's CUDA arena may take per session, MiB (0: no limit).
    #[arg(long, env = "BI3D_GPU_MEM_LIMIT_MB", default_value_t = 0)]
    pub gpu_mem_limit_mb: usize,

    /// Where stage tensors live between stages: `device` keeps features, matching cost, guide and
    /// logits where the provider computed them (IoBinding; uploads from page-locked memory on CUDA)
    /// and copies back only what the answer needs; `host` copies every output back; `auto`: device
    /// on CUDA and TensorRT.
    #[arg(long, env = "BI3D_STAGE_IO", value_enum, default_value = "auto")]
    pub stage_io: StageIo,

    /// Who computes the per-pair matching cost: `kernel`, the server's own (SIMD over feature rows,
    /// on host memory), `graph`, the bundle's `paircost` graph on ONNX Runtime; `auto`: the kernel
    /// where stage tensors stay in host memory and the bundle says what its graph computes, else
    /// the graph (a device-resident run computes it where the features are).
    #[arg(long, env = "BI3D_PAIR_COST", value_enum, default_value = "auto")]
    pub pair_cost: KernelUse,

    /// Who computes the binary head's SegRefine (the logit up-sampled, two 3x3 convolutions with the
    /// left guide, the guided filter): `kernel`, the server's own (rows over threads, the image's
    /// window statistics once per pair, on host memory), `graph`, the bundle's graph on ONNX
    /// Runtime; `auto`: the kernel where stage tensors stay in host memory and the bundle says what
    /// its graph computes, else the graph.
    #[arg(long, env = "BI3D_SEGREFINE", value_enum, default_value = "auto")]
    pub segrefine: KernelUse,

    /// Who builds SegNet's input (the plane-sweep canvas of both views' features and the matching
    /// cues gathered from the pair's cost): `kernel`, the server's own (one pass per row, on host
    /// memory), and the bundle's `segnet_canvas` graph runs the network on it; `graph`, the bundle's
    /// `segnet` graph builds it itself; `auto`: the kernel where stage tensors stay in host memory
    /// and the bundle has a canvas graph, else the graph.
    #[arg(long, env = "BI3D_SEGNET_CANVAS", value_enum, default_value = "auto")]
    pub segnet_canvas: KernelUse,

    /// Threads of ONNX Runtime's intra-op pool, shared by all sessions (0: one per core).
    #[arg(long, env = "BI3D_INTRA_THREADS", default_value_t = 0)]
    pub intra_threads: usize,

    /// Largest image accepted, in pixels (width x height) of each view; larger uploads get 413
    /// before any pixel is decoded.
    #[arg(long, env = "BI3D_MAX_PIXELS", value_parser = clap::value_parser!(u64).range(1..), default_value_t = 4096 * 2160)]
    pub max_pixels: u64,

    /// Memory the rectification maps of recent calibrations may hold, MB (`rectify=true`: each
    /// calibration and size has two maps of 8 bytes a pixel; one larger than this is built for its
    /// pair and not kept).
    #[arg(long, env = "BI3D_RECTIFY_CACHE_MB", default_value_t = 256)]
    pub rectify_cache_mb: usize,

    /// Open connections at most, per listener (HTTP and gRPC); a listener stops accepting while this
    /// many are open.
    #[arg(long, env = "BI3D_MAX_CONNECTIONS", value_parser = positive(), default_value_t = 512)]
    pub max_connections: usize,

    /// Seconds a new connection has to send its first bytes (an HTTP/1.1 request line or the HTTP/2
    /// preface) before it is closed, on both listeners.
    #[arg(long, env = "BI3D_HANDSHAKE_TIMEOUT_S", value_parser = clap::value_parser!(u64).range(1..), default_value_t = 5)]
    pub handshake_timeout_s: u64,

    /// Seconds a client has to send a request's headers before its connection is closed: a new
    /// connection's first request on both listeners, whether it speaks HTTP/1.1 or HTTP/2, and each
    /// later request of an HTTP/1.1 connection (so an idle HTTP/1.1 connection closes after this).
    #[arg(long, env = "BI3D_HEADER_TIMEOUT_S", value_parser = clap::value_parser!(u64).range(1..), default_value_t = 10)]
    pub header_timeout_s: u64,

    /// Seconds a connection may stay open with no request in progress after its last answer, on both
    /// listeners (HTTP/2 keep-alive pings do not count as requests); closing it frees its place
    /// among --max-connections.
    #[arg(long, env = "BI3D_IDLE_TIMEOUT_S", value_parser = clap::value_parser!(u64).range(1..), default_value_t = 60)]
    pub idle_timeout_s: u64,

    /// Seconds a client has to send a request's body (both images): 408 after that. Bodies are read
    /// before a compute slot is taken, so a slow upload holds a connection, not a slot. The default
    /// carries two 6 MB PNGs over a 2 Mbit/s link.
    #[arg(long, env = "BI3D_BODY_TIMEOUT_S", value_parser = clap::value_parser!(u64).range(1..), default_value_t = 60)]
    pub body_timeout_s: u64,

    /// Largest request body (both images and the form), bytes. axum's 2 MB default is too small.
    #[arg(long, env = "BI3D_MAX_BODY_BYTES", value_parser = positive(), default_value_t = 64 << 20)]
    pub max_body_bytes: usize,

    /// Largest gRPC message, bytes (tonic's 4 MiB default is too small for raw frames).
    #[arg(long, env = "BI3D_GRPC_MAX_MESSAGE_BYTES", value_parser = positive(), default_value_t = 64 << 20)]
    pub grpc_max_message_bytes: usize,

    /// Requests admitted at once (HTTP and gRPC frames together); the next gets 429 /
    /// RESOURCE_EXHAUSTED with Retry-After.
    #[arg(long, env = "BI3D_MAX_INFLIGHT", value_parser = positive(), default_value_t = 64)]
    pub max_inflight: usize,

    /// Memory, MiB, that the stage tensors of requests in flight may hold (0: no budget). Each
    /// request reserves what its pair's features, matching cost, guide and logits take at its
    /// size and plane count (from the manifest's shapes) before it runs: one that needs more than
    /// the whole budget gets 413, one that finds it taken gets 429 (stream frames wait for it,
    /// within their deadline). On a GPU set it below --gpu-mem-limit-mb by what the weights and
    /// one batch's activations need.
    #[arg(long, env = "BI3D_DEVICE_MEMORY_BUDGET_MB", default_value_t = 0)]
    pub device_memory_budget_mb: u64,

    /// Host memory, MiB, the server's resident set may reach (0: no budget). Default: 80 % of the
    /// cgroup's memory limit (v2 memory.max, v1 memory.limit_in_bytes), or of MemTotal where no
    /// cgroup limit is below it. Requests reserve their predicted peak growth of the resident set
    /// (measured per padded size, head and plane count at warm-up and on requests that run alone)
    /// from the budget less the idle server's resident set: one that could never fit gets 413 /
    /// RESOURCE_EXHAUSTED, one that finds it held by others 429 with Retry-After (stream frames wait,
    /// within their deadline).
    #[arg(long, env = "BI3D_MEMORY_BUDGET_MB")]
    pub memory_budget_mb: Option<u64>,

    /// ONNX Runtime's CPU memory arena: `off` allocates every tensor from malloc (with
    /// `--malloc-tuning on`, large ones in huge pages, returned to the kernel when freed); `shrink`
    /// frees its unused regions after every run (a region a small lasting block sits in stays);
    /// `keep` holds each session's largest run for good (8 concurrent 1080p requests left 9.2 GB
    /// resident); `auto` is `off` where malloc is tuned and the kernel gives huge pages on request,
    /// else `shrink`.
    #[arg(long, env = "BI3D_CPU_ARENA", value_enum, default_value = "auto")]
    pub cpu_arena: CpuArena,

    /// glibc's malloc tuned for large tensors (`true`): the server re-executes itself at start-up
    /// with `GLIBC_TUNABLES` set so that blocks of 1 MiB and more are mapped with transparent huge
    /// pages and go back to the kernel when freed, and heaps are trimmed beyond 4 MiB. A
    /// `GLIBC_TUNABLES` that already sets malloc's tunables is kept as it is.
    #[arg(long, env = "BI3D_MALLOC_TUNING", default_value_t = true, action = clap::ArgAction::Set)]
    pub malloc_tuning: bool,

    /// Default per-request deadline in milliseconds when the client sets none (0: none).
    #[arg(long, env = "BI3D_DEFAULT_TIMEOUT_MS", default_value_t = 60_000)]
    pub default_timeout_ms: u64,

    /// FeatNet batch size, in image pairs.
    #[arg(long, env = "BI3D_FEATNET_MAX_BATCH", value_parser = positive(), default_value_t = 4)]
    pub featnet_max_batch: usize,

    /// SegNet(+SegRefine) batch size, in planes (of any requests). 4 measured best or equal on both
    /// CPU providers at 1 and 8 clients (docs/benchmarks.md, "Thread and batch layout").
    #[arg(long, env = "BI3D_SEGNET_MAX_BATCH", value_parser = positive(), default_value_t = 4)]
    pub segnet_max_batch: usize,

    /// RegNet batch size, in requests.
    #[arg(long, env = "BI3D_REGNET_MAX_BATCH", value_parser = positive(), default_value_t = 2)]
    pub regnet_max_batch: usize,

    /// How long a batch waits for more work after its first item, microseconds, while another request
    /// is admitted that could bring some (a lone request runs at once; 0: never wait).
    #[arg(long, env = "BI3D_MAX_BATCH_WAIT_US", default_value_t = 2000)]
    pub max_batch_wait_us: u64,

    /// ONNX Runtime sessions (worker threads) per stage (0: by measurement, 2 on OpenVINO, whose own
    /// threads leave room for a second run, 1 on every other provider).
    #[arg(long, env = "BI3D_SESSIONS_PER_STAGE", default_value_t = 0)]
    pub sessions_per_stage: usize,

    /// Capacity of each stage queue (images for FeatNet, planes for SegNet, requests for RegNet).
    #[arg(long, env = "BI3D_QUEUE_CAPACITY", value_parser = positive(), default_value_t = 1024)]
    pub queue_capacity: usize,

    /// Image sizes (HxW) to warm up before /readyz turns ready; each is padded like a request.
    #[arg(
        long,
        env = "BI3D_WARMUP",
        value_delimiter = ',',
        default_value = "384x640"
    )]
    pub warmup: Vec<String>,

    /// Also warm up each --warmup size the bundle's `upscale=auto` rule upsamples, at its factor
    /// (binary head): the first `upscale=auto` request of that size then pays no first-run cost, and
    /// ONNX Runtime's arena is sized for it before ready.
    #[arg(long, env = "BI3D_WARMUP_UPSCALE", default_value_t = true, action = clap::ArgAction::Set)]
    pub warmup_upscale: bool,

    /// Directory of calibration caches: the latency budget's and the host-memory budget's first
    /// points, measured after the warm-up, are saved here and reused by a later start with the same
    /// binary, bundle, ONNX Runtime library, CPU and work settings (every flag but the listeners,
    /// limits, timeouts, streams and logs), so a restart skips the calibration runs. Unset: always
    /// measured.
    #[arg(long, env = "BI3D_CALIBRATION_CACHE")]
    pub calibration_cache: Option<PathBuf>,

    /// gRPC: frames in flight per stream when the client does not say.
    #[arg(long, env = "BI3D_STREAM_INFLIGHT", value_parser = positive(), default_value_t = 4)]
    pub stream_inflight: usize,

    /// gRPC: most frames in flight a stream may ask for.
    #[arg(long, env = "BI3D_STREAM_MAX_INFLIGHT", value_parser = positive(), default_value_t = 32)]
    pub stream_max_inflight: usize,

    /// gRPC: frames in flight over all streams together. Stream frames wait for these slots, never
    /// for the ones HTTP requests and unary calls take (`--max-inflight`).
    #[arg(long, env = "BI3D_STREAM_FRAME_SLOTS", value_parser = positive(), default_value_t = 64)]
    pub stream_frame_slots: usize,

    /// gRPC: seconds a new stream has to send its StreamConfig; it ends with DEADLINE_EXCEEDED after.
    #[arg(long, env = "BI3D_STREAM_CONFIG_TIMEOUT_S", value_parser = clap::value_parser!(u64).range(1..), default_value_t = 10)]
    pub stream_config_timeout_s: u64,

    /// gRPC: open streams at once; more get RESOURCE_EXHAUSTED.
    #[arg(long, env = "BI3D_MAX_STREAMS", value_parser = positive(), default_value_t = 64)]
    pub max_streams: usize,

    /// HTTP/2 keep-alive ping interval, seconds (0: off), on both listeners (gRPC, and HTTP/2 on the
    /// HTTP port): a connection whose client does not answer a ping within --keepalive-timeout-s is
    /// closed.
    #[arg(long, env = "BI3D_GRPC_KEEPALIVE_S", default_value_t = 30)]
    pub grpc_keepalive_s: u64,

    /// Seconds an HTTP/2 keep-alive ping may go unanswered before its connection is closed.
    #[arg(long, env = "BI3D_KEEPALIVE_TIMEOUT_S", value_parser = clap::value_parser!(u64).range(1..), default_value_t = 20)]
    pub keepalive_timeout_s: u64,

    /// On SIGTERM: readiness turns false at once, in-flight work gets this long to finish.
    #[arg(long, env = "BI3D_SHUTDOWN_GRACE_S", default_value_t = 25)]
    pub shutdown_grace_s: u64,

    /// On SIGTERM, keep serving (not ready) this long so load balancers stop routing first.
    #[arg(long, env = "BI3D_DRAIN_DELAY_S", default_value_t = 0)]
    pub drain_delay_s: u64,

    /// Log format.
    #[arg(long, env = "BI3D_LOG_FORMAT", value_enum, default_value = "text")]
    pub log_format: LogFormat,

    /// Log filter (tracing EnvFilter syntax), e.g. "info,bi3d_server=debug".
    #[arg(long, env = "BI3D_LOG", default_value = "info,ort=warn")]
    pub log: String,
}

impl Config {
    /// `--cpu-arena` with `auto` resolved, and why: `off` where malloc runs tuned (see
    /// `memory::MALLOC_TUNABLES`) and the kernel gives huge pages on request, else `shrink`.
    pub fn cpu_arena(&self) -> (CpuArena, &'static str) {
        match self.cpu_arena {
            CpuArena::Auto if !crate::memory::malloc_tuning().tuned() => {
                (CpuArena::Shrink, "auto: malloc is not tuned")
            }
            CpuArena::Auto if !crate::memory::huge_pages_on_request() => {
                (CpuArena::Shrink, "auto: no transparent huge pages")
            }
            CpuArena::Auto => (CpuArena::Off, "auto: malloc tuned, huge pages on request"),
            a => (a, "--cpu-arena"),
        }
    }

    /// The padded input size TensorRT's profiles cover (`--trt-max-size`, padded like a request),
    /// (height, width).
    pub fn trt_max_input(&self, bundle: &Bundle) -> anyhow::Result<(u32, u32)> {
        let (h, w) = parse_size("--trt-max-size", &self.trt_max_size)?;
        Ok(bundle.padded_size(h, w))
    }

    /// The limits TensorRT's optimisation profiles are derived from: the batch flags, the bundle's
    /// plane rules and padding, the first warm-up size (optimised for) and `--trt-max-size`. Every
    /// warm-up size must fit the profile.
    pub fn shape_limits(&self, bundle: &Bundle) -> anyhow::Result<ShapeLimits> {
        let m = &bundle.manifest;
        // every size as the network receives it: padded like a request
        let min_size = bundle.padded_size(1, 1);
        let max_size = self.trt_max_input(bundle)?;
        let warm: Vec<(u32, u32)> = self
            .warmup_sizes()?
            .into_iter()
            .map(|(h, w)| bundle.padded_size(h, w))
            .collect();
        if let Some(&(h, w)) = warm
            .iter()
            .find(|(h, w)| *h > max_size.0 || *w > max_size.1)
        {
            anyhow::bail!(
                "a --warmup size pads to {h}x{w}, over --trt-max-size {} (padded {}x{}): raise --trt-max-size or warm up smaller",
                self.trt_max_size,
                max_size.0,
                max_size.1
            );
        }
        let max_range_planes = m
            .heads
            .continuous
            .as_ref()
            .map_or(1, |h| h.max_disparity / h.plane_step.max(1) + 1);
        Ok(ShapeLimits {
            featnet_max_batch: self.featnet_max_batch as u32,
            segnet_max_batch: self.segnet_max_batch as u32,
            regnet_max_batch: self.regnet_max_batch as u32,
            max_range_planes,
            feature_stride: m.feature_stride,
            min_size,
            opt_size: warm.first().copied().unwrap_or(min_size),
            max_size,
        })
    }

    /// The session options of every graph, at the resolved `precision` (TensorRT: with the
    /// profile limits of `bundle`).
    pub fn session_options(
        &self,
        precision: InferencePrecision,
        precision_reason: &str,
        bundle: &Bundle,
    ) -> anyhow::Result<SessionConfig> {
        let c = self;
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        // the intra-op pool's size: OpenVINO's own threads and the server's kernels take as many
        let threads = if c.intra_threads == 0 {
            cores
        } else {
            c.intra_threads
        };
        Ok(SessionConfig {
            provider: c.execution_provider,
            precision,
            precision_reason: precision_reason.to_string(),
            openvino_threads: threads,
            openvino_streams: c.openvino_streams,
            device_id: c.device_id,
            disallow_cpu_fallback: c.disallow_cpu_fallback,
            trt_cache_dir: c.trt_cache_dir.clone(),
            trt_fp16: c.trt_fp16,
            trt_shapes: match c.execution_provider {
                ExecutionProvider::Tensorrt => Some(self.shape_limits(bundle)?),
                _ => None,
            },
            cudnn_conv_search: c.cudnn_conv_search,
            gpu_mem_limit: c.gpu_mem_limit_mb << 20,
            device_resident: c.stage_io.resolve(c.execution_provider),
            cpu_arena: self.cpu_arena().0,
            pair_cost: c.pair_cost,
            segrefine: c.segrefine,
            segnet_canvas: c.segnet_canvas,
            kernel_threads: threads,
        })
    }

    /// The host-memory budget in bytes (0: none) and the rule it was set by, for the start-up log
    /// and `/v1/model`: the flag as given, else [`memory::DEFAULT_SHARE`] of the limit detected.
    pub fn memory_budget(&self) -> (u64, String) {
        match self.memory_budget_mb {
            Some(0) => (0, "--memory-budget-mb 0: no budget".to_string()),
            Some(mb) => (mb << 20, format!("--memory-budget-mb {mb}")),
            None => match memory::detect_limit() {
                Some(l) => {
                    let bytes = (l.bytes as f64 * memory::DEFAULT_SHARE) as u64;
                    let rule = format!(
                        "{:.0} % of the {} MiB of {} (the default; set --memory-budget-mb to choose)",
                        memory::DEFAULT_SHARE * 100.0,
                        l.bytes >> 20,
                        l.source
                    );
                    (bytes, rule)
                }
                None => (
                    0,
                    "no budget: neither a cgroup limit nor /proc/meminfo could be read".to_string(),
                ),
            },
        }
    }

    /// The batching options of the three stages (`sessions_per_stage` 0 resolved per provider).
    pub fn batch_options(&self) -> BatchConfig {
        let c = self;
        BatchConfig {
            featnet_max_batch: c.featnet_max_batch,
            segnet_max_batch: c.segnet_max_batch,
            regnet_max_batch: c.regnet_max_batch,
            max_wait: Duration::from_micros(c.max_batch_wait_us),
            sessions_per_stage: match (c.sessions_per_stage, c.execution_provider) {
                (0, ExecutionProvider::Openvino) => 2,
                (0, _) => 1,
                (n, _) => n,
            },
            queue_capacity: c.queue_capacity,
        }
    }

    /// Checks what clap cannot check flag by flag.
    pub fn check(&self) -> anyhow::Result<()> {
        if self.stream_inflight > self.stream_max_inflight {
            anyhow::bail!(
                "--stream-inflight {} is over --stream-max-inflight {}",
                self.stream_inflight,
                self.stream_max_inflight
            );
        }
        Ok(())
    }

    /// Either listener's connection options.
    pub fn connection_options(&self) -> ConnectionOptions {
        ConnectionOptions {
            max_connections: self.max_connections,
            deadlines: Deadlines {
                first_bytes: Duration::from_secs(self.handshake_timeout_s),
                first_request: Duration::from_secs(self.header_timeout_s),
                idle: Duration::from_secs(self.idle_timeout_s),
            },
            keepalive: (self.grpc_keepalive_s > 0)
                .then(|| Duration::from_secs(self.grpc_keepalive_s)),
            keepalive_timeout: Duration::from_secs(self.keepalive_timeout_s),
        }
    }

    /// The HTTP listener's options.
    pub fn http_options(&self) -> HttpOptions {
        HttpOptions {
            connections: self.connection_options(),
            header_timeout: Duration::from_secs(self.header_timeout_s),
            body_timeout: Duration::from_secs(self.body_timeout_s),
        }
    }

    /// The gRPC address, or None when disabled.
    pub fn grpc_socket(&self) -> anyhow::Result<Option<SocketAddr>> {
        if self.grpc_addr.eq_ignore_ascii_case("off") || self.grpc_addr.is_empty() {
            return Ok(None);
        }
        Ok(Some(self.grpc_addr.parse().map_err(|e| {
            anyhow::anyhow!("--grpc-addr {:?}: {e}", self.grpc_addr)
        })?))
    }

    /// The settings that change what the warm-up's calibration measures, as text: every flag, with
    /// the ones that cannot change it (the listeners, the connection and body limits, timeouts,
    /// streams, logs, the cache's own directory) set to their defaults. A flag added later counts
    /// until it is named here: a cache is reused too rarely, never wrongly.
    pub fn work_settings(&self) -> String {
        let mut c = self.clone();
        let d = Config::parse_from(["bi3d-server"]);
        c.http_addr = d.http_addr;
        c.grpc_addr = d.grpc_addr;
        c.trt_cache_dir = d.trt_cache_dir;
        c.trt_cache_seed = None;
        c.exit_after_warmup = false;
        c.max_connections = d.max_connections;
        c.handshake_timeout_s = d.handshake_timeout_s;
        c.header_timeout_s = d.header_timeout_s;
        c.idle_timeout_s = d.idle_timeout_s;
        c.body_timeout_s = d.body_timeout_s;
        c.max_body_bytes = d.max_body_bytes;
        c.grpc_max_message_bytes = d.grpc_max_message_bytes;
        c.max_inflight = d.max_inflight;
        c.default_timeout_ms = d.default_timeout_ms;
        c.queue_capacity = d.queue_capacity;
        c.stream_inflight = d.stream_inflight;
        c.stream_max_inflight = d.stream_max_inflight;
        c.stream_frame_slots = d.stream_frame_slots;
        c.stream_config_timeout_s = d.stream_config_timeout_s;
        c.max_streams = d.max_streams;
        c.grpc_keepalive_s = d.grpc_keepalive_s;
        c.keepalive_timeout_s = d.keepalive_timeout_s;
        c.shutdown_grace_s = d.shutdown_grace_s;
        c.drain_delay_s = d.drain_delay_s;
        c.log_format = d.log_format;
        c.log = d.log;
        c.calibration_cache = None;
        format!("{c:?}")
    }

    /// Warm-up sizes as (height, width).
    pub fn warmup_sizes(&self) -> anyhow::Result<Vec<(u32, u32)>> {
        self.warmup
            .iter()
            .filter(|s| !s.trim().is_empty() && s.trim() != "none")
            .map(|s| parse_size("--warmup", s))
            .collect()
    }

    /// Default model: `models/<default>` next to the working directory or above the executable.
    pub fn model_dir(&self) -> anyhow::Result<PathBuf> {
        if let Some(m) = &self.model {
            return Ok(m.clone());
        }
        let name = crate::engine::bundle::DEFAULT_MODEL;
        let mut candidates = vec![
            PathBuf::from("models").join(name),
            PathBuf::from("/opt/bi3d/models").join(name),
        ];
        if let Ok(exe) = std::env::current_exe() {
            for dir in exe.ancestors().skip(1).take(4) {
                candidates.push(dir.join("models").join(name));
            }
        }
        candidates
            .iter()
            .find(|p| p.join("manifest.json").exists())
            .cloned()
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "no model bundle given and the default models/{name} was not found (looked in {}); pass --model DIR",
                    candidates.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
                )
            })
    }
}

/// `HxW` (e.g. `576x960`) as (height, width), both at least 1.
fn parse_size(flag: &str, s: &str) -> anyhow::Result<(u32, u32)> {
    let bad = || anyhow::anyhow!("{flag} {s:?}: expected HxW, e.g. 576x960");
    let (h, w) = s.trim().split_once(['x', 'X']).ok_or_else(bad)?;
    let (h, w): (u32, u32) = (
        h.trim().parse().map_err(|_| bad())?,
        w.trim().parse().map_err(|_| bad())?,
    );
    if h == 0 || w == 0 {
        return Err(bad());
    }
    Ok((h, w))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> Bundle {
        let dir =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/bi3d-small-synth");
        Bundle::load(&dir).expect("the shipped bundle loads")
    }

    fn config(args: &[&str]) -> Config {
        Config::parse_from([&["bi3d-server"], args].concat())
    }

    #[test]
    fn tensorrt_profiles_follow_the_flags_and_the_manifest() {
        let b = shipped();
        let c = config(&[
            "--execution-provider",
            "tensorrt",
            "--warmup",
            "375x1242,288x384",
            "--segnet-max-batch",
            "16",
            "--trt-max-size",
            "1080x1920",
        ]);
        let l = c.shape_limits(&b).unwrap();
        assert_eq!(l.opt_size, b.padded_size(375, 1242));
        assert_eq!(l.max_size, b.padded_size(1080, 1920));
        assert_eq!((l.opt_size, l.max_size), ((384, 1248), (1152, 1920)));
        assert_eq!(l.segnet_max_batch, 16);
        let h = b.manifest.heads.continuous.as_ref().unwrap();
        assert_eq!(l.max_range_planes, h.max_disparity / h.plane_step + 1);
        let s = c
            .session_options(InferencePrecision::F32, "test", &b)
            .unwrap();
        assert_eq!(s.trt_shapes, Some(l));
        assert_eq!(s.cudnn_conv_search, CudnnConvSearch::Heuristic);
        // other providers build no profiles
        let cpu = config(&[])
            .session_options(InferencePrecision::F32, "test", &b)
            .unwrap();
        assert!(cpu.trt_shapes.is_none());
    }

    #[test]
    fn a_warm_up_size_outside_the_profile_fails_start_up() {
        let c = config(&["--warmup", "2000x4000", "--trt-max-size", "1080x1920"]);
        let e = c.shape_limits(&shipped()).unwrap_err().to_string();
        assert!(
            e.contains("--trt-max-size") && e.contains("--warmup"),
            "{e}"
        );
        for bad in ["1080", "0x1920", "axb", ""] {
            let c = config(&["--trt-max-size", bad]);
            assert!(c.trt_max_input(&shipped()).is_err(), "{bad:?}");
        }
    }
}
