//! What can be wrong with a request, phrased for the client that has to fix it.

use thiserror::Error;

/// A request the server cannot run. Each variant maps to one stable machine-readable `code` and a
/// message that says what to change; transports map all of them to HTTP 400 / gRPC INVALID_ARGUMENT.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RequestError {
    #[error("unknown mode {0:?}; use binary, quantized, selective or full")]
    UnknownMode(String),
    #[error("mode {0} is not offered by this model (it offers: {1})")]
    ModeNotSupported(String, String),
    #[error("unknown format {0:?}; use {1}")]
    UnknownFormat(String, String),
    #[error("format {format} is not available for mode {mode}; use {allowed}")]
    FormatNotForMode {
        format: String,
        mode: String,
        allowed: String,
    },
    #[error("missing parameter {0}: {1}")]
    MissingParameter(&'static str, &'static str),
    #[error("parameter {name} must be {expected}, got {value:?}")]
    BadParameter {
        name: String,
        expected: &'static str,
        value: String,
    },
    #[error(
        "unknown parameter {0:?}; see GET /v1/model and the README for the parameters of each mode"
    )]
    UnknownParameter(String),
    #[error("parameters {0} and {1} cannot be combined")]
    Conflict(&'static str, &'static str),
    #[error("{0}")]
    Planes(String),
    #[error("{0}")]
    Calibration(String),
}

impl RequestError {
    /// Stable error code for clients to branch on.
    pub fn code(&self) -> &'static str {
        match self {
            RequestError::UnknownMode(_) => "unknown_mode",
            RequestError::ModeNotSupported(..) => "mode_not_supported",
            RequestError::UnknownFormat(..) => "unknown_format",
            RequestError::FormatNotForMode { .. } => "format_not_for_mode",
            RequestError::MissingParameter(..) => "missing_parameter",
            RequestError::BadParameter { .. } => "bad_parameter",
            RequestError::UnknownParameter(_) => "unknown_parameter",
            RequestError::Conflict(..) => "conflicting_parameters",
            RequestError::Planes(_) => "bad_planes",
            RequestError::Calibration(_) => "bad_calibration",
        }
    }
}
