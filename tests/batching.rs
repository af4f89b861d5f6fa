//! Batching across clients, admission control and cancellation, against the real server.

mod common;

use std::time::{Duration, Instant};

use common::*;

fn form(pair: &str) -> reqwest::multipart::Form {
    pair_form(pair)
}

async fn npy(server: &Server, q: &str, pair: &str) -> Vec<f32> {
    let (l, r) = dev_pair(pair);
    depth_npy(server, q, &l, &r).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_clients_get_exactly_their_solo_results_and_batches_form() {
    // a generous batch window so that concurrent requests share runs
    let server = Server::start(&BATCH_WINDOW);
    let queries = [
        ("mode=binary&disparity=9", "middlebury2001_tsukuba"),
        ("mode=quantized&levels=4", "middlebury2001_tsukuba"),
        ("mode=quantized&planes=6,12,18", "middlebury2001_tsukuba"),
        ("mode=selective&min=3&max=21", "middlebury2001_tsukuba"),
    ];
    // alone on the server, a request's jobs do not wait out the window at FeatNet and SegNet
    // (80 ms of the 40 ms window twice): nothing else could join their batches
    for _ in 0..3 {
        let r = reqwest::Client::new()
            .post(format!("{}/depth?{}&format=npy", server.http, queries[1].0))
            .multipart(form(queries[1].1))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        let queued: f64 = r.headers()["x-bi3d-queue-ms"]
            .to_str()
            .unwrap()
            .parse()
            .unwrap();
        assert!(queued < 30.0, "a lone request queued {queued} ms");
    }
    // 8 clients at once, two of each kind
    let (seg, feat) = burst_matches_solo(&server, &queries, 8).await;
    assert!(
        seg >= 1.0,
        "no SegNet batch packed more than one request's planes"
    );
    assert!(feat >= 1.0, "no FeatNet batch carried more than one pair");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn pairs_padded_differently_to_one_size_batch_and_keep_their_own_padding() {
    // tsukuba (384 wide: no padding) and its right 360 columns (24 columns of padding to 384): one
    // padded size, so their planes share SegNet runs, and each plane's left border must use its
    // own pair's padding
    let dir = std::env::temp_dir().join(format!("bi3d-batch-pad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (l, r) = dev_pair("middlebury2001_tsukuba");
    for (src, name) in [(l, "left.png"), (r, "right.png")] {
        let img = image::open(src).unwrap();
        img.crop_imm(24, 0, 360, img.height())
            .save(dir.join(name))
            .unwrap();
    }
    let cropped: &'static str = Box::leak(dir.to_string_lossy().into_owned().into_boxed_str());
    let server = Server::start(&BATCH_WINDOW);
    let queries = [
        ("mode=binary&disparity=30", "middlebury2001_tsukuba"),
        ("mode=binary&disparity=30", cropped),
        ("mode=quantized&levels=4", "middlebury2001_tsukuba"),
        ("mode=quantized&levels=4", cropped),
    ];
    let (seg, _) = burst_matches_solo(&server, &queries, 8).await;
    assert!(
        seg >= 1.0,
        "no SegNet batch packed more than one request's planes"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_full_server_answers_429_with_retry_after_and_recovers() {
    let server = Server::start(&["--max-inflight", "2"]);
    let mut tasks = Vec::new();
    for _ in 0..8 {
        let url = format!("{}/depth?mode=quantized&levels=16&format=json", server.http);
        tasks.push(tokio::spawn(async move {
            let r = reqwest::Client::new()
                .post(url)
                .multipart(form("middlebury2001_tsukuba"))
                .send()
                .await
                .unwrap();
            let status = r.status().as_u16();
            let retry = r
                .headers()
                .get("retry-after")
                .map(|v| v.to_str().unwrap().to_string());
            let body: serde_json::Value = r.json().await.unwrap();
            (status, retry, body)
        }));
    }
    let mut statuses = Vec::new();
    for t in tasks {
        let (status, retry, body) = t.await.unwrap();
        if status == 429 {
            assert_eq!(body["error"]["code"], "overloaded");
            assert!(
                retry.is_some_and(|r| r.parse::<u64>().unwrap() >= 1),
                "429 without Retry-After"
            );
        } else {
            assert_eq!(status, 200, "{body}");
        }
        statuses.push(status);
    }
    assert!(
        statuses.contains(&429),
        "8 concurrent requests against --max-inflight 2 were never refused: {statuses:?}"
    );
    assert!(statuses.contains(&200));
    // once the burst is over, the server serves again
    let v = npy(&server, "mode=binary&disparity=9", "middlebury2001_tsukuba").await;
    assert_eq!(v.len(), 384 * 288);
    let m = metrics(&server).await;
    assert!(
        metric(
            &m,
            "bi3d_request_failures_total",
            &[("reason", "overloaded")]
        ) >= 1.0
    );
    assert_eq!(
        metric(&m, "bi3d_inflight_requests", &[("transport", "http")]),
        0.0
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_client_that_disconnects_does_not_get_its_planes_run() {
    // one plane per SegNet run, so a 63-plane request is 63 queued jobs
    let server = Server::start(&["--segnet-max-batch", "1", "--max-batch-wait-us", "0"]);
    let before = metrics(&server).await;
    let planes_before = metric(&before, "bi3d_planes_total", &[("stage", "segnet")]);
    let url = format!("{}/depth?mode=quantized&levels=64&format=json", server.http);
    let task = tokio::spawn(async move {
        reqwest::Client::new()
            .post(url)
            .multipart(form("middlebury2001_venus"))
            .send()
            .await
    });
    // let it get past decoding and FeatNet and start on its planes, then hang up
    let t = Instant::now();
    loop {
        tokio::time::sleep(Duration::from_millis(50)).await;
        let m = metrics(&server).await;
        if metric(&m, "bi3d_planes_total", &[("stage", "segnet")]) > planes_before {
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "the request never reached SegNet"
        );
    }
    task.abort();
    let _ = task.await;
    tokio::time::sleep(Duration::from_secs(3)).await;
    let m = metrics(&server).await;
    let run = metric(&m, "bi3d_planes_total", &[("stage", "segnet")]) - planes_before;
    let abandoned = metric(
        &m,
        "bi3d_dropped_jobs_total",
        &[("stage", "segnet"), ("reason", "abandoned")],
    );
    println!("planes run after the client left: {run} of 63; segnet jobs dropped as abandoned: {abandoned}");
    assert!(
        abandoned >= 1.0,
        "no queued plane was dropped after the client disconnected"
    );
    assert!(run < 63.0, "all 63 planes ran for a client that had gone");
    assert_eq!(
        metric(&m, "bi3d_inflight_requests", &[("transport", "http")]),
        0.0
    );
    assert!(metric(&m, "bi3d_queue_depth", &[("stage", "segnet")]) == 0.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_expired_deadline_is_answered_504_and_costs_no_more_planes() {
    let server = Server::start(&["--segnet-max-batch", "1", "--max-batch-wait-us", "0"]);
    let r = reqwest::Client::new()
        .post(format!(
            "{}/depth?mode=quantized&levels=64&timeout_ms=300&format=json",
            server.http
        ))
        .multipart(form("middlebury2001_venus"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 504);
    let v: serde_json::Value = r.json().await.unwrap();
    assert_eq!(v["error"]["code"], "deadline_exceeded");
    tokio::time::sleep(Duration::from_secs(2)).await;
    let m = metrics(&server).await;
    assert!(metric(&m, "bi3d_request_failures_total", &[("reason", "timeout")]) >= 1.0);
    assert!(metric(&m, "bi3d_queue_depth", &[("stage", "segnet")]) == 0.0);
}
