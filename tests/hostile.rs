//! Hostile clients, on loopback against the real binary: thin and huge images, stalled uploads,
//! streams that never send their config or stop reading, unreadable frames, SIGTERM mid-stream,
//! thousands of small frames, telemetry, and the smaller abuses. Each is bounded in time.

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use bi3d_api::proto as pb;
use bi3d_server::grpc::DepthClient;
use common::*;
use futures::StreamExt;
use reqwest::multipart::{Form, Part};
use tokio_stream::wrappers::ReceiverStream;

fn png_gray(w: u32, h: u32) -> Vec<u8> {
    let img = image::GrayImage::from_fn(w, h, |x, y| image::Luma([((x * 7 + y * 13) % 251) as u8]));
    let mut v = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut v), image::ImageFormat::Png)
        .unwrap();
    v
}

/// A 1x1 PNG whose header claims `width` x `height` (IHDR patched, its CRC recomputed).
fn png_claiming(width: u32, height: u32, one_pixel: Vec<u8>) -> Vec<u8> {
    let mut v = one_pixel;
    v[16..20].copy_from_slice(&width.to_be_bytes());
    v[20..24].copy_from_slice(&height.to_be_bytes());
    let mut c: u32 = 0xffff_ffff;
    for &b in &v[12..29] {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                (c >> 1) ^ 0xedb8_8320
            } else {
                c >> 1
            };
        }
    }
    v[29..33].copy_from_slice(&(!c).to_be_bytes());
    v
}

fn form(l: Vec<u8>, r: Vec<u8>) -> Form {
    Form::new()
        .part("left", Part::bytes(l).file_name("l.png"))
        .part("right", Part::bytes(r).file_name("r.png"))
}

async fn post(server: &Server, query: &str, form: Form) -> (u16, serde_json::Value, Duration) {
    let t = Instant::now();
    let r = reqwest::Client::new()
        .post(format!("{}/depth?{query}", server.http))
        .multipart(form)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    let body = r.bytes().await.unwrap();
    let json = serde_json::from_slice(&body).unwrap_or(serde_json::Value::Null);
    (status, json, t.elapsed())
}

fn code(v: &serde_json::Value) -> &str {
    v["error"]["code"].as_str().unwrap_or("")
}

fn image(bytes: Vec<u8>) -> Option<pb::Image> {
    Some(pb::Image {
        data: Some(pb::image::Data::Encoded(bytes)),
    })
}

fn frame(seq: u64, l: &[u8], r: &[u8]) -> pb::StreamRequest {
    pb::StreamRequest {
        message: Some(pb::stream_request::Message::Frame(pb::Frame {
            sequence: seq,
            timestamp_ns: seq as i64,
            left: image(l.to_vec()),
            right: image(r.to_vec()),
        })),
    }
}

fn config(inflight: u32) -> pb::StreamRequest {
    pb::StreamRequest {
        message: Some(pb::stream_request::Message::Config(pb::StreamConfig {
            params: Some(pb::DepthParams {
                mode: pb::Mode::Binary as i32,
                disparity: Some(9.0),
                ..Default::default()
            }),
            max_inflight: inflight,
            overflow: pb::OverflowPolicy::Block as i32,
            adaptive: None,
            ..Default::default()
        })),
    }
}

async fn client(server: &Server) -> DepthClient<tonic::transport::Channel> {
    DepthClient::connect(server.grpc.clone())
        .await
        .unwrap()
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20)
}

fn host(server: &Server) -> String {
    server.http.trim_start_matches("http://").to_string()
}

/// A unary binary estimate on a small pair; returns the gRPC code.
async fn unary(server: &Server) -> tonic::Code {
    let (l, r) = (png_gray(64, 48), png_gray(64, 48));
    let mut c = client(server).await;
    match c
        .estimate(pb::EstimateRequest {
            left: image(l),
            right: image(r),
            params: Some(pb::DepthParams {
                mode: pb::Mode::Binary as i32,
                disparity: Some(9.0),
                ..Default::default()
            }),
        })
        .await
    {
        Ok(_) => tonic::Code::Ok,
        Err(s) => s.code(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn thin_and_huge_images_are_refused_before_any_allocation() {
    let server = Server::start(&[]);
    // settle after warm-up
    tokio::time::sleep(Duration::from_millis(500)).await;
    let idle = server.rss_kb();
    let thin = png_gray(300_000, 1);
    let (status, body, took) =
        post(&server, "mode=binary&disparity=9", form(thin.clone(), thin)).await;
    assert_eq!(status, 413, "{body}");
    assert_eq!(code(&body), "image_too_large");
    let msg = body["error"]["message"].as_str().unwrap();
    assert!(msg.contains("network input"), "{msg}");
    println!("1x300000 PNG: 413 in {took:?}");
    assert!(took < Duration::from_millis(500), "{took:?}");
    // a header claiming 2147483647 x 1
    let huge = png_claiming(2147483647, 1, png_gray(1, 1));
    let (status, body, _) =
        post(&server, "mode=binary&disparity=9", form(huge.clone(), huge)).await;
    assert_eq!((status, code(&body)), (413, "image_too_large"), "{body}");
    let after = server.rss_kb();
    println!("RSS idle {idle} kB, after the thin and huge images {after} kB");
    assert!(
        (after as f64) < idle as f64 * 1.10,
        "RSS grew from {idle} to {after} kB"
    );
    // raw gRPC arrays are held to the same limit
    let mut c = client(&server).await;
    let raw = Some(pb::Image {
        data: Some(pb::image::Data::Raw(pb::RawImage {
            width: 300_000,
            height: 1,
            format: pb::PixelFormat::Gray8 as i32,
            row_stride: 0,
            data: vec![0; 300_000],
        })),
    });
    let e = c
        .estimate(pb::EstimateRequest {
            left: raw.clone(),
            right: raw,
            params: Some(pb::DepthParams {
                mode: pb::Mode::Binary as i32,
                disparity: Some(9.0),
                ..Default::default()
            }),
        })
        .await
        .unwrap_err();
    assert!(e.message().contains("image_too_large"), "{e:?}");
    println!("peak RSS: {} kB", server.peak_rss_kb());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn stalled_uploads_and_non_reading_streams_lock_nobody_out() {
    let server = Server::start(&[
        "--max-inflight",
        "4",
        "--header-timeout-s",
        "2",
        "--body-timeout-s",
        "3",
    ]);
    let addr = host(&server);
    // 64 uploads that send their headers and part of the body, then stall
    let mut stalled = Vec::new();
    for _ in 0..64 {
        let mut s = TcpStream::connect(&addr).unwrap();
        write!(
            s,
            "POST /depth?mode=binary&disparity=9 HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\nContent-Length: 1000000\r\n\r\n--b\r\nContent-Disposition: form-data; name=\"left\"\r\n\r\nPNG-start"
        )
        .unwrap();
        stalled.push(s);
    }
    // 3 streams that send frames and never read an answer
    let (l, r) = (png_gray(64, 48), png_gray(64, 48));
    let mut quiet = Vec::new();
    for _ in 0..3 {
        let (tx, rx) = tokio::sync::mpsc::channel(64);
        tx.send(config(32)).await.unwrap();
        let (l, r) = (l.clone(), r.clone());
        tokio::spawn(async move {
            for i in 0..200 {
                if tx.send(frame(i, &l, &r)).await.is_err() {
                    break;
                }
            }
            // keep the request side open
            tokio::time::sleep(Duration::from_secs(30)).await;
        });
        let mut c = client(&server).await;
        let resp = c.stream_estimate(ReceiverStream::new(rx)).await.unwrap();
        quiet.push(resp); // never polled
    }
    tokio::time::sleep(Duration::from_millis(1500)).await;
    // a valid HTTP request and a unary call still get through
    let t = Instant::now();
    let (status, body, _) = post(
        &server,
        "mode=binary&disparity=9&format=json",
        form(l.clone(), r.clone()),
    )
    .await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(unary(&server).await, tonic::Code::Ok);
    println!(
        "with 64 stalled uploads and 3 non-reading streams: HTTP 200 and gRPC OK in {:?}",
        t.elapsed()
    );
    // the stalled bodies time out with a 408 and a JSON reason, and their connections close
    let mut first = stalled.remove(0);
    first
        .set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let mut answer = String::new();
    let _ = first.read_to_string(&mut answer);
    assert!(answer.starts_with("HTTP/1.1 408"), "{answer:?}");
    assert!(answer.contains("body_timeout"), "{answer:?}");
    // a connection that never finishes its headers is closed after the header timeout
    let mut partial = TcpStream::connect(&addr).unwrap();
    write!(partial, "POST /depth HTTP/1.1\r\nHost: x\r\n").unwrap();
    partial
        .set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let t = Instant::now();
    let mut buf = Vec::new();
    let _ = partial.read_to_end(&mut buf);
    assert!(t.elapsed() < Duration::from_secs(6), "{:?}", t.elapsed());
    let text = metrics(&server).await;
    assert!(metric(&text, "bi3d_grpc_open_streams", &[]) >= 3.0);
    println!("peak RSS: {} kB", server.peak_rss_kb());
    drop(quiet);
}

#[test]
fn an_upload_far_over_the_body_limit_still_reads_its_413() {
    // a simple client sends the whole request before it reads the answer; the server answers 413
    // at its limit and, closing, reads the rest of the upload instead of resetting the connection:
    // the client's writes succeed (most clients give up at a failed write and never read the
    // answer, as reqwest does) and the 413 is there to read. 13 MB past a 3 MB limit.
    let server = Server::start(&["--max-body-bytes", "3000000"]);
    let addr = host(&server);
    let mut body =
        b"--b\r\nContent-Disposition: form-data; name=\"left\"; filename=\"l.png\"\r\n\r\n"
            .to_vec();
    body.extend(std::iter::repeat_n(0u8, 16_000_000));
    body.extend(
        b"\r\n--b\r\nContent-Disposition: form-data; name=\"right\"; filename=\"r.png\"\r\n\r\n",
    );
    body.extend(png_gray(64, 48));
    body.extend(b"\r\n--b--\r\n");
    let head = format!(
        "POST /depth?mode=binary&disparity=9 HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    for attempt in 0..3 {
        let mut s = TcpStream::connect(&addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
        s.set_write_timeout(Some(Duration::from_secs(20))).unwrap();
        // a reset shows as a failed write here
        let sent = s
            .write_all(head.as_bytes())
            .and_then(|_| s.write_all(&body));
        // the server closes after the 413 (the upload was not read to its end); what came before
        // an error is kept in `answer`
        let mut answer = Vec::new();
        let read = s.read_to_end(&mut answer);
        let text = String::from_utf8_lossy(&answer);
        assert!(
            sent.is_ok() && text.starts_with("HTTP/1.1 413") && text.contains("body_too_large"),
            "attempt {attempt}: {text:?} (write: {sent:?}, read: {read:?})"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_stream_that_never_configures_times_out_and_is_counted() {
    let server = Server::start(&["--stream-config-timeout-s", "1"]);
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::StreamRequest>(1);
    let mut c = client(&server).await;
    let t = Instant::now();
    let call = tokio::spawn(async move { c.stream_estimate(ReceiverStream::new(rx)).await });
    tokio::time::sleep(Duration::from_millis(400)).await;
    let text = metrics(&server).await;
    assert_eq!(
        metric(&text, "bi3d_grpc_open_streams", &[]),
        1.0,
        "counted before its config"
    );
    let e = call.await.unwrap().unwrap_err();
    assert_eq!(e.code(), tonic::Code::DeadlineExceeded, "{e:?}");
    assert!(t.elapsed() < Duration::from_secs(4));
    tokio::time::sleep(Duration::from_millis(200)).await;
    let text = metrics(&server).await;
    assert_eq!(metric(&text, "bi3d_grpc_open_streams", &[]), 0.0);
    drop(tx);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_unreadable_frame_ends_the_stream_with_its_status_not_ok() {
    let server = Server::start(&["--grpc-max-message-bytes", "1000000"]);
    let (l, r) = (png_gray(64, 48), png_gray(64, 48));
    let big = vec![0u8; 1_200_000];
    let msgs = vec![
        config(1),
        frame(0, &l, &r),
        frame(1, &l, &r),
        frame(2, &big, &r),
        frame(3, &l, &r),
    ];
    let mut c = client(&server).await;
    let mut out = c
        .stream_estimate(futures::stream::iter(msgs).chain(futures::stream::pending()))
        .await
        .unwrap()
        .into_inner();
    let mut answered = Vec::new();
    let end = loop {
        match tokio::time::timeout(Duration::from_secs(30), out.next())
            .await
            .unwrap()
        {
            Some(Ok(a)) => answered.push(a.sequence),
            Some(Err(s)) => break Some(s),
            None => break None,
        }
    };
    let end = end.expect("the stream must not end OK with frames 2 and 3 unanswered");
    assert_eq!(answered, vec![0, 1]);
    println!("peak RSS: {} kB", server.peak_rss_kb());
    assert_eq!(end.code(), tonic::Code::ResourceExhausted, "{end:?}");
    assert!(end.message().contains("up to sequence 1"), "{end:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn sigterm_mid_stream_loses_no_frame_silently() {
    let mut server = Server::start(&["--shutdown-grace-s", "20"]);
    let (l, r) = (png_gray(320, 240), png_gray(320, 240));
    let mut msgs = vec![config(2)];
    msgs.extend((0..30).map(|i| frame(i, &l, &r)));
    let mut c = client(&server).await;
    let mut out = c
        .stream_estimate(futures::stream::iter(msgs).chain(futures::stream::pending()))
        .await
        .unwrap()
        .into_inner();
    let mut answered = Vec::new();
    let mut end = None;
    loop {
        match tokio::time::timeout(Duration::from_secs(60), out.next())
            .await
            .unwrap()
        {
            Some(Ok(a)) => {
                assert!(
                    matches!(a.result, Some(pb::stream_response::Result::Depth(_))),
                    "frame {} was not answered with depth: {:?}",
                    a.sequence,
                    a.result
                );
                answered.push(a.sequence);
                if answered.len() == 3 {
                    server.terminate();
                }
            }
            Some(Err(s)) => {
                end = Some(s);
                break;
            }
            None => break,
        }
    }
    let n = answered.len() as u64;
    assert_eq!(
        answered,
        (0..n).collect::<Vec<_>>(),
        "in order, none skipped"
    );
    match end {
        None => assert_eq!(n, 30, "ended OK, so every frame must be answered"),
        Some(s) => {
            assert_eq!(s.code(), tonic::Code::Unavailable, "{s:?}");
            assert!(
                s.message().contains(&format!("up to sequence {}", n - 1)),
                "{s:?}"
            );
        }
    }
    println!("SIGTERM after 3 answers: {n} of 30 answered, then the stream said where to resume");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn thousands_of_small_frames_keep_the_connection() {
    let server = Server::start(&[]);
    let (l, r) = (png_gray(8, 8), png_gray(8, 8));
    const N: u64 = 2000;
    let mut msgs = vec![config(4)];
    msgs.extend((0..N).map(|i| frame(i, &l, &r)));
    let mut c = client(&server).await;
    let t = Instant::now();
    let mut out = c
        .stream_estimate(futures::stream::iter(msgs))
        .await
        .unwrap()
        .into_inner();
    let mut next = 0;
    while let Some(a) = tokio::time::timeout(Duration::from_secs(120), out.next())
        .await
        .unwrap()
    {
        let a = a.unwrap_or_else(|s| panic!("stream failed after {next} answers: {s:?}"));
        assert_eq!(a.sequence, next);
        next += 1;
    }
    assert_eq!(next, N);
    println!("peak RSS: {} kB", server.peak_rss_kb());
    println!(
        "{N} small frames sent at once: all answered in order in {:?}",
        t.elapsed()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_telemetry_no_files_outside_no_lookups() {
    let home = std::env::temp_dir().join(format!("bi3d-home-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&home);
    std::fs::create_dir_all(&home).unwrap();
    {
        let server = Server::start_env(&[], &[("HOME", home.to_str().unwrap())]);
        let (status, _, _) = post(
            &server,
            "mode=binary&disparity=9",
            form(png_gray(64, 48), png_gray(64, 48)),
        )
        .await;
        assert_eq!(status, 200);
    }
    let written: Vec<_> = walk(&home);
    assert!(
        written.is_empty(),
        "the server wrote under HOME: {written:?}"
    );
    let _ = std::fs::remove_dir_all(&home);
    // no DNS lookups at start-up (strace, where the machine has it)
    if std::process::Command::new("strace")
        .arg("-V")
        .output()
        .is_ok()
    {
        use std::io::BufRead;
        let trace = std::env::temp_dir().join(format!("bi3d-strace-{}.txt", std::process::id()));
        let mut child = std::process::Command::new("strace")
            .args(["-f", "-e", "trace=connect", "-o"])
            .arg(&trace)
            .arg(env!("CARGO_BIN_EXE_bi3d-server"))
            .args([
                "--http-addr",
                "127.0.0.1:0",
                "--grpc-addr",
                "127.0.0.1:0",
                "--warmup",
                "288x384",
                "--model",
            ])
            .arg(model_dir())
            .env("ORT_DYLIB_PATH", ort_lib())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let mut http = String::new();
        for line in std::io::BufReader::new(stdout).lines() {
            let line = line.unwrap();
            if let Some(rest) = line.strip_prefix("bi3d-server listening http=") {
                http = format!("http://{}", rest.split_whitespace().next().unwrap());
                break;
            }
        }
        assert!(!http.is_empty(), "the traced server did not start");
        let t = Instant::now();
        while http_status(&format!("{http}/readyz")).ok() != Some(200) {
            assert!(
                t.elapsed() < Duration::from_secs(120),
                "the traced server never got ready"
            );
            std::thread::sleep(Duration::from_millis(200));
        }
        // stop the traced server (strace's child), and strace ends with it
        let children = std::fs::read_to_string(format!("/proc/{0}/task/{0}/children", child.id()))
            .unwrap_or_default();
        for pid in children.split_whitespace() {
            let _ = std::process::Command::new("kill")
                .args(["-TERM", pid])
                .status();
        }
        let t0 = Instant::now();
        while child.try_wait().unwrap().is_none() {
            if t0.elapsed() > Duration::from_secs(40) {
                for pid in children.split_whitespace() {
                    let _ = std::process::Command::new("kill")
                        .args(["-KILL", pid])
                        .status();
                }
                let _ = child.kill();
                let _ = child.wait();
                panic!("the traced server did not stop");
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let t = std::fs::read_to_string(&trace).unwrap_or_default();
        let lookups: Vec<&str> = t
            .lines()
            .filter(|l| l.contains("htons(53)") || l.contains("nscd"))
            .collect();
        assert!(lookups.is_empty(), "lookups at start-up: {lookups:?}");
        assert!(t.contains("exited with"), "strace recorded nothing:\n{t}");
        let _ = std::fs::remove_file(&trace);
    } else {
        println!("strace is not installed: the lookup check did not run");
    }
}

fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            out.push(e.path());
            out.extend(walk(&e.path()));
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_smaller_abuses() {
    let server = Server::start(&["--max-inflight", "1"]);
    let (l, r) = (png_gray(64, 48), png_gray(64, 48));
    // a 40 KB query: a JSON 414 (past 64 KB, the URI limit of the http crate, hyper answers 414 itself)
    let long = format!("mode=binary&disparity=9&x={}", "a".repeat(40_000));
    let (status, body, _) = post(&server, &long, form(l.clone(), r.clone())).await;
    assert_eq!((status, code(&body)), (414, "query_too_long"), "{body}");
    // a 60 KB parameter value and 1e308: short messages
    let (status, body, _) = post(
        &server,
        &format!("mode=binary&disparity=9&{}=1", "k".repeat(10_000)),
        form(l.clone(), r.clone()),
    )
    .await;
    assert_eq!(status, 400);
    assert!(
        body["error"]["message"].as_str().unwrap().len() < 300,
        "{body}"
    );
    let (status, body, _) = post(
        &server,
        "mode=binary&disparity=1e308",
        form(l.clone(), r.clone()),
    )
    .await;
    assert_eq!(status, 400);
    let m = body["error"]["message"].as_str().unwrap();
    assert!(m.len() < 200 && m.contains("1e308"), "{m}");
    // an undocumented alias is gone
    let resp = reqwest::Client::new()
        .post(format!("{}/v1/depth?mode=binary&disparity=9", server.http))
        .multipart(form(l.clone(), r.clone()))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 404);
    // gRPC: a body that is not protobuf, and an unknown output enum, are the client's errors
    let channel = tonic::transport::Endpoint::from_shared(server.grpc.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut raw = tonic::client::Grpc::new(channel);
    raw.ready().await.unwrap();
    let e = raw
        .unary(
            tonic::Request::new(vec![0xffu8, 0xff, 0xff, 0xff, 0x0f]),
            "/bi3d.v1.Depth/Estimate".parse().unwrap(),
            RawCodec,
        )
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    let mut c = client(&server).await;
    let e = c
        .estimate(pb::EstimateRequest {
            left: image(l.clone()),
            right: image(r.clone()),
            params: Some(pb::DepthParams {
                mode: pb::Mode::Binary as i32,
                disparity: Some(9.0),
                output: 77,
                ..Default::default()
            }),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    assert!(e.message().contains("output"), "{e:?}");
    // with one slot: a refused request counts under its mode; a client that leaves counts as
    // cancelled (here a gRPC call with a deadline)
    let big = png_gray(960, 540);
    let slow = {
        let mut c = client(&server).await;
        let big = big.clone();
        tokio::spawn(async move {
            let mut req = tonic::Request::new(pb::EstimateRequest {
                left: image(big.clone()),
                right: image(big),
                params: Some(pb::DepthParams {
                    mode: pb::Mode::Full as i32,
                    ..Default::default()
                }),
            });
            req.set_timeout(Duration::from_millis(1500));
            c.estimate(req).await
        })
    };
    tokio::time::sleep(Duration::from_millis(600)).await;
    let (status, _, _) = post(
        &server,
        "mode=quantized&levels=4",
        form(l.clone(), r.clone()),
    )
    .await;
    assert_eq!(status, 429);
    let _ = slow.await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let text = metrics(&server).await;
    assert_eq!(
        metric(
            &text,
            "bi3d_request_failures_total",
            &[("mode", "quantized"), ("reason", "overloaded")]
        ),
        1.0
    );
    assert_eq!(
        metric(
            &text,
            "bi3d_request_failures_total",
            &[("mode", "full"), ("reason", "cancelled")]
        ),
        1.0,
        "the client that timed out is a failure"
    );
    assert_eq!(
        metric(
            &text,
            "bi3d_request_failures_total",
            &[("mode", "unknown"), ("reason", "overloaded")]
        ),
        0.0
    );
}

/// Sends and receives raw bytes as a gRPC message.
#[derive(Clone, Copy)]
struct RawCodec;

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawCodec;
    type Decoder = RawCodec;
    fn encoder(&mut self) -> Self::Encoder {
        RawCodec
    }
    fn decoder(&mut self) -> Self::Decoder {
        RawCodec
    }
}

impl tonic::codec::Encoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(
        &mut self,
        item: Vec<u8>,
        dst: &mut tonic::codec::EncodeBuf<'_>,
    ) -> Result<(), tonic::Status> {
        use bytes::BufMut;
        dst.put_slice(&item);
        Ok(())
    }
}

impl tonic::codec::Decoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn decode(
        &mut self,
        src: &mut tonic::codec::DecodeBuf<'_>,
    ) -> Result<Option<Vec<u8>>, tonic::Status> {
        use bytes::Buf;
        let mut v = vec![0; src.remaining()];
        src.copy_to_slice(&mut v);
        Ok(Some(v))
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn each_listener_holds_at_most_max_connections() {
    let server = Server::start(&["--max-connections", "2", "--header-timeout-s", "30"]);
    for (name, url) in [("http", server.http.clone()), ("grpc", server.grpc.clone())] {
        let addr = url.trim_start_matches("http://").to_string();
        let held: Vec<TcpStream> = (0..2).map(|_| TcpStream::connect(&addr).unwrap()).collect();
        tokio::time::sleep(Duration::from_millis(300)).await;
        let probe = || async {
            if name == "http" {
                reqwest::Client::new()
                    .get(format!("{url}/healthz"))
                    .timeout(Duration::from_millis(1500))
                    .send()
                    .await
                    .is_ok()
            } else {
                let endpoint = tonic::transport::Endpoint::from_shared(url.clone())
                    .unwrap()
                    .connect_timeout(Duration::from_millis(1500))
                    .timeout(Duration::from_millis(1500));
                match endpoint.connect().await {
                    Ok(ch) => tonic_health::pb::health_client::HealthClient::new(ch)
                        .check(tonic_health::pb::HealthCheckRequest::default())
                        .await
                        .is_ok(),
                    Err(_) => false,
                }
            }
        };
        assert!(
            !probe().await,
            "{name}: a third connection was served while two were held"
        );
        drop(held);
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert!(
            probe().await,
            "{name}: not served after the held connections closed"
        );
    }
}

fn jpeg_rgb(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            ((x * 7 + y * 3) % 251) as u8,
            ((x * 13) ^ y) as u8,
            ((y * 11) % 253) as u8,
        ])
    });
    let mut v = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut v), image::ImageFormat::Jpeg)
        .unwrap();
    v
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn truncated_images_are_corrupt_on_both_transports() {
    let server = Server::start(&[]);
    let jpeg = jpeg_rgb(320, 240);
    let png = png_gray(320, 240);
    // a complete JPEG is answered: the strict decoder takes what encoders write
    let (status, body, _) = post(
        &server,
        "mode=binary&disparity=9&format=json",
        form(jpeg.clone(), jpeg.clone()),
    )
    .await;
    assert_eq!(status, 200, "{body}");
    let mut c = client(&server).await;
    let cut_jpeg = jpeg[..700].to_vec();
    let cut_png = png[..png.len() - 12].to_vec();
    for (name, cut) in [("JPEG", cut_jpeg), ("PNG", cut_png)] {
        // the truncated view on the right, so the left one is complete
        let (status, body, _) = post(
            &server,
            "mode=binary&disparity=9",
            form(
                if name == "JPEG" {
                    jpeg.clone()
                } else {
                    png.clone()
                },
                cut.clone(),
            ),
        )
        .await;
        assert_eq!(
            (status, code(&body)),
            (400, "corrupt_image"),
            "{name}: {body}"
        );
        let msg = body["error"]["message"].as_str().unwrap();
        assert!(
            msg.starts_with("right:") && msg.contains("ends"),
            "{name}: {msg}"
        );
        let e = c
            .estimate(pb::EstimateRequest {
                left: image(cut.clone()),
                right: image(cut),
                params: Some(pb::DepthParams {
                    mode: pb::Mode::Binary as i32,
                    disparity: Some(9.0),
                    ..Default::default()
                }),
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{name}: {e:?}");
        assert!(e.message().starts_with("corrupt_image"), "{name}: {e:?}");
        println!("{name} cut short: 400 corrupt_image over HTTP, INVALID_ARGUMENT over gRPC");
    }
    // a raw image must be exactly its declared size: trailing bytes are refused too
    let raw = |extra: usize| {
        Some(pb::Image {
            data: Some(pb::image::Data::Raw(pb::RawImage {
                width: 64,
                height: 48,
                format: pb::PixelFormat::Gray8 as i32,
                row_stride: 0,
                data: vec![90; 64 * 48 + extra],
            })),
        })
    };
    let estimate = |extra: usize| pb::EstimateRequest {
        left: raw(0),
        right: raw(extra),
        params: Some(pb::DepthParams {
            mode: pb::Mode::Binary as i32,
            disparity: Some(9.0),
            ..Default::default()
        }),
    };
    assert!(c.estimate(estimate(0)).await.is_ok());
    let e = c.estimate(estimate(1)).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    assert!(e.message().contains("exactly 3072"), "{e:?}");
}

/// `n` connections that speak HTTP/2 to `url` (a tonic channel each, whose client answers the
/// server's keep-alive pings), the even ones after one request (a GET of `/healthz` on the HTTP
/// port, a health check on the gRPC one), then idle.
async fn idle_h2(url: &str, n: usize, grpc: bool) -> Vec<tonic::transport::Channel> {
    let opened = (0..n).map(|i| {
        let url = url.to_string();
        async move {
            let channel = tonic::transport::Endpoint::from_shared(url)
                .unwrap()
                .connect()
                .await
                .expect("an HTTP/2 connection");
            if i % 2 == 0 {
                if grpc {
                    tonic_health::pb::health_client::HealthClient::new(channel.clone())
                        .check(tonic_health::pb::HealthCheckRequest::default())
                        .await
                        .expect("a health check");
                } else {
                    use tower::ServiceExt;
                    let get = http::Request::builder()
                        .uri("/healthz")
                        .body(tonic::body::Body::empty())
                        .unwrap();
                    let r = channel.clone().oneshot(get).await.expect("GET /healthz");
                    assert_eq!(r.status(), 200);
                }
            }
            channel
        }
    });
    futures::future::join_all(opened).await
}

/// A fresh call on the listener: a unary estimate on gRPC, an HTTP/1.1 GET on HTTP; Ok with how long
/// it took, or why not within `limit`.
async fn fresh_call(server: &Server, grpc: bool, limit: Duration) -> Result<Duration, String> {
    let t = Instant::now();
    let call = async {
        if grpc {
            match unary(server).await {
                tonic::Code::Ok => Ok(()),
                c => Err(format!("gRPC {c:?}")),
            }
        } else {
            let r = reqwest::Client::new()
                .get(format!("{}/healthz", server.http))
                .send()
                .await
                .map_err(|e| e.to_string())?;
            match r.status().as_u16() {
                200 => Ok(()),
                s => Err(format!("HTTP {s}")),
            }
        }
    };
    match tokio::time::timeout(limit, call).await {
        Ok(Ok(())) => Ok(t.elapsed()),
        Ok(Err(e)) => Err(e),
        Err(_) => Err(format!("no answer within {limit:?}")),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn silent_and_idle_connections_are_closed_and_free_their_places() {
    let (handshake, header, idle) = (3, 4, 4);
    let server = Server::start(&[
        "--max-connections",
        "512",
        "--handshake-timeout-s",
        &handshake.to_string(),
        "--header-timeout-s",
        &header.to_string(),
        "--idle-timeout-s",
        &idle.to_string(),
        // pings every second: the idle clients answer them, which must not keep them open
        "--grpc-keepalive-s",
        "1",
    ]);
    const N: usize = 512;
    // the gRPC listener first, so /metrics (HTTP) can watch it while it is full
    for (name, grpc) in [("grpc", true), ("http", false)] {
        let url = if grpc { &server.grpc } else { &server.http };
        let addr = url.trim_start_matches("http://").to_string();
        // 512 TCP connections that never send a byte
        let silent: Vec<TcpStream> = (0..N).map(|_| TcpStream::connect(&addr).unwrap()).collect();
        if grpc {
            // every place taken once the server has accepted them all (well before their deadline)
            let t = Instant::now();
            let mut open = 0.0;
            while open < N as f64 && t.elapsed() < Duration::from_millis(1500) {
                tokio::time::sleep(Duration::from_millis(50)).await;
                open = metric(
                    &metrics(&server).await,
                    "bi3d_open_connections",
                    &[("listener", name)],
                );
            }
            assert_eq!(
                open, N as f64,
                "{name}: the silent connections hold every place"
            );
        } else {
            tokio::time::sleep(Duration::from_millis(300)).await;
        }
        let took = fresh_call(&server, grpc, Duration::from_secs(handshake + 5))
            .await
            .unwrap_or_else(|e| panic!("{name}: with {N} silent connections held: {e}"));
        println!("{name}: {N} silent connections held; a fresh call answered in {took:?}");
        let t = Instant::now();
        for mut s in silent {
            s.set_read_timeout(Some(Duration::from_secs(handshake + 3)))
                .unwrap();
            // closed: end of stream or a reset, not a read timeout (the gRPC server's HTTP/2
            // settings come first)
            let mut b = Vec::new();
            match s.read_to_end(&mut b) {
                Ok(_) => {}
                Err(e)
                    if e.kind() != std::io::ErrorKind::WouldBlock
                        && e.kind() != std::io::ErrorKind::TimedOut => {}
                other => panic!("{name}: a silent connection was not closed: {other:?}"),
            }
        }
        println!(
            "{name}: every silent connection closed ({:?} after the last check began)",
            t.elapsed()
        );
        // 512 HTTP/2 connections (prior knowledge on the HTTP port), half after one request, idle
        let held = idle_h2(url, N, grpc).await;
        if grpc {
            let open = metric(
                &metrics(&server).await,
                "bi3d_open_connections",
                &[("listener", name)],
            );
            assert!(
                open >= N as f64 - 1.0,
                "{name}: {open} of the {N} idle HTTP/2 connections open"
            );
        }
        let took = fresh_call(&server, grpc, Duration::from_secs(idle.max(header) + 5))
            .await
            .unwrap_or_else(|e| panic!("{name}: with {N} idle HTTP/2 connections held: {e}"));
        println!("{name}: {N} idle HTTP/2 connections held; a fresh call answered in {took:?}");
        tokio::time::sleep(Duration::from_secs(idle.max(header) + 2)).await;
        let text = metrics(&server).await;
        let open = metric(&text, "bi3d_open_connections", &[("listener", name)]);
        assert!(
            open <= 2.0,
            "{name}: {open} connections still open after their deadlines"
        );
        let timed_out = |reason| {
            metric(
                &text,
                "bi3d_connection_timeouts_total",
                &[("listener", name), ("reason", reason)],
            )
        };
        assert!(
            timed_out("handshake") >= N as f64,
            "{name}: {}",
            timed_out("handshake")
        );
        assert!(
            timed_out("header") >= (N / 2) as f64,
            "{name}: {}",
            timed_out("header")
        );
        assert!(
            timed_out("idle") >= (N / 2) as f64,
            "{name}: {}",
            timed_out("idle")
        );
        drop(held);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_stream_in_use_outlives_the_idle_timeout() {
    let server = Server::start(&["--idle-timeout-s", "1", "--header-timeout-s", "1"]);
    let (l, r) = (png_gray(64, 48), png_gray(64, 48));
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    tx.send(config(1)).await.unwrap();
    let mut c = client(&server).await;
    let mut out = c
        .stream_estimate(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    // a frame every 700 ms for 3.5 s: the connection is in use all along, with gaps between answers
    for i in 0..5 {
        tx.send(frame(i, &l, &r)).await.unwrap();
        let a = tokio::time::timeout(Duration::from_secs(20), out.next())
            .await
            .unwrap()
            .expect("an answer")
            .unwrap_or_else(|s| panic!("frame {i}: {s:?}"));
        assert_eq!(a.sequence, i);
        tokio::time::sleep(Duration::from_millis(700)).await;
    }
    drop(tx);
    assert!(out.next().await.is_none_or(|r| r.is_ok()));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn with_default_flags_a_connection_without_a_complete_request_is_closed_within_20_s() {
    let server = Server::start(&[]);
    let started = Instant::now();
    let mut waits = Vec::new();
    let mut channels = Vec::new();
    for (listener, url) in [("http", server.http.clone()), ("grpc", server.grpc.clone())] {
        let addr = url.trim_start_matches("http://").to_string();
        for (kind, bytes) in [
            ("silent", &b""[..]),
            (
                "HTTP/1.1 head cut short",
                &b"POST /depth HTTP/1.1\r\nHost: x\r\n"[..],
            ),
            ("HTTP/2 preface cut short", &b"PRI * HTTP/2.0\r\n"[..]),
        ] {
            let mut s = TcpStream::connect(&addr).unwrap();
            s.write_all(bytes).unwrap();
            waits.push(std::thread::spawn(move || {
                s.set_read_timeout(Some(Duration::from_secs(25))).unwrap();
                let t = Instant::now();
                let mut buf = Vec::new();
                let r = s.read_to_end(&mut buf);
                (
                    listener,
                    kind,
                    t.elapsed(),
                    r.map(|_| ()).map_err(|e| e.kind()),
                )
            }));
        }
        // an HTTP/2 connection that completes its handshake (and answers pings) but never asks
        channels.push(
            tonic::transport::Endpoint::from_shared(url.clone())
                .unwrap()
                .connect()
                .await
                .unwrap(),
        );
    }
    for w in waits {
        let (listener, kind, took, r) = tokio::task::spawn_blocking(move || w.join().unwrap())
            .await
            .unwrap();
        assert!(
            took < Duration::from_secs(20)
                && !matches!(
                    r,
                    Err(std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut)
                ),
            "{listener}, {kind}: not closed after {took:?} ({r:?})"
        );
        println!("{listener}, {kind}: closed after {took:?}");
    }
    // the HTTP/2 connections without a request (their client answering pings): closed at the
    // header deadline too, each freeing its place
    tokio::time::sleep(Duration::from_secs(12).saturating_sub(started.elapsed())).await;
    let text = metrics(&server).await;
    for listener in ["http", "grpc"] {
        let header = metric(
            &text,
            "bi3d_connection_timeouts_total",
            &[("listener", listener), ("reason", "header")],
        );
        assert!(
            header >= 2.0,
            "{listener}: {header} closed at the header deadline"
        );
        let handshake = metric(
            &text,
            "bi3d_connection_timeouts_total",
            &[("listener", listener), ("reason", "handshake")],
        );
        assert!(handshake >= 1.0, "{listener}: the silent connection");
    }
    let grpc_open = metric(&text, "bi3d_open_connections", &[("listener", "grpc")]);
    assert_eq!(grpc_open, 0.0, "every gRPC connection closed");
    drop(channels);
}

/// A whole multipart /depth request of a small pair, as bytes.
fn raw_depth_request(query: &str, extra_headers: &str) -> Vec<u8> {
    let png = png_gray(64, 48);
    let mut body: Vec<u8> = Vec::new();
    for name in ["left", "right"] {
        body.extend(
            format!(
                "--b\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{name}.png\"\r\n\r\n"
            )
            .as_bytes(),
        );
        body.extend(&png);
        body.extend(b"\r\n");
    }
    body.extend(b"--b--\r\n");
    let mut req = format!(
        "POST /depth?{query} HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\nContent-Length: {}\r\n{extra_headers}\r\n",
        body.len()
    )
    .into_bytes();
    req.extend(body);
    req
}

/// A raw HTTP/2 gRPC call of Estimate with `body` as its request body and `headers`; the answer's
/// grpc-status and grpc-message (tonic answers a call that fails before its handler in the headers).
async fn grpc_raw(server: &Server, body: &[u8], headers: &[(&str, &str)]) -> (String, String) {
    use tower::ServiceExt;
    let channel = tonic::transport::Endpoint::from_shared(server.grpc.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut req = http::Request::builder()
        .method("POST")
        .uri("/bi3d.v1.Depth/Estimate")
        .header("content-type", "application/grpc")
        .header("te", "trailers");
    for (k, v) in headers {
        req = req.header(*k, *v);
    }
    // every byte below 0x80: the body travels as a String
    let body = String::from_utf8(body.to_vec()).expect("ASCII bytes");
    let r = channel
        .oneshot(req.body(tonic::body::Body::new(body)).unwrap())
        .await
        .unwrap();
    let h = r.headers();
    let get = |k: &str| {
        h.get(k)
            .map(|v| v.to_str().unwrap_or("").to_string())
            .unwrap_or_default()
    };
    (get("grpc-status"), get("grpc-message"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn half_closed_clients_echoed_values_lists_framing_and_declared_sizes() {
    let server = Server::start(&[]);
    let addr = host(&server);
    // a client that half-closes after its whole request still reads the answer
    let mut s = TcpStream::connect(&addr).unwrap();
    s.write_all(&raw_depth_request(
        "mode=binary&disparity=9&format=json",
        "",
    ))
    .unwrap();
    s.shutdown(std::net::Shutdown::Write).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let mut answer = String::new();
    let _ = s.read_to_string(&mut answer);
    // the interim answer that told it from a closed client, then its answer
    let answer = answer
        .strip_prefix("HTTP/1.1 100 Continue\r\n\r\n")
        .unwrap_or_else(|| panic!("no interim answer first: {answer:?}"));
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer:?}");
    assert!(answer.contains("\"mode\""), "{answer:?}");

    // request ids: a plain one is kept; one that could forge a log line, or a long one, is replaced
    let http = reqwest::Client::new();
    let send_id = |id: String| {
        let http = http.clone();
        let url = format!("{}/healthz", server.http);
        async move {
            let r = http
                .get(url)
                .header("x-request-id", id)
                .send()
                .await
                .unwrap();
            r.headers()["x-request-id"].to_str().unwrap().to_string()
        }
    };
    assert_eq!(send_id("rig-7:frame/42".into()).await, "rig-7:frame/42");
    for bad in [
        "evil} answered mode=\"full\" id=\"spoof".to_string(),
        "a".repeat(300),
    ] {
        let got = send_id(bad.clone()).await;
        assert!(
            got != bad && got.len() == 36,
            "{bad:?} came back as {got:?}"
        );
    }
    let mut c = client(&server).await;
    let mut req = tonic::Request::new(tonic_health::pb::HealthCheckRequest::default());
    req.metadata_mut()
        .insert("x-request-id", "x\"spoof".parse().unwrap());
    let channel = tonic::transport::Endpoint::from_shared(server.grpc.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let r = tonic_health::pb::health_client::HealthClient::new(channel)
        .check(req)
        .await
        .unwrap();
    let id = r.metadata().get("x-request-id").unwrap().to_str().unwrap();
    assert!(!id.contains("spoof") && id.len() == 36, "{id}");

    // numbers: computed ones at a fixed precision, calibration values range-checked
    for (q, code_want, needle) in [
        (
            "mode=binary&depth_m=1e-300&focal_px=720&baseline_m=0.5",
            "bad_calibration",
            "e302 px",
        ),
        (
            "mode=binary&depth_m=10&focal_px=1e-300&baseline_m=0.5",
            "bad_calibration",
            "focal_px",
        ),
        (
            "mode=quantized&planes=,9,,12,",
            "bad_parameter",
            "no empty entries",
        ),
    ] {
        let (status, body, _) = post(&server, q, form(png_gray(64, 48), png_gray(64, 48))).await;
        let m = body["error"]["message"].as_str().unwrap_or("");
        assert!(
            status == 400 && code(&body) == code_want && m.contains(needle) && m.len() < 200,
            "{q}: {status} {body}"
        );
    }
    // depths in metres may come in any order (the planes are theirs, ascending in disparity)
    let r = http
        .post(format!(
            "{}/depth?mode=quantized&depths_m=5,2,1&focal_px=300&baseline_m=0.1",
            server.http
        ))
        .multipart(form(png_gray(64, 48), png_gray(64, 48)))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["x-bi3d-planes"], "6,15,30");

    // malformed gRPC framing is the client's error
    for (what, body, headers) in [
        (
            "a message cut short",
            &b"\x00\x00\x00\x00\x64abcdefghij"[..],
            &[][..],
        ),
        ("an empty unary body", &b""[..], &[][..]),
        (
            "a compressed flag without grpc-encoding",
            &b"\x01\x00\x00\x00\x02ab"[..],
            &[][..],
        ),
    ] {
        let (status, message) = grpc_raw(&server, body, headers).await;
        assert_eq!(status, "3", "{what}: {status} {message}");
        println!("gRPC {what}: INVALID_ARGUMENT ({message})");
    }
    assert_eq!(unary(&server).await, tonic::Code::Ok);
    drop(c.estimate(pb::EstimateRequest::default()).await);

    // a body declared over the limit is refused at once, not after the body timeout
    let mut s = TcpStream::connect(&addr).unwrap();
    write!(
        s,
        "POST /depth?mode=binary&disparity=9 HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\nContent-Length: 100000000\r\n\r\n--b\r\n"
    )
    .unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let t = Instant::now();
    let mut head = [0u8; 12];
    s.read_exact(&mut head).unwrap();
    let took = t.elapsed();
    assert_eq!(
        &head,
        b"HTTP/1.1 413",
        "{:?}",
        String::from_utf8_lossy(&head)
    );
    assert!(took < Duration::from_secs(1), "{took:?}");
    println!("a declared 100 MB body: 413 in {took:?}");
    // nothing a client sent above reached a log line unescaped
    assert!(
        !server.log().contains("spoof"),
        "a client's id reached the log"
    );
}
