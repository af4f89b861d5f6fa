//! The page to try the service: `GET /` and its assets under `/ui/`, compiled into the binary (no
//! CDN, no external fonts or scripts: it works offline), and the sample pairs bundled with the
//! server (the dev pairs of `tests/data`).
//!
//! Every answer carries a strict Content-Security-Policy: scripts, styles and connections from this
//! server only, images from it or from `blob:` URLs the page made of the user's own files and of the
//! API's answers; no inline script or style, no framing, no form posts anywhere.

use axum::extract::Path;
use axum::http::{header, HeaderName, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};

/// What the page may load and where it may connect: its own origin, and blob URLs it created.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'none'; script-src 'self'; \
     style-src 'self'; img-src 'self' blob:; connect-src 'self'; form-action 'none'; \
     base-uri 'none'; frame-ancestors 'none'";

const INDEX_HTML: &str = include_str!("../../ui/index.html");
const APP_JS: &str = include_str!("../../ui/app.js");
const APP_CSS: &str = include_str!("../../ui/app.css");
const ICON_SVG: &str = include_str!("../../ui/icon.svg");

/// A rectified pair the page offers without an upload.
struct Sample {
    name: &'static str,
    label: &'static str,
    left: &'static [u8],
    right: &'static [u8],
}

macro_rules! sample {
    ($name:literal, $label:literal) => {
        Sample {
            name: $name,
            label: $label,
            left: include_bytes!(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../tests/data/",
                $name,
                "/left.png"
            )),
            right: include_bytes!(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../tests/data/",
                $name,
                "/right.png"
            )),
        }
    };
}

const SAMPLES: &[Sample] = &[
    sample!("middlebury2001_tsukuba", "Middlebury 2001 Tsukuba"),
    sample!("middlebury2001_venus", "Middlebury 2001 Venus"),
    sample!(
        "flyingthings3d_TRAIN_A_0000_0006",
        "FlyingThings3D (synthetic)"
    ),
];

pub fn routes<S: Clone + Send + Sync + 'static>() -> Router<S> {
    Router::new()
        .route("/", get(index))
        .route("/ui/app.js", get(app_js))
        .route("/ui/app.css", get(app_css))
        .route("/ui/icon.svg", get(icon))
        .route("/favicon.ico", get(icon))
        .route("/ui/samples", get(samples))
        .route("/ui/samples/{name}/{view}", get(sample_view))
}

/// The headers every page answer carries.
fn page(content_type: &'static str, body: impl IntoResponse) -> Response {
    let mut r = body.into_response();
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CONTENT_SECURITY_POLICY),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    h.insert(
        HeaderName::from_static("cross-origin-opener-policy"),
        HeaderValue::from_static("same-origin"),
    );
    // the assets change with the binary: revalidate rather than serve a stale page after an upgrade
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    r
}

async fn index() -> Response {
    page("text/html; charset=utf-8", INDEX_HTML)
}

async fn app_js() -> Response {
    page("text/javascript; charset=utf-8", APP_JS)
}

async fn app_css() -> Response {
    page("text/css; charset=utf-8", APP_CSS)
}

async fn icon() -> Response {
    page("image/svg+xml", ICON_SVG)
}

/// The width and height a PNG's header declares.
fn png_size(png: &[u8]) -> Option<(u32, u32)> {
    let be = |at: usize| Some(u32::from_be_bytes(png.get(at..at + 4)?.try_into().ok()?));
    (png.get(12..16) == Some(b"IHDR")).then_some(())?;
    Some((be(16)?, be(20)?))
}

async fn samples() -> Response {
    let list: Vec<_> = SAMPLES
        .iter()
        .map(|s| {
            let (w, h) = png_size(s.left).unwrap_or((0, 0));
            serde_json::json!({
                "name": s.name,
                "label": s.label,
                "width": w,
                "height": h,
                "left": format!("/ui/samples/{}/left.png", s.name),
                "right": format!("/ui/samples/{}/right.png", s.name),
            })
        })
        .collect();
    page(
        "application/json",
        Json(serde_json::json!({ "samples": list })),
    )
}

async fn sample_view(Path((name, view)): Path<(String, String)>) -> Response {
    let Some(s) = SAMPLES.iter().find(|s| s.name == name) else {
        let names: Vec<_> = SAMPLES.iter().map(|s| s.name).collect();
        return not_found(format!(
            "no sample pair {:?}; the samples are {}",
            clip(&name),
            names.join(", ")
        ));
    };
    let bytes = match view.as_str() {
        "left.png" => s.left,
        "right.png" => s.right,
        other => {
            return not_found(format!(
                "a sample pair has left.png and right.png, not {:?}",
                clip(other)
            ))
        }
    };
    let mut r = page("image/png", bytes);
    // the bundled pairs never change for a given binary
    r.headers_mut().insert(
        header::CACHE_CONTROL,
        HeaderValue::from_static("public, max-age=3600"),
    );
    r
}

fn clip(s: &str) -> String {
    s.chars().take(64).collect()
}

fn not_found(message: String) -> Response {
    crate::error::error_response(StatusCode::NOT_FOUND, "not_found", &message)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bundled_samples_are_pairs_of_one_size() {
        assert!(!SAMPLES.is_empty());
        for s in SAMPLES {
            let (l, r) = (png_size(s.left), png_size(s.right));
            assert!(l.is_some_and(|(w, h)| w > 0 && h > 0), "{}", s.name);
            assert_eq!(l, r, "{}", s.name);
        }
        assert_eq!(png_size(b"not a png at all, not at all"), None);
    }

    #[test]
    fn the_page_loads_only_its_own_assets() {
        // the CSP forbids inline code: the page must not carry any
        assert!(!INDEX_HTML.contains("<script>") && !INDEX_HTML.contains("style="));
        for handler in [
            " onclick=",
            " onload=",
            " oninput=",
            " onchange=",
            " onerror=",
        ] {
            assert!(!INDEX_HTML.contains(handler), "{handler}");
        }
        for asset in ["/ui/app.js", "/ui/app.css"] {
            assert!(INDEX_HTML.contains(asset), "{asset}");
        }
        for text in [INDEX_HTML, APP_JS, APP_CSS] {
            assert!(!text.contains("http://") && !text.contains("https://"));
            assert!(
                !text.contains("innerHTML"),
                "user content is never parsed as HTML"
            );
        }
    }
}
