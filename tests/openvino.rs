//! The precisions other than f32 end to end, against the same binary on ONNX Runtime's CPU provider
//! in f32 (the path every parity test runs): bf16 on the OpenVINO execution provider (the real
//! server on loopback on the `onnxruntime-openvino` library, `make ort-openvino`), the fast path on
//! AMX CPUs; and the bundle's int8 SegNet and FeatNet (`--inference-precision int8`) on the CPU provider and on
//! OpenVINO. These are their accuracy guards.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;

fn openvino_lib() -> PathBuf {
    let p = std::env::var_os("BI3D_TEST_ORT_OPENVINO")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join(".cache/onnxruntime-openvino/libonnxruntime.so.1.24.1"));
    assert!(
        p.exists(),
        "the onnxruntime-openvino library is missing ({}): run `make ort-openvino`",
        p.display()
    );
    p
}

fn openvino_server(precision: &str) -> Server {
    let lib = openvino_lib();
    let lib = lib.to_str().unwrap();
    Server::start(&[
        "--execution-provider",
        "openvino",
        "--inference-precision",
        precision,
        "--ort-lib",
        lib,
    ])
}

/// (dev pair, fences in px): the median ground-truth plane and one either side.
const DEV_FENCES: [(&str, [u32; 3]); 3] = [
    ("middlebury2001_tsukuba", [6, 9, 12]),
    ("middlebury2001_venus", [6, 9, 15]),
    ("flyingthings3d_TRAIN_A_0000_0006", [12, 27, 60]),
];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bf16_agrees_with_f32_on_the_dev_pairs() {
    let f32_server = Server::start(&[]);
    let bf16 = openvino_server("bf16");
    let model = get_json(&format!("{}/v1/model", bf16.http)).await;
    assert_eq!(model["execution_provider"], "openvino");
    assert_eq!(model["inference_precision"], "bf16");
    assert_eq!(model["onnxruntime"], "1.24.1");
    let m = metrics(&bf16).await;
    assert_eq!(
        metric(
            &m,
            "bi3d_model_info",
            &[("execution_provider", "openvino"), ("precision", "bf16")]
        ),
        1.0
    );
    let (mut agree, mut total) = (0usize, 0usize);
    for (pair, fences) in DEV_FENCES {
        let (l, r) = dev_pair(pair);
        for d in fences {
            let (same, n) = binary_agreement(&f32_server, &bf16, &l, &r, &[d]).await;
            println!(
                "{pair} binary {d} px: decisions agree on {:.3} %",
                100.0 * same as f64 / n as f64
            );
            agree += same;
            total += n;
        }
        if pair.starts_with("middlebury") {
            let a = depth_npy(&f32_server, "mode=full", &l, &r).await;
            let b = depth_npy(&bf16, "mode=full", &l, &r).await;
            let mean = mean_abs_diff(&a, &b);
            println!("{pair} full: mean |bf16 - f32| = {mean:.4} px");
            assert!(
                mean <= 0.1,
                "{pair}: full-mode disparity differs by {mean} px on average"
            );
        }
    }
    let share = agree as f64 / total as f64;
    assert!(
        share >= 0.995,
        "bf16 binary decisions agree with f32 on {share} of the pixels"
    );
}

#[test]
fn openvino_where_it_cannot_register_fails_start_up() {
    // ONNX Runtime's CPU build has no OpenVINO provider: start-up must fail and say so
    let lib = ort_lib();
    let err = start_up_error(&[
        "--execution-provider",
        "openvino",
        "--ort-lib",
        lib.to_str().unwrap(),
    ]);
    assert!(err.contains("OpenVINO"), "{err}");
    // bf16 on a provider that computes in f32 is refused, not silently ignored
    let err = start_up_error(&["--inference-precision", "bf16"]);
    assert!(err.contains("needs --execution-provider openvino"), "{err}");
    // and int8 where the provider cannot run the int8 graphs
    let err = start_up_error(&[
        "--inference-precision",
        "int8",
        "--execution-provider",
        "cuda",
    ]);
    assert!(err.contains("openvino or cpu"), "{err}");
}

/// Share of pixels on the same side of each fence in two servers' binary answers.
async fn binary_agreement(
    a: &Server,
    b: &Server,
    l: &Path,
    r: &Path,
    fences: &[u32],
) -> (usize, usize) {
    let (mut agree, mut total) = (0, 0);
    for d in fences {
        let q = format!("mode=binary&disparity={d}");
        let x = depth_npy(a, &q, l, r).await;
        let y = depth_npy(b, &q, l, r).await;
        assert_eq!(x.len(), y.len());
        agree += x
            .iter()
            .zip(&y)
            .filter(|(p, q)| (**p >= 0.5) == (**q >= 0.5))
            .count();
        total += x.len();
    }
    (agree, total)
}

/// Held-out generated scenes (seeds the training never used) at 288x384, written by the model
/// package's generator into a fresh folder: `(folder, scene folders)`.
fn held_out_scenes(count: usize) -> (PathBuf, Vec<PathBuf>) {
    let python = model_python();
    let out = std::env::temp_dir().join(format!("bi3d-held-out-{}", std::process::id()));
    let status = Command::new(&python)
        .current_dir(repo().join("model"))
        .args([
            "-m",
            "bi3d_model",
            "synth",
            "--held-out",
            "--height",
            "288",
            "--width",
            "384",
        ])
        .args(["--count", &count.to_string(), "--out"])
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .status()
        .expect("running the model package's scene generator");
    assert!(status.success(), "bi3d_model synth failed");
    let mut scenes: Vec<PathBuf> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    scenes.sort();
    (out, scenes)
}

/// The accuracy guard of int8 planes (SegNet and FeatNet): on the dev pairs and held-out generated
/// scenes, >= 99.5 % of binary decisions agree with f32, and full-mode EPE moves by <= 0.1 px on
/// every pair; the bundle says how its int8 graphs were calibrated, and `/v1/model` why the server
/// runs int8 and which graphs.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn int8_planes_agree_with_f32_on_the_dev_pairs_and_held_out_scenes() {
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(model_dir().join("manifest.json")).unwrap())
            .unwrap();
    let int8 = &manifest["precisions"]["int8"];
    for g in ["segnet", "featnet"] {
        assert!(
            int8["graphs"][g].is_string(),
            "the shipped bundle has no int8 {g}"
        );
    }
    let data = int8["calibration"]["data"].as_str().unwrap();
    assert!(
        data.contains("generated scenes only"),
        "calibration data: {data}"
    );
    let f32_server = Server::start(&[]);
    let int8_server = Server::start(&["--inference-precision", "int8"]);
    let model = get_json(&format!("{}/v1/model", int8_server.http)).await;
    assert_eq!(model["inference_precision"], "int8");
    let rule = model["inference_precision_rule"].as_str().unwrap();
    assert!(
        rule.contains("int8") && rule.contains("featnet") && rule.contains("segnet"),
        "{model}"
    );
    let m = metrics(&int8_server).await;
    assert_eq!(metric(&m, "bi3d_model_info", &[("precision", "int8")]), 1.0);
    // auto on this provider stays f32, and says why
    let auto = get_json(&format!("{}/v1/model", f32_server.http)).await;
    assert_eq!(auto["inference_precision"], "f32");
    assert!(
        auto["inference_precision_rule"]
            .as_str()
            .unwrap()
            .starts_with("auto"),
        "{auto}"
    );

    let (held_dir, held) = held_out_scenes(4);
    let mut pairs: Vec<(String, PathBuf)> = [
        "middlebury2001_tsukuba",
        "middlebury2001_venus",
        "flyingthings3d_TRAIN_A_0000_0006",
    ]
    .iter()
    .map(|p| (p.to_string(), repo().join("tests/data").join(p)))
    .collect();
    pairs.extend(held.iter().map(|d| {
        (
            d.file_name().unwrap().to_string_lossy().into_owned(),
            d.clone(),
        )
    }));
    let fences: Vec<u32> = (0..=192).step_by(24).collect();
    let (mut agree, mut total, mut dev_change, mut held_change) = (0, 0, 0.0, 0.0);
    for (name, dir) in &pairs {
        let (l, r) = (dir.join("left.png"), dir.join("right.png"));
        let (a, t) = binary_agreement(&f32_server, &int8_server, &l, &r, &fences).await;
        println!(
            "{name}: binary decisions at {} fences agree on {:.3} %",
            fences.len(),
            100.0 * a as f64 / t as f64
        );
        agree += a;
        total += t;
        let gt = read_npy(&std::fs::read(dir.join("disp.npy")).unwrap()).0;
        let (e0, _) = epe_d1(
            &depth_npy(&f32_server, "mode=full", &l, &r).await,
            &gt,
            192.0,
        );
        let (e1, _) = epe_d1(
            &depth_npy(&int8_server, "mode=full", &l, &r).await,
            &gt,
            192.0,
        );
        println!("{name}: full-mode EPE f32 {e0:.3} px, int8 {e1:.3} px");
        // where two planes' costs nearly tie the aggregated head's winning plane flips either way:
        // a pair's EPE moves by a few hundredths of a pixel, its set's mean by less
        let (set, n) = if held.contains(dir) {
            (&mut held_change, held.len())
        } else {
            (&mut dev_change, pairs.len() - held.len())
        };
        *set += (e1 - e0) / n as f64;
        assert!(
            (e1 - e0).abs() <= 0.1,
            "{name}: int8 moves full-mode EPE by {:.3} px",
            e1 - e0
        );
        assert!(
            a as f64 >= 0.99 * t as f64,
            "{name}: int8 binary decisions agree with f32 on {a} of {t} pixels"
        );
    }
    println!("dev pairs: int8 moves their full-mode EPE by {dev_change:+.3} px; held-out scenes: {held_change:+.3} px");
    for (set, change) in [
        ("the dev pairs'", dev_change),
        ("the held-out scenes'", held_change),
    ] {
        assert!(
            change.abs() <= 0.1,
            "int8 moves {set} full-mode EPE by {change:.3} px"
        );
    }
    let share = agree as f64 / total as f64;
    assert!(
        share >= 0.995,
        "int8 binary decisions agree with f32 on {share} of the pixels"
    );
    std::fs::remove_dir_all(held_dir).ok();
}

/// The same int8 graph on OpenVINO (its low-precision transformations run the QDQ convolutions in
/// int8): it starts, says so, and its binary decisions agree with f32.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn int8_on_openvino_agrees_with_f32() {
    let f32_server = Server::start(&[]);
    let int8 = openvino_server("int8");
    let model = get_json(&format!("{}/v1/model", int8.http)).await;
    assert_eq!(model["execution_provider"], "openvino");
    assert_eq!(model["inference_precision"], "int8");
    let (mut agree, mut total) = (0, 0);
    for (pair, fences) in DEV_FENCES {
        let (l, r) = dev_pair(pair);
        let (a, t) = binary_agreement(&f32_server, &int8, &l, &r, &fences).await;
        println!(
            "{pair}: OpenVINO int8 binary decisions agree on {:.3} %",
            100.0 * a as f64 / t as f64
        );
        agree += a;
        total += t;
    }
    let share = agree as f64 / total as f64;
    assert!(
        share >= 0.995,
        "OpenVINO int8 binary decisions agree with f32 on {share} of the pixels"
    );
}
