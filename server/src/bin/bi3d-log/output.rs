//! The output log: an MCAP file (zstd chunks, summary, statistics and indexes, as the `mcap`
//! crate's writer makes by default) with each answer as ROS 2 messages. A frame's messages share the
//! left picture's log time and end with its diagnostics message: a frame is in the file exactly
//! when its diagnostics are, which is what `--resume` keys on.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use anyhow::Context;
use bi3d_api::proto as pb;

use super::ros::{self, CameraInfo, Diagnostic, DisparityOut, Header, ImageOut};

pub struct DepthLog {
    writer: mcap::Writer<BufWriter<File>>,
    channels: HashMap<String, u16>,
    sequence: u32,
}

/// One message of the output, not yet written.
pub struct Outgoing {
    pub topic: String,
    pub schema: &'static str,
    pub data: Vec<u8>,
}

impl DepthLog {
    pub fn create(path: &Path) -> anyhow::Result<DepthLog> {
        let file = File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("ros2")
            .library(concat!("bi3d-log/", env!("CARGO_PKG_VERSION")))
            // compress on the writing thread: a server on the same machine needs the cores
            .compression_threads(0)
            .create(BufWriter::with_capacity(1 << 20, file))?;
        Ok(DepthLog {
            writer,
            channels: HashMap::new(),
            sequence: 0,
        })
    }

    fn channel(
        &mut self,
        topic: &str,
        schema_name: &str,
        schema_encoding: &str,
        schema_data: &[u8],
        message_encoding: &str,
    ) -> anyhow::Result<u16> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let schema = self
            .writer
            .add_schema(schema_name, schema_encoding, schema_data)?;
        let id = self
            .writer
            .add_channel(schema, topic, message_encoding, &BTreeMap::new())?;
        self.channels.insert(topic.to_string(), id);
        Ok(id)
    }

    /// Writes a message of one of the ROS 2 types of [`ros`].
    pub fn write(&mut self, m: &Outgoing, log_time: u64) -> anyhow::Result<()> {
        let id = self.channel(
            &m.topic,
            m.schema,
            "ros2msg",
            ros::schema_text(m.schema).as_bytes(),
            "cdr",
        )?;
        self.put(id, log_time, log_time, &m.data)
    }

    /// Copies a message of another log (an input topic, or a frame of the output being resumed)
    /// with its own schema, encoding and times.
    pub fn copy(&mut self, m: &mcap::Message<'_>) -> anyhow::Result<()> {
        let (name, encoding, data) = match &m.channel.schema {
            Some(s) => (s.name.as_str(), s.encoding.as_str(), &s.data[..]),
            None => ("", "", &[][..]),
        };
        let id = self.channel(
            &m.channel.topic,
            name,
            encoding,
            data,
            &m.channel.message_encoding,
        )?;
        self.put(id, m.log_time, m.publish_time, &m.data)
    }

    fn put(
        &mut self,
        channel_id: u16,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> anyhow::Result<()> {
        self.sequence = self.sequence.wrapping_add(1);
        self.writer.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id,
                sequence: self.sequence,
                log_time,
                publish_time,
            },
            data,
        )?;
        Ok(())
    }

    pub fn metadata(&mut self, name: &str, values: BTreeMap<String, String>) -> anyhow::Result<()> {
        self.writer.write_metadata(&mcap::records::Metadata {
            name: name.to_string(),
            metadata: values,
        })?;
        Ok(())
    }

    /// Writes the summary, the indexes and the footer.
    pub fn finish(mut self) -> anyhow::Result<()> {
        self.writer.finish()?;
        use std::io::Write as _;
        self.writer.into_inner().flush()?;
        Ok(())
    }
}

/// What a frame's messages need besides the answer.
pub struct FrameContext<'a> {
    pub prefix: &'a str,
    /// The left picture's header: every output message carries it.
    pub header: &'a Header,
    /// The left camera's info (the depth frame's), if the log has one.
    pub camera_info: Option<&'a CameraInfo>,
    /// The stream's calibration, if any: DisparityImage's f and T, and a camera info when the log
    /// has none.
    pub calibration: Option<&'a pb::Calibration>,
    pub sequence: u64,
}

fn array_of(a: &Option<pb::Array>, dtype: pb::ElementType) -> Option<(u32, u32, &[u8])> {
    let a = a.as_ref()?;
    let (h, w) = match a.shape.as_slice() {
        [h, w] => (*h, *w),
        _ => return None,
    };
    let size = match dtype {
        pb::ElementType::Float32 => 4,
        _ => 1,
    };
    (a.dtype == dtype as i32 && a.data.len() == (h as usize) * (w as usize) * size).then_some((
        w,
        h,
        &a.data[..],
    ))
}

/// The messages of an answered frame, diagnostics last: depth (32FC1 metres, REP 118), disparity
/// (DisparityImage), the binary mask (mono8: 255 closer than the plane, 128 undecided, 0 farther),
/// quantized levels (mono8 level index, 255 invalid), selective labels (mono8 0 farther, 1 inside,
/// 2 closer), the binary confidence (32FC1), the uncertainty (32FC1 px, and metres), the point
/// cloud (PointCloud2, when asked for), the depth frame's camera info.
pub fn answer_messages(ctx: &FrameContext<'_>, d: &pb::EstimateResponse) -> Vec<Outgoing> {
    let topic = |name: &str| format!("{}/{name}", ctx.prefix);
    let mode = pb::Mode::try_from(d.mode).unwrap_or(pb::Mode::Unspecified);
    let mut out = Vec::new();
    let mut image = |name: &str, encoding: &str, (width, height, data): (u32, u32, &[u8])| {
        out.push(Outgoing {
            topic: topic(name),
            schema: ros::IMAGE,
            data: ros::write_image(&ImageOut {
                header: ctx.header,
                width,
                height,
                encoding,
                data,
            }),
        })
    };
    if let Some(a) = array_of(&d.depth_m, pb::ElementType::Float32) {
        image("depth", "32FC1", a);
    }
    if let Some(labels) = array_of(&d.labels, pb::ElementType::Uint8) {
        match mode {
            pb::Mode::Binary => {
                let mask: Vec<u8> = labels
                    .2
                    .iter()
                    .map(|&l| match l {
                        1 => 255,
                        2 => 128,
                        _ => 0,
                    })
                    .collect();
                image("mask", "mono8", (labels.0, labels.1, &mask));
            }
            pb::Mode::Quantized => image("levels", "mono8", labels),
            pb::Mode::Selective => image("labels", "mono8", labels),
            _ => {} // full mode: every pixel is inside its range
        }
    }
    if let Some(a) = array_of(&d.confidence, pb::ElementType::Float32) {
        image("confidence", "32FC1", a);
    }
    if let Some(a) = array_of(&d.uncertainty, pb::ElementType::Float32) {
        image("uncertainty", "32FC1", a);
    }
    if let Some(a) = array_of(&d.uncertainty_m, pb::ElementType::Float32) {
        image("depth_uncertainty", "32FC1", a);
    }
    if let Some((width, height, data)) = array_of(&d.disparity, pb::ElementType::Float32) {
        let (min, max, step) = disparity_range(d);
        let (f, t) = ctx
            .calibration
            .map_or((0.0, 0.0), |c| (c.focal_px as f32, c.baseline_m as f32));
        out.push(Outgoing {
            topic: topic("disparity"),
            schema: ros::DISPARITY,
            data: ros::write_disparity(&DisparityOut {
                image: ImageOut {
                    header: ctx.header,
                    width,
                    height,
                    encoding: "32FC1",
                    data,
                },
                f,
                t,
                min_disparity: min,
                max_disparity: max,
                delta_d: step,
            }),
        });
    }
    if let (Some(points), Some(colors)) = (&d.points, &d.colors) {
        let n = points.shape.first().copied().unwrap_or(0) as usize;
        if points.data.len() == n * 12 && colors.data.len() == n * 3 {
            out.push(Outgoing {
                topic: topic("points"),
                schema: ros::POINT_CLOUD,
                data: ros::write_point_cloud(&ros::PointsOut {
                    header: ctx.header,
                    xyz: &points.data,
                    rgb: &colors.data,
                }),
            });
        }
    }
    if let Some(info) = depth_camera_info(ctx, d.width, d.height) {
        out.push(Outgoing {
            topic: topic("camera_info"),
            schema: ros::CAMERA_INFO,
            data: ros::write_camera_info(&info),
        });
    }
    let mut values = vec![
        ("sequence".to_string(), ctx.sequence.to_string()),
        (
            "mode".to_string(),
            mode.as_str_name()
                .trim_start_matches("MODE_")
                .to_ascii_lowercase(),
        ),
        ("planes_px".to_string(), join(&d.planes_px)),
    ];
    if !d.head.is_empty() {
        values.push(("head".into(), d.head.clone()));
    }
    if let Some(t) = &d.timings {
        values.push(("server_total_ms".into(), format!("{:.1}", t.total_ms)));
    }
    if let Some(b) = &d.budget {
        values.push(("budget_ms".into(), format!("{:.1}", b.budget_ms)));
        values.push(("budget_actual_ms".into(), format!("{:.1}", b.actual_ms)));
        values.push(("budget_planes_used".into(), b.planes_used.to_string()));
    }
    if let Some(a) = &d.adaptive {
        values.push(("adaptive_extended".into(), a.extended.to_string()));
        values.push((
            "adaptive_crossing_fraction".into(),
            format!("{:.4}", a.crossing_fraction),
        ));
    }
    out.push(diagnostics(ctx, 0, "answered", &values));
    out
}

/// A refused frame: its diagnostics alone, level ERROR, with the service's code and message.
pub fn refused_messages(ctx: &FrameContext<'_>, e: &pb::FrameError) -> Vec<Outgoing> {
    let values = [
        ("sequence".to_string(), ctx.sequence.to_string()),
        ("code".to_string(), e.code.clone()),
    ];
    vec![diagnostics(
        ctx,
        2,
        &format!("{}: {}", e.code, e.message),
        &values,
    )]
}

fn diagnostics(
    ctx: &FrameContext<'_>,
    level: u8,
    message: &str,
    values: &[(String, String)],
) -> Outgoing {
    Outgoing {
        topic: format!("{}/diagnostics", ctx.prefix),
        schema: ros::DIAGNOSTICS,
        data: ros::write_diagnostics(
            ctx.header,
            &[Diagnostic {
                level,
                name: "bi3d-log",
                message,
                values,
            }],
        ),
    }
}

fn join(v: &[u32]) -> String {
    v.iter().map(u32::to_string).collect::<Vec<_>>().join(",")
}

/// DisparityImage's min/max disparity and delta_d: the range the frame covered (selective, full,
/// adaptive) or its planes (quantized); delta_d the spacing of the planes it tested (the quantized
/// bin width; the continuous heads interpolate between planes at that spacing).
fn disparity_range(d: &pb::EstimateResponse) -> (f32, f32, f32) {
    if let Some(r) = d.range.as_ref().filter(|r| r.max_px > 0) {
        return (r.min_px as f32, r.max_px as f32, r.step_px.max(1) as f32);
    }
    let p = &d.planes_px;
    let step = p
        .windows(2)
        .map(|w| w[1].saturating_sub(w[0]))
        .min()
        .unwrap_or(1)
        .max(1);
    match (p.first(), p.last()) {
        (Some(&a), Some(&b)) => (a as f32, b as f32, step as f32),
        _ => (0.0, 0.0, 1.0),
    }
}

/// The depth image's camera: the left camera's info as logged, stamped as the frame; without one,
/// a pinhole camera from the stream's calibration (principal point at the image centre unless given).
fn depth_camera_info(ctx: &FrameContext<'_>, width: u32, height: u32) -> Option<CameraInfo> {
    if let Some(info) = ctx.camera_info {
        return Some(CameraInfo {
            header: ctx.header.clone(),
            ..info.clone()
        });
    }
    let c = ctx.calibration?;
    let f = c.focal_px;
    let cx = c.cx.unwrap_or(width as f64 / 2.0);
    let cy = c.cy.unwrap_or(height as f64 / 2.0);
    Some(CameraInfo {
        header: ctx.header.clone(),
        width,
        height,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: [f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [f, 0.0, cx, 0.0, 0.0, f, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        ..CameraInfo::default()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn array(h: u32, w: u32, dtype: pb::ElementType, data: Vec<u8>) -> Option<pb::Array> {
        Some(pb::Array {
            shape: vec![h, w],
            dtype: dtype as i32,
            data,
        })
    }

    #[test]
    fn a_binary_answer_is_a_mask_and_a_confidence_then_diagnostics() {
        let header = Header::default();
        let ctx = FrameContext {
            prefix: "/bi3d",
            header: &header,
            camera_info: None,
            calibration: None,
            sequence: 3,
        };
        let d = pb::EstimateResponse {
            mode: pb::Mode::Binary as i32,
            width: 2,
            height: 1,
            labels: array(1, 2, pb::ElementType::Uint8, vec![1, 2]),
            confidence: array(
                1,
                2,
                pb::ElementType::Float32,
                [0.9f32, 0.5].iter().flat_map(|v| v.to_le_bytes()).collect(),
            ),
            ..Default::default()
        };
        let out = answer_messages(&ctx, &d);
        let topics: Vec<&str> = out.iter().map(|m| m.topic.as_str()).collect();
        assert_eq!(
            topics,
            ["/bi3d/mask", "/bi3d/confidence", "/bi3d/diagnostics"]
        );
        let mask = ros::read_image(&out[0].data).unwrap();
        let ros::Pixels::Raw { data, encoding, .. } = mask.pixels else {
            panic!()
        };
        assert_eq!((encoding.as_str(), data), ("mono8", &[255u8, 128][..]));
    }

    #[test]
    fn a_metric_answer_has_depth_disparity_and_the_camera() {
        let header = Header::default();
        let calib = pb::Calibration {
            focal_px: 700.0,
            baseline_m: 0.5,
            ..Default::default()
        };
        let ctx = FrameContext {
            prefix: "/d",
            header: &header,
            camera_info: None,
            calibration: Some(&calib),
            sequence: 0,
        };
        let f = |v: f32| array(1, 1, pb::ElementType::Float32, v.to_le_bytes().to_vec());
        let d = pb::EstimateResponse {
            mode: pb::Mode::Full as i32,
            width: 1,
            height: 1,
            disparity: f(35.0),
            depth_m: f(10.0),
            uncertainty: f(0.5),
            range: Some(pb::Range {
                min_px: 0,
                max_px: 192,
                step_px: 3,
            }),
            ..Default::default()
        };
        let out = answer_messages(&ctx, &d);
        let topics: Vec<&str> = out.iter().map(|m| m.topic.as_str()).collect();
        assert_eq!(
            topics,
            [
                "/d/depth",
                "/d/uncertainty",
                "/d/disparity",
                "/d/camera_info",
                "/d/diagnostics"
            ]
        );
        let info = ros::read_camera_info(&out[3].data).unwrap();
        assert_eq!((info.k[0], info.k[2], info.p[6]), (700.0, 0.5, 0.5));
        assert_eq!(disparity_range(&d), (0.0, 192.0, 3.0));
    }
}
