//! The two raw cameras of a stereo rig, as a calibration describes them for rectification: each
//! camera's size, distortion model and coefficients D, intrinsics K, rectifying rotation R and the
//! rectified projection P (ROS `sensor_msgs/CameraInfo`'s fields; OpenCV `stereoRectify`'s M, D, R,
//! P). A pair sent with `rectify=true` is resampled into the rectified cameras before it is
//! estimated ([`StereoCameras`]), and the rectified projections give the calibration of the answer
//! (focal length, principal point, baseline and disparity offset).
//!
//! The models are ROS's three, as OpenCV writes them: `plumb_bob` (D = k1 k2 p1 p2 k3),
//! `rational_polynomial` (k1 k2 p1 p2 k3 k4 k5 k6) and `equidistant` (fisheye, k1 k2 k3 k4).

use crate::planes::fmt_num;
use crate::{Calibration, RequestError};

fn bad(msg: String) -> RequestError {
    RequestError::Calibration(msg)
}

/// How a camera's lens bends rays (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DistortionModel {
    PlumbBob,
    RationalPolynomial,
    Equidistant,
}

impl DistortionModel {
    /// A ROS `distortion_model` name; an empty one with no coefficients (or all zero) is a pinhole.
    pub fn parse(name: &str, d: &[f64]) -> Result<DistortionModel, RequestError> {
        match name {
            "plumb_bob" => Ok(DistortionModel::PlumbBob),
            "rational_polynomial" => Ok(DistortionModel::RationalPolynomial),
            "equidistant" | "fisheye" => Ok(DistortionModel::Equidistant),
            "" if d.iter().all(|&v| v == 0.0) => Ok(DistortionModel::PlumbBob),
            other => Err(bad(format!(
                "distortion model {other:?} is not plumb_bob, rational_polynomial or equidistant"
            ))),
        }
    }

    /// OpenCV's model by its number of coefficients (4 or 5: plumb_bob, 8: rational_polynomial).
    pub fn from_count(n: usize) -> Result<DistortionModel, RequestError> {
        match n {
            0 | 4 | 5 => Ok(DistortionModel::PlumbBob),
            8 => Ok(DistortionModel::RationalPolynomial),
            n => Err(bad(format!(
                "{n} distortion coefficients: 4 or 5 (plumb_bob) or 8 (rational_polynomial) are read (thin-prism and tilted models are not)"
            ))),
        }
    }

    pub fn as_str(&self) -> &'static str {
        match self {
            DistortionModel::PlumbBob => "plumb_bob",
            DistortionModel::RationalPolynomial => "rational_polynomial",
            DistortionModel::Equidistant => "equidistant",
        }
    }

    /// How many coefficients the model has.
    fn count(&self) -> usize {
        match self {
            DistortionModel::PlumbBob => 5,
            DistortionModel::RationalPolynomial => 8,
            DistortionModel::Equidistant => 4,
        }
    }

    /// A point of the normalised image plane, distorted.
    pub fn distort(&self, d: &[f64; 8], x: f64, y: f64) -> (f64, f64) {
        match self {
            DistortionModel::Equidistant => {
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
                let [k1, k2, p1, p2, k3, k4, k5, k6] = *d;
                let r2 = x * x + y * y;
                let radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3)))
                    / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)));
                (
                    x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
                    y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
                )
            }
        }
    }
}

/// One raw camera (see the module doc). A size of 0x0: the calibration does not say, and the
/// pictures' own size is taken.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub model: DistortionModel,
    /// The model's coefficients, zero-padded to 8.
    pub d: [f64; 8],
    /// Row-major 3x3.
    pub k: [f64; 9],
    /// Row-major 3x3: the rotation from the raw camera to the rectified one.
    pub r: [f64; 9],
    /// Row-major 3x4: the rectified camera's projection.
    pub p: [f64; 12],
}

fn inverse3(m: &[f64; 9]) -> Option<[f64; 9]> {
    let det = m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6])
        + m[2] * (m[3] * m[7] - m[4] * m[6]);
    if !det.is_finite() || det.abs() < 1e-12 {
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

impl Camera {
    /// A camera from its fields as a file or message has them (`which` names it in errors: "the
    /// left camera"). D may be empty (no distortion) or shorter than the model's count (padded).
    pub fn new(
        which: &str,
        (width, height): (u32, u32),
        model: DistortionModel,
        d: &[f64],
        k: &[f64],
        r: &[f64],
        p: &[f64],
    ) -> Result<Camera, RequestError> {
        let wrong = |m: String| bad(format!("{which}: {m}"));
        if d.len() > model.count() {
            return Err(wrong(format!(
                "{} has {} coefficients, {} given",
                model.as_str(),
                model.count(),
                d.len()
            )));
        }
        let fixed = |name: &str, v: &[f64], n: usize| -> Result<Vec<f64>, RequestError> {
            if v.len() != n {
                return Err(wrong(format!("{name} needs {n} numbers, got {}", v.len())));
            }
            if v.iter().any(|x| !x.is_finite()) {
                return Err(wrong(format!("{name} has a number that is not finite")));
            }
            Ok(v.to_vec())
        };
        let k: [f64; 9] = fixed("K", k, 9)?.try_into().expect("9");
        let r: [f64; 9] = if r.is_empty() {
            [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        } else {
            fixed("R", r, 9)?.try_into().expect("9")
        };
        let p: [f64; 12] = fixed("P", p, 12)?.try_into().expect("12");
        let mut dd = [0.0; 8];
        for (i, v) in d.iter().enumerate() {
            if !v.is_finite() {
                return Err(wrong("D has a number that is not finite".into()));
            }
            dd[i] = *v;
        }
        if inverse3(&k).is_none() || k[8] != 1.0 || k[0] <= 0.0 || k[4] <= 0.0 {
            return Err(wrong(
                "K is not a camera matrix [fx 0 cx; 0 fy cy; 0 0 1] with positive focal lengths"
                    .into(),
            ));
        }
        let det_r = r[0] * (r[4] * r[8] - r[5] * r[7]) - r[1] * (r[3] * r[8] - r[5] * r[6])
            + r[2] * (r[3] * r[7] - r[4] * r[6]);
        if (det_r - 1.0).abs() > 1e-3 {
            return Err(wrong(format!(
                "R is not a rotation (its determinant is {}, not 1)",
                fmt_num(det_r)
            )));
        }
        if inverse3(&[p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]]).is_none() {
            return Err(wrong("the projection P is singular".into()));
        }
        if (width == 0) != (height == 0) {
            return Err(wrong(format!("the image size {width}x{height} is empty")));
        }
        Ok(Camera {
            width,
            height,
            model,
            d: dd,
            k,
            r,
            p,
        })
    }

    /// Where the rectified pixel (u, v) lies in the raw image, px: the rectified ray
    /// `P[:, :3]^-1 (u, v, 1)`, rotated back into the raw camera (`R^T`), distorted, projected with K
    /// (the map OpenCV's `initUndistortRectifyMap` builds). None behind the camera.
    pub fn source_of(&self, inv_p: &[f64; 9], u: f64, v: f64) -> Option<(f64, f64)> {
        let (r, k) = (&self.r, &self.k);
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
        if raw[2] <= 1e-12 {
            return None;
        }
        let (x, y) = self
            .model
            .distort(&self.d, raw[0] / raw[2], raw[1] / raw[2]);
        Some((k[0] * x + k[1] * y + k[2], k[4] * y + k[5]))
    }

    /// `P[:, :3]^-1`, for [`Camera::source_of`].
    pub fn inverse_projection(&self) -> [f64; 9] {
        let p = &self.p;
        inverse3(&[p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]])
            .expect("checked by Camera::new")
    }
}

/// Both cameras of a rig, checked to rectify into a horizontal pair: the rectified projections share
/// their focal length and principal row, and the right camera sits to the left camera's right.
#[derive(Debug, Clone, PartialEq)]
pub struct StereoCameras {
    pub left: Camera,
    pub right: Camera,
}

impl StereoCameras {
    pub fn new(left: Camera, right: Camera) -> Result<StereoCameras, RequestError> {
        if (left.width, left.height) != (right.width, right.height) {
            return Err(bad(format!(
                "the left camera is {}x{} and the right {}x{}: a pair is one size",
                left.width, left.height, right.width, right.height
            )));
        }
        let (p1, p2) = (&left.p, &right.p);
        let near = |a: f64, b: f64, tol: f64| (a - b).abs() <= tol * a.abs().max(1.0);
        if !near(p1[0], p2[0], 1e-6) || !near(p1[5], p2[5], 1e-6) || !near(p1[0], p1[5], 1e-6) {
            return Err(bad(format!(
                "the rectified projections' focal lengths differ (left {} / {}, right {} / {}): not a rectified pair",
                fmt_num(p1[0]),
                fmt_num(p1[5]),
                fmt_num(p2[0]),
                fmt_num(p2[5])
            )));
        }
        if (p1[6] - p2[6]).abs() > 1e-3 {
            return Err(bad(format!(
                "the rectified principal rows differ (left {}, right {}): not a rectified pair",
                fmt_num(p1[6]),
                fmt_num(p2[6])
            )));
        }
        if p2[7].abs() > 1e-9 * p2[5].abs().max(1.0) {
            return Err(bad(
                "the right projection is offset vertically (P[1][3] ≠ 0): a vertical pair, which is not read"
                    .into(),
            ));
        }
        let c = StereoCameras { left, right };
        let b = c.baseline_m();
        if b.is_nan() || b <= 0.0 {
            return Err(bad(format!(
                "the baseline from the projections is {} (P_right[0][3] = −f·B must be negative): are left and right swapped?",
                fmt_num(b)
            )));
        }
        c.calibration()?;
        Ok(c)
    }

    /// (P_left[0][3] − P_right[0][3]) / f, in the calibration's units (metres expected).
    fn baseline_m(&self) -> f64 {
        (self.left.p[3] - self.right.p[3]) / self.left.p[0]
    }

    /// The calibration of the rectified pair: f and (cx, cy) of the left projection, the baseline,
    /// and doffs, the principal points' x difference (0 when rectified with zero disparity).
    pub fn calibration(&self) -> Result<Calibration, RequestError> {
        let (p1, p2) = (&self.left.p, &self.right.p);
        let size = (self.left.width > 0).then_some((self.left.width, self.left.height));
        Calibration::full(
            p1[0],
            self.baseline_m(),
            Some(p1[2]),
            Some(p1[6]),
            p2[2] - p1[2],
            size,
        )
    }

    /// The size the calibration is for, or None (the pictures' size).
    pub fn size(&self) -> Option<(u32, u32)> {
        (self.left.width > 0).then_some((self.left.width, self.left.height))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const I: [f64; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

    pub(crate) fn camera(tx: f64) -> Camera {
        Camera::new(
            "cam",
            (64, 48),
            DistortionModel::PlumbBob,
            &[0.1, -0.05, 0.0, 0.0, 0.0],
            &[50.0, 0.0, 31.5, 0.0, 50.0, 23.5, 0.0, 0.0, 1.0],
            &I,
            &[
                50.0, 0.0, 31.5, tx, 0.0, 50.0, 23.5, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
        )
        .unwrap()
    }

    #[test]
    fn the_models_distort_as_opencv_writes_them() {
        // plumb_bob with k1 only: r' = r (1 + k1 r^2)
        let d = [0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let (x, y) = DistortionModel::PlumbBob.distort(&d, 0.5, 0.0);
        assert!((x - 0.5 * (1.0 + 0.1 * 0.25)).abs() < 1e-12 && y == 0.0);
        // rational: the same numerator over 1 + k4 r^2
        let d = [0.1, 0.0, 0.0, 0.0, 0.0, 0.2, 0.0, 0.0];
        let (x, _) = DistortionModel::RationalPolynomial.distort(&d, 0.5, 0.0);
        assert!((x - 0.5 * (1.0 + 0.025) / (1.0 + 0.05)).abs() < 1e-12);
        // tangential p1: y' = y + p1 (r^2 + 2 y^2) at x = 0
        let d = [0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0];
        let (_, y) = DistortionModel::PlumbBob.distort(&d, 0.0, 0.5);
        assert!((y - (0.5 + 0.01 * 0.75)).abs() < 1e-12);
        // equidistant: the radius becomes theta (1 + k1 theta^2)
        let d = [0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let (x, _) = DistortionModel::Equidistant.distort(&d, 1.0, 0.0);
        let t = std::f64::consts::FRAC_PI_4;
        assert!((x - t * (1.0 + 0.05 * t * t)).abs() < 1e-12);
    }

    #[test]
    fn a_rotated_camera_samples_off_centre() {
        // R turning the raw camera 0.1 rad about y: the rectified centre samples the raw image off centre
        let (s, c) = (0.1f64.sin(), 0.1f64.cos());
        let cam = Camera {
            r: [c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c],
            d: [0.0; 8],
            ..camera(0.0)
        };
        let (x, _) = cam
            .source_of(&cam.inverse_projection(), 31.0, 23.0)
            .unwrap();
        // pixel (31, 23) is the ray (-0.01, -0.01, 1); rotated back by R^T: x/z = (-0.01 c - s) / (c - 0.01 s)
        let want = (-0.01 * c - s) / (c - 0.01 * s);
        assert!((x - (50.0 * want + 31.5)).abs() < 1e-9, "{x}");
    }

    #[test]
    fn a_pair_gives_the_rectified_calibration_and_bad_ones_say_why() {
        let rig = StereoCameras::new(camera(0.0), camera(-50.0 * 0.12)).unwrap();
        let c = rig.calibration().unwrap();
        assert_eq!(
            (c.focal_px, c.cx, c.cy, c.doffs),
            (50.0, Some(31.5), Some(23.5), 0.0)
        );
        assert!((c.baseline_m - 0.12).abs() < 1e-12);
        assert_eq!(c.image_size, Some((64, 48)));
        let swapped = StereoCameras::new(camera(-6.0), camera(0.0)).unwrap_err();
        assert!(swapped.to_string().contains("swapped"), "{swapped}");
        let mut other = camera(-6.0);
        other.p[5] = 60.0;
        let e = StereoCameras::new(camera(0.0), other).unwrap_err();
        assert!(e.to_string().contains("focal lengths differ"), "{e}");
        let mut vertical = camera(0.0);
        vertical.p[7] = -6.0;
        let e = StereoCameras::new(camera(0.0), vertical).unwrap_err();
        assert!(e.to_string().contains("vertical"), "{e}");
        let e = Camera::new(
            "the left camera",
            (64, 48),
            DistortionModel::PlumbBob,
            &[0.0; 5],
            &[50.0, 0.0, 31.5, 0.0, 50.0, 23.5, 0.0, 0.0, 1.0],
            &[2.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            &[
                50.0, 0.0, 31.5, 0.0, 0.0, 50.0, 23.5, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
        )
        .unwrap_err();
        assert!(
            e.to_string()
                .contains("the left camera: R is not a rotation"),
            "{e}"
        );
        assert!(DistortionModel::parse("fov", &[0.1]).is_err());
        assert!(DistortionModel::from_count(14).is_err());
        assert_eq!(
            DistortionModel::parse("", &[]).unwrap(),
            DistortionModel::PlumbBob
        );
    }
}
