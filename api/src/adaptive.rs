//! Adaptive depth's configuration (paper 3.3.1): a stream's `AdaptiveConfig` checked against the
//! model like every other parameter, with its defaults and its metres resolved into an
//! [`AdaptivePolicy`] in px. The server's controller (`depth::adaptive`) runs the policy.

use crate::planes::fmt_num;
use crate::proto as pb;
use crate::request::Capabilities;
use crate::{Calibration, RequestError};

/// Extend when this share of the image crosses the fence, unless the config says otherwise.
pub const DEFAULT_TRIGGER_FRACTION: f64 = 0.01;
/// Shrink back after this many clear frames, unless the config says otherwise.
pub const DEFAULT_HOLD_FRAMES: u32 = 5;

#[derive(Debug, Clone, PartialEq)]
pub struct AdaptivePolicy {
    /// Near range, px (large disparities are near).
    pub near_min_px: f64,
    pub near_max_px: f64,
    /// The fence plane, px; farther than the near range (smaller than near_min).
    pub fence_px: f64,
    pub plane_budget: u32,
    pub trigger_fraction: f64,
    /// 0: not used.
    pub trigger_area_px: u32,
    pub hold_frames: u32,
    pub release_fraction: f64,
}

/// One bound given in px or in metres (`depth_name`, needs calibration), not both.
fn bound(
    calibration: Option<Calibration>,
    px_name: &'static str,
    px: Option<f64>,
    depth_name: &'static str,
    depth_m: Option<f64>,
) -> Result<Option<f64>, RequestError> {
    match (px, depth_m) {
        (Some(_), Some(_)) => Err(RequestError::Conflict(px_name, depth_name)),
        (Some(v), None) => Ok(Some(v)),
        (None, Some(z)) => {
            let c = calibration.ok_or_else(|| {
                RequestError::Calibration(format!(
                    "{depth_name} needs params.calibration (focal_px, baseline_m)"
                ))
            })?;
            Ok(Some(c.disparity_px(z)?))
        }
        (None, None) => Ok(None),
    }
}

/// Validates a stream's adaptive config against the model: both heads present, the near range and the
/// fence in px or metres, the fractions in [0, 1], the defaults filled in.
pub fn policy(
    a: &pb::AdaptiveConfig,
    caps: &Capabilities,
    calibration: Option<Calibration>,
) -> Result<AdaptivePolicy, RequestError> {
    let rules = caps.continuous.ok_or_else(|| {
        RequestError::Planes("adaptive depth needs a model with a continuous head".into())
    })?;
    if caps.binary.is_none() {
        return Err(RequestError::Planes(
            "adaptive depth needs a model with a binary head for the fence plane".into(),
        ));
    }
    // near_min (px, the far edge of the near range) is the larger depth: near_max_depth_m
    let near_min = bound(
        calibration,
        "near_min",
        a.near_min,
        "near_max_depth_m",
        a.near_max_depth_m,
    )?;
    let near_max = bound(
        calibration,
        "near_max",
        a.near_max,
        "near_min_depth_m",
        a.near_min_depth_m,
    )?;
    let fence = bound(
        calibration,
        "fence",
        a.fence,
        "fence_depth_m",
        a.fence_depth_m,
    )?;
    let (Some(near_min), Some(near_max), Some(fence)) = (near_min, near_max, fence) else {
        let missing = [
            ("near_min (or near_max_depth_m)", near_min.is_none()),
            ("near_max (or near_min_depth_m)", near_max.is_none()),
            ("fence (or fence_depth_m)", fence.is_none()),
        ]
        .iter()
        .filter(|(_, m)| *m)
        .map(|(n, _)| *n)
        .collect::<Vec<_>>()
        .join(", ");
        return Err(RequestError::Planes(format!(
            "adaptive needs near_min, near_max and fence (px, or the *_depth_m fields with calibration); missing {missing}"
        )));
    };
    if !(fence < near_min && near_min < near_max) {
        return Err(RequestError::Planes(format!(
            "adaptive needs fence < near_min < near_max (px; nearer is larger), got fence {} near [{}, {}]",
            fmt_num(fence),
            fmt_num(near_min),
            fmt_num(near_max)
        )));
    }
    for (name, v) in [
        ("trigger_fraction", a.trigger_fraction),
        ("release_fraction", a.release_fraction),
    ] {
        if !(0.0..=1.0).contains(&v) {
            return Err(RequestError::BadParameter {
                name: name.into(),
                expected: "a fraction of the image in [0, 1]",
                value: fmt_num(v),
            });
        }
    }
    let (a_min, a_max) = rules.selective_range(near_min, near_max)?;
    let trigger = if a.trigger_fraction > 0.0 {
        a.trigger_fraction
    } else {
        DEFAULT_TRIGGER_FRACTION
    };
    Ok(AdaptivePolicy {
        near_min_px: near_min,
        near_max_px: near_max,
        fence_px: fence,
        plane_budget: if a.plane_budget > 0 {
            a.plane_budget
        } else {
            (a_max - a_min) / rules.plane_step + 1
        },
        trigger_fraction: trigger,
        trigger_area_px: a.trigger_area_px,
        hold_frames: if a.hold_frames > 0 {
            a.hold_frames
        } else {
            DEFAULT_HOLD_FRAMES
        },
        release_fraction: if a.release_fraction > 0.0 {
            a.release_fraction
        } else {
            trigger / 2.0
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::PlaneRules;

    const RULES: PlaneRules = PlaneRules {
        plane_step: 3,
        max_disparity: 192,
        range_multiple: 3,
    };
    const CAPS: Capabilities = Capabilities {
        binary: Some(RULES),
        continuous: Some(RULES),
        coarser_steps: true,
        paper_cdf: true,
        upscale: None,
        aggregation: None,
    };

    fn cfg() -> pb::AdaptiveConfig {
        pb::AdaptiveConfig {
            near_min: Some(30.0),
            near_max: Some(60.0),
            fence: Some(12.0),
            ..Default::default()
        }
    }

    #[test]
    fn defaults_fill_in() {
        let p = policy(&cfg(), &CAPS, None).unwrap();
        assert_eq!(p.plane_budget, 11);
        assert_eq!(p.trigger_fraction, DEFAULT_TRIGGER_FRACTION);
        assert_eq!(p.release_fraction, DEFAULT_TRIGGER_FRACTION / 2.0);
        assert_eq!(p.hold_frames, DEFAULT_HOLD_FRAMES);
    }

    #[test]
    fn metres_and_their_field_names() {
        let c = Calibration::new(720.0, 0.5).unwrap(); // f·B = 360: 12 m = 30 px, 6 m = 60 px
        let a = pb::AdaptiveConfig {
            near_max_depth_m: Some(12.0),
            near_min_depth_m: Some(6.0),
            fence_depth_m: Some(30.0),
            ..Default::default()
        };
        let p = policy(&a, &CAPS, Some(c)).unwrap();
        assert_eq!(
            (p.near_min_px, p.near_max_px, p.fence_px),
            (30.0, 60.0, 12.0)
        );
        // without calibration the message names the field that was sent
        let e = policy(
            &pb::AdaptiveConfig {
                near_min: None,
                near_max_depth_m: Some(12.0),
                ..cfg()
            },
            &CAPS,
            None,
        )
        .unwrap_err();
        assert!(e.to_string().contains("near_max_depth_m needs"), "{e}");
        let e = policy(
            &pb::AdaptiveConfig {
                near_min_depth_m: Some(6.0),
                ..cfg()
            },
            &CAPS,
            Some(c),
        )
        .unwrap_err();
        assert_eq!(e, RequestError::Conflict("near_max", "near_min_depth_m"));
    }

    #[test]
    fn bad_configs_say_why() {
        let e = policy(
            &pb::AdaptiveConfig {
                fence: Some(40.0),
                ..cfg()
            },
            &CAPS,
            None,
        )
        .unwrap_err();
        assert!(e.to_string().contains("fence < near_min < near_max"), "{e}");
        let e = policy(
            &pb::AdaptiveConfig {
                trigger_fraction: 2.0,
                ..cfg()
            },
            &CAPS,
            None,
        )
        .unwrap_err();
        assert!(e.to_string().contains("trigger_fraction"), "{e}");
        let e = policy(
            &pb::AdaptiveConfig {
                fence: None,
                ..cfg()
            },
            &CAPS,
            None,
        )
        .unwrap_err();
        assert!(e.to_string().contains("missing fence"), "{e}");
        let binary_only = Capabilities {
            continuous: None,
            ..CAPS
        };
        assert!(policy(&cfg(), &binary_only, None).is_err());
    }
}
