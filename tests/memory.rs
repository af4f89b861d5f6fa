//! The host-memory budget (issue 38), against the real binary on loopback: a request that could
//! never fit is refused at once with the reason, concurrent large requests stay within the budget
//! (the server's resident set sampled from /proc while they run), and the memory comes back after
//! the load. Each test is bounded: a few 1080p requests on the CPU provider (about 30-60 s on two
//! shared cores), no 4K request runs.

mod common;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use bi3d_api::proto as pb;
use bi3d_server::grpc::DepthClient;
use common::*;
use reqwest::multipart::{Form, Part};

fn png_gray(w: u32, h: u32) -> Vec<u8> {
    let img = image::GrayImage::from_fn(w, h, |x, y| image::Luma([((x * 7 + y * 13) % 251) as u8]));
    let mut v = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut v), image::ImageFormat::Png)
        .unwrap();
    v
}

fn form(l: &[u8], r: &[u8]) -> Form {
    Form::new()
        .part("left", Part::bytes(l.to_vec()).file_name("l.png"))
        .part("right", Part::bytes(r.to_vec()).file_name("r.png"))
}

/// Status, Retry-After, the JSON body (when it is JSON) and the time to the answer.
async fn post(
    server: &Server,
    query: &str,
    l: &[u8],
    r: &[u8],
) -> (u16, Option<String>, serde_json::Value, Duration) {
    let t = Instant::now();
    let resp = reqwest::Client::new()
        .post(format!("{}/depth?{query}", server.http))
        .multipart(form(l, r))
        .timeout(Duration::from_secs(300))
        .send()
        .await
        .unwrap();
    let status = resp.status().as_u16();
    let retry = resp
        .headers()
        .get("retry-after")
        .and_then(|v| v.to_str().ok())
        .map(str::to_string);
    let body = resp.bytes().await.unwrap();
    let json = serde_json::from_slice(&body).unwrap_or(serde_json::Value::Null);
    (status, retry, json, t.elapsed())
}

/// The server's resident set, sampled every 20 ms from /proc/<pid>/status until stopped: the
/// largest VmRSS seen, kB.
struct RssSampler {
    stop: Arc<AtomicBool>,
    peak_kb: Arc<AtomicU64>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl RssSampler {
    fn start(pid: u32) -> RssSampler {
        let stop = Arc::new(AtomicBool::new(false));
        let peak_kb = Arc::new(AtomicU64::new(0));
        let (s, p) = (stop.clone(), peak_kb.clone());
        let thread = std::thread::spawn(move || {
            while !s.load(Ordering::Relaxed) {
                let status =
                    std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
                let kb = status
                    .lines()
                    .find_map(|l| l.strip_prefix("VmRSS:"))
                    .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
                    .unwrap_or(0);
                p.fetch_max(kb, Ordering::Relaxed);
                std::thread::sleep(Duration::from_millis(20));
            }
        });
        RssSampler {
            stop,
            peak_kb,
            thread: Some(thread),
        }
    }

    fn finish(mut self) -> u64 {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            t.join().unwrap();
        }
        self.peak_kb.load(Ordering::Relaxed)
    }
}

/// One test at a time: each loads its server with the largest requests this machine takes, and a
/// second such server beside it on the same cores turns the first one's answers into timeouts
/// (CI: 7 of 8 1080p requests 504 while the 4K full-mode test ran) and its RSS figures into the sum
/// of both.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

async fn limits(server: &Server) -> serde_json::Value {
    get_json(&format!("{}/v1/model", server.http)).await["limits"].clone()
}

#[tokio::test(flavor = "multi_thread")]
async fn full_mode_at_the_largest_size_is_refused_at_once_or_answered_within_the_budget() {
    let _alone = ONE_AT_A_TIME.lock().await;
    let server = Server::start(&[]);
    let l = limits(&server).await;
    let budget = l["memory_budget_bytes"].as_u64().unwrap();
    let rule = l["memory_budget_rule"].as_str().unwrap().to_string();
    assert!(budget > 0, "the default budget is set: {l}");
    assert!(
        rule.contains("MemTotal") || rule.contains("cgroup"),
        "the rule names its source: {rule}"
    );
    assert!(l["memory_idle_bytes"].as_u64().unwrap() > 0, "{l}");
    // exactly --max-pixels (4096x2160), padded as it is
    let (w, h) = (3840, 2304);
    let img = png_gray(w, h);
    let sampler = RssSampler::start(server.pid());
    let (status, _, body, took) = post(&server, "mode=full", &img, &img).await;
    let peak_kb = sampler.finish().max(server.peak_rss_kb());
    println!(
        "full {w}x{h}: {status} in {:.2} s, peak RSS {} MB, budget {} MB ({rule}); {body}",
        took.as_secs_f64(),
        peak_kb >> 10,
        budget >> 20
    );
    if status == 413 {
        assert!(took < Duration::from_secs(1), "refused in {took:?}");
        assert_eq!(body["error"]["code"], "over_memory_budget", "{body}");
        let msg = body["error"]["message"].as_str().unwrap();
        assert!(
            msg.contains("host memory") && msg.contains("--memory-budget-mb"),
            "{msg}"
        );
        let m = metrics(&server).await;
        assert_eq!(
            metric(
                &m,
                "bi3d_host_memory_refusals_total",
                &[("reason", "over_budget")]
            ),
            1.0
        );
        // gRPC says the same with a status
        let mut c = DepthClient::connect(server.grpc.clone())
            .await
            .unwrap()
            .max_encoding_message_size(64 << 20);
        let image = || {
            Some(pb::Image {
                data: Some(pb::image::Data::Encoded(img.clone())),
            })
        };
        let t = Instant::now();
        let e = c
            .estimate(pb::EstimateRequest {
                left: image(),
                right: image(),
                params: Some(pb::DepthParams {
                    mode: pb::Mode::Full as i32,
                    ..Default::default()
                }),
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
        assert!(e.message().contains("host memory"), "{e:?}");
        assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());
    } else {
        assert_eq!(status, 200, "{body}");
        assert!(
            peak_kb << 10 <= budget,
            "peak {} MB over the budget {} MB",
            peak_kb >> 10,
            budget >> 20
        );
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn eight_concurrent_1080p_requests_stay_within_the_budget_and_memory_comes_back() {
    let _alone = ONE_AT_A_TIME.lock().await;
    let server = Server::start(&[]);
    let budget = limits(&server).await["memory_budget_bytes"]
        .as_u64()
        .unwrap();
    let idle_kb = server.rss_kb();
    let img = png_gray(1920, 1080);
    let sampler = RssSampler::start(server.pid());
    let t = Instant::now();
    let answers = futures::future::join_all(
        (0..8).map(|_| post(&server, "mode=binary&disparity=9", &img, &img)),
    )
    .await;
    // a request refused because the others held the budget (429, Retry-After) is retried as a
    // client would: the size's peak is predicted from the warm-up's small sizes until it has run
    // alone, and that prediction can be several times the real peak (CI saw 2 of 8 refused once)
    let first: Vec<u16> = answers.iter().map(|a| a.0).collect();
    let mut codes = Vec::new();
    for (status, retry, body, _) in answers {
        let mut status = status;
        if status == 429 {
            assert_eq!(retry.as_deref(), Some("1"), "{body}");
            let msg = body["error"]["message"].as_str().unwrap_or("");
            assert!(msg.contains("host memory"), "{body}");
            println!("refused on the first try, retried: {msg}");
            tokio::time::sleep(Duration::from_secs(1)).await;
            status = post(&server, "mode=binary&disparity=9", &img, &img).await.0;
        }
        codes.push(status);
    }
    let took = t.elapsed();
    let peak_kb = sampler.finish();
    // what goes back: tensors of 1 MiB and more are returned to the kernel when freed (malloc's
    // tunables, ONNX Runtime's arena off) and the heaps trimmed once idle
    tokio::time::sleep(Duration::from_secs(2)).await;
    let after_kb = server.rss_kb();
    println!(
        "8 x 1080p binary in {:.1} s: first tries {first:?}, answered {codes:?}; RSS idle {} MB, peak {} MB, after {} MB; budget {} MB",
        took.as_secs_f64(),
        idle_kb >> 10,
        peak_kb >> 10,
        after_kb >> 10,
        budget >> 20
    );
    assert!(codes.iter().all(|&c| c == 200), "{codes:?}");
    assert!(
        first.iter().filter(|&&c| c == 200).count() >= 4,
        "most of the 8 are answered on their first try: {first:?}"
    );
    assert!(peak_kb << 10 <= budget, "peak over the budget");
    // the resident set comes back to within 20 % of its idle figure
    assert!(
        after_kb * 5 <= idle_kb * 6,
        "RSS after the load {} MB, idle {} MB, peak {} MB",
        after_kb >> 10,
        idle_kb >> 10,
        peak_kb >> 10
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn a_small_budget_answers_what_fits_and_refuses_the_rest_with_429() {
    let _alone = ONE_AT_A_TIME.lock().await;
    let budget_mb = 4000;
    let server = Server::start(&["--memory-budget-mb", &budget_mb.to_string()]);
    let l = limits(&server).await;
    assert_eq!(l["memory_budget_bytes"], budget_mb << 20);
    assert_eq!(
        l["memory_budget_rule"],
        format!("--memory-budget-mb {budget_mb}")
    );
    let img = png_gray(1920, 1080);
    // alone first: the model learns this size's peak (the warm-up's was at 288x384)
    let (status, _, body, _) = post(&server, "mode=binary&disparity=9", &img, &img).await;
    assert_eq!(status, 200, "{body}");
    let model = get_json(&format!("{}/v1/model", server.http)).await;
    let learned = model["memory_model"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["head"] == "binary" && e["padded"][1].as_u64() == Some(1920))
        .cloned();
    println!("learned at 1080p: {learned:?}");
    assert!(learned.is_some(), "{}", model["memory_model"]);
    let sampler = RssSampler::start(server.pid());
    let answers = futures::future::join_all(
        (0..8).map(|_| post(&server, "mode=binary&disparity=9", &img, &img)),
    )
    .await;
    let peak_kb = sampler.finish();
    let codes: Vec<u16> = answers.iter().map(|a| a.0).collect();
    println!(
        "8 x 1080p binary, budget {budget_mb} MB: {codes:?}, peak RSS {} MB",
        peak_kb >> 10
    );
    assert!(codes.contains(&200) && codes.contains(&429), "{codes:?}");
    for (status, retry, body, took) in &answers {
        if *status == 429 {
            assert_eq!(retry.as_deref(), Some("1"), "{body}");
            let msg = body["error"]["message"].as_str().unwrap();
            assert!(
                msg.contains("host memory") && msg.contains("--memory-budget-mb"),
                "{msg}"
            );
            println!("429 in {:.2} s: {msg}", took.as_secs_f64());
        }
    }
    assert!(peak_kb >> 10 <= budget_mb, "peak over the budget");
    let m = metrics(&server).await;
    let held = metric(&m, "bi3d_host_memory_refusals_total", &[("reason", "held")]);
    assert_eq!(held as usize, codes.iter().filter(|&&c| c == 429).count());
    assert_eq!(metric(&m, "bi3d_host_memory_reserved_bytes", &[]), 0.0);
    assert_eq!(
        metric(&m, "bi3d_host_memory_budget_bytes", &[]),
        (budget_mb << 20) as f64
    );
}

/// The start-up log's `host allocators` line.
fn allocators_line(server: &Server) -> String {
    server
        .log()
        .lines()
        .find(|l| l.contains("host allocators"))
        .unwrap_or_else(|| panic!("no host allocators line in:\n{}", server.log()))
        .to_string()
}

fn environ(pid: u32) -> String {
    std::fs::read(format!("/proc/{pid}/environ"))
        .map(|b| String::from_utf8_lossy(&b).replace('\0', "\n"))
        .unwrap_or_default()
}

#[tokio::test(flavor = "multi_thread")]
async fn malloc_is_tuned_by_re_executing_the_server_and_an_operators_tunables_are_kept() {
    let _alone = ONE_AT_A_TIME.lock().await;
    let huge = std::fs::read_to_string("/sys/kernel/mm/transparent_hugepage/enabled")
        .is_ok_and(|t| !t.contains("[never]"));
    // the default: the same process (its pid is the one started) runs with malloc's tunables
    let server = Server::start(&[]);
    let line = allocators_line(&server);
    assert!(
        line.contains("malloc=GLIBC_TUNABLES=glibc.malloc.hugetlb=1:"),
        "{line}"
    );
    // (/proc's copy of the environment is the one the process was executed with, which glibc's
    // reading of the tunables cuts short after the first: its own copy is whole)
    let env = environ(server.pid());
    assert!(env.lines().any(|l| l == "BI3D_MALLOC_TUNED=1"), "{env}");
    assert!(
        env.contains("GLIBC_TUNABLES=glibc.malloc.hugetlb=1"),
        "{env}"
    );
    let arena = if huge {
        "cpu_arena=Off"
    } else {
        "cpu_arena=Shrink"
    };
    assert!(line.contains(arena), "{line}");
    assert_eq!(
        http_status(&format!("{}/healthz", server.http)).unwrap(),
        200
    );
    drop(server);
    // an operator's own malloc tunables are kept, and the arena then shrinks
    let server = Server::start_env(&[], &[("GLIBC_TUNABLES", "glibc.malloc.arena_max=2")]);
    let line = allocators_line(&server);
    assert!(
        line.contains("GLIBC_TUNABLES=glibc.malloc.arena_max=2 (as given)"),
        "{line}"
    );
    assert!(line.contains("cpu_arena=Shrink"), "{line}");
    assert!(!environ(server.pid()).contains("hugetlb"));
    drop(server);
    // turned off: glibc's defaults, and the arena shrinks
    let server = Server::start(&["--malloc-tuning", "false"]);
    let line = allocators_line(&server);
    assert!(
        line.contains("glibc's defaults (--malloc-tuning false)"),
        "{line}"
    );
    assert!(line.contains("cpu_arena=Shrink"), "{line}");
}
