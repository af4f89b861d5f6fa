//! Metric units. For a rectified pair with focal length f (px) and baseline B (m), a point at depth
//! Z (m) has disparity d = f·B / Z (px), and Z = f·B / d.

use crate::RequestError;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    pub focal_px: f64,
    pub baseline_m: f64,
}

impl Calibration {
    pub fn new(focal_px: f64, baseline_m: f64) -> Result<Self, RequestError> {
        if !(focal_px.is_finite() && focal_px > 0.0) {
            return Err(RequestError::Calibration(format!(
                "focal_px must be a positive number of pixels, got {focal_px}"
            )));
        }
        if !(baseline_m.is_finite() && baseline_m > 0.0) {
            return Err(RequestError::Calibration(format!(
                "baseline_m must be a positive number of metres, got {baseline_m}"
            )));
        }
        Ok(Calibration {
            focal_px,
            baseline_m,
        })
    }

    /// f·B in px·m.
    pub fn fb(&self) -> f64 {
        self.focal_px * self.baseline_m
    }

    pub fn disparity_px(&self, depth_m: f64) -> Result<f64, RequestError> {
        if !(depth_m.is_finite() && depth_m > 0.0) {
            return Err(RequestError::Calibration(format!(
                "a depth must be a positive number of metres, got {depth_m}"
            )));
        }
        Ok(self.fb() / depth_m)
    }

    /// Depth of a disparity; `None` for d <= 0 (at infinity).
    pub fn depth_m(&self, disparity_px: f64) -> Option<f64> {
        (disparity_px > 0.0).then(|| self.fb() / disparity_px)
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
}
