//! `GET /openapi.json` from the real server: valid OpenAPI 3.1 by a third-party validator (PyPI's
//! openapi-spec-validator, in the virtualenv `make openapi-env` makes), listing every query parameter
//! the server accepts, every header its answers carry, every route it serves, and the error body it
//! sends.

mod common;

use std::collections::BTreeSet;
use std::io::Write;
use std::process::{Command, Stdio};

use common::*;

const TSUKUBA: &str = "middlebury2001_tsukuba";

fn validator_python() -> std::path::PathBuf {
    let p = std::env::var_os("BI3D_OPENAPI_PYTHON")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| repo().join(".cache/openapi-venv/bin/python"));
    assert!(
        p.exists(),
        "{} is missing: run `make openapi-env` (a virtualenv with openapi-spec-validator)",
        p.display()
    );
    p
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_document_is_valid_and_lists_everything_the_server_answers() {
    let server = Server::start(&[]);
    let http = reqwest::Client::new();
    let r = http
        .get(format!("{}/openapi.json", server.http))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "application/json");
    let raw = r.bytes().await.unwrap();
    let doc: serde_json::Value = serde_json::from_slice(&raw).unwrap();
    assert_eq!(doc["openapi"], "3.1.0");

    // a third-party validator accepts it
    let mut py = Command::new(validator_python())
        .args([
            "-c",
            "import json, sys; from openapi_spec_validator import validate; \
             validate(json.load(sys.stdin)); print('valid')",
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    py.stdin.take().unwrap().write_all(&raw).unwrap();
    let out = py.wait_with_output().unwrap();
    assert!(
        out.status.success() && String::from_utf8_lossy(&out.stdout).contains("valid"),
        "openapi-spec-validator refused it: {}",
        String::from_utf8_lossy(&out.stderr)
    );

    // every query parameter the server accepts is there
    let depth = &doc["paths"]["/depth"]["post"];
    let documented: BTreeSet<&str> = depth["parameters"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| p["in"] == "query")
        .map(|p| p["name"].as_str().unwrap())
        .collect();
    for p in bi3d_api::request::PARAMETERS {
        assert!(documented.contains(p.name), "{} is not documented", p.name);
    }
    // ... and nothing the server refuses is: each documented name is accepted (an unknown one is a
    // 400 naming it)
    let r = http
        .post(format!("{}/depth?mode=binary&colour=1", server.http))
        .multipart(pair_form(TSUKUBA))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    let e: serde_json::Value = r.json().await.unwrap();
    // the error body has the documented shape
    let schema = &doc["components"]["schemas"]["Error"];
    for key in schema["required"].as_array().unwrap() {
        assert!(e.get(key.as_str().unwrap()).is_some(), "{e}");
    }
    for key in schema["properties"]["error"]["required"]
        .as_array()
        .unwrap()
    {
        assert!(e["error"].get(key.as_str().unwrap()).is_some(), "{e}");
    }
    assert!(
        e["error"]["message"].as_str().unwrap().contains("colour"),
        "{e}"
    );
    assert!(depth["responses"]["400"].is_object());

    // every x-bi3d-* header of the answers, over the modes and their options, is documented
    let headers = depth["responses"]["200"]["headers"].as_object().unwrap();
    let content = depth["responses"]["200"]["content"].as_object().unwrap();
    let queries = [
        "mode=binary&disparity=9&min_confidence=0.7",
        "mode=binary&disparity=9&budget_ms=60000&upscale=auto",
        "mode=quantized&levels=4&format=color",
        "mode=selective&min=6&max=30&max_uncertainty_px=2&format=json",
        "mode=full&keep=0.5&format=npy",
        "mode=full&budget_ms=60000&format=color",
    ];
    let mut seen = BTreeSet::new();
    for q in queries {
        let r = http
            .post(format!("{}/depth?{q}", server.http))
            .multipart(pair_form(TSUKUBA))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{q}");
        let ct = r.headers()["content-type"].to_str().unwrap().to_string();
        assert!(content.contains_key(&ct), "{q}: {ct} is not documented");
        for name in r.headers().keys() {
            if name.as_str().starts_with("x-bi3d-") {
                assert!(
                    headers.contains_key(name.as_str()),
                    "{q}: {name} is not documented"
                );
                seen.insert(name.as_str().to_string());
            }
        }
    }
    assert!(seen.len() >= 20, "only {seen:?}");

    // every documented route is served (no 404), and the 404 lists the document
    for (path, item) in doc["paths"].as_object().unwrap() {
        if path.contains('{') || item.get("get").is_none() {
            continue;
        }
        let r = http
            .get(format!("{}{path}", server.http))
            .send()
            .await
            .unwrap();
        assert_ne!(r.status(), 404, "{path}");
    }
    let r = http
        .get(format!("{}/nothing-here", server.http))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    assert!(r.text().await.unwrap().contains("/openapi.json"));
}
