//! ONNX Runtime: finding the shared library, the process environment (one global intra-op thread
//! pool shared by every session, so concurrent stages do not fight over cores) and session building
//! with the configured execution provider.

use std::path::{Path, PathBuf};

use ort::environment::{Environment, GlobalThreadPoolOptions};
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;

use super::EngineError;

/// Where the graphs run (`--execution-provider`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ExecutionProvider {
    /// ONNX Runtime's CPU kernels.
    Cpu,
    /// CUDA (cuDNN); fails start-up if it cannot be registered.
    Cuda,
    /// TensorRT with CUDA for the nodes TensorRT does not take; fails start-up if it cannot be registered.
    Tensorrt,
    /// Intel OpenVINO on the CPU (bf16 on AMX / AVX512-BF16 CPUs, see --inference-precision); needs
    /// the onnxruntime-openvino library (`make ort-openvino`); fails start-up if it cannot be registered.
    Openvino,
}

impl ExecutionProvider {
    pub fn as_str(&self) -> &'static str {
        match self {
            ExecutionProvider::Cpu => "cpu",
            ExecutionProvider::Cuda => "cuda",
            ExecutionProvider::Tensorrt => "tensorrt",
            ExecutionProvider::Openvino => "openvino",
        }
    }
}

/// Arithmetic precision of inference.
/// The precision the graphs run in (`--inference-precision`; `auto`: bf16 where the CPU has it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum InferencePrecision {
    /// bf16 with OpenVINO where the CPU has AMX or AVX512-BF16, f32 otherwise (and on every other
    /// provider); never int8, which no CPU class measured so far runs enough faster.
    Auto,
    /// bf16 matrix arithmetic (OpenVINO only): 2-4x faster planes, logits within a few hundredths.
    Bf16,
    /// Full f32.
    F32,
    /// The bundle's int8 graphs (SegNet and FeatNet quantized statically, `precisions.int8`), the
    /// rest in f32 (OpenVINO or ONNX Runtime's CPU provider).
    Int8,
}

impl InferencePrecision {
    pub fn as_str(&self) -> &'static str {
        match self {
            InferencePrecision::Auto => "auto",
            InferencePrecision::Bf16 => "bf16",
            InferencePrecision::F32 => "f32",
            InferencePrecision::Int8 => "int8",
        }
    }
}

/// Where a provider's library is looked for and how to get it. The server is built for (ort
/// 2.0.0-rc.15 with api-24) ONNX Runtime 1.31.1, the `onnxruntime` wheel's (CPU, and the GPU build for
/// CUDA/TensorRT), and 1.24.1, the `onnxruntime-openvino` wheel's, whose library carries the OpenVINO
/// provider; the version in effect is read from the loaded library (`library_version`).
struct LibrarySource {
    names: &'static [&'static str],
    /// folder of the project's copy, relative to the checkout
    cache: &'static str,
    /// folder in the container images
    system: &'static str,
    how: &'static str,
}

fn source(provider: ExecutionProvider) -> LibrarySource {
    match provider {
        ExecutionProvider::Openvino => LibrarySource {
            names: &["libonnxruntime.so.1.24.1"],
            cache: ".cache/onnxruntime-openvino",
            system: "/opt/onnxruntime-openvino/lib",
            how: "Install the project's copy with `make ort-openvino` (it unpacks the onnxruntime-openvino==1.24.1 wheel's \
                  libonnxruntime.so.1.24.1, its OpenVINO provider and OpenVINO's CPU libraries from PyPI into .cache/onnxruntime-openvino/)",
        },
        _ => LibrarySource {
            names: &["libonnxruntime.so.1.31.1", "libonnxruntime.so.1", "libonnxruntime.so"],
            cache: ".cache/onnxruntime",
            system: "/opt/onnxruntime/lib",
            how: "Install the project's copy with `make ort` (it unpacks libonnxruntime.so.1.31.1 from the onnxruntime==1.31.1 wheel \
                  on PyPI into .cache/onnxruntime/)",
        },
    }
}

/// Where the library is looked for, in order: `--ort-lib`, `ORT_DYLIB_PATH`, the project's copy for
/// the provider (`make ort` / `make ort-openvino` put it in `.cache/` of the checkout), next to the
/// executable, and `/opt/…/lib` (the container images).
pub fn locate_library(
    flag: Option<&Path>,
    provider: ExecutionProvider,
) -> Result<PathBuf, EngineError> {
    if let Some(p) = flag {
        return if p.is_file() {
            Ok(p.to_path_buf())
        } else {
            Err(EngineError::Runtime(format!(
                "--ort-lib {}: no such file",
                p.display()
            )))
        };
    }
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|v| !v.is_empty()) {
        let p = PathBuf::from(p);
        return if p.is_file() {
            Ok(p)
        } else {
            Err(EngineError::Runtime(format!(
                "ORT_DYLIB_PATH={}: no such file",
                p.display()
            )))
        };
    }
    let src = source(provider);
    let mut dirs: Vec<PathBuf> = vec![PathBuf::from(src.cache)];
    if let Ok(exe) = std::env::current_exe() {
        if let Some(parent) = exe.parent() {
            dirs.push(parent.to_path_buf());
        }
        for dir in exe.ancestors().skip(1).take(4) {
            dirs.push(dir.join(src.cache));
        }
    }
    dirs.push(PathBuf::from(src.system));
    for d in &dirs {
        for n in src.names {
            let p = d.join(n);
            if p.is_file() {
                return Ok(p);
            }
        }
    }
    Err(EngineError::Runtime(format!(
        "ONNX Runtime for the {} provider was not found (looked for {} in {}). {}, or pass --ort-lib / set ORT_DYLIB_PATH \
         to the library file",
        provider.as_str(),
        src.names[0],
        dirs.iter().map(|d| d.display().to_string()).collect::<Vec<_>>().join(", "),
        src.how,
    )))
}

/// The version of the loaded library, from its build string (`git-branch=rel-1.24.1, …`).
pub fn library_version() -> String {
    let info = ort::info();
    info.split("rel-")
        .nth(1)
        .map(|v| {
            v.chars()
                .take_while(|c| c.is_ascii_digit() || *c == '.')
                .collect::<String>()
        })
        .filter(|v| !v.is_empty())
        .unwrap_or_else(|| "unknown".to_string())
}

fn cpu_flags_have_bf16(cpuinfo: &str) -> bool {
    cpu_flags(cpuinfo).any(|f| f == "amx_bf16" || f == "avx512_bf16")
}

/// The first CPU's flags in `/proc/cpuinfo`'s text (`avx2`, `avx512_bf16`, `amx_int8`, ...).
pub fn cpu_flags(cpuinfo: &str) -> impl Iterator<Item = &str> {
    cpuinfo
        .lines()
        .find(|l| l.starts_with("flags"))
        .and_then(|l| l.split_once(':'))
        .map_or("", |(_, v)| v)
        .split_whitespace()
}

/// The first CPU's model name in `/proc/cpuinfo`'s text (`AMD EPYC ...`).
pub fn cpu_model(cpuinfo: &str) -> Option<&str> {
    cpuinfo
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split_once(':'))
        .map(|(_, v)| v.trim())
}

/// What `auto` knows of int8 on each CPU class, measured (docs/benchmarks.md): why it does not pick it.
fn int8_on(flags: &CpuClass) -> &'static str {
    if flags.amx_int8 {
        "int8 (AMX-INT8) is not measured on this CPU class yet: --inference-precision int8 runs the bundle's int8 planes"
    } else if flags.vnni {
        "int8 planes ran no faster than bf16 on an AVX512-VNNI CPU"
    } else {
        "int8 planes ran 1.0-1.2x f32 on an AVX2 CPU without VNNI, not worth their changed decisions"
    }
}

/// The CPU features that pick a precision, read from `/proc/cpuinfo`'s flags.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CpuClass {
    /// AMX-BF16 or AVX512-BF16.
    pub bf16: bool,
    /// AVX512-VNNI or AVX-VNNI.
    pub vnni: bool,
    pub amx_int8: bool,
}

impl CpuClass {
    pub fn detect() -> CpuClass {
        CpuClass::from_cpuinfo(&std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default())
    }

    pub fn from_cpuinfo(cpuinfo: &str) -> CpuClass {
        let has = |f: &str| cpu_flags(cpuinfo).any(|x| x == f);
        CpuClass {
            bf16: cpu_flags_have_bf16(cpuinfo),
            vnni: has("avx512_vnni") || has("avx_vnni"),
            amx_int8: has("amx_int8"),
        }
    }
}

/// The precision in effect for a provider, what was asked, the CPU and the graphs the bundle's int8
/// precision swaps in (`Bundle::precision_graphs`; none: it has no int8 graphs), and why (for the
/// start-up log and `/v1/model`): `auto` is bf16 only for OpenVINO on a CPU with bf16 hardware; an
/// explicit bf16 or int8 where it cannot run is an error, not a silent f32.
pub fn resolve_precision(
    provider: ExecutionProvider,
    asked: InferencePrecision,
    cpu: CpuClass,
    int8_graphs: &[&str],
) -> Result<(InferencePrecision, String), EngineError> {
    use InferencePrecision::*;
    let bundle_int8 = !int8_graphs.is_empty();
    let int8_note = if bundle_int8 {
        format!("; {}", int8_on(&cpu))
    } else {
        String::new()
    };
    match (provider, asked) {
        (ExecutionProvider::Openvino, Auto) if cpu.bf16 => Ok((
            Bf16,
            format!("auto: bf16, the CPU has AMX-BF16 or AVX512-BF16{int8_note}"),
        )),
        (ExecutionProvider::Openvino, Auto) => Ok((
            F32,
            format!("auto: f32, the CPU has no bf16 arithmetic{int8_note}"),
        )),
        (_, Auto) => Ok((
            F32,
            format!("auto: f32, the {} provider computes in f32", provider.as_str()),
        )),
        (ExecutionProvider::Openvino | ExecutionProvider::Cpu, Int8) if !bundle_int8 => {
            Err(EngineError::Runtime(
                "--inference-precision int8 needs a bundle with int8 graphs (manifest precisions.int8; `bi3d_model quantize` makes them)".into(),
            ))
        }
        (ExecutionProvider::Openvino | ExecutionProvider::Cpu, Int8) => Ok((
            Int8,
            format!(
                "--inference-precision int8: the bundle's int8 graphs, the rest in f32; int8: {}",
                int8_graphs.join(", ")
            ),
        )),
        (p, Int8) => Err(EngineError::Runtime(format!(
            "--inference-precision int8 needs --execution-provider openvino or cpu (the {} provider does not run the int8 graphs' kernels)",
            p.as_str()
        ))),
        (ExecutionProvider::Openvino, p) => Ok((p, format!("--inference-precision {}", p.as_str()))),
        (_, F32) => Ok((F32, "--inference-precision f32".into())),
        (p, Bf16) => Err(EngineError::Runtime(format!(
            "--inference-precision bf16 needs --execution-provider openvino (the {} provider computes in f32)",
            p.as_str()
        ))),
    }
}

/// Loads the library and builds the process's only ONNX Runtime environment.
pub fn init_environment(lib: &Path, intra_threads: usize) -> Result<Environment, EngineError> {
    let threads = if intra_threads == 0 {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    } else {
        intra_threads
    };
    let builder = ort::init_from(lib).map_err(|e| {
        EngineError::Runtime(format!(
            "cannot load ONNX Runtime from {}: {e}",
            lib.display()
        ))
    })?;
    let pool = GlobalThreadPoolOptions::default()
        .with_intra_threads(threads)
        .and_then(|o| o.with_inter_threads(1))
        // Sessions run back to back from several workers; spinning threads would steal the cores
        // of the next stage's run.
        .and_then(|o| o.with_spin_control(false))
        .map_err(|e| EngineError::Runtime(format!("thread pool: {e}")))?;
    builder
        .with_name("bi3d-serve")
        .with_telemetry(false)
        .with_global_thread_pool(pool)
        .build()
        .map_err(|e| {
            EngineError::Runtime(format!("cannot create the ONNX Runtime environment: {e}"))
        })
}

/// Session options shared by every graph of the bundle.
#[derive(Debug, Clone)]
pub struct SessionConfig {
    pub provider: ExecutionProvider,
    /// The precision in effect (resolved, never `Auto`).
    pub precision: InferencePrecision,
    /// Why that precision (the start-up log and `/v1/model`).
    pub precision_reason: String,
    /// OpenVINO: its own threads per session, and streams (0: its default).
    pub openvino_threads: usize,
    pub openvino_streams: u8,
    pub device_id: i32,
    pub disallow_cpu_fallback: bool,
    pub trt_cache_dir: PathBuf,
    pub trt_fp16: bool,
    /// TensorRT: the limits every graph's optimisation profile is derived from.
    pub trt_shapes: Option<super::profiles::ShapeLimits>,
    /// CUDA (and TensorRT's CUDA fallback): cuDNN's convolution algorithm search.
    pub cudnn_conv_search: CudnnConvSearch,
    /// CUDA: the arena's limit in bytes (0: none).
    pub gpu_mem_limit: usize,
    /// Stages hand tensors on where the provider computed them (`--stage-io`, resolved).
    pub device_resident: bool,
    /// What ONNX Runtime's CPU memory arena keeps between runs (`--cpu-arena`).
    pub cpu_arena: CpuArena,
    /// Who computes the per-pair matching cost, as asked (`--pair-cost`; resolved per bundle when
    /// the engine starts).
    pub pair_cost: super::cost::KernelUse,
    /// Who computes the binary head's SegRefine, as asked (`--segrefine`).
    pub segrefine: super::cost::KernelUse,
    /// Who builds SegNet's canvas and matching cues, as asked (`--segnet-canvas`).
    pub segnet_canvas: super::cost::KernelUse,
    /// Threads the server's own kernels spread over (the intra-op pool's size).
    pub kernel_threads: usize,
}

/// ONNX Runtime's CPU memory arena (`--cpu-arena`). Measured on 1080p binary requests (AMD EPYC,
/// 2 cores shared with other builds, CPU provider, servers alternated in one sitting): `keep` holds
/// each session's largest run for the server's life (idle 1.2 GB after warm-up, 9.2 GB resident
/// after 8 concurrent requests) and answered in 1.5-2.2 s; `shrink` reuses memory within a run and
/// releases the arena's free regions after it, but a region that a small long-lived block lands in
/// stays (0.1-0.5 GB resident after 8 concurrent requests, 1.9-2.6 s a request); `off` with glibc's
/// defaults faults every tensor in 4 KiB pages (3.3-3.9 s), and with the server's malloc tunables
/// (huge pages, large blocks returned when freed) took 1.2-1.7 s and came back to its idle 0.06 GB
/// after 8 concurrent requests, their peak 5.1 GB against shrink's 5.3-6.9 GB.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum CpuArena {
    /// `off` where malloc runs with the server's tunables and the kernel gives huge pages on
    /// request (large tensors then come from the kernel and go back to it, faster than an arena
    /// shrunk after each run), else `shrink`.
    Auto,
    /// One arena for all sessions, grown by what is asked, its free regions released at the end
    /// of every run (`memory.enable_memory_arena_shrinkage`) and when the server goes idle.
    Shrink,
    /// An arena per session that keeps its largest size (ONNX Runtime's default).
    Keep,
    /// No arena: every CPU tensor from the allocator.
    Off,
}

/// Registers one CPU arena for the whole environment that grows by what each allocation asks
/// (`arena_extend_strategy` 1, kSameAsRequested) instead of doubling, so a region that still holds
/// a run's outputs when the run's shrink comes is no larger than what was asked of it (per-session
/// doubling arenas held 0.6-0.9 GB after each 1080p request). Sessions use it through
/// `session.use_env_allocators`.
pub fn register_cpu_arena(env: &Environment) -> Result<(), EngineError> {
    use ort::memory::{AllocationDevice, AllocatorType, MemoryInfo, MemoryType};
    use ort::AsPointer;
    let api = ort::api();
    let check = |status: ort::sys::OrtStatusPtr, what: &str| -> Result<(), EngineError> {
        if status.0.is_null() {
            return Ok(());
        }
        // SAFETY: a non-null status from the API; its message is a C string it owns until released
        let msg = unsafe {
            let m = std::ffi::CStr::from_ptr((api.GetErrorMessage)(status.0))
                .to_string_lossy()
                .into_owned();
            (api.ReleaseStatus)(status.0);
            m
        };
        Err(EngineError::Runtime(format!("{what}: {msg}")))
    };
    let keys = [c"arena_extend_strategy".as_ptr()];
    let values = [1usize];
    let mut cfg: *mut ort::sys::OrtArenaCfg = std::ptr::null_mut();
    // SAFETY: one key and one value, as counted; `cfg` is written by the call
    check(
        unsafe { (api.CreateArenaCfgV2)(keys.as_ptr(), values.as_ptr(), 1, &mut cfg) },
        "CPU arena config",
    )?;
    let info = MemoryInfo::new(
        AllocationDevice::CPU,
        0,
        AllocatorType::Arena,
        MemoryType::Default,
    )
    .map_err(|e| EngineError::Runtime(format!("CPU arena memory info: {e}")))?;
    // SAFETY: the environment, memory info and config are live; the environment copies what it keeps
    let r = check(
        unsafe { (api.CreateAndRegisterAllocator)(env.ptr() as *mut _, info.ptr(), cfg) },
        "registering the CPU arena",
    );
    // SAFETY: created above, not used after
    unsafe { (api.ReleaseArenaCfg)(cfg) };
    r
}

/// A one-node graph (`y = Neg(x)`, one float) on the environment's CPU arena, run with
/// shrinkage when the server goes idle: a run shrinks the arena only at its own end, so the regions
/// that the last runs' outputs held (freed after they ended) would otherwise stay resident until
/// the next request — after 8 concurrent 1080p requests, 3.5 GB of them.
pub struct ArenaSweeper {
    session: std::sync::Mutex<Session>,
    options: std::sync::Mutex<ort::session::RunOptions>,
}

impl ArenaSweeper {
    pub fn new(env: &Environment, cfg: &SessionConfig) -> Result<ArenaSweeper, EngineError> {
        use ort::editor::{Graph, Model, Node, Opset, ONNX_DOMAIN};
        use ort::value::{Outlet, Shape, SymbolicDimensions, TensorElementType, ValueType};
        let e = |x: ort::Error| EngineError::Runtime(format!("arena sweeper graph: {x}"));
        let one = || ValueType::Tensor {
            ty: TensorElementType::Float32,
            shape: Shape::new([1]),
            dimension_symbols: SymbolicDimensions::empty(1),
        };
        let mut graph = Graph::new().map_err(e)?;
        graph.set_inputs([Outlet::new("x", one())]).map_err(e)?;
        graph.set_outputs([Outlet::new("y", one())]).map_err(e)?;
        graph
            .add_node(Node::new("Neg", ONNX_DOMAIN, "neg", ["x"], ["y"], []).map_err(e)?)
            .map_err(e)?;
        let mut model = Model::new([Opset::new(ONNX_DOMAIN, 17).map_err(e)?]).map_err(e)?;
        model.set_graph(graph).map_err(e)?;
        let cpu = SessionConfig {
            provider: ExecutionProvider::Cpu,
            ..cfg.clone()
        };
        let builder = session_builder(env, &cpu, None)?;
        Ok(ArenaSweeper {
            session: std::sync::Mutex::new(model.into_session(&builder).map_err(e)?),
            options: std::sync::Mutex::new(run_options(CpuArena::Shrink)?),
        })
    }

    /// Runs the graph once with shrinkage: the arena's free regions go back to the allocator.
    pub fn sweep(&self) -> Result<(), EngineError> {
        let mut session = self.session.lock().unwrap_or_else(|p| p.into_inner());
        let options = self.options.lock().unwrap_or_else(|p| p.into_inner());
        let x = ort::value::Tensor::from_array(([1usize], vec![0f32]))
            .map_err(|e| EngineError::Runtime(format!("arena sweeper input: {e}")))?;
        session
            .run_with_options(ort::inputs!["x" => x], &*options)
            .map(drop)
            .map_err(|e| EngineError::Runtime(format!("arena sweep: {e}")))
    }
}

/// The options every run of a session is given: with `--cpu-arena shrink`, the CPU arena's unused
/// regions are freed at the run's end.
pub fn run_options(arena: CpuArena) -> Result<ort::session::RunOptions, EngineError> {
    let mut o = ort::session::RunOptions::new()
        .map_err(|e| EngineError::Runtime(format!("run options: {e}")))?;
    if arena == CpuArena::Shrink {
        o.set("memory.enable_memory_arena_shrinkage", "cpu:0")
            .map_err(|e| EngineError::Runtime(format!("arena shrinkage: {e}")))?;
    }
    Ok(o)
}

/// How cuDNN picks convolution algorithms (`--cudnn-conv-search`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum CudnnConvSearch {
    /// cuDNN's heuristics: no benchmark on a new shape's first run.
    Heuristic,
    /// Benchmark every algorithm on each new shape's first run (ONNX Runtime's default): faster
    /// kernels after, a slow first request per (batch, planes, size).
    Exhaustive,
    /// The implicit-GEMM default algorithm: least memory.
    Default,
}

impl CudnnConvSearch {
    fn ort(self) -> ort::ep::cuda::ConvAlgorithmSearch {
        use ort::ep::cuda::ConvAlgorithmSearch as S;
        match self {
            CudnnConvSearch::Heuristic => S::Heuristic,
            CudnnConvSearch::Exhaustive => S::Exhaustive,
            CudnnConvSearch::Default => S::Default,
        }
    }
}

/// The CUDA provider as every GPU session configures it: device, cuDNN search, arena growth by
/// what is requested (not doubling: a 16-plane batch at 8.8 MP would otherwise reserve twice its
/// need), and the memory limit.
fn cuda_provider(cfg: &SessionConfig) -> ort::ep::CUDA {
    let mut cuda = ort::ep::CUDA::default()
        .with_device_id(cfg.device_id)
        .with_conv_algorithm_search(cfg.cudnn_conv_search.ort())
        .with_arena_extend_strategy(ort::ep::ArenaExtendStrategy::SameAsRequested);
    if cfg.gpu_mem_limit > 0 {
        cuda = cuda.with_memory_limit(cfg.gpu_mem_limit);
    }
    cuda
}

fn ort_err(what: &str, path: &Path) -> impl FnOnce(String) -> EngineError {
    let context = format!("{what} {}", path.display());
    move |e| EngineError::Runtime(format!("{context}: {e}"))
}

/// Builds one session. A GPU provider that fails to register is an error (ort would otherwise fall
/// back to the CPU silently).
pub fn build_session(
    env: &Environment,
    path: &Path,
    spec: &super::bundle::GraphSpec,
    cfg: &SessionConfig,
) -> Result<Session, EngineError> {
    session_builder(env, cfg, Some((path, spec)))?
        .commit_from_file(path)
        .map_err(|x| x.to_string())
        .map_err(ort_err("cannot load graph", path))
}

/// A session builder with the configured provider; `graph` (its file and manifest entry) gives
/// TensorRT its optimisation profile and the errors their context. Without it (a graph built in
/// memory) TensorRT gets no profile.
pub fn session_builder(
    env: &Environment,
    cfg: &SessionConfig,
    graph: Option<(&Path, &super::bundle::GraphSpec)>,
) -> Result<ort::session::builder::SessionBuilder, EngineError> {
    use ort::ep;
    let e = |x: ort::Error<_>| x.to_string();
    let path = graph
        .map(|(p, _)| p)
        .unwrap_or_else(|| Path::new("(graph built in memory)"));
    let mut b = Session::builder(env)
        .map_err(|x| x.to_string())
        .map_err(ort_err("session builder for", path))?
        .with_optimization_level(GraphOptimizationLevel::Level3)
        .map_err(e)
        .map_err(ort_err("optimisation level for", path))?
        .with_intra_op_spinning(false)
        .map_err(e)
        .map_err(ort_err("spin control for", path))?;
    match cfg.provider {
        ExecutionProvider::Cpu => {}
        ExecutionProvider::Cuda => {
            b = b
                .with_execution_providers([cuda_provider(cfg).build().error_on_failure()])
                .map_err(e)
                .map_err(ort_err("CUDA execution provider for", path))?;
        }
        ExecutionProvider::Tensorrt => {
            std::fs::create_dir_all(&cfg.trt_cache_dir).map_err(|x| {
                EngineError::Runtime(format!(
                    "TensorRT cache dir {}: {x}",
                    cfg.trt_cache_dir.display()
                ))
            })?;
            let cache = cfg.trt_cache_dir.display().to_string();
            let mut trt = ep::TensorRT::default()
                .with_device_id(cfg.device_id)
                .with_fp16(cfg.trt_fp16)
                .with_engine_cache(true)
                .with_engine_cache_path(&cache)
                .with_timing_cache(true)
                .with_timing_cache_path(&cache);
            if let (Some(limits), Some((_, spec))) = (&cfg.trt_shapes, graph) {
                let p = super::profiles::profile(spec, limits).map_err(|e| {
                    EngineError::Runtime(format!("TensorRT profile of {}: {e}", path.display()))
                })?;
                if !p.is_empty() {
                    // engines of other limits or precision keep their own files in a shared cache
                    let prefix = format!(
                        "{}_{}_{}",
                        spec.file.trim_end_matches(".onnx"),
                        if cfg.trt_fp16 { "fp16" } else { "fp32" },
                        p.key()
                    );
                    tracing::info!(graph = %spec.file, min = %p.min, opt = %p.opt, max = %p.max, "TensorRT profile");
                    trt = trt
                        .with_profile_min_shapes(&p.min)
                        .with_profile_opt_shapes(&p.opt)
                        .with_profile_max_shapes(&p.max)
                        .with_engine_cache_prefix(prefix);
                }
            }
            b = b
                .with_execution_providers([
                    trt.build().error_on_failure(),
                    cuda_provider(cfg).build().error_on_failure(),
                ])
                .map_err(e)
                .map_err(ort_err("TensorRT execution provider for", path))?;
        }
        ExecutionProvider::Openvino => {
            use ort::ep::ArbitrarilyConfigurableExecutionProvider;
            let hint = match cfg.precision {
                InferencePrecision::Bf16 => "bf16",
                _ => "f32",
            };
            let mut ov = ep::OpenVINO::default()
                .with_device_type("CPU")
                .with_num_threads(cfg.openvino_threads);
            if cfg.openvino_streams > 0 {
                ov = ov.with_num_streams(cfg.openvino_streams);
            }
            // The `precision` option alone does not turn bf16 on for the CPU device; the plugin's
            // own INFERENCE_PRECISION_HINT does.
            ov = ov.with_arbitrary_config(
                "load_config",
                format!(r#"{{"CPU":{{"INFERENCE_PRECISION_HINT":"{hint}"}}}}"#),
            );
            b = b
                .with_execution_providers([ov.build().error_on_failure()])
                .map_err(e)
                .map_err(ort_err("OpenVINO execution provider for", path))?;
        }
    }
    // Whatever the provider, the CPU arena setting is ONNX Runtime's session option (the CPU
    // provider's registration only sets it): with the arena, every session keeps its largest run's
    // CPU tensors for its whole life; OpenVINO's plugin allocates through its own allocator.
    b = b
        .with_execution_providers([ep::CPU::default()
            .with_arena_allocator(cfg.cpu_arena != CpuArena::Off)
            .build()])
        .map_err(e)
        .map_err(ort_err("CPU memory arena for", path))?;
    if cfg.cpu_arena == CpuArena::Shrink {
        b = b
            .with_env_allocators()
            .map_err(e)
            .map_err(ort_err("the environment's CPU arena for", path))?;
    }
    if cfg.disallow_cpu_fallback && cfg.provider != ExecutionProvider::Cpu {
        b = b
            .with_disable_cpu_fallback()
            .map_err(e)
            .map_err(ort_err("disable CPU fallback for", path))?;
    }
    Ok(b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn precision_auto_is_bf16_only_for_openvino_on_bf16_hardware() {
        use ExecutionProvider::*;
        use InferencePrecision::*;
        let bf16 = CpuClass {
            bf16: true,
            vnni: true,
            amx_int8: false,
        };
        let avx2 = CpuClass::default();
        let (int8, none): (&[&str], &[&str]) = (&["featnet", "segnet"], &[]);
        let p = |pr, asked, cpu, graphs| resolve_precision(pr, asked, cpu, graphs).unwrap().0;
        assert_eq!(p(Openvino, Auto, bf16, none), Bf16);
        assert_eq!(p(Openvino, Auto, avx2, none), F32);
        assert_eq!(p(Cpu, Auto, bf16, none), F32);
        assert_eq!(p(Openvino, F32, bf16, none), F32);
        assert_eq!(p(Openvino, Bf16, avx2, none), Bf16);
        let e = resolve_precision(Cpu, Bf16, bf16, none)
            .unwrap_err()
            .to_string();
        assert!(e.contains("needs --execution-provider openvino"), "{e}");
        // auto never picks int8, and says why where the bundle has it
        for cpu in [bf16, avx2] {
            assert_ne!(p(Openvino, Auto, cpu, int8), Int8);
        }
        let (_, why) = resolve_precision(Openvino, Auto, avx2, int8).unwrap();
        assert!(why.contains("AVX2") && why.contains("int8"), "{why}");
        // int8 where it runs, and only with the bundle's int8 graphs
        assert_eq!(p(Openvino, Int8, avx2, int8), Int8);
        assert_eq!(p(Cpu, Int8, avx2, int8), Int8);
        let (_, why) = resolve_precision(Cpu, Int8, avx2, int8).unwrap();
        assert!(why.ends_with("int8: featnet, segnet"), "{why}");
        let e = resolve_precision(Cpu, Int8, avx2, none)
            .unwrap_err()
            .to_string();
        assert!(e.contains("int8 graphs"), "{e}");
        let e = resolve_precision(Cuda, Int8, avx2, int8)
            .unwrap_err()
            .to_string();
        assert!(e.contains("openvino or cpu"), "{e}");
    }

    #[test]
    fn int8_hardware_is_read_from_the_cpu_flags() {
        let c = CpuClass::from_cpuinfo("flags : fpu avx2 avx512f avx512_vnni avx512_bf16\n");
        assert!(c.bf16 && c.vnni && !c.amx_int8);
        let c = CpuClass::from_cpuinfo("flags : fpu avx2 avx_vnni amx_int8 amx_bf16\n");
        assert!(c.bf16 && c.vnni && c.amx_int8);
        assert_eq!(
            CpuClass::from_cpuinfo("flags : fpu avx2 fma\n"),
            CpuClass::default()
        );
    }

    #[test]
    fn bf16_hardware_is_read_from_the_cpu_flags() {
        assert!(cpu_flags_have_bf16(
            "processor: 0\nflags\t\t: fpu sse avx512f amx_bf16 amx_tile\n"
        ));
        assert!(cpu_flags_have_bf16("flags : fpu avx512_bf16\n"));
        assert!(!cpu_flags_have_bf16("flags : fpu avx512f avx512_vnni\n"));
        assert!(!cpu_flags_have_bf16(""));
    }
}
