//! End-to-end gRPC: a real tonic client against the real server binary.

mod common;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use bi3d_api::proto as pb;
use bi3d_server::grpc::convert::read_f32;
use bi3d_server::grpc::DepthClient;
use common::*;
use futures::StreamExt;
use tokio_stream::wrappers::ReceiverStream;

const TSUKUBA: &str = "middlebury2001_tsukuba";

fn png(pair: &str) -> (Vec<u8>, Vec<u8>) {
    let (l, r) = dev_pair(pair);
    (std::fs::read(l).unwrap(), std::fs::read(r).unwrap())
}

fn image(bytes: &[u8]) -> Option<pb::Image> {
    Some(pb::Image {
        data: Some(pb::image::Data::Encoded(bytes.to_vec())),
    })
}

fn raw_image(path: &std::path::Path) -> Option<pb::Image> {
    let img = image::open(path).unwrap().to_rgb8();
    let (w, h) = img.dimensions();
    Some(pb::Image {
        data: Some(pb::image::Data::Raw(pb::RawImage {
            width: w,
            height: h,
            format: pb::PixelFormat::Rgb8 as i32,
            row_stride: 0,
            data: img.into_raw(),
        })),
    })
}

async fn client(server: &Server) -> DepthClient<tonic::transport::Channel> {
    DepthClient::connect(server.grpc.clone())
        .await
        .unwrap()
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20)
}

fn params(mode: pb::Mode) -> pb::DepthParams {
    pb::DepthParams {
        mode: mode as i32,
        ..Default::default()
    }
}

fn frame(seq: u64, l: &[u8], r: &[u8]) -> pb::StreamRequest {
    pb::StreamRequest {
        message: Some(pb::stream_request::Message::Frame(pb::Frame {
            sequence: seq,
            timestamp_ns: 1_000 + seq as i64,
            left: image(l),
            right: image(r),
        })),
    }
}

fn config(p: pb::DepthParams, inflight: u32, overflow: pb::OverflowPolicy) -> pb::StreamRequest {
    pb::StreamRequest {
        message: Some(pb::stream_request::Message::Config(pb::StreamConfig {
            params: Some(p),
            max_inflight: inflight,
            overflow: overflow as i32,
            adaptive: None,
            ..Default::default()
        })),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn unary_estimate_matches_http_for_every_mode() {
    let server = Server::start(&[]);
    let mut c = client(&server).await;
    let (l, r) = png(TSUKUBA);
    let cases: Vec<(&str, pb::DepthParams)> = vec![
        (
            "mode=binary&disparity=9",
            pb::DepthParams {
                disparity: Some(9.0),
                ..params(pb::Mode::Binary)
            },
        ),
        (
            "mode=quantized&levels=8",
            pb::DepthParams {
                levels: Some(8),
                ..params(pb::Mode::Quantized)
            },
        ),
        (
            "mode=quantized&planes=6,12,18",
            pb::DepthParams {
                planes: vec![6.0, 12.0, 18.0],
                ..params(pb::Mode::Quantized)
            },
        ),
        (
            "mode=selective&min=3&max=21",
            pb::DepthParams {
                min: Some(3.0),
                max: Some(21.0),
                ..params(pb::Mode::Selective)
            },
        ),
        ("mode=full", params(pb::Mode::Full)),
        (
            "mode=full&head=regnet",
            pb::DepthParams {
                head: Some("regnet".into()),
                ..params(pb::Mode::Full)
            },
        ),
        (
            "mode=binary&disparity=6&upscale=auto",
            pb::DepthParams {
                disparity: Some(6.0),
                upscale: Some("auto".into()),
                ..params(pb::Mode::Binary)
            },
        ),
    ];
    for (q, p) in cases {
        let resp = c
            .estimate(pb::EstimateRequest {
                left: image(&l),
                right: image(&r),
                params: Some(p.clone()),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!((resp.width, resp.height), (384, 288));
        let arr = if q.starts_with("mode=binary") {
            resp.confidence.as_ref()
        } else {
            resp.disparity.as_ref()
        }
        .unwrap();
        assert_eq!(arr.shape, vec![288, 384]);
        assert_eq!(arr.dtype, pb::ElementType::Float32 as i32);
        let (lp, rp) = dev_pair(TSUKUBA);
        let http = depth_npy(&server, q, &lp, &rp).await;
        let d = max_abs_diff(&read_f32(arr), &http);
        assert!(d <= 1e-5, "{q}: gRPC and HTTP differ by {d}");
        assert!(!resp.planes_px.is_empty());
        let upscale = match q {
            _ if q.contains("upscale=auto") => 2, // tsukuba is small: the bundle's rule runs it at 2x
            _ if q.starts_with("mode=binary") || q.starts_with("mode=quantized") => 1,
            _ => 0,
        };
        assert_eq!(resp.upscale, upscale, "{q}");
        assert!(resp.timings.unwrap().total_ms > 0.0);
        // PNG output is the HTTP format=png image
        let png_resp = c
            .estimate(pb::EstimateRequest {
                left: image(&l),
                right: image(&r),
                params: Some(pb::DepthParams {
                    output: pb::OutputEncoding::Png as i32,
                    ..p
                }),
            })
            .await
            .unwrap()
            .into_inner();
        let img = image::load_from_memory(&png_resp.png).unwrap();
        assert_eq!((img.width(), img.height()), (384, 288));
    }
    // raw RGB8 input gives the same answer as the PNG it came from
    let (lp, rp) = dev_pair(TSUKUBA);
    let p = pb::DepthParams {
        disparity: Some(9.0),
        ..params(pb::Mode::Binary)
    };
    let raw = c
        .estimate(pb::EstimateRequest {
            left: raw_image(&lp),
            right: raw_image(&rp),
            params: Some(p.clone()),
        })
        .await
        .unwrap()
        .into_inner();
    let enc = c
        .estimate(pb::EstimateRequest {
            left: image(&l),
            right: image(&r),
            params: Some(p),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        read_f32(raw.confidence.as_ref().unwrap()),
        read_f32(enc.confidence.as_ref().unwrap())
    );
    // bad requests are INVALID_ARGUMENT with the reason
    let e = c
        .estimate(pb::EstimateRequest {
            left: image(&l),
            right: image(&r),
            params: Some(pb::DepthParams {
                levels: Some(1),
                ..params(pb::Mode::Quantized)
            }),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(
        e.message().contains("levels must be between 2 and"),
        "{}",
        e.message()
    );
    let e = c
        .estimate(pb::EstimateRequest {
            left: image(b"junk"),
            right: image(&r),
            params: Some(params(pb::Mode::Full)),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    // GetModel, health and reflection
    let m = c
        .get_model(pb::GetModelRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(m.name, "bi3d-small-synth");
    assert_eq!(m.modes, vec!["binary", "quantized", "selective", "full"]);
    // typed fields and a link to the card, not the card's tables (issue 41: under 2 KB)
    let size = prost::Message::encoded_len(&m);
    assert!(size < 2048, "GetModel is {size} bytes");
    assert_eq!(m.card_url, "/v1/model/card");
    assert!(m
        .limits
        .as_ref()
        .is_some_and(|l| l.max_pixels > 0 && l.max_body_bytes > 0));
    let full = m.formats.iter().find(|f| f.mode == "full").unwrap();
    assert!(full.formats.iter().any(|f| f == "uncertainty"), "{full:?}");
    // the budget's margin and queue factor, as /v1/model has them
    let http = get_json(&format!("{}/v1/model", server.http)).await;
    assert!(m.budget_margin > 0.0, "{m:?}");
    assert_eq!(Some(m.budget_margin), http["budget_margin"].as_f64());
    assert_eq!(Some(m.queue_factor), http["queue_factor"].as_f64());
    let channel = tonic::transport::Endpoint::from_shared(server.grpc.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    for service in ["", "bi3d.v1.Depth"] {
        let s = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            s.status,
            tonic_health::pb::health_check_response::ServingStatus::Serving as i32,
            "{service:?}"
        );
    }
    // reflection, both versions (grpcurl before 1.9 and grpcio-reflection speak only v1alpha)
    {
        use tonic_reflection::pb::v1;
        let mut refl = v1::server_reflection_client::ServerReflectionClient::new(channel.clone());
        let req = v1::ServerReflectionRequest {
            host: String::new(),
            message_request: Some(v1::server_reflection_request::MessageRequest::ListServices(
                String::new(),
            )),
        };
        let mut resp = refl
            .server_reflection_info(futures::stream::iter([req]))
            .await
            .unwrap()
            .into_inner();
        let listed = format!("{:?}", resp.message().await.unwrap().unwrap());
        assert!(
            listed.contains("bi3d.v1.Depth") && listed.contains("grpc.health.v1.Health"),
            "v1: {listed}"
        );
    }
    {
        use tonic_reflection::pb::v1alpha;
        let mut refl = v1alpha::server_reflection_client::ServerReflectionClient::new(channel);
        let req = v1alpha::ServerReflectionRequest {
            host: String::new(),
            message_request: Some(
                v1alpha::server_reflection_request::MessageRequest::ListServices(String::new()),
            ),
        };
        let mut resp = refl
            .server_reflection_info(futures::stream::iter([req]))
            .await
            .unwrap()
            .into_inner();
        let listed = format!("{:?}", resp.message().await.unwrap().unwrap());
        assert!(
            listed.contains("bi3d.v1.Depth") && listed.contains("grpc.reflection.v1alpha"),
            "v1alpha: {listed}"
        );
    }
    let text = metrics(&server).await;
    assert!(metric(&text, "bi3d_requests_total", &[("transport", "grpc")]) >= 10.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_stream_of_50_frames_answers_50_times_in_order() {
    let server = Server::start(&[]);
    let mut c = client(&server).await;
    let (l, r) = png(TSUKUBA);
    let mut msgs = vec![config(
        pb::DepthParams {
            disparity: Some(9.0),
            ..params(pb::Mode::Binary)
        },
        4,
        pb::OverflowPolicy::Block,
    )];
    for i in 0..50 {
        msgs.push(frame(100 + i, &l, &r));
    }
    let mut out = c
        .stream_estimate(futures::stream::iter(msgs))
        .await
        .unwrap()
        .into_inner();
    let mut seqs = Vec::new();
    while let Some(m) = out.message().await.unwrap() {
        assert_eq!(m.timestamp_ns, 1_000 + m.sequence as i64);
        match m.result {
            Some(pb::stream_response::Result::Depth(d)) => assert_eq!(d.planes_px, vec![9]),
            other => panic!("frame {} failed: {other:?}", m.sequence),
        }
        seqs.push(m.sequence);
    }
    assert_eq!(seqs, (100..150).collect::<Vec<_>>());
    let text = metrics(&server).await;
    assert_eq!(metric(&text, "bi3d_grpc_open_streams", &[]), 0.0);
    assert!(metric(&text, "bi3d_grpc_stream_frames_sum", &[]) >= 50.0);
}

/// The aggregated head (full depth's default) through a stream: every frame's disparity is the HTTP
/// answer's, and the response names the head.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn full_depth_frames_match_http() {
    let server = Server::start(&[]);
    let mut c = client(&server).await;
    let (l, r) = png(TSUKUBA);
    let (lp, rp) = dev_pair(TSUKUBA);
    let http = depth_npy(&server, "mode=full", &lp, &rp).await;
    let msgs = vec![
        config(params(pb::Mode::Full), 2, pb::OverflowPolicy::Block),
        frame(1, &l, &r),
        frame(2, &l, &r),
    ];
    let mut out = c
        .stream_estimate(futures::stream::iter(msgs))
        .await
        .unwrap()
        .into_inner();
    let mut n = 0;
    while let Some(m) = out.message().await.unwrap() {
        let Some(pb::stream_response::Result::Depth(d)) = m.result else {
            panic!("frame {} failed", m.sequence)
        };
        assert_eq!(d.head, "sgm");
        let diff = max_abs_diff(&read_f32(d.disparity.as_ref().unwrap()), &http);
        assert!(
            diff <= 1e-5,
            "frame {}: stream and HTTP differ by {diff}",
            m.sequence
        );
        n += 1;
    }
    assert_eq!(n, 2);
}

/// σ over gRPC: a raw float32 field of the response (and of stream frames) equal to HTTP's
/// `format=uncertainty`, in metres with a calibration, and a bound's density.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn uncertainty_comes_as_raw_arrays() {
    let server = Server::start(&[]);
    let mut c = client(&server).await;
    let (l, r) = png(TSUKUBA);
    let (lp, rp) = dev_pair(TSUKUBA);
    let form = upload_form(&lp, &rp);
    let http = reqwest::Client::new()
        .post(format!(
            "{}/depth?mode=full&format=uncertainty",
            server.http
        ))
        .multipart(form)
        .send()
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    let http = read_npy(&http).0;
    let p = pb::DepthParams {
        keep: Some(0.7),
        calibration: Some(pb::Calibration {
            focal_px: 615.0,
            baseline_m: 0.16,
            ..Default::default()
        }),
        ..params(pb::Mode::Full)
    };
    let resp = c
        .estimate(pb::EstimateRequest {
            left: image(&l),
            right: image(&r),
            params: Some(p.clone()),
        })
        .await
        .unwrap()
        .into_inner();
    let sigma = read_f32(resp.uncertainty.as_ref().unwrap());
    assert!(max_abs_diff(&sigma, &http) <= 1e-5);
    assert!((resp.density - 0.7).abs() < 1e-3, "{}", resp.density);
    let disparity = read_f32(resp.disparity.as_ref().unwrap());
    let kept = disparity.iter().filter(|d| d.is_finite()).count() as f64 / disparity.len() as f64;
    assert!((kept - 0.7).abs() < 1e-3, "{kept}");
    let metres = read_f32(resp.uncertainty_m.as_ref().unwrap());
    let finite = metres.iter().filter(|m| m.is_finite()).count();
    assert!(finite > 0 && metres.iter().all(|m| m.is_nan() || *m > 0.0));
    // a stream frame carries the same field
    let msgs = vec![config(p, 1, pb::OverflowPolicy::Block), frame(1, &l, &r)];
    let mut out = c
        .stream_estimate(futures::stream::iter(msgs))
        .await
        .unwrap()
        .into_inner();
    let m = out.message().await.unwrap().unwrap();
    let Some(pb::stream_response::Result::Depth(d)) = m.result else {
        panic!("the frame failed")
    };
    assert!(max_abs_diff(&read_f32(d.uncertainty.as_ref().unwrap()), &http) <= 1e-5);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn backpressure_holds_memory_flat_when_the_client_sends_faster() {
    // the arena kept at its warmed-up size (--cpu-arena keep): with the default, shrink, the resident
    // set rises and falls by what each run's tensors take, which says nothing about frames held ahead
    let server = Server::start(&["--cpu-arena", "keep"]);
    let mut c = client(&server).await;
    let (lp, rp) = dev_pair(TSUKUBA);
    let (li, ri) = (raw_image(&lp), raw_image(&rp));
    let total = 120u64;
    let pulled = Arc::new(AtomicUsize::new(0));
    // the client offers frames as fast as tonic will take them
    let p = pulled.clone();
    let requests = futures::stream::iter(0..=total).map(move |i| {
        if i == 0 {
            config(
                pb::DepthParams {
                    levels: Some(4),
                    ..params(pb::Mode::Quantized)
                },
                2,
                pb::OverflowPolicy::Block,
            )
        } else {
            p.fetch_add(1, Ordering::SeqCst);
            pb::StreamRequest {
                message: Some(pb::stream_request::Message::Frame(pb::Frame {
                    sequence: i,
                    timestamp_ns: 0,
                    left: li.clone(),
                    right: ri.clone(),
                })),
            }
        }
    });
    let mut out = c.stream_estimate(requests).await.unwrap().into_inner();
    // the baseline is taken once ten frames are answered: the first frames grow the working set of
    // computing frames in flight, which is not frames held ahead
    let (mut received, mut max_ahead, mut rss_start, mut rss_max) = (0usize, 0usize, 0, 0);
    while let Some(m) = out.message().await.unwrap() {
        assert!(matches!(
            m.result,
            Some(pb::stream_response::Result::Depth(_))
        ));
        received += 1;
        max_ahead = max_ahead.max(pulled.load(Ordering::SeqCst) - received);
        if received == 10 {
            rss_start = server.rss_kb();
            rss_max = rss_start;
        } else if received % 10 == 0 {
            rss_max = rss_max.max(server.rss_kb());
        }
    }
    assert_eq!(received, total as usize);
    let grown_mb = (rss_max.saturating_sub(rss_start)) as f64 / 1024.0;
    println!("frames taken ahead of answers: at most {max_ahead}; server RSS {} MB -> max {} MB (+{grown_mb:.0} MB)", rss_start / 1024, rss_max / 1024);
    // 120 raw frames are 80 MB of pixels; the server may only hold a few in flight plus transport buffers
    assert!(
        max_ahead <= 40,
        "the client got {max_ahead} frames ahead: no backpressure"
    );
    assert!(
        grown_mb < 120.0,
        "server memory grew by {grown_mb:.0} MB while streaming"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn latest_policy_drops_pending_frames_and_reports_them() {
    let server = Server::start(&[]);
    let mut c = client(&server).await;
    let (l, r) = png(TSUKUBA);
    let mut msgs = vec![config(
        pb::DepthParams {
            levels: Some(8),
            ..params(pb::Mode::Quantized)
        },
        1,
        pb::OverflowPolicy::Latest,
    )];
    for i in 0..20 {
        msgs.push(frame(i, &l, &r));
    }
    let mut out = c
        .stream_estimate(futures::stream::iter(msgs))
        .await
        .unwrap()
        .into_inner();
    let (mut seqs, mut dropped, mut answered) = (Vec::new(), Vec::new(), 0);
    while let Some(m) = out.message().await.unwrap() {
        seqs.push(m.sequence);
        match m.result {
            Some(pb::stream_response::Result::Depth(_)) => answered += 1,
            Some(pb::stream_response::Result::Error(e)) => {
                assert_eq!(e.code, "dropped", "{}", e.message);
                assert_eq!(m.dropped, vec![m.sequence]);
                dropped.push(m.sequence);
            }
            None => panic!("empty response"),
        }
    }
    println!("latest: {answered} answered, dropped {dropped:?}");
    assert_eq!(
        seqs,
        (0..20).collect::<Vec<_>>(),
        "every frame answered once, in order"
    );
    assert!(
        !dropped.is_empty(),
        "20 frames sent at once with one in flight: some must be dropped"
    );
    assert!(answered >= 2);
    assert!(
        metric(
            &metrics(&server).await,
            "bi3d_grpc_stream_dropped_frames_total",
            &[]
        ) >= dropped.len() as f64
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_corrupt_frame_gets_its_own_error_and_the_stream_goes_on() {
    let server = Server::start(&[]);
    let mut c = client(&server).await;
    let (l, r) = png(TSUKUBA);
    let (vl, _) = png("middlebury2001_venus");
    let mut msgs = vec![config(
        pb::DepthParams {
            disparity: Some(9.0),
            ..params(pb::Mode::Binary)
        },
        2,
        pb::OverflowPolicy::Block,
    )];
    for i in 0..8u64 {
        msgs.push(match i {
            3 => frame(i, &l[..l.len() / 2], &r),
            5 => frame(i, &vl, &r),
            _ => frame(i, &l, &r),
        });
    }
    let mut out = c
        .stream_estimate(futures::stream::iter(msgs))
        .await
        .unwrap()
        .into_inner();
    let mut results = Vec::new();
    while let Some(m) = out.message().await.unwrap() {
        results.push((m.sequence, m.result));
    }
    assert_eq!(results.len(), 8);
    for (seq, res) in results {
        match (seq, res) {
            (3, Some(pb::stream_response::Result::Error(e))) => assert_eq!(e.code, "corrupt_image"),
            (5, Some(pb::stream_response::Result::Error(e))) => assert_eq!(e.code, "size_mismatch"),
            (s, Some(pb::stream_response::Result::Depth(_))) if s != 3 && s != 5 => {}
            (s, other) => panic!("frame {s}: unexpected {other:?}"),
        }
    }
    // a bad config ends the stream with INVALID_ARGUMENT
    let bad = vec![config(
        pb::DepthParams {
            levels: Some(1),
            ..params(pb::Mode::Quantized)
        },
        2,
        pb::OverflowPolicy::Block,
    )];
    let e = c
        .stream_estimate(futures::stream::iter(bad))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    let e = c
        .stream_estimate(futures::stream::iter(vec![frame(0, &l, &r)]))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("first message must be a config"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn cancelling_mid_stream_stops_the_work() {
    let server = Server::start(&["--segnet-max-batch", "1", "--max-batch-wait-us", "0"]);
    let (l, r) = png("middlebury2001_venus");
    let url = server.grpc.clone();
    // The client lives on its own runtime; shutting that runtime down is a client that cancels its call
    // and goes away (its connection closes mid-stream), as a rig that is stopped does.
    let (first_tx, first_rx) = std::sync::mpsc::channel::<u64>();
    let client_rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    client_rt.spawn(async move {
        let mut c = DepthClient::connect(url)
            .await
            .unwrap()
            .max_encoding_message_size(64 << 20);
        let mut msgs = vec![config(
            pb::DepthParams {
                levels: Some(64),
                ..params(pb::Mode::Quantized)
            },
            // 16 frames in flight: when the first answer arrives, about 15 frames' planes are queued
            // (tens of seconds of work here), far more than the time it takes to see the disconnect
            16,
            pb::OverflowPolicy::Block,
        )];
        for i in 0..30 {
            msgs.push(frame(i, &l, &r));
        }
        let mut out = c
            .stream_estimate(futures::stream::iter(msgs))
            .await
            .unwrap()
            .into_inner();
        let first = out.message().await.unwrap().unwrap();
        first_tx.send(first.sequence).unwrap();
        futures::future::pending::<()>().await;
    });
    let first = tokio::task::spawn_blocking(move || {
        first_rx.recv_timeout(Duration::from_secs(300)).unwrap()
    })
    .await
    .unwrap();
    assert_eq!(first, 0);
    std::thread::spawn(move || client_rt.shutdown_timeout(Duration::from_secs(1)))
        .join()
        .unwrap();
    tokio::time::sleep(Duration::from_secs(2)).await;
    let a = metric(
        &metrics(&server).await,
        "bi3d_planes_total",
        &[("stage", "segnet")],
    );
    tokio::time::sleep(Duration::from_secs(3)).await;
    let m = metrics(&server).await;
    let b = metric(&m, "bi3d_planes_total", &[("stage", "segnet")]);
    let abandoned = metric(
        &m,
        "bi3d_dropped_jobs_total",
        &[("stage", "segnet"), ("reason", "abandoned")],
    );
    println!("planes: {a} two seconds after the client left, {b} three seconds later; {abandoned} queued planes dropped");
    assert_eq!(a, b, "planes kept running after the stream was cancelled");
    assert!(
        abandoned >= 1.0,
        "the queued planes of the cancelled frames were not dropped"
    );
    assert!(b < 63.0 * 30.0);
    assert_eq!(metric(&m, "bi3d_grpc_open_streams", &[]), 0.0);
    assert_eq!(
        metric(&m, "bi3d_inflight_requests", &[("transport", "grpc")]),
        0.0
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn stream_limits_are_enforced() {
    let server = Server::start(&["--max-streams", "1", "--stream-max-inflight", "8"]);
    let mut c = client(&server).await;
    let (l, r) = png(TSUKUBA);
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(config(
        pb::DepthParams {
            disparity: Some(9.0),
            ..params(pb::Mode::Binary)
        },
        2,
        pb::OverflowPolicy::Block,
    ))
    .await
    .unwrap();
    tx.send(frame(0, &l, &r)).await.unwrap();
    let mut first = c
        .stream_estimate(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    assert!(first.message().await.unwrap().is_some());
    // a second stream is over --max-streams
    let e = c
        .stream_estimate(futures::stream::iter(vec![config(
            params(pb::Mode::Full),
            1,
            pb::OverflowPolicy::Block,
        )]))
        .await;
    assert_eq!(e.unwrap_err().code(), tonic::Code::ResourceExhausted);
    drop(tx);
    while first.message().await.unwrap().is_some() {}
    // asking for more frames in flight than allowed is a bad config
    let t = Instant::now();
    loop {
        let e = c
            .stream_estimate(futures::stream::iter(vec![config(
                params(pb::Mode::Full),
                9,
                pb::OverflowPolicy::Block,
            )]))
            .await;
        match e {
            Err(e)
                if e.code() == tonic::Code::ResourceExhausted
                    && t.elapsed() < Duration::from_secs(5) =>
            {
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            Err(e) => {
                assert_eq!(e.code(), tonic::Code::InvalidArgument);
                assert!(e.message().contains("--stream-max-inflight"));
                break;
            }
            Ok(_) => panic!("max_inflight 9 over a limit of 8 was accepted"),
        }
    }
}

/// A smooth random texture (sum of value-noise octaves), gray levels in 0..255, `[H·W]`.
fn texture(w: usize, h: usize, seed: u64) -> Vec<f32> {
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let mut rnd = move || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 33) as f32) / (1u64 << 31) as f32
    };
    let mut out = vec![0.0f32; w * h];
    let mut amp = 1.0;
    let mut total = 0.0;
    for cell in [32usize, 16, 8, 4, 2] {
        let (gw, gh) = (w / cell + 2, h / cell + 2);
        let grid: Vec<f32> = (0..gw * gh).map(|_| rnd()).collect();
        for y in 0..h {
            for x in 0..w {
                let (fx, fy) = (x as f32 / cell as f32, y as f32 / cell as f32);
                let (x0, y0) = (fx as usize, fy as usize);
                let (tx, ty) = (fx - x0 as f32, fy - y0 as f32);
                let g = |i: usize, j: usize| grid[j * gw + i];
                let v = (g(x0, y0) * (1.0 - tx) + g(x0 + 1, y0) * tx) * (1.0 - ty)
                    + (g(x0, y0 + 1) * (1.0 - tx) + g(x0 + 1, y0 + 1) * tx) * ty;
                out[y * w + x] += amp * v;
            }
        }
        total += amp;
        amp *= 0.6;
    }
    out.iter()
        .map(|v| (v / total * 255.0).clamp(0.0, 255.0))
        .collect()
}

/// A rectified pair: a far textured wall at `bg` px and, when `obj` is Some(d), a textured box in
/// front of it at disparity d (z-buffered in both views). Gray PNGs.
fn scene(bg: f32, obj: Option<f32>) -> (Vec<u8>, Vec<u8>) {
    let (w, h) = (384usize, 288usize);
    let wall = texture(w + 64, h, 7);
    let boxt = texture(w + 64, h, 11);
    let (bx0, bx1, by0, by1) = (150.0f32, 270.0f32, 80usize, 220usize);
    let sample = |t: &Vec<f32>, x: f32, y: usize| -> f32 {
        let x = x.clamp(0.0, (w + 62) as f32);
        let x0 = x as usize;
        let f = x - x0 as f32;
        t[y * (w + 64) + x0] * (1.0 - f) + t[y * (w + 64) + x0 + 1] * f
    };
    let mut left = vec![0u8; w * h];
    let mut right = vec![0u8; w * h];
    for y in 0..h {
        for x in 0..w {
            let xf = x as f32;
            // texture coordinates are left-view positions (offset 32 so right-view lookups stay inside)
            let l = match obj {
                Some(_) if xf >= bx0 && xf < bx1 && y >= by0 && y < by1 => {
                    sample(&boxt, xf + 32.0, y)
                }
                _ => sample(&wall, xf + 32.0, y),
            };
            let r = match obj {
                Some(d) if xf + d >= bx0 && xf + d < bx1 && y >= by0 && y < by1 => {
                    sample(&boxt, xf + d + 32.0, y)
                }
                _ => sample(&wall, xf + bg + 32.0, y),
            };
            left[y * w + x] = l.round() as u8;
            right[y * w + x] = r.round() as u8;
        }
    }
    let enc = |v: Vec<u8>| {
        let mut b = Vec::new();
        image::GrayImage::from_raw(w as u32, h as u32, v)
            .unwrap()
            .write_to(&mut std::io::Cursor::new(&mut b), image::ImageFormat::Png)
            .unwrap();
        b
    };
    (enc(left), enc(right))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn adaptive_depth_extends_its_range_when_an_object_crosses_the_fence_and_shrinks_back() {
    let server = Server::start(&[]);
    let mut c = client(&server).await;
    // wall at 3 px; fence at 9 px; near range [24, 48] px. The box comes from the wall to 18 px
    // (closer than the fence, farther than the near range) and leaves again.
    let path: Vec<Option<f32>> = [
        None,
        None,
        Some(3.0),
        Some(18.0),
        Some(18.0),
        Some(18.0),
        Some(18.0),
        Some(18.0),
        None,
        None,
        None,
        None,
        None,
    ]
    .into_iter()
    .collect();
    let adaptive = pb::AdaptiveConfig {
        near_min: Some(24.0),
        near_max: Some(48.0),
        fence: Some(9.0),
        plane_budget: 9,
        trigger_fraction: 0.03,
        hold_frames: 2,
        release_fraction: 0.01,
        ..Default::default()
    };
    let mut msgs = vec![pb::StreamRequest {
        message: Some(pb::stream_request::Message::Config(pb::StreamConfig {
            params: Some(pb::DepthParams::default()),
            max_inflight: 1,
            overflow: pb::OverflowPolicy::Block as i32,
            adaptive: Some(adaptive),
            ..Default::default()
        })),
    }];
    for (i, obj) in path.iter().enumerate() {
        let (l, r) = scene(3.0, *obj);
        msgs.push(frame(i as u64, &l, &r));
    }
    let mut out = c
        .stream_estimate(futures::stream::iter(msgs))
        .await
        .unwrap()
        .into_inner();
    let mut states = Vec::new();
    while let Some(m) = out.message().await.unwrap() {
        let Some(pb::stream_response::Result::Depth(d)) = m.result else {
            panic!("frame {} failed: {:?}", m.sequence, m.result)
        };
        let a = d.adaptive.expect("adaptive state");
        let range = a.range.unwrap();
        println!(
            "frame {:2} box {:>5}: range [{:2}, {:2}] step {} extended {:5} crossing {:.3} (area {} px), closer than fence {:.3}",
            m.sequence,
            format!("{:?}", path[m.sequence as usize]),
            range.min_px,
            range.max_px,
            range.step_px,
            a.extended,
            a.crossing_fraction,
            a.crossing_area_px,
            a.fence_fraction_closer
        );
        assert_eq!(a.fence_px, 9);
        assert_eq!(
            d.planes_px.len() as u32,
            1 + (range.max_px - range.min_px) / range.step_px + 1,
            "fence + range planes"
        );
        let range_planes = (range.max_px - range.min_px) / range.step_px + 1;
        assert!(range_planes <= 9, "plane budget kept: {range_planes}");
        states.push((a.extended, a.crossing_fraction, range.min_px, range.step_px));
    }
    assert_eq!(states.len(), path.len());
    // no crossing before the box appears: the near range at the model's plane step
    assert!(!states[0].0 && !states[1].0);
    assert_eq!((states[0].2, states[0].3), (24, 3));
    // the box at 18 px is seen crossing, and later frames run the extended range down to the fence
    assert!(
        states[3..8].iter().any(|s| s.1 >= 0.03),
        "the box crossing the fence was not detected: {states:?}"
    );
    let ext: Vec<_> = states.iter().filter(|s| s.0).collect();
    assert!(!ext.is_empty(), "the range never extended: {states:?}");
    assert!(
        ext.iter().all(|s| s.2 <= 9 && s.3 > 3),
        "the extended range reaches the fence with coarser steps"
    );
    // and it shrinks back after the box has left
    assert!(
        !states.last().unwrap().0,
        "the range did not shrink back: {states:?}"
    );
    let m = metrics(&server).await;
    assert!(metric(&m, "bi3d_adaptive_range_extensions_total", &[]) >= 1.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn shutdown_answers_the_received_frames_then_says_where_to_resume() {
    let mut server = Server::start(&["--shutdown-grace-s", "20"]);
    let mut c = client(&server).await;
    let (l, r) = png(TSUKUBA);
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    tx.send(config(
        pb::DepthParams {
            levels: Some(16),
            ..params(pb::Mode::Quantized)
        },
        2,
        pb::OverflowPolicy::Block,
    ))
    .await
    .unwrap();
    for i in 0..3 {
        tx.send(frame(i, &l, &r)).await.unwrap();
    }
    let mut out = c
        .stream_estimate(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let first = out.message().await.unwrap().unwrap();
    assert!(matches!(
        first.result,
        Some(pb::stream_response::Result::Depth(_))
    ));
    server.terminate();
    // every frame the server received is answered with depth; the client had not finished sending,
    // so the stream then ends UNAVAILABLE with the last answered sequence, never OK
    let mut seqs = vec![first.sequence];
    let end = loop {
        match out.message().await {
            Ok(Some(m)) => {
                assert!(
                    matches!(m.result, Some(pb::stream_response::Result::Depth(_))),
                    "frame {} not answered with depth: {:?}",
                    m.sequence,
                    m.result
                );
                seqs.push(m.sequence);
            }
            Ok(None) => {
                panic!("the stream ended OK on shutdown while the client was still sending")
            }
            Err(s) => break s,
        }
    };
    // frames 0 and 1 were running when SIGTERM came; frame 2 is answered when the server had read it
    // by then (on a loaded machine it may still have been in flight on the connection)
    let last = *seqs.last().unwrap();
    assert!(last >= 1, "{seqs:?}");
    assert_eq!(
        seqs,
        (0..=last).collect::<Vec<_>>(),
        "in order, none missing"
    );
    assert_eq!(end.code(), tonic::Code::Unavailable, "{end:?}");
    assert!(
        end.message().contains(&format!("up to sequence {last}")),
        "{end:?}"
    );
    drop(tx);
    let exit = server.child.wait().unwrap();
    assert!(exit.success(), "{exit:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_frame_waiting_for_the_memory_budget_keeps_its_deadline() {
    // at 576x960 a request's stage tensors take about 71 MiB, at 288x384 about 14 (the guide carries
    // the image for the guided filter): with an 80 MiB budget a tsukuba frame cannot start while a
    // flyingthings request runs, and waits for it
    let server = Server::start(&["--device-memory-budget-mb", "80"]);
    let http = server.http.clone();
    let holder = tokio::spawn(async move {
        reqwest::Client::new()
            .post(format!(
                "{http}/depth?mode=quantized&levels=16&timeout_ms=60000&format=json"
            ))
            .multipart(pair_form("flyingthings3d_TRAIN_A_0000_0006"))
            .send()
            .await
            .unwrap()
            .status()
    });
    let waited = Instant::now();
    loop {
        let m = metrics(&server).await;
        if metric(&m, "bi3d_device_memory_reserved_bytes", &[]) > 0.0 {
            break;
        }
        assert!(
            waited.elapsed() < Duration::from_secs(30),
            "the flyingthings request never reserved its memory"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let mut c = client(&server).await;
    let (l, r) = png(TSUKUBA);
    let sent = Instant::now();
    let answer = one_binary_frame(&mut c, &l, &r, 250).await;
    let after = sent.elapsed();
    match answer {
        pb::stream_response::Result::Error(e) => {
            assert_eq!(e.code, "deadline_exceeded", "{e:?}");
            assert!(e.message.contains("250ms"), "{e:?}");
        }
        pb::stream_response::Result::Depth(d) => panic!(
            "a frame that could not start within its 250 ms deadline was answered after {after:?} \
             ({}x{} depth)",
            d.width, d.height
        ),
    }
    assert!(
        !holder.is_finished(),
        "the flyingthings request ended first: the frame did not wait for the budget"
    );
    assert_eq!(holder.await.unwrap(), 200);
    // with the budget free again the same frame is answered
    match one_binary_frame(&mut c, &l, &r, 60_000).await {
        pb::stream_response::Result::Depth(d) => assert_eq!((d.width, d.height), (384, 288)),
        pb::stream_response::Result::Error(e) => panic!("the frame was refused: {e:?}"),
    }
    let m = metrics(&server).await;
    assert_eq!(metric(&m, "bi3d_device_memory_reserved_bytes", &[]), 0.0);
}

/// Streams one binary frame (plane 9, one in flight) with `timeout_ms` and returns its answer.
async fn one_binary_frame(
    c: &mut DepthClient<tonic::transport::Channel>,
    l: &[u8],
    r: &[u8],
    timeout_ms: u64,
) -> pb::stream_response::Result {
    let p = pb::DepthParams {
        disparity: Some(9.0),
        timeout_ms,
        ..params(pb::Mode::Binary)
    };
    let msgs = vec![config(p, 1, pb::OverflowPolicy::Block), frame(0, l, r)];
    let mut out = c
        .stream_estimate(futures::stream::iter(msgs))
        .await
        .unwrap()
        .into_inner();
    let answer = out
        .message()
        .await
        .unwrap()
        .expect("no answer to the frame");
    answer.result.expect("an answer without a result")
}
