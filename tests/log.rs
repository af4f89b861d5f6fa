//! bi3d-log end to end: input logs written from a dev pair by third-party writers (PyPI's
//! mcap-ros2-support, mcap-protobuf-support with Foxglove's schemas, rosbags for a rosbag2 folder;
//! tests/log/make_logs.py), the real binary against the real server on loopback, and the output read
//! back by the third-party readers (tests/log/read_log.py): message types, encodings, stamps, frame
//! ids; depth equal to the HTTP answer for the same pair; a truncated input, Ctrl-C and a crash each
//! leave a valid indexed file that `--resume` completes without a frame twice.
//!
//! The readers and writers live in a virtualenv the test makes itself (tests/log/setup.sh,
//! .cache/log-venv).

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use bi3d_api::proto as pb;
use common::{dev_pair, max_abs_diff, read_npy, repo, Server};
use serde_json::Value;

const PAIR: &str = "middlebury2001_tsukuba";

fn python() -> PathBuf {
    let venv = repo().join(".cache/log-venv");
    let status = Command::new(repo().join("tests/log/setup.sh"))
        .arg(&venv)
        .current_dir(repo())
        .status()
        .expect("running tests/log/setup.sh");
    assert!(
        status.success(),
        "tests/log/setup.sh failed (it installs mcap, mcap-ros2-support and rosbags from PyPI)"
    );
    venv.join("bin/python")
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("bi3d-log-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Writes the input logs into `dir`; returns calib.json (the calibration and the frames written).
fn make_logs(py: &Path, dir: &Path) -> Value {
    let (l, r) = dev_pair(PAIR);
    let out = Command::new(py)
        .arg(repo().join("tests/log/make_logs.py"))
        .arg(dir)
        .arg(&l)
        .arg(&r)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "make_logs.py: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(dir.join("calib.json")).unwrap()).unwrap()
}

fn tool(server: &Server, input: &Path, output: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bi3d-log"))
        .arg("--input")
        .arg(input)
        .arg("--output")
        .arg(output)
        .args(["--url", &server.grpc])
        .args(args)
        .output()
        .unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// The output read back by mcap's indexed reader and mcap-ros2-support; float images in `arrays`.
fn read_back(py: &Path, log: &Path, arrays: &Path) -> Value {
    let out = Command::new(py)
        .arg(repo().join("tests/log/read_log.py"))
        .arg(log)
        .arg(arrays)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "read_log.py {}: {}",
        log.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn messages<'a>(log: &'a Value, topic: &'a str) -> impl Iterator<Item = &'a Value> + 'a {
    log["messages"]
        .as_array()
        .unwrap()
        .iter()
        .filter(move |m| m["topic"] == topic)
}

fn count(log: &Value, topic: &str) -> u64 {
    log["topics"][topic]["count"].as_u64().unwrap_or(0)
}

fn assert_topic(log: &Value, topic: &str, schema: &str, n: u64) {
    let t = &log["topics"][topic];
    assert_eq!(t["schema"], schema, "{topic}: {t}");
    assert_eq!(
        (t["schema_encoding"].as_str(), t["encoding"].as_str()),
        (Some("ros2msg"), Some("cdr")),
        "{topic}"
    );
    assert_eq!(t["count"], n, "{topic} messages");
}

/// HTTP's answer for the dev pair with the log's calibration, as npy.
async fn http_npy(server: &Server, query: &str, calib: &Value) -> Vec<f32> {
    let q = format!(
        "{query}&focal_px={}&baseline_m={}&cx={}&cy={}",
        calib["focal_px"], calib["baseline_m"], calib["cx"], calib["cy"]
    );
    let r = reqwest::Client::new()
        .post(format!("{}/depth?{q}", server.http))
        .multipart(common::pair_form(PAIR))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "{q}");
    read_npy(&r.bytes().await.unwrap()).0
}

/// Every output message carries the stamp and frame id of a frame's left picture.
fn assert_stamped(log: &Value, calib: &Value, prefix: &str) {
    let stamps: BTreeSet<(u64, u64)> = calib["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| (f["sec"].as_u64().unwrap(), f["nanosec"].as_u64().unwrap()))
        .collect();
    let mut n = 0;
    for m in log["messages"].as_array().unwrap() {
        if m["topic"].as_str().unwrap().starts_with(prefix) {
            n += 1;
            let s = (m["sec"].as_u64().unwrap(), m["nanosec"].as_u64().unwrap());
            assert!(
                stamps.contains(&s),
                "{} stamped {s:?}, not a frame's",
                m["topic"]
            );
            assert_eq!(m["frame_id"], calib["left_frame_id"], "{}", m["topic"]);
        }
    }
    assert!(n > 0);
}

/// Each frame's messages once: no (topic, log time) twice.
fn assert_no_duplicates(log: &Value) {
    let mut seen = BTreeSet::new();
    for m in log["messages"].as_array().unwrap() {
        let key = (
            m["topic"].as_str().unwrap().to_string(),
            m["log_time"].as_u64().unwrap(),
        );
        assert!(seen.insert(key.clone()), "{key:?} twice");
    }
}

fn depth_arrays(arrays: &Path, topic: &str) -> BTreeMap<u64, Vec<f32>> {
    let prefix = format!("{}_", topic.trim_start_matches('/').replace('/', "_"));
    std::fs::read_dir(arrays)
        .unwrap()
        .filter_map(|e| {
            let name = e.ok()?.file_name().to_string_lossy().into_owned();
            let t: u64 = name
                .strip_prefix(&prefix)?
                .strip_suffix(".npy")?
                .parse()
                .ok()?;
            Some((t, read_npy(&std::fs::read(arrays.join(&name)).unwrap()).0))
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread")]
async fn recorded_logs_in_depth_topics_out() {
    let py = python();
    let dir = scratch("topics");
    let calib = make_logs(&py, &dir);
    let server = Server::start(&[]);

    // raw rgb8 Images with CameraInfo, full mode, the inputs copied
    let out = dir.join("full.mcap");
    let o = tool(
        &server,
        &dir.join("ros2.mcap"),
        &out,
        &["--params", "mode=full", "--copy-inputs", "--point-cloud"],
    );
    assert!(o.status.success(), "{}", text(&o));
    let report = text(&o);
    assert!(
        report.contains("5 frames in") && report.contains("4 answered, 1 refused"),
        "{report}"
    );
    assert!(
        report.contains("1 left and 0 right pictures unpaired"),
        "{report}"
    );
    assert!(!dir.join("full.mcap.partial").exists());
    let arrays = dir.join("full-arrays");
    let log = read_back(&py, &out, &arrays);
    assert_eq!(
        (log["profile"].as_str(), log["compression"][0].as_str()),
        (Some("ros2"), Some("zstd"))
    );
    assert!(log["chunks"].as_u64().unwrap() >= 1);
    let meta = &log["metadata"]["bi3d"];
    assert_eq!(meta["model"], "bi3d-small-synth");
    assert_eq!(meta["server_version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(
        (meta["params"].as_str(), meta["calibration_source"].as_str()),
        (Some("mode=full"), Some("camera_info"))
    );
    assert_topic(&log, "/bi3d/depth", "sensor_msgs/msg/Image", 4);
    assert_topic(&log, "/bi3d/disparity", "stereo_msgs/msg/DisparityImage", 4);
    assert_topic(&log, "/bi3d/uncertainty", "sensor_msgs/msg/Image", 4);
    assert_topic(&log, "/bi3d/depth_uncertainty", "sensor_msgs/msg/Image", 4);
    assert_topic(&log, "/bi3d/camera_info", "sensor_msgs/msg/CameraInfo", 4);
    assert_topic(
        &log,
        "/bi3d/diagnostics",
        "diagnostic_msgs/msg/DiagnosticArray",
        5,
    );
    // the copies: each frame's pictures and camera infos, as the input wrote them
    assert_topic(&log, "/stereo/left/image_rect", "sensor_msgs/msg/Image", 5);
    assert_topic(
        &log,
        "/stereo/right/camera_info",
        "sensor_msgs/msg/CameraInfo",
        5,
    );
    assert_stamped(&log, &calib, "/bi3d/");
    for m in messages(&log, "/bi3d/depth").chain(messages(&log, "/bi3d/uncertainty")) {
        assert_eq!(
            (
                m["encoding"].as_str(),
                m["width"].as_u64(),
                m["height"].as_u64()
            ),
            (Some("32FC1"), Some(384), Some(288))
        );
        assert_eq!(
            (m["step"].as_u64(), m["bigendian"].as_u64()),
            (Some(384 * 4), Some(0))
        );
    }
    for m in messages(&log, "/bi3d/disparity") {
        assert_eq!(m["f"], 500.0);
        assert!((m["t"].as_f64().unwrap() - 0.12).abs() < 1e-6);
        assert!(
            m["max_disparity"].as_f64() > m["min_disparity"].as_f64()
                && m["delta_d"].as_f64().unwrap() > 0.0,
            "{m}"
        );
    }
    for m in messages(&log, "/bi3d/camera_info") {
        assert_eq!(
            (m["k"][0].as_f64(), m["k"][2].as_f64()),
            (Some(500.0), calib["cx"].as_f64())
        );
    }
    let refused = calib["frames"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["kind"] == "refused")
        .unwrap();
    let diag: Vec<&Value> = messages(&log, "/bi3d/diagnostics").collect();
    let errors: Vec<&&Value> = diag.iter().filter(|m| m["level"] == 2).collect();
    assert_eq!(errors.len(), 1, "{diag:?}");
    assert!(
        errors[0]["message"]
            .as_str()
            .unwrap()
            .starts_with("corrupt_image"),
        "{}",
        errors[0]
    );
    assert_eq!(
        (&errors[0]["sec"], &errors[0]["nanosec"]),
        (&refused["sec"], &refused["nanosec"])
    );
    // depth in metres equal to HTTP's format=depth for the same pair and calibration
    let http = http_npy(&server, "mode=full&format=depth", &calib).await;
    let depths = depth_arrays(&arrays, "/bi3d/depth");
    assert_eq!(depths.len(), 4);
    for (t, d) in &depths {
        let diff = max_abs_diff(d, &http);
        assert!(
            diff <= 1e-4,
            "frame at {t}: depth differs from HTTP's by {diff} m"
        );
    }
    println!("full: 4 depth frames equal HTTP's within 1e-4 m");
    // the point cloud: a point per pixel with a depth, z that depth, x right and y down
    assert_topic(&log, "/bi3d/points", "sensor_msgs/msg/PointCloud2", 4);
    for m in messages(&log, "/bi3d/points") {
        assert_eq!(
            m["fields"],
            serde_json::json!(["x", "y", "z", "rgb"]),
            "{m}"
        );
        assert_eq!(
            (m["height"].as_u64(), m["point_step"].as_u64()),
            (Some(1), Some(16))
        );
    }
    let clouds = depth_arrays(&arrays, "/bi3d/points");
    for (t, d) in &depths {
        let z: Vec<f32> = d
            .iter()
            .copied()
            .filter(|z| z.is_finite() && *z > 0.0)
            .collect();
        let xyz = &clouds[t];
        assert_eq!(
            xyz.len(),
            z.len() * 3,
            "frame at {t}: a point per pixel with a depth"
        );
        assert!(
            xyz.chunks(3)
                .zip(&z)
                .all(|(p, z)| (p[2] - z).abs() <= 1e-6 * z),
            "frame at {t}: z is the depth"
        );
        let first = d.iter().position(|z| z.is_finite() && *z > 0.0).unwrap();
        let (u, v) = ((first % 384) as f32, (first / 384) as f32);
        let x_want = (u - calib["cx"].as_f64().unwrap() as f32) * z[0] / 500.0;
        let y_want = (v - calib["cy"].as_f64().unwrap() as f32) * z[0] / 500.0;
        assert!(
            (xyz[0] - x_want).abs() < 1e-3 && (xyz[1] - y_want).abs() < 1e-3,
            "{:?} vs ({x_want}, {y_want})",
            &xyz[..3]
        );
    }

    // PNG CompressedImages in lz4 chunks, binary mode: the mask and the confidence
    let out = dir.join("binary.mcap");
    let o = tool(
        &server,
        &dir.join("compressed.mcap"),
        &out,
        &["--params", "mode=binary&disparity=9"],
    );
    assert!(o.status.success(), "{}", text(&o));
    let log = read_back(&py, &out, &dir.join("binary-arrays"));
    assert_topic(&log, "/bi3d/mask", "sensor_msgs/msg/Image", 2);
    assert_topic(&log, "/bi3d/confidence", "sensor_msgs/msg/Image", 2);
    assert_eq!(count(&log, "/bi3d/depth"), 0, "binary has no depth");
    for m in messages(&log, "/bi3d/mask") {
        assert_eq!(m["encoding"], "mono8");
        let values: Vec<u64> = m["values"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        assert!(
            values.iter().all(|v| [0, 128, 255].contains(v))
                && values.contains(&255)
                && values.contains(&0),
            "{values:?}"
        );
    }
    let http = http_npy(&server, "mode=binary&disparity=9&format=npy", &calib).await;
    for (t, c) in depth_arrays(&dir.join("binary-arrays"), "/bi3d/confidence") {
        assert!(max_abs_diff(&c, &http) <= 1e-5, "binary confidence at {t}");
    }

    // a rosbag2 folder (MCAP storage), bgr8 pictures, quantized 8 levels
    let out = dir.join("quantized.mcap");
    let o = tool(
        &server,
        &dir.join("bag"),
        &out,
        &["--params", "mode=quantized&levels=8"],
    );
    assert!(o.status.success(), "{}", text(&o));
    let log = read_back(&py, &out, &dir.join("quantized-arrays"));
    assert_topic(&log, "/bi3d/levels", "sensor_msgs/msg/Image", 2);
    assert_topic(&log, "/bi3d/depth", "sensor_msgs/msg/Image", 2);
    assert_stamped(&log, &calib, "/bi3d/");
    let http = http_npy(&server, "mode=quantized&levels=8&format=depth", &calib).await;
    for (t, d) in depth_arrays(&dir.join("quantized-arrays"), "/bi3d/depth") {
        let diff = max_abs_diff(&d, &http);
        assert!(
            diff <= 1e-4,
            "quantized depth at {t} differs from HTTP's by {diff}"
        );
    }

    // Foxglove protobuf CompressedImage + CameraCalibration, adaptive with a frame budget
    let out = dir.join("adaptive.mcap");
    let o = tool(
        &server,
        &dir.join("foxglove.mcap"),
        &out,
        &[
            "--adaptive",
            "near_min=12&near_max=24&fence=6",
            "--frame-budget-ms",
            "20000",
            "--inflight",
            "1",
        ],
    );
    assert!(o.status.success(), "{}", text(&o));
    let log = read_back(&py, &out, &dir.join("adaptive-arrays"));
    assert_topic(&log, "/bi3d/disparity", "stereo_msgs/msg/DisparityImage", 2);
    assert_topic(&log, "/bi3d/depth", "sensor_msgs/msg/Image", 2);
    assert_stamped(&log, &calib, "/bi3d/");
    for m in messages(&log, "/bi3d/diagnostics") {
        assert_eq!(m["level"], 0, "{m}");
        assert!(
            m["values"].get("adaptive_extended").is_some()
                && m["values"].get("budget_ms").is_some(),
            "{m}"
        );
    }

    // raw cameras (distorted, unrectified; make_logs.py made them from the pair with a known
    // calibration), rectified by the tool: depth in the rectified left camera, close to HTTP's answer
    // for the rectified pair. Bounds, measured on this pair (inner 80 % of the image, away from the
    // black corners distortion leaves): median relative depth difference 0.43 %, 97.0 % of pixels
    // within 5 %, disparity EPE against the ground truth 0.758 px rectified from raw vs 0.758 px on the
    // pair itself; the two bilinear resamplings (making the raw pictures, rectifying them) blur by
    // less than a pixel. Without --rectify the same log gives an EPE of 24 px.
    let http = http_npy(&server, "mode=full&format=depth", &calib).await;
    let (gt, h, w) = common::dev_gt(PAIR);
    let inner = |i: usize| {
        let (y, x) = (i / w, i % w);
        y >= h / 10 && y < h * 9 / 10 && x >= w / 10 && x < w * 9 / 10
    };
    let (f, b) = (
        calib["focal_px"].as_f64().unwrap() as f32,
        calib["baseline_m"].as_f64().unwrap() as f32,
    );
    let epe = |depth: &[f32]| {
        let e: Vec<f32> = (0..depth.len())
            .filter(|&i| inner(i) && gt[i].is_finite() && depth[i].is_finite())
            .map(|i| (f * b / depth[i] - gt[i]).abs())
            .collect();
        e.iter().sum::<f32>() / e.len() as f32
    };
    let mut runs = Vec::new();
    for (name, extra) in [("rectified", &["--rectify"][..]), ("raw", &[][..])] {
        let out = dir.join(format!("{name}.mcap"));
        let args = [&["--params", "mode=full"][..], extra].concat();
        let o = tool(&server, &dir.join("raw.mcap"), &out, &args);
        assert!(o.status.success(), "{}", text(&o));
        let arrays = dir.join(format!("{name}-arrays"));
        let log = read_back(&py, &out, &arrays);
        assert_eq!(count(&log, "/bi3d/depth"), 2, "{name}");
        runs.push((log, depth_arrays(&arrays, "/bi3d/depth")));
    }
    let (rectified, raw) = (&runs[0], &runs[1]);
    for m in messages(&rectified.0, "/bi3d/camera_info") {
        // the rectified camera: K is the projection's, no distortion
        assert_eq!(
            (m["k"][0].as_f64(), m["k"][2].as_f64(), m["k"][5].as_f64()),
            (Some(500.0), calib["cx"].as_f64(), calib["cy"].as_f64())
        );
    }
    assert_eq!(rectified.0["metadata"]["bi3d"]["rectify"], "true");
    let reference = epe(&http);
    for d in rectified.1.values() {
        let rel: Vec<f32> = (0..d.len())
            .filter(|&i| inner(i) && http[i].is_finite() && d[i].is_finite())
            .map(|i| (d[i] - http[i]).abs() / http[i])
            .collect();
        let within = rel.iter().filter(|&&r| r < 0.05).count() as f32 / rel.len() as f32;
        let mut sorted = rel.clone();
        sorted.sort_by(f32::total_cmp);
        let median = sorted[sorted.len() / 2];
        let got = epe(d);
        println!("rectified from raw: median relative depth difference {median:.4}, {within:.3} within 5 %, EPE {got:.3} px (the pair itself {reference:.3})");
        assert!(
            median < 0.01 && within >= 0.95,
            "median {median}, within 5 %: {within}"
        );
        assert!(
            got <= reference + 0.1,
            "EPE {got} px rectified from raw, {reference} px on the pair"
        );
    }
    for d in raw.1.values() {
        assert!(
            epe(d) > 5.0 * reference,
            "the raw pictures unrectified should be far off: EPE {}",
            epe(d)
        );
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn cut_short_runs_leave_valid_files_that_resume_completes() {
    let py = python();
    let dir = scratch("resume");
    let calib = make_logs(&py, &dir);
    let server = Server::start(&[]);
    let params = ["--params", "mode=binary&disparity=9"];
    let frames = calib["frames"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|f| f["kind"] != "left_only")
        .count() as u64;
    let check_complete = |log: &Value| {
        assert_eq!(count(log, "/bi3d/diagnostics"), frames, "every frame once");
        assert_eq!(
            count(log, "/bi3d/mask"),
            frames - 1,
            "every answered frame once"
        );
        assert_no_duplicates(log);
    };

    // a log cut short: an error naming the file and where, and a valid file of the frames before
    let input = std::fs::read(dir.join("ros2.mcap")).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &input[..input.len() * 55 / 100]).unwrap();
    let out = dir.join("out.mcap");
    let o = tool(&server, &cut, &out, &params);
    assert_eq!(
        o.status.code(),
        Some(65),
        "a damaged log exits EX_DATAERR: {}",
        text(&o)
    );
    let err = text(&o);
    assert!(
        err.contains("cut.mcap: truncated") && err.contains("read to byte"),
        "{err}"
    );
    let log = read_back(&py, &out, &dir.join("a"));
    let before = count(&log, "/bi3d/diagnostics");
    assert!(
        (1..frames).contains(&before),
        "{before} frames before the cut"
    );
    assert_no_duplicates(&log);
    // the whole log, resumed: the rest, none twice
    let o = tool(
        &server,
        &dir.join("ros2.mcap"),
        &out,
        &[&params[..], &["--resume"]].concat(),
    );
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains(&format!("{before} from the previous run")),
        "{}",
        text(&o)
    );
    check_complete(&read_back(&py, &out, &dir.join("b")));

    // a crash mid-write (the file cut, no summary): the finished frames are kept, the rest run
    let whole = std::fs::read(&out).unwrap();
    let crashed = dir.join("crashed.mcap");
    std::fs::write(
        dir.join("crashed.mcap.partial"),
        &whole[..whole.len() * 6 / 10],
    )
    .unwrap();
    let o = tool(
        &server,
        &dir.join("ros2.mcap"),
        &crashed,
        &[&params[..], &["--resume"]].concat(),
    );
    assert!(o.status.success(), "{}", text(&o));
    check_complete(&read_back(&py, &crashed, &dir.join("c")));

    // Ctrl-C: the frames sent are answered, the file finished (exit 130), and resume completes it
    let slow = dir.join("interrupted.mcap");
    let mut child = Command::new(env!("CARGO_BIN_EXE_bi3d-log"))
        .arg("--input")
        .arg(dir.join("ros2.mcap"))
        .arg("--output")
        .arg(&slow)
        .args([
            "--url",
            &server.grpc,
            "--params",
            "mode=full",
            "--inflight",
            "1",
            "--progress-every-s",
            "0.1",
        ])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = std::io::BufRead::lines(std::io::BufReader::new(child.stderr.take().unwrap()));
    for line in lines.by_ref() {
        if line.unwrap().starts_with("1/") {
            break; // the first frame is in
        }
    }
    Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    let rest: Vec<String> = lines.map_while(Result::ok).collect();
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(130), "{rest:?}");
    assert!(rest.iter().any(|l| l.contains("--resume")), "{rest:?}");
    let log = read_back(&py, &slow, &dir.join("d"));
    assert!(count(&log, "/bi3d/diagnostics") >= 1);
    let o = tool(
        &server,
        &dir.join("ros2.mcap"),
        &slow,
        &["--params", "mode=full", "--resume"],
    );
    assert!(o.status.success(), "{}", text(&o));
    let log = read_back(&py, &slow, &dir.join("e"));
    assert_eq!(count(&log, "/bi3d/diagnostics"), frames);
    assert_eq!(count(&log, "/bi3d/depth"), frames - 1);
    assert_no_duplicates(&log);
}

/// A multipart upload of the raw pictures make_logs.py wrote, with the parts `extra` names
/// (form part, file in `dir`).
fn raw_form(dir: &Path, extra: &[(&str, &str)]) -> reqwest::multipart::Form {
    let mut form = common::upload_form(&dir.join("raw_left.png"), &dir.join("raw_right.png"));
    for (part, file) in extra {
        form = form.part(
            part.to_string(),
            reqwest::multipart::Part::bytes(std::fs::read(dir.join(file)).unwrap())
                .file_name(file.to_string()),
        );
    }
    form
}

/// A raw camera's `camera_info` YAML as the gRPC message.
fn camera_message(dir: &Path, file: &str) -> pb::CameraInfo {
    let c = bi3d_api::calib::camera_info(file, &std::fs::read(dir.join(file)).unwrap()).unwrap();
    pb::CameraInfo {
        width: c.width,
        height: c.height,
        distortion_model: c.model.as_str().into(),
        d: c.d[..5].to_vec(),
        k: c.k.to_vec(),
        r: c.r.to_vec(),
        p: c.p.to_vec(),
    }
}

/// The server rectifies raw pairs itself (`rectify=true`) with the cameras' ROS camera_info YAMLs
/// (written by ruamel.yaml in camera_calibration_parsers' layout) over HTTP, and with the cameras as
/// `CameraInfo` messages over gRPC: depth in the rectified left camera, close to the answer for the
/// rectified pair (the bounds of the log tool's own rectification, which uses the same maps), the
/// maps built once for the calibration, and wrong uses refused with the reason.
#[tokio::test(flavor = "multi_thread")]
async fn raw_pairs_sent_with_their_cameras_are_rectified_by_the_server() {
    let py = python();
    let dir = scratch("rectify");
    let calib = make_logs(&py, &dir);
    let server = Server::start(&[]);
    let http = reqwest::Client::new();
    let cameras = [
        ("calib_left", "raw_left.yaml"),
        ("calib_right", "raw_right.yaml"),
    ];
    let post = |query: &str, form: reqwest::multipart::Form| {
        http.post(format!("{}/depth?{query}", server.http))
            .multipart(form)
            .send()
    };

    let r = post(
        "mode=full&format=depth&rectify=true",
        raw_form(&dir, &cameras),
    )
    .await
    .unwrap();
    assert_eq!(r.status(), 200);
    let rectified = read_npy(&r.bytes().await.unwrap()).0;
    let reference = http_npy(&server, "mode=full&format=depth", &calib).await;
    // the raw pictures estimated as they are, with the rectified calibration: what rectify avoids
    let q = format!(
        "mode=full&format=depth&focal_px={}&baseline_m={}&cx={}&cy={}",
        calib["focal_px"], calib["baseline_m"], calib["cx"], calib["cy"]
    );
    let r = post(&q, raw_form(&dir, &[])).await.unwrap();
    assert_eq!(r.status(), 200);
    let unrectified = read_npy(&r.bytes().await.unwrap()).0;

    let (gt, h, w) = common::dev_gt(PAIR);
    let inner = |i: usize| {
        let (y, x) = (i / w, i % w);
        y >= h / 10 && y < h * 9 / 10 && x >= w / 10 && x < w * 9 / 10
    };
    let fb = (calib["focal_px"].as_f64().unwrap() * calib["baseline_m"].as_f64().unwrap()) as f32;
    let epe = |depth: &[f32]| {
        let e: Vec<f32> = (0..depth.len())
            .filter(|&i| inner(i) && gt[i].is_finite() && depth[i].is_finite())
            .map(|i| (fb / depth[i] - gt[i]).abs())
            .collect();
        e.iter().sum::<f32>() / e.len() as f32
    };
    let mut rel: Vec<f32> = (0..rectified.len())
        .filter(|&i| inner(i) && rectified[i].is_finite() && reference[i].is_finite())
        .map(|i| (rectified[i] - reference[i]).abs() / reference[i])
        .collect();
    rel.sort_by(f32::total_cmp);
    let median = rel[rel.len() / 2];
    let within = rel.iter().filter(|&&v| v <= 0.05).count() as f32 / rel.len() as f32;
    let (e_rect, e_ref, e_raw) = (epe(&rectified), epe(&reference), epe(&unrectified));
    println!(
        "rectified by the server: median relative depth difference {:.2} %, {:.1} % within 5 %; EPE {e_rect:.3} px vs {e_ref:.3} px on the rectified pair, {e_raw:.2} px unrectified",
        median * 100.0,
        within * 100.0
    );
    assert!(median < 0.01 && within > 0.95, "{median} {within}");
    assert!(e_rect < e_ref + 0.1, "{e_rect} vs {e_ref}");
    assert!(e_raw > 4.0 * e_rect, "{e_raw} vs {e_rect}");

    // the summary says so and gives the rectified left camera's calibration
    let r = post(
        "mode=full&format=json&rectify=true",
        raw_form(&dir, &cameras),
    )
    .await
    .unwrap();
    assert_eq!(r.status(), 200);
    let s: Value = r.json().await.unwrap();
    let c = &s["calibration"];
    assert_eq!(c["rectified"], true, "{s}");
    for k in ["focal_px", "baseline_m", "cx", "cy"] {
        assert!(
            (c[k].as_f64().unwrap() - calib[k].as_f64().unwrap()).abs() < 1e-9,
            "{k}: {c}"
        );
    }
    // the same cameras as the first request: one pair of maps built
    let m = common::metrics(&server).await;
    assert_eq!(common::metric(&m, "bi3d_rectified_pairs_total", &[]), 2.0);
    assert_eq!(
        common::metric(&m, "bi3d_rectify_maps_built_total", &[]),
        1.0
    );
    assert_eq!(
        common::metric(&m, "bi3d_rectify_cache_bytes", &[]),
        (2 * w * h * 8) as f64
    );

    // gRPC: the cameras as CameraInfo messages, the same depth
    let mut c = bi3d_server::grpc::DepthClient::connect(server.grpc.clone())
        .await
        .unwrap();
    let image = |file: &str| {
        Some(pb::Image {
            data: Some(pb::image::Data::Encoded(
                std::fs::read(dir.join(file)).unwrap(),
            )),
        })
    };
    let resp = c
        .estimate(pb::EstimateRequest {
            left: image("raw_left.png"),
            right: image("raw_right.png"),
            params: Some(pb::DepthParams {
                mode: pb::Mode::Full as i32,
                rectify: true,
                calibration: Some(pb::Calibration {
                    left_camera: Some(camera_message(&dir, "raw_left.yaml")),
                    right_camera: Some(camera_message(&dir, "raw_right.yaml")),
                    ..Default::default()
                }),
                ..Default::default()
            }),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(resp.rectified);
    let depth = bi3d_server::grpc::convert::read_f32(resp.depth_m.as_ref().unwrap());
    assert!(max_abs_diff(&depth, &rectified) < 1e-4);

    // an adaptive stream of raw frames, its cameras given once in its config: every frame rectified
    let cameras_msg = pb::Calibration {
        left_camera: Some(camera_message(&dir, "raw_left.yaml")),
        right_camera: Some(camera_message(&dir, "raw_right.yaml")),
        ..Default::default()
    };
    let mut msgs = vec![pb::StreamRequest {
        message: Some(pb::stream_request::Message::Config(pb::StreamConfig {
            params: Some(pb::DepthParams {
                rectify: true,
                calibration: Some(cameras_msg),
                ..Default::default()
            }),
            max_inflight: 1,
            adaptive: Some(pb::AdaptiveConfig {
                near_min: Some(24.0),
                near_max: Some(48.0),
                fence: Some(9.0),
                plane_budget: 9,
                trigger_fraction: 0.03,
                hold_frames: 2,
                release_fraction: 0.01,
                ..Default::default()
            }),
            ..Default::default()
        })),
    }];
    for sequence in 0..2 {
        msgs.push(pb::StreamRequest {
            message: Some(pb::stream_request::Message::Frame(pb::Frame {
                sequence,
                timestamp_ns: sequence as i64,
                left: image("raw_left.png"),
                right: image("raw_right.png"),
            })),
        });
    }
    let mut out = c
        .stream_estimate(futures::stream::iter(msgs))
        .await
        .unwrap()
        .into_inner();
    let mut answered = 0;
    while let Some(m) = out.message().await.unwrap() {
        match m.result {
            Some(pb::stream_response::Result::Depth(d)) => {
                assert!(d.rectified && d.adaptive.is_some(), "frame {}", m.sequence);
                answered += 1;
            }
            other => panic!("frame {} failed: {other:?}", m.sequence),
        }
    }
    assert_eq!(answered, 2);
    let m = common::metrics(&server).await;
    assert_eq!(common::metric(&m, "bi3d_rectified_pairs_total", &[]), 5.0);
    assert_eq!(
        common::metric(&m, "bi3d_rectify_maps_built_total", &[]),
        1.0
    );

    // wrong uses say why
    for (query, parts, status, code, needle) in [
        (
            "mode=full&rectify=true",
            &[][..],
            400,
            "bad_calibration",
            "calib_left and calib_right",
        ),
        (
            "mode=full&rectify=true",
            &cameras[..1],
            400,
            "bad_calibration",
            "send both calib_left and calib_right",
        ),
        (
            "mode=full&rectify=maybe",
            &cameras[..],
            400,
            "bad_parameter",
            "true or false",
        ),
        (
            "mode=full&rectify=true&focal_px=500&baseline_m=0.1",
            &cameras[..],
            400,
            "conflicting_parameters",
            "focal_px",
        ),
    ] {
        let r = post(query, raw_form(&dir, parts)).await.unwrap();
        assert_eq!(r.status(), status, "{query}");
        let e: Value = r.json().await.unwrap();
        assert_eq!(e["error"]["code"], code, "{query}: {e}");
        assert!(
            e["error"]["message"].as_str().unwrap().contains(needle),
            "{query}: {e}"
        );
    }
    // pictures of another size than the cameras'
    let (l, r) = common::dev_pair("middlebury2001_venus");
    let mut form = common::upload_form(&l, &r);
    for (part, file) in cameras {
        form = form.part(
            part,
            reqwest::multipart::Part::bytes(std::fs::read(dir.join(file)).unwrap()),
        );
    }
    let r = post("mode=full&rectify=true", form).await.unwrap();
    assert_eq!(r.status(), 400);
    let e: Value = r.json().await.unwrap();
    assert!(
        e["error"]["message"].as_str().unwrap().contains("384x288"),
        "{e}"
    );
}
