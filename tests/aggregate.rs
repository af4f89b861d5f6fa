//! The aggregated head (`head=sgm`): the server's implementation against the reference
//! (`bi3d_model.aggregate`), on the same plane confidences and end to end.

mod common;

use std::process::Command;

use common::*;

const TSUKUBA: &str = "middlebury2001_tsukuba";

/// On the same confidences (the reference pipeline's, saved by `plane-cache`) the two implementations
/// agree to the bit: the costs, the aggregation and the winner are integer arithmetic, the sub-bin
/// offset the same float32 operations in the same order.
#[test]
fn the_server_and_the_reference_aggregate_the_same_confidences_identically() {
    let dir = std::env::temp_dir().join(format!("bi3d-agg-{}", std::process::id()));
    let cache = dir.join("cache");
    let pair_dir = dir.join("pairs");
    std::fs::create_dir_all(&pair_dir).unwrap();
    // one dev pair as its own pair folder
    let src = repo().join("tests/data").join(TSUKUBA);
    std::os::unix::fs::symlink(&src, pair_dir.join(TSUKUBA)).unwrap();
    let status = Command::new(model_python())
        .current_dir(repo().join("model"))
        .args([
            "-m",
            "bi3d_model",
            "plane-cache",
            "--threads",
            "2",
            "--bundle",
        ])
        .arg(model_dir())
        .arg("--pairs")
        .arg(&pair_dir)
        .arg("--out")
        .arg(&cache)
        .status()
        .unwrap();
    assert!(status.success(), "plane-cache failed");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(model_dir().join("manifest.json")).unwrap()).unwrap();
    let params = manifest["heads"]["aggregated"].clone();
    assert!(params.is_object(), "the bundle has an aggregated head");
    // the bundle's parameters, and a set that exercises both checks and the 8 paths
    let mut checked = params.clone();
    checked["paths"] = 8.into();
    checked["uniqueness"] = 10.into();
    checked["lr_max_diff"] = 2.0.into();
    let mut background = checked.clone();
    background["fill"] = "background".into();
    for (name, p) in [
        ("bundle", params),
        ("checked", checked),
        ("background", background),
    ] {
        let grid = dir.join(format!("{name}.json"));
        std::fs::write(&grid, serde_json::to_vec(&vec![p.clone()]).unwrap()).unwrap();
        let out = dir.join(format!("rust-{name}"));
        let status = Command::new(env!("CARGO_BIN_EXE_bi3d-aggregate"))
            .arg("--scenes")
            .arg(&cache)
            .arg("--grid")
            .arg(&grid)
            .arg("--out")
            .arg(&out)
            .status()
            .unwrap();
        assert!(status.success());
        let reference = dir.join(format!("py-{name}.npy"));
        let script = format!(
            "import json, numpy as np\n\
             from bi3d_model.aggregate import SgmParams, sgm\n\
             d = {cache:?} + '/{TSUKUBA}'\n\
             planes = json.load(open({cache:?} + '/planes.json'))\n\
             p = SgmParams.from_manifest(json.loads({p:?}))\n\
             r = sgm(np.load(d + '/conf.npy'), planes, 192, np.load(d + '/left.npy'), p)\n\
             print(int(r.invalid.sum()))\n\
             np.save({reference:?}, r.disparity)\n",
            cache = cache.display().to_string(),
            p = p.to_string(),
            reference = reference.display().to_string(),
        );
        let py = Command::new(model_python())
            .current_dir(repo().join("model"))
            .args(["-c", &script])
            .output()
            .unwrap();
        assert!(
            py.status.success(),
            "{}",
            String::from_utf8_lossy(&py.stderr)
        );
        let invalid: usize = String::from_utf8_lossy(&py.stdout).trim().parse().unwrap();
        let ours = read_npy(&std::fs::read(out.join(format!("{TSUKUBA}.npy"))).unwrap()).0;
        let theirs = read_npy(&std::fs::read(&reference).unwrap()).0;
        let d = max_abs_diff(&ours, &theirs);
        println!("{name}: max |server - reference| = {d:e} ({invalid} pixels failed a check)");
        // the fill's area under the curve is a sum whose order numpy chooses: within float rounding
        assert!(d <= 1e-3, "{name}: the implementations differ by {d}");
        if name != "bundle" {
            assert!(invalid > 0, "{name}: the checks marked nothing");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// End to end the confidences come from two runs of ONNX Runtime (the server batches, the reference
/// does not), which may differ in the last bits; the aggregation is discrete, so a pixel whose two
/// best bins tie within a cost unit could take the other one; the server's SegRefine kernel adds its
/// own last bits (its sums in another order than the graph's, within 1e-5). Measured on venus:
/// every pixel of full, selective and quantized within 1e-3 px on an AVX-512 EPYC, 99.899 % of full
/// mode's on an AVX2 one (with `--segrefine graph` every pixel there too); the bound leaves room for
/// such ties (0.2 % of pixels), and the mean difference stays bounded.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_served_aggregated_head_matches_the_reference_pipeline() {
    let server = Server::start(&[]);
    let (l, r) = dev_pair("middlebury2001_venus");
    for (q, args) in [
        ("mode=full", &["--mode", "full"][..]),
        (
            "mode=selective&min=6&max=30",
            &["--mode", "selective", "--min", "6", "--max", "30"][..],
        ),
        (
            "mode=quantized&levels=8&head=sgm",
            &["--mode", "quantized", "--levels", "8", "--head", "sgm"][..],
        ),
    ] {
        let ours = depth_npy(&server, q, &l, &r).await;
        let reference = python_infer(&l, &r, args);
        assert_eq!(ours.len(), reference.len());
        let diffs: Vec<f32> = ours
            .iter()
            .zip(&reference)
            .map(|(a, b)| match (a.is_nan(), b.is_nan()) {
                (true, true) => 0.0,
                (false, false) => (a - b).abs(),
                _ => f32::INFINITY,
            })
            .collect();
        let same = diffs.iter().filter(|&&d| d <= 1e-3).count() as f64 / diffs.len() as f64;
        let finite: Vec<f32> = diffs.iter().copied().filter(|d| d.is_finite()).collect();
        let mean = finite.iter().map(|&d| d as f64).sum::<f64>() / finite.len() as f64;
        println!(
            "{q}: {:.3} % of pixels within 1e-3 px, mean |difference| {mean:.4} px",
            100.0 * same
        );
        assert!(same >= 0.998, "{q}: only {same} of the pixels agree");
        assert!(mean <= 0.01, "{q}: mean difference {mean}");
    }
}
