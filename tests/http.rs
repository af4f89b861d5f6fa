//! End-to-end: the real server binary over HTTP with the shipped bundle and the dev pairs.

mod common;

use std::path::Path;

use common::*;
use reqwest::multipart::{Form, Part};

const TSUKUBA: &str = "middlebury2001_tsukuba";
const VENUS: &str = "middlebury2001_venus";

fn form(left: &Path, right: &Path) -> Form {
    Form::new()
        .part(
            "left",
            Part::bytes(std::fs::read(left).unwrap()).file_name("left.png"),
        )
        .part(
            "right",
            Part::bytes(std::fs::read(right).unwrap()).file_name("right.png"),
        )
}

fn form_bytes(left: Vec<u8>, right: Vec<u8>) -> Form {
    Form::new()
        .part("left", Part::bytes(left).file_name("l.png"))
        .part("right", Part::bytes(right).file_name("r.png"))
}

struct Reply {
    status: u16,
    headers: reqwest::header::HeaderMap,
    body: Vec<u8>,
}

async fn post(server: &Server, query: &str, form: Form) -> Reply {
    try_post(server, query, form).await.unwrap()
}

async fn try_post(server: &Server, query: &str, form: Form) -> reqwest::Result<Reply> {
    let r = reqwest::Client::new()
        .post(format!("{}/depth?{query}", server.http))
        .multipart(form)
        .send()
        .await?;
    let status = r.status().as_u16();
    let headers = r.headers().clone();
    Ok(Reply {
        status,
        headers,
        body: r.bytes().await?.to_vec(),
    })
}

fn header<'a>(r: &'a Reply, name: &str) -> &'a str {
    r.headers
        .get(name)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
}

fn error_code(r: &Reply) -> String {
    let v: serde_json::Value = serde_json::from_slice(&r.body)
        .unwrap_or_else(|_| panic!("not JSON: {:?}", String::from_utf8_lossy(&r.body)));
    assert!(
        v["error"]["message"]
            .as_str()
            .is_some_and(|m| !m.is_empty()),
        "error without a message: {v}"
    );
    v["error"]["code"].as_str().unwrap().to_string()
}

fn png_dims(b: &[u8]) -> (u32, u32, image::ColorType) {
    let img = image::load_from_memory(b).expect("a PNG");
    (img.width(), img.height(), img.color())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_mode_and_format_decodes_to_the_input_size() {
    let server = Server::start(&[]);
    for pair in [TSUKUBA, VENUS] {
        let (l, r) = dev_pair(pair);
        let (w, h) = image::image_dimensions(&l).unwrap();
        let cases: &[(&str, &[&str])] = &[
            (
                "mode=binary&disparity=9",
                &["png", "confidence", "color", "npy", "json"],
            ),
            ("mode=quantized&levels=8", &["png", "color", "npy", "json"]),
            ("mode=quantized&planes=6,9,15", &["png", "npy"]),
            (
                "mode=selective&min=3&max=21",
                &["png", "labels", "color", "npy", "json"],
            ),
            ("mode=full", &["png", "color", "npy", "json"]),
        ];
        for (q, formats) in cases {
            for f in *formats {
                let rep = post(&server, &format!("{q}&format={f}"), form(&l, &r)).await;
                assert_eq!(
                    rep.status,
                    200,
                    "{pair} {q} {f}: {}",
                    String::from_utf8_lossy(&rep.body)
                );
                assert!(!header(&rep, "x-bi3d-planes").is_empty());
                for t in [
                    "x-bi3d-decode-ms",
                    "x-bi3d-featnet-ms",
                    "x-bi3d-planes-ms",
                    "x-bi3d-head-ms",
                    "x-bi3d-encode-ms",
                    "x-bi3d-total-ms",
                ] {
                    assert!(header(&rep, t).parse::<f64>().is_ok(), "{t} missing");
                }
                match *f {
                    "npy" => {
                        let (_, nh, nw) = read_npy(&rep.body);
                        assert_eq!((nw as u32, nh as u32), (w, h), "{pair} {q} npy");
                    }
                    "json" => {
                        let v: serde_json::Value = serde_json::from_slice(&rep.body).unwrap();
                        assert_eq!(
                            (
                                v["width"].as_u64().unwrap() as u32,
                                v["height"].as_u64().unwrap() as u32
                            ),
                            (w, h)
                        );
                        assert!(!v["planes_px"].as_array().unwrap().is_empty());
                        assert!(v["timings"]["total_ms"].as_f64().unwrap() > 0.0);
                    }
                    _ => {
                        let (pw, ph, color) = png_dims(&rep.body);
                        assert_eq!((pw, ph), (w, h), "{pair} {q} {f}");
                        let expect = match (*f, q.split('&').next().unwrap()) {
                            ("color", _) => image::ColorType::Rgb8,
                            ("png", "mode=selective") | ("png", "mode=full") => {
                                image::ColorType::L16
                            }
                            _ => image::ColorType::L8,
                        };
                        assert_eq!(color, expect, "{pair} {q} {f}");
                    }
                }
            }
        }
    }
    // the planes actually used are reported, snapped to the model's plane step
    let (l, r) = dev_pair(TSUKUBA);
    let rep = post(&server, "mode=binary&disparity=10", form(&l, &r)).await;
    assert_eq!(header(&rep, "x-bi3d-planes"), "9");
    let rep = post(&server, "mode=selective&min=4&max=20", form(&l, &r)).await;
    assert_eq!(header(&rep, "x-bi3d-range"), "3,21");
    assert_eq!(header(&rep, "x-bi3d-planes"), "3,6,9,12,15,18,21");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn outputs_match_the_python_reference() {
    let server = Server::start(&[]);
    let (l, r) = dev_pair(VENUS);
    let cases: &[(&str, &[&str])] = &[
        (
            "mode=binary&disparity=9",
            &["--mode", "binary", "--disparity", "9"],
        ),
        (
            "mode=quantized&levels=8",
            &["--mode", "quantized", "--levels", "8"],
        ),
        (
            "mode=quantized&planes=5,10,20",
            &["--mode", "quantized", "--planes", "5,10,20"],
        ),
        (
            "mode=quantized&levels=16&cdf=paper",
            &["--mode", "quantized", "--levels", "16", "--cdf", "paper"],
        ),
        (
            "mode=selective&min=4&max=20&head=regnet",
            &[
                "--mode",
                "selective",
                "--min",
                "4",
                "--max",
                "20",
                "--head",
                "regnet",
            ],
        ),
        (
            "mode=full&head=regnet",
            &["--mode", "full", "--head", "regnet"],
        ),
        ("mode=full&cdf=paper", &["--mode", "full", "--cdf", "paper"]),
        (
            "mode=selective&min=4&max=20&cdf=paper",
            &[
                "--mode",
                "selective",
                "--min",
                "4",
                "--max",
                "20",
                "--cdf",
                "paper",
            ],
        ),
    ];
    for (q, args) in cases {
        let rep = post(&server, &format!("{q}&format=npy"), form(&l, &r)).await;
        assert_eq!(rep.status, 200);
        let cdf = match q {
            _ if q.starts_with("mode=binary") => "",
            _ if q.contains("cdf=paper") => "paper",
            _ => "monotone",
        };
        assert_eq!(header(&rep, "x-bi3d-cdf"), cdf, "{q}");
        let (ours, _, _) = read_npy(&rep.body);
        let reference = python_infer(&l, &r, args);
        let d = max_abs_diff(&ours, &reference);
        println!("{q}: max |server - reference| = {d:e}");
        assert!(d <= 1e-3, "{q}: server and reference differ by {d}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn upscaled_pairs_match_the_python_reference_at_the_input_size() {
    let server = Server::start(&[]);
    // tsukuba (384x288) is small: upscale=auto runs it at 2x by the bundle's rule
    let (l, r) = dev_pair(TSUKUBA);
    let cases: &[(&str, &[&str], u64)] = &[
        (
            "mode=binary&disparity=6&upscale=auto",
            &["--mode", "binary", "--disparity", "6", "--upscale", "auto"],
            2,
        ),
        (
            "mode=quantized&planes=3,6,9,12&upscale=auto",
            &[
                "--mode",
                "quantized",
                "--planes",
                "3,6,9,12",
                "--upscale",
                "auto",
            ],
            2,
        ),
        // the paper's CDF bins the down-sampled planes as they are, the uncertainty their monotone curve
        (
            "mode=quantized&planes=3,6,9,12&upscale=auto&cdf=paper",
            &[
                "--mode",
                "quantized",
                "--planes",
                "3,6,9,12",
                "--upscale",
                "auto",
                "--cdf",
                "paper",
            ],
            2,
        ),
        (
            "mode=binary&disparity=30&upscale=3",
            &["--mode", "binary", "--disparity", "30", "--upscale", "3"],
            3,
        ),
        // 2 x 168 > 192: auto stays at the input's size
        (
            "mode=quantized&levels=8&upscale=auto",
            &["--mode", "quantized", "--levels", "8", "--upscale", "auto"],
            1,
        ),
    ];
    for (q, args, factor) in cases {
        let rep = post(&server, &format!("{q}&format=npy"), form(&l, &r)).await;
        assert_eq!(rep.status, 200, "{q}");
        let (ours, h, w) = read_npy(&rep.body);
        assert_eq!((h, w), (288, 384), "{q}: the answer is at the input's size");
        let reference = python_infer(&l, &r, args);
        let d = max_abs_diff(&ours, &reference);
        println!("{q}: max |server - reference| = {d:e}");
        assert!(d <= 1e-3, "{q}: server and reference differ by {d}");
        let rep = post(&server, &format!("{q}&format=json"), form(&l, &r)).await;
        let summary: serde_json::Value = serde_json::from_slice(&rep.body).unwrap();
        assert_eq!(summary["upscale"], *factor, "{q}: {summary}");
        assert_eq!(
            (summary["width"].as_u64(), summary["height"].as_u64()),
            (Some(384), Some(288))
        );
    }
    // upscaling changes the answer (the network sees the pair at another resolution)
    let q = |u: &str| format!("mode=binary&disparity=6&format=npy&upscale={u}");
    let once = read_npy(&post(&server, &q("1"), form(&l, &r)).await.body).0;
    let twice = read_npy(&post(&server, &q("2"), form(&l, &r)).await.body).0;
    assert!(max_abs_diff(&once, &twice) > 0.05);
    // without upscale= the pair runs at its size
    let rep = post(&server, "mode=binary&disparity=6&format=json", form(&l, &r)).await;
    let summary: serde_json::Value = serde_json::from_slice(&rep.body).unwrap();
    assert_eq!(summary["upscale"], 1);
    // venus (434x383) is over the rule's size for 2x: auto runs it as it is
    let (vl, vr) = dev_pair(VENUS);
    let rep = post(
        &server,
        "mode=binary&disparity=6&format=json&upscale=auto",
        form(&vl, &vr),
    )
    .await;
    let summary: serde_json::Value = serde_json::from_slice(&rep.body).unwrap();
    assert_eq!(summary["upscale"], 1);
    // operations see how many requests ran upsampled, by factor (the loop above ran each case
    // twice: binary at 2x and 3x, quantized at 2x twice; plus the 2x binary just now)
    let m = common::metrics(&server).await;
    let count = |series: &str| -> f64 {
        m.lines()
            .find_map(|l| l.strip_prefix(series))
            .and_then(|v| v.trim().parse().ok())
            .unwrap_or(0.0)
    };
    assert_eq!(
        count(r#"bi3d_upscaled_requests_total{mode="binary",factor="2"}"#),
        3.0,
        "{m}"
    );
    assert_eq!(
        count(r#"bi3d_upscaled_requests_total{mode="binary",factor="3"}"#),
        2.0
    );
    assert_eq!(
        count(r#"bi3d_upscaled_requests_total{mode="quantized",factor="2"}"#),
        4.0
    );
    // what cannot run is refused with the reason
    for (q, code, says) in [
        (
            "mode=binary&disparity=6&upscale=4",
            "bad_upscale",
            "within 1..3",
        ),
        (
            "mode=binary&disparity=96&upscale=3",
            "bad_upscale",
            "96 px plane at 288 px",
        ),
        (
            "mode=quantized&levels=8&upscale=2",
            "bad_upscale",
            "beyond the model's 192 px",
        ),
        ("mode=full&upscale=2", "bad_parameter", "upscale"),
        (
            "mode=binary&disparity=6&upscale=1.5",
            "bad_parameter",
            "upscale",
        ),
    ] {
        let rep = post(&server, q, form(&l, &r)).await;
        assert_eq!(rep.status, 400, "{q}");
        assert_eq!(error_code(&rep), code, "{q}");
        let body = String::from_utf8_lossy(&rep.body);
        assert!(body.contains(says), "{q}: {body}");
    }
}

fn closer(v: &[f32]) -> Vec<bool> {
    v.iter().map(|&c| c >= 0.5).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn modes_agree_with_each_other() {
    let server = Server::start(&[]);
    let (l, r) = dev_pair(TSUKUBA);
    let get = |q: String| {
        let (l, r) = (l.clone(), r.clone());
        let server = &server;
        async move {
            let rep = post(server, &q, form(&l, &r)).await;
            assert_eq!(rep.status, 200, "{q}");
            read_npy(&rep.body).0
        }
    };
    let full = get("mode=full&format=npy".into()).await;
    let (gt, _, _) = dev_gt(TSUKUBA);
    let mut failures = Vec::new();
    for d in [6u32, 9, 12] {
        let binary = closer(&get(format!("mode=binary&disparity={d}&format=npy")).await);
        // quantized with the plane set {d}: "closer than d" is exactly the binary mask
        let q1 = get(format!("mode=quantized&planes={d}&format=npy")).await;
        let q1_closer: Vec<bool> = q1.iter().map(|&m| m > d as f32).collect();
        let agree = fraction(binary.iter().zip(&q1_closer).map(|(a, b)| a == b));
        // a larger plane set containing d: the CDF bins agree with the mask wherever the confidences are monotone
        let qn = get(format!("mode=quantized&planes=3,{d},{}&format=npy", d + 12)).await;
        let qn_closer: Vec<bool> = qn.iter().map(|&m| m > d as f32).collect();
        let agree_n = fraction(binary.iter().zip(&qn_closer).map(|(a, b)| a == b));
        // full-mode disparity (the continuous head) agrees with binary at plane d, away from the plane
        let step = 3.0;
        let away: Vec<(f32, bool)> = full
            .iter()
            .zip(&binary)
            .filter(|(fd, _)| (**fd - d as f32).abs() > step)
            .map(|(&fd, &b)| (fd, b))
            .collect();
        let agree_full = fraction(away.iter().map(|&(fd, b)| (fd > d as f32) == b));
        // and the mask is right: ground truth more than 1 px from the plane decides closer/farther
        let truth = fraction(
            gt.iter()
                .zip(&binary)
                .filter(|(g, _)| g.is_finite() && (**g - d as f32).abs() > 1.0)
                .map(|(&g, &b)| (g > d as f32) == b),
        );
        println!(
            "plane {d}: quantized{{{d}}} agree {agree:.4}, quantized{{3,{d},{}}} agree {agree_n:.4}, \
             full agree {agree_full:.4} on {} px, mask vs ground truth {truth:.4}",
            d + 12,
            away.len()
        );
        // each check: (measured agreement, the bar it must exceed, what it compares)
        let checks = [
            (agree, 0.9999, format!("binary vs quantized{{{d}}}")),
            (
                agree_n,
                0.98,
                format!("binary vs quantized{{3,{d},{}}}", d + 12),
            ),
            // The continuous head of the shipped model is trained far less than its binary head (see
            // the model card), so the bar is lower than for the two views of the binary head above.
            (agree_full, 0.8, "binary vs full disparity".to_string()),
            (truth, 0.85, "the mask vs ground truth".to_string()),
        ];
        for (value, bar, what) in checks {
            if value <= bar {
                failures.push(format!(
                    "plane {d}: {what} agree on only {value} (bar {bar})"
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// Pixels where the disparity jumps by more than `jump` px across a 4 px span (rows or columns),
/// the span that a depth edge smoothed over a plane step or two still shows in.
fn depth_edges(d: &[f32], w: usize, h: usize, jump: f32) -> Vec<bool> {
    const K: usize = 2;
    let at = |y: usize, x: usize| {
        let v = d[y * w + x];
        if v.is_finite() {
            v
        } else {
            0.0
        }
    };
    let mut e = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let gx = x >= K && x + K < w && (at(y, x + K) - at(y, x - K)).abs() > jump;
            let gy = y >= K && y + K < h && (at(y + K, x) - at(y - K, x)).abs() > jump;
            e[y * w + x] = gx || gy;
        }
    }
    e
}

/// The share of `of`'s pixels with a pixel of `near` within `tol` px (a square window).
fn within(of: &[bool], near: &[bool], w: usize, h: usize, tol: usize) -> f64 {
    let hit = |y: usize, x: usize| {
        (y.saturating_sub(tol)..(y + tol + 1).min(h))
            .any(|yy| (x.saturating_sub(tol)..(x + tol + 1).min(w)).any(|xx| near[yy * w + xx]))
    };
    fraction((0..w * h).filter(|&i| of[i]).map(|i| hit(i / w, i % w)))
}

/// Issue 35: full depth from the aggregated head (semi-global aggregation over the binary head's plane
/// confidences, the bundle's default) against the learned head on the three dev pairs. Measured: mean
/// EPE 2.6 against 3.75 px, D1 6.3 against 14.8 % (README model card); a broken aggregation (no
/// smoothing, a wrong bin, an off-by-one in the sub-bin offset) lands at or above the learned head.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_aggregated_head_beats_the_learned_head_on_the_dev_pairs() {
    let server = Server::start(&[]);
    let pairs = [TSUKUBA, VENUS, "flyingthings3d_TRAIN_A_0000_0006"];
    let mut mean = [(0.0, 0.0); 2];
    for pair in pairs {
        let (l, r) = dev_pair(pair);
        let (gt, _, _) = dev_gt(pair);
        for (i, q) in ["mode=full", "mode=full&head=regnet"].iter().enumerate() {
            let rep = post(&server, &format!("{q}&format=npy"), form(&l, &r)).await;
            assert_eq!(rep.status, 200, "{q}");
            // the bundle's default for full depth is the aggregated head
            assert_eq!(header(&rep, "x-bi3d-head"), ["sgm", "regnet"][i], "{q}");
            let (d, _, _) = read_npy(&rep.body);
            let (epe, d1) = epe_d1(&d, &gt, 192.0);
            println!("{pair} {q}: EPE {epe:.2} px, D1 {d1:.1} %");
            mean[i].0 += epe / pairs.len() as f64;
            mean[i].1 += d1 / pairs.len() as f64;
        }
    }
    let [(sgm_epe, sgm_d1), (learned_epe, learned_d1)] = mean;
    println!("mean: aggregated EPE {sgm_epe:.2} D1 {sgm_d1:.1}; learned EPE {learned_epe:.2} D1 {learned_d1:.1}");
    assert!(
        sgm_epe < learned_epe - 0.5,
        "EPE {sgm_epe} vs {learned_epe}"
    );
    assert!(sgm_d1 < 0.6 * learned_d1, "D1 {sgm_d1} vs {learned_d1}");
    // selective from the same head: in-range pixels inside the range, the rest labelled
    let (l, r) = dev_pair(VENUS);
    let rep = post(
        &server,
        "mode=selective&min=6&max=18&format=npy",
        form(&l, &r),
    )
    .await;
    assert_eq!(header(&rep, "x-bi3d-head"), "sgm");
    let (d, _, _) = read_npy(&rep.body);
    assert!(d
        .iter()
        .filter(|v| v.is_finite())
        .all(|&v| (6.0..=18.0).contains(&v)));
    assert!(d.iter().any(|v| v.is_finite()) && d.iter().any(|v| v.is_nan()));
}

/// Issue 12's picture test: full mode's depth on the flyingthings dev pair (the pair whose
/// `format=color` picture was noise before the monotone AUC) has its objects' outlines where the
/// ground truth has them, and few edges elsewhere, for both heads. Recall: the share of the ground
/// truth's edge pixels with a full-mode edge within 3 px; precision: the share of full-mode edge
/// pixels with a ground-truth edge within 3 px. A noise picture has edges everywhere (precision
/// falls), a blurred or flat one none (recall falls). Measured: the learned head 0.79 / 0.39, the
/// aggregated head (the default) 0.48 / 0.70 — it loses the thin structures the network is unsure of
/// (the plane's wings, a chair's legs) and keeps clean outlines; F1 0.52 and 0.57; StereoSGBM over
/// 0–192, holes filled, 0.77 / 0.46 (F1 0.58).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn full_depth_shows_the_objects_outlines() {
    const PAIR: &str = "flyingthings3d_TRAIN_A_0000_0006";
    let server = Server::start(&[]);
    let (l, r) = dev_pair(PAIR);
    let (gt, gh, gw) = dev_gt(PAIR);
    let mut f1 = Vec::new();
    // (query, recall bar, precision bar)
    for (q, min_recall, min_precision) in [
        ("mode=full&head=regnet", 0.65, 0.3),
        ("mode=full", 0.4, 0.55),
    ] {
        let rep = post(&server, &format!("{q}&format=npy"), form(&l, &r)).await;
        assert_eq!(rep.status, 200);
        let (full, h, w) = read_npy(&rep.body);
        assert_eq!((h, w), (gh, gw));
        let truth = depth_edges(&gt, w, h, 3.0);
        let found = depth_edges(&full, w, h, 1.5);
        let recall = within(&truth, &found, w, h, 3);
        let precision = within(&found, &truth, w, h, 3);
        println!(
            "{q}: outline pixels: ground truth {recall:.3} found, full mode's {precision:.3} on an outline"
        );
        assert!(
            recall > min_recall,
            "{q}: only {recall:.3} of the ground truth's outline pixels have a full-mode edge within 3 px"
        );
        assert!(
            precision > min_precision,
            "{q}: only {precision:.3} of full mode's edge pixels lie within 3 px of a ground-truth outline"
        );
        f1.push(2.0 * recall * precision / (recall + precision));
    }
    assert!(
        f1[1] > f1[0],
        "the aggregated head's outlines (F1 {}) trail the learned head's ({})",
        f1[1],
        f1[0]
    );
    // the colour picture is the same depth through the ramp: an RGB picture of the pair's size
    let rep = post(&server, "mode=full&format=color", form(&l, &r)).await;
    assert_eq!(rep.status, 200);
    assert_eq!(
        png_dims(&rep.body),
        (gw as u32, gh as u32, image::ColorType::Rgb8)
    );
}

fn fraction(it: impl Iterator<Item = bool>) -> f64 {
    let (mut n, mut ok) = (0usize, 0usize);
    for b in it {
        n += 1;
        ok += b as usize;
    }
    ok as f64 / n.max(1) as f64
}

/// A PNG whose header claims `w`x`h` pixels but which carries almost no data.
fn bomb_png(w: u32, h: u32) -> Vec<u8> {
    fn crc(data: &[u8]) -> u32 {
        let mut c = 0xffff_ffffu32;
        for &b in data {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xedb8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
        }
        !c
    }
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut chunk = |kind: &[u8], data: &[u8]| {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let mut body = kind.to_vec();
        body.extend_from_slice(data);
        out.extend_from_slice(&body);
        out.extend_from_slice(&crc(&body).to_be_bytes());
    };
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    chunk(b"IHDR", &ihdr);
    chunk(b"IDAT", &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01]);
    chunk(b"IEND", &[]);
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_gets_a_4xx_with_the_reason_and_the_server_keeps_serving() {
    let server = Server::start(&["--max-pixels", "200000", "--max-body-bytes", "3000000"]);
    let (l, r) = dev_pair(TSUKUBA);
    let (vl, _) = dev_pair(VENUS);
    let (fl, fr) = dev_pair("flyingthings3d_TRAIN_A_0000_0006");
    let lb = std::fs::read(&l).unwrap();
    let rb = std::fs::read(&r).unwrap();
    let ok = "mode=binary&disparity=9";
    let cases: Vec<(&str, String, Form, u16, &str)> = vec![
        (
            "missing right",
            ok.into(),
            Form::new().part("left", Part::bytes(lb.clone())),
            400,
            "missing_part",
        ),
        (
            "extra part",
            ok.into(),
            form(&l, &r).part("depth", Part::bytes(vec![1, 2, 3])),
            400,
            "unexpected_part",
        ),
        (
            "duplicate part",
            ok.into(),
            form(&l, &r).part("left", Part::bytes(lb.clone())),
            400,
            "duplicate_part",
        ),
        (
            "not an image",
            ok.into(),
            form_bytes(b"hello world".to_vec(), rb.clone()),
            400,
            "not_an_image",
        ),
        (
            "truncated image",
            ok.into(),
            form_bytes(lb[..lb.len() / 3].to_vec(), rb.clone()),
            400,
            "corrupt_image",
        ),
        (
            "mismatched sizes",
            ok.into(),
            form(&vl, &r),
            400,
            "size_mismatch",
        ),
        (
            "over the pixel limit",
            ok.into(),
            form(&fl, &fr),
            413,
            "image_too_large",
        ),
        (
            "decompression bomb",
            ok.into(),
            form_bytes(bomb_png(30000, 30000), bomb_png(30000, 30000)),
            413,
            "image_too_large",
        ),
        (
            "levels < 2",
            "mode=quantized&levels=1".into(),
            form(&l, &r),
            400,
            "bad_planes",
        ),
        (
            "levels over the maximum",
            "mode=quantized&levels=1000".into(),
            form(&l, &r),
            400,
            "bad_planes",
        ),
        (
            "planes not ascending",
            "mode=quantized&planes=30,10".into(),
            form(&l, &r),
            400,
            "bad_planes",
        ),
        (
            "planes outside the range",
            "mode=quantized&planes=10,400".into(),
            form(&l, &r),
            400,
            "bad_planes",
        ),
        (
            "min >= max",
            "mode=selective&min=30&max=10".into(),
            form(&l, &r),
            400,
            "bad_planes",
        ),
        (
            "metres without calibration",
            "mode=binary&depth_m=10".into(),
            form(&l, &r),
            400,
            "bad_calibration",
        ),
        (
            "unknown mode",
            "mode=everything".into(),
            form(&l, &r),
            400,
            "unknown_mode",
        ),
        (
            "unknown format",
            "mode=full&format=tiff".into(),
            form(&l, &r),
            400,
            "unknown_format",
        ),
        (
            "format not for the mode",
            "mode=full&format=confidence".into(),
            form(&l, &r),
            400,
            "format_not_for_mode",
        ),
        (
            "unknown parameter",
            "mode=binary&disparty=9".into(),
            form(&l, &r),
            400,
            "unknown_parameter",
        ),
        (
            "no mode",
            "levels=4".into(),
            form(&l, &r),
            400,
            "missing_parameter",
        ),
        (
            "body over the limit",
            ok.into(),
            form_bytes(vec![0u8; 4_000_000], rb.clone()),
            413,
            "body_too_large",
        ),
    ];
    for (what, q, f, status, code) in cases {
        // over the body limit the server answers 413 at the limit and, closing the connection,
        // reads the rest of the upload, so the client finishes sending and reads the answer
        let rep = try_post(&server, &q, f)
            .await
            .unwrap_or_else(|e| panic!("{what}: {e}"));
        assert_eq!(
            rep.status,
            status,
            "{what}: {}",
            String::from_utf8_lossy(&rep.body)
        );
        assert_eq!(error_code(&rep), code, "{what}");
    }
    // not multipart at all
    let rep = reqwest::Client::new()
        .post(format!("{}/depth?{ok}", server.http))
        .body("x")
        .send()
        .await
        .unwrap();
    assert_eq!(rep.status(), 400);
    let v: serde_json::Value = rep.json().await.unwrap();
    assert_eq!(v["error"]["code"], "bad_upload");
    // unknown endpoint and method
    let rep = reqwest::get(format!("{}/nope", server.http)).await.unwrap();
    assert_eq!(rep.status(), 404);
    assert_eq!(
        rep.json::<serde_json::Value>().await.unwrap()["error"]["code"],
        "not_found"
    );
    let rep = reqwest::get(format!("{}/depth", server.http))
        .await
        .unwrap();
    assert_eq!(rep.status(), 405);
    // ... and the server still answers
    let rep = post(&server, ok, form(&l, &r)).await;
    assert_eq!(rep.status, 200);
    let m = metrics(&server).await;
    assert!(
        metric(
            &m,
            "bi3d_request_failures_total",
            &[("reason", "bad_request")]
        ) >= 15.0
    );
    assert!(
        metric(
            &m,
            "bi3d_request_failures_total",
            &[("reason", "too_large")]
        ) >= 3.0
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn image_variants_and_operational_endpoints() {
    let server = Server::start(&["--execution-provider", "cpu"]);
    let (l, r) = dev_pair(TSUKUBA);
    let li = image::open(&l).unwrap();
    let ri = image::open(&r).unwrap();
    let enc = |img: image::DynamicImage, f: image::ImageFormat| {
        let mut b = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut b), f).unwrap();
        b
    };
    // 16-bit RGB, gray, RGBA and JPEG inputs are all accepted
    let variants = [
        (
            "rgb16",
            image::DynamicImage::ImageRgb16(li.to_rgb16()),
            image::DynamicImage::ImageRgb16(ri.to_rgb16()),
            image::ImageFormat::Png,
        ),
        (
            "gray",
            image::DynamicImage::ImageLuma8(li.to_luma8()),
            image::DynamicImage::ImageLuma8(ri.to_luma8()),
            image::ImageFormat::Png,
        ),
        (
            "rgba",
            image::DynamicImage::ImageRgba8(li.to_rgba8()),
            image::DynamicImage::ImageRgba8(ri.to_rgba8()),
            image::ImageFormat::Png,
        ),
        (
            "jpeg",
            image::DynamicImage::ImageRgb8(li.to_rgb8()),
            image::DynamicImage::ImageRgb8(ri.to_rgb8()),
            image::ImageFormat::Jpeg,
        ),
    ];
    let base = post(&server, "mode=binary&disparity=9&format=npy", form(&l, &r)).await;
    let (base, _, _) = read_npy(&base.body);
    for (name, a, b, f) in variants {
        let rep = post(
            &server,
            "mode=binary&disparity=9&format=npy",
            form_bytes(enc(a, f), enc(b, f)),
        )
        .await;
        assert_eq!(rep.status, 200, "{name}");
        let (v, h, w) = read_npy(&rep.body);
        assert_eq!((w, h), (384, 288), "{name}");
        if name == "rgb16" || name == "rgba" {
            // lossless conversions of the same pixels give the same answer
            assert!(max_abs_diff(&v, &base) < 1e-3, "{name}");
        }
    }
    let health = get_json(&format!("{}/healthz", server.http)).await;
    assert_eq!(health["status"], "alive");
    let ready = reqwest::get(format!("{}/readyz", server.http))
        .await
        .unwrap();
    assert_eq!(ready.status(), 200);
    let model = get_json(&format!("{}/v1/model", server.http)).await;
    assert_eq!(model["name"], "bi3d-small-synth");
    assert_eq!(model["execution_provider"], "cpu");
    assert_eq!(
        model["modes"],
        serde_json::json!(["binary", "quantized", "selective", "full"])
    );
    assert_eq!(model["pad_multiple"], 96);
    // the binary head's guided filter, as the bundle's manifest has it
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(common::model_dir().join("manifest.json")).unwrap())
            .unwrap();
    let gf = &manifest["heads"]["binary"]["guided_filter"];
    assert!(gf.is_object(), "the shipped bundle has a guided filter");
    assert_eq!(model["binary"]["guided_filter"]["radius_px"], gf["radius"]);
    assert_eq!(model["binary"]["guided_filter"]["eps"], gf["eps"]);
    assert_eq!(
        model["binary"]["guided_filter"]["subsample"],
        gf["subsample"]
    );
    assert!(model["continuous"].get("guided_filter").is_none());
    // and its rule for upscale=auto
    let up = &manifest["heads"]["binary"]["upscale"];
    assert!(up.is_object(), "the shipped bundle has an upscale rule");
    assert_eq!(model["binary"]["upscale"], *up);
    assert!(model["continuous"].get("upscale").is_none());
    // each mode's formats as the API takes them (the page builds its downloads from these)
    let names = |mode: &str| -> Vec<String> {
        model["formats"][mode]
            .as_array()
            .unwrap_or(&Vec::new())
            .iter()
            .map(|f| f["format"].as_str().unwrap().to_string())
            .collect()
    };
    assert_eq!(
        names("binary"),
        ["png", "confidence", "color", "npy", "json", "ply"]
    );
    assert_eq!(
        names("selective"),
        [
            "png",
            "labels",
            "color",
            "npy",
            "json",
            "depth",
            "depth16",
            "pfm",
            "ply",
            "uncertainty",
            "uncertainty16",
            "uncertainty_m"
        ]
    );
    for f in model["formats"]["full"].as_array().unwrap() {
        let metric =
            ["depth", "depth16", "ply", "uncertainty_m"].contains(&f["format"].as_str().unwrap());
        assert_eq!(f["metric"], metric, "{f}");
    }
    assert_eq!(
        model["formats"]["quantized"][0]["content_type"],
        "image/png"
    );
    assert_eq!(model["formats"]["quantized"][2]["extension"], "npy");
    let ramp = model["color_ramp"].as_array().unwrap();
    assert!(ramp.len() >= 2 && ramp[0]["at"] == 0.0 && ramp[ramp.len() - 1]["at"] == 1.0);
    let m = reqwest::get(format!("{}/metrics", server.http))
        .await
        .unwrap();
    assert!(m.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/plain"));
    let m = m.text().await.unwrap();
    assert!(
        metric(
            &m,
            "bi3d_requests_total",
            &[("mode", "binary"), ("transport", "http")]
        ) >= 5.0
    );
    assert!(
        metric(
            &m,
            "bi3d_request_duration_seconds_count",
            &[("mode", "binary")]
        ) >= 5.0
    );
    assert!(
        metric(
            &m,
            "bi3d_plane_latency_seconds_count",
            &[("mode", "binary")]
        ) >= 5.0
    );
    assert!(
        metric(
            &m,
            "bi3d_request_stage_duration_seconds_count",
            &[("stage", "featnet")]
        ) >= 5.0
    );
    assert_eq!(metric(&m, "bi3d_ready", &[]), 1.0);
    assert_eq!(
        metric(&m, "bi3d_model_info", &[("execution_provider", "cpu")]),
        1.0
    );
}

#[test]
fn a_gpu_provider_that_cannot_register_fails_start_up() {
    // the CPU build of ONNX Runtime has no CUDA provider: start-up must fail loudly, not fall back
    let err = start_up_error(&["--execution-provider", "cuda"]);
    assert!(err.contains("CUDA"), "{err}");
    // and a missing ONNX Runtime library is an error that says how to get one
    let err = start_up_error(&["--ort-lib", "/nonexistent/libonnxruntime.so"]);
    assert!(
        err.contains("--ort-lib /nonexistent/libonnxruntime.so: no such file"),
        "{err}"
    );
}

#[test]
fn tensorrt_flags_are_checked_and_a_warm_up_only_run_exits_cleanly() {
    // a warm-up size the TensorRT profile cannot hold is refused before any engine is built
    let err = start_up_error(&[
        "--execution-provider",
        "tensorrt",
        "--warmup",
        "2000x4000",
        "--trt-max-size",
        "1080x1920",
    ]);
    assert!(err.contains("--trt-max-size"), "{err}");
    // --exit-after-warmup (the engine-building Job): warms up, then exits 0 without serving
    let t = std::time::Instant::now();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_bi3d-server"))
        .args(["--http-addr", "127.0.0.1:0", "--grpc-addr", "off"])
        .args([
            "--warmup",
            "288x384",
            "--exit-after-warmup",
            "--drain-delay-s",
            "30",
        ])
        .arg("--model")
        .arg(model_dir())
        .env("ORT_DYLIB_PATH", ort_lib())
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{log}");
    assert!(log.contains("--exit-after-warmup"), "{log}");
    // the drain delay is for load balancers of a serving pod, not for a warm-up run
    assert!(
        t.elapsed() < std::time::Duration::from_secs(25),
        "{:?}",
        t.elapsed()
    );
}

#[test]
fn sigterm_finishes_in_flight_requests() {
    let mut server = Server::start(&[]);
    let (l, r) = dev_pair(TSUKUBA);
    let url = format!("{}/depth?mode=quantized&levels=16&format=json", server.http);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let req = rt.spawn(async move {
        reqwest::Client::new()
            .post(url)
            .multipart(form(&l, &r))
            .send()
            .await
            .map(|r| r.status().as_u16())
    });
    std::thread::sleep(std::time::Duration::from_millis(150));
    server.terminate();
    let status = rt
        .block_on(req)
        .unwrap()
        .expect("the in-flight request completes");
    assert_eq!(status, 200);
    let exit = server.child.wait().unwrap();
    assert!(
        exit.success(),
        "clean exit after SIGTERM: {exit:?}\n{}",
        server.log()
    );
}

/// Every response carries `x-request-id` (the client's, or a new one), on HTTP and gRPC, and the
/// request's log lines carry it; an error is logged once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_response_has_a_request_id_and_its_log_lines_carry_it() {
    let server = Server::start(&[]);
    let (l, r) = dev_pair("middlebury2001_tsukuba");
    let client = reqwest::Client::new();
    let send = |query: &'static str, id: Option<&'static str>| {
        let mut req = client
            .post(format!("{}/depth?{query}", server.http))
            .multipart(form(&l, &r));
        if let Some(id) = id {
            req = req.header("x-request-id", id);
        }
        req.send()
    };
    let id_of = |r: &reqwest::Response| {
        r.headers()
            .get("x-request-id")
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string()
    };
    let ok = send("mode=binary&disparity=30", Some("client-id-42"))
        .await
        .unwrap();
    assert_eq!(ok.status(), 200);
    assert_eq!(id_of(&ok), "client-id-42");
    let bad = send("mode=binary&disparity=900", Some("bad-request-7"))
        .await
        .unwrap();
    assert_eq!(bad.status(), 400);
    assert_eq!(id_of(&bad), "bad-request-7");
    let fresh = send("mode=binary&disparity=30", None).await.unwrap();
    let generated = id_of(&fresh);
    assert_eq!(generated.len(), 36, "a UUID: {generated:?}");
    let health = client
        .get(format!("{}/healthz", server.http))
        .send()
        .await
        .unwrap();
    assert_eq!(id_of(&health).len(), 36);

    // gRPC: the id in the response metadata, for an answer and for an error
    let mut c = bi3d_server::grpc::DepthClient::connect(server.grpc.clone())
        .await
        .unwrap();
    let png = |p: &Path| {
        Some(bi3d_api::proto::Image {
            data: Some(bi3d_api::proto::image::Data::Encoded(
                std::fs::read(p).unwrap(),
            )),
        })
    };
    let request = |disparity: f64, id: &str| {
        let mut req = tonic::Request::new(bi3d_api::proto::EstimateRequest {
            left: png(&l),
            right: png(&r),
            params: Some(bi3d_api::proto::DepthParams {
                mode: bi3d_api::proto::Mode::Binary as i32,
                disparity: Some(disparity),
                ..Default::default()
            }),
        });
        req.metadata_mut()
            .insert("x-request-id", id.parse().unwrap());
        req
    };
    let answer = c.estimate(request(30.0, "grpc-id-9")).await.unwrap();
    assert_eq!(
        answer
            .metadata()
            .get("x-request-id")
            .unwrap()
            .to_str()
            .unwrap(),
        "grpc-id-9"
    );
    let e = c.estimate(request(900.0, "grpc-bad-3")).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert_eq!(
        e.metadata().get("x-request-id").unwrap().to_str().unwrap(),
        "grpc-bad-3"
    );

    // the log: each request's outcome on a line with its id, an error once
    let log = server.log();
    let lines = |id: &str| -> Vec<&str> { log.lines().filter(|l| l.contains(id)).collect() };
    for (id, what) in [
        ("client-id-42", "answered"),
        ("bad-request-7", "request refused"),
        (generated.as_str(), "answered"),
        ("grpc-id-9", "answered"),
        ("grpc-bad-3", "request refused"),
    ] {
        let found = lines(id);
        assert_eq!(
            found.iter().filter(|l| l.contains(what)).count(),
            1,
            "{id}: one {what:?} line expected in\n{log}"
        );
    }
    assert!(lines("bad-request-7")
        .iter()
        .any(|l| l.contains("disparity")));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_and_its_samples_are_served_under_a_strict_policy() {
    let server = Server::start(&["--execution-provider", "cpu"]);
    let get = |path: &str| reqwest::get(format!("{}{path}", server.http));
    let content_type = |r: &reqwest::Response| {
        r.headers()[reqwest::header::CONTENT_TYPE]
            .to_str()
            .unwrap()
            .to_string()
    };
    let page = get("/").await.unwrap();
    assert_eq!(page.status(), 200);
    assert!(content_type(&page).starts_with("text/html"));
    let csp = page.headers()["content-security-policy"].to_str().unwrap();
    for directive in [
        "default-src 'none'",
        "script-src 'self'",
        "style-src 'self'",
        "connect-src 'self'",
        "img-src 'self' blob:",
        "frame-ancestors 'none'",
    ] {
        assert!(csp.contains(directive), "{directive} not in {csp}");
    }
    assert_eq!(page.headers()["x-content-type-options"], "nosniff");
    let html = page.text().await.unwrap();
    // every asset the page names is served, with its type and the same policy
    for (path, ty) in [
        ("/ui/app.js", "text/javascript"),
        ("/ui/app.css", "text/css"),
        ("/ui/icon.svg", "image/svg+xml"),
    ] {
        assert!(html.contains(path), "{path}");
        let r = get(path).await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
        assert!(content_type(&r).starts_with(ty), "{path}");
        assert!(r.headers().contains_key("content-security-policy"));
    }
    // the bundled sample pairs: listed with their size, served byte for byte
    let list: serde_json::Value = get("/ui/samples").await.unwrap().json().await.unwrap();
    let samples = list["samples"].as_array().unwrap();
    assert_eq!(samples.len(), 3, "{list}");
    let s = samples.iter().find(|s| s["name"] == TSUKUBA).unwrap();
    assert_eq!(
        (s["width"].as_u64(), s["height"].as_u64()),
        (Some(384), Some(288))
    );
    let (l, r) = dev_pair(TSUKUBA);
    for (url, file) in [(&s["left"], &l), (&s["right"], &r)] {
        let rep = get(url.as_str().unwrap()).await.unwrap();
        assert_eq!(content_type(&rep), "image/png");
        assert_eq!(
            rep.bytes().await.unwrap().as_ref(),
            std::fs::read(file).unwrap()
        );
    }
    // what is not there is a JSON 404 that says what is
    for bad in [
        "/ui/samples/nope/left.png",
        "/ui/samples/middlebury2001_tsukuba/disp.npy",
        "/ui/nothing",
    ] {
        let rep = get(bad).await.unwrap();
        assert_eq!(rep.status(), 404, "{bad}");
        let v: serde_json::Value = rep.json().await.unwrap();
        assert_eq!(v["error"]["code"], "not_found", "{bad}");
        assert!(!v["error"]["message"].as_str().unwrap().is_empty());
    }
    let rep = reqwest::Client::new()
        .post(format!("{}/", server.http))
        .send()
        .await
        .unwrap();
    assert_eq!(rep.status(), 405);
    // colour pictures of disparity say which disparities the ends of their ramp are (the page's
    // legend reads it)
    let rep = post(
        &server,
        "mode=selective&min=3&max=21&format=color",
        form(&l, &r),
    )
    .await;
    assert_eq!(rep.status, 200);
    assert_eq!(header(&rep, "x-bi3d-color-range"), "3.00,21.00");
    let rep = post(&server, "mode=full&format=color", form(&l, &r)).await;
    let ends: Vec<f32> = header(&rep, "x-bi3d-color-range")
        .split(',')
        .map(|v| v.parse().unwrap())
        .collect();
    assert!(
        ends.len() == 2 && 0.0 <= ends[0] && ends[0] < ends[1] && ends[1] <= 192.0,
        "{ends:?}"
    );
    let rep = post(
        &server,
        "mode=binary&disparity=9&format=color",
        form(&l, &r),
    )
    .await;
    assert_eq!(rep.status, 200);
    assert!(rep.headers.get("x-bi3d-color-range").is_none());
}
