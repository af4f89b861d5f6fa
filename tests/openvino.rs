//! The OpenVINO execution provider end to end: the real server on loopback on the
//! `onnxruntime-openvino` library (`make ort-openvino`), against the same binary on ONNX Runtime's
//! CPU provider in f32 (the path every parity test runs). bf16 is the fast path on AMX CPUs; this
//! is its accuracy guard.

mod common;

use std::path::PathBuf;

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
    // (pair, fences in px): the median ground-truth plane and one either side
    let pairs = [
        ("middlebury2001_tsukuba", [6, 9, 12]),
        ("middlebury2001_venus", [6, 9, 15]),
        ("flyingthings3d_TRAIN_A_0000_0006", [12, 27, 60]),
    ];
    let (mut agree, mut total) = (0usize, 0usize);
    for (pair, fences) in pairs {
        let (l, r) = dev_pair(pair);
        for d in fences {
            let q = format!("mode=binary&disparity={d}");
            let a = depth_npy(&f32_server, &q, &l, &r).await;
            let b = depth_npy(&bf16, &q, &l, &r).await;
            assert_eq!(a.len(), b.len());
            let same = a
                .iter()
                .zip(&b)
                .filter(|(x, y)| (**x >= 0.5) == (**y >= 0.5))
                .count();
            println!(
                "{pair} binary {d} px: decisions agree on {:.3} %",
                100.0 * same as f64 / a.len() as f64
            );
            agree += same;
            total += a.len();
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
}
