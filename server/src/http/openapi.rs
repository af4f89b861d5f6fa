//! `GET /openapi.json`: the HTTP API as an OpenAPI 3.1 document, built from the tables the server
//! itself answers by — the query parameters ([`bi3d_api::request::PARAMETERS`]), the formats and
//! encodings of each mode ([`bi3d_api::request::ENCODINGS`]), the answer headers
//! ([`ANSWER_HEADERS`]) and the error codes ([`ERROR_CODES`]) — so a parameter, a format or a header
//! cannot be served without being documented (tests/openapi.rs checks the served answers against it
//! and validates it with a third-party validator).

use std::collections::BTreeSet;

use bi3d_api::request::{Mode, OutputFormat, ParamKind, ENCODINGS, PARAMETERS};
use utoipa::openapi::content::ContentBuilder;
use utoipa::openapi::header::HeaderBuilder;
use utoipa::openapi::path::{
    HttpMethod, OperationBuilder, ParameterBuilder, ParameterIn, PathItem, PathsBuilder,
};
use utoipa::openapi::request_body::RequestBodyBuilder;
use utoipa::openapi::response::{Response, ResponseBuilder};
use utoipa::openapi::schema::{ObjectBuilder, Schema, SchemaFormat, Type};
use utoipa::openapi::{
    ComponentsBuilder, InfoBuilder, KnownFormat, OpenApi, OpenApiBuilder, Ref, Required,
};

/// Every `x-bi3d-*` header a `POST /depth` answer may carry, and what it says.
pub const ANSWER_HEADERS: &[(&str, &str)] = &[
    ("x-bi3d-model", "The served model's name."),
    ("x-bi3d-mode", "The mode answered."),
    ("x-bi3d-size", "The answer's width x height, px."),
    ("x-bi3d-planes", "The planes run, px, comma-separated."),
    (
        "x-bi3d-range",
        "selective: the range answered, px (min,max).",
    ),
    (
        "x-bi3d-cdf",
        "quantized, selective, full: monotone or paper.",
    ),
    (
        "x-bi3d-head",
        "quantized, selective, full: the head that read the confidences (argmax, sgm or regnet).",
    ),
    (
        "x-bi3d-uncertainty-p50-px",
        "The median sigma of the pixels with a disparity, px.",
    ),
    (
        "x-bi3d-density",
        "The fraction of pixels with a disparity after the uncertainty bound.",
    ),
    (
        "x-bi3d-uncertainty-bound-px",
        "The sigma bound applied, px (from max_uncertainty_px, max_uncertainty_m or keep).",
    ),
    (
        "x-bi3d-undecided-fraction",
        "binary with min_confidence: the fraction of pixels left undecided.",
    ),
    (
        "x-bi3d-upscale",
        "binary, quantized: the factor the pair ran at.",
    ),
    (
        "x-bi3d-upscale-asked",
        "With budget_ms: the upscale asked (binary, quantized).",
    ),
    (
        "x-bi3d-color-range",
        "color formats: the disparity range the colours span, px (lo,hi).",
    ),
    ("x-bi3d-decode-ms", "Time decoding the images, ms."),
    ("x-bi3d-featnet-ms", "Time in the feature network, ms."),
    ("x-bi3d-planes-ms", "Time over the planes, ms."),
    ("x-bi3d-head-ms", "Time in the head, ms."),
    ("x-bi3d-encode-ms", "Time encoding the answer, ms."),
    ("x-bi3d-queue-ms", "Time waiting for a slot, ms."),
    (
        "x-bi3d-total-ms",
        "Time from the images' arrival to the answer, ms.",
    ),
    ("x-bi3d-budget-ms", "With budget_ms: the budget, ms."),
    (
        "x-bi3d-predicted-ms",
        "With budget_ms: the predicted time of the plan chosen, ms.",
    ),
    (
        "x-bi3d-queued-ms",
        "With budget_ms: the time queued before the plan was chosen, ms.",
    ),
    ("x-bi3d-actual-ms", "With budget_ms: the time taken, ms."),
    ("x-bi3d-planes-asked", "With budget_ms: the planes asked."),
    (
        "x-bi3d-planes-used",
        "With budget_ms: the planes run within the budget.",
    ),
    (
        "x-bi3d-step-px",
        "With budget_ms: the plane spacing run, px.",
    ),
];

/// Every error code an HTTP answer's body may carry, with its status.
pub const ERROR_CODES: &[(u16, &str)] = &[
    (400, "bad_request: a parameter, its value or a combination is wrong; the message says which and what to send"),
    (400, "bad_upload / corrupt_image / bad_image / size_mismatch: the multipart body or an image is unusable"),
    (404, "not_found: no such route"),
    (405, "method_not_allowed"),
    (408, "body_timeout: the body did not arrive within the body timeout"),
    (413, "body_too_large / too_large / over_memory_budget: the body, an image or the request's memory is over a limit"),
    (414, "query_too_long"),
    (422, "budget_too_small: no plan fits budget_ms (predicted_min_ms says the least that would)"),
    (429, "overloaded: every slot is taken; retry after Retry-After seconds"),
    (499, "cancelled: the client left (logged, never read)"),
    (500, "internal"),
    (503, "unavailable: not ready or shutting down; retry after Retry-After seconds"),
    (504, "deadline_exceeded: past timeout_ms"),
];

/// The routes besides `POST /depth`: (path, summary, content type of the answer).
const GET_ROUTES: &[(&str, &str, &str)] = &[
    (
        "/healthz",
        "Liveness: 200 while the process serves.",
        "application/json",
    ),
    (
        "/readyz",
        "Readiness: 200 once warmed up, 503 before and while draining.",
        "application/json",
    ),
    (
        "/metrics",
        "Prometheus metrics (text exposition format).",
        "text/plain",
    ),
    (
        "/v1/model",
        "The served model: its modes, formats, plane rules, limits and a link to its card.",
        "application/json",
    ),
    (
        "/v1/model/card",
        "The served model's card (markdown): training data, evaluation, limits.",
        "text/markdown",
    ),
    ("/openapi.json", "This document.", "application/json"),
    (
        "/",
        "The page to try the service in a browser.",
        "text/html",
    ),
    ("/ui/app.js", "The page's script.", "text/javascript"),
    ("/ui/app.css", "The page's style sheet.", "text/css"),
    ("/ui/icon.svg", "The page's icon.", "image/svg+xml"),
    ("/favicon.ico", "The page's icon.", "image/svg+xml"),
    (
        "/ui/samples",
        "The sample pairs the page offers.",
        "application/json",
    ),
    (
        "/ui/samples/{name}/{view}",
        "One view (left or right) of a sample pair.",
        "image/png",
    ),
];

fn text(description: &str) -> Schema {
    ObjectBuilder::new()
        .schema_type(Type::String)
        .description(Some(description))
        .into()
}

fn binary() -> Schema {
    ObjectBuilder::new()
        .schema_type(Type::String)
        .content_media_type("application/octet-stream")
        .into()
}

fn query_schema(kind: ParamKind, name: &str) -> Schema {
    let words = |values: Vec<&str>| -> Schema {
        ObjectBuilder::new()
            .schema_type(Type::String)
            .enum_values(Some(values))
            .into()
    };
    match (kind, name) {
        (_, "mode") => words(Mode::ALL.iter().map(|m| m.as_str()).collect()),
        (_, "format") => words(OutputFormat::ALL.iter().map(|f| f.as_str()).collect()),
        (_, "cdf") => words(vec!["monotone", "paper"]),
        (_, "head") => words(vec!["argmax", "sgm", "regnet"]),
        (ParamKind::Word, _) => ObjectBuilder::new().schema_type(Type::String).into(),
        (ParamKind::Number, _) => ObjectBuilder::new()
            .schema_type(Type::Number)
            .format(Some(SchemaFormat::KnownFormat(KnownFormat::Double)))
            .into(),
        (ParamKind::Integer, _) => ObjectBuilder::new()
            .schema_type(Type::Integer)
            .minimum(Some(0))
            .into(),
        (ParamKind::Boolean, _) => ObjectBuilder::new().schema_type(Type::Boolean).into(),
        (ParamKind::List, _) => ObjectBuilder::new()
            .schema_type(Type::String)
            .pattern(Some(r"^[^,]+(,[^,]+)*$"))
            .description(Some("comma-separated numbers"))
            .into(),
    }
}

fn error_response(description: &str) -> Response {
    ResponseBuilder::new()
        .description(description)
        .content(
            "application/json",
            ContentBuilder::new()
                .schema(Some(Ref::from_schema_name("Error")))
                .build(),
        )
        .build()
}

/// The error body every HTTP error answer carries.
fn error_schema() -> Schema {
    let codes: Vec<String> = ERROR_CODES
        .iter()
        .map(|(status, what)| format!("{status}: {what}"))
        .collect();
    let inner = ObjectBuilder::new()
        .schema_type(Type::Object)
        .property("code", text("A stable, machine-readable code."))
        .required("code")
        .property("message", text("What was wrong and what to send instead."))
        .required("message")
        .property(
            "predicted_min_ms",
            ObjectBuilder::new()
                .schema_type(Type::Number)
                .description(Some(
                    "budget_too_small: the least budget a plan would fit, ms",
                )),
        );
    ObjectBuilder::new()
        .schema_type(Type::Object)
        .description(Some(format!(
            "An error. Codes by status: {}.",
            codes.join("; ")
        )))
        .property("error", inner)
        .required("error")
        .into()
}

fn depth_operation() -> utoipa::openapi::path::Operation {
    let mut op = OperationBuilder::new()
        .operation_id(Some("depth"))
        .summary(Some(
            "Depth, disparity or a geo-fence mask for one rectified stereo pair",
        ))
        .description(Some(format!(
            "Modes and the formats each answers in: {}. See docs/http-api.md.",
            Mode::ALL
                .iter()
                .map(|m| {
                    let formats: Vec<&str> = ENCODINGS
                        .iter()
                        .filter(|(mode, _, _)| mode == m)
                        .map(|(_, f, _)| f.as_str())
                        .collect();
                    format!("{} ({})", m.as_str(), formats.join(", "))
                })
                .collect::<Vec<_>>()
                .join("; ")
        )));
    for p in PARAMETERS {
        op = op.parameter(
            ParameterBuilder::new()
                .name(p.name)
                .parameter_in(ParameterIn::Query)
                .required(if p.name == "mode" {
                    Required::True
                } else {
                    Required::False
                })
                .description(Some(p.doc))
                .schema(Some(query_schema(p.kind, p.name))),
        );
    }
    op = op.parameter(
        ParameterBuilder::new()
            .name("x-request-id")
            .parameter_in(ParameterIn::Header)
            .required(Required::False)
            .description(Some(
                "The request's id in logs and on the answer: kept when 1-128 characters of \
                 [A-Za-z0-9-_.:/+=@], else replaced by a new UUID.",
            ))
            .schema(Some(text("request id"))),
    );
    let form = ObjectBuilder::new()
        .schema_type(Type::Object)
        .property("left", binary())
        .required("left")
        .property("right", binary())
        .required("right")
        .property(
            "calib",
            ObjectBuilder::new()
                .schema_type(Type::String)
                .description(Some(
                    "Optional: the rig's calibration file (Middlebury calib.txt, KITTI calib_cam_to_cam, \
                     OpenCV FileStorage YAML/XML with Q or with stereoRectify's M1 D1 M2 D2 R1 R2 P1 P2) \
                     instead of the calibration parameters.",
                )),
        )
        .property(
            "calib_left",
            ObjectBuilder::new()
                .schema_type(Type::String)
                .description(Some(
                    "Optional, with calib_right: the left camera's ROS camera_info YAML. Its rectified \
                     projection gives the calibration; with rectify=true the raw pair is rectified.",
                )),
        )
        .property(
            "calib_right",
            ObjectBuilder::new()
                .schema_type(Type::String)
                .description(Some("Optional, with calib_left: the right camera's ROS camera_info YAML.")),
        );
    op = op.request_body(Some(
        RequestBodyBuilder::new()
            .description(Some(
                "The pair: PNG, JPEG or raw images of the same size (left and right parts).",
            ))
            .required(Some(Required::True))
            .content(
                "multipart/form-data",
                ContentBuilder::new().schema(Some(form)).build(),
            )
            .build(),
    ));
    let mut ok = ResponseBuilder::new()
        .description("The answer in the format asked; its summary in the x-bi3d-* headers.");
    let types: BTreeSet<&str> = OutputFormat::ALL.iter().map(|f| f.content_type()).collect();
    for t in types {
        let schema = if t == "application/json" {
            ObjectBuilder::new()
                .schema_type(Type::Object)
                .description(Some(
                    "format=json: the answer's summary (planes, fractions, disparity statistics, σ, timings)",
                ))
                .into()
        } else {
            binary()
        };
        ok = ok.content(t, ContentBuilder::new().schema(Some(schema)).build());
    }
    for (name, what) in ANSWER_HEADERS {
        ok = ok.header(
            *name,
            HeaderBuilder::new()
                .schema(Schema::from(ObjectBuilder::new().schema_type(Type::String)))
                .description(Some(*what))
                .build(),
        );
    }
    ok = ok.header(
        "x-request-id",
        HeaderBuilder::new()
            .schema(Schema::from(ObjectBuilder::new().schema_type(Type::String)))
            .description(Some(
                "The request's id (the client's, if it was plain, else a new UUID).",
            ))
            .build(),
    );
    op = op.response("200", ok.build());
    let statuses: BTreeSet<u16> = ERROR_CODES.iter().map(|(s, _)| *s).collect();
    for status in statuses {
        let what: Vec<&str> = ERROR_CODES
            .iter()
            .filter(|(s, _)| *s == status)
            .map(|(_, w)| *w)
            .collect();
        op = op.response(status.to_string(), error_response(&what.join("; ")));
    }
    op.build()
}

/// The document (built once at start-up; it depends on nothing but the code).
pub fn document() -> OpenApi {
    let mut paths =
        PathsBuilder::new().path("/depth", PathItem::new(HttpMethod::Post, depth_operation()));
    for (path, summary, content_type) in GET_ROUTES {
        let mut op = OperationBuilder::new().summary(Some(*summary)).response(
            "200",
            ResponseBuilder::new()
                .description(*summary)
                .content(*content_type, ContentBuilder::new().build())
                .build(),
        );
        if path.contains("{name}") {
            for (name, what) in [
                ("name", "the sample's name (GET /ui/samples)"),
                ("view", "left or right"),
            ] {
                op = op.parameter(
                    ParameterBuilder::new()
                        .name(name)
                        .parameter_in(ParameterIn::Path)
                        .required(Required::True)
                        .description(Some(what))
                        .schema(Some(text(what))),
                );
            }
            op = op.response("404", error_response("no such sample or view"));
        }
        if *path == "/readyz" {
            op = op.response(
                "503",
                ResponseBuilder::new().description("not ready").build(),
            );
        }
        paths = paths.path(*path, PathItem::new(HttpMethod::Get, op.build()));
    }
    OpenApiBuilder::new()
        .info(
            InfoBuilder::new()
                .title("bi3d-serve")
                .version(env!("CARGO_PKG_VERSION"))
                .description(Some(
                    "Stereo depth the Bi3D way: binary, quantized, selective and full depth from one \
                     rectified pair. The gRPC API (bi3d.v1.DepthService) is in proto/.",
                )),
        )
        .paths(paths.build())
        .components(Some(
            ComponentsBuilder::new().schema("Error", error_schema()).build(),
        ))
        .build()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_parameter_and_format_is_in_the_document() {
        let doc = serde_json::to_value(document()).unwrap();
        assert_eq!(doc["openapi"], "3.1.0");
        let params = doc["paths"]["/depth"]["post"]["parameters"]
            .as_array()
            .unwrap();
        for p in PARAMETERS {
            assert!(
                params
                    .iter()
                    .any(|q| q["name"] == p.name && q["in"] == "query"),
                "{} is missing",
                p.name
            );
        }
        let content = doc["paths"]["/depth"]["post"]["responses"]["200"]["content"]
            .as_object()
            .unwrap();
        for f in OutputFormat::ALL {
            assert!(content.contains_key(f.content_type()), "{f}");
        }
    }
}
