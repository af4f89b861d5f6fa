//! bi3d-log: depth for a recorded drive. Reads an MCAP file or a rosbag2 folder (MCAP storage),
//! pairs the left and right pictures by header stamp, sends them through the gRPC stream API (the
//! path a live rig takes, so it runs against a cluster's Service as well as a local server) and
//! writes an MCAP that Foxglove and rosbag2 open: depth, disparity, masks, levels, confidences and
//! uncertainty as ROS 2 messages with the input's stamps and frame ids (docs/logs.md).
//!
//! `bi3d-log --input drive.mcap --output drive.depth.mcap --params 'mode=full'`

mod cdr;
mod input;
mod output;
mod pair;
mod progress;
mod rectify;
mod resume;
mod ros;

#[path = "../common/params.rs"]
mod params;

use std::collections::{BTreeMap, HashSet};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use bi3d_api::proto as pb;
use bi3d_server::grpc::DepthClient;
use clap::Parser;

use input::{Chosen, LogError, LogMessages, Schema};
use output::{DepthLog, FrameContext};
use ros::CameraInfo;

#[derive(Parser)]
#[command(
    about = "Depth for a recorded MCAP / rosbag2 log through bi3d-server's gRPC stream, written as an MCAP",
    after_help = "Exit status: 0 done; 65 the input is truncated or corrupt (the output has every frame before the damage); 130 interrupted (the output is finished: --resume goes on); 1 any other failure."
)]
struct Args {
    /// The recorded log: an MCAP file, or a rosbag2 folder with MCAP storage (metadata.yaml).
    #[arg(long, env = "BI3D_LOG_INPUT")]
    input: PathBuf,
    /// The MCAP to write; written as OUTPUT.partial and renamed when finished.
    #[arg(long, env = "BI3D_LOG_OUTPUT")]
    output: PathBuf,
    /// gRPC address of the server (in a cluster, its Service).
    #[arg(long, env = "BI3D_LOG_URL", default_value = "http://127.0.0.1:8001")]
    url: String,
    /// Mode and parameters, as the HTTP query string (`mode=quantized&levels=8`). A calibration
    /// here (focal_px, baseline_m, cx, cy, doffs) wins over the log's camera infos.
    #[arg(long, env = "BI3D_LOG_PARAMS", default_value = "mode=full")]
    params: String,
    /// Adaptive depth (StreamConfig.adaptive), as a query string of its fields: near_min, near_max
    /// (px) or near_min_depth_m, near_max_depth_m; fence or fence_depth_m; plane_budget,
    /// trigger_fraction, trigger_area_px, hold_frames, release_fraction.
    #[arg(long, env = "BI3D_LOG_ADAPTIVE")]
    adaptive: Option<String>,
    /// Every frame's latency budget, ms (StreamConfig.frame_budget_ms): the server runs the finest
    /// planes that fit it.
    #[arg(long, env = "BI3D_LOG_FRAME_BUDGET_MS")]
    frame_budget_ms: Option<f64>,
    /// Frames in flight (0: the server's default, --stream-inflight).
    #[arg(long, env = "BI3D_LOG_INFLIGHT", default_value_t = 0)]
    inflight: u32,
    /// The left image topic (default: the one image topic whose name has "left").
    #[arg(long, env = "BI3D_LOG_LEFT")]
    left: Option<String>,
    /// The right image topic (default: the one image topic whose name has "right").
    #[arg(long, env = "BI3D_LOG_RIGHT")]
    right: Option<String>,
    /// The left camera-info topic (default: the image topic's sibling `camera_info`).
    #[arg(long, env = "BI3D_LOG_LEFT_INFO")]
    left_info: Option<String>,
    /// The right camera-info topic (default: the image topic's sibling `camera_info`).
    #[arg(long, env = "BI3D_LOG_RIGHT_INFO")]
    right_info: Option<String>,
    /// Largest difference of a left and a right header stamp that pairs them, ms.
    #[arg(long, env = "BI3D_LOG_TOLERANCE_MS", default_value_t = 5.0)]
    tolerance_ms: f64,
    /// Prefix of the output topics (PREFIX/depth, PREFIX/disparity, ...).
    #[arg(long, env = "BI3D_LOG_PREFIX", default_value = "/bi3d")]
    prefix: String,
    /// Also copy each pair's input messages (both images, the latest camera infos) into the output.
    #[arg(long, env = "BI3D_LOG_COPY_INPUTS")]
    copy_inputs: bool,
    /// Continue a partial OUTPUT (or OUTPUT.partial): its finished frames are kept and not sent
    /// again, the rest of the log runs.
    #[arg(long, env = "BI3D_LOG_RESUME")]
    resume: bool,
    /// Rectify the pictures with their camera infos (D, K, R, P; plumb_bob, rational_polynomial,
    /// equidistant) before they are sent, for logs of raw cameras; the answers are then in the
    /// rectified left camera, whose info is written. Without it the pictures must be rectified.
    #[arg(long, env = "BI3D_LOG_RECTIFY")]
    rectify: bool,
    /// Also ask for the point cloud (needs a calibration; not binary) and write it as
    /// sensor_msgs/PointCloud2 on PREFIX/points: x, y, z in metres in the left optical frame, rgb.
    #[arg(long, env = "BI3D_LOG_POINT_CLOUD")]
    point_cloud: bool,
    /// Seconds between progress lines when stderr is not a terminal.
    #[arg(long, env = "BI3D_LOG_PROGRESS_EVERY_S", default_value_t = 10.0)]
    progress_every_s: f64,
}

/// The exit status of a truncated or corrupt input (sysexits' EX_DATAERR); other failures exit 1,
/// Ctrl-C 130.
const EXIT_DAMAGED_LOG: i32 = 65;

/// What the answer loop needs to know of a frame it sent.
struct Sent {
    sequence: u64,
    log_time: u64,
    header: ros::Header,
    camera_info: Option<CameraInfo>,
    copies: Vec<mcap::Message<'static>>,
}

/// A picture waiting for its partner.
struct Waiting {
    header: ros::Header,
    image: pb::Image,
    log_time: u64,
    message: Option<mcap::Message<'static>>,
}

/// What reading the log came to.
#[derive(Default)]
struct ReadReport {
    pairs: u64,
    skipped_done: u64,
    unpaired_left: u64,
    unpaired_right: u64,
    unreadable: u64,
    first_unreadable: Option<String>,
    error: Option<LogError>,
}

/// The log's reading side, on its own thread: messages in file order, pictures decoded, pairs sent
/// (the frame's bookkeeping first, so an answer always finds it) until the log ends, fails, or
/// `stop` is set.
#[allow(clippy::too_many_arguments)]
fn read_log(
    files: Vec<PathBuf>,
    chosen: Chosen,
    schemas: BTreeMap<String, Schema>,
    tolerance_ns: i64,
    done: HashSet<u64>,
    copy_inputs: bool,
    rectify: bool,
    stop: Arc<AtomicBool>,
    frames: tokio::sync::mpsc::Sender<pb::StreamRequest>,
    sent: tokio::sync::mpsc::UnboundedSender<Sent>,
) -> ReadReport {
    let mut report = ReadReport::default();
    let mut pairer: pair::Pairer<Waiting> = pair::Pairer::new(tolerance_ns, 64);
    let (mut left_info, mut right_info): (Option<CameraInfo>, Option<CameraInfo>) = (None, None);
    let (mut left_map, mut right_map) = (None, None);
    let (mut left_info_msg, mut right_info_msg) = (None, None);
    let mut sequence = 0u64;
    let unreadable = |report: &mut ReadReport, topic: &str, e: String| {
        report.unreadable += 1;
        if report.first_unreadable.is_none() {
            eprintln!("bi3d-log: skipping an unreadable message on {topic}: {e}");
            report.first_unreadable = Some(format!("{topic}: {e}"));
        }
    };
    let mut messages = LogMessages::new(files);
    for m in messages.by_ref() {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                report.error = Some(e);
                break;
            }
        };
        let topic = m.channel.topic.as_str();
        let Some(&schema) = schemas.get(topic) else {
            continue;
        };
        let side = if topic == chosen.left {
            pair::Side::Left
        } else if topic == chosen.right {
            pair::Side::Right
        } else {
            match input::camera_info(schema, &m.data) {
                Ok(info) if Some(topic) == chosen.left_info.as_deref() => {
                    left_info = Some(info);
                    left_info_msg = copy_inputs.then(|| m.clone());
                }
                Ok(info) => {
                    right_info = Some(info);
                    right_info_msg = copy_inputs.then(|| m.clone());
                }
                Err(e) => unreadable(&mut report, topic, e.to_string()),
            }
            continue;
        };
        let picture = match input::picture(schema, &m.data) {
            Ok(p) => p,
            Err(e) => {
                unreadable(&mut report, topic, e.to_string());
                continue;
            }
        };
        let image = match picture.image {
            Ok(i) => i,
            Err(e) => {
                unreadable(&mut report, topic, e);
                continue;
            }
        };
        let stamp = picture.header.stamp.ns();
        let waiting = Waiting {
            header: picture.header,
            image,
            log_time: m.log_time,
            message: copy_inputs.then_some(m),
        };
        for p in pairer.push(side, stamp, waiting) {
            report.pairs += 1;
            if done.contains(&p.left.log_time) {
                report.skipped_done += 1;
                continue;
            }
            let (left, right, camera_info) = if rectify {
                let pair = rectified(&mut left_map, left_info.as_ref(), &p.left.image, "left")
                    .and_then(|l| {
                        Ok((
                            l,
                            rectified(
                                &mut right_map,
                                right_info.as_ref(),
                                &p.right.image,
                                "right",
                            )?,
                        ))
                    });
                match pair {
                    Ok((l, r)) => (l, r, left_info.as_ref().map(rectify::rectified_info)),
                    Err(e) => {
                        unreadable(&mut report, &chosen.left, e);
                        continue;
                    }
                }
            } else {
                (p.left.image, p.right.image, left_info.clone())
            };
            let mut copies: Vec<mcap::Message<'static>> = [p.left.message, p.right.message]
                .into_iter()
                .flatten()
                .collect();
            copies.extend(left_info_msg.iter().chain(right_info_msg.iter()).cloned());
            for c in &mut copies {
                c.log_time = p.left.log_time; // the frame's messages share its log time
            }
            let frame = pb::Frame {
                sequence,
                timestamp_ns: p.left_ns,
                left: Some(left),
                right: Some(right),
            };
            let bookkeeping = Sent {
                sequence,
                log_time: p.left.log_time,
                header: p.left.header,
                camera_info,
                copies,
            };
            sequence += 1;
            if sent.send(bookkeeping).is_err()
                || frames
                    .blocking_send(pb::StreamRequest {
                        message: Some(pb::stream_request::Message::Frame(frame)),
                    })
                    .is_err()
            {
                return report; // the stream is gone; the answer loop reports why
            }
        }
    }
    pairer.finish();
    report.unpaired_left = pairer.unpaired_left;
    report.unpaired_right = pairer.unpaired_right;
    report
}

/// A picture rectified with its camera's latest info, the map rebuilt when the info changes.
fn rectified(
    map: &mut Option<rectify::RectifyMap>,
    info: Option<&CameraInfo>,
    image: &pb::Image,
    side: &str,
) -> Result<pb::Image, String> {
    let info =
        info.ok_or_else(|| format!("no {side} camera info yet to rectify the picture with"))?;
    if !map.as_ref().is_some_and(|m| m.fits(info)) {
        *map = Some(rectify::RectifyMap::build(info).map_err(|e| format!("{side} camera: {e}"))?);
    }
    map.as_ref().expect("built above").rectify(image)
}

/// The stream's calibration from the pair's camera infos (their rectified projections P): focal
/// length and principal point of the left camera, baseline `-P_right[3] / P_right[0]`, and the
/// principal points' difference as the disparity offset. None when P says no baseline.
fn calibration_from(left: &CameraInfo, right: &CameraInfo) -> Option<pb::Calibration> {
    let (f, fr) = (left.p[0], right.p[0]);
    if f <= 0.0 || fr <= 0.0 {
        return None;
    }
    let baseline_m = -right.p[3] / fr;
    if baseline_m <= 0.0 {
        return None;
    }
    let doffs = right.p[2] - left.p[2];
    Some(pb::Calibration {
        focal_px: f,
        baseline_m,
        cx: Some(left.p[2]),
        cy: Some(left.p[6]),
        doffs: (doffs.abs() > 1e-9).then_some(doffs),
        file: Vec::new(),
        left_camera: None,
        right_camera: None,
    })
}

/// The first camera info of each side, from the start of the log (its first 100 left pictures).
fn first_camera_infos(
    files: &[PathBuf],
    chosen: &Chosen,
    schemas: &BTreeMap<String, Schema>,
) -> (Option<CameraInfo>, Option<CameraInfo>) {
    let (mut left, mut right) = (None, None);
    if chosen.left_info.is_none() || chosen.right_info.is_none() {
        return (left, right);
    }
    let mut pictures = 0;
    for m in LogMessages::new(files.to_vec()).map_while(Result::ok) {
        if m.channel.topic == chosen.left {
            pictures += 1;
            if pictures > 100 {
                break; // camera infos come with the pictures, or not at all
            }
        }
        let topic = Some(m.channel.topic.as_str());
        let decode = || {
            schemas
                .get(&m.channel.topic)
                .and_then(|&s| input::camera_info(s, &m.data).ok())
        };
        if left.is_none() && topic == chosen.left_info.as_deref() {
            left = decode();
        } else if right.is_none() && topic == chosen.right_info.as_deref() {
            right = decode();
        }
        if left.is_some() && right.is_some() {
            break;
        }
    }
    (left, right)
}

fn with_suffix(p: &Path, suffix: &str) -> PathBuf {
    let mut s = p.as_os_str().to_owned();
    s.push(suffix);
    PathBuf::from(s)
}

fn main() {
    let a = Args::parse();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("a tokio runtime");
    if let Err(e) = runtime.block_on(run(a)) {
        eprintln!("bi3d-log: {e:#}");
        std::process::exit(1);
    }
}

async fn run(a: Args) -> anyhow::Result<()> {
    let files = input::log_files(&a.input)?;
    let topics = input::topics(&files, 5_000);
    let chosen = input::choose(
        &topics,
        a.left.as_deref(),
        a.right.as_deref(),
        a.left_info.as_deref(),
        a.right_info.as_deref(),
    )?;
    let schemas: BTreeMap<String, Schema> = topics
        .iter()
        .filter(|t| {
            [
                Some(&chosen.left),
                Some(&chosen.right),
                chosen.left_info.as_ref(),
                chosen.right_info.as_ref(),
            ]
            .contains(&Some(&t.name))
        })
        .filter_map(|t| Some((t.name.clone(), Schema::of(&t.schema_name, &t.encoding)?)))
        .collect();
    let count = |name: &str| {
        topics
            .iter()
            .find(|t| t.name == name)
            .and_then(|t| t.messages)
    };
    let expected = count(&chosen.left)
        .zip(count(&chosen.right))
        .map(|(l, r)| l.min(r));
    eprintln!(
        "bi3d-log: left {} right {} (camera infos {} / {}){}",
        chosen.left,
        chosen.right,
        chosen.left_info.as_deref().unwrap_or("none"),
        chosen.right_info.as_deref().unwrap_or("none"),
        expected
            .map(|n| format!(", about {n} pairs"))
            .unwrap_or_default()
    );

    let mut params = params::depth_params(&a.params, pb::OutputEncoding::Raw)?;
    let calibration_source = if params.calibration.is_some() {
        "params"
    } else {
        let (l, r) = first_camera_infos(&files, &chosen, &schemas);
        params.calibration = l
            .as_ref()
            .zip(r.as_ref())
            .and_then(|(l, r)| calibration_from(l, r));
        if params.calibration.is_some() {
            "camera_info"
        } else {
            eprintln!("bi3d-log: no calibration (camera infos with a baseline, or focal_px and baseline_m in --params): no metric depth");
            "none"
        }
    };
    params.point_cloud = a.point_cloud;
    let adaptive = a
        .adaptive
        .as_deref()
        .map(params::adaptive_config)
        .transpose()?;

    // the server first: nothing on disk is touched until it answers
    let mut client = DepthClient::connect(a.url.clone())
        .await
        .with_context(|| format!("connecting to {}", a.url))?
        .max_decoding_message_size(256 << 20)
        .max_encoding_message_size(256 << 20);
    let model = client.get_model(pb::GetModelRequest {}).await?.into_inner();

    // the output, and what earlier runs left of it: OUTPUT (finished, interrupted or damaged) and
    // OUTPUT.partial (a crashed run). A fresh run writes OUTPUT.partial; a resumed one writes
    // OUTPUT.resuming, so its sources stay whole until the new file is finished and renamed.
    let partial = with_suffix(&a.output, ".partial");
    let sources: Vec<PathBuf> = if a.resume {
        [a.output.clone(), partial.clone()]
            .into_iter()
            .filter(|p| p.exists())
            .collect()
    } else {
        Vec::new()
    };
    let writing = if a.resume {
        with_suffix(&a.output, ".resuming")
    } else {
        partial.clone()
    };
    let mut out = DepthLog::create(&writing)?;
    let diagnostics_topic = format!("{}/diagnostics", a.prefix);
    let mut carried = resume::Previous::default();
    for source in &sources {
        resume::carry_over(
            LogMessages::new(vec![source.clone()]),
            &diagnostics_topic,
            &mut out,
            &mut carried,
        )?;
    }
    if a.resume {
        eprintln!(
            "bi3d-log: resuming: {} frames done before ({} of them refused){}{}",
            carried.done.len(),
            carried.refused,
            if carried.dropped_messages > 0 {
                format!(
                    ", {} messages of an unfinished frame dropped",
                    carried.dropped_messages
                )
            } else {
                String::new()
            },
            if carried.cut_short {
                " (a previous file was cut short)"
            } else {
                ""
            }
        );
    }
    let done = carried.done.clone();

    let mut meta = BTreeMap::new();
    let mut put = |k: &str, v: String| {
        meta.insert(k.to_string(), v);
    };
    put(
        "tool",
        concat!("bi3d-log ", env!("CARGO_PKG_VERSION")).into(),
    );
    put("server_version", model.server_version.clone());
    put("model", model.name.clone());
    put("execution_provider", model.execution_provider.clone());
    put("inference_precision", model.inference_precision.clone());
    put("params", a.params.clone());
    put("adaptive", a.adaptive.clone().unwrap_or_default());
    put(
        "frame_budget_ms",
        a.frame_budget_ms.map(|b| b.to_string()).unwrap_or_default(),
    );
    put("input", a.input.display().to_string());
    put("left_topic", chosen.left.clone());
    put("right_topic", chosen.right.clone());
    put(
        "left_info_topic",
        chosen.left_info.clone().unwrap_or_default(),
    );
    put(
        "right_info_topic",
        chosen.right_info.clone().unwrap_or_default(),
    );
    put("tolerance_ms", a.tolerance_ms.to_string());
    put("rectify", a.rectify.to_string());
    put("calibration_source", calibration_source.into());
    if let Some(c) = &params.calibration {
        put("focal_px", c.focal_px.to_string());
        put("baseline_m", c.baseline_m.to_string());
    }
    put("resumed_frames", done.len().to_string());
    out.metadata("bi3d", meta)?;

    let calibration = params.calibration.clone();
    let (frames_tx, frames_rx) = tokio::sync::mpsc::channel(4);
    frames_tx
        .send(pb::StreamRequest {
            message: Some(pb::stream_request::Message::Config(pb::StreamConfig {
                params: Some(params),
                max_inflight: a.inflight,
                overflow: pb::OverflowPolicy::Block as i32,
                adaptive,
                frame_budget_ms: a.frame_budget_ms,
            })),
        })
        .await?;
    let (sent_tx, mut sent_rx) = tokio::sync::mpsc::unbounded_channel();
    let stop = Arc::new(AtomicBool::new(false));
    let reader = {
        let (stop, chosen, files) = (stop.clone(), chosen.clone(), files.clone());
        let tolerance_ns = (a.tolerance_ms * 1e6).round() as i64;
        std::thread::spawn(move || {
            read_log(
                files,
                chosen,
                schemas,
                tolerance_ns,
                done,
                a.copy_inputs,
                a.rectify,
                stop,
                frames_tx,
                sent_tx,
            )
        })
    };

    let mut stream_error: Option<tonic::Status> = None;
    let mut responses = match client
        .stream_estimate(tokio_stream::wrappers::ReceiverStream::new(frames_rx))
        .await
    {
        Ok(r) => Some(r.into_inner()),
        Err(status) => {
            stream_error = Some(status); // the file is still finished below
            None
        }
    };
    let mut progress = progress::Progress::new(
        std::io::stderr().is_terminal(),
        expected.map(|n| n.saturating_sub(carried.done.len() as u64)),
        Duration::from_secs_f64(a.progress_every_s.max(0.1)),
    );
    let (mut answered, mut refused, mut interrupts) = (0u64, 0u64, 0u32);
    let mut write_error: Option<anyhow::Error> = None;
    // one registration for the whole run: it keeps a Ctrl-C that comes while an answer is being
    // written (a `ctrl_c()` made afresh each time round the loop would miss it)
    let mut sigint = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::interrupt())?;
    while let Some(stream) = responses.as_mut() {
        let r = tokio::select! {
            r = stream.message() => r,
            _ = sigint.recv(), if interrupts < 2 => {
                interrupts += 1;
                stop.store(true, Ordering::Relaxed);
                if interrupts == 1 {
                    eprintln!("\nbi3d-log: interrupted: answering the frames sent, then finishing the file (Ctrl-C again: finish it now)");
                    continue;
                }
                break;
            }
        };
        let r = match r {
            Ok(Some(r)) => r,
            Ok(None) => break,
            Err(status) => {
                stream_error = Some(status);
                break;
            }
        };
        let frame = loop {
            match sent_rx.recv().await {
                Some(s) if s.sequence < r.sequence => continue,
                other => break other,
            }
        };
        let Some(frame) = frame.filter(|f| f.sequence == r.sequence) else {
            write_error = Some(anyhow::anyhow!(
                "the server answered sequence {} that was not sent",
                r.sequence
            ));
            break;
        };
        let ctx = FrameContext {
            prefix: &a.prefix,
            header: &frame.header,
            camera_info: frame.camera_info.as_ref(),
            calibration: calibration.as_ref(),
            sequence: frame.sequence,
        };
        let messages = match &r.result {
            Some(pb::stream_response::Result::Depth(d)) => {
                answered += 1;
                output::answer_messages(&ctx, d)
            }
            Some(pb::stream_response::Result::Error(e)) => {
                refused += 1;
                if refused <= 5 {
                    eprintln!(
                        "\nbi3d-log: frame {} (stamp {} ns) refused: {}: {}",
                        r.sequence,
                        frame.header.stamp.ns(),
                        e.code,
                        e.message
                    );
                }
                output::refused_messages(&ctx, e)
            }
            None => continue,
        };
        let written = frame
            .copies
            .iter()
            .try_for_each(|c| out.copy(c))
            .and_then(|()| {
                messages
                    .iter()
                    .try_for_each(|m| out.write(m, frame.log_time))
            });
        if let Err(e) = written {
            write_error = Some(e);
            break;
        }
        progress.tick(answered + refused, refused);
    }
    stop.store(true, Ordering::Relaxed);
    drop(responses);
    drop(client);
    let report = reader
        .join()
        .map_err(|_| anyhow::anyhow!("the log reader panicked"))?;
    progress.done(answered + refused, refused);
    out.finish()?;
    std::fs::rename(&writing, &a.output)?;
    if partial.exists() && writing != partial {
        // carried into OUTPUT with the rest
        let _ = std::fs::remove_file(&partial);
    }

    let before = carried.done.len();
    println!(
        "bi3d-log: {} frames in {} ({answered} answered, {refused} refused{}); {} pairs in the log, {} left and {} right pictures unpaired, {} messages unreadable",
        before as u64 + answered + refused,
        a.output.display(),
        if before > 0 { format!(", {before} from the previous run") } else { String::new() },
        report.pairs,
        report.unpaired_left,
        report.unpaired_right,
        report.unreadable,
    );
    if let Some(e) = write_error {
        return Err(e.context("writing the output (the frames before it are in the file)"));
    }
    if let Some(s) = stream_error {
        anyhow::bail!(
            "the service ended the stream: {}: {}; {} has every frame answered before it: run again with --resume",
            s.code(),
            s.message(),
            a.output.display()
        );
    }
    if let Some(e) = report.error {
        // its own exit status (EX_DATAERR), so a batch runner tells a damaged log, which a retry
        // cannot mend, from a failure worth retrying (deploy/k8s/components/log-job)
        eprintln!("bi3d-log: {e}");
        std::process::exit(EXIT_DAMAGED_LOG);
    }
    if interrupts > 0 {
        eprintln!(
            "bi3d-log: interrupted; {} is complete up to there: run again with --resume to go on",
            a.output.display()
        );
        std::process::exit(130);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_calibration_comes_from_the_projections() {
        let left = CameraInfo {
            p: [
                700.0, 0.0, 320.0, 0.0, 0.0, 700.0, 240.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            ..Default::default()
        };
        let right = CameraInfo {
            p: [
                700.0, 0.0, 330.0, -350.0, 0.0, 700.0, 240.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            ..Default::default()
        };
        let c = calibration_from(&left, &right).unwrap();
        assert_eq!(
            (c.focal_px, c.baseline_m, c.cx, c.cy, c.doffs),
            (700.0, 0.5, Some(320.0), Some(240.0), Some(10.0))
        );
        assert!(calibration_from(&left, &left).is_none(), "no baseline in P");
    }
}
