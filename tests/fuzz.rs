//! Mutation fuzzing of everything a client's bytes reach before the networks: query parsing and
//! validation, image decoding (PNG/JPEG and raw arrays), protobuf decoding and conversion, and
//! multipart uploads over loopback against the real binary. Each target starts from valid seeds and
//! applies random mutations (bit flips, byte changes, insertions, deletions, splices, extreme
//! numbers); the property is always the same: an answer or a clear error, never a panic, a hang or a
//! 5xx, and the server healthy afterwards.
//!
//! Bounded in time: `BI3D_FUZZ_SECS` seconds per target (default 4; `make fuzz` runs longer), seed
//! `BI3D_FUZZ_SEED` (default: from the clock, printed, so a failure can be replayed).

mod common;

use std::time::{Duration, Instant};

use bi3d_api::proto as pb;
use bi3d_api::request::Capabilities;
use bi3d_api::{DepthParams, PlaneRules};
use bi3d_server::codec::decode::{decode_encoded, decode_raw, RawFormat, SizeLimit};
use bi3d_server::grpc::convert;
use common::*;
use prost::Message;

fn budget() -> Duration {
    let secs = std::env::var("BI3D_FUZZ_SECS")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
        .unwrap_or(4.0);
    Duration::from_secs_f64(secs)
}

/// xorshift64*: small, fast, reproducible from its seed.
struct Rng(u64);

impl Rng {
    fn new(target: &str) -> Rng {
        let seed = std::env::var("BI3D_FUZZ_SEED")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| {
                std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .unwrap()
                    .as_nanos() as u64
            });
        println!("fuzz {target}: seed {seed} (BI3D_FUZZ_SEED={seed} replays it)");
        Rng(seed | 1)
    }
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    fn pick<'a, T>(&mut self, v: &'a [T]) -> &'a T {
        &v[self.below(v.len())]
    }
}

const INTERESTING: &[u32] = &[
    0,
    1,
    2,
    95,
    96,
    97,
    255,
    256,
    65535,
    65536,
    0x7fff_ffff,
    0xffff_ffff,
];

/// One to eight random mutations of `seed`, sometimes spliced with `other`.
fn mutate(rng: &mut Rng, seed: &[u8], other: &[u8]) -> Vec<u8> {
    let mut v = seed.to_vec();
    for _ in 0..1 + rng.below(8) {
        let n = v.len();
        match rng.below(8) {
            0 if n > 0 => {
                let i = rng.below(n);
                v[i] ^= 1 << rng.below(8);
            }
            1 if n > 0 => {
                let i = rng.below(n);
                v[i] = rng.next() as u8;
            }
            2 => {
                let i = rng.below(n + 1);
                let k = 1 + rng.below(16);
                let bytes: Vec<u8> = (0..k).map(|_| rng.next() as u8).collect();
                v.splice(i..i, bytes);
            }
            3 if n > 0 => {
                let i = rng.below(n);
                let k = (1 + rng.below(64)).min(n - i);
                v.drain(i..i + k);
            }
            4 if n >= 4 => {
                let i = rng.below(n - 3);
                v[i..i + 4].copy_from_slice(&rng.pick(INTERESTING).to_be_bytes());
            }
            5 if !other.is_empty() => {
                let cut = rng.below(n + 1);
                let from = rng.below(other.len());
                v.truncate(cut);
                v.extend_from_slice(&other[from..]);
            }
            6 if n > 0 => v.truncate(rng.below(n)),
            _ => {
                let i = rng.below(n + 1);
                let k = rng.below(n + 1 - i);
                let copy = v[i..i + k].to_vec();
                v.splice(i..i, copy);
            }
        }
    }
    v
}

fn png(w: u32, h: u32, color: bool) -> Vec<u8> {
    let mut out = Vec::new();
    let img: image::DynamicImage = if color {
        image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, (x ^ y) as u8])).into()
    } else {
        image::GrayImage::from_fn(w, h, |x, y| image::Luma([(x * 3 + y) as u8])).into()
    };
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

fn jpeg(w: u32, h: u32) -> Vec<u8> {
    let mut out = Vec::new();
    image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]))
        .write_to(
            &mut std::io::Cursor::new(&mut out),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
    out
}

fn limit() -> SizeLimit {
    SizeLimit {
        max_pixels: 4096 * 2160,
        multiple: 96,
        min_height: 96,
        min_width: 96,
        max_input: None,
    }
}

fn report(target: &str, runs: u64, t: Instant) {
    println!(
        "fuzz {target}: {runs} inputs in {:.1} s, 0 crashes",
        t.elapsed().as_secs_f64()
    );
}

#[test]
fn fuzz_image_decoding() {
    let mut rng = Rng::new("image decoding");
    let seeds = [
        png(17, 9, false),
        png(33, 20, true),
        jpeg(24, 16),
        png(1, 1, false),
    ];
    let t = Instant::now();
    let mut runs = 0u64;
    while t.elapsed() < budget() {
        let a = rng.pick(&seeds).clone();
        let b = rng.pick(&seeds).clone();
        let input = mutate(&mut rng, &a, &b);
        if let Ok(img) = decode_encoded(&input, "left", limit()) {
            assert_eq!(
                img.pixels.len(),
                img.width as usize * img.height as usize * 3
            );
        }
        // raw arrays: any sizes, strides and lengths
        let (w, h) = (*rng.pick(INTERESTING) % 5000, *rng.pick(INTERESTING) % 5000);
        let stride = rng.below(20_000);
        let format = *rng.pick(&[RawFormat::Gray8, RawFormat::Rgb8, RawFormat::Bgr8]);
        let _ = decode_raw(&input, "right", w, h, format, stride, limit());
        runs += 1;
    }
    report("image decoding", runs, t);
}

#[test]
fn fuzz_query_parsing_and_validation() {
    let mut rng = Rng::new("query parsing");
    let rules = PlaneRules {
        plane_step: 3,
        max_disparity: 192,
        range_multiple: 3,
    };
    let caps = Capabilities {
        binary: Some(rules),
        continuous: Some(PlaneRules {
            range_multiple: 48,
            ..rules
        }),
        coarser_steps: true,
        paper_cdf: false,
        upscale: Some(bi3d_api::upscale::UpscaleRule {
            reference_pixels: 290_000,
            max_factor: 3,
        }),
        aggregation: Some(bi3d_api::aggregate::Aggregation {
            params: bi3d_api::aggregate::SgmParams {
                p1: 0.125,
                p2: 32.0,
                paths: 4,
                tau: 16.0,
                scale: 32,
                max_cost: 9.0,
                uniqueness: 0,
                lr_max_diff: 0.0,
                fill: bi3d_api::aggregate::Fill::Auc,
            },
            default_quantized: false,
            default_continuous: true,
        }),
    };
    let seeds: Vec<Vec<u8>> = [
        "mode=full&head=sgm",
        "mode=quantized&levels=8&head=sgm",
        "mode=binary&disparity=30",
        "mode=binary&depth_m=10&focal_px=720&baseline_m=0.5",
        "mode=quantized&levels=8&format=color",
        "mode=quantized&planes=10,20,40&cdf=paper",
        "mode=quantized&depths_m=20,5,10&focal_px=720&baseline_m=0.5",
        "mode=selective&min=17&max=61&format=labels",
        "mode=selective&min_depth_m=5&max_depth_m=20&focal_px=720&baseline_m=0.5",
        "mode=full&format=npy&timeout_ms=500",
        "mode=binary&disparity=9&upscale=auto",
        "mode=quantized&planes=10,20,40&upscale=2",
    ]
    .iter()
    .map(|s| s.as_bytes().to_vec())
    .collect();
    let numbers = [
        "1e308",
        "-0",
        "NaN",
        "inf",
        "1e-320",
        "18446744073709551616",
        "0x10",
        "3.",
        "",
    ];
    let t = Instant::now();
    let mut runs = 0u64;
    while t.elapsed() < budget() {
        let a = rng.pick(&seeds).clone();
        let b = rng.pick(&seeds).clone();
        let mut q = String::from_utf8_lossy(&mutate(&mut rng, &a, &b)).into_owned();
        if rng.below(3) == 0 {
            let n: &str = numbers[rng.below(numbers.len())];
            let times = 1 + rng.below(3);
            q = q.replacen(char::is_numeric, n, times);
        }
        let pairs: Vec<(&str, &str)> = q
            .split('&')
            .map(|kv| kv.split_once('=').unwrap_or((kv, "")))
            .collect();
        if let Ok(p) = DepthParams::from_pairs(pairs) {
            if let Ok(r) = p.validate(&caps) {
                let planes = r.plan.planes();
                assert!(
                    !planes.is_empty() && planes.windows(2).all(|w| w[0] < w[1]),
                    "{q}: {planes:?}"
                );
                assert!(
                    planes.iter().all(|&d| d <= 192 && d % 3 == 0),
                    "{q}: {planes:?}"
                );
            }
        }
        runs += 1;
    }
    report("query parsing", runs, t);
}

#[test]
fn fuzz_protobuf_decoding_and_conversion() {
    let mut rng = Rng::new("protobuf conversion");
    let (l, r) = (png(20, 10, true), png(20, 10, true));
    let req = |params: pb::DepthParams| {
        pb::EstimateRequest {
            left: Some(pb::Image {
                data: Some(pb::image::Data::Encoded(l.clone())),
            }),
            right: Some(pb::Image {
                data: Some(pb::image::Data::Raw(pb::RawImage {
                    width: 20,
                    height: 10,
                    format: pb::PixelFormat::Rgb8 as i32,
                    row_stride: 60,
                    data: vec![9; 600],
                })),
            }),
            params: Some(params),
        }
        .encode_to_vec()
    };
    let seeds = [
        req(pb::DepthParams {
            mode: pb::Mode::Binary as i32,
            disparity: Some(9.0),
            ..Default::default()
        }),
        req(pb::DepthParams {
            mode: pb::Mode::Quantized as i32,
            planes: vec![10.0, 20.0, 40.0],
            output: pb::OutputEncoding::Png as i32,
            ..Default::default()
        }),
        req(pb::DepthParams {
            mode: pb::Mode::Selective as i32,
            min_depth_m: Some(5.0),
            max_depth_m: Some(20.0),
            calibration: Some(pb::Calibration {
                focal_px: 720.0,
                baseline_m: 0.5,
                ..Default::default()
            }),
            ..Default::default()
        }),
    ];
    let _ = &r;
    let t = Instant::now();
    let mut runs = 0u64;
    while t.elapsed() < budget() {
        let a = rng.pick(&seeds).clone();
        let b = rng.pick(&seeds).clone();
        let bytes = mutate(&mut rng, &a, &b);
        if let Ok(m) = pb::EstimateRequest::decode(&bytes[..]) {
            if let Some(p) = &m.params {
                let _ = convert::params(p);
            }
            let _ = convert::pair(m.left.as_ref(), m.right.as_ref(), limit());
        }
        if let Ok(s) = pb::StreamRequest::decode(&bytes[..]) {
            if let Some(pb::stream_request::Message::Config(c)) = s.message {
                if let Some(p) = &c.params {
                    let _ = convert::params(p);
                }
            }
        }
        runs += 1;
    }
    report("protobuf conversion", runs, t);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn fuzz_multipart_uploads_against_the_server() {
    let server = Server::start(&["--max-inflight", "16", "--body-timeout-s", "2"]);
    let mut rng = Rng::new("multipart uploads");
    let (l, r) = (png(40, 30, false), png(40, 30, false));
    let boundary = "XyZb0undary";
    let body = |parts: &[(&str, &[u8])]| {
        let mut v = Vec::new();
        for (name, data) in parts {
            v.extend_from_slice(
                format!("--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{name}.png\"\r\nContent-Type: image/png\r\n\r\n").as_bytes(),
            );
            v.extend_from_slice(data);
            v.extend_from_slice(b"\r\n");
        }
        v.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
        v
    };
    let seeds = [
        body(&[("left", &l), ("right", &r)]),
        body(&[("right", &r), ("left", &l)]),
        body(&[("left", &l)]),
    ];
    let queries = [
        "mode=binary&disparity=9",
        "mode=quantized&levels=4",
        "mode=selective&min=3&max=51",
        "mode=full&format=npy",
    ];
    let client = reqwest::Client::builder()
        .timeout(Duration::from_secs(20))
        .build()
        .unwrap();
    let t = Instant::now();
    let mut runs = 0u64;
    let mut statuses = std::collections::BTreeMap::new();
    while t.elapsed() < budget() {
        let a = rng.pick(&seeds).clone();
        let b = rng.pick(&seeds).clone();
        let input = mutate(&mut rng, &a, &b);
        let ct = if rng.below(8) == 0 {
            String::from_utf8_lossy(&mutate(
                &mut rng,
                b"multipart/form-data; boundary=XyZb0undary",
                b"",
            ))
            .into_owned()
        } else {
            format!("multipart/form-data; boundary={boundary}")
        };
        let resp = client
            .post(format!("{}/depth?{}", server.http, rng.pick(&queries)))
            .header("content-type", ct)
            .body(input)
            .send()
            .await;
        let status = match resp {
            Ok(r) => {
                let s = r.status().as_u16();
                let bytes = r.bytes().await.unwrap_or_default();
                if s != 200 {
                    let v: serde_json::Value = serde_json::from_slice(&bytes)
                        .unwrap_or_else(|_| panic!("{s} without a JSON error body"));
                    assert!(v["error"]["code"].is_string(), "{v}");
                }
                s
            }
            // an invalid header value the client refuses to send
            Err(e) if e.is_builder() => 0,
            Err(e) => panic!("no answer: {e}"),
        };
        assert!(status < 500, "a 5xx for a client's bytes");
        *statuses.entry(status).or_insert(0u32) += 1;
        runs += 1;
    }
    assert_eq!(
        http_status(&format!("{}/readyz", server.http)).unwrap(),
        200
    );
    println!("answers by status: {statuses:?}");
    report("multipart uploads", runs, t);
}
