//! Logging: human-readable text or one JSON object per line (`--log-format json`). A request's lines
//! carry its span (`request{id=…}` in text, `"span": {"id": …}` in JSON).

use tracing_subscriber::EnvFilter;

use crate::config::LogFormat;

pub fn init(format: LogFormat, filter: &str) {
    let filter = EnvFilter::try_new(filter).unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        // colours only on a terminal: log files and collectors get plain text
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    let _ = match format {
        LogFormat::Text => builder.try_init(),
        LogFormat::Json => builder
            .json()
            .flatten_event(true)
            .with_current_span(true)
            .with_span_list(false)
            .try_init(),
    };
}

/// The longest client `x-request-id` kept.
pub const MAX_REQUEST_ID_BYTES: usize = 128;

/// Whether a client's request id is kept: 1 to [`MAX_REQUEST_ID_BYTES`] bytes of letters, digits and
/// `-_.:/+=@` (UUIDs, W3C trace ids, base64 tokens). Nothing else reaches a log line or an answer: a
/// quote, a brace or a space in an id could forge a log line's fields.
pub fn request_id_ok(id: &[u8]) -> bool {
    (1..=MAX_REQUEST_ID_BYTES).contains(&id.len())
        && id
            .iter()
            .all(|b| b.is_ascii_alphanumeric() || b"-_.:/+=@".contains(b))
}

/// A request with its client's `x-request-id` removed unless [`request_id_ok`] (and unless sent
/// once), so that the id layer gives it a new UUID: every transport runs this before the id layer.
pub fn scrub_request_id<B>(mut req: axum::http::Request<B>) -> axum::http::Request<B> {
    let ids = req.headers().get_all("x-request-id");
    let mut n = 0;
    let ok = ids.iter().all(|v| {
        n += 1;
        request_id_ok(v.as_bytes())
    });
    if !ok || n > 1 {
        req.headers_mut().remove("x-request-id");
    }
    req
}

/// The span every log line of a request carries: its id (the client's `x-request-id`, or a new UUID)
/// and what was asked.
pub fn request_span<B>(req: &axum::http::Request<B>) -> tracing::Span {
    let id = req
        .headers()
        .get("x-request-id")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    tracing::info_span!("request", id = %id, method = %req.method(), path = %req.uri().path())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_plain_short_request_ids_are_kept() {
        for ok in ["3f2c0e9a-8b1d-4c5e-9f00-1a2b3c4d5e6f", "trace:01/abc+=@_."] {
            assert!(request_id_ok(ok.as_bytes()), "{ok}");
        }
        let long = "a".repeat(MAX_REQUEST_ID_BYTES + 1);
        for bad in [
            "",
            "evil} answered mode=\"full\" id=\"spoof",
            "a b",
            long.as_str(),
            "é",
        ] {
            assert!(!request_id_ok(bad.as_bytes()), "{bad}");
        }
        let req = axum::http::Request::builder()
            .header("x-request-id", "x\"y")
            .body(())
            .unwrap();
        assert!(scrub_request_id(req)
            .headers()
            .get("x-request-id")
            .is_none());
        let req = axum::http::Request::builder()
            .header("x-request-id", "abc")
            .header("x-request-id", "def")
            .body(())
            .unwrap();
        assert!(scrub_request_id(req)
            .headers()
            .get("x-request-id")
            .is_none());
        let req = axum::http::Request::builder()
            .header("x-request-id", "abc-1")
            .body(())
            .unwrap();
        assert_eq!(scrub_request_id(req).headers()["x-request-id"], "abc-1");
    }
}
