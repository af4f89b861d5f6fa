//! Each pixel's disparity uncertainty σ, px, from its monotone plane-confidence curve, and the bound a
//! request sets on it.
//!
//! C(d) = P(disparity > d), made non-increasing over the planes, is a survival function: where it
//! crosses 0.84 and 0.16 is a one-sigma interval of the pixel's disparity for a Gaussian. σ is half
//! that interval, times the bundle's scale for the head (fitted on generated scenes so that 68 % of
//! the pixels are within 1σ of the truth; `heads.<head>.uncertainty_scale`). The curve runs from
//! (0, 1) to (max, 0) where the planes do not reach the ends, and is linear between planes.
//! The reference is `bi3d_model.uncertainty`; both compute in float32 in the same order.

use bi3d_api::request::UncertaintyBound;
use bi3d_api::Calibration;

/// Where a non-increasing curve (values `v` at ascending positions `x`) first falls below `q`.
#[inline]
fn crossing(x: &[f32], v: impl Fn(usize) -> f32, q: f32) -> f32 {
    if v(0) < q {
        return x[0];
    }
    for i in 1..x.len() {
        let (a, b) = (v(i - 1), v(i));
        if b < q {
            let t = (a - q) / (a - b);
            return x[i - 1] + t * (x[i] - x[i - 1]);
        }
    }
    x[x.len() - 1]
}

/// σ, px, for every pixel of monotone confidences `conf` `[N][P]` at ascending `planes` (px) of a
/// head whose range ends at `max`, times `scale`.
pub fn sigma(conf: &[f32], planes: &[u32], max: u32, pixels: usize, scale: f32) -> Vec<f32> {
    let n = planes.len();
    let lead = planes.first().is_some_and(|&p| p > 0);
    let tail = planes.last().is_some_and(|&p| p < max);
    let mut x: Vec<f32> = Vec::with_capacity(n + 2);
    if lead {
        x.push(0.0);
    }
    x.extend(planes.iter().map(|&p| p as f32));
    if tail {
        x.push(max as f32);
    }
    let off = lead as usize;
    (0..pixels)
        .map(|p| {
            let v = |i: usize| {
                if lead && i == 0 {
                    1.0
                } else if tail && i == n + off {
                    0.0
                } else {
                    conf[(i - off) * pixels + p]
                }
            };
            let hi = crossing(&x, v, 0.84);
            let lo = crossing(&x, v, 0.16);
            scale * ((lo - hi) * 0.5)
        })
        .collect()
}

/// What a bound kept: the σ in force at the bound (px; none for a bound in metres, which varies per
/// pixel) and the share of the pixels with a disparity it kept.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kept {
    pub bound_px: Option<f32>,
    pub density: f64,
}

/// Marks the pixels over `bound` invalid (their disparity NaN; the caller marks the mode's other
/// outputs from the returned mask) and says what it kept. `disparity` NaN: no disparity, not counted.
pub fn apply(
    bound: UncertaintyBound,
    sigma: &[f32],
    disparity: &mut [f32],
    calibration: Option<&Calibration>,
) -> (Vec<bool>, Kept) {
    let has = |i: usize| disparity[i].is_finite() && sigma[i].is_finite();
    let valid: Vec<usize> = (0..sigma.len()).filter(|&i| has(i)).collect();
    let (over, bound_px): (Vec<bool>, Option<f32>) = match bound {
        UncertaintyBound::MaxPx(b) => (
            sigma.iter().map(|&s| s > b as f32).collect(),
            Some(b as f32),
        ),
        UncertaintyBound::MaxMetres(b) => {
            let cal = calibration.expect("validation: a bound in metres has a calibration");
            let over = (0..sigma.len())
                .map(|i| sigma_metres(sigma[i], disparity[i], cal).is_none_or(|m| m > b as f32))
                .collect();
            (over, None)
        }
        UncertaintyBound::Keep(f) => {
            let mut s: Vec<f32> = valid.iter().map(|&i| sigma[i]).collect();
            s.sort_by(f32::total_cmp);
            let keep = ((s.len() as f64 * f).round() as usize).min(s.len());
            let bound = if keep == 0 {
                f32::NEG_INFINITY
            } else {
                s[keep - 1]
            };
            (
                sigma.iter().map(|&v| v > bound).collect(),
                (keep > 0).then_some(bound),
            )
        }
    };
    let mut kept = 0usize;
    for &i in &valid {
        if over[i] {
            disparity[i] = f32::NAN;
        } else {
            kept += 1;
        }
    }
    let density = if valid.is_empty() {
        1.0
    } else {
        kept as f64 / valid.len() as f64
    };
    (over, Kept { bound_px, density })
}

/// The depth's σ, metres: σ_Z = Z²·σ_d / (f·B) with Z = f·B / (d + doffs); None where the pixel has no
/// finite depth.
pub fn sigma_metres(sigma_px: f32, disparity: f32, cal: &Calibration) -> Option<f32> {
    let fb = (cal.focal_px * cal.baseline_m) as f32;
    let d = disparity + cal.doffs as f32;
    (sigma_px.is_finite() && disparity.is_finite() && d > 0.0).then(|| sigma_px * fb / (d * d))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_step_between_two_planes_has_a_third_of_a_step() {
        // planes 0, 3, 6, 9: one pixel sure it is in [3, 6], one spread over [0, 9]
        let conf = [1.0, 1.0, 1.0, 0.8, 0.0, 0.4, 0.0, 0.1];
        let s = sigma(&conf, &[0, 3, 6, 9], 9, 2, 1.0);
        // 0.84 at 3 + 3·0.16, 0.16 at 3 + 3·0.84: half of 3·0.68
        assert!((s[0] - 1.02).abs() < 1e-5, "{}", s[0]);
        // 0.84 at 0 + 3·(1 - 0.84)/(1 - 0.8) = 2.4; 0.16 at 6 + 3·(0.4 - 0.16)/(0.4 - 0.1) = 8.4
        assert!((s[1] - 3.0).abs() < 1e-5, "{}", s[1]);
        assert!((sigma(&conf, &[0, 3, 6, 9], 9, 2, 0.5)[1] - 1.5).abs() < 1e-5);
    }

    #[test]
    fn the_curve_reaches_the_ends_of_the_range() {
        // one plane at 96 of [0, 192]: a pixel at 0.5 there crosses 0.84 at 96·0.16/0.5 and 0.16 at
        // 96 + 96·0.34/0.5
        let s = sigma(&[0.5], &[96], 192, 1, 1.0);
        let want = ((96.0 + 96.0 * 0.68) - 96.0 * 0.32) / 2.0;
        assert!((s[0] - want).abs() < 1e-3, "{} vs {want}", s[0]);
    }

    #[test]
    fn bounds_keep_the_certain_pixels() {
        let sigma = [0.5, 2.0, 1.0, 4.0, 0.2];
        let mut d = [10.0, 20.0, f32::NAN, 40.0, 50.0];
        let (over, kept) = apply(UncertaintyBound::MaxPx(1.5), &sigma, &mut d, None);
        assert_eq!(over, vec![false, true, false, true, false]);
        assert!(d[0] == 10.0 && d[1].is_nan() && d[3].is_nan() && d[4] == 50.0);
        assert!(
            (kept.density - 0.5).abs() < 1e-12,
            "2 of the 4 with a disparity"
        );
        let mut d = [10.0, 20.0, 30.0, 40.0, 50.0];
        let (_, kept) = apply(UncertaintyBound::Keep(0.6), &sigma, &mut d, None);
        assert_eq!(kept.bound_px, Some(1.0));
        assert_eq!(d.iter().filter(|v| v.is_finite()).count(), 3);
        let cal = Calibration::full(100.0, 0.5, None, None, 0.0, None).unwrap();
        // Z = 50 / d: at d = 10 Z = 5 m, σ_Z = 25·σ_d/50 = 0.25 m for σ_d 0.5
        assert!((sigma_metres(0.5, 10.0, &cal).unwrap() - 0.25).abs() < 1e-6);
        let mut d = [10.0, 20.0, 30.0, 40.0, 50.0];
        let (over, _) = apply(UncertaintyBound::MaxMetres(0.2), &sigma, &mut d, Some(&cal));
        assert_eq!(over, vec![true, true, false, false, false]);
    }
}
