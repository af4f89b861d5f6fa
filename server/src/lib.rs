//! bi3d-serve: Bi3D stereo depth (binary, quantized, selective, full, adaptive) over HTTP and gRPC
//! on ONNX Runtime.
//!
//! Layers, outermost first, each using only the ones after it (`tools/layers.py` checks it):
//! `http` / `grpc` (transports: translate the wire format, nothing else) -> `config` (the command
//! line, turned into each part's options) -> `service` (admission, the one request pipeline, the
//! request guard that owns every request's metrics) -> `render` (results to bytes and summaries) and
//! `error` (the one error table) -> `depth` (input preparation, mode pipelines, heads, adaptive
//! control) -> `engine` (bundle, sessions, batched stages) -> `batch` (batching policy and workers)
//! -> `codec` (bytes <-> pixels) -> `metrics` (a leaf). This file wires them together.

pub mod batch;
pub mod budget;
pub mod codec;
pub mod config;
pub mod depth;
pub mod engine;
pub mod error;
pub mod grpc;
pub mod http;
pub mod memory;
pub mod metrics;
pub mod net;
pub mod render;
pub mod service;
pub mod telemetry;

use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

use crate::config::{Config, ExecutionProvider};
use crate::engine::runtime;
use crate::engine::{Bundle, Engine};
use crate::metrics::Metrics;
use crate::service::calibration::CalibrationCache;
use crate::service::{Service, ServiceLimits};

pub use crate::engine::bundle::DEFAULT_MODEL;

/// Turns ONNX Runtime's telemetry off for this process: on Linux `DisableTelemetryEvents` (which the
/// engine also calls) does not stop it writing a device id and an event database under
/// `~/.cache/Microsoft` and resolving its collector's host at start-up; its environment switch
/// `ORT_DISABLE_TELEMETRY` does. Call it first in `main`, before any thread starts (changing the
/// environment while another thread reads it is not safe).
pub fn disable_ort_telemetry() {
    std::env::set_var("ORT_DISABLE_TELEMETRY", "1");
}

/// What a calibration is measured with, as the calibration cache's key: this binary (version, size
/// and time), each file of the bundle, the ONNX Runtime library, the CPU (model, flags, the cores
/// this process may use) and the work settings (`Config::work_settings`).
fn calibration_key(config: &Config) -> anyhow::Result<String> {
    fn file(path: &std::path::Path) -> String {
        match std::fs::metadata(path) {
            Ok(m) => {
                let at = m
                    .modified()
                    .ok()
                    .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                    .map(|d| d.as_nanos())
                    .unwrap_or(0);
                format!("{} {} bytes, modified {at}", path.display(), m.len())
            }
            Err(e) => format!("{}: {e}", path.display()),
        }
    }
    let mut key = vec![format!("bi3d-server {}", env!("CARGO_PKG_VERSION"))];
    key.push(file(&std::env::current_exe()?));
    let dir = config.model_dir()?;
    let mut files: Vec<_> = std::fs::read_dir(&dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    files.sort();
    key.extend(files.iter().map(|f| file(f)));
    key.push(file(&runtime::locate_library(
        config.ort_lib.as_deref(),
        config.execution_provider,
    )?));
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    key.push(format!(
        "cpu {}",
        runtime::cpu_model(&cpuinfo).unwrap_or("unknown")
    ));
    key.push(format!(
        "flags {}",
        runtime::cpu_flags(&cpuinfo).collect::<Vec<_>>().join(" ")
    ));
    key.push(format!(
        "cores {}",
        std::thread::available_parallelism().map_or(0, |n| n.get())
    ));
    key.push(config.work_settings());
    Ok(key.join("\n"))
}

/// Loads the bundle and ONNX Runtime and starts the batched stages (blocking; seconds).
pub fn build_service(config: &Config, metrics: Arc<Metrics>) -> anyhow::Result<Arc<Service>> {
    let dir = config.model_dir()?;
    let bundle = Bundle::load(&dir)?;
    let provider = config.execution_provider;
    let (precision, precision_reason) = runtime::resolve_precision(
        provider,
        config.inference_precision,
        runtime::CpuClass::detect(),
        &bundle.precision_graphs("int8"),
    )?;
    let bundle = match precision {
        runtime::InferencePrecision::Int8 => bundle.at_precision("int8")?,
        _ => bundle,
    };
    let lib = runtime::locate_library(config.ort_lib.as_deref(), provider)?;
    let env = runtime::init_environment(&lib, config.intra_threads)?;
    let (arena, why) = config.cpu_arena();
    if arena == runtime::CpuArena::Shrink {
        runtime::register_cpu_arena(&env)?;
    }
    tracing::info!(
        malloc = %memory::malloc_tuning(),
        cpu_arena = ?arena,
        rule = why,
        "host allocators"
    );
    let version = runtime::library_version();
    tracing::info!(
        library = %lib.display(),
        version = %version,
        provider = provider.as_str(),
        precision = precision.as_str(),
        precision_rule = %precision_reason,
        "ONNX Runtime loaded"
    );
    let name = bundle.manifest.name.clone();
    let sessions = config.session_options(precision, &precision_reason, &bundle)?;
    if provider == ExecutionProvider::Tensorrt {
        seed_trt_cache(config)?;
    }
    let engine = Engine::start(
        bundle,
        &env,
        &sessions,
        &config.batch_options(),
        metrics.clone(),
    )?;
    metrics.model_info(&name, provider.as_str(), precision.as_str(), &version);
    let pair_cost = engine.pair_cost;
    let exceptions = match provider {
        ExecutionProvider::Openvino => {
            " (the continuous head on ONNX Runtime's CPU kernels in f32)"
        }
        _ => "",
    };
    let cost_by = match pair_cost {
        engine::ComputedBy::Kernel => "the matching cost is the server's own kernel; ",
        engine::ComputedBy::Graph if provider == ExecutionProvider::Openvino => {
            "the matching cost is its graph on ONNX Runtime's CPU kernels in f32; "
        }
        engine::ComputedBy::Graph => "the matching cost is its graph; ",
        engine::ComputedBy::None => "",
    };
    let refine_by = match engine.segrefine {
        engine::ComputedBy::Kernel => "SegRefine is the server's own kernel; ",
        engine::ComputedBy::Graph => "SegRefine is its graph; ",
        engine::ComputedBy::None => "",
    };
    let canvas_by = match engine.segnet_canvas {
        engine::ComputedBy::Kernel => "SegNet's canvas and cues are the server's own kernel; ",
        engine::ComputedBy::Graph => "SegNet builds its canvas and cues in its graph; ",
        engine::ComputedBy::None => "",
    };
    let stage_io = engine::resident::StageIo::as_str(sessions.device_resident);
    tracing::info!(
        provider = provider.as_str(),
        precision = precision.as_str(),
        stage_io,
        pair_cost = pair_cost.as_str(),
        segrefine = engine.segrefine.as_str(),
        segnet_canvas = engine.segnet_canvas.as_str(),
        "the graphs run on the {} provider in {}{exceptions}; {cost_by}{refine_by}{canvas_by}stage tensors stay in {} memory",
        provider.as_str(),
        precision.as_str(),
        stage_io
    );
    tracing::info!(model = %name, dir = %dir.display(), "model bundle loaded");
    let (memory_budget, memory_budget_rule) = config.memory_budget();
    tracing::info!(
        budget_mib = memory_budget >> 20,
        rule = %memory_budget_rule,
        "host-memory budget (what requests may reserve is known after the warm-up)"
    );
    Ok(Arc::new(Service::new(
        Arc::new(engine),
        metrics,
        ServiceLimits {
            max_inflight: config.max_inflight,
            stream_frame_slots: config.stream_frame_slots,
            max_streams: config.max_streams,
            max_pixels: config.max_pixels,
            max_body_bytes: config.max_body_bytes,
            default_timeout_ms: config.default_timeout_ms,
            max_input: sessions.trt_shapes.as_ref().map(|l| l.max_size),
            device_memory_budget: config.device_memory_budget_mb << 20,
            memory_budget,
            memory_budget_rule,
            rectify_cache_bytes: config.rectify_cache_mb << 20,
        },
    )))
}

/// Copies the engines of `--trt-cache-seed` (built by a `--exit-after-warmup` run) into
/// `--trt-cache-dir`, file by file, each written under a temporary name and renamed, so a pod never
/// reads a half-copied engine and never writes the seed. Files already there are kept.
fn seed_trt_cache(config: &Config) -> anyhow::Result<()> {
    let Some(seed) = &config.trt_cache_seed else {
        return Ok(());
    };
    let dest = &config.trt_cache_dir;
    let entries = match std::fs::read_dir(seed) {
        Ok(e) => e,
        Err(e) => {
            tracing::warn!(seed = %seed.display(), "no TensorRT engines to seed from ({e}); building them");
            return Ok(());
        }
    };
    std::fs::create_dir_all(dest)
        .with_context(|| format!("TensorRT cache dir {}", dest.display()))?;
    let (mut copied, mut kept) = (0, 0);
    for entry in entries {
        let entry = entry?;
        if !entry.file_type()?.is_file() {
            continue;
        }
        let target = dest.join(entry.file_name());
        if target.exists() {
            kept += 1;
            continue;
        }
        let tmp = dest.join(format!(".{}.seeding", entry.file_name().to_string_lossy()));
        std::fs::copy(entry.path(), &tmp)
            .and_then(|_| std::fs::rename(&tmp, &target))
            .with_context(|| format!("seeding {} from {}", target.display(), seed.display()))?;
        copied += 1;
    }
    tracing::info!(seed = %seed.display(), dir = %dest.display(), copied, kept, "TensorRT cache seeded");
    Ok(())
}

/// Resolves on SIGTERM or Ctrl-C. The SIGTERM handler is installed when this is called, not when
/// it is first awaited: as a container's PID 1 the server would otherwise ignore SIGTERM (the
/// kernel drops default-action signals to PID 1) until it first waited for one, and a pod deleted
/// while the model loads or TensorRT builds its engines would wait for SIGKILL.
pub fn shutdown_signal() -> impl std::future::Future<Output = ()> {
    #[cfg(unix)]
    let term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
    async move {
        let ctrl_c = async {
            let _ = tokio::signal::ctrl_c().await;
        };
        #[cfg(unix)]
        let term = async move {
            match term {
                Some(mut s) => {
                    s.recv().await;
                }
                None => std::future::pending::<()>().await,
            }
        };
        #[cfg(not(unix))]
        let term = std::future::pending::<()>();
        tokio::select! {
            _ = ctrl_c => {},
            _ = term => {},
        }
    }
}

/// The whole server: HTTP and gRPC listeners, warm-up, readiness, graceful shutdown on
/// SIGTERM/Ctrl-C (readiness turns false, in-flight requests and streams finish within the grace).
pub async fn run(config: Config) -> anyhow::Result<()> {
    // first: SIGTERM is handled from here on, through loading and warm-up
    let signal = shutdown_signal();
    tokio::pin!(signal);
    config.check()?;
    let metrics = Arc::new(Metrics::new());
    let http_listener = TcpListener::bind(config.http_addr)
        .await
        .with_context(|| format!("binding HTTP {}", config.http_addr))?;
    let grpc_listener = match config.grpc_socket()? {
        Some(a) => Some(
            TcpListener::bind(a)
                .await
                .with_context(|| format!("binding gRPC {a}"))?,
        ),
        None => None,
    };
    let cfg = config.clone();
    let m = metrics.clone();
    let load = tokio::task::spawn_blocking(move || build_service(&cfg, m));
    let service = tokio::select! {
        s = load => s??,
        _ = &mut signal => {
            // the loading thread is abandoned: nothing was served, nothing is lost
            tracing::info!("stopped while loading the model (SIGTERM/Ctrl-C before serving)");
            return Ok(());
        }
    };
    let http_addr = http_listener.local_addr()?;
    let grpc_addr = grpc_listener.as_ref().map(|l| l.local_addr()).transpose()?;
    println!(
        "bi3d-server listening http={http_addr} grpc={}",
        grpc_addr
            .map(|a| a.to_string())
            .unwrap_or_else(|| "off".into())
    );
    tracing::info!(http = %http_addr, grpc = ?grpc_addr, "listening");

    let stop = CancellationToken::new();
    let http = {
        let options = config.http_options();
        let router = http::router(service.clone(), options);
        tokio::spawn(http::serve(
            http_listener,
            router,
            options,
            metrics.clone(),
            stop.clone(),
        ))
    };
    let grpc = grpc_listener.map(|l| {
        tokio::spawn(grpc::serve(
            service.clone(),
            l,
            config.clone(),
            stop.clone(),
        ))
    });

    let warm = {
        let service = service.clone();
        let sizes = config.warmup_sizes()?;
        let upscale = config.warmup_upscale;
        let batching = config.batch_options();
        let cache = match &config.calibration_cache {
            Some(dir) => Some(CalibrationCache::new(dir, calibration_key(&config)?)),
            None => None,
        };
        tokio::spawn(async move {
            // warm-up calls the service directly, before readiness and admission
            let r = service
                .warm_up(&sizes, upscale, &batching, cache.as_ref())
                .await;
            service.set_ready(r.is_ok());
            r
        })
    };

    tokio::select! {
        _ = &mut signal => {}
        r = warm => {
            r??;
            if config.exit_after_warmup {
                tracing::info!("warm-up done; exiting (--exit-after-warmup)");
            } else {
                tracing::info!("ready");
                (&mut signal).await;
            }
        }
    }
    tracing::info!(
        grace_s = config.shutdown_grace_s,
        "shutting down: not ready, draining in-flight work"
    );
    service.set_ready(false);
    if config.drain_delay_s > 0 && !config.exit_after_warmup {
        tokio::time::sleep(Duration::from_secs(config.drain_delay_s)).await;
    }
    stop.cancel();
    let grace = Duration::from_secs(config.shutdown_grace_s);
    let drained = tokio::time::timeout(grace, async {
        let _ = http.await;
        if let Some(g) = grpc {
            let _ = g.await;
        }
    })
    .await;
    if drained.is_err() {
        tracing::warn!("grace period over with work still in flight; exiting");
    }
    let s = service.clone();
    tokio::task::spawn_blocking(move || s.shutdown()).await?;
    tracing::info!("stopped");
    Ok(())
}
