//! Rectifying raw cameras with their `CameraInfo` (`--rectify`): for every pixel of the rectified
//! image (the projection P, size width x height) the ray `P[:, :3]^-1 (u, v, 1)` is rotated back into
//! the raw camera (`R^T`), distorted by the camera's model and projected with K: the raw image is
//! sampled there (bilinear; outside it, black). The same map OpenCV's `initUndistortRectifyMap` builds,
//! for ROS's three models: `plumb_bob` (D = k1 k2 p1 p2 k3), `rational_polynomial` (k1 k2 p1 p2 k3 k4
//! k5 k6) and `equidistant` (fisheye, k1 k2 k3 k4). A map is built once per calibration.

use bi3d_api::proto as pb;

use super::ros::CameraInfo;

/// Where each rectified pixel samples the raw image, px, row-major.
pub struct RectifyMap {
    pub width: u32,
    pub height: u32,
    source: Vec<[f32; 2]>,
    /// The calibration the map was built from: a map is rebuilt only when it changes.
    built_from: CameraInfo,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RectifyError {
    #[error("distortion model {0:?} is not plumb_bob, rational_polynomial or equidistant")]
    Model(String),
    #[error("camera info has a singular projection P or intrinsics K")]
    Singular,
    #[error("camera info has no size (width x height 0)")]
    NoSize,
}

fn coefficients(info: &CameraInfo) -> Result<(&str, [f64; 8]), RectifyError> {
    let mut d = [0.0; 8];
    for (i, v) in info.d.iter().take(8).enumerate() {
        d[i] = *v;
    }
    match info.distortion_model.as_str() {
        "plumb_bob" | "rational_polynomial" | "equidistant" => {
            Ok((info.distortion_model.as_str(), d))
        }
        "" if info.d.iter().all(|&v| v == 0.0) => Ok(("plumb_bob", d)),
        other => Err(RectifyError::Model(other.to_string())),
    }
}

/// A point of the raw camera's normalised image plane, distorted by the model.
pub fn distort(model: &str, d: &[f64; 8], x: f64, y: f64) -> (f64, f64) {
    match model {
        "equidistant" => {
            let r = (x * x + y * y).sqrt();
            if r < 1e-12 {
                return (x, y);
            }
            let t = r.atan();
            let t2 = t * t;
            let td = t * (1.0 + t2 * (d[0] + t2 * (d[1] + t2 * (d[2] + t2 * d[3]))));
            (x * td / r, y * td / r)
        }
        _ => {
            let (k1, k2, p1, p2, k3, k4, k5, k6) = (d[0], d[1], d[2], d[3], d[4], d[5], d[6], d[7]);
            let r2 = x * x + y * y;
            let radial =
                (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)));
            (
                x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
                y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
            )
        }
    }
}

fn inverse3(m: [f64; 9]) -> Option<[f64; 9]> {
    let det = m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6])
        + m[2] * (m[3] * m[7] - m[4] * m[6]);
    if det.abs() < 1e-12 {
        return None;
    }
    let i = 1.0 / det;
    Some([
        (m[4] * m[8] - m[5] * m[7]) * i,
        (m[2] * m[7] - m[1] * m[8]) * i,
        (m[1] * m[5] - m[2] * m[4]) * i,
        (m[5] * m[6] - m[3] * m[8]) * i,
        (m[0] * m[8] - m[2] * m[6]) * i,
        (m[2] * m[3] - m[0] * m[5]) * i,
        (m[3] * m[7] - m[4] * m[6]) * i,
        (m[1] * m[6] - m[0] * m[7]) * i,
        (m[0] * m[4] - m[1] * m[3]) * i,
    ])
}

impl RectifyMap {
    pub fn build(info: &CameraInfo) -> Result<RectifyMap, RectifyError> {
        let (model, d) = coefficients(info)?;
        if info.width == 0 || info.height == 0 {
            return Err(RectifyError::NoSize);
        }
        let p = &info.p;
        let inv_p = inverse3([p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]])
            .ok_or(RectifyError::Singular)?;
        if inverse3(info.k).is_none() {
            return Err(RectifyError::Singular);
        }
        let (r, k) = (&info.r, &info.k);
        let mut source = Vec::with_capacity(info.width as usize * info.height as usize);
        for v in 0..info.height {
            for u in 0..info.width {
                let (u, v) = (u as f64, v as f64);
                // the rectified camera's ray, then R^T into the raw camera
                let ray = [
                    inv_p[0] * u + inv_p[1] * v + inv_p[2],
                    inv_p[3] * u + inv_p[4] * v + inv_p[5],
                    inv_p[6] * u + inv_p[7] * v + inv_p[8],
                ];
                let raw = [
                    r[0] * ray[0] + r[3] * ray[1] + r[6] * ray[2],
                    r[1] * ray[0] + r[4] * ray[1] + r[7] * ray[2],
                    r[2] * ray[0] + r[5] * ray[1] + r[8] * ray[2],
                ];
                let (x, y) = if raw[2].abs() < 1e-12 {
                    (f64::INFINITY, f64::INFINITY)
                } else {
                    distort(model, &d, raw[0] / raw[2], raw[1] / raw[2])
                };
                source.push([
                    (k[0] * x + k[1] * y + k[2]) as f32,
                    (k[4] * y + k[5]) as f32,
                ]);
            }
        }
        Ok(RectifyMap {
            width: info.width,
            height: info.height,
            source,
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

    /// Samples `channels`-byte pixels of a raw image (`stride` bytes a row) at the map.
    pub fn remap(
        &self,
        data: &[u8],
        width: u32,
        height: u32,
        stride: usize,
        channels: usize,
    ) -> Vec<u8> {
        let (w, h) = (width as usize, height as usize);
        let mut out = vec![0u8; self.source.len() * channels];
        for (o, &[sx, sy]) in out.chunks_exact_mut(channels).zip(&self.source) {
            if !(sx >= 0.0 && sy >= 0.0 && sx <= (w - 1) as f32 && sy <= (h - 1) as f32) {
                continue;
            }
            let (x0, y0) = (sx.floor() as usize, sy.floor() as usize);
            let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
            let (fx, fy) = (sx - x0 as f32, sy - y0 as f32);
            for (c, o) in o.iter_mut().enumerate() {
                let at = |x: usize, y: usize| data[y * stride + x * channels + c] as f32;
                let top = at(x0, y0) * (1.0 - fx) + at(x1, y0) * fx;
                let bottom = at(x0, y1) * (1.0 - fx) + at(x1, y1) * fx;
                *o = (top * (1.0 - fy) + bottom * fy).round().clamp(0.0, 255.0) as u8;
            }
        }
        out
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
                width: self.width,
                height: self.height,
                format: format as i32,
                row_stride: 0,
                data: self.remap(&data, width, height, stride, channels),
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

    fn camera(model: &str, d: Vec<f64>) -> CameraInfo {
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
    fn an_undistorted_camera_maps_every_pixel_onto_itself() {
        let m = RectifyMap::build(&camera("plumb_bob", vec![0.0; 5])).unwrap();
        for (i, &[x, y]) in m.source.iter().enumerate() {
            assert!((x - (i % 64) as f32).abs() < 1e-4 && (y - (i / 64) as f32).abs() < 1e-4);
        }
        let img: Vec<u8> = (0..64 * 48).map(|i| (i % 251) as u8).collect();
        assert_eq!(m.remap(&img, 64, 48, 64, 1), img);
    }

    #[test]
    fn the_models_distort_as_opencv_writes_them() {
        // plumb_bob with k1 only: r' = r (1 + k1 r^2)
        let d = [0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let (x, y) = distort("plumb_bob", &d, 0.5, 0.0);
        assert!((x - 0.5 * (1.0 + 0.1 * 0.25)).abs() < 1e-12 && y == 0.0);
        // rational: the same numerator over 1 + k4 r^2
        let d = [0.1, 0.0, 0.0, 0.0, 0.0, 0.2, 0.0, 0.0];
        let (x, _) = distort("rational_polynomial", &d, 0.5, 0.0);
        assert!((x - 0.5 * (1.0 + 0.025) / (1.0 + 0.05)).abs() < 1e-12);
        // tangential p1: y' = y + p1 (r^2 + 2 y^2) at x = 0
        let d = [0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0];
        let (_, y) = distort("plumb_bob", &d, 0.0, 0.5);
        assert!((y - (0.5 + 0.01 * 0.75)).abs() < 1e-12);
        // equidistant: the radius becomes theta (1 + k1 theta^2)
        let d = [0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let (x, _) = distort("equidistant", &d, 1.0, 0.0);
        let t = std::f64::consts::FRAC_PI_4;
        assert!((x - t * (1.0 + 0.05 * t * t)).abs() < 1e-12);
    }

    #[test]
    fn a_rotated_rectification_and_unknown_models() {
        // R turning the raw camera 0.1 rad about y: the rectified centre samples the raw image off centre
        let (s, c) = (0.1f64.sin(), 0.1f64.cos());
        let mut info = camera("plumb_bob", vec![0.0; 5]);
        info.r = [c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c];
        let m = RectifyMap::build(&info).unwrap();
        let centre = m.source[23 * 64 + 31];
        // pixel (31, 23) is the ray (-0.01, -0.01, 1); rotated back by R^T: x/z = (-0.01 c - s) / (c - 0.01 s)
        let x = (-0.01 * c - s) / (c - 0.01 * s);
        assert!(
            (centre[0] as f64 - (50.0 * x + 31.5)).abs() < 1e-3,
            "{centre:?}"
        );
        assert!(m.fits(&info) && !m.fits(&camera("plumb_bob", vec![0.1, 0.0, 0.0, 0.0, 0.0])));
        assert_eq!(
            RectifyMap::build(&camera("fov", vec![0.1])).err(),
            Some(RectifyError::Model("fov".into()))
        );
        let r = rectified_info(&info);
        assert_eq!(
            (r.k[0], r.k[2], r.d.iter().sum::<f64>(), r.r[0]),
            (50.0, 31.5, 0.0, 1.0)
        );
    }
}
