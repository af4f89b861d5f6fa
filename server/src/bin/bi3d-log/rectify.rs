//! Rectifying raw cameras with their `CameraInfo` (`--rectify`): the server's own maps
//! ([`bi3d_server::codec::rectify`], the map OpenCV's `initUndistortRectifyMap` builds, for ROS's
//! `plumb_bob`, `rational_polynomial` and `equidistant` models) over the log's pictures, in their
//! own pixel format. A map is built once per calibration.

use bi3d_api::cameras::{Camera, DistortionModel};
use bi3d_api::proto as pb;
use bi3d_server::codec::rectify::RectifyMap as Map;

use super::ros::CameraInfo;

/// A camera's map, and the calibration it was built from.
pub struct RectifyMap {
    map: Map,
    /// A map is rebuilt only when the calibration changes.
    built_from: CameraInfo,
}

/// The camera a `CameraInfo` describes.
pub fn camera(info: &CameraInfo) -> Result<Camera, String> {
    let model =
        DistortionModel::parse(&info.distortion_model, &info.d).map_err(|e| e.to_string())?;
    if info.width == 0 || info.height == 0 {
        return Err("camera info has no size (width x height 0)".into());
    }
    Camera::new(
        "camera info",
        (info.width, info.height),
        model,
        &info.d,
        &info.k,
        &info.r,
        &info.p,
    )
    .map_err(|e| e.to_string())
}

impl RectifyMap {
    pub fn build(info: &CameraInfo) -> Result<RectifyMap, String> {
        let camera = camera(info)?;
        Ok(RectifyMap {
            map: Map::build(&camera, info.width, info.height),
            built_from: info.clone(),
        })
    }

    /// Whether this map was built from `info`'s calibration (stamps and frame ids aside).
    pub fn fits(&self, info: &CameraInfo) -> bool {
        let b = &self.built_from;
        (b.width, b.height, &b.distortion_model, &b.d, b.k, b.r, b.p)
            == (
                info.width,
                info.height,
                &info.distortion_model,
                &info.d,
                info.k,
                info.r,
                info.p,
            )
    }

    /// The rectified picture as the gRPC image: raw gray/RGB/BGR kept in their format, PNG/JPEG
    /// decoded to RGB first.
    pub fn rectify(&self, image: &pb::Image) -> Result<pb::Image, String> {
        let (width, height, format, stride, data) = match &image.data {
            Some(pb::image::Data::Raw(r)) => {
                let format =
                    pb::PixelFormat::try_from(r.format).unwrap_or(pb::PixelFormat::Unspecified);
                let channels = if format == pb::PixelFormat::Gray8 {
                    1
                } else {
                    3
                };
                let stride = if r.row_stride == 0 {
                    r.width as usize * channels
                } else {
                    r.row_stride as usize
                };
                (
                    r.width,
                    r.height,
                    format,
                    stride,
                    std::borrow::Cow::Borrowed(&r.data[..]),
                )
            }
            Some(pb::image::Data::Encoded(bytes)) => {
                let img = image::load_from_memory(bytes)
                    .map_err(|e| format!("cannot decode the picture to rectify it: {e}"))?
                    .to_rgb8();
                let (w, h) = img.dimensions();
                (
                    w,
                    h,
                    pb::PixelFormat::Rgb8,
                    w as usize * 3,
                    std::borrow::Cow::Owned(img.into_raw()),
                )
            }
            None => return Err("no picture".into()),
        };
        let channels = if format == pb::PixelFormat::Gray8 {
            1
        } else {
            3
        };
        let needed = stride * (height as usize).saturating_sub(1) + width as usize * channels;
        if width == 0 || height == 0 || data.len() < needed || stride < width as usize * channels {
            return Err(format!(
                "a {width}x{height} picture with {} bytes cannot be rectified",
                data.len()
            ));
        }
        Ok(pb::Image {
            data: Some(pb::image::Data::Raw(pb::RawImage {
                width: self.map.width,
                height: self.map.height,
                format: format as i32,
                row_stride: 0,
                data: self
                    .map
                    .remap(&data, (width, height), stride, channels, |v| {
                        v.round().clamp(0.0, 255.0) as u8
                    }),
            })),
        })
    }
}

/// The rectified camera's info: K the projection's 3x3, no distortion, R the identity, P as given.
pub fn rectified_info(info: &CameraInfo) -> CameraInfo {
    let p = info.p;
    CameraInfo {
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: [p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        ..info.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera_info(model: &str, d: Vec<f64>) -> CameraInfo {
        CameraInfo {
            width: 64,
            height: 48,
            distortion_model: model.into(),
            d,
            k: [50.0, 0.0, 31.5, 0.0, 50.0, 23.5, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                50.0, 0.0, 31.5, 0.0, 0.0, 50.0, 23.5, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            ..CameraInfo::default()
        }
    }

    #[test]
    fn an_undistorted_gray_picture_comes_back_unchanged_and_bad_infos_say_why() {
        let info = camera_info("plumb_bob", vec![0.0; 5]);
        let m = RectifyMap::build(&info).unwrap();
        let data: Vec<u8> = (0..64 * 48).map(|i| (i % 251) as u8).collect();
        let raw = pb::Image {
            data: Some(pb::image::Data::Raw(pb::RawImage {
                width: 64,
                height: 48,
                format: pb::PixelFormat::Gray8 as i32,
                row_stride: 0,
                data: data.clone(),
            })),
        };
        let Some(pb::image::Data::Raw(out)) = m.rectify(&raw).unwrap().data else {
            panic!("raw in, raw out");
        };
        assert_eq!(out.data, data);
        assert!(m.fits(&info) && !m.fits(&camera_info("plumb_bob", vec![0.1, 0.0, 0.0, 0.0, 0.0])));
        let e = RectifyMap::build(&camera_info("fov", vec![0.1]))
            .err()
            .unwrap();
        assert!(e.contains("\"fov\""), "{e}");
        let r = rectified_info(&info);
        assert_eq!(
            (r.k[0], r.k[2], r.d.iter().sum::<f64>(), r.r[0]),
            (50.0, 31.5, 0.0, 1.0)
        );
    }
}
