//! ONNX Runtime: finding the shared library, the process environment (one global intra-op thread
//! pool shared by every session, so concurrent stages do not fight over cores) and session building
//! with the configured execution provider.

use std::path::{Path, PathBuf};

use ort::environment::{Environment, GlobalThreadPoolOptions};
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;

use super::EngineError;
use crate::config::{Config, ExecutionProvider};

/// The ONNX Runtime version the server is built against (ort 2.0.0-rc.15, api-31).
pub const ORT_VERSION: &str = "1.31.1";
const LIB_NAMES: &[&str] = &[
    "libonnxruntime.so.1.31.1",
    "libonnxruntime.so.1",
    "libonnxruntime.so",
];

/// Where the library is looked for, in order: `--ort-lib`, `ORT_DYLIB_PATH`, the project's copy
/// (`make ort` puts it in `.cache/onnxruntime/` of the checkout), next to the executable, and
/// `/opt/onnxruntime/lib` (the container images).
pub fn locate_library(flag: Option<&Path>) -> Result<PathBuf, EngineError> {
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
    let mut dirs: Vec<PathBuf> = vec![PathBuf::from(".cache/onnxruntime")];
    if let Ok(exe) = std::env::current_exe() {
        if let Some(parent) = exe.parent() {
            dirs.push(parent.to_path_buf());
        }
        for dir in exe.ancestors().skip(1).take(4) {
            dirs.push(dir.join(".cache/onnxruntime"));
        }
    }
    dirs.push(PathBuf::from("/opt/onnxruntime/lib"));
    for d in &dirs {
        for n in LIB_NAMES {
            let p = d.join(n);
            if p.is_file() {
                return Ok(p);
            }
        }
    }
    Err(EngineError::Runtime(format!(
        "ONNX Runtime {ORT_VERSION} was not found (looked for {} in {}). Install the project's copy with `make ort` \
         (it unpacks libonnxruntime.so.{ORT_VERSION} from the onnxruntime=={ORT_VERSION} wheel on PyPI into .cache/onnxruntime/), \
         or pass --ort-lib / set ORT_DYLIB_PATH to the library file",
        LIB_NAMES[0],
        dirs.iter().map(|d| d.display().to_string()).collect::<Vec<_>>().join(", ")
    )))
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
    pub device_id: i32,
    pub disallow_cpu_fallback: bool,
    pub trt_cache_dir: PathBuf,
    pub trt_fp16: bool,
}

impl SessionConfig {
    pub fn from_config(c: &Config) -> Self {
        SessionConfig {
            provider: c.execution_provider,
            device_id: c.device_id,
            disallow_cpu_fallback: c.disallow_cpu_fallback,
            trt_cache_dir: c.trt_cache_dir.clone(),
            trt_fp16: c.trt_fp16,
        }
    }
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
    cfg: &SessionConfig,
) -> Result<Session, EngineError> {
    use ort::ep;
    let e = |x: ort::Error<_>| x.to_string();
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
                .with_execution_providers([ep::CUDA::default()
                    .with_device_id(cfg.device_id)
                    .build()
                    .error_on_failure()])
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
            b = b
                .with_execution_providers([
                    ep::TensorRT::default()
                        .with_device_id(cfg.device_id)
                        .with_fp16(cfg.trt_fp16)
                        .with_engine_cache(true)
                        .with_engine_cache_path(&cache)
                        .with_timing_cache(true)
                        .with_timing_cache_path(&cache)
                        .build()
                        .error_on_failure(),
                    ep::CUDA::default()
                        .with_device_id(cfg.device_id)
                        .build()
                        .error_on_failure(),
                ])
                .map_err(e)
                .map_err(ort_err("TensorRT execution provider for", path))?;
        }
    }
    if cfg.disallow_cpu_fallback && cfg.provider != ExecutionProvider::Cpu {
        b = b
            .with_disable_cpu_fallback()
            .map_err(e)
            .map_err(ort_err("disable CPU fallback for", path))?;
    }
    b.commit_from_file(path)
        .map_err(|x| x.to_string())
        .map_err(ort_err("cannot load graph", path))
}
