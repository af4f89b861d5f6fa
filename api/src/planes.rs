//! Plane planning: which disparity planes a mode tests, snapped to what the network can test.
//!
//! The same rules as `model/bi3d_model/planes.py` (the reference pipeline); the unit tests below and
//! the Python tests read the same vectors (`tests/data/plane-vectors.json`), because end-to-end tests
//! compare the two implementations.
//!
//! - A testable plane is a multiple of the head's plane step (the feature stride, 3 px for Bi3D) in
//!   `[0, max_disparity]`. A requested disparity snaps to the nearest one (ties round up).
//! - quantized `levels = N`: N−1 planes at `i·max/N`, i = 1..N−1, snapped (docs/DESIGN.md: "levels=8 means
//!   7 planes"); the bins are `[0, d_1] … [d_{N−1}, max]`.
//! - selective `[A, B]`: `d_min` = A snapped down, `d_max` = B snapped up, then `d_max − d_min` grown
//!   to the head's range multiple (RegNet3D needs multiples of 48 px), upwards first, then downwards.

use std::cmp::Ordering;

use crate::{Mode, RequestError};

/// The plane rules of one head of a bundle, read from its manifest.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlaneRules {
    pub plane_step: u32,
    pub max_disparity: u32,
    pub range_multiple: u32,
}

/// Uniform planes `d_min, d_min + step, …, d_max` for the continuous head (step: the head's plane
/// step, or a multiple of it when a plane budget is spread over a wider range).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlaneRange {
    pub d_min_px: u32,
    pub d_max_px: u32,
    pub step_px: u32,
}

impl PlaneRange {
    /// The planes of the range, ascending.
    pub fn planes(&self) -> Vec<u32> {
        (self.d_min_px..=self.d_max_px)
            .step_by(self.step_px.max(1) as usize)
            .collect()
    }
}

/// What a request runs: its mode and the planes it tests, all multiples of the plane step,
/// ascending. One value, so a mode and a plan cannot disagree.
#[derive(Debug, Clone, PartialEq)]
pub enum PlanePlan {
    /// One geo-fence plane.
    Binary { plane_px: u32 },
    /// N planes, N+1 levels.
    Quantized { planes_px: Vec<u32> },
    /// Continuous depth inside the range, every pixel outside labelled closer / farther.
    Selective(PlaneRange),
    /// Continuous depth over the whole range `[0, max]`.
    Full(PlaneRange),
}

impl PlanePlan {
    pub fn mode(&self) -> Mode {
        match self {
            PlanePlan::Binary { .. } => Mode::Binary,
            PlanePlan::Quantized { .. } => Mode::Quantized,
            PlanePlan::Selective(_) => Mode::Selective,
            PlanePlan::Full(_) => Mode::Full,
        }
    }

    /// The disparities of the planes SegNet will run, ascending.
    pub fn planes(&self) -> Vec<u32> {
        match self {
            PlanePlan::Binary { plane_px } => vec![*plane_px],
            PlanePlan::Quantized { planes_px } => planes_px.clone(),
            PlanePlan::Selective(r) | PlanePlan::Full(r) => r.planes(),
        }
    }

    /// The continuous head's range (selective, full).
    pub fn range(&self) -> Option<&PlaneRange> {
        match self {
            PlanePlan::Selective(r) | PlanePlan::Full(r) => Some(r),
            _ => None,
        }
    }
}

fn planes_err(msg: String) -> RequestError {
    RequestError::Planes(msg)
}

impl PlaneRules {
    /// Nearest testable plane; ties round up (floor(d/step + 0.5)).
    pub fn snap(&self, disparity_px: f64) -> Result<u32, RequestError> {
        if !disparity_px.is_finite() {
            return Err(planes_err(format!(
                "disparity must be a finite number, got {}",
                fmt_num(disparity_px)
            )));
        }
        if disparity_px < 0.0 || disparity_px > self.max_disparity as f64 {
            return Err(planes_err(format!(
                "disparity must be within [0, {}] px, got {}",
                self.max_disparity,
                fmt_num(disparity_px)
            )));
        }
        let k = (disparity_px / self.plane_step as f64 + 0.5).floor() as u32;
        Ok((k * self.plane_step).min(self.max_disparity))
    }

    /// Distinct planes strictly inside (0, max_disparity), plus one.
    pub fn max_levels(&self) -> u32 {
        (self.max_disparity - 1) / self.plane_step + 1
    }

    pub fn uniform_levels(&self, levels: u32) -> Result<Vec<u32>, RequestError> {
        let max = self.max_levels();
        if levels < 2 || levels > max {
            return Err(planes_err(format!(
                "levels must be between 2 and {max}, got {levels}"
            )));
        }
        (1..levels)
            .map(|i| self.snap(i as f64 * self.max_disparity as f64 / levels as f64))
            .collect()
    }

    pub fn explicit_planes(&self, planes_px: &[f64]) -> Result<Vec<u32>, RequestError> {
        if planes_px.is_empty() {
            return Err(planes_err("planes must list at least one disparity".into()));
        }
        let max = self.max_levels() - 1;
        if planes_px.len() > max as usize {
            return Err(planes_err(format!(
                "at most {max} planes, got {}",
                planes_px.len()
            )));
        }
        for w in planes_px.windows(2) {
            if w[1].partial_cmp(&w[0]) != Some(Ordering::Greater) {
                return Err(planes_err(format!(
                    "planes must be strictly ascending, got {} then {}",
                    fmt_num(w[0]),
                    fmt_num(w[1])
                )));
            }
        }
        let snapped = planes_px
            .iter()
            .map(|&d| self.snap(d))
            .collect::<Result<Vec<_>, _>>()?;
        for i in 1..snapped.len() {
            if snapped[i] == snapped[i - 1] {
                return Err(planes_err(format!(
                    "planes {} and {} both snap to {} px; planes must be at least {} px apart",
                    fmt_num(planes_px[i - 1]),
                    fmt_num(planes_px[i]),
                    snapped[i],
                    self.plane_step
                )));
            }
        }
        Ok(snapped)
    }

    pub fn selective_range(&self, lo: f64, hi: f64) -> Result<(u32, u32), RequestError> {
        for v in [lo, hi] {
            if !v.is_finite() || v < 0.0 || v > self.max_disparity as f64 {
                return Err(planes_err(format!(
                    "range bounds must be within [0, {}] px, got {}",
                    self.max_disparity,
                    fmt_num(v)
                )));
            }
        }
        if lo.partial_cmp(&hi) != Some(Ordering::Less) {
            return Err(planes_err(format!(
                "min must be smaller than max, got min={} max={}",
                fmt_num(lo),
                fmt_num(hi)
            )));
        }
        let step = self.plane_step as f64;
        let mut d_min = (lo / step).floor() as u32 * self.plane_step;
        let mut d_max = ((hi / step).ceil() as u32 * self.plane_step).min(self.max_disparity);
        let m = self.range_multiple;
        let span = (d_max - d_min).max(m);
        let span = span.div_ceil(m) * m;
        if span > self.max_disparity {
            return Err(planes_err(format!(
                "the range cannot be wider than [0, {}] px",
                self.max_disparity
            )));
        }
        d_max = d_min + span;
        if d_max > self.max_disparity {
            d_max = self.max_disparity;
            d_min = d_max - span;
        }
        Ok((d_min, d_max))
    }
}

impl PlaneRules {
    /// The finest uniform plane set covering `[lo, hi]` (snapped outwards) with at most `budget`
    /// planes: the step is the smallest multiple of the plane step that fits, and the range grows
    /// farther (down from `hi`) to a whole number of steps. Adaptive depth uses it to keep its plane
    /// budget when its range grows.
    pub fn budgeted_range(
        &self,
        lo: f64,
        hi: f64,
        budget: u32,
    ) -> Result<(u32, u32, u32), RequestError> {
        if budget < 2 {
            return Err(planes_err(format!(
                "the plane budget must be at least 2, got {budget}"
            )));
        }
        let (d_min, d_max) = self.selective_range(lo, hi)?;
        let span = d_max - d_min;
        let mut step = self.plane_step;
        loop {
            let intervals = span.div_ceil(step);
            if intervals < budget {
                let covered = intervals * step;
                let (lo, hi) = if covered <= d_max {
                    (d_max - covered, d_max)
                } else {
                    (0, covered)
                };
                if hi > self.max_disparity {
                    return Err(planes_err(format!(
                        "no plane spacing covers [{d_min}, {d_max}] px with {budget} planes"
                    )));
                }
                return Ok((lo, hi, step));
            }
            step += self.plane_step;
        }
    }
}

/// `12`, `12.5`: numbers as a person wrote them, for error messages.
/// A number as a message shows it: integers plainly, very large or very small ones in scientific
/// notation (1e308 is "1e308", not 309 digits).
/// A computed number in a message at a fixed precision: `decimals` places while it has at most 9
/// digits before the point, else in scientific notation (`1.000e296`), so a message never grows with
/// what a client's extreme input made of it.
pub fn fmt_fixed(v: f64, decimals: usize) -> String {
    if v.is_finite() && v.abs() < 1e9 {
        format!("{v:.decimals$}")
    } else {
        format!("{v:.3e}")
    }
}

/// A client's number as a message quotes it: as written when short, in scientific notation when it is
/// very large or very small (at most 24 characters).
pub fn fmt_num(v: f64) -> String {
    if v.fract() == 0.0 && v.abs() < 1e15 {
        format!("{}", v as i64)
    } else if v != 0.0 && (v.abs() >= 1e15 || v.abs() < 1e-4) {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}

/// `[0, d_1, …, d_N, max]`: the N+1 bins of a plane set.
pub fn bin_edges(planes_px: &[u32], max_disparity: u32) -> Vec<f32> {
    let mut e = Vec::with_capacity(planes_px.len() + 2);
    e.push(0.0);
    e.extend(planes_px.iter().map(|&p| p as f32));
    e.push(max_disparity as f32);
    e
}

/// Bin midpoints: the disparity a quantized pixel is given.
pub fn bin_midpoints(planes_px: &[u32], max_disparity: u32) -> Vec<f32> {
    let e = bin_edges(planes_px, max_disparity);
    e.windows(2).map(|w| (w[0] + w[1]) / 2.0).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const R2: PlaneRules = PlaneRules {
        plane_step: 3,
        max_disparity: 192,
        range_multiple: 3,
    };

    /// The vectors the Python tests read too (`model/tests/test_planes.py`).
    fn vectors() -> serde_json::Value {
        serde_json::from_str(include_str!("../../tests/data/plane-vectors.json")).unwrap()
    }

    fn rules(v: &serde_json::Value, case: &serde_json::Value) -> PlaneRules {
        let r = &v["rules"][case["rules"].as_str().unwrap()];
        let n = |k: &str| r[k].as_u64().unwrap() as u32;
        PlaneRules {
            plane_step: n("plane_step"),
            max_disparity: n("max_disparity"),
            range_multiple: n("range_multiple"),
        }
    }

    fn f64s(v: &serde_json::Value) -> Vec<f64> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    }

    fn u32s(v: &serde_json::Value) -> Vec<u32> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as u32)
            .collect()
    }

    /// Checks one case: `got` against the case's `key`, or its error substring.
    fn check<T: std::fmt::Debug + PartialEq>(
        case: &serde_json::Value,
        got: Result<T, RequestError>,
        want: impl FnOnce(&serde_json::Value) -> T,
        key: &str,
    ) {
        match case.get("error").and_then(|e| e.as_str()) {
            Some(e) => {
                let msg = match got {
                    Ok(v) => panic!("{case}: expected an error, got {v:?}"),
                    Err(e) => e.to_string(),
                };
                assert!(msg.contains(e), "{case}: {msg}");
            }
            None => {
                let got = got.unwrap_or_else(|e| panic!("{case}: {e}"));
                assert_eq!(got, want(&case[key]), "{case}")
            }
        }
    }

    #[test]
    fn shared_vectors() {
        let v = vectors();
        let cases = |name: &str| v[name].as_array().unwrap().clone();
        for c in cases("snap") {
            let r = rules(&v, &c);
            check(
                &c,
                r.snap(c["disparity"].as_f64().unwrap()),
                |p| p.as_u64().unwrap() as u32,
                "plane",
            );
        }
        for c in cases("uniform_levels") {
            let r = rules(&v, &c);
            check(
                &c,
                r.uniform_levels(c["levels"].as_u64().unwrap() as u32),
                u32s,
                "planes",
            );
        }
        for c in cases("explicit_planes") {
            let r = rules(&v, &c);
            check(
                &c,
                r.explicit_planes(&f64s(&c["planes_in"])),
                u32s,
                "planes",
            );
        }
        for c in cases("selective_range") {
            let r = rules(&v, &c);
            let got = r.selective_range(c["min"].as_f64().unwrap(), c["max"].as_f64().unwrap());
            check(
                &c,
                got,
                |p| (p[0].as_u64().unwrap() as u32, p[1].as_u64().unwrap() as u32),
                "range",
            );
        }
        for c in cases("bin_midpoints") {
            let got = bin_midpoints(
                &u32s(&c["planes"]),
                c["max_disparity"].as_u64().unwrap() as u32,
            );
            let want: Vec<f32> = f64s(&c["midpoints"]).iter().map(|&x| x as f32).collect();
            assert_eq!(got, want, "{c}");
        }
    }

    #[test]
    fn what_json_cannot_hold() {
        assert!(R2.snap(f64::NAN).is_err());
        assert_eq!(R2.max_levels(), 64);
        assert_eq!(R2.uniform_levels(16).unwrap().len(), 15);
        assert_eq!(
            R2.uniform_levels(64).unwrap(),
            (1..64).map(|i| 3 * i).collect::<Vec<_>>()
        );
        assert!(R2.explicit_planes(&[]).is_err());
    }

    #[test]
    fn budgeted_ranges_coarsen_the_step() {
        assert_eq!(R2.budgeted_range(30.0, 60.0, 11).unwrap(), (30, 60, 3));
        assert_eq!(R2.budgeted_range(30.0, 60.0, 6).unwrap(), (30, 60, 6));
        assert_eq!(R2.budgeted_range(6.0, 60.0, 11).unwrap(), (6, 60, 6));
        assert_eq!(R2.budgeted_range(6.0, 60.0, 4).unwrap(), (6, 60, 18));
        // [9, 48] is 39 px: 8 planes 6 px apart cover it when the range grows to 6 px
        assert_eq!(R2.budgeted_range(9.0, 48.0, 9).unwrap(), (6, 48, 6));
        assert_eq!(R2.budgeted_range(1.0, 10.0, 2).unwrap(), (0, 12, 12));
        assert!(R2.budgeted_range(6.0, 60.0, 1).is_err());
    }

    #[test]
    fn numbers_in_messages_stay_short() {
        assert_eq!(fmt_num(1e308), "1e308");
        assert_eq!(fmt_num(-1e-300), "-1e-300");
        assert!(fmt_num(0.1 + 0.2).len() <= 24);
        assert_eq!(fmt_fixed(1e300, 1), "1.000e300");
        assert_eq!(fmt_fixed(38.96103, 1), "39.0");
        assert_eq!(fmt_fixed(f64::INFINITY, 3), "inf");
        assert_eq!(fmt_num(12.0), "12");
        assert_eq!(fmt_num(4.5), "4.5");
        let e = R2.snap(1e308).unwrap_err().to_string();
        assert!(e.len() < 100, "{e}");
    }

    #[test]
    fn range_plans() {
        let plan = PlanePlan::Selective(PlaneRange {
            d_min_px: 15,
            d_max_px: 27,
            step_px: 3,
        });
        assert_eq!(plan.planes(), vec![15, 18, 21, 24, 27]);
        let plan = PlanePlan::Full(PlaneRange {
            d_min_px: 12,
            d_max_px: 60,
            step_px: 12,
        });
        assert_eq!(plan.planes(), vec![12, 24, 36, 48, 60]);
    }
}
