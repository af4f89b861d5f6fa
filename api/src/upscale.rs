//! `upscale=`: binary and quantized requests on a small pair run on the pair upsampled by a whole
//! factor, the planes tested at that many times their disparity, each plane's confidence averaged back
//! over the factor's blocks (docs/http-api.md, upscaling). The rule for `upscale=auto` is the
//! bundle's (`heads.binary.upscale` in its manifest); the Python reference (`bi3d_model.upscale`)
//! applies the same one, and the end-to-end tests compare the two.

use serde::{Deserialize, Serialize};

use crate::error::RequestError;

/// The binary head's rule: factor `round(sqrt(reference_pixels / (H·W)))` within `[1, max_factor]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct UpscaleRule {
    pub reference_pixels: u64,
    pub max_factor: u32,
}

impl UpscaleRule {
    /// The rule's factor for an image, before the planes are considered.
    pub fn auto_factor(&self, height: u32, width: u32) -> u32 {
        let pixels = (height as f64 * width as f64).max(1.0);
        let s = ((self.reference_pixels as f64 / pixels).sqrt() + 0.5).floor();
        (s as u32).clamp(1, self.max_factor.max(1))
    }
}

/// What a request asked for.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Upscale {
    /// The bundle's rule, lowered until the largest plane fits the head's range (1 without a rule).
    Auto,
    /// A fixed factor, 2 or more.
    Factor(u32),
    /// The input's size (`upscale=1`, the default).
    #[default]
    Off,
}

impl Upscale {
    pub fn parse(s: &str) -> Result<Upscale, RequestError> {
        match s.trim() {
            "auto" => Ok(Upscale::Auto),
            "1" => Ok(Upscale::Off),
            v => match v.parse::<u32>() {
                Ok(n) if n >= 2 => Ok(Upscale::Factor(n)),
                _ => Err(RequestError::BadParameter {
                    name: "upscale".into(),
                    expected: "auto or a whole factor (1 = the input's size)",
                    value: s.to_string(),
                }),
            },
        }
    }

    /// Checks a fixed factor against the bundle's rule and the plan's largest plane (known before
    /// the image is): within `max_factor`, and the largest plane times the factor within the head's
    /// maximum disparity.
    pub fn check(
        &self,
        rule: Option<&UpscaleRule>,
        max_plane: u32,
        max_disparity: u32,
    ) -> Result<(), RequestError> {
        let Upscale::Factor(s) = *self else {
            return Ok(());
        };
        let Some(rule) = rule else {
            return Err(RequestError::Upscale(format!(
                "upscale must be 1 or auto for this model (its binary head has no upscale rule), got {s}"
            )));
        };
        if s > rule.max_factor {
            return Err(RequestError::Upscale(format!(
                "upscale must be auto or a factor within 1..{}, got {s}",
                rule.max_factor
            )));
        }
        if max_plane as u64 * s as u64 > max_disparity as u64 {
            return Err(RequestError::Upscale(format!(
                "upscale {s} tests the {max_plane} px plane at {} px, beyond the model's {max_disparity} px; \
                 use a smaller factor or upscale=auto",
                max_plane as u64 * s as u64
            )));
        }
        Ok(())
    }

    /// The factor a checked request runs at on a `height`×`width` pair: a fixed factor as asked;
    /// `auto`'s lowered until the largest plane times it is within the head's maximum disparity and
    /// `fits` (the server's input limits at that factor) holds.
    pub fn factor(
        &self,
        rule: Option<&UpscaleRule>,
        height: u32,
        width: u32,
        max_plane: u32,
        max_disparity: u32,
        fits: impl Fn(u32) -> bool,
    ) -> u32 {
        match *self {
            Upscale::Off => 1,
            Upscale::Factor(s) => s,
            Upscale::Auto => {
                let Some(rule) = rule else { return 1 };
                let mut s = rule.auto_factor(height, width);
                while s > 1 && (max_plane as u64 * s as u64 > max_disparity as u64 || !fits(s)) {
                    s -= 1;
                }
                s
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const RULE: UpscaleRule = UpscaleRule {
        reference_pixels: 290_000,
        max_factor: 3,
    };

    #[test]
    fn parses_auto_and_factors() {
        assert_eq!(Upscale::parse("auto").unwrap(), Upscale::Auto);
        assert_eq!(Upscale::parse("1").unwrap(), Upscale::Off);
        assert_eq!(Upscale::parse("2").unwrap(), Upscale::Factor(2));
        for bad in ["0", "-1", "1.5", "x", ""] {
            let e = Upscale::parse(bad).unwrap_err();
            assert_eq!(e.code(), "bad_parameter", "{bad}");
        }
    }

    #[test]
    fn auto_follows_the_rule_and_the_planes() {
        // 0.29 MP / (288·384) = 2.62 -> sqrt 1.62 -> 2; 434x383: 1.74 -> 1.32 -> 1; 128x213 -> 3
        assert_eq!(RULE.auto_factor(288, 384), 2);
        assert_eq!(RULE.auto_factor(383, 434), 1);
        assert_eq!(RULE.auto_factor(128, 213), 3);
        assert_eq!(RULE.auto_factor(16, 16), 3, "clamped to max_factor");
        assert_eq!(RULE.auto_factor(2160, 3840), 1);
        let a = Upscale::Auto;
        let any = |_| true;
        assert_eq!(a.factor(Some(&RULE), 128, 213, 60, 192, any), 3);
        // 3 x 96 > 192 and 2 x 96 = 192: lowered to 2; 2 x 120 > 192: to 1
        assert_eq!(a.factor(Some(&RULE), 128, 213, 96, 192, any), 2);
        assert_eq!(a.factor(Some(&RULE), 128, 213, 120, 192, any), 1);
        // the server's limits lower it the same way
        assert_eq!(a.factor(Some(&RULE), 128, 213, 60, 192, |s| s <= 2), 2);
        assert_eq!(a.factor(Some(&RULE), 128, 213, 60, 192, |_| false), 1);
        assert_eq!(
            a.factor(None, 128, 213, 6, 192, any),
            1,
            "no rule: the input's size"
        );
        assert_eq!(Upscale::Off.factor(Some(&RULE), 16, 16, 6, 192, any), 1);
        assert_eq!(
            Upscale::Factor(3).factor(Some(&RULE), 16, 16, 6, 192, |_| false),
            3
        );
    }

    #[test]
    fn fixed_factors_are_checked_with_the_reason() {
        assert!(Upscale::Factor(3).check(Some(&RULE), 63, 192).is_ok());
        let e = Upscale::Factor(4).check(Some(&RULE), 6, 192).unwrap_err();
        assert_eq!(e.code(), "bad_upscale");
        assert!(e.to_string().contains("within 1..3"), "{e}");
        let e = Upscale::Factor(3).check(Some(&RULE), 66, 192).unwrap_err();
        assert!(e.to_string().contains("66 px plane at 198 px"), "{e}");
        let e = Upscale::Factor(2).check(None, 6, 192).unwrap_err();
        assert!(e.to_string().contains("no upscale rule"), "{e}");
        assert!(Upscale::Auto.check(None, 190, 192).is_ok());
    }
}
