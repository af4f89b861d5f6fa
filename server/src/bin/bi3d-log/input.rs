//! The input log: an MCAP file or a rosbag2 folder (its `metadata.yaml` names the MCAP files, read
//! in order), its topics, which of them are the stereo pair's images and camera infos, and the
//! pictures turned into the gRPC `Image` the service takes.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context};
use bi3d_api::proto as pb;
use prost::Message as _;

use super::ros::{self, CameraInfo, Picture, Pixels};

/// How a topic's messages are laid out, from its schema name and message encoding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Schema {
    RosImage,
    RosCompressedImage,
    RosCameraInfo,
    FoxgloveRawImage,
    FoxgloveCompressedImage,
    FoxgloveCalibration,
    FoxgloveRawImagePb,
    FoxgloveCompressedImagePb,
    FoxgloveCalibrationPb,
}

impl Schema {
    pub fn of(schema_name: &str, message_encoding: &str) -> Option<Schema> {
        use Schema::*;
        Some(match (message_encoding, schema_name) {
            ("cdr", ros::IMAGE) => RosImage,
            ("cdr", ros::COMPRESSED_IMAGE) => RosCompressedImage,
            ("cdr", ros::CAMERA_INFO) => RosCameraInfo,
            ("cdr", "foxglove_msgs/msg/RawImage") => FoxgloveRawImage,
            ("cdr", "foxglove_msgs/msg/CompressedImage") => FoxgloveCompressedImage,
            ("cdr", "foxglove_msgs/msg/CameraCalibration") => FoxgloveCalibration,
            ("protobuf", "foxglove.RawImage") => FoxgloveRawImagePb,
            ("protobuf", "foxglove.CompressedImage") => FoxgloveCompressedImagePb,
            ("protobuf", "foxglove.CameraCalibration") => FoxgloveCalibrationPb,
            _ => return None,
        })
    }

    pub fn is_image(self) -> bool {
        !self.is_camera_info()
    }

    pub fn is_camera_info(self) -> bool {
        matches!(
            self,
            Schema::RosCameraInfo | Schema::FoxgloveCalibration | Schema::FoxgloveCalibrationPb
        )
    }
}

/// A picture decoded from a message of an image topic; owns its bytes (protobuf decodes copy).
pub struct OwnedPicture {
    pub header: ros::Header,
    pub image: Result<pb::Image, String>,
}

/// Decodes an image message of `schema` into its header and the gRPC image.
pub fn picture(schema: Schema, data: &[u8]) -> anyhow::Result<OwnedPicture> {
    let owned = |p: Picture<'_>| OwnedPicture {
        image: to_image(&p.pixels),
        header: p.header,
    };
    let stamp = ros::foxglove_pb::Timestamp::stamp;
    Ok(match schema {
        Schema::RosImage => owned(ros::read_image(data)?),
        Schema::RosCompressedImage => owned(ros::read_compressed_image(data)?),
        Schema::FoxgloveRawImage => owned(ros::read_foxglove_raw_image(data)?),
        Schema::FoxgloveCompressedImage => owned(ros::read_foxglove_compressed_image(data)?),
        Schema::FoxgloveRawImagePb => {
            let m = ros::foxglove_pb::RawImage::decode(data)?;
            owned(Picture {
                header: ros::Header {
                    stamp: stamp(&m.timestamp),
                    frame_id: m.frame_id.clone(),
                },
                pixels: Pixels::Raw {
                    width: m.width,
                    height: m.height,
                    encoding: m.encoding.clone(),
                    big_endian: false,
                    step: m.step,
                    data: &m.data,
                },
            })
        }
        Schema::FoxgloveCompressedImagePb => {
            let m = ros::foxglove_pb::CompressedImage::decode(data)?;
            owned(Picture {
                header: ros::Header {
                    stamp: stamp(&m.timestamp),
                    frame_id: m.frame_id.clone(),
                },
                pixels: Pixels::Encoded {
                    format: m.format.clone(),
                    data: &m.data,
                },
            })
        }
        other => bail!("{other:?} is not an image schema"),
    })
}

/// Decodes a camera-info message of `schema`.
pub fn camera_info(schema: Schema, data: &[u8]) -> anyhow::Result<CameraInfo> {
    Ok(match schema {
        Schema::RosCameraInfo => ros::read_camera_info(data)?,
        Schema::FoxgloveCalibration => ros::read_foxglove_calibration(data)?,
        Schema::FoxgloveCalibrationPb => {
            let m = ros::foxglove_pb::CameraCalibration::decode(data)?;
            let fixed = |v: &[f64], name: &str, n: usize| -> anyhow::Result<Vec<f64>> {
                anyhow::ensure!(
                    v.len() == n,
                    "CameraCalibration.{name} has {} values, not {n}",
                    v.len()
                );
                Ok(v.to_vec())
            };
            CameraInfo {
                header: ros::Header {
                    stamp: ros::foxglove_pb::Timestamp::stamp(&m.timestamp),
                    frame_id: m.frame_id.clone(),
                },
                width: m.width,
                height: m.height,
                distortion_model: m.distortion_model.clone(),
                k: fixed(&m.k, "K", 9)?.try_into().expect("9 values"),
                r: fixed(&m.r, "R", 9)?.try_into().expect("9 values"),
                p: fixed(&m.p, "P", 12)?.try_into().expect("12 values"),
                d: m.d,
                ..CameraInfo::default()
            }
        }
        other => bail!("{other:?} is not a camera-info schema"),
    })
}

/// The gRPC image for a log's picture: 8-bit gray, RGB and BGR as they are (row stride kept), the
/// alpha of RGBA/BGRA dropped, 16-bit gray scaled to 8 bits (`round(v * 255 / 65535)`, the scaling
/// the service applies to a 16-bit PNG), PNG and JPEG bytes passed on for the service to decode.
pub fn to_image(p: &Pixels<'_>) -> Result<pb::Image, String> {
    let raw = |width, height, format: pb::PixelFormat, row_stride, data: Vec<u8>| pb::Image {
        data: Some(pb::image::Data::Raw(pb::RawImage {
            width,
            height,
            format: format as i32,
            row_stride,
            data,
        })),
    };
    match p {
        Pixels::Encoded { format, data } => {
            let f = format.to_ascii_lowercase();
            if f.contains("png") || f.contains("jpeg") || f.contains("jpg") {
                Ok(pb::Image {
                    data: Some(pb::image::Data::Encoded(data.to_vec())),
                })
            } else {
                Err(format!("compressed format {format:?} is not png or jpeg"))
            }
        }
        Pixels::Raw {
            width,
            height,
            encoding,
            big_endian,
            step,
            data,
        } => {
            let (w, h, stride) = (*width as usize, *height as usize, *step as usize);
            let rows = |bpp: usize| -> Result<(), String> {
                if stride < w * bpp || data.len() < stride * h.saturating_sub(1) + w * bpp {
                    Err(format!(
                        "{encoding} image of {w}x{h} with step {stride} needs {} bytes, has {}",
                        stride * h.saturating_sub(1) + w * bpp,
                        data.len()
                    ))
                } else {
                    Ok(())
                }
            };
            match encoding.as_str() {
                "mono8" | "8UC1" => Ok(raw(*width, *height, pb::PixelFormat::Gray8, *step, data.to_vec())),
                "rgb8" => Ok(raw(*width, *height, pb::PixelFormat::Rgb8, *step, data.to_vec())),
                "bgr8" | "8UC3" => Ok(raw(*width, *height, pb::PixelFormat::Bgr8, *step, data.to_vec())),
                "rgba8" | "bgra8" | "8UC4" => {
                    rows(4)?;
                    let mut out = Vec::with_capacity(w * h * 3);
                    for y in 0..h {
                        for px in data[y * stride..y * stride + w * 4].chunks_exact(4) {
                            out.extend_from_slice(&px[..3]);
                        }
                    }
                    let format = if encoding == "rgba8" {
                        pb::PixelFormat::Rgb8
                    } else {
                        pb::PixelFormat::Bgr8
                    };
                    Ok(raw(*width, *height, format, 0, out))
                }
                "mono16" | "16UC1" => {
                    rows(2)?;
                    let mut out = Vec::with_capacity(w * h);
                    for y in 0..h {
                        for px in data[y * stride..y * stride + w * 2].chunks_exact(2) {
                            let v = if *big_endian {
                                u16::from_be_bytes([px[0], px[1]])
                            } else {
                                u16::from_le_bytes([px[0], px[1]])
                            };
                            out.push(((v as u32 * 255 + 32767) / 65535) as u8);
                        }
                    }
                    Ok(raw(*width, *height, pb::PixelFormat::Gray8, 0, out))
                }
                other => Err(format!(
                    "image encoding {other:?} is not supported (mono8, mono16, rgb8, bgr8, rgba8, bgra8)"
                )),
            }
        }
    }
}

/// The MCAP files of a log: the file itself, or a rosbag2 folder's files in the order its
/// `metadata.yaml` lists them (`relative_file_paths`), or its `*.mcap` files sorted by name.
pub fn log_files(path: &Path) -> anyhow::Result<Vec<PathBuf>> {
    if !path.is_dir() {
        anyhow::ensure!(path.exists(), "input {} does not exist", path.display());
        return Ok(vec![path.to_path_buf()]);
    }
    let meta = path.join("metadata.yaml");
    let mut files = Vec::new();
    if let Ok(text) = std::fs::read_to_string(&meta) {
        if let Some(id) = yaml_scalar(&text, "storage_identifier") {
            anyhow::ensure!(
                id == "mcap",
                "{}: storage_identifier is {id:?}; only rosbag2's MCAP storage is read (convert with `ros2 bag convert`)",
                meta.display()
            );
        }
        files = yaml_list(&text, "relative_file_paths")
            .into_iter()
            .map(|f| path.join(f))
            .collect();
    }
    if files.is_empty() {
        files = std::fs::read_dir(path)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
            .collect();
        files.sort();
    }
    anyhow::ensure!(
        !files.is_empty(),
        "{}: no MCAP files in the folder",
        path.display()
    );
    for f in &files {
        anyhow::ensure!(
            f.exists(),
            "{}: listed in metadata.yaml but missing",
            f.display()
        );
    }
    Ok(files)
}

/// `key: value` anywhere in a YAML text (rosbag2's metadata has each key once).
fn yaml_scalar<'a>(text: &'a str, key: &str) -> Option<&'a str> {
    text.lines().find_map(|l| {
        let rest = l.trim_start().strip_prefix(key)?.strip_prefix(':')?;
        Some(rest.trim().trim_matches(|c| c == '"' || c == '\''))
    })
}

/// The items of the block list under `key:` (`- item` lines deeper than the key).
fn yaml_list(text: &str, key: &str) -> Vec<String> {
    let mut lines = text.lines();
    let Some(indent) = lines.by_ref().find_map(|l| {
        let t = l.trim_start();
        (t.strip_prefix(key)?.trim() == ":").then(|| l.len() - t.len())
    }) else {
        return Vec::new();
    };
    lines
        .map_while(|l| {
            let t = l.trim_start();
            let item = t.strip_prefix("- ")?;
            (l.len() - t.len() >= indent).then(|| {
                item.trim()
                    .trim_matches(|c| c == '"' || c == '\'')
                    .to_string()
            })
        })
        .collect()
}

/// A topic of the log with how to read it and, from a summary, how many messages it has.
#[derive(Clone, Debug)]
pub struct Topic {
    pub name: String,
    pub schema_name: String,
    pub encoding: String,
    pub messages: Option<u64>,
}

/// The topics a file's summary section lists with their message counts; None when the file has
/// no summary (a recording cut short).
pub fn summary_topics(path: &Path) -> anyhow::Result<Option<Vec<Topic>>> {
    use std::collections::HashMap;
    use std::io::{Seek, SeekFrom};
    let mut f = std::fs::File::open(path)?;
    let len = f.metadata()?.len();
    const FOOTER: u64 = 1 + 8 + 20 + 8;
    if len < FOOTER + 8 {
        return Ok(None);
    }
    let mut tail = [0u8; FOOTER as usize];
    f.seek(SeekFrom::End(-(FOOTER as i64)))?;
    f.read_exact(&mut tail)?;
    if &tail[29..] != mcap::MAGIC || tail[0] != 0x02 {
        return Ok(None);
    }
    let summary_start = u64::from_le_bytes(tail[9..17].try_into().expect("8 bytes"));
    if summary_start == 0 || summary_start >= len - FOOTER {
        return Ok(None);
    }
    let mut summary = vec![0u8; (len - FOOTER - summary_start) as usize];
    f.seek(SeekFrom::Start(summary_start))?;
    f.read_exact(&mut summary)?;
    let (mut schemas, mut channels, mut counts) = (HashMap::new(), Vec::new(), None);
    let mut at = 0usize;
    while at + 9 <= summary.len() {
        let op = summary[at];
        let n = u64::from_le_bytes(summary[at + 1..at + 9].try_into().expect("8 bytes")) as usize;
        let body = summary
            .get(at + 9..at + 9 + n)
            .context("summary record cut short")?;
        match mcap::parse_record(op, body)? {
            mcap::records::Record::Schema { header, .. } => {
                schemas.insert(header.id, header.name);
            }
            mcap::records::Record::Channel(c) => channels.push(c),
            mcap::records::Record::Statistics(s) => counts = Some(s.channel_message_counts),
            _ => {}
        }
        at += 9 + n;
    }
    Ok(Some(
        channels
            .into_iter()
            .map(|c| Topic {
                schema_name: schemas.get(&c.schema_id).cloned().unwrap_or_default(),
                messages: counts.as_ref().map(|m| m.get(&c.id).copied().unwrap_or(0)),
                name: c.topic,
                encoding: c.message_encoding,
            })
            .collect(),
    ))
}

/// Counts the bytes a reader has handed out: where in the file a read failed.
pub struct Counted<R> {
    inner: R,
    pub bytes: Arc<std::sync::atomic::AtomicU64>,
}

impl<R: Read> Read for Counted<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.bytes
            .fetch_add(n as u64, std::sync::atomic::Ordering::Relaxed);
        Ok(n)
    }
}

/// The messages of a log's files, in file order, with the place of a failure.
pub struct LogMessages {
    files: Vec<PathBuf>,
    next_file: usize,
    current: Option<(
        PathBuf,
        mcap::io::MessageReader<Counted<std::io::BufReader<std::fs::File>>>,
    )>,
    bytes: Arc<std::sync::atomic::AtomicU64>,
    pub read: u64,
    last_log_time: Option<u64>,
}

/// Where and why a log could not be read to its end.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {what} (read to byte {at} of {len}) after {messages} messages{last}; the frames before it were written")]
pub struct LogError {
    pub file: String,
    pub what: String,
    pub at: u64,
    pub len: u64,
    pub messages: u64,
    pub last: String,
}

impl LogMessages {
    pub fn new(files: Vec<PathBuf>) -> Self {
        LogMessages {
            files,
            next_file: 0,
            current: None,
            bytes: Arc::default(),
            read: 0,
            last_log_time: None,
        }
    }
}

impl Iterator for LogMessages {
    type Item = Result<mcap::Message<'static>, LogError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if self.current.is_none() {
                let path = self.files.get(self.next_file)?.clone();
                self.next_file += 1;
                self.bytes.store(0, std::sync::atomic::Ordering::Relaxed);
                let file = match std::fs::File::open(&path) {
                    Ok(f) => f,
                    Err(e) => return Some(Err(self.error(&path, format!("cannot open: {e}")))),
                };
                let counted = Counted {
                    inner: std::io::BufReader::with_capacity(1 << 20, file),
                    bytes: self.bytes.clone(),
                };
                self.current = Some((path, mcap::io::MessageReader::new(counted)));
            }
            let (path, reader) = self.current.as_mut().expect("a file is open");
            match reader.next() {
                Some(Ok(m)) => {
                    self.read += 1;
                    self.last_log_time = Some(m.log_time);
                    return Some(Ok(m));
                }
                Some(Err(e)) => {
                    let path = path.clone();
                    let what = match e {
                        mcap::McapError::UnexpectedEof => "truncated: the file ends inside a record or a chunk, or before its footer".to_string(),
                        mcap::McapError::UnsupportedCompression(c) => format!(
                            "chunks compressed with {c:?}, which this build does not read (zstd, lz4 or uncompressed; Foxglove's mcap CLI, `mcap compress`, rewrites a file with zstd)"
                        ),
                        other => format!("corrupt: {other}"),
                    };
                    self.current = None;
                    self.next_file = self.files.len();
                    return Some(Err(self.error(&path, what)));
                }
                None => self.current = None,
            }
        }
    }
}

impl LogMessages {
    fn error(&self, path: &Path, what: String) -> LogError {
        LogError {
            file: path.display().to_string(),
            what,
            at: self.bytes.load(std::sync::atomic::Ordering::Relaxed),
            len: std::fs::metadata(path).map(|m| m.len()).unwrap_or(0),
            messages: self.read,
            last: self
                .last_log_time
                .map(|t| {
                    format!(
                        ", the last at log time {}.{:09} s",
                        t / 1_000_000_000,
                        t % 1_000_000_000
                    )
                })
                .unwrap_or_default(),
        }
    }
}

/// The topics of a log: from its files' summaries, or (a file without one) from the channels of
/// its first `scan` messages.
pub fn topics(files: &[PathBuf], scan: usize) -> Vec<Topic> {
    let mut all: Vec<Topic> = Vec::new();
    let mut add = |t: Topic| match all.iter_mut().find(|a| a.name == t.name) {
        Some(a) => {
            a.messages = match (a.messages, t.messages) {
                (Some(x), Some(y)) => Some(x + y),
                _ => None,
            }
        }
        None => all.push(t),
    };
    for f in files {
        match summary_topics(f) {
            Ok(Some(ts)) => ts.into_iter().for_each(&mut add),
            _ => {
                let mut seen = std::collections::BTreeMap::new();
                for m in LogMessages::new(vec![f.clone()])
                    .take(scan)
                    .map_while(Result::ok)
                {
                    seen.entry(m.channel.topic.clone())
                        .or_insert_with(|| Topic {
                            name: m.channel.topic.clone(),
                            schema_name: m
                                .channel
                                .schema
                                .as_ref()
                                .map(|s| s.name.clone())
                                .unwrap_or_default(),
                            encoding: m.channel.message_encoding.clone(),
                            messages: None,
                        });
                }
                seen.into_values().for_each(&mut add);
            }
        }
    }
    all
}

/// The four topics a run reads.
#[derive(Clone, Debug, PartialEq)]
pub struct Chosen {
    pub left: String,
    pub right: String,
    pub left_info: Option<String>,
    pub right_info: Option<String>,
}

/// Picks the stereo pair's topics: those given, else the one image topic whose name has `left`
/// and the one with `right` (preferring rectified ones, `rect` in the name, when there are several);
/// each image's camera info is the given topic, else its sibling `camera_info` (ROS's layout,
/// `/cam/left/image_rect` -> `/cam/left/camera_info`), else the one camera-info topic naming its side.
pub fn choose(
    topics: &[Topic],
    left: Option<&str>,
    right: Option<&str>,
    left_info: Option<&str>,
    right_info: Option<&str>,
) -> anyhow::Result<Chosen> {
    let schema = |t: &Topic| Schema::of(&t.schema_name, &t.encoding);
    let images: Vec<&Topic> = topics
        .iter()
        .filter(|t| schema(t).is_some_and(Schema::is_image))
        .collect();
    let infos: Vec<&Topic> = topics
        .iter()
        .filter(|t| schema(t).is_some_and(Schema::is_camera_info))
        .collect();
    let listing = || {
        topics
            .iter()
            .map(|t| format!("{} ({})", t.name, t.schema_name))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let pick = |given: Option<&str>, side: &str| -> anyhow::Result<String> {
        if let Some(g) = given {
            let t = topics.iter().find(|t| t.name == g).with_context(|| {
                format!("--{side} {g}: no such topic; the log has {}", listing())
            })?;
            anyhow::ensure!(
                schema(t).is_some_and(Schema::is_image),
                "--{side} {g}: {} ({}) is not an image type this tool reads",
                t.schema_name,
                t.encoding
            );
            return Ok(g.to_string());
        }
        let named: Vec<&&Topic> = images
            .iter()
            .filter(|t| t.name.to_ascii_lowercase().contains(side))
            .collect();
        let rect: Vec<&&Topic> = named
            .iter()
            .copied()
            .filter(|t| t.name.contains("rect"))
            .collect();
        match (named.as_slice(), rect.as_slice()) {
            ([one], _) | (_, [one]) => Ok(one.name.clone()),
            _ => bail!(
                "cannot tell the {side} image topic ({} candidates); name it with --{side}. Image topics: {}",
                named.len(),
                images.iter().map(|t| t.name.as_str()).collect::<Vec<_>>().join(", ")
            ),
        }
    };
    let left = pick(left, "left")?;
    let right = pick(right, "right")?;
    anyhow::ensure!(left != right, "left and right are the same topic {left}");
    let info = |given: Option<&str>, image: &str, side: &str| -> anyhow::Result<Option<String>> {
        if let Some(g) = given {
            anyhow::ensure!(
                infos.iter().any(|t| t.name == g),
                "--{side}-info {g}: not a camera-info topic of the log"
            );
            return Ok(Some(g.to_string()));
        }
        let sibling = match image.rsplit_once('/') {
            Some((dir, _)) => format!("{dir}/camera_info"),
            None => "camera_info".into(),
        };
        if infos.iter().any(|t| t.name == sibling) {
            return Ok(Some(sibling));
        }
        let named: Vec<&&Topic> = infos
            .iter()
            .filter(|t| t.name.to_ascii_lowercase().contains(side))
            .collect();
        Ok(match named.as_slice() {
            [one] => Some(one.name.clone()),
            _ => None,
        })
    };
    Ok(Chosen {
        left_info: info(left_info, &left, "left")?,
        right_info: info(right_info, &right, "right")?,
        left,
        right,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn topic(name: &str, schema: &str) -> Topic {
        Topic {
            name: name.into(),
            schema_name: schema.into(),
            encoding: if schema.starts_with("foxglove.") {
                "protobuf"
            } else {
                "cdr"
            }
            .into(),
            messages: None,
        }
    }

    #[test]
    fn the_pair_and_its_camera_infos_are_found_by_name() {
        let topics = [
            topic("/stereo/left/image_raw", ros::IMAGE),
            topic("/stereo/left/image_rect", ros::IMAGE),
            topic("/stereo/right/image_rect", ros::IMAGE),
            topic("/stereo/left/camera_info", ros::CAMERA_INFO),
            topic("/stereo/right/camera_info", ros::CAMERA_INFO),
            topic("/imu", "sensor_msgs/msg/Imu"),
        ];
        let c = choose(&topics, None, None, None, None).unwrap();
        assert_eq!(c.left, "/stereo/left/image_rect");
        assert_eq!(c.right, "/stereo/right/image_rect");
        assert_eq!(c.left_info.as_deref(), Some("/stereo/left/camera_info"));
        assert_eq!(c.right_info.as_deref(), Some("/stereo/right/camera_info"));
        let e = choose(&topics, Some("/imu"), None, None, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("not an image type"), "{e}");
        let e = choose(&topics[..1], None, None, None, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("--right"), "{e}");
    }

    #[test]
    fn foxglove_protobuf_topics_count_as_images() {
        let topics = [
            topic("left_cam", "foxglove.CompressedImage"),
            topic("right_cam", "foxglove.RawImage"),
            topic("left_calibration", "foxglove.CameraCalibration"),
        ];
        let c = choose(&topics, None, None, None, None).unwrap();
        assert_eq!(
            (c.left.as_str(), c.right.as_str()),
            ("left_cam", "right_cam")
        );
        assert_eq!(c.left_info.as_deref(), Some("left_calibration"));
        assert_eq!(c.right_info, None);
    }

    #[test]
    fn raw_encodings_become_service_pixels() {
        let rgba = [1u8, 2, 3, 255, 4, 5, 6, 255];
        let img = to_image(&Pixels::Raw {
            width: 2,
            height: 1,
            encoding: "rgba8".into(),
            big_endian: false,
            step: 8,
            data: &rgba,
        })
        .unwrap();
        let Some(pb::image::Data::Raw(r)) = img.data else {
            panic!("raw")
        };
        assert_eq!(
            (r.format, r.data),
            (pb::PixelFormat::Rgb8 as i32, vec![1, 2, 3, 4, 5, 6])
        );
        let mono16 = [0xff, 0xff, 0x00, 0x80];
        let img = to_image(&Pixels::Raw {
            width: 2,
            height: 1,
            encoding: "mono16".into(),
            big_endian: true,
            step: 4,
            data: &mono16,
        })
        .unwrap();
        let Some(pb::image::Data::Raw(r)) = img.data else {
            panic!("raw")
        };
        assert_eq!(r.data, vec![255, 0]);
        let short = to_image(&Pixels::Raw {
            width: 4,
            height: 2,
            encoding: "mono16".into(),
            big_endian: false,
            step: 8,
            data: &mono16,
        });
        assert!(short.unwrap_err().contains("needs 16 bytes"));
        assert!(to_image(&Pixels::Encoded {
            format: "webp".into(),
            data: &[]
        })
        .is_err());
        assert!(to_image(&Pixels::Raw {
            width: 1,
            height: 1,
            encoding: "yuv422".into(),
            big_endian: false,
            step: 2,
            data: &[0, 0]
        })
        .is_err());
    }

    #[test]
    fn rosbag2_metadata_lists_its_files() {
        let text = "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n  relative_file_paths:\n    - drive_0.mcap\n    - \"drive_1.mcap\"\n  duration:\n    nanoseconds: 1\n";
        assert_eq!(yaml_scalar(text, "storage_identifier"), Some("mcap"));
        assert_eq!(
            yaml_list(text, "relative_file_paths"),
            vec!["drive_0.mcap", "drive_1.mcap"]
        );
        assert!(yaml_list(text, "files").is_empty());
    }
}
