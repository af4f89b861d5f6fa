//! End-to-end: depth in metres, point clouds, PFM and standard calibration files, on a generated
//! pair of known geometry (a rig with known f, B, cx, cy, doffs looking at two fronto-parallel
//! surfaces at known depths), over HTTP and gRPC.

mod common;

use std::path::PathBuf;
use std::process::Command;

use bi3d_api::proto as pb;
use bi3d_server::grpc::convert::read_f32;
use bi3d_server::grpc::DepthClient;
use common::*;
use reqwest::multipart::{Form, Part};

const W: usize = 384;
const H: usize = 288;
const F: f64 = 400.0;
const B: f64 = 0.1;
const CX: f64 = 190.5;
const CY: f64 = 140.25;
const DOFFS: f64 = 2.5;
/// The near surface (a box in the middle) and the background, metres.
const Z_NEAR: f64 = 1.0;
const Z_FAR: f64 = 2.0;
const BOX: (usize, usize, usize, usize) = (96, 80, 288, 208); // x0, y0, x1, y1 in the left view

/// Disparity of a depth for this rig: d = f·B / Z − doffs.
fn disparity(z: f64) -> f64 {
    F * B / z - DOFFS
}

/// A smooth random texture (value noise), 0..255.
fn texture(x: f64, y: f64) -> f64 {
    let hash = |i: i64, j: i64| -> f64 {
        let mut h = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ (j as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
        h ^= h >> 31;
        h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        h ^= h >> 29;
        (h % 1000) as f64 / 999.0
    };
    let mut v = 0.0;
    for (scale, weight) in [(6.0, 0.6), (2.0, 0.4)] {
        let (fx, fy) = (x / scale, y / scale);
        let (i, j) = (fx.floor() as i64, fy.floor() as i64);
        let (tx, ty) = (fx - i as f64, fy - j as f64);
        let a = hash(i, j) * (1.0 - tx) + hash(i + 1, j) * tx;
        let b = hash(i, j + 1) * (1.0 - tx) + hash(i + 1, j + 1) * tx;
        v += weight * (a * (1.0 - ty) + b * ty);
    }
    (v * 255.0).clamp(0.0, 255.0)
}

fn in_box(x: f64, y: usize) -> bool {
    let (x0, y0, x1, y1) = BOX;
    x >= x0 as f64 && x < x1 as f64 && y >= y0 && y < y1
}

/// The pair as PNG files: the right view sees the left view's surfaces shifted by their disparity.
fn scene() -> (Vec<u8>, Vec<u8>) {
    let (dn, df) = (disparity(Z_NEAR), disparity(Z_FAR));
    let mut left = image::RgbImage::new(W as u32, H as u32);
    let mut right = image::RgbImage::new(W as u32, H as u32);
    for y in 0..H {
        for x in 0..W {
            // the near box has its own texture (offset), so it is a separate surface
            let l = if in_box(x as f64, y) {
                texture(x as f64 + 1000.0, y as f64)
            } else {
                texture(x as f64, y as f64)
            };
            left.put_pixel(
                x as u32,
                y as u32,
                image::Rgb([l as u8, (l * 0.8) as u8, 255 - l as u8]),
            );
            // right pixel x sees the left pixel x + d of the surface in front there
            let xn = x as f64 + dn;
            let r = if in_box(xn, y) {
                texture(xn + 1000.0, y as f64)
            } else {
                texture(x as f64 + df, y as f64)
            };
            right.put_pixel(
                x as u32,
                y as u32,
                image::Rgb([r as u8, (r * 0.8) as u8, 255 - r as u8]),
            );
        }
    }
    let png = |img: image::RgbImage| {
        let mut out = Vec::new();
        image::DynamicImage::ImageRgb8(img)
            .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        out
    };
    (png(left), png(right))
}

fn middlebury() -> String {
    format!(
        "cam0=[{F} 0 {CX}; 0 {F} {CY}; 0 0 1]\ncam1=[{F} 0 {}; 0 {F} {CY}; 0 0 1]\ndoffs={DOFFS}\nbaseline={}\nwidth={W}\nheight={H}\nndisp=64\n",
        CX + DOFFS,
        B * 1000.0
    )
}

fn kitti(width: usize, height: usize) -> String {
    format!(
        "calib_time: 09-Jan-2012 13:57:47\nS_rect_02: {width:e} {height:e}\nP_rect_02: {F:e} 0 {CX:e} 0 0 {F:e} {CY:e} 0 0 0 1 0\nS_rect_03: {width:e} {height:e}\nP_rect_03: {F:e} 0 {:e} {:e} 0 {F:e} {CY:e} 0 0 0 1 0\n",
        CX + DOFFS,
        -F * B
    )
}

fn q_values() -> String {
    // stereoRectify: Tx = -B; Q[3][2] = -1/Tx, Q[3][3] = (cx - cx')/Tx
    let tx = -B;
    let q = [
        1.0,
        0.0,
        0.0,
        -CX,
        0.0,
        1.0,
        0.0,
        -CY,
        0.0,
        0.0,
        0.0,
        F,
        0.0,
        0.0,
        -1.0 / tx,
        (CX - (CX + DOFFS)) / tx,
    ];
    q.iter()
        .map(|v| format!("{v:e}"))
        .collect::<Vec<_>>()
        .join(", ")
}

fn opencv_yaml() -> String {
    format!(
        "%YAML:1.0\n---\nimageSize: [ {W}, {H} ]\nQ: !!opencv-matrix\n   rows: 4\n   cols: 4\n   dt: d\n   data: [ {} ]\n",
        q_values()
    )
}

fn opencv_xml() -> String {
    format!(
        "<?xml version=\"1.0\"?>\n<opencv_storage>\n<imageSize>{W} {H}</imageSize>\n<Q type_id=\"opencv-matrix\">\n  <rows>4</rows>\n  <cols>4</cols>\n  <dt>d</dt>\n  <data>\n    {}</data></Q>\n</opencv_storage>\n",
        q_values().replace(',', " ")
    )
}

const CALIB_QUERY: &str = "focal_px=400&baseline_m=0.1&cx=190.5&cy=140.25&doffs=2.5";

struct Reply {
    status: u16,
    body: Vec<u8>,
}

impl Reply {
    fn ok(self) -> Vec<u8> {
        assert_eq!(self.status, 200, "{}", String::from_utf8_lossy(&self.body));
        self.body
    }

    fn error(&self) -> (String, String) {
        let v: serde_json::Value = serde_json::from_slice(&self.body)
            .unwrap_or_else(|_| panic!("not JSON: {}", String::from_utf8_lossy(&self.body)));
        (
            v["error"]["code"].as_str().unwrap().to_string(),
            v["error"]["message"].as_str().unwrap().to_string(),
        )
    }
}

async fn post(server: &Server, query: &str, calib: Option<&str>) -> Reply {
    let (l, r) = scene();
    let mut form = Form::new()
        .part("left", Part::bytes(l).file_name("l.png"))
        .part("right", Part::bytes(r).file_name("r.png"));
    if let Some(c) = calib {
        form = form.part(
            "calib",
            Part::bytes(c.as_bytes().to_vec()).file_name("calib.txt"),
        );
    }
    let r = reqwest::Client::new()
        .post(format!("{}/depth?{query}", server.http))
        .multipart(form)
        .send()
        .await
        .unwrap();
    Reply {
        status: r.status().as_u16(),
        body: r.bytes().await.unwrap().to_vec(),
    }
}

fn tmp(name: &str, bytes: &[u8]) -> PathBuf {
    let p = std::env::temp_dir().join(format!("bi3d-metric-{}-{name}", std::process::id()));
    std::fs::write(&p, bytes).unwrap();
    p
}

/// Reads a PFM with OpenCV (the model environment's cv2), as an independent reader would.
fn opencv_pfm(bytes: &[u8]) -> Vec<f32> {
    let python = model_python();
    let pfm = tmp("d.pfm", bytes);
    let out = pfm.with_extension("npy");
    let script = "import sys, cv2, numpy as np\nimg = cv2.imread(sys.argv[1], cv2.IMREAD_UNCHANGED)\nassert img is not None and img.dtype == np.float32, img\nnp.save(sys.argv[2], img)\n";
    let status = Command::new(python)
        .args(["-c", script])
        .arg(&pfm)
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success(), "OpenCV could not read the PFM");
    let (v, h, w) = read_npy(&std::fs::read(&out).unwrap());
    assert_eq!((h, w), (H, W));
    v
}

/// A PLY vertex: position and colour.
type Vertex = ([f32; 3], [u8; 3]);

/// Binary little-endian PLY: header fields and (x, y, z, r, g, b) per vertex.
fn read_ply(b: &[u8]) -> (String, Vec<Vertex>) {
    let end = b.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    let header = String::from_utf8(b[..end].to_vec()).unwrap();
    assert!(
        header.starts_with("ply\nformat binary_little_endian 1.0\n"),
        "{header}"
    );
    let n: usize = header
        .lines()
        .find_map(|l| l.strip_prefix("element vertex "))
        .unwrap()
        .parse()
        .unwrap();
    let body = &b[end..];
    assert_eq!(body.len(), n * 15, "15 bytes a vertex");
    let pts = body
        .chunks_exact(15)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes(c[i * 4..i * 4 + 4].try_into().unwrap());
            ([f(0), f(1), f(2)], [c[12], c[13], c[14]])
        })
        .collect();
    (header, pts)
}

fn median(mut v: Vec<f32>) -> f32 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metric_outputs_agree_with_the_geometry() {
    let server = Server::start(&[]);
    let q = |rest: &str| format!("mode=full&{CALIB_QUERY}&{rest}");
    let (disp, h, w) = read_npy(&post(&server, &q("format=npy"), None).await.ok());
    assert_eq!((h, w), (H, W));
    let (depth, ..) = read_npy(&post(&server, &q("format=depth"), None).await.ok());

    // depth = f·B / (d + doffs), pixel by pixel
    for (&d, &z) in disp.iter().zip(&depth) {
        let want = F * B / (d as f64 + DOFFS);
        assert!(
            ((z as f64) - want).abs() <= 1e-5 * want,
            "d {d} -> z {z}, want {want}"
        );
    }
    // and the surfaces are where the rig put them
    let (x0, y0, x1, y1) = BOX;
    let pick = |inside: bool| -> Vec<f32> {
        (0..H * W)
            .filter(|i| {
                let (x, y) = (i % W, i / W);
                let core = x >= x0 + 12 && x < x1 - 12 && y >= y0 + 12 && y < y1 - 12;
                let clear = x >= 24 && (x + 48 < x0 || y + 12 < y0 || y > y1 + 12);
                if inside {
                    core
                } else {
                    clear
                }
            })
            .map(|i| depth[i])
            .collect()
    };
    let (near, far) = (median(pick(true)), median(pick(false)));
    assert!(
        (near as f64 - Z_NEAR).abs() < 0.15 * Z_NEAR,
        "near surface at {near} m, want {Z_NEAR}"
    );
    assert!(
        (far as f64 - Z_FAR).abs() < 0.15 * Z_FAR,
        "background at {far} m, want {Z_FAR}"
    );

    // depth16: millimetres, 0 where there is no depth
    let png = post(&server, &q("format=depth16"), None).await.ok();
    let mm = image::load_from_memory(&png).unwrap().to_luma16();
    assert_eq!((mm.width() as usize, mm.height() as usize), (W, H));
    for (p, &z) in mm.pixels().zip(&depth) {
        let want = if z.is_finite() {
            (z as f64 * 1000.0).round() as u16
        } else {
            0
        };
        assert_eq!(p.0[0], want, "z {z}");
    }

    // PFM, read by OpenCV, is the NPY disparity
    let pfm = post(&server, &q("format=pfm"), None).await.ok();
    assert!(pfm.starts_with(format!("Pf\n{W} {H}\n-1.0\n").as_bytes()));
    assert_eq!(opencv_pfm(&pfm), disp);

    // every PLY point projects back to the pixel it came from
    let ply = post(&server, &q("format=ply"), None).await.ok();
    let (header, points) = read_ply(&ply);
    assert!(header.contains("property uchar red"));
    assert_eq!(points.len(), depth.iter().filter(|z| z.is_finite()).count());
    let (left, _) = scene();
    let left = image::load_from_memory(&left).unwrap().to_rgb8();
    let mut seen = vec![false; W * H];
    for ([x, y, z], rgb) in &points {
        let u = F * *x as f64 / *z as f64 + CX;
        let v = F * *y as f64 / *z as f64 + CY;
        let (ui, vi) = (u.round(), v.round());
        assert!(
            (u - ui).abs() < 0.01 && (v - vi).abs() < 0.01,
            "({x}, {y}, {z}) -> ({u}, {v})"
        );
        let i = vi as usize * W + ui as usize;
        assert!(!seen[i], "two points at pixel ({ui}, {vi})");
        seen[i] = true;
        assert_eq!(*z, depth[i]);
        assert_eq!(rgb, &left.get_pixel(ui as u32, vi as u32).0);
    }
    // a depth cut keeps the near surface only
    let ply = post(&server, &q("format=ply&max_depth_m=1.5"), None)
        .await
        .ok();
    let (_, cut) = read_ply(&ply);
    assert!(
        !cut.is_empty() && cut.len() < points.len() / 2,
        "{} of {}",
        cut.len(),
        points.len()
    );
    assert!(cut.iter().all(|(p, _)| p[2] <= 1.5));

    // JSON: depth statistics and the calibration as read
    let s: serde_json::Value =
        serde_json::from_slice(&post(&server, &q("format=json"), None).await.ok()).unwrap();
    assert_eq!(s["calibration"]["cx"], CX);
    assert_eq!(s["calibration"]["doffs"], DOFFS);
    let m = s["depth"]["median_m"].as_f64().unwrap();
    assert!(m > 1.0 && m < 2.5, "{s}");

    // selective: +Inf farther than the range, -Inf closer, depths inside
    let near_px = disparity(Z_NEAR);
    let sel = format!(
        "mode=selective&min={}&max={}&{CALIB_QUERY}",
        near_px - 6.0,
        near_px + 6.0
    );
    let (sd, ..) = read_npy(
        &post(&server, &format!("{sel}&format=depth"), None)
            .await
            .ok(),
    );
    let labels = image::load_from_memory(
        &post(&server, &format!("{sel}&format=labels"), None)
            .await
            .ok(),
    )
    .unwrap()
    .to_luma8();
    let mut farther = 0;
    for (l, &z) in labels.pixels().zip(&sd) {
        match l.0[0] {
            0 => {
                assert_eq!(z, f32::INFINITY);
                farther += 1
            }
            2 => assert_eq!(z, f32::NEG_INFINITY),
            _ => assert!(z.is_finite() && z > 0.0),
        }
    }
    assert!(
        farther > W * H / 3,
        "the background is farther than the near range"
    );
    let (_, sel_points) = read_ply(&post(&server, &format!("{sel}&format=ply"), None).await.ok());
    assert_eq!(
        sel_points.len(),
        sd.iter().filter(|z| z.is_finite()).count()
    );

    // quantized depth: the bins' midpoints in metres; binary PLY: the points closer than the fence
    let (qd, ..) = read_npy(
        &post(
            &server,
            &format!("mode=quantized&levels=4&{CALIB_QUERY}&format=depth"),
            None,
        )
        .await
        .ok(),
    );
    let mids = [24.0, 72.0, 120.0, 168.0];
    assert!(qd.iter().all(|z| mids
        .iter()
        .any(|d| (F * B / (d + DOFFS) - *z as f64).abs() < 1e-5)));
    let fence = disparity(1.5).round();
    let (_, bp) = read_ply(
        &post(
            &server,
            &format!("mode=binary&disparity={fence}&{CALIB_QUERY}&format=ply"),
            None,
        )
        .await
        .ok(),
    );
    assert!(!bp.is_empty() && bp.len() < W * H / 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calibration_files_describe_the_same_rig() {
    let server = Server::start(&[]);
    let want = post(
        &server,
        &format!("mode=full&format=depth&{CALIB_QUERY}"),
        None,
    )
    .await
    .ok();
    for (name, file) in [
        ("middlebury", middlebury()),
        ("kitti", kitti(W, H)),
        ("opencv yaml", opencv_yaml()),
        ("opencv xml", opencv_xml()),
    ] {
        let got = post(&server, "mode=full&format=depth", Some(&file))
            .await
            .ok();
        let (a, ..) = read_npy(&want);
        let (b, ..) = read_npy(&got);
        let worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| ((x - y) / x).abs())
            .fold(0.0f32, f32::max);
        assert!(
            worst < 1e-5,
            "{name}: depths differ by up to {worst} (relative)"
        );
        // metres in the query need the file's calibration too
        let r = post(&server, "mode=binary&depth_m=1.5&format=json", Some(&file)).await;
        let s: serde_json::Value = serde_json::from_slice(&r.ok()).unwrap();
        assert_eq!(
            s["planes_px"],
            serde_json::json!([24]),
            "{name}: 1.5 m is 24.2 px"
        );
    }

    // what cannot be a rig, or not this image's, is bad_calibration, and the server keeps serving
    let bad_queries = [
        ("focal_px=0&baseline_m=0.1", "focal_px"),
        ("focal_px=-400&baseline_m=0.1", "focal_px"),
        ("focal_px=400&baseline_m=0", "baseline_m"),
        ("focal_px=400&baseline_m=120", "millimetres"),
        ("focal_px=400&baseline_m=0.1&cx=-1", "cx"),
        (
            "focal_px=400&baseline_m=0.1&cx=500",
            "outside the 384x288 image",
        ),
        (
            "focal_px=400&baseline_m=0.1&cy=288",
            "outside the 384x288 image",
        ),
        ("focal_px=400&baseline_m=0.1&doffs=1e9", "doffs"),
    ];
    for (cal, want) in bad_queries {
        let r = post(&server, &format!("mode=full&format=depth&{cal}"), None).await;
        assert_eq!(r.status, 400, "{cal}");
        let (code, msg) = r.error();
        assert_eq!(code, "bad_calibration", "{cal}: {msg}");
        assert!(msg.contains(want), "{cal}: {msg}");
    }
    let mid = middlebury();
    let yaml = opencv_yaml();
    let bad_files = [
        (mid.replace("baseline=100\n", ""), "no baseline="),
        (mid[..20].to_string(), "cam0"),
        (mid.replace("width=384", "width=640"), "for 640x288 images"),
        (kitti(1242, 375), "for 1242x375 images"),
        (yaml[..yaml.len() - 30].to_string(), "truncated"),
        (
            yaml.replace("0e0, 1e0, 0e0, -1.4025e2", "0e0, 9.8e-1, 1.5e-1, -1.4025e2"),
            "not the disparity-to-depth matrix",
        ),
        ("just some text".to_string(), "none of"),
    ];
    for (file, want) in &bad_files {
        let r = post(&server, "mode=full&format=depth", Some(file)).await;
        assert_eq!(r.status, 400, "{want}");
        let (code, msg) = r.error();
        assert_eq!(code, "bad_calibration", "{want}: {msg}");
        assert!(msg.contains(want), "{want}: {msg}");
    }
    let r = post(
        &server,
        "mode=full&format=depth&focal_px=400&baseline_m=0.1",
        Some(&mid),
    )
    .await;
    assert_eq!(r.error().0, "conflicting_parameters");
    let r = post(&server, "mode=full&format=ply", None).await;
    assert_eq!(
        r.error().0,
        "bad_calibration",
        "a point cloud needs the rig"
    );
    // still serving
    post(
        &server,
        &format!("mode=full&format=depth&{CALIB_QUERY}"),
        None,
    )
    .await
    .ok();

    // gRPC: the same calibrations, the same refusals, and the geometry as arrays
    let mut c = DepthClient::connect(server.grpc.clone())
        .await
        .unwrap()
        .max_decoding_message_size(64 << 20);
    let (l, r) = scene();
    let req = |cal: pb::Calibration, output: pb::OutputEncoding, cloud: bool| pb::EstimateRequest {
        left: Some(pb::Image {
            data: Some(pb::image::Data::Encoded(l.clone())),
        }),
        right: Some(pb::Image {
            data: Some(pb::image::Data::Encoded(r.clone())),
        }),
        params: Some(pb::DepthParams {
            mode: pb::Mode::Full as i32,
            calibration: Some(cal),
            output: output as i32,
            point_cloud: cloud,
            ..Default::default()
        }),
    };
    let fields = pb::Calibration {
        focal_px: F,
        baseline_m: B,
        cx: Some(CX),
        cy: Some(CY),
        doffs: Some(DOFFS),
        ..Default::default()
    };
    let file = |f: &str| pb::Calibration {
        file: f.as_bytes().to_vec(),
        ..Default::default()
    };
    let a = c
        .estimate(req(fields.clone(), pb::OutputEncoding::Raw, true))
        .await
        .unwrap()
        .into_inner();
    let depth = read_f32(a.depth_m.as_ref().expect("depth_m with a calibration"));
    assert_eq!(depth, read_npy(&want).0);
    let pts = a.points.expect("points");
    let cols = a.colors.expect("colors");
    assert_eq!(pts.shape[1], 3);
    assert_eq!(pts.shape[0], cols.shape[0]);
    assert_eq!(
        pts.shape[0] as usize,
        depth.iter().filter(|z| z.is_finite()).count()
    );
    let b = c
        .estimate(req(file(&opencv_yaml()), pb::OutputEncoding::Raw, false))
        .await
        .unwrap()
        .into_inner();
    assert!(b.points.is_none());
    let worst = read_f32(b.depth_m.as_ref().unwrap())
        .iter()
        .zip(&depth)
        .map(|(x, y)| ((x - y) / y).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-5);
    let ply = c
        .estimate(req(fields.clone(), pb::OutputEncoding::Ply, false))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(ply.content_type, "application/x-ply");
    assert_eq!(read_ply(&ply.encoded).1.len(), pts.shape[0] as usize);
    for (cal, want) in [
        (
            pb::Calibration {
                focal_px: 0.0,
                ..fields.clone()
            },
            "focal_px",
        ),
        (
            pb::Calibration {
                cx: Some(1e4),
                ..fields.clone()
            },
            "outside",
        ),
        (file(&kitti(1242, 375)), "for 1242x375 images"),
        (file(&yaml[..yaml.len() - 30]), "truncated"),
        (
            pb::Calibration {
                focal_px: F,
                ..file(&mid)
            },
            "calibration.file",
        ),
    ] {
        let e = c
            .estimate(req(cal, pb::OutputEncoding::Raw, false))
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{want}");
        assert!(e.message().contains(want), "{want}: {}", e.message());
    }
    c.estimate(req(fields, pb::OutputEncoding::Depth16, false))
        .await
        .unwrap();

    // a stream takes the calibration once, here as a file, and answers every frame in metres
    let config = pb::StreamRequest {
        message: Some(pb::stream_request::Message::Config(pb::StreamConfig {
            params: Some(pb::DepthParams {
                mode: pb::Mode::Full as i32,
                calibration: Some(file(&kitti(W, H))),
                output: pb::OutputEncoding::Depth as i32,
                ..Default::default()
            }),
            max_inflight: 1,
            ..Default::default()
        })),
    };
    let frames = (0..2).map(|seq| pb::StreamRequest {
        message: Some(pb::stream_request::Message::Frame(pb::Frame {
            sequence: seq,
            timestamp_ns: 0,
            left: Some(pb::Image {
                data: Some(pb::image::Data::Encoded(l.clone())),
            }),
            right: Some(pb::Image {
                data: Some(pb::image::Data::Encoded(r.clone())),
            }),
        })),
    });
    let msgs: Vec<_> = std::iter::once(config).chain(frames).collect();
    let mut out = c
        .stream_estimate(futures::stream::iter(msgs))
        .await
        .unwrap()
        .into_inner();
    let mut n = 0;
    while let Some(m) = futures::StreamExt::next(&mut out).await {
        let Some(pb::stream_response::Result::Depth(d)) = m.unwrap().result else {
            panic!("a frame failed");
        };
        assert_eq!(d.content_type, "application/x-npy");
        let worst = read_npy(&d.encoded)
            .0
            .iter()
            .zip(&depth)
            .map(|(x, y)| ((x - y) / y).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "frame {n}: {worst}");
        n += 1;
    }
    assert_eq!(n, 2);
    // a stream whose calibration file is bad does not start
    let bad = pb::StreamRequest {
        message: Some(pb::stream_request::Message::Config(pb::StreamConfig {
            params: Some(pb::DepthParams {
                mode: pb::Mode::Full as i32,
                calibration: Some(file("no calibration here")),
                ..Default::default()
            }),
            ..Default::default()
        })),
    };
    let e = c
        .stream_estimate(futures::stream::iter(vec![bad]))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("none of"), "{}", e.message());
}
