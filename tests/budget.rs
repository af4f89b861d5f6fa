//! End-to-end: latency budgets (`budget_ms`) on the real server over HTTP and gRPC, with the shipped
//! bundle and a dev pair. Budgets are chosen from the cost model the server itself reports on
//! /v1/model (learned at warm-up), so the tests hold on a slow and a fast machine alike.

mod common;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use bi3d_api::proto as pb;
use bi3d_server::grpc::DepthClient;
use common::*;
use futures::StreamExt;

const TSUKUBA: &str = "middlebury2001_tsukuba";

struct Reply {
    status: u16,
    headers: reqwest::header::HeaderMap,
    body: Vec<u8>,
}

impl Reply {
    fn header(&self, name: &str) -> &str {
        self.headers
            .get(name)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
    }

    fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|_| panic!("not JSON: {:?}", String::from_utf8_lossy(&self.body)))
    }

    /// Asserts the status, with the body in the message.
    fn expect_status(&self, status: u16) {
        assert_eq!(
            self.status,
            status,
            "{}",
            String::from_utf8_lossy(&self.body)
        );
    }

    fn planes(&self) -> Vec<u32> {
        let h = self.header("x-bi3d-planes");
        h.split(',').map(|p| p.parse().unwrap()).collect()
    }
}

async fn post(client: &reqwest::Client, server: &Server, query: &str) -> Reply {
    let form = pair_form(TSUKUBA);
    let r = client
        .post(format!("{}/depth?{query}", server.http))
        .multipart(form)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    let headers = r.headers().clone();
    Reply {
        status,
        headers,
        body: r.bytes().await.unwrap().to_vec(),
    }
}

/// The server's cost model line for the dev pair's padded size (288x384) and `head`: (fixed, per plane) ms.
async fn cost_line(server: &Server, head: &str) -> (f64, f64) {
    cost_line_at(server, head, [288, 384]).await
}

/// A budget midway, in planes, between a plan of `lo` planes and one of `hi` on a cost line with the
/// server's margin: far enough from both that the machine's noise (which moves the line and the
/// margin between answers) cannot make it too small for `lo` planes or large enough for `hi`.
fn budget_between((fixed, per_plane): (f64, f64), margin: f64, lo: f64, hi: f64) -> f64 {
    assert!(margin > 0.0, "budget margin {margin}");
    (margin * (fixed + per_plane * (lo + hi) / 2.0)).round()
}

/// The budget margin `/v1/model` reports.
async fn budget_margin(server: &Server) -> f64 {
    let m = get_json(&format!("{}/v1/model", server.http)).await;
    m["budget_margin"].as_f64().unwrap()
}

/// The same at another padded size.
async fn cost_line_at(server: &Server, head: &str, padded: [u32; 2]) -> (f64, f64) {
    let e = cost_entry(server, head, padded)
        .await
        .unwrap_or_else(|| panic!("no {head} cost model at {padded:?}"));
    let (f, s) = (
        e["fixed_ms"].as_f64().unwrap(),
        e["per_plane_ms"].as_f64().unwrap(),
    );
    assert!(f >= 0.0 && s > 0.0, "{e}");
    (f, s)
}

/// The cost model's entry for a padded size and head, as `/v1/model` reports it (None: not measured).
async fn cost_entry(server: &Server, head: &str, padded: [u32; 2]) -> Option<serde_json::Value> {
    let m = get_json(&format!("{}/v1/model", server.http)).await;
    m["cost_model"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["head"] == head && e["padded"] == serde_json::json!(padded))
        .cloned()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn budgets_over_http() {
    let server = Server::start(&[]);
    let c = reqwest::Client::new();

    // a generous budget answers exactly what no budget answers
    for q in [
        "mode=quantized&levels=8&format=npy",
        "mode=selective&min=3&max=21&format=npy",
        "mode=binary&disparity=9&format=npy",
    ] {
        let plain = post(&c, &server, q).await;
        let budgeted = post(&c, &server, &format!("{q}&budget_ms=600000")).await;
        assert_eq!((plain.status, budgeted.status), (200, 200), "{q}");
        assert_eq!(plain.planes(), budgeted.planes(), "{q}");
        assert_eq!(plain.body, budgeted.body, "{q}: the answers differ");
        assert_eq!(budgeted.header("x-bi3d-budget-ms"), "600000");
        assert_eq!(
            budgeted.header("x-bi3d-planes-used"),
            budgeted.header("x-bi3d-planes-asked")
        );
        let predicted: f64 = budgeted.header("x-bi3d-predicted-ms").parse().unwrap();
        assert!(predicted > 0.0 && predicted < 600000.0, "{predicted}");
        assert!(plain.header("x-bi3d-budget-ms").is_empty());
    }

    // a tight budget: fewer of the 15 planes, evenly spread around the middle one, and the answer is
    // the one those planes give without a budget
    let asked = post(&c, &server, "mode=quantized&levels=16&format=json").await;
    let all = asked.planes();
    assert_eq!(all.len(), 15);
    // the cost model as it stands now (every answer so far taught it)
    let (fixed, per_plane) = cost_line(&server, "binary").await;
    let work = |n: f64| fixed + per_plane * n;
    let budget = ((work(1.0) + work(15.0)) / 2.0).round();
    let tight = post(
        &c,
        &server,
        &format!("mode=quantized&levels=16&format=json&budget_ms={budget}"),
    )
    .await;
    tight.expect_status(200);
    let got = tight.planes();
    assert!(
        !got.is_empty() && got.len() < all.len(),
        "budget {budget} ms granted {got:?} (fixed {fixed}, per plane {per_plane})"
    );
    assert!(got.contains(&96), "the middle plane is kept: {got:?}");
    assert!(got.iter().all(|p| all.contains(p)), "{got:?} ⊄ {all:?}");
    let gaps: Vec<u32> = got.windows(2).map(|w| w[1] - w[0]).collect();
    assert!(
        gaps.windows(2).all(|g| g[0] == g[1]),
        "evenly spread: {got:?}"
    );
    let s = tight.json();
    let b = &s["budget"];
    assert_eq!(b["planes_asked"], 15);
    assert_eq!(b["planes_used"], got.len());
    assert_eq!(b["budget_ms"].as_f64(), Some(budget));
    assert!(b["predicted_ms"].as_f64().unwrap() <= budget, "{b}");
    assert!(b["actual_ms"].as_f64().unwrap() > 0.0);
    assert_eq!(
        s["level_fractions"].as_array().unwrap().len(),
        got.len() + 1,
        "one level per granted bin"
    );
    let planes_q = got
        .iter()
        .map(|p| p.to_string())
        .collect::<Vec<_>>()
        .join(",");
    let explicit = post(
        &c,
        &server,
        &format!("mode=quantized&planes={planes_q}&format=png"),
    )
    .await;
    let budgeted = post(
        &c,
        &server,
        &format!("mode=quantized&levels=16&format=png&budget_ms={budget}"),
    )
    .await;
    if budgeted.planes() == got {
        let a = image::load_from_memory(&explicit.body).unwrap().to_luma8();
        let b = image::load_from_memory(&budgeted.body).unwrap().to_luma8();
        let same = a.pixels().zip(b.pixels()).filter(|(x, y)| x == y).count();
        assert!(
            same as f64 >= 0.999 * a.len() as f64,
            "levels of the granted planes differ from the explicit request's: {same} of {}",
            a.len()
        );
    }

    // full depth under a tight budget: a coarser step over the same range
    // (65 planes at full depth's 3 px step, 2 the fewest a coarser step keeps)
    let line = cost_line(&server, "continuous").await;
    let budget = budget_between(line, budget_margin(&server).await, 2.0, 65.0);
    let full = post(
        &c,
        &server,
        &format!("mode=full&format=npy&budget_ms={budget}"),
    )
    .await;
    full.expect_status(200);
    let step: u32 = full.header("x-bi3d-step-px").parse().unwrap();
    assert!(step > 3 && step.is_multiple_of(3), "step {step}");
    assert_eq!(full.header("x-bi3d-range"), "0,192");
    let planes = full.planes();
    assert!(planes.len() < 65 && planes.len() >= 2, "{planes:?}");
    assert!(planes.windows(2).all(|w| w[1] - w[0] == step));
    let (disp, h, w) = read_npy(&full.body);
    assert_eq!((h, w), (288, 384));
    assert!(disp
        .iter()
        .all(|d| d.is_finite() && (-1.0..=193.0).contains(d)));

    // below the cheapest plan: budget_too_small with the predicted minimum
    let r = post(&c, &server, "mode=quantized&levels=16&budget_ms=1").await;
    assert_eq!(r.status, 422);
    let e = r.json();
    assert_eq!(e["error"]["code"], "budget_too_small");
    let min = e["error"]["predicted_min_ms"].as_f64().unwrap();
    assert!(min > 1.0 && min < work(3.0) * 3.0, "{e}");
    let msg = e["error"]["message"].as_str().unwrap();
    assert!(
        msg.contains("predicted minimum") && msg.contains("1 plane"),
        "{msg}"
    );

    // bad values
    for bad in ["0", "-5", "NaN", "inf", "1e12", "soon", ""] {
        let r = post(
            &c,
            &server,
            &format!("mode=binary&disparity=9&budget_ms={bad}"),
        )
        .await;
        assert_eq!(r.status, 400, "budget_ms={bad}");
        assert_eq!(
            r.json()["error"]["code"],
            "bad_parameter",
            "budget_ms={bad}"
        );
    }

    // metrics: answered, granted vs asked, rejections, prediction error
    let m = metrics(&server).await;
    let q = [("mode", "quantized")];
    assert!(metric(&m, "bi3d_budget_requests_total", &q) >= 3.0, "{m}");
    assert!(
        metric(&m, "bi3d_budget_planes_granted_total", &q)
            < metric(&m, "bi3d_budget_planes_asked_total", &q)
    );
    assert_eq!(metric(&m, "bi3d_budget_rejections_total", &q), 1.0);
    assert_eq!(
        metric(
            &m,
            "bi3d_request_failures_total",
            &[("reason", "budget_too_small")]
        ),
        1.0
    );
    assert!(metric(&m, "bi3d_budget_error_seconds_count", &q) >= 3.0);
}

/// Under `upscale=auto` a budget gives up the upsampling before it gives up planes; a fixed factor is
/// kept (the request said so), so the same budget refuses it. The warm-up ran the 2x size.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_budget_lowers_upscale_before_planes() {
    let server = Server::start(&["--warmup-upscale", "true"]);
    let c = reqwest::Client::new();
    // before any request: the warm-up measured 288x384 upsampled 2x (what upscale=auto runs it at)
    let up = cost_entry(&server, "binary", [576, 768]).await.unwrap();
    assert_eq!(
        up["samples"], 2,
        "binary and quantized calibrated at 2x: {up}"
    );
    assert!(
        cost_entry(&server, "continuous", [576, 768])
            .await
            .is_none(),
        "the continuous head never runs upsampled"
    );
    let q = "mode=binary&disparity=9&upscale=auto&format=npy";
    let json = "mode=binary&disparity=9&upscale=auto&format=json";
    // tsukuba (288x384) runs at 2x under auto: a generous budget keeps it, and teaches the 576x768 cost
    let plain = post(&c, &server, q).await;
    let generous = post(&c, &server, &format!("{q}&budget_ms=600000")).await;
    assert_eq!((plain.status, generous.status), (200, 200));
    assert_eq!(generous.header("x-bi3d-upscale"), "2");
    assert_eq!(generous.header("x-bi3d-upscale-asked"), "2");
    assert_eq!(
        plain.body, generous.body,
        "a generous budget changed the answer"
    );
    assert!(plain.header("x-bi3d-upscale-asked").is_empty());

    // a budget between the predicted work at 1x and at 2x: the plane at the input's size
    let at = |(f, s): (f64, f64)| f + s;
    let one = at(cost_line(&server, "binary").await);
    let two = at(cost_line_at(&server, "binary", [576, 768]).await);
    assert!(two > one * 1.5, "2x predicted {two} ms vs 1x {one} ms");
    let budget = ((one + two) / 2.0).round();
    let tight = post(&c, &server, &format!("{json}&budget_ms={budget}")).await;
    tight.expect_status(200);
    let s = tight.json();
    assert_eq!(
        s["upscale"], 1,
        "budget {budget} ms (1x {one}, 2x {two}): {s}"
    );
    assert_eq!(s["budget"]["upscale_asked"], 2);
    assert_eq!(s["budget"]["planes_used"], 1);
    assert!(s["budget"]["predicted_ms"].as_f64().unwrap() <= budget);
    assert_eq!(tight.header("x-bi3d-upscale"), "1");
    let npy = post(&c, &server, &format!("{q}&budget_ms={budget}")).await;
    let input_size = post(&c, &server, "mode=binary&disparity=9&format=npy").await;
    if npy.header("x-bi3d-upscale") == "1" {
        assert_eq!(
            npy.body, input_size.body,
            "the 1x answer differs from upscale=1's"
        );
    }

    // over gRPC the same: EstimateResponse.upscale is the factor run, Budget.upscale_asked auto's
    let mut g = DepthClient::connect(server.grpc.clone()).await.unwrap();
    let (l, r) = pair();
    let resp = g
        .estimate(pb::EstimateRequest {
            left: image(l),
            right: image(r),
            params: Some(pb::DepthParams {
                mode: pb::Mode::Binary as i32,
                disparity: Some(9.0),
                upscale: Some("auto".into()),
                budget_ms: Some(budget),
                ..Default::default()
            }),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(resp.upscale, 1);
    assert_eq!(resp.budget.unwrap().upscale_asked, 2);

    // the same budget with upscale=2 fixed: refused, the cheapest plan named at its size
    let r = post(
        &c,
        &server,
        &format!("mode=binary&disparity=9&upscale=2&budget_ms={budget}"),
    )
    .await;
    r.expect_status(422);
    let e = r.json();
    assert_eq!(e["error"]["code"], "budget_too_small");
    let msg = e["error"]["message"].as_str().unwrap();
    assert!(msg.contains("576x768"), "{msg}");

    // the factor lowered, counted: the tight HTTP JSON and (if it ran at 1x) npy answers, and gRPC's
    let m = metrics(&server).await;
    let lowered = metric(
        &m,
        "bi3d_budget_upscale_lowered_total",
        &[("mode", "binary")],
    );
    let expect = 2.0 + f64::from(npy.header("x-bi3d-upscale") == "1");
    assert_eq!(lowered, expect, "{m}");
    assert_eq!(
        metric(
            &m,
            "bi3d_budget_upscale_lowered_total",
            &[("mode", "quantized")]
        ),
        0.0
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_busy_server_grants_fewer_planes() {
    let server = Arc::new(Server::start(&[]));
    let c = reqwest::Client::new();
    // one unbudgeted run of the same planes, so the model knows them
    let first = post(&c, &server, "mode=quantized&levels=16&format=json").await;
    assert_eq!(first.status, 200);
    let (fixed, per_plane) = cost_line(&server, "binary").await;
    // idle: every plane of levels=16 fits with a third to spare
    let budget = ((fixed + per_plane * 15.0) * 1.35).round();
    let q = format!("mode=quantized&levels=16&format=json&budget_ms={budget}");
    let idle = post(&c, &server, &q).await;
    assert_eq!(idle.status, 200);
    assert_eq!(idle.planes().len(), 15, "idle, budget {budget} ms");
    assert_eq!(idle.json()["budget"]["queued_ms"], 0.0);

    // three clients keep the server busy with the same work, unbudgeted
    let stop = Arc::new(AtomicBool::new(false));
    let mut bg = Vec::new();
    for _ in 0..3 {
        let (server, stop) = (server.clone(), stop.clone());
        bg.push(tokio::spawn(async move {
            let c = reqwest::Client::new();
            while !stop.load(Ordering::Relaxed) {
                let r = post(&c, &server, "mode=quantized&levels=16&format=json").await;
                assert_eq!(r.status, 200);
            }
        }));
    }
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let mut outcomes = Vec::new();
    for _ in 0..3 {
        let busy = post(&c, &server, &q).await;
        match busy.status {
            200 => {
                let b = busy.json()["budget"].clone();
                assert!(b["queued_ms"].as_f64().unwrap() > 0.0, "{b}");
                outcomes.push(busy.planes().len());
            }
            422 => {
                let e = busy.json();
                assert_eq!(e["error"]["code"], "budget_too_small");
                assert!(e["error"]["message"]
                    .as_str()
                    .unwrap()
                    .contains("queued ahead"));
                outcomes.push(0);
            }
            s => panic!("HTTP {s}: {}", String::from_utf8_lossy(&busy.body)),
        }
    }
    stop.store(true, Ordering::Relaxed);
    for t in bg {
        t.await.unwrap();
    }
    assert!(
        outcomes.iter().all(|&n| n < 15),
        "under load the same budget still granted {outcomes:?} of 15 planes"
    );
}

/// How often a budgeted stream is run before its refusals count. Its budget sits midway between the
/// cheapest plan and the full one on the cost line read just before, but every frame teaches the
/// model as it runs (a plane count it had not measured moves the line, the margin follows the
/// overruns, the decode is charged to the budget too), and where a plane costs little beside the
/// fixed work (a fast machine) that can lift the cheapest plan over the budget: a frame refused as
/// `budget_too_small` is then the model moving, not a fault, and the stream runs again on the line as
/// it stands after.
const TRIES: usize = 3;

fn refused_for_budget(m: &pb::StreamResponse) -> bool {
    matches!(&m.result, Some(pb::stream_response::Result::Error(e)) if e.code == "budget_too_small")
}

fn image(bytes: Vec<u8>) -> Option<pb::Image> {
    Some(pb::Image {
        data: Some(pb::image::Data::Encoded(bytes)),
    })
}

fn pair() -> (Vec<u8>, Vec<u8>) {
    let (l, r) = dev_pair(TSUKUBA);
    (std::fs::read(l).unwrap(), std::fs::read(r).unwrap())
}

fn stream_config(cfg: pb::StreamConfig) -> pb::StreamRequest {
    pb::StreamRequest {
        message: Some(pb::stream_request::Message::Config(cfg)),
    }
}

fn frame(seq: u64) -> pb::StreamRequest {
    let (l, r) = pair();
    pb::StreamRequest {
        message: Some(pb::stream_request::Message::Frame(pb::Frame {
            sequence: seq,
            timestamp_ns: 0,
            left: image(l),
            right: image(r),
        })),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn budgets_over_grpc() {
    let server = Server::start(&[]);
    let mut c = DepthClient::connect(server.grpc.clone())
        .await
        .unwrap()
        .max_decoding_message_size(64 << 20);
    // GetModel's continuous cost line at the test pair's padded size, and the budget margin
    let continuous = |mut c: DepthClient<tonic::transport::Channel>| async move {
        let model = c
            .get_model(pb::GetModelRequest {})
            .await
            .unwrap()
            .into_inner();
        let e = model
            .cost_model
            .iter()
            .find(|e| e.head == "continuous" && (e.padded_height, e.padded_width) == (288, 384))
            .unwrap_or_else(|| panic!("GetModel has no continuous cost model: {model:?}"));
        assert!(e.samples >= 2 && e.per_plane_ms > 0.0);
        ((e.fixed_ms, e.per_plane_ms), model.budget_margin)
    };
    let (l, r) = pair();
    let req = |p: pb::DepthParams| pb::EstimateRequest {
        left: image(l.clone()),
        right: image(r.clone()),
        params: Some(p),
    };
    let quantized = |budget: Option<f64>| pb::DepthParams {
        mode: pb::Mode::Quantized as i32,
        levels: Some(8),
        budget_ms: budget,
        ..Default::default()
    };
    // generous: all planes, the budget reported
    let a = c
        .estimate(req(quantized(Some(600000.0))))
        .await
        .unwrap()
        .into_inner();
    let b = a.budget.expect("a budget report");
    assert_eq!((b.planes_asked, b.planes_used), (7, 7));
    assert_eq!(a.planes_px.len(), 7);
    assert!(b.predicted_ms > 0.0 && b.actual_ms > 0.0);
    let plain = c.estimate(req(quantized(None))).await.unwrap().into_inner();
    assert!(plain.budget.is_none());
    assert_eq!(plain.disparity, a.disparity);
    // too small
    let e = c.estimate(req(quantized(Some(1.0)))).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
    assert!(
        e.message().starts_with("budget_too_small"),
        "{}",
        e.message()
    );
    assert!(e.message().contains("predicted minimum"));
    // bad values
    for bad in [0.0, -1.0, f64::NAN, 1e12] {
        let e = c.estimate(req(quantized(Some(bad)))).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{bad}");
        assert!(e.message().contains("budget_ms"), "{}", e.message());
    }

    // a fixed stream with a per-frame budget: every frame full depth at a coarser step
    // (65 planes at full depth's 3 px step, 2 the fewest a coarser step keeps)
    let full = pb::DepthParams {
        mode: pb::Mode::Full as i32,
        ..Default::default()
    };
    for attempt in 1..=TRIES {
        let (cline, margin) = continuous(c.clone()).await;
        let budget = budget_between(cline, margin, 2.0, 65.0);
        let mut msgs = vec![stream_config(pb::StreamConfig {
            params: Some(full.clone()),
            max_inflight: 1,
            frame_budget_ms: Some(budget),
            ..Default::default()
        })];
        msgs.extend((0..3).map(frame));
        let out: Vec<pb::StreamResponse> = c
            .stream_estimate(futures::stream::iter(msgs))
            .await
            .unwrap()
            .into_inner()
            .map(|m| m.unwrap())
            .collect()
            .await;
        if attempt < TRIES && out.iter().any(refused_for_budget) {
            eprintln!("try {attempt}: the cost line moved under the stream: {out:?}");
            continue;
        }
        assert_eq!(out.len(), 3);
        for m in out {
            let Some(pb::stream_response::Result::Depth(d)) = m.result else {
                panic!("frame {} failed: {:?}", m.sequence, m.result);
            };
            let b = d.budget.expect("a budget report per frame");
            assert_eq!(b.budget_ms, budget);
            assert!(b.planes_used < 65 && b.step_px > 3, "{b:?}");
            assert_eq!(d.range.unwrap().step_px, b.step_px);
        }
        break;
    }

    // an adaptive stream: the range keeps its span, its step grows to fit the frame budget
    let adaptive = pb::AdaptiveConfig {
        near_min: Some(24.0),
        near_max: Some(96.0),
        fence: Some(12.0),
        ..Default::default()
    };
    let run_adaptive = |budget: Option<f64>| {
        let mut c = c.clone();
        async move {
            let mut msgs = vec![stream_config(pb::StreamConfig {
                params: Some(pb::DepthParams::default()),
                max_inflight: 1,
                adaptive: Some(adaptive),
                frame_budget_ms: budget,
                ..Default::default()
            })];
            msgs.push(frame(0));
            let mut out = c
                .stream_estimate(futures::stream::iter(msgs))
                .await
                .unwrap()
                .into_inner();
            out.next().await.unwrap().unwrap()
        }
    };
    let depth = |m: pb::StreamResponse| match m.result {
        Some(pb::stream_response::Result::Depth(d)) => d,
        other => panic!("adaptive frame failed: {other:?}"),
    };
    let plain = depth(run_adaptive(None).await);
    let wide = plain.adaptive.unwrap().range.unwrap();
    assert_eq!(wide.step_px, 3);
    for attempt in 1..=TRIES {
        let (cline, margin) = continuous(c.clone()).await;
        let m = run_adaptive(Some(budget_between(
            cline,
            margin,
            2.0,
            plain.planes_px.len() as f64,
        )))
        .await;
        if attempt < TRIES && refused_for_budget(&m) {
            eprintln!("try {attempt}: the cost line moved under the stream: {m:?}");
            continue;
        }
        let budgeted = depth(m);
        let r = budgeted.adaptive.unwrap().range.unwrap();
        assert!(r.step_px > 3, "{r:?}");
        assert!(
            r.min_px <= wide.min_px && r.max_px == wide.max_px,
            "{r:?} vs {wide:?}"
        );
        assert!(budgeted.budget.unwrap().planes_used < plain.planes_px.len() as u32);
        break;
    }

    // a budget given twice is a bad config
    let msgs = vec![stream_config(pb::StreamConfig {
        params: Some(pb::DepthParams {
            budget_ms: Some(100.0),
            ..full
        }),
        frame_budget_ms: Some(100.0),
        ..Default::default()
    })];
    let e = c
        .stream_estimate(futures::stream::iter(msgs))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("frame_budget_ms"), "{}", e.message());
}

/// `--calibration-cache`: a start measures its calibration and keeps it; a restart with the same work
/// settings takes the same points instead of measuring (a setting that does not change the work,
/// such as a body limit, does not matter), one with other work settings measures and keeps its
/// own, and a damaged file is measured over and mended.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restart_reuses_its_calibration() {
    let dir = std::env::temp_dir().join(format!(
        "bi3d-test-calibration-restart-{}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    let dir_s = dir.to_str().unwrap().to_string();
    let env = [("BI3D_CALIBRATION_CACHE", dir_s.as_str())];
    async fn model(s: &Server) -> serde_json::Value {
        get_json(&format!("{}/v1/model", s.http)).await
    }

    let mut first = Server::start_env(&[], &env);
    let m1 = model(&first).await;
    let said = m1["calibration"].as_str().unwrap().to_string();
    let file = said
        .strip_prefix("measured, saved: ")
        .unwrap_or_else(|| panic!("{said}"))
        .to_string();
    assert!(std::path::Path::new(&file).starts_with(&dir), "{file}");
    assert!(!m1["cost_model"].as_array().unwrap().is_empty());
    assert!(!m1["memory_model"].as_array().unwrap().is_empty());
    assert!(first
        .log()
        .contains("measured the cost model's first points"));
    first.terminate();
    drop(first);

    let second = Server::start_env(&["--max-body-bytes", "9000000"], &env);
    let m2 = model(&second).await;
    assert_eq!(
        m2["calibration"]
            .as_str()
            .unwrap()
            .split(" (")
            .next()
            .unwrap(),
        format!("reused: {file}"),
        "{}",
        m2["calibration"]
    );
    assert_eq!(m2["cost_model"], m1["cost_model"]);
    assert_eq!(m2["memory_model"], m1["memory_model"]);
    let log = second.log();
    assert!(log.contains("reused from the calibration cache"), "{log}");
    assert!(
        !log.contains("measured the cost model's first points"),
        "{log}"
    );
    // the reused points serve: a request is answered, and the model goes on learning from it
    let (l, r) = dev_pair(TSUKUBA);
    let c = reqwest::Client::new();
    let resp = c
        .post(format!(
            "{}/depth?mode=binary&disparity=20&format=npy",
            second.http
        ))
        .multipart(upload_form(&l, &r))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    drop(second);

    // another work setting: its own measurement, in its own file
    let third = Server::start_env(&["--segnet-max-batch", "2"], &env);
    let m3 = model(&third).await;
    let said3 = m3["calibration"].as_str().unwrap();
    assert!(said3.starts_with("measured, saved: "), "{said3}");
    assert_ne!(said3, said);
    drop(third);

    // a damaged file: measured over, and mended
    std::fs::write(&file, b"{\"format\":").unwrap();
    let fourth = Server::start_env(&[], &env);
    assert_eq!(model(&fourth).await["calibration"].as_str().unwrap(), said);
    assert!(fourth.log().contains("not usable"), "{}", fourth.log());
    drop(fourth);
    let saved: serde_json::Value = serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
    assert_eq!(saved["format"], "bi3d-calibration/1");
    let _ = std::fs::remove_dir_all(&dir);
}
