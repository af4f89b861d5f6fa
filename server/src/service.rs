//! The transport-independent service: admission, deadlines, running a request through the
//! pipelines, rendering, and the metrics of every request. HTTP and gRPC decode their own inputs and
//! then call [`Service::execute`].

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use bi3d_api::request::Capabilities;
use bi3d_api::response::{HeadSummary, Limits, StageTimings};
use bi3d_api::{DepthRequest, DepthSummary, Mode, ModelSummary, OutputFormat};
use prometheus_client::metrics::gauge::Gauge;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::codec::decode::RgbImage;
use crate::render::{self, Rendered};
use crate::depth::adaptive::AdaptivePlan;
use crate::depth::{self, DepthResult};
use crate::engine::Engine;
use crate::error::ServiceError;
use crate::metrics::Metrics;

pub struct Service {
    pub engine: Arc<Engine>,
    pub metrics: Arc<Metrics>,
    ready: AtomicBool,
    admission: Arc<Semaphore>,
    max_inflight: usize,
    pub max_pixels: u64,
    pub max_body_bytes: usize,
    default_timeout: Option<Duration>,
    pub summary: ModelSummary,
    pub capabilities: Capabilities,
}

/// Holding one admits one request; dropping it frees the slot and lowers the in-flight gauge.
pub struct Admission {
    _permit: OwnedSemaphorePermit,
    gauge: Gauge,
}

impl Drop for Admission {
    fn drop(&mut self) {
        self.gauge.dec();
    }
}

/// A finished request.
pub struct Answer {
    pub result: DepthResult,
    pub summary: DepthSummary,
    /// `None` when the transport encodes itself (gRPC raw arrays).
    pub rendered: Option<Rendered>,
}

impl Service {
    pub fn new(
        engine: Arc<Engine>,
        metrics: Arc<Metrics>,
        max_inflight: usize,
        max_pixels: u64,
        max_body_bytes: usize,
        default_timeout_ms: u64,
    ) -> Service {
        let bundle = &engine.bundle;
        let m = &bundle.manifest;
        let capabilities = bundle.capabilities();
        let head = |h: &Option<crate::engine::bundle::HeadSpec>, binary: bool| {
            h.as_ref().map(|h| {
                let r = h.rules();
                HeadSummary {
                    plane_step_px: r.plane_step,
                    max_disparity_px: r.max_disparity,
                    range_multiple_px: r.range_multiple,
                    regularization: h.regularization.clone(),
                    max_levels: binary.then(|| r.max_levels()),
                }
            })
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
            onnxruntime: crate::engine::runtime::library_version(),
            provenance: m.provenance.clone(),
            metrics: m.metrics.clone(),
            limits: Limits {
                max_pixels,
                max_body_bytes: max_body_bytes as u64,
            },
        };
        Service {
            engine,
            metrics,
            ready: AtomicBool::new(false),
            admission: Arc::new(Semaphore::new(max_inflight.max(1))),
            max_inflight: max_inflight.max(1),
            max_pixels,
            max_body_bytes,
            default_timeout: (default_timeout_ms > 0)
                .then(|| Duration::from_millis(default_timeout_ms)),
            summary,
            capabilities,
        }
    }

    pub fn is_ready(&self) -> bool {
        self.ready.load(Ordering::Acquire)
    }

    pub fn set_ready(&self, ready: bool) {
        self.ready.store(ready, Ordering::Release);
        self.metrics.set_ready(ready);
    }

    /// Admits one request or refuses at once (never queues without bound).
    pub fn admit(&self, transport: &'static str) -> Result<Admission, ServiceError> {
        if !self.is_ready() {
            return Err(ServiceError::Unavailable(
                "the model is warming up or the server is shutting down".into(),
            ));
        }
        match self.admission.clone().try_acquire_owned() {
            Ok(permit) => {
                let gauge = self.metrics.inflight(transport);
                gauge.inc();
                Ok(Admission {
                    _permit: permit,
                    gauge,
                })
            }
            Err(_) => Err(ServiceError::Overloaded(format!(
                "{} requests in flight, the configured maximum (--max-inflight)",
                self.max_inflight
            ))),
        }
    }

    /// Admits one stream frame, waiting for a slot: streams apply backpressure instead of failing.
    pub async fn admit_wait(&self, transport: &'static str) -> Result<Admission, ServiceError> {
        if !self.is_ready() {
            return Err(ServiceError::Unavailable(
                "the server is shutting down".into(),
            ));
        }
        let permit = self
            .admission
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| ServiceError::Unavailable("closed".into()))?;
        let gauge = self.metrics.inflight(transport);
        gauge.inc();
        Ok(Admission {
            _permit: permit,
            gauge,
        })
    }

    /// Requests currently admitted.
    pub fn inflight(&self) -> usize {
        self.max_inflight
            .saturating_sub(self.admission.available_permits())
    }

    pub fn deadline(&self, request: &DepthRequest) -> Option<Duration> {
        request
            .timeout_ms
            .map(Duration::from_millis)
            .or(self.default_timeout)
    }

    /// Runs a validated request on decoded images. `render` = false leaves encoding to the caller.
    pub async fn execute(
        &self,
        transport: &'static str,
        request: &DepthRequest,
        left: RgbImage,
        right: RgbImage,
        decode_time: Duration,
        render_output: bool,
    ) -> Result<Answer, ServiceError> {
        let started = Instant::now();
        let timeout = self.deadline(request);
        let deadline = timeout.map(|t| started + t);
        let run = depth::estimate(&self.engine, request, &left, &right, deadline);
        let result = match timeout {
            Some(t) => tokio::time::timeout(t, run)
                .await
                .map_err(|_| ServiceError::Timeout(t))?,
            None => run.await,
        }
        .map_err(|e| match ServiceError::from(e) {
            ServiceError::Timeout(_) => ServiceError::Timeout(timeout.unwrap_or_default()),
            other => other,
        })?;
        let t_enc = Instant::now();
        let mut timings = stage_timings(decode_time, &result);
        let model = self.summary.name.clone();
        let max_disp = self.summary.max_disparity_px;
        let format = request.format;
        let calibration = request.calibration;
        let cdf = (request.mode != Mode::Binary).then(|| request.cdf.as_str().to_string());
        let pre = timings.clone();
        let (result, summary, rendered) = tokio::task::spawn_blocking(move || {
            let timings = pre;
            let mut summary = render::summarize(&result, &model, calibration, timings.clone());
            summary.cdf = cdf;
            let rendered = render_output.then(|| {
                let rgb8 = if format == OutputFormat::Color {
                    left.to_rgb8()
                } else {
                    Vec::new()
                };
                render::render(&result, format, &rgb8, max_disp, &summary)
            });
            summary.timings = timings.clone();
            (result, summary, rendered)
        })
        .await
        .map_err(|e| ServiceError::Internal(format!("encoding failed: {e}")))?;
        let encode = t_enc.elapsed();
        timings.encode_ms = ms(encode);
        timings.total_ms = ms(decode_time + started.elapsed());
        let mut summary = summary;
        summary.timings = timings;
        let mode = request.mode.as_str();
        self.metrics.request_stage("decode", decode_time);
        self.metrics
            .request_stage("featnet", result.timings.featnet);
        self.metrics.request_stage("planes", result.timings.planes);
        self.metrics.request_stage("head", result.timings.head);
        self.metrics.request_stage("encode", encode);
        self.metrics.request_done(
            mode,
            transport,
            (decode_time + started.elapsed()).as_secs_f64(),
            result.planes.len(),
            result.timings.planes.as_secs_f64(),
        );
        // JSON re-render with the final timings
        let rendered = match rendered {
            Some(r) if format == OutputFormat::Json => Some(Rendered {
                body: serde_json::to_vec_pretty(&summary).expect("summary serialises"),
                content_type: r.content_type,
            }),
            other => other,
        };
        Ok(Answer {
            result,
            summary,
            rendered,
        })
    }

    /// One adaptive stream frame: selective depth on the plan's range plus its fence plane. Returns the
    /// answer and the fence confidence (`[H·W]`).
    pub async fn execute_adaptive(
        &self,
        plan: &AdaptivePlan,
        left: RgbImage,
        right: RgbImage,
        decode_time: Duration,
        png: bool,
        calibration: Option<bi3d_api::Calibration>,
    ) -> Result<(Answer, Vec<f32>), ServiceError> {
        let started = Instant::now();
        let timeout = self.default_timeout;
        let run = depth::estimate_adaptive(
            &self.engine,
            plan,
            &left,
            &right,
            timeout.map(|t| started + t),
        );
        let frame = match timeout {
            Some(t) => tokio::time::timeout(t, run)
                .await
                .map_err(|_| ServiceError::Timeout(t))?,
            None => run.await,
        }?;
        let result = frame.result;
        let t_enc = Instant::now();
        let mut timings = stage_timings(decode_time, &result);
        let mut summary =
            render::summarize(&result, &self.summary.name, calibration, timings.clone());
        let rendered = png.then(|| {
            render::render(
                &result,
                OutputFormat::Png,
                &[],
                self.summary.max_disparity_px,
                &summary,
            )
        });
        timings.encode_ms = ms(t_enc.elapsed());
        timings.total_ms = ms(decode_time + started.elapsed());
        summary.timings = timings;
        self.metrics.request_done(
            "adaptive",
            "grpc",
            (decode_time + started.elapsed()).as_secs_f64(),
            result.planes.len(),
            result.timings.planes.as_secs_f64(),
        );
        Ok((
            Answer {
                result,
                summary,
                rendered,
            },
            frame.fence_confidence,
        ))
    }

    pub fn record_failure(&self, mode: &'static str, transport: &'static str, err: &ServiceError) {
        self.metrics.request_failed(mode, transport, err.reason());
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

pub fn ms(d: Duration) -> f64 {
    (d.as_secs_f64() * 1e6).round() / 1e3
}
