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
use crate::service::{Service, ServiceLimits};

/// The bundle served when `--model` is not given (shipped in `models/`).
pub const DEFAULT_MODEL: &str = "bi3d-small-synth";

/// Turns ONNX Runtime's telemetry off for this process: on Linux `DisableTelemetryEvents` (which the
/// engine also calls) does not stop it writing a device id and an event database under
/// `~/.cache/Microsoft` and resolving its collector's host at start-up; its environment switch
/// `ORT_DISABLE_TELEMETRY` does. Call it first in `main`, before any thread starts (changing the
/// environment while another thread reads it is not safe).
pub fn disable_ort_telemetry() {
    std::env::set_var("ORT_DISABLE_TELEMETRY", "1");
}

/// Loads the bundle and ONNX Runtime and starts the batched stages (blocking; seconds).
pub fn build_service(config: &Config, metrics: Arc<Metrics>) -> anyhow::Result<Arc<Service>> {
    let dir = config.model_dir()?;
    let bundle = Bundle::load(&dir)?;
    let provider = config.execution_provider;
    let precision = runtime::resolve_precision(
        provider,
        config.inference_precision,
        runtime::cpu_has_bf16(),
    )?;
    let lib = runtime::locate_library(config.ort_lib.as_deref(), provider)?;
    let env = runtime::init_environment(&lib, config.intra_threads)?;
    let version = runtime::library_version();
    tracing::info!(
        library = %lib.display(),
        version = %version,
        provider = provider.as_str(),
        precision = precision.as_str(),
        "ONNX Runtime loaded"
    );
    let name = bundle.manifest.name.clone();
    let engine = Engine::start(
        bundle,
        &env,
        &config.session_options(precision),
        &config.batch_options(),
        metrics.clone(),
    )?;
    metrics.model_info(&name, provider.as_str(), precision.as_str(), &version);
    let exceptions = match provider {
        ExecutionProvider::Openvino => {
            " (the matching cost and the continuous head on ONNX Runtime's CPU kernels in f32)"
        }
        _ => "",
    };
    tracing::info!(
        provider = provider.as_str(),
        precision = precision.as_str(),
        "the graphs run on the {} provider in {}{exceptions}",
        provider.as_str(),
        precision.as_str()
    );
    tracing::info!(model = %name, dir = %dir.display(), "model bundle loaded");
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
        },
    )))
}

/// Resolves on SIGTERM or Ctrl-C.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

/// The whole server: HTTP and gRPC listeners, warm-up, readiness, graceful shutdown on
/// SIGTERM/Ctrl-C (readiness turns false, in-flight requests and streams finish within the grace).
pub async fn run(config: Config) -> anyhow::Result<()> {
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
    let service = tokio::task::spawn_blocking(move || build_service(&cfg, m)).await??;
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
        tokio::spawn(http::serve(http_listener, router, options, stop.clone()))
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
        let batching = config.batch_options();
        tokio::spawn(async move {
            // warm-up calls the service directly, before readiness and admission
            let r = service.warm_up(&sizes, &batching).await;
            service.set_ready(r.is_ok());
            r
        })
    };

    tokio::select! {
        _ = shutdown_signal() => {}
        r = warm => {
            r??;
            tracing::info!("ready");
            shutdown_signal().await;
        }
    }
    tracing::info!(
        grace_s = config.shutdown_grace_s,
        "shutting down: not ready, draining in-flight work"
    );
    service.set_ready(false);
    if config.drain_delay_s > 0 {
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
