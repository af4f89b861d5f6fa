//! The gRPC API (tonic): `bi3d.v1.Depth` (Estimate, StreamEstimate, GetModel), `grpc.health.v1`
//! tied to readiness, and server reflection so `grpcurl` works without the .proto file.

pub mod codec;
pub mod convert;
mod stream;

use std::sync::Arc;
use std::time::Duration;

use bi3d_api::proto as pb;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::TraceLayer;

use crate::config::Config;
use crate::error::ServiceError;
use crate::net::{self, Conn};
use crate::service::{Admit, Call, Output, Service, Transport, Work};

/// Generated service and client stubs (messages live in `bi3d_api::proto`).
pub mod pb_service {
    #![allow(clippy::all)]
    tonic::include_proto!("bi3d.v1");
}

pub use pb_service::depth_client::DepthClient;
use pb_service::depth_server::{Depth, DepthServer};

pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("bi3d_descriptor");

/// Stream limits from the configuration.
#[derive(Debug, Clone, Copy)]
pub struct StreamLimits {
    pub default_inflight: usize,
    pub max_inflight: usize,
    /// How long a new stream may take to send its config.
    pub config_timeout: Duration,
}

pub struct DepthService {
    service: Arc<Service>,
    limits: StreamLimits,
    stop: CancellationToken,
}

#[tonic::async_trait]
impl Depth for DepthService {
    async fn estimate(
        &self,
        request: Request<pb::EstimateRequest>,
    ) -> Result<Response<pb::EstimateResponse>, Status> {
        let req = request.into_inner();
        let service = &self.service;
        let work = req
            .params
            .as_ref()
            .ok_or(bi3d_api::RequestError::MissingParameter(
                "params",
                "set params.mode and its parameters",
            ))
            .and_then(convert::params)
            .map_err(ServiceError::from)
            .and_then(|p| service.validate(&p))
            .map(Work::Depth);
        let output = match &req.params {
            Some(p) if convert::encoded_output(p) => Output::Encoded,
            _ => Output::Arrays,
        };
        let call = Call {
            transport: Transport::Grpc,
            output,
            admit: Admit::Refuse,
        };
        let limit = service.size_limit;
        let (left, right) = (req.left, req.right);
        let mode = work.as_ref().map_or("unknown", Work::mode_label);
        let answer = service
            .begin(call, mode)
            .run(work, move || {
                convert::pair(left.as_ref(), right.as_ref(), limit)
            })
            .await
            .map_err(|e| e.to_status())?;
        Ok(Response::new(convert::response(&answer)))
    }

    type StreamEstimateStream = stream::ResponseStream;

    async fn stream_estimate(
        &self,
        request: Request<tonic::Streaming<pb::StreamRequest>>,
    ) -> Result<Response<Self::StreamEstimateStream>, Status> {
        let slot = self.service.open_stream().map_err(|e| e.to_status())?;
        let out = stream::start(
            self.service.clone(),
            request.into_inner(),
            self.limits,
            slot,
            self.stop.clone(),
        )
        .await?;
        Ok(Response::new(out))
    }

    async fn get_model(
        &self,
        _: Request<pb::GetModelRequest>,
    ) -> Result<Response<pb::ModelInfo>, Status> {
        let summary = self.service.model_summary();
        let s = &summary;
        let head = s.binary.as_ref().or(s.continuous.as_ref());
        Ok(Response::new(pb::ModelInfo {
            name: s.name.clone(),
            description: s.description.clone(),
            modes: s.modes.clone(),
            feature_stride: s.feature_stride,
            max_disparity_px: s.max_disparity_px,
            pad_multiple: s.pad_multiple,
            plane_step_px: head.map_or(0, |h| h.plane_step_px),
            max_levels: s.binary.as_ref().and_then(|b| b.max_levels).unwrap_or(0),
            shared_trunk: s.shared_trunk,
            execution_provider: s.execution_provider.clone(),
            inference_precision: s.inference_precision.clone(),
            inference_precision_rule: s.inference_precision_rule.clone(),
            stage_io: s.stage_io.clone(),
            pair_cost: s.pair_cost.clone(),
            segrefine: s.segrefine.clone(),
            segnet_canvas: s.segnet_canvas.clone(),
            calibration: s.calibration.clone(),
            server_version: env!("CARGO_PKG_VERSION").to_string(),
            card_url: s.card.clone().unwrap_or_default(),
            limits: Some(pb::ModelLimits {
                max_pixels: s.limits.max_pixels,
                max_body_bytes: s.limits.max_body_bytes,
                memory_budget_bytes: s.limits.memory_budget_bytes,
                memory_budget_rule: s.limits.memory_budget_rule.clone(),
                device_memory_budget_bytes: s.limits.device_memory_budget_bytes,
            }),
            formats: s
                .formats
                .iter()
                .map(|(mode, formats)| pb::ModeFormats {
                    mode: mode.clone(),
                    formats: formats.iter().map(|f| f.format.clone()).collect(),
                })
                .collect(),
            cost_model: s
                .cost_model
                .iter()
                .map(|c| pb::CostEntry {
                    padded_height: c.padded[0],
                    padded_width: c.padded[1],
                    head: c.head.clone(),
                    fixed_ms: c.fixed_ms,
                    per_plane_ms: c.per_plane_ms,
                    samples: c.samples,
                })
                .collect(),
            queue_factor: s.queue_factor,
            budget_margin: s.budget_margin,
        }))
    }
}

/// Serves gRPC on `listener` until `stop` fires; then streams finish their in-flight frames and end.
pub async fn serve(
    service: Arc<Service>,
    listener: TcpListener,
    config: Config,
    stop: CancellationToken,
) -> anyhow::Result<()> {
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter
        .set_service_status("", tonic_health::ServingStatus::NotServing)
        .await;
    reporter
        .set_not_serving::<DepthServer<DepthService>>()
        .await;
    // both reflection versions: grpcurl before 1.9 and Python's grpcio-reflection speak v1alpha only
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection().build_v1()?;
    let reflection_v1alpha = reflection().build_v1alpha()?;
    let limits = StreamLimits {
        default_inflight: config.stream_inflight,
        max_inflight: config.stream_max_inflight,
        config_timeout: Duration::from_secs(config.stream_config_timeout_s),
    };
    let depth = DepthService {
        service: service.clone(),
        limits,
        stop: stop.clone(),
    };
    let max = config.grpc_max_message_bytes;
    let depth = DepthServer::new(depth)
        .max_decoding_message_size(max)
        .max_encoding_message_size(max);

    // grpc.health.v1 follows readiness (warm-up, draining)
    let watcher = {
        let service = service.clone();
        let stop = stop.clone();
        tokio::spawn(async move {
            let mut last = None;
            loop {
                let ready = service.is_ready() && !stop.is_cancelled();
                if last != Some(ready) {
                    let status = if ready {
                        tonic_health::ServingStatus::Serving
                    } else {
                        tonic_health::ServingStatus::NotServing
                    };
                    reporter.set_service_status("", status).await;
                    if ready {
                        reporter.set_serving::<DepthServer<DepthService>>().await;
                    } else {
                        reporter
                            .set_not_serving::<DepthServer<DepthService>>()
                            .await;
                    }
                    last = Some(ready);
                }
                if stop.is_cancelled() {
                    break;
                }
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_millis(200)) => {}
                    _ = stop.cancelled() => {}
                }
            }
        })
    };

    let c = config.connection_options();
    let doors = net::Listener::new("grpc", c.max_connections, c.deadlines, &service.metrics);
    let incoming = futures::stream::unfold((listener, doors), |(listener, doors)| async move {
        let conn = doors.accept(&listener).await?;
        Some((Ok::<_, std::io::Error>(conn), (listener, doors)))
    });
    let r = tonic::transport::Server::builder()
        // a client's x-request-id is kept only when it is short and plain (else a new one is made)
        .layer(tower::util::MapRequestLayer::new(
            crate::telemetry::scrub_request_id::<tonic::body::Body>,
        ))
        // every call has an id (the client's x-request-id, or a new UUID) in its span and in the
        // response metadata
        .layer(SetRequestIdLayer::x_request_id(MakeRequestUuid))
        .layer(
            TraceLayer::new_for_grpc()
                .make_span_with(crate::telemetry::request_span)
                .on_request(())
                .on_failure(()),
        )
        .layer(PropagateRequestIdLayer::x_request_id())
        // a call is its connection's request in progress until its answer ends (`net`)
        .layer(net::Track::layer())
        .layer(tower::util::MapResponseLayer::new(
            framing_errors_are_the_clients,
        ))
        .http2_keepalive_interval(c.keepalive)
        .http2_keepalive_timeout(Some(c.keepalive_timeout))
        .http2_adaptive_window(Some(true))
        .add_service(health)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(depth)
        .serve_with_incoming_shutdown(incoming, async move { stop.cancelled().await })
        .await;
    let _ = watcher.await;
    r.map_err(|e| anyhow::anyhow!("gRPC server: {e}"))
}

/// What tonic answers INTERNAL before a handler runs, though the client sent it: a message cut short,
/// a unary call without its message, a compressed message without a `grpc-encoding`. (A message
/// that is not protobuf is the codec's, already INVALID_ARGUMENT.)
const FRAMING_ERRORS: [(&str, &str); 3] = [
    (
        "Unexpected EOF decoding stream",
        "the request body ends inside a gRPC message (truncated): send each message's 5-byte header and all the bytes it declares",
    ),
    (
        "Missing request message",
        "the request body holds no message: a unary call sends exactly one",
    ),
    (
        "received message with compressed-flag but no grpc-encoding",
        "a message is flagged compressed but the request has no grpc-encoding header: send it uncompressed (flag 0) or name its encoding",
    ),
];

/// A failed call's status as tonic wrote it in the headers (a trailers-only answer), with the
/// framing errors of [`FRAMING_ERRORS`] made the client's: INVALID_ARGUMENT and what to send instead.
fn framing_errors_are_the_clients<B>(mut response: http::Response<B>) -> http::Response<B> {
    let h = response.headers();
    if h.get("grpc-status").map(|v| v.as_bytes()) != Some(b"13") {
        return response;
    }
    let message = percent_decoded(h.get("grpc-message").map_or(&b""[..], |v| v.as_bytes()));
    if let Some((_, ours)) = FRAMING_ERRORS.iter().find(|(t, _)| message.contains(t)) {
        let h = response.headers_mut();
        h.insert("grpc-status", http::HeaderValue::from_static("3"));
        // grpc-message is percent-encoded: ours are plain ASCII without '%'
        h.insert("grpc-message", http::HeaderValue::from_static(ours));
    }
    response
}

/// A `grpc-message` as sent (percent-encoded), decoded; bytes that are not UTF-8 become U+FFFD.
fn percent_decoded(v: &[u8]) -> String {
    let hex = |b: u8| (b as char).to_digit(16).map(|d| d as u8);
    let mut out = Vec::with_capacity(v.len());
    let mut i = 0;
    while i < v.len() {
        match (
            v[i],
            v.get(i + 1).copied().and_then(hex),
            v.get(i + 2).copied().and_then(hex),
        ) {
            (b'%', Some(h), Some(l)) => {
                out.push(h << 4 | l);
                i += 3;
            }
            (b, _, _) => {
                out.push(b);
                i += 1;
            }
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

impl tonic::transport::server::Connected for Conn {
    type ConnectInfo = net::ConnInfo;
    fn connect_info(&self) -> Self::ConnectInfo {
        net::ConnInfo {
            remote: self.stream().peer_addr().ok(),
            requests: self.requests(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tonic_framing_errors_become_invalid_argument() {
        let answer = |status: &str, message: &str| {
            http::Response::builder()
                .header("grpc-status", status)
                .header("grpc-message", message)
                .body(())
                .unwrap()
        };
        let r =
            framing_errors_are_the_clients(answer("13", "Unexpected%20EOF%20decoding%20stream."));
        assert_eq!(r.headers()["grpc-status"], "3");
        assert!(r.headers()["grpc-message"]
            .to_str()
            .unwrap()
            .contains("truncated"));
        // INTERNAL for anything else stays the server's
        let r = framing_errors_are_the_clients(answer("13", "internal%20error%3A%20boom"));
        assert_eq!(r.headers()["grpc-status"], "13");
        assert_eq!(percent_decoded(b"a%20b%3A%zz%4"), "a b:%zz%4");
    }
}
