//! The service's error: every failure of a request, with one mapping to HTTP (status + JSON body)
//! and one to gRPC (status code + message), so both transports say the same thing.

use std::time::Duration;

use bi3d_api::RequestError;
use thiserror::Error;

use crate::batch::StageError;
use crate::codec::decode::DecodeError;

#[derive(Debug, Error)]
pub enum ServiceError {
    #[error(transparent)]
    Request(#[from] RequestError),
    #[error(transparent)]
    Decode(#[from] DecodeError),
    /// Malformed upload (multipart structure, missing/extra parts).
    #[error("{message}")]
    Upload { code: &'static str, message: String },
    #[error("the request body is larger than the limit of {limit} bytes; raise --max-body-bytes or send smaller images")]
    BodyTooLarge { limit: usize },
    #[error("the query string is {len} bytes, over the limit of {limit}")]
    QueryTooLong { len: usize, limit: usize },
    #[error("the request body did not arrive within {0:?} (--body-timeout-s)")]
    BodyTimeout(Duration),
    #[error("the server is at capacity ({0}); retry after a moment")]
    Overloaded(String),
    #[error("the request did not finish within its deadline of {0:?}")]
    Timeout(Duration),
    /// Not even the cheapest plan of a budgeted request is predicted to finish in time.
    #[error("{message}")]
    BudgetTooSmall {
        message: String,
        predicted_min_ms: f64,
    },
    /// The request's stage tensors alone need more than the whole memory budget.
    #[error("at {height}x{width} (padded) with {planes} planes this request's stage tensors need {need_mib:.1} MiB, over the server's budget of {budget_mib:.1} MiB (--device-memory-budget-mb); send a smaller image or fewer planes")]
    OverMemoryBudget {
        height: u32,
        width: u32,
        planes: usize,
        need_mib: f64,
        budget_mib: f64,
    },
    /// The request's predicted peak host memory alone is over what the host-memory budget leaves
    /// for requests.
    #[error("at {height}x{width} (padded) with {planes} planes this request is predicted to need {need_mib:.0} MiB of host memory at its peak, over the {for_requests_mib:.0} MiB that the server's budget of {budget_mib:.0} MiB (--memory-budget-mb) leaves for requests beside the idle server; send a smaller image or fewer planes")]
    OverHostMemory {
        height: u32,
        width: u32,
        planes: usize,
        need_mib: f64,
        for_requests_mib: f64,
        budget_mib: f64,
    },
    #[error("the request was cancelled")]
    Cancelled,
    #[error("the server is not ready: {0}")]
    Unavailable(String),
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<StageError> for ServiceError {
    fn from(e: StageError) -> Self {
        match e {
            StageError::Cancelled => ServiceError::Cancelled,
            StageError::DeadlineExceeded => ServiceError::Timeout(Duration::ZERO),
            StageError::ShuttingDown => ServiceError::Unavailable("shutting down".into()),
            StageError::QueueFull { .. } => ServiceError::Overloaded(e.to_string()),
            StageError::Runtime(m) => ServiceError::Internal(m),
        }
    }
}

impl ServiceError {
    /// Stable machine-readable code (the JSON body's `error.code`, the gRPC message prefix).
    pub fn code(&self) -> &'static str {
        match self {
            ServiceError::Request(e) => e.code(),
            ServiceError::Decode(e) => e.code(),
            ServiceError::Upload { code, .. } => code,
            ServiceError::BodyTooLarge { .. } => "body_too_large",
            ServiceError::BodyTimeout(_) => "body_timeout",
            ServiceError::QueryTooLong { .. } => "query_too_long",
            ServiceError::Overloaded(_) => "overloaded",
            ServiceError::Timeout(_) => "deadline_exceeded",
            ServiceError::BudgetTooSmall { .. } => "budget_too_small",
            ServiceError::OverMemoryBudget { .. } | ServiceError::OverHostMemory { .. } => {
                "over_memory_budget"
            }
            ServiceError::Cancelled => "cancelled",
            ServiceError::Unavailable(_) => "unavailable",
            ServiceError::Internal(_) => "internal",
        }
    }

    /// The `reason` label of the failure counter.
    pub fn reason(&self) -> &'static str {
        match self {
            ServiceError::Decode(
                DecodeError::TooLarge { .. } | DecodeError::OverProfile { .. },
            ) => "too_large",
            ServiceError::Request(_) | ServiceError::Decode(_) | ServiceError::Upload { .. } => {
                "bad_request"
            }
            ServiceError::BodyTooLarge { .. }
            | ServiceError::OverMemoryBudget { .. }
            | ServiceError::OverHostMemory { .. } => "too_large",
            ServiceError::BodyTimeout(_) | ServiceError::QueryTooLong { .. } => "bad_request",
            ServiceError::Overloaded(_) => "overloaded",
            ServiceError::Timeout(_) => "timeout",
            ServiceError::BudgetTooSmall { .. } => "budget_too_small",
            ServiceError::Cancelled => "cancelled",
            ServiceError::Unavailable(_) => "unavailable",
            ServiceError::Internal(_) => "internal",
        }
    }

    pub fn http_status(&self) -> axum::http::StatusCode {
        use axum::http::StatusCode as S;
        match self {
            ServiceError::Request(_) | ServiceError::Upload { .. } => S::BAD_REQUEST,
            ServiceError::Decode(
                DecodeError::TooLarge { .. } | DecodeError::OverProfile { .. },
            ) => S::PAYLOAD_TOO_LARGE,
            ServiceError::Decode(_) => S::BAD_REQUEST,
            ServiceError::BodyTooLarge { .. }
            | ServiceError::OverMemoryBudget { .. }
            | ServiceError::OverHostMemory { .. } => S::PAYLOAD_TOO_LARGE,
            ServiceError::BodyTimeout(_) => S::REQUEST_TIMEOUT,
            ServiceError::QueryTooLong { .. } => S::URI_TOO_LONG,
            ServiceError::Overloaded(_) => S::TOO_MANY_REQUESTS,
            ServiceError::Timeout(_) => S::GATEWAY_TIMEOUT,
            ServiceError::BudgetTooSmall { .. } => S::UNPROCESSABLE_ENTITY,
            // 499 is nginx's "client closed request"; nobody reads it, but logs and metrics do.
            ServiceError::Cancelled => S::from_u16(499).unwrap_or(S::BAD_REQUEST),
            ServiceError::Unavailable(_) => S::SERVICE_UNAVAILABLE,
            ServiceError::Internal(_) => S::INTERNAL_SERVER_ERROR,
        }
    }

    pub fn grpc_code(&self) -> tonic::Code {
        use tonic::Code as C;
        match self {
            ServiceError::Request(_) | ServiceError::Decode(_) | ServiceError::Upload { .. } => {
                C::InvalidArgument
            }
            ServiceError::BodyTooLarge { .. }
            | ServiceError::OverMemoryBudget { .. }
            | ServiceError::OverHostMemory { .. } => C::ResourceExhausted,
            ServiceError::BodyTimeout(_) => C::DeadlineExceeded,
            ServiceError::QueryTooLong { .. } => C::InvalidArgument,
            ServiceError::Overloaded(_) => C::ResourceExhausted,
            ServiceError::Timeout(_) => C::DeadlineExceeded,
            ServiceError::BudgetTooSmall { .. } => C::FailedPrecondition,
            ServiceError::Cancelled => C::Cancelled,
            ServiceError::Unavailable(_) => C::Unavailable,
            ServiceError::Internal(_) => C::Internal,
        }
    }

    /// Seconds a client should wait before retrying, for 429 / 503.
    pub fn retry_after(&self) -> Option<u64> {
        match self {
            ServiceError::Overloaded(_) => Some(1),
            ServiceError::Unavailable(_) => Some(5),
            _ => None,
        }
    }

    pub fn to_status(&self) -> tonic::Status {
        let mut s = tonic::Status::new(self.grpc_code(), format!("{}: {}", self.code(), self));
        if let Some(secs) = self.retry_after() {
            if let Ok(v) = secs.to_string().parse() {
                s.metadata_mut().insert("retry-after", v);
            }
        }
        s
    }
}

/// The JSON error envelope every HTTP error answers with: `{"error": {"code", "message"}}`.
pub fn error_response(
    status: axum::http::StatusCode,
    code: &str,
    message: &str,
) -> axum::response::Response {
    use axum::response::IntoResponse;
    (
        status,
        axum::Json(serde_json::json!({ "error": { "code": code, "message": message } })),
    )
        .into_response()
}

impl axum::response::IntoResponse for ServiceError {
    fn into_response(self) -> axum::response::Response {
        let mut body =
            serde_json::json!({ "error": { "code": self.code(), "message": self.to_string() } });
        if let ServiceError::BudgetTooSmall {
            predicted_min_ms, ..
        } = &self
        {
            body["error"]["predicted_min_ms"] = serde_json::json!(predicted_min_ms);
        }
        let mut resp = (self.http_status(), axum::Json(body)).into_response();
        if let Some(secs) = self.retry_after() {
            resp.headers_mut().insert(
                axum::http::header::RETRY_AFTER,
                axum::http::HeaderValue::from(secs),
            );
        }
        resp
    }
}
