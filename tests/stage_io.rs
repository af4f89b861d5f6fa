//! Device-resident stage hand-off (`--stage-io device`), run on the CPU provider where the
//! "device" is host memory: the same IoBinding path a GPU takes (outputs bound where the provider
//! computes them, rows of several stage outputs assembled by the assembling graph, only the answer
//! copied back) must give exactly the host path's answers, alone and batched across clients.

mod common;

use common::*;

const QUERIES: [&str; 6] = [
    "mode=binary&disparity=9",
    "mode=quantized&levels=8",
    "mode=quantized&planes=6,12,18",
    "mode=selective&min=3&max=21",
    "mode=full",
    "mode=full&cdf=paper",
];

async fn stage_io(server: &Server) -> String {
    let v = get_json(&format!("{}/v1/model", server.http)).await;
    v["stage_io"].as_str().unwrap_or_default().to_string()
}

/// POST /depth with dev pair `pair`: the status and the body as bytes.
async fn post(http: &str, q: &str, pair: &str) -> (u16, bytes::Bytes) {
    let resp = reqwest::Client::new()
        .post(format!("{http}/depth?{q}"))
        .multipart(pair_form(pair))
        .send()
        .await
        .unwrap();
    (resp.status().as_u16(), resp.bytes().await.unwrap())
}

/// As `post`, `format=json`, the body parsed.
async fn post_json(http: &str, q: &str, pair: &str) -> (u16, serde_json::Value) {
    let (status, body) = post(http, &format!("{q}&format=json"), pair).await;
    (status, serde_json::from_slice(&body).unwrap_or_default())
}

/// Who computes what the server has kernels for: all by the bundle's graphs, or all by the kernels.
const GRAPHS: &[&str] = &[
    "--pair-cost",
    "graph",
    "--segrefine",
    "graph",
    "--segnet-canvas",
    "graph",
];
const KERNELS: &[&str] = &[
    "--pair-cost",
    "kernel",
    "--segrefine",
    "kernel",
    "--segnet-canvas",
    "kernel",
];

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn device_resident_stages_give_the_host_paths_answers_in_every_mode() {
    // the matching cost, SegRefine and SegNet's canvas from their graphs: the device path computes
    // them where the features are, and the host path would otherwise use the server's kernels
    // (compared below)
    let host = Server::start(GRAPHS);
    // SegNet runs of at most 4 planes: a 7-plane selective range and the full range reach the
    // continuous head as rows of several SegNet outputs, assembled on the device
    let device = Server::start(&["--stage-io", "device", "--segnet-max-batch", "4"]);
    assert_eq!(stage_io(&host).await, "host", "the CPU provider's default");
    assert_eq!(stage_io(&device).await, "device");
    assert!(
        device.log().contains("stage tensors stay in device memory"),
        "the start-up log does not say where stage tensors live:\n{}",
        device.log()
    );
    for pair in ["middlebury2001_tsukuba", "middlebury2001_venus"] {
        let (l, r) = dev_pair(pair);
        for q in QUERIES {
            let a = depth_npy(&host, q, &l, &r).await;
            let b = depth_npy(&device, q, &l, &r).await;
            assert_eq!(a.len(), b.len(), "{pair} {q}");
            let d = max_abs_diff(&a, &b);
            assert!(
                d <= 1e-5,
                "{pair} {q}: device-resident answer differs by {d}"
            );
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn device_resident_batches_of_several_clients_match_their_solo_answers() {
    // a generous batch window so concurrent requests share FeatNet and SegNet runs: SegNet then
    // reads rows of several FeatNet outputs and SegRefine a subset of a run's logits
    let server = Server::start(&[&["--stage-io", "device"][..], &BATCH_WINDOW].concat());
    let queries = [
        ("mode=binary&disparity=9", "middlebury2001_tsukuba"),
        ("mode=quantized&levels=4", "middlebury2001_venus"),
        ("mode=selective&min=3&max=21", "middlebury2001_tsukuba"),
        ("mode=quantized&planes=6,12,18", "middlebury2001_tsukuba"),
    ];
    let (seg, _) = burst_matches_solo(&server, &queries, 8).await;
    assert!(
        seg >= 1.0,
        "no SegNet batch packed more than one request's planes"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_memory_budget_refuses_what_does_not_fit_and_frees_what_requests_held() {
    // at 288x384 (tsukuba) a request's stage tensors take about 14 MiB, at 576x960 (flyingthings)
    // about 71 MiB: with a 40 MiB budget two tsukuba requests fit at once and no flyingthings one
    let server = Server::start(&["--stage-io", "device", "--device-memory-budget-mb", "40"]);
    let model = get_json(&format!("{}/v1/model", server.http)).await;
    assert_eq!(
        model["limits"]["device_memory_budget_bytes"],
        40u64 << 20,
        "{model}"
    );
    let (status, _) = post(
        &server.http,
        "mode=binary&disparity=9",
        "middlebury2001_tsukuba",
    )
    .await;
    assert_eq!(status, 200);
    let (status, body) = post_json(
        &server.http,
        "mode=binary&disparity=9",
        "flyingthings3d_TRAIN_A_0000_0006",
    )
    .await;
    assert_eq!(status, 413, "{body}");
    assert_eq!(body["error"]["code"], "over_memory_budget");
    let msg = body["error"]["message"].as_str().unwrap();
    assert!(
        msg.contains("576x960") && msg.contains("40.0 MiB"),
        "the refusal does not say what was needed of what: {msg}"
    );
    // 8 at once: some run, the ones that find the budget taken get 429 with the reason
    let mut tasks = Vec::new();
    for _ in 0..8 {
        let http = server.http.clone();
        tasks.push(tokio::spawn(async move {
            post_json(&http, "mode=quantized&levels=16", "middlebury2001_tsukuba").await
        }));
    }
    let mut statuses = Vec::new();
    for t in tasks {
        let (status, body) = t.await.unwrap();
        if status == 429 {
            let msg = body["error"]["message"].as_str().unwrap();
            assert!(msg.contains("stage-tensor budget"), "{msg}");
        } else {
            assert_eq!(status, 200, "{body}");
        }
        statuses.push(status);
    }
    assert!(statuses.contains(&200), "{statuses:?}");
    assert!(
        statuses.contains(&429),
        "8 concurrent 14 MiB requests against a 40 MiB budget were never refused: {statuses:?}"
    );
    // every reservation was returned
    let m = metrics(&server).await;
    assert_eq!(
        metric(&m, "bi3d_device_memory_reserved_bytes", &[]),
        0.0,
        "{m}"
    );
    assert_eq!(
        metric(&m, "bi3d_device_memory_budget_bytes", &[]),
        (40u64 << 20) as f64
    );
    let (status, _) = post_json(&server.http, "mode=full", "middlebury2001_tsukuba").await;
    assert_eq!(status, 200);
}

#[test]
fn the_kernels_equal_their_graphs_within_1e_4() {
    // in-process, as bi3d-bench runs them: the server's kernels against the shipped bundle's
    // paircost and segrefine graphs on ONNX Runtime's CPU provider, on the same inputs, at
    // tsukuba's and a KITTI frame's feature sizes and at the smallest input (32 columns: most
    // disparities have no match at all; the guided filter's grid is 24x24)
    use clap::Parser;
    let config = bi3d_server::config::Config::parse_from([
        "bi3d-server".into(),
        "--warmup".into(),
        "none".into(),
        "--model".into(),
        model_dir().into_os_string(),
        "--ort-lib".into(),
        ort_lib().into_os_string(),
    ] as [std::ffi::OsString; 7]);
    let service = bi3d_server::build_service(
        &config,
        std::sync::Arc::new(bi3d_server::metrics::Metrics::new()),
    )
    .unwrap();
    let engine = service.engine();
    assert_eq!(
        engine.pair_cost.as_str(),
        "kernel",
        "--pair-cost auto on the host path"
    );
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(model_dir().join("manifest.json")).unwrap())
            .unwrap();
    let channels = manifest["graphs"]["paircost"]["outputs"][0]["shape"][1]
        .as_u64()
        .unwrap();
    for (h, w) in [(96, 128), (128, 416), (32, 32)] {
        let c = engine
            .pair_cost_check(h, w, 1)
            .unwrap()
            .expect("the bundle names a kernel");
        assert_eq!(c.channels as u64, channels);
        assert!(
            c.max_abs_diff <= 1e-4,
            "{h}x{w}: the kernel's cost differs from the graph's by {}",
            c.max_abs_diff
        );
    }
    assert_eq!(
        engine.segnet_canvas.as_str(),
        "kernel",
        "--segnet-canvas auto"
    );
    for (planes, h, w) in [(1, 96, 128), (3, 128, 416), (2, 32, 32)] {
        let c = engine
            .canvas_check(planes, h, w, 1)
            .unwrap()
            .expect("the bundle has a canvas graph whose canvas the server builds");
        assert_eq!(c.canvas[0], planes);
        assert!(
            c.max_abs_diff <= 1e-4,
            "{planes}x{h}x{w}: the canvas kernel with the canvas graph differs from SegNet's graph by {}",
            c.max_abs_diff
        );
    }
    assert_eq!(engine.segrefine.as_str(), "kernel", "--segrefine auto");
    for (planes, h, w) in [(1, 96, 128), (3, 128, 416), (2, 32, 32)] {
        let c = engine
            .refine_check(planes, h, w, 1)
            .unwrap()
            .expect("the bundle names a SegRefine kernel");
        assert_eq!(c.planes, [planes, h * 3, w * 3]);
        // the guided filter's 3x3 solve divides by a determinant of variances ~1e-3: its rounding
        // is larger than the convolutions' (measured 8e-6 max, 3e-7 mean at KITTI size)
        assert!(
            c.max_abs_diff <= 1e-4 && c.mean_abs_diff <= 1e-6,
            "{planes}x{h}x{w}: the SegRefine kernel differs from the graph by {} (mean {})",
            c.max_abs_diff,
            c.mean_abs_diff
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_kernel_and_the_graph_give_the_same_answers_and_the_server_says_which_ran() {
    let kernel = Server::start(KERNELS);
    let graph = Server::start(GRAPHS);
    for (server, by) in [(&kernel, "kernel"), (&graph, "graph")] {
        let v = get_json(&format!("{}/v1/model", server.http)).await;
        for field in ["pair_cost", "segrefine", "segnet_canvas"] {
            assert_eq!(v[field], by, "/v1/model {field}");
            let said = format!("{field}=\"{by}\"");
            assert!(
                server.log().contains(&said),
                "the start-up log does not say who computes {field} ({by}):\n{}",
                server.log()
            );
        }
    }
    for pair in ["middlebury2001_tsukuba", "middlebury2001_venus"] {
        let (l, r) = dev_pair(pair);
        for q in QUERIES {
            let a = depth_npy(&kernel, q, &l, &r).await;
            let b = depth_npy(&graph, q, &l, &r).await;
            assert_eq!(a.len(), b.len(), "{pair} {q}");
            let d = max_abs_diff(&a, &b);
            let mean = mean_abs_diff(&a, &b);
            // the cost and the canvas differ in float rounding (≈ 1e-7) and SegRefine's guided filter a little
            // more (its 3x3 solve: up to 3e-5 on these pairs): confidences and the monotone head by
            // about as much, quantized labels not at all; the aggregated head's per-pixel minimum
            // over planes may pick a neighbouring sub-pixel value where two costs nearly tie
            // (measured: max 0.015 px, mean 2e-6 px)
            let (max, mean_max) = match q {
                q if q.contains("quantized") => (0.0, 0.0),
                q if q.contains("selective") || q == "mode=full" => (0.05, 1e-4),
                _ => (1e-4, 1e-5),
            };
            assert!(
                d <= max && mean <= mean_max,
                "{pair} {q}: the kernel's answer differs from the graph's by up to {d} (mean {mean})"
            );
        }
    }
    for flag in ["--pair-cost", "--segrefine", "--segnet-canvas"] {
        let err = start_up_error(&[flag, "kernel", "--stage-io", "device"]);
        assert!(
            err.contains(&format!("{flag} kernel cannot apply"))
                && err.contains("--stage-io device"),
            "{err}"
        );
    }
}
