//! gRPC streaming client: sends a folder of stereo pairs to `StreamEstimate`, writes the answers and
//! reports throughput. Takes the dev-pair layout (`<pair>/left.png`, `<pair>/right.png`) or KITTI's
//! `image_2/` + `image_3/` folders.
//!
//! `bi3d-stream --url http://127.0.0.1:8001 --pairs tests/data --params 'mode=quantized&levels=8' --out /tmp/out`

use std::path::{Path, PathBuf};
use std::time::Instant;

use bi3d_api::proto as pb;
use bi3d_server::grpc::DepthClient;
use clap::Parser;

#[path = "common/params.rs"]
mod params;

#[derive(Parser)]
#[command(about = "Stream a folder of stereo pairs through bi3d-server's gRPC StreamEstimate")]
struct Args {
    /// gRPC address of the server.
    #[arg(long, default_value = "http://127.0.0.1:8001")]
    url: String,
    /// A folder of pair folders (left.png/right.png), or a KITTI folder with image_2/ and image_3/.
    #[arg(long)]
    pairs: PathBuf,
    /// Mode and parameters, as the HTTP query string.
    #[arg(long, default_value = "mode=binary&disparity=12")]
    params: String,
    /// Write each answer here: <name>.npy (float32 disparity or confidence) or <name>.png with --png.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Ask for PNG output (as HTTP format=png) instead of raw arrays.
    #[arg(long)]
    png: bool,
    /// Send decoded raw RGB8 pixels instead of the PNG files (as a rig holding raw buffers would).
    #[arg(long)]
    raw: bool,
    /// Go through the folder this many times.
    #[arg(long, default_value_t = 1)]
    repeat: usize,
    /// Frames in flight (0: the server's default).
    #[arg(long, default_value_t = 0)]
    inflight: u32,
    /// Drop the oldest pending frames instead of waiting (live use).
    #[arg(long)]
    latest: bool,
    /// Every frame's latency budget, ms (StreamConfig.frame_budget_ms): the server runs the finest
    /// planes that fit it.
    #[arg(long)]
    frame_budget_ms: Option<f64>,
}

fn list(root: &Path) -> anyhow::Result<Vec<(String, PathBuf, PathBuf)>> {
    let mut out = Vec::new();
    if root.join("image_2").is_dir() && root.join("image_3").is_dir() {
        let mut names: Vec<_> = std::fs::read_dir(root.join("image_2"))?
            .filter_map(|e| e.ok())
            .map(|e| e.file_name())
            .collect();
        names.sort();
        for n in names {
            let (l, r) = (root.join("image_2").join(&n), root.join("image_3").join(&n));
            if r.exists() {
                out.push((
                    Path::new(&n)
                        .file_stem()
                        .unwrap()
                        .to_string_lossy()
                        .into_owned(),
                    l,
                    r,
                ));
            }
        }
    } else if root.join("left.png").exists() {
        out.push((
            root.file_name().unwrap().to_string_lossy().into_owned(),
            root.join("left.png"),
            root.join("right.png"),
        ));
    } else {
        let mut dirs: Vec<_> = std::fs::read_dir(root)?
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .filter(|p| p.join("left.png").exists())
            .collect();
        dirs.sort();
        for d in dirs {
            out.push((
                d.file_name().unwrap().to_string_lossy().into_owned(),
                d.join("left.png"),
                d.join("right.png"),
            ));
        }
    }
    anyhow::ensure!(
        !out.is_empty(),
        "no stereo pairs found in {}",
        root.display()
    );
    Ok(out)
}

fn image(path: &Path, raw: bool) -> anyhow::Result<pb::Image> {
    if raw {
        let img = image::open(path)?.to_rgb8();
        let (w, h) = img.dimensions();
        Ok(pb::Image {
            data: Some(pb::image::Data::Raw(pb::RawImage {
                width: w,
                height: h,
                format: pb::PixelFormat::Rgb8 as i32,
                row_stride: 0,
                data: img.into_raw(),
            })),
        })
    } else {
        Ok(pb::Image {
            data: Some(pb::image::Data::Encoded(std::fs::read(path)?)),
        })
    }
}

fn npy(shape: &[u32], data: &[u8]) -> Vec<u8> {
    let mut header = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, {}), }}",
        shape[0], shape[1]
    );
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let pairs = list(&a.pairs)?;
    let params = params::depth_params(
        &a.params,
        if a.png {
            pb::OutputEncoding::Png
        } else {
            pb::OutputEncoding::Raw
        },
    )?;
    if let Some(o) = &a.out {
        std::fs::create_dir_all(o)?;
    }
    let mut client = DepthClient::connect(a.url.clone())
        .await?
        .max_decoding_message_size(256 << 20)
        .max_encoding_message_size(256 << 20);
    let config = pb::StreamRequest {
        message: Some(pb::stream_request::Message::Config(pb::StreamConfig {
            params: Some(params),
            max_inflight: a.inflight,
            overflow: if a.latest {
                pb::OverflowPolicy::Latest
            } else {
                pb::OverflowPolicy::Block
            } as i32,
            adaptive: None,
            frame_budget_ms: a.frame_budget_ms,
        })),
    };
    let total = pairs.len() * a.repeat;
    let names: Vec<String> = (0..total)
        .map(|i| pairs[i % pairs.len()].0.clone())
        .collect();
    let (raw, repeat) = (a.raw, a.repeat);
    let frames = async_stream(config, pairs, repeat, raw);
    let started = Instant::now();
    let mut responses = client.stream_estimate(frames).await?.into_inner();
    let (mut ok, mut failed, mut dropped) = (0usize, 0usize, 0usize);
    let mut budgeted: Vec<(u32, f64, f64)> = Vec::new();
    let mut last_seq: Option<u64> = None;
    while let Some(r) = responses.message().await? {
        if let Some(prev) = last_seq {
            anyhow::ensure!(
                r.sequence > prev,
                "answers out of order: {} after {prev}",
                r.sequence
            );
        }
        last_seq = Some(r.sequence);
        let name = &names[r.sequence as usize];
        match r.result {
            Some(pb::stream_response::Result::Depth(d)) => {
                ok += 1;
                if let Some(b) = &d.budget {
                    budgeted.push((b.planes_used, b.actual_ms, b.budget_ms));
                }
                if let Some(o) = &a.out {
                    if !d.png.is_empty() {
                        std::fs::write(o.join(format!("{:06}_{name}.png", r.sequence)), &d.png)?;
                    } else if let Some(arr) = d.disparity.as_ref().or(d.confidence.as_ref()) {
                        std::fs::write(
                            o.join(format!("{:06}_{name}.npy", r.sequence)),
                            npy(&arr.shape, &arr.data),
                        )?;
                    }
                }
            }
            Some(pb::stream_response::Result::Error(e)) if e.code == "dropped" => dropped += 1,
            Some(pb::stream_response::Result::Error(e)) => {
                failed += 1;
                eprintln!("frame {} ({name}): {}: {}", r.sequence, e.code, e.message);
            }
            None => {}
        }
    }
    let s = started.elapsed().as_secs_f64();
    println!("{total} frames in {s:.2} s = {:.2} frames/s: {ok} answered, {failed} failed, {dropped} dropped", total as f64 / s);
    if !budgeted.is_empty() {
        let mut planes: Vec<u32> = budgeted.iter().map(|b| b.0).collect();
        planes.sort();
        let mut actual: Vec<f64> = budgeted.iter().map(|b| b.1).collect();
        actual.sort_by(|x, y| x.total_cmp(y));
        let at = |q: f64| actual[((actual.len() - 1) as f64 * q).round() as usize];
        let over = budgeted.iter().filter(|b| b.1 > b.2).count();
        println!(
            "frame budget {} ms: planes used {}..{} (median {}), server time p50 {:.0} ms, p95 {:.0} ms, {over} of {} over budget",
            budgeted[0].2,
            planes[0],
            planes[planes.len() - 1],
            planes[planes.len() / 2],
            at(0.5),
            at(0.95),
            budgeted.len()
        );
    }
    Ok(())
}

/// The request stream: the config, then one frame per pair, read from disk as they are sent.
fn async_stream(
    config: pb::StreamRequest,
    pairs: Vec<(String, PathBuf, PathBuf)>,
    repeat: usize,
    raw: bool,
) -> impl futures::Stream<Item = pb::StreamRequest> {
    let first = futures::stream::iter([config]);
    let n = pairs.len();
    let frames = futures::stream::iter(0..n * repeat).map(move |i| {
        let (_, l, r) = &pairs[i % n];
        let frame = pb::Frame {
            sequence: i as u64,
            timestamp_ns: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_nanos() as i64)
                .unwrap_or(0),
            left: image(l, raw).ok(),
            right: image(r, raw).ok(),
        };
        pb::StreamRequest {
            message: Some(pb::stream_request::Message::Frame(frame)),
        }
    });
    futures::StreamExt::chain(first, frames)
}

use futures::StreamExt as _;
