//! The HTTP API (axum): `POST /depth`, `GET /healthz`, `/readyz`, `/metrics`, `/v1/model`,
//! `/openapi.json` ([`openapi`]), and the page to try it (`GET /`, [`ui`]).

pub mod openapi;
pub mod ui;

use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::extract::multipart::MultipartRejection;
use axum::extract::rejection::QueryRejection;
use axum::extract::{DefaultBodyLimit, Multipart, Query, State};
use axum::http::{header, HeaderMap, HeaderName, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use bi3d_api::{DepthParams, Mode};
use bytes::Bytes;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::TraceLayer;

use crate::codec::decode::{both_views, decode_encoded, RgbImage, SizeLimit};
use crate::config::HttpOptions;
use crate::error::{error_response, ServiceError};
use crate::metrics::Metrics;
use crate::net;
use crate::service::{Admit, Answer, Call, Output, Service, Transport, Work};
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use hyper_util::server::graceful::GracefulShutdown;
use hyper_util::service::TowerToHyperService;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

/// Request heads (request line and headers) larger than this get hyper's 431/414; a query up to it
/// reaches the handler, which answers a too-long one with JSON.
const MAX_HEAD_BYTES: usize = 256 << 10;
/// The longest query string the API reads.
const MAX_QUERY_BYTES: usize = 16 << 10;

/// Serves `router` on `listener` until `stop` fires, then lets open connections finish what they
/// are doing (the caller bounds that by the shutdown grace). At most `max_connections` are open at
/// once (the listener waits for one to close before accepting more), each held to its deadlines
/// until it is useful (`net`), whether it speaks HTTP/1.1 or HTTP/2; an HTTP/1.1 request's head
/// must arrive within `header_timeout`, and bodies within the body timeout (checked by the handler).
/// A client that half-closes its side after its request still reads the answer, and one that closes
/// has its request cancelled (`net::Conn` tells them apart).
pub async fn serve(
    listener: TcpListener,
    router: Router,
    options: HttpOptions,
    metrics: Arc<Metrics>,
    stop: CancellationToken,
) -> anyhow::Result<()> {
    let graceful = GracefulShutdown::new();
    let c = options.connections;
    let doors = net::Listener::new("http", c.max_connections, c.deadlines, &metrics);
    let mut builder = auto::Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(options.header_timeout)
        .max_buf_size(MAX_HEAD_BYTES);
    builder
        .http2()
        .timer(TokioTimer::new())
        .keep_alive_interval(c.keepalive)
        .keep_alive_timeout(c.keepalive_timeout);
    loop {
        let conn = tokio::select! {
            c = doors.accept(&listener) => match c {
                Some(c) => c,
                None => break,
            },
            _ = stop.cancelled() => break,
        };
        let requests = conn.requests();
        let service = net::Begin::new(TowerToHyperService::new(router.clone()), requests);
        // the connection (and its place among max_connections) is dropped when hyper is done with it
        let conn = builder
            .serve_connection_with_upgrades(TokioIo::new(conn), service)
            .into_owned();
        let conn = graceful.watch(conn);
        tokio::spawn(async move {
            let _ = conn.await;
        });
    }
    drop(listener);
    graceful.shutdown().await;
    Ok(())
}

pub fn router(service: Arc<Service>, options: HttpOptions) -> Router {
    let limit = service.max_body_bytes;
    let document = Bytes::from(serde_json::to_vec(&openapi::document()).unwrap_or_default());
    Router::new()
        .merge(ui::routes())
        .route(
            "/openapi.json",
            get(move || async move {
                (
                    [(header::CONTENT_TYPE, "application/json")],
                    document.clone(),
                )
            }),
        )
        .route("/depth", post(depth))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/v1/model", get(model))
        .route("/v1/model/card", get(model_card))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(limit))
        .layer(tower_http::catch_panic::CatchPanicLayer::custom(|_| {
            ServiceError::Internal("the handler panicked; the request was not completed".into())
                .into_response()
        }))
        // outermost last: the id is set (or the client's kept), then the span opened with it, and
        // the id copied onto the response
        .layer(PropagateRequestIdLayer::x_request_id())
        .layer(
            TraceLayer::new_for_http()
                .make_span_with(crate::telemetry::request_span)
                .on_request(())
                .on_failure(()),
        )
        .layer(SetRequestIdLayer::x_request_id(MakeRequestUuid))
        // a client's x-request-id is kept only when it is short and plain (else a new one is made)
        .layer(tower::util::MapRequestLayer::new(
            crate::telemetry::scrub_request_id::<Body>,
        ))
        .layer(axum::Extension(options))
        .with_state(service)
}

async fn healthz() -> impl IntoResponse {
    Json(serde_json::json!({ "status": "alive" }))
}

async fn readyz(State(s): State<Arc<Service>>) -> Response {
    if s.is_ready() {
        Json(serde_json::json!({ "status": "ready", "model": s.summary.name })).into_response()
    } else {
        (
            StatusCode::SERVICE_UNAVAILABLE,
            Json(serde_json::json!({ "status": "not ready" })),
        )
            .into_response()
    }
}

async fn metrics(State(s): State<Arc<Service>>) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        s.metrics.encode(),
    )
        .into_response()
}

async fn model(State(s): State<Arc<Service>>) -> Response {
    Json(s.model_summary()).into_response()
}

/// The served bundle's model card (markdown), as `/v1/model`'s `card` links it.
async fn model_card(State(s): State<Arc<Service>>) -> Response {
    match s.model_card() {
        Some(text) => (
            [(header::CONTENT_TYPE, "text/markdown; charset=utf-8")],
            text.to_string(),
        )
            .into_response(),
        None => error_response(
            StatusCode::NOT_FOUND,
            "not_found",
            "the served bundle has no model card (README.md beside its weights)",
        ),
    }
}

async fn not_found() -> Response {
    error_response(
        StatusCode::NOT_FOUND,
        "not_found",
        "no such endpoint; use POST /depth, GET /healthz, /readyz, /metrics, /v1/model, /openapi.json, or / (the page to try it)",
    )
}

async fn method_not_allowed() -> Response {
    error_response(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        "this endpoint does not take that method; POST /depth, GET for the rest",
    )
}

/// Both views, as uploaded, and the rig's calibration file when one was sent.
struct Upload {
    left: Bytes,
    right: Bytes,
    calib: Option<Bytes>,
    /// The raw cameras' ROS camera_info YAMLs.
    calib_left: Option<Bytes>,
    calib_right: Option<Bytes>,
}

/// The largest calibration file read (the standard ones are a few KB).
const MAX_CALIB_BYTES: usize = 64 << 10;

async fn read_upload(
    multipart: Option<&mut Multipart>,
    rejection: Option<MultipartRejection>,
    limit: usize,
) -> Result<Upload, ServiceError> {
    let Some(mp) = multipart else {
        return Err(ServiceError::Upload {
            code: "bad_upload",
            message: format!(
                "send multipart/form-data with parts left and right ({})",
                rejection.map(|e| e.body_text()).unwrap_or_default()
            ),
        });
    };
    let (mut left, mut right, mut calib) = (None, None, None);
    let (mut calib_left, mut calib_right) = (None, None);
    loop {
        let field = match mp.next_field().await {
            Ok(Some(f)) => f,
            Ok(None) => break,
            Err(e) => return Err(multipart_error(e, limit)),
        };
        let name = field.name().unwrap_or("").to_string();
        let slot = match name.as_str() {
            "left" => &mut left,
            "right" => &mut right,
            "calib" => &mut calib,
            "calib_left" => &mut calib_left,
            "calib_right" => &mut calib_right,
            other => {
                return Err(ServiceError::Upload {
                    code: "unexpected_part",
                    message: format!(
                        "unexpected form part {other:?}; send the parts left and right (and optionally calib, a calibration file, or calib_left and calib_right, the cameras' ROS camera_info YAMLs)"
                    ),
                })
            }
        };
        if slot.is_some() {
            return Err(ServiceError::Upload {
                code: "duplicate_part",
                message: format!("part {name:?} was sent twice"),
            });
        }
        let bytes = field.bytes().await.map_err(|e| multipart_error(e, limit))?;
        if name.starts_with("calib") && bytes.len() > MAX_CALIB_BYTES {
            return Err(ServiceError::Request(bi3d_api::RequestError::Calibration(
                format!(
                    "the {name} part is {} bytes; a calibration file is at most {MAX_CALIB_BYTES}",
                    bytes.len()
                ),
            )));
        }
        *slot = Some(bytes);
    }
    match (left, right) {
        (Some(left), Some(right)) => Ok(Upload {
            left,
            right,
            calib,
            calib_left,
            calib_right,
        }),
        (l, _) => Err(ServiceError::Upload {
            code: "missing_part",
            message: format!(
                "missing form part {}; send -F left=@L.png -F right=@R.png",
                if l.is_none() { "left" } else { "right" }
            ),
        }),
    }
}

fn multipart_error(e: axum::extract::multipart::MultipartError, limit: usize) -> ServiceError {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        ServiceError::BodyTooLarge { limit }
    } else {
        ServiceError::Upload {
            code: "bad_upload",
            message: format!("the multipart body could not be read: {}", e.body_text()),
        }
    }
}

async fn depth(
    State(s): State<Arc<Service>>,
    axum::Extension(options): axum::Extension<HttpOptions>,
    uri: axum::http::Uri,
    request_headers: HeaderMap,
    query: Result<Query<Vec<(String, String)>>, QueryRejection>,
    multipart: Result<Multipart, MultipartRejection>,
) -> Response {
    let query_len = uri.query().map_or(0, str::len);
    let query = if query_len > MAX_QUERY_BYTES {
        Err(ServiceError::QueryTooLong {
            len: query_len,
            limit: MAX_QUERY_BYTES,
        })
    } else {
        query.map_err(|e| ServiceError::Upload {
            code: "bad_query",
            message: e.body_text(),
        })
    };
    let params = query.and_then(|Query(pairs)| {
        Ok(DepthParams::from_pairs(
            pairs.iter().map(|(k, v)| (k.as_str(), v.as_str())),
        )?)
    });
    let mode = params
        .as_ref()
        .ok()
        .and_then(|p| p.mode.as_deref())
        .and_then(|m| Mode::parse(m).ok())
        .map_or("unknown", |m| m.as_str());
    let (mut mp, rejection) = match multipart {
        Ok(m) => (Some(m), None),
        Err(e) => (None, Some(e)),
    };
    let call = Call {
        transport: Transport::Http,
        output: Output::Encoded,
        admit: Admit::Refuse,
    };
    let pending = s.begin(call, mode);
    let (limit, size, timeout) = (s.max_body_bytes, s.size_limit, options.body_timeout);
    // a body declared over the limit is refused before a byte of it is waited for
    let declared = request_headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok());
    if declared.is_some_and(|n| n > limit as u64) {
        return pending
            .refuse(ServiceError::BodyTooLarge { limit })
            .into_response();
    }
    // the parameters are checked before the body is read, and validated once it is there (a calib
    // part is part of them)
    let body = match params {
        Err(e) => Err(e),
        Ok(params) => tokio::time::timeout(timeout, read_upload(mp.as_mut(), rejection, limit))
            .await
            .map_err(|_| ServiceError::BodyTimeout(timeout))
            .and_then(|upload| Ok((params, upload?))),
    };
    let answer = match body {
        Err(e) => Err(pending.refuse(e)),
        Ok((params, upload)) => {
            let work = with_calibration_file(params, &upload)
                .and_then(|p| s.validate(&p))
                .map(Work::Depth);
            pending
                .run(work, move || decode_upload(&upload, size))
                .await
        }
    };
    match answer {
        Ok(answer) => respond(&s, answer),
        Err(e) => {
            // a body that timed out is not waited for again
            if let (Some(mp), false) = (mp.as_mut(), matches!(e, ServiceError::BodyTimeout(_))) {
                drain(mp).await;
            }
            e.into_response()
        }
    }
}

/// The parameters with the upload's calibration parts read into them: a `calib` file (and the raw
/// cameras where it has them), or the cameras' `calib_left` and `calib_right` camera_info YAMLs.
fn with_calibration_file(
    mut params: DepthParams,
    upload: &Upload,
) -> Result<DepthParams, ServiceError> {
    use bi3d_api::{calib, cameras::StereoCameras, RequestError};
    match (&upload.calib, &upload.calib_left, &upload.calib_right) {
        (None, None, None) => {}
        (Some(_), Some(_), _) | (Some(_), _, Some(_)) => {
            return Err(RequestError::Conflict("calib", "calib_left/calib_right").into())
        }
        (Some(file), None, None) => {
            let file = calib::read(file)?;
            params.calibration_file = Some(file.calibration);
            params.cameras = file.cameras.map(Arc::new);
        }
        (None, Some(left), Some(right)) => {
            params.cameras = Some(Arc::new(StereoCameras::new(
                calib::camera_info("calib_left", left)?,
                calib::camera_info("calib_right", right)?,
            )?));
        }
        (None, _, _) => {
            return Err(RequestError::Calibration(
                "send both calib_left and calib_right (each camera's camera_info YAML), or neither"
                    .into(),
            )
            .into())
        }
    }
    Ok(params)
}

fn decode_upload(upload: &Upload, size: SizeLimit) -> Result<(RgbImage, RgbImage), ServiceError> {
    both_views(
        || Ok::<_, ServiceError>(decode_encoded(&upload.left, "left", size)?),
        || Ok(decode_encoded(&upload.right, "right", size)?),
    )
}

/// Reads and discards what is left of a rejected upload (at most the body limit, for at most a few
/// seconds), so a client that is still sending reads the error answer instead of a reset
/// connection. A body over the limit cannot be drained past it: such a client may see the
/// connection close while it sends.
async fn drain(mp: &mut Multipart) {
    let _ = tokio::time::timeout(Duration::from_secs(5), async {
        while let Ok(Some(mut field)) = mp.next_field().await {
            while let Ok(Some(_)) = field.chunk().await {}
        }
    })
    .await;
}

/// A budget as the client wrote it: `250`, `99.5`.
fn fmt_ms(v: f64) -> String {
    if v.fract() == 0.0 {
        format!("{}", v as u64)
    } else {
        format!("{v}")
    }
}

fn respond(s: &Service, answer: Answer) -> Response {
    let Answer {
        summary, encoded, ..
    } = answer;
    let Some(rendered) = encoded else {
        return ServiceError::Internal("nothing was rendered".into()).into_response();
    };
    let mut headers = HeaderMap::new();
    headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static(rendered.content_type),
    );
    let mut put = |name: &'static str, value: String| {
        if let Ok(v) = HeaderValue::from_str(&value) {
            headers.insert(HeaderName::from_static(name), v);
        }
    };
    let t = &summary.timings;
    put("x-bi3d-model", s.summary.name.clone());
    put("x-bi3d-mode", summary.mode.clone());
    put(
        "x-bi3d-size",
        format!("{}x{}", summary.width, summary.height),
    );
    put(
        "x-bi3d-planes",
        summary
            .planes_px
            .iter()
            .map(|p| p.to_string())
            .collect::<Vec<_>>()
            .join(","),
    );
    if let Some([a, b]) = summary.range_px {
        put("x-bi3d-range", format!("{a},{b}"));
    }
    if let Some(cdf) = &summary.cdf {
        put("x-bi3d-cdf", cdf.clone());
    }
    if let Some(head) = &summary.head {
        put("x-bi3d-head", head.clone());
    }
    if let Some(u) = &summary.uncertainty {
        put("x-bi3d-uncertainty-p50-px", format!("{:.3}", u.p50_px));
        put("x-bi3d-density", format!("{:.4}", u.density));
        if let Some(b) = u.bound_px {
            // exactly the bound applied (a σ in float32, printed to round-trip)
            put("x-bi3d-uncertainty-bound-px", (b as f32).to_string());
        }
    }
    if let Some(f) = summary.undecided_fraction {
        put("x-bi3d-undecided-fraction", format!("{f:.4}"));
    }
    if let Some(u) = summary.upscale {
        put("x-bi3d-upscale", u.to_string());
    }
    if let Some([lo, hi]) = rendered.color_range {
        put("x-bi3d-color-range", format!("{lo:.2},{hi:.2}"));
    }
    put("x-bi3d-decode-ms", format!("{:.3}", t.decode_ms));
    put("x-bi3d-featnet-ms", format!("{:.3}", t.featnet_ms));
    put("x-bi3d-planes-ms", format!("{:.3}", t.planes_ms));
    put("x-bi3d-head-ms", format!("{:.3}", t.head_ms));
    put("x-bi3d-encode-ms", format!("{:.3}", t.encode_ms));
    put("x-bi3d-queue-ms", format!("{:.3}", t.queue_ms));
    put("x-bi3d-total-ms", format!("{:.3}", t.total_ms));
    if let Some(b) = &summary.budget {
        put("x-bi3d-budget-ms", fmt_ms(b.budget_ms));
        put("x-bi3d-predicted-ms", format!("{:.1}", b.predicted_ms));
        put("x-bi3d-queued-ms", format!("{:.1}", b.queued_ms));
        put("x-bi3d-actual-ms", format!("{:.1}", b.actual_ms));
        put("x-bi3d-planes-asked", b.planes_asked.to_string());
        put("x-bi3d-planes-used", b.planes_used.to_string());
        if let Some(step) = b.step_px {
            put("x-bi3d-step-px", step.to_string());
        }
        if let Some(s) = b.upscale_asked {
            put("x-bi3d-upscale-asked", s.to_string());
        }
    }
    (StatusCode::OK, headers, Body::from(rendered.body)).into_response()
}
