//! What can be wrong with a request, phrased for the client that has to fix it.

use thiserror::Error;

/// A request the server cannot run. Each variant maps to one stable machine-readable `code` and a
/// message that says what to change; transports map all of them to HTTP 400 / gRPC INVALID_ARGUMENT.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RequestError {
    #[error("unknown mode {}; use binary, quantized, selective or full", clip(.0))]
    UnknownMode(String),
    #[error("mode {0} is not offered by this model (it offers: {1})")]
    ModeNotSupported(String, String),
    #[error("unknown format {}; use {}", clip(.0), .1)]
    UnknownFormat(String, String),
    #[error("format {format} is not available for mode {mode}; use {allowed}")]
    FormatNotForMode {
        format: String,
        mode: String,
        allowed: String,
    },
    #[error("missing parameter {0}: {1}")]
    MissingParameter(&'static str, &'static str),
    #[error("parameter {} must be {expected}, got {}", clip(.name), clip(.value))]
    BadParameter {
        name: String,
        expected: &'static str,
        value: String,
    },
    #[error(
        "unknown parameter {}; see GET /openapi.json for every parameter and GET /v1/model for each mode's formats",
        clip(.0)
    )]
    UnknownParameter(String),
    #[error("parameters {0} and {1} cannot be combined")]
    Conflict(&'static str, &'static str),
    #[error("{0}")]
    Planes(String),
    #[error("{0}")]
    Calibration(String),
    /// An `upscale=` factor this model or this pair cannot run at.
    #[error("{0}")]
    Upscale(String),
}

/// A client's value as an error message quotes it: at most 64 characters (then how long it was), so
/// an error never echoes a huge parameter back.
pub fn clip(value: &str) -> String {
    const MAX: usize = 64;
    match value.char_indices().nth(MAX) {
        None => format!("{value:?}"),
        Some((end, _)) => format!("{:?}… ({} bytes)", &value[..end], value.len()),
    }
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
            RequestError::Upscale(_) => "bad_upscale",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_values_are_clipped_in_messages() {
        let e = RequestError::UnknownParameter("x".repeat(60_000));
        let m = e.to_string();
        assert!(m.len() < 200, "{m}");
        assert!(m.contains("(60000 bytes)"), "{m}");
        assert_eq!(clip("levels"), "\"levels\"");
    }
}
