//! Latency budgets (`budget_ms`): which plane plans a request may be answered with, finest first.
//!
//! With a budget, the request's plane set is a ceiling, and the server answers with the first plan of
//! [`PlanePlan::ladder`] whose predicted completion fits:
//! - binary: its one plane, or nothing;
//! - quantized: evenly spread subsets of the requested planes, every `s`-th plane counted from the
//!   plane nearest the middle of the requested planes (`s` = 1, 2, …), so the middle plane is always
//!   kept and the subsets stay symmetric; the last rung is the middle plane alone;
//! - selective and full: the same range at coarser plane steps (multiples of the model's step, when
//!   its continuous head takes the step as an input), each step's range grown to a whole number of
//!   steps farther first (as adaptive depth does), down to two planes.
//!
//! Pure planning over [`PlaneRules`]; the cost model that predicts each rung's time is the server's.

use crate::planes::{fmt_fixed, fmt_num};
use crate::{PlanePlan, PlaneRange, PlaneRules, RequestError};

/// The largest budget accepted: ten minutes. A budget is a latency goal; more than this is a typo.
pub const MAX_BUDGET_MS: f64 = 600_000.0;

/// Checks a budget as a client sent it: a finite number of milliseconds in `(0, MAX_BUDGET_MS]`.
pub fn check_budget(name: &str, v: f64) -> Result<f64, RequestError> {
    if !v.is_finite() || v <= 0.0 || v > MAX_BUDGET_MS {
        return Err(RequestError::BadParameter {
            name: name.to_string(),
            expected: "a number of milliseconds above 0 and at most 600000",
            value: fmt_num(v),
        });
    }
    Ok(v)
}

/// Every `stride`-th plane counted from index `mid` both ways, ascending.
fn strided(planes: &[u32], mid: usize, stride: usize) -> Vec<u32> {
    let below = (0..=mid).rev().step_by(stride).collect::<Vec<_>>();
    let mut idx: Vec<usize> = below.into_iter().rev().collect();
    idx.extend((mid + stride..planes.len()).step_by(stride));
    idx.into_iter().map(|i| planes[i]).collect()
}

/// The index of the plane nearest the middle of the planes' span (ties: the lower index).
fn middle(planes: &[u32]) -> usize {
    let (lo, hi) = (planes[0] as f64, planes[planes.len() - 1] as f64);
    let m = (lo + hi) / 2.0;
    let mut best = 0;
    for (i, &p) in planes.iter().enumerate() {
        if (p as f64 - m).abs() < (planes[best] as f64 - m).abs() {
            best = i;
        }
    }
    best
}

/// Evenly spread subsets of `planes` (ascending), from all of them to the middle plane alone; each
/// strictly smaller than the one before.
pub fn spread_subsets(planes: &[u32]) -> Vec<Vec<u32>> {
    if planes.is_empty() {
        return Vec::new();
    }
    let mid = middle(planes);
    let mut out: Vec<Vec<u32>> = Vec::new();
    for stride in 1..=planes.len() {
        let s = strided(planes, mid, stride);
        if out.last().is_none_or(|l| s.len() < l.len()) {
            let alone = s.len() == 1;
            out.push(s);
            if alone {
                break;
            }
        }
    }
    out
}

impl PlaneRules {
    /// `range` at each coarser step the head can take, finest first (the range itself first): the
    /// step is a multiple of the plane step, the range grows to a whole number of steps (farther
    /// first, then nearer, within `[0, max_disparity]`); steps that cannot cover the range are
    /// skipped, and of equal plane counts the finest step is kept. Down to two planes.
    pub fn step_ladder(&self, range: PlaneRange) -> Vec<PlaneRange> {
        let span = range.d_max_px - range.d_min_px;
        let mut out = vec![range];
        let mut planes = span / range.step_px.max(1) + 1;
        let mut step = range.step_px.max(self.plane_step);
        while planes > 2 && step < self.max_disparity {
            step += self.plane_step;
            let intervals = span.div_ceil(step).max(1);
            if intervals + 1 >= planes {
                continue;
            }
            let covered = intervals * step;
            let (lo, hi) = if covered <= range.d_max_px {
                (range.d_max_px - covered, range.d_max_px)
            } else {
                (0, covered)
            };
            if hi > self.max_disparity {
                continue;
            }
            planes = intervals + 1;
            out.push(PlaneRange {
                d_min_px: lo,
                d_max_px: hi,
                step_px: step,
            });
        }
        out
    }
}

impl PlanePlan {
    /// The plans a budget may choose from, finest first; the first is the plan itself and the last
    /// the smallest useful answer. `coarser_steps`: whether the continuous head can space planes
    /// wider than its trained step.
    pub fn ladder(&self, rules: &PlaneRules, coarser_steps: bool) -> Vec<PlanePlan> {
        match self {
            PlanePlan::Binary { .. } => vec![self.clone()],
            PlanePlan::Quantized { planes_px } => spread_subsets(planes_px)
                .into_iter()
                .map(|planes_px| PlanePlan::Quantized { planes_px })
                .collect(),
            PlanePlan::Selective(r) | PlanePlan::Full(r) => {
                let full = matches!(self, PlanePlan::Full(_));
                let ranges = if coarser_steps {
                    rules.step_ladder(*r)
                } else {
                    vec![*r]
                };
                ranges
                    .into_iter()
                    .map(|r| {
                        if full {
                            PlanePlan::Full(r)
                        } else {
                            PlanePlan::Selective(r)
                        }
                    })
                    .collect()
            }
        }
    }
}

/// Why a budget was refused: the cheapest plan's predicted time and its parts.
pub fn too_small_message(
    budget_ms: f64,
    predicted_min_ms: f64,
    what: &str,
    work_ms: f64,
    queued_ms: f64,
    spent_ms: f64,
) -> String {
    format!(
        "the budget of {} ms is below the predicted minimum of {} ms for {what} ({} ms of work, {} ms of work queued ahead, {} ms already spent decoding, with the margin for the 90th percentile); raise budget_ms or send a smaller image",
        fmt_num(budget_ms),
        fmt_fixed(predicted_min_ms, 1),
        fmt_fixed(work_ms, 1),
        fmt_fixed(queued_ms, 1),
        fmt_fixed(spent_ms, 1)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    const R: PlaneRules = PlaneRules {
        plane_step: 3,
        max_disparity: 192,
        range_multiple: 3,
    };

    #[test]
    fn budgets_are_checked() {
        assert_eq!(check_budget("budget_ms", 250.0).unwrap(), 250.0);
        for bad in [0.0, -5.0, f64::NAN, f64::INFINITY, 1e12] {
            let e = check_budget("budget_ms", bad).unwrap_err();
            assert_eq!(e.code(), "bad_parameter", "{bad}");
        }
    }

    #[test]
    fn quantized_subsets_keep_the_middle_plane() {
        // levels=8: 7 planes, the middle one 96
        let planes = R.uniform_levels(8).unwrap();
        assert_eq!(planes, vec![24, 48, 72, 96, 120, 144, 168]);
        let s = spread_subsets(&planes);
        assert_eq!(s, vec![planes.clone(), vec![48, 96, 144], vec![96]]);
        for sub in &s {
            assert!(sub.contains(&96));
            assert!(sub.windows(2).all(|w| w[0] < w[1]));
        }
        assert!(s.windows(2).all(|w| w[1].len() < w[0].len()));
        assert_eq!(spread_subsets(&[30]), vec![vec![30]]);
        // explicit, uneven planes: the middle of their span (30) is kept
        let s = spread_subsets(&[9, 21, 30, 45, 51]);
        assert_eq!(s.last().unwrap(), &vec![30]);
        assert_eq!(s[1], vec![9, 30, 51]);
    }

    #[test]
    fn continuous_steps_coarsen_to_two_planes() {
        let full = PlaneRange {
            d_min_px: 0,
            d_max_px: 192,
            step_px: 3,
        };
        let l = R.step_ladder(full);
        let steps: Vec<u32> = l.iter().map(|r| r.step_px).collect();
        assert_eq!(steps, vec![3, 6, 12, 24, 48, 96, 192]);
        assert!(l.iter().all(|r| r.d_min_px == 0 && r.d_max_px == 192));
        let sel = PlaneRange {
            d_min_px: 15,
            d_max_px: 63,
            step_px: 3,
        };
        let l = R.step_ladder(sel);
        assert_eq!(l[0], sel);
        assert_eq!(l.last().unwrap().planes().len(), 2);
        for r in &l {
            assert!(r.d_min_px <= 15 && r.d_max_px >= 63, "{r:?}");
            assert_eq!((r.d_max_px - r.d_min_px) % r.step_px, 0);
            assert_eq!(r.step_px % 3, 0);
        }
        let counts: Vec<usize> = l.iter().map(|r| r.planes().len()).collect();
        assert!(counts.windows(2).all(|w| w[1] < w[0]), "{counts:?}");
        // a head without coarser steps has one rung
        assert_eq!(PlanePlan::Selective(sel).ladder(&R, false).len(), 1);
        assert_eq!(
            PlanePlan::Binary { plane_px: 30 }.ladder(&R, true),
            vec![PlanePlan::Binary { plane_px: 30 }]
        );
    }
}
