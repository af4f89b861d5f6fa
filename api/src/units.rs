//! Metric units. For a rectified pair with focal length f (px), baseline B (m) and disparity offset
//! doffs (px: the principal points' x difference, Middlebury's `doffs`, 0 for most rigs), a point at
//! depth Z (m) has disparity d = f·B / Z − doffs (px), and Z = f·B / (d + doffs). A pixel (u, v) at
//! depth Z is the point ((u − cx)·Z/f, (v − cy)·Z/f, Z) in the left camera's frame (x right, y down,
//! z forward; pixel centres at integer coordinates).

use crate::planes::fmt_num;
use crate::RequestError;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    pub focal_px: f64,
    pub baseline_m: f64,
    /// Principal point, px; None: the image centre ((W − 1)/2, (H − 1)/2).
    pub cx: Option<f64>,
    pub cy: Option<f64>,
    /// Disparity offset, px (Middlebury's `doffs`).
    pub doffs: f64,
    /// The image size (width, height) the calibration was made for, when its file says.
    pub image_size: Option<(u32, u32)>,
}

/// Baselines above this are not a stereo rig's (a calibration in millimetres read as metres).
pub const MAX_BASELINE_M: f64 = 10.0;
/// Baselines below this (0.1 mm) are not a stereo rig's either (metres read as kilometres, a typo).
pub const MIN_BASELINE_M: f64 = 1e-4;
/// The focal lengths a camera's image can have, px: from a thumbnail's to a 100-megapixel telephoto's
/// with room to spare. Outside them the number is not a focal length, and the depths computed from
/// it would be meaningless.
pub const FOCAL_PX: (f64, f64) = (1.0, 1e6);
/// The largest principal-point coordinate, px (images are at most 65535 wide in either format).
pub const MAX_PRINCIPAL_PX: f64 = 1e6;

impl Calibration {
    pub fn new(focal_px: f64, baseline_m: f64) -> Result<Self, RequestError> {
        let (min_f, max_f) = FOCAL_PX;
        if !(focal_px.is_finite() && (min_f..=max_f).contains(&focal_px)) {
            return Err(RequestError::Calibration(format!(
                "focal_px must be a focal length in pixels, {} to {}, got {}",
                fmt_num(min_f),
                fmt_num(max_f),
                fmt_num(focal_px)
            )));
        }
        if !(baseline_m.is_finite() && baseline_m > 0.0) {
            return Err(RequestError::Calibration(format!(
                "baseline_m must be a positive number of metres, got {}",
                fmt_num(baseline_m)
            )));
        }
        if baseline_m > MAX_BASELINE_M {
            return Err(RequestError::Calibration(format!(
                "a baseline of {} m is implausible for a stereo rig (over {MAX_BASELINE_M} m): was it given in millimetres?",
                fmt_num(baseline_m)
            )));
        }
        if baseline_m < MIN_BASELINE_M {
            return Err(RequestError::Calibration(format!(
                "a baseline of {} m is implausible for a stereo rig (under {} m)",
                fmt_num(baseline_m),
                fmt_num(MIN_BASELINE_M)
            )));
        }
        Ok(Calibration {
            focal_px,
            baseline_m,
            cx: None,
            cy: None,
            doffs: 0.0,
            image_size: None,
        })
    }

    /// Every field, each checked.
    pub fn full(
        focal_px: f64,
        baseline_m: f64,
        cx: Option<f64>,
        cy: Option<f64>,
        doffs: f64,
        image_size: Option<(u32, u32)>,
    ) -> Result<Self, RequestError> {
        let c = Calibration::new(focal_px, baseline_m)?;
        for (name, v) in [("cx", cx), ("cy", cy)] {
            if let Some(v) = v {
                if !(v.is_finite() && (0.0..=MAX_PRINCIPAL_PX).contains(&v)) {
                    return Err(RequestError::Calibration(format!(
                        "{name} must be a pixel position (0 to {}), got {}",
                        fmt_num(MAX_PRINCIPAL_PX),
                        fmt_num(v)
                    )));
                }
            }
        }
        if !doffs.is_finite() || doffs.abs() > 1e5 {
            return Err(RequestError::Calibration(format!(
                "doffs must be a number of pixels within ±100000, got {}",
                fmt_num(doffs)
            )));
        }
        if let Some((w, h)) = image_size {
            if w == 0 || h == 0 {
                return Err(RequestError::Calibration(format!(
                    "the image size {w}x{h} is empty"
                )));
            }
        }
        Ok(Calibration {
            cx,
            cy,
            doffs,
            image_size,
            ..c
        })
    }

    /// Checks the calibration against the image it is used with: the size its file named, and the
    /// principal point inside the image. Returns the principal point to use.
    pub fn for_image(&self, width: u32, height: u32) -> Result<(f64, f64), RequestError> {
        if let Some((w, h)) = self.image_size {
            if (w, h) != (width, height) {
                return Err(RequestError::Calibration(format!(
                    "the calibration is for {w}x{h} images, the pair is {width}x{height}; it must describe the images as sent (scale or crop it with them)"
                )));
            }
        }
        let cx = self.cx.unwrap_or((width as f64 - 1.0) / 2.0);
        let cy = self.cy.unwrap_or((height as f64 - 1.0) / 2.0);
        if cx >= width as f64 || cy >= height as f64 {
            return Err(RequestError::Calibration(format!(
                "the principal point ({}, {}) lies outside the {width}x{height} image",
                fmt_num(cx),
                fmt_num(cy)
            )));
        }
        Ok((cx, cy))
    }

    /// f·B in px·m.
    pub fn fb(&self) -> f64 {
        self.focal_px * self.baseline_m
    }

    pub fn disparity_px(&self, depth_m: f64) -> Result<f64, RequestError> {
        if !(depth_m.is_finite() && depth_m > 0.0) {
            return Err(RequestError::Calibration(format!(
                "a depth must be a positive number of metres, got {}",
                fmt_num(depth_m)
            )));
        }
        Ok(self.fb() / depth_m - self.doffs)
    }

    /// Depth of a disparity; `None` for d + doffs <= 0 (at or beyond infinity).
    pub fn depth_m(&self, disparity_px: f64) -> Option<f64> {
        let d = disparity_px + self.doffs;
        (d > 0.0).then(|| self.fb() / d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let c = Calibration::new(721.5, 0.54).unwrap();
        let d = c.disparity_px(10.0).unwrap();
        assert!((d - 38.961).abs() < 1e-3);
        assert!((c.depth_m(d).unwrap() - 10.0).abs() < 1e-9);
        assert_eq!(c.depth_m(0.0), None);
        assert!(c.disparity_px(0.0).is_err());
        assert!(Calibration::new(0.0, 0.5).is_err());
        assert!(Calibration::new(700.0, f64::NAN).is_err());
    }

    #[test]
    fn values_outside_a_camera_are_refused_with_short_messages() {
        for (f, b) in [
            (1e-300, 0.5),
            (1e300, 0.5),
            (0.5, 0.5),
            (700.0, 1e-300),
            (700.0, 11.0),
        ] {
            let e = Calibration::new(f, b).unwrap_err().to_string();
            assert!(e.len() < 120, "{e}");
        }
        let e = Calibration::new(1e-300, 0.5).unwrap_err().to_string();
        assert!(e.contains("got 1e-300"), "{e}");
        let e = Calibration::full(700.0, 0.5, Some(1e300), None, 0.0, None).unwrap_err();
        assert!(e.to_string().contains("got 1e300"), "{e}");
        let c = Calibration::new(700.0, 0.5).unwrap();
        let e = c.disparity_px(-1e300).unwrap_err().to_string();
        assert!(e.len() < 80, "{e}");
    }
}
