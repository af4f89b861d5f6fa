//! The message types the log tool reads and writes, CDR-encoded as ROS 2 does, with their `ros2msg`
//! schema texts (a definition, then each type it uses after a `===` line and `MSG: pkg/Name`, as
//! rosbag2 writes them), plus the Foxglove image schemas in both their ros2msg and protobuf forms.
//! Field order is the wire format: it follows the `.msg` files of `sensor_msgs`, `stereo_msgs`,
//! `diagnostic_msgs` (ROS 2 Humble and later) and `foxglove_msgs` exactly.

use super::cdr::{CdrError, CdrReader, CdrWriter};

/// `builtin_interfaces/Time`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Stamp {
    pub sec: i32,
    pub nanosec: u32,
}

impl Stamp {
    pub fn ns(&self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }
}

/// `std_msgs/Header`: when and in which frame a picture was taken.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Header {
    pub stamp: Stamp,
    pub frame_id: String,
}

/// An input picture as the log holds it, before it is turned into the gRPC `Image`.
#[derive(Debug, PartialEq)]
pub enum Pixels<'a> {
    /// `sensor_msgs/Image` or `foxglove RawImage`: an encoding name (`rgb8`, `mono16`, ...), rows of
    /// `step` bytes.
    Raw {
        width: u32,
        height: u32,
        encoding: String,
        big_endian: bool,
        step: u32,
        data: &'a [u8],
    },
    /// `CompressedImage`: `format` as written (`png`, `jpeg`, `rgb8; jpeg compressed bgr8`).
    Encoded { format: String, data: &'a [u8] },
}

#[derive(Debug, PartialEq)]
pub struct Picture<'a> {
    pub header: Header,
    pub pixels: Pixels<'a>,
}

/// `sensor_msgs/RegionOfInterest`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Roi {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

/// `sensor_msgs/CameraInfo` (and Foxglove's `CameraCalibration`, which carries the same matrices):
/// K the intrinsics, R the rectifying rotation, P the projection of the rectified camera, whose
/// `P[3] = -fx * baseline` on a stereo pair's right camera.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: Roi,
}

/// `sensor_msgs/Image` to write: depth, masks, levels, confidences.
pub struct ImageOut<'a> {
    pub header: &'a Header,
    pub width: u32,
    pub height: u32,
    /// REP 118 names: `32FC1` (metres or px), `mono8`.
    pub encoding: &'a str,
    pub data: &'a [u8],
}

/// `stereo_msgs/DisparityImage`.
pub struct DisparityOut<'a> {
    pub image: ImageOut<'a>,
    /// Focal length, px, and baseline, m, of the rectified pair (0 when unknown).
    pub f: f32,
    pub t: f32,
    pub min_disparity: f32,
    pub max_disparity: f32,
    pub delta_d: f32,
}

/// `sensor_msgs/PointCloud2` of unordered points: x, y, z (float32, metres) and rgb (the colour's
/// 0x00RRGGBB bits as a float32, the layout RViz and Foxglove read), 16 bytes a point.
pub struct PointsOut<'a> {
    pub header: &'a Header,
    pub xyz: &'a [u8],
    pub rgb: &'a [u8],
}

/// One `diagnostic_msgs/DiagnosticStatus` in a `DiagnosticArray`.
pub struct Diagnostic<'a> {
    /// 0 OK, 1 WARN, 2 ERROR.
    pub level: u8,
    pub name: &'a str,
    pub message: &'a str,
    pub values: &'a [(String, String)],
}

fn header(r: &mut CdrReader<'_>) -> Result<Header, CdrError> {
    let stamp = stamp(r)?;
    Ok(Header {
        stamp,
        frame_id: r.string("header.frame_id")?,
    })
}

fn stamp(r: &mut CdrReader<'_>) -> Result<Stamp, CdrError> {
    Ok(Stamp {
        sec: r.i32("stamp.sec")?,
        nanosec: r.u32("stamp.nanosec")?,
    })
}

/// `sensor_msgs/msg/Image`.
pub fn read_image(data: &[u8]) -> Result<Picture<'_>, CdrError> {
    let mut r = CdrReader::new(data)?;
    let header = header(&mut r)?;
    let height = r.u32("height")?;
    let width = r.u32("width")?;
    let encoding = r.string("encoding")?;
    let big_endian = r.u8("is_bigendian")? != 0;
    let step = r.u32("step")?;
    let data = r.bytes("data")?;
    Ok(Picture {
        header,
        pixels: Pixels::Raw {
            width,
            height,
            encoding,
            big_endian,
            step,
            data,
        },
    })
}

/// `sensor_msgs/msg/CompressedImage`.
pub fn read_compressed_image(data: &[u8]) -> Result<Picture<'_>, CdrError> {
    let mut r = CdrReader::new(data)?;
    let header = header(&mut r)?;
    let format = r.string("format")?;
    let data = r.bytes("data")?;
    Ok(Picture {
        header,
        pixels: Pixels::Encoded { format, data },
    })
}

/// `foxglove_msgs/msg/RawImage`: timestamp, frame_id, width, height, encoding, step, data.
pub fn read_foxglove_raw_image(data: &[u8]) -> Result<Picture<'_>, CdrError> {
    let mut r = CdrReader::new(data)?;
    let header = header(&mut r)?;
    let width = r.u32("width")?;
    let height = r.u32("height")?;
    let encoding = r.string("encoding")?;
    let step = r.u32("step")?;
    let data = r.bytes("data")?;
    Ok(Picture {
        header,
        pixels: Pixels::Raw {
            width,
            height,
            encoding,
            big_endian: false,
            step,
            data,
        },
    })
}

/// `foxglove_msgs/msg/CompressedImage`: timestamp, frame_id, data, format.
pub fn read_foxglove_compressed_image(data: &[u8]) -> Result<Picture<'_>, CdrError> {
    let mut r = CdrReader::new(data)?;
    let header = header(&mut r)?;
    let data = r.bytes("data")?;
    let format = r.string("format")?;
    Ok(Picture {
        header,
        pixels: Pixels::Encoded { format, data },
    })
}

fn roi(r: &mut CdrReader<'_>) -> Result<Roi, CdrError> {
    Ok(Roi {
        x_offset: r.u32("roi.x_offset")?,
        y_offset: r.u32("roi.y_offset")?,
        height: r.u32("roi.height")?,
        width: r.u32("roi.width")?,
        do_rectify: r.bool("roi.do_rectify")?,
    })
}

/// `sensor_msgs/msg/CameraInfo`.
pub fn read_camera_info(data: &[u8]) -> Result<CameraInfo, CdrError> {
    let mut r = CdrReader::new(data)?;
    Ok(CameraInfo {
        header: header(&mut r)?,
        height: r.u32("height")?,
        width: r.u32("width")?,
        distortion_model: r.string("distortion_model")?,
        d: r.f64_seq("d")?,
        k: r.f64_array("k")?,
        r: r.f64_array("r")?,
        p: r.f64_array("p")?,
        binning_x: r.u32("binning_x")?,
        binning_y: r.u32("binning_y")?,
        roi: roi(&mut r)?,
    })
}

/// `foxglove_msgs/msg/CameraCalibration`: timestamp, frame_id, width, height, distortion_model, d,
/// k, r, p.
pub fn read_foxglove_calibration(data: &[u8]) -> Result<CameraInfo, CdrError> {
    let mut r = CdrReader::new(data)?;
    let header = header(&mut r)?;
    let width = r.u32("width")?;
    let height = r.u32("height")?;
    Ok(CameraInfo {
        header,
        width,
        height,
        distortion_model: r.string("distortion_model")?,
        d: r.f64_seq("d")?,
        k: r.f64_array("k")?,
        r: r.f64_array("r")?,
        p: r.f64_array("p")?,
        ..CameraInfo::default()
    })
}

fn write_header(w: &mut CdrWriter, h: &Header) {
    w.i32(h.stamp.sec);
    w.u32(h.stamp.nanosec);
    w.string(&h.frame_id);
}

fn write_image_fields(w: &mut CdrWriter, img: &ImageOut<'_>) {
    write_header(w, img.header);
    w.u32(img.height);
    w.u32(img.width);
    w.string(img.encoding);
    w.u8(0); // little-endian
    w.u32(if img.height == 0 {
        0
    } else {
        (img.data.len() / img.height as usize) as u32
    });
    w.bytes(img.data);
}

fn write_roi(w: &mut CdrWriter, roi: &Roi) {
    w.u32(roi.x_offset);
    w.u32(roi.y_offset);
    w.u32(roi.height);
    w.u32(roi.width);
    w.bool(roi.do_rectify);
}

pub fn write_image(img: &ImageOut<'_>) -> Vec<u8> {
    let mut w = CdrWriter::with_capacity(img.data.len());
    write_image_fields(&mut w, img);
    w.finish()
}

pub fn write_disparity(d: &DisparityOut<'_>) -> Vec<u8> {
    let mut w = CdrWriter::with_capacity(d.image.data.len());
    write_header(&mut w, d.image.header);
    write_image_fields(&mut w, &d.image);
    w.f32(d.f);
    w.f32(d.t);
    write_roi(
        &mut w,
        &Roi {
            height: d.image.height,
            width: d.image.width,
            ..Roi::default()
        },
    );
    w.f32(d.min_disparity);
    w.f32(d.max_disparity);
    w.f32(d.delta_d);
    w.finish()
}

pub fn write_camera_info(c: &CameraInfo) -> Vec<u8> {
    let mut w = CdrWriter::with_capacity(512);
    write_header(&mut w, &c.header);
    w.u32(c.height);
    w.u32(c.width);
    w.string(&c.distortion_model);
    w.f64_seq(&c.d);
    w.f64_array(&c.k);
    w.f64_array(&c.r);
    w.f64_array(&c.p);
    w.u32(c.binning_x);
    w.u32(c.binning_y);
    write_roi(&mut w, &c.roi);
    w.finish()
}

pub fn write_point_cloud(c: &PointsOut<'_>) -> Vec<u8> {
    let n = (c.xyz.len() / 12).min(c.rgb.len() / 3);
    let mut w = CdrWriter::with_capacity(n * 16 + 256);
    write_header(&mut w, c.header);
    w.u32(1); // height: unordered
    w.u32(n as u32);
    w.u32(4);
    for (i, name) in ["x", "y", "z", "rgb"].iter().enumerate() {
        w.string(name);
        w.u32(4 * i as u32);
        w.u8(7); // FLOAT32
        w.u32(1);
    }
    w.bool(false);
    w.u32(16);
    w.u32(16 * n as u32);
    let mut data = Vec::with_capacity(n * 16);
    for i in 0..n {
        data.extend_from_slice(&c.xyz[i * 12..i * 12 + 12]);
        let [r, g, b] = [c.rgb[i * 3], c.rgb[i * 3 + 1], c.rgb[i * 3 + 2]];
        data.extend_from_slice(&(((r as u32) << 16) | ((g as u32) << 8) | b as u32).to_le_bytes());
    }
    w.bytes(&data);
    w.bool(true); // every point finite
    w.finish()
}

pub fn write_diagnostics(header: &Header, status: &[Diagnostic<'_>]) -> Vec<u8> {
    let mut w = CdrWriter::with_capacity(256);
    write_header(&mut w, header);
    w.u32(status.len() as u32);
    for s in status {
        w.u8(s.level);
        w.string(s.name);
        w.string(s.message);
        w.string(""); // hardware_id
        w.u32(s.values.len() as u32);
        for (k, v) in s.values {
            w.string(k);
            w.string(v);
        }
    }
    w.finish()
}

/// The Foxglove protobuf schemas (`foxglove.RawImage`, `foxglove.CompressedImage`,
/// `foxglove.CameraCalibration`), the fields the tool reads, with Foxglove's field numbers.
pub mod foxglove_pb {
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Timestamp {
        #[prost(int64, tag = "1")]
        pub seconds: i64,
        #[prost(int32, tag = "2")]
        pub nanos: i32,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct RawImage {
        #[prost(message, optional, tag = "1")]
        pub timestamp: Option<Timestamp>,
        #[prost(string, tag = "7")]
        pub frame_id: String,
        #[prost(fixed32, tag = "2")]
        pub width: u32,
        #[prost(fixed32, tag = "3")]
        pub height: u32,
        #[prost(string, tag = "4")]
        pub encoding: String,
        #[prost(fixed32, tag = "5")]
        pub step: u32,
        #[prost(bytes = "vec", tag = "6")]
        pub data: Vec<u8>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct CompressedImage {
        #[prost(message, optional, tag = "1")]
        pub timestamp: Option<Timestamp>,
        #[prost(string, tag = "4")]
        pub frame_id: String,
        #[prost(bytes = "vec", tag = "2")]
        pub data: Vec<u8>,
        #[prost(string, tag = "3")]
        pub format: String,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct CameraCalibration {
        #[prost(message, optional, tag = "1")]
        pub timestamp: Option<Timestamp>,
        #[prost(string, tag = "9")]
        pub frame_id: String,
        #[prost(fixed32, tag = "2")]
        pub width: u32,
        #[prost(fixed32, tag = "3")]
        pub height: u32,
        #[prost(string, tag = "4")]
        pub distortion_model: String,
        #[prost(double, repeated, tag = "5")]
        pub d: Vec<f64>,
        #[prost(double, repeated, tag = "6")]
        pub k: Vec<f64>,
        #[prost(double, repeated, tag = "7")]
        pub r: Vec<f64>,
        #[prost(double, repeated, tag = "8")]
        pub p: Vec<f64>,
    }

    impl Timestamp {
        pub fn stamp(t: &Option<Timestamp>) -> super::Stamp {
            let t = t.clone().unwrap_or_default();
            super::Stamp {
                sec: t.seconds.clamp(i32::MIN as i64, i32::MAX as i64) as i32,
                nanosec: t.nanos.max(0) as u32,
            }
        }
    }
}

const SEP: &str =
    "\n================================================================================\n";

const TIME: &str = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec";
const HEADER: &str = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id";
const ROI: &str = "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify";
const IMAGE_FIELDS: &str = "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data";

/// The ros2msg schema text of a message type this tool writes.
pub fn schema_text(name: &str) -> String {
    match name {
        IMAGE => [IMAGE_FIELDS, HEADER, TIME].join(SEP),
        CAMERA_INFO => [
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi",
            HEADER,
            TIME,
            ROI,
        ]
        .join(SEP),
        DISPARITY => [
            "std_msgs/Header header\nsensor_msgs/Image image\nfloat32 f\nfloat32 t\nsensor_msgs/RegionOfInterest valid_window\nfloat32 min_disparity\nfloat32 max_disparity\nfloat32 delta_d",
            HEADER,
            TIME,
            &format!("MSG: sensor_msgs/Image\n{IMAGE_FIELDS}"),
            ROI,
        ]
        .join(SEP),
        POINT_CLOUD => [
            "std_msgs/Header header\nuint32 height\nuint32 width\nsensor_msgs/PointField[] fields\nbool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense",
            HEADER,
            TIME,
            "MSG: sensor_msgs/PointField\nuint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\nuint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count",
        ]
        .join(SEP),
        DIAGNOSTICS => [
            "std_msgs/Header header\ndiagnostic_msgs/DiagnosticStatus[] status",
            HEADER,
            TIME,
            "MSG: diagnostic_msgs/DiagnosticStatus\nbyte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\nbyte level\nstring name\nstring message\nstring hardware_id\ndiagnostic_msgs/KeyValue[] values",
            "MSG: diagnostic_msgs/KeyValue\nstring key\nstring value",
        ]
        .join(SEP),
        other => unreachable!("no schema text for {other}"),
    }
}

pub const IMAGE: &str = "sensor_msgs/msg/Image";
pub const COMPRESSED_IMAGE: &str = "sensor_msgs/msg/CompressedImage";
pub const CAMERA_INFO: &str = "sensor_msgs/msg/CameraInfo";
pub const DISPARITY: &str = "stereo_msgs/msg/DisparityImage";
pub const DIAGNOSTICS: &str = "diagnostic_msgs/msg/DiagnosticArray";
pub const POINT_CLOUD: &str = "sensor_msgs/msg/PointCloud2";

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> Header {
        Header {
            stamp: Stamp {
                sec: 1_700_000_000,
                nanosec: 250_000_000,
            },
            frame_id: "left_camera".into(),
        }
    }

    #[test]
    fn an_image_written_reads_back() {
        let h = header();
        let data: Vec<u8> = (0..24).collect();
        let b = write_image(&ImageOut {
            header: &h,
            width: 4,
            height: 2,
            encoding: "rgb8",
            data: &data,
        });
        let p = read_image(&b).unwrap();
        assert_eq!(p.header, h);
        assert_eq!(
            p.pixels,
            Pixels::Raw {
                width: 4,
                height: 2,
                encoding: "rgb8".into(),
                big_endian: false,
                step: 12,
                data: &data,
            }
        );
    }

    #[test]
    fn a_camera_info_written_reads_back() {
        let c = CameraInfo {
            header: header(),
            height: 375,
            width: 1242,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [721.5, 0.0, 609.5, 0.0, 721.5, 172.8, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                721.5, 0.0, 609.5, -387.5, 0.0, 721.5, 172.8, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            binning_x: 0,
            binning_y: 0,
            roi: Roi::default(),
        };
        assert_eq!(read_camera_info(&write_camera_info(&c)).unwrap(), c);
    }

    #[test]
    fn a_point_cloud_packs_xyz_and_rgb_in_16_bytes() {
        let h = header();
        let xyz: Vec<u8> = [1.0f32, 2.0, 3.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let b = write_point_cloud(&PointsOut {
            header: &h,
            xyz: &xyz,
            rgb: &[0x12, 0x34, 0x56],
        });
        // the payload ends with data (count 16, then the point) and is_dense
        let tail = &b[b.len() - 21..];
        assert_eq!(&tail[..4], &16u32.to_le_bytes());
        assert_eq!(&tail[4..16], &xyz[..]);
        assert_eq!(&tail[16..20], &0x0012_3456u32.to_le_bytes());
        assert_eq!(tail[20], 1);
    }

    #[test]
    fn schema_texts_name_every_type_they_use() {
        for name in [IMAGE, CAMERA_INFO, DISPARITY, DIAGNOSTICS, POINT_CLOUD] {
            let text = schema_text(name);
            for used in ["std_msgs/Header", "builtin_interfaces/Time"] {
                assert!(
                    text.contains(&format!("MSG: {used}\n")),
                    "{name} lacks {used}"
                );
            }
        }
        assert!(schema_text(DISPARITY).contains("MSG: sensor_msgs/Image\n"));
    }
}
