//! Depth with error bars (issue 36): every continuous answer's σ, bounds that mark uncertain pixels
//! invalid, metres through the calibration, binary's undecided label, over HTTP and gRPC, against the
//! reference pipeline.

mod common;

use std::path::Path;

use common::*;

const TSUKUBA: &str = "middlebury2001_tsukuba";
const VENUS: &str = "middlebury2001_venus";
const FLYINGTHINGS: &str = "flyingthings3d_TRAIN_A_0000_0006";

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
}

async fn post(server: &Server, query: &str, l: &Path, r: &Path) -> Reply {
    let rep = reqwest::Client::new()
        .post(format!("{}/depth?{query}", server.http))
        .multipart(upload_form(l, r))
        .send()
        .await
        .unwrap();
    Reply {
        status: rep.status().as_u16(),
        headers: rep.headers().clone(),
        body: rep.bytes().await.unwrap().to_vec(),
    }
}

/// D1 (%) of the pixels with a finite disparity and ground truth.
fn d1(pred: &[f32], gt: &[f32]) -> (f64, usize) {
    let (mut n, mut bad) = (0usize, 0usize);
    for (&p, &g) in pred.iter().zip(gt) {
        if p.is_finite() && g.is_finite() {
            n += 1;
            let e = (p - g).abs();
            bad += usize::from(e > 3.0 && e > 0.05 * g);
        }
    }
    (100.0 * bad as f64 / n.max(1) as f64, n)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigma_is_finite_where_depth_is_and_bounds_keep_the_certain_pixels() {
    let server = Server::start(&[]);
    for pair in [VENUS, FLYINGTHINGS] {
        let (l, r) = dev_pair(pair);
        let (gt, _, _) = dev_gt(pair);
        let disp = depth_npy(&server, "mode=full", &l, &r).await;
        let rep = post(&server, "mode=full&format=uncertainty", &l, &r).await;
        assert_eq!(rep.status, 200);
        assert_eq!(rep.header("content-type"), "application/x-npy");
        let (sigma, _, _) = read_npy(&rep.body);
        assert_eq!(sigma.len(), disp.len());
        assert!(
            sigma
                .iter()
                .zip(&disp)
                .all(|(s, d)| !d.is_finite() || (s.is_finite() && *s > 0.0)),
            "{pair}: σ is finite and positive wherever full depth has a disparity"
        );
        let (d1_all, n_all) = d1(&disp, &gt);
        let mut sorted: Vec<f32> = sigma.iter().copied().filter(|s| s.is_finite()).collect();
        sorted.sort_by(f32::total_cmp);
        let bound = sorted[sorted.len() / 2];
        for q in [
            format!("max_uncertainty_px={bound}"),
            "keep=0.75".to_string(),
        ] {
            let rep = post(&server, &format!("mode=full&format=npy&{q}"), &l, &r).await;
            assert_eq!(rep.status, 200, "{q}");
            let (kept, _, _) = read_npy(&rep.body);
            let valid = disp.iter().filter(|d| d.is_finite()).count();
            let n_kept = kept.iter().filter(|d| d.is_finite()).count();
            let density: f64 = rep.header("x-bi3d-density").parse().unwrap();
            assert!(
                (density - n_kept as f64 / valid as f64).abs() < 1e-3,
                "{pair} {q}: the stated density {density} is the pixels kept"
            );
            // only pixels with σ within the bound stay, and they are the answer's own
            let bound_px: f32 = rep.header("x-bi3d-uncertainty-bound-px").parse().unwrap();
            for ((k, d), s) in kept.iter().zip(&disp).zip(&sigma) {
                if k.is_finite() {
                    assert!(
                        *s <= bound_px + 1e-6 && k == d,
                        "{pair} {q}: kept a pixel of σ {s}"
                    );
                }
            }
            let (d1_kept, _) = d1(&kept, &gt);
            println!("{pair} {q}: density {density:.3}, D1 kept {d1_kept:.2} % against {d1_all:.2} % of all {n_all}");
            assert!(
                d1_kept < d1_all,
                "{pair} {q}: σ orders nothing (D1 {d1_kept} vs {d1_all})"
            );
        }
        if pair == VENUS {
            let rep = post(&server, "mode=full&format=npy&keep=0.75", &l, &r).await;
            assert!((rep.header("x-bi3d-density").parse::<f64>().unwrap() - 0.75).abs() < 1e-3);
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metres_and_pixels_agree_and_every_format_marks_invalid_pixels() {
    let server = Server::start(&[]);
    let (l, r) = dev_pair(TSUKUBA);
    let cal = "focal_px=615&baseline_m=0.16";
    let disp = depth_npy(&server, "mode=full", &l, &r).await;
    let sigma = read_npy(
        &post(&server, "mode=full&format=uncertainty", &l, &r)
            .await
            .body,
    )
    .0;
    let rep = post(
        &server,
        &format!("mode=full&format=uncertainty_m&{cal}"),
        &l,
        &r,
    )
    .await;
    assert_eq!(rep.status, 200);
    let metres = read_npy(&rep.body).0;
    // σ_Z = σ_d · f·B / d²
    for ((m, s), d) in metres.iter().zip(&sigma).zip(&disp) {
        let want = s * 615.0 * 0.16 / (d * d);
        assert!(
            (m - want).abs() <= 1e-4 * want.abs().max(1e-3),
            "{m} vs {want}"
        );
    }
    // a bound in metres keeps exactly the pixels whose σ_Z is within it
    let mut sorted: Vec<f32> = metres.iter().copied().filter(|m| m.is_finite()).collect();
    sorted.sort_by(f32::total_cmp);
    let bound = sorted[sorted.len() * 2 / 3];
    let rep = post(
        &server,
        &format!("mode=full&format=npy&max_uncertainty_m={bound}&{cal}"),
        &l,
        &r,
    )
    .await;
    let kept = read_npy(&rep.body).0;
    for (k, m) in kept.iter().zip(&metres) {
        assert_eq!(
            k.is_finite(),
            *m <= bound,
            "σ_Z {m} against the bound {bound}"
        );
    }
    // the invalid pixels in the other formats: 0 in KITTI 16-bit disparity and depth16, absent from PLY
    let q = format!("mode=full&keep=0.5&{cal}");
    let png = post(&server, &format!("{q}&format=png"), &l, &r).await;
    let img = image::load_from_memory(&png.body).unwrap().to_luma16();
    let zeros = img.as_raw().iter().filter(|&&v| v == 0).count() as f64 / img.as_raw().len() as f64;
    assert!(
        (zeros - 0.5).abs() < 0.01,
        "{zeros} of the KITTI disparity is 0"
    );
    let d16 = post(&server, &format!("{q}&format=depth16"), &l, &r).await;
    let img = image::load_from_memory(&d16.body).unwrap().to_luma16();
    let zeros16 =
        img.as_raw().iter().filter(|&&v| v == 0).count() as f64 / img.as_raw().len() as f64;
    assert!(zeros16 >= zeros - 1e-9, "{zeros16}");
    let all = post(&server, &format!("mode=full&format=ply&{cal}"), &l, &r).await;
    let half = post(&server, &format!("{q}&format=ply"), &l, &r).await;
    let count = |b: &[u8]| -> usize {
        let text = String::from_utf8_lossy(&b[..b.len().min(400)]).to_string();
        text.lines()
            .find_map(|l| l.strip_prefix("element vertex "))
            .unwrap()
            .trim()
            .parse()
            .unwrap()
    };
    let (n_all, n_half) = (count(&all.body), count(&half.body));
    assert!(
        (n_half as f64 / n_all as f64 - 0.5).abs() < 0.01,
        "{n_half} of {n_all} points"
    );
    // selective: σ only inside the range; quantized: bounded levels are 255
    let sel = read_npy(
        &post(
            &server,
            "mode=selective&min=6&max=18&format=uncertainty",
            &l,
            &r,
        )
        .await
        .body,
    )
    .0;
    let seld = depth_npy(&server, "mode=selective&min=6&max=18", &l, &r).await;
    assert!(sel
        .iter()
        .zip(&seld)
        .all(|(s, d)| s.is_finite() == d.is_finite()));
    let lv = post(&server, "mode=quantized&levels=8&keep=0.6", &l, &r).await;
    assert_eq!(lv.status, 200);
    let levels = image::load_from_memory(&lv.body).unwrap().to_luma8();
    let invalid =
        levels.as_raw().iter().filter(|&&v| v == 255).count() as f64 / levels.as_raw().len() as f64;
    assert!(
        (invalid - 0.4).abs() < 0.02,
        "{invalid} of the levels invalid"
    );
    // the JSON summary gives σ's quantiles and the density
    let json: serde_json::Value = serde_json::from_slice(
        &post(&server, "mode=full&format=json&keep=0.8", &l, &r)
            .await
            .body,
    )
    .unwrap();
    let u = &json["uncertainty"];
    assert!(u["p10_px"].as_f64().unwrap() <= u["p50_px"].as_f64().unwrap());
    assert!(u["p50_px"].as_f64().unwrap() <= u["p90_px"].as_f64().unwrap());
    assert!((u["density"].as_f64().unwrap() - 0.8).abs() < 1e-3);
    assert_eq!(u["calibrated"], true);
    // bad bounds are 400 with the reason
    for q in [
        "mode=full&keep=0",
        "mode=full&max_uncertainty_px=-1",
        "mode=full&keep=0.5&max_uncertainty_px=2",
        "mode=full&max_uncertainty_m=0.5",
        "mode=binary&disparity=9&keep=0.5",
        "mode=binary&disparity=9&min_confidence=0.4",
    ] {
        let rep = post(&server, q, &l, &r).await;
        assert_eq!(rep.status, 400, "{q}");
        assert!(
            String::from_utf8_lossy(&rep.body).contains("message"),
            "{q}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn binary_marks_undecided_pixels_as_a_third_label() {
    let server = Server::start(&[]);
    let (l, r) = dev_pair(VENUS);
    let conf = depth_npy(&server, "mode=binary&disparity=12", &l, &r).await;
    let rep = post(
        &server,
        "mode=binary&disparity=12&min_confidence=0.9",
        &l,
        &r,
    )
    .await;
    assert_eq!(rep.status, 200);
    let mask = image::load_from_memory(&rep.body).unwrap().to_luma8();
    for (m, c) in mask.as_raw().iter().zip(&conf) {
        let want = if c.max(1.0 - c) < 0.9 {
            128
        } else if *c >= 0.5 {
            255
        } else {
            0
        };
        assert_eq!(*m, want, "confidence {c}");
    }
    let undecided =
        conf.iter().filter(|c| c.max(1.0 - *c) < 0.9).count() as f64 / conf.len() as f64;
    let said: f64 = rep.header("x-bi3d-undecided-fraction").parse().unwrap();
    assert!(
        (said - undecided).abs() < 1e-3 && undecided > 0.0,
        "{said} vs {undecided}"
    );
}

/// σ as the reference pipeline computes it, for each head (the learned one's through the sigmoid in
/// float32: within float rounding).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigma_matches_the_python_reference() {
    let server = Server::start(&[]);
    let (l, r) = dev_pair(VENUS);
    for (q, args) in [
        ("mode=full", &["--mode", "full"][..]),
        (
            "mode=full&head=regnet",
            &["--mode", "full", "--head", "regnet"][..],
        ),
        (
            "mode=quantized&levels=8",
            &["--mode", "quantized", "--levels", "8"][..],
        ),
        (
            "mode=selective&min=6&max=30",
            &["--mode", "selective", "--min", "6", "--max", "30"][..],
        ),
    ] {
        let ours = read_npy(
            &post(&server, &format!("{q}&format=uncertainty"), &l, &r)
                .await
                .body,
        )
        .0;
        let out = std::env::temp_dir().join(format!("bi3d-sigma-{}.npy", std::process::id()));
        let mut a: Vec<&str> = args.to_vec();
        let o = out.display().to_string();
        a.extend(["--uncertainty", &o]);
        python_infer(&l, &r, &a);
        let reference = read_npy(&std::fs::read(&out).unwrap()).0;
        let _ = std::fs::remove_file(&out);
        let d = max_abs_diff(&ours, &reference);
        println!("{q}: max |server - reference| σ = {d:e}");
        assert!(d <= 1e-3, "{q}: σ differs by {d}");
    }
}
