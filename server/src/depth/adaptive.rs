//! Adaptive depth over a stream (paper 3.3.1): selective depth on a near range plus a binary
//! geo-fence plane farther out. When enough of the image is closer than the fence but farther than the
//! near range ("something crossed the fence"), the following frames extend the selective range down to
//! the fence with the same plane budget (so a coarser plane step); after `hold_frames` consecutive clear
//! frames it shrinks back. A plain state machine, so its policy is unit-tested here.

pub use bi3d_api::adaptive::AdaptivePolicy;
use bi3d_api::{PlaneRules, RequestError};

use super::heads::{LABEL_FARTHER, LABEL_IN_RANGE};

/// One frame's plan: the selective range, its plane spacing and the fence plane.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AdaptivePlan {
    pub d_min_px: u32,
    pub d_max_px: u32,
    pub step_px: u32,
    pub fence_px: u32,
    pub extended: bool,
    /// The configured near range's start, px: a pixel closer than the fence and farther than this
    /// is crossing the fence (the same for the normal and the extended range).
    pub near_min_px: u32,
}

/// What one frame saw at the fence.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FenceReport {
    pub crossing_fraction: f64,
    pub crossing_area_px: u32,
    pub fence_fraction_closer: f64,
}

#[derive(Debug, Clone)]
pub struct Adaptive {
    policy: AdaptivePolicy,
    normal: AdaptivePlan,
    wide: AdaptivePlan,
    extended: bool,
    clear_frames: u32,
}

impl Adaptive {
    /// Validates the policy against the model's continuous head. `coarser_steps`: whether the head can
    /// space planes wider than its trained step.
    pub fn new(
        policy: AdaptivePolicy,
        rules: &PlaneRules,
        coarser_steps: bool,
    ) -> Result<Adaptive, RequestError> {
        let p = &policy;
        let bad = |m: String| RequestError::Planes(m);
        // the order of fence and near range and the fractions were checked with the config
        // (`bi3d_api::adaptive::policy`); what is left depends on how the planes snap
        let budget = p.plane_budget;
        let plan = |lo: f64, extended: bool| -> Result<AdaptivePlan, RequestError> {
            let (d_min, d_max, step) = if coarser_steps {
                rules.budgeted_range(lo, p.near_max_px, budget)?
            } else {
                let (a, b) = rules.selective_range(lo, p.near_max_px)?;
                if (b - a) / rules.plane_step + 1 > budget {
                    return Err(bad(format!(
                        "this model cannot space planes wider than {} px, so [{a}, {b}] needs {} planes, over the budget of {budget}",
                        rules.plane_step,
                        (b - a) / rules.plane_step + 1
                    )));
                }
                (a, b, rules.plane_step)
            };
            Ok(AdaptivePlan {
                d_min_px: d_min,
                d_max_px: d_max,
                step_px: step,
                fence_px: rules.snap(p.fence_px)?,
                extended,
                near_min_px: 0,
            })
        };
        let mut normal = plan(p.near_min_px, false)?;
        normal.near_min_px = normal.d_min_px;
        let wide = AdaptivePlan {
            near_min_px: normal.d_min_px,
            ..plan(p.fence_px, true)?
        };
        if normal.fence_px >= normal.d_min_px {
            return Err(bad(format!(
                "the fence snaps to {} px, inside the near range from {} px",
                normal.fence_px, normal.d_min_px
            )));
        }
        Ok(Adaptive {
            policy,
            normal,
            wide,
            extended: false,
            clear_frames: 0,
        })
    }

    /// The plan for the next frame to start.
    pub fn plan(&self) -> AdaptivePlan {
        if self.extended {
            self.wide
        } else {
            self.normal
        }
    }

    pub fn is_extended(&self) -> bool {
        self.extended
    }

    /// Updates the state with a finished frame; returns true when this frame triggered an extension.
    pub fn observe(&mut self, r: &FenceReport) -> bool {
        let p = &self.policy;
        let triggered = r.crossing_fraction >= p.trigger_fraction
            || (p.trigger_area_px > 0 && r.crossing_area_px >= p.trigger_area_px);
        if !self.extended {
            if triggered {
                self.extended = true;
                self.clear_frames = 0;
                return true;
            }
            return false;
        }
        let clear = r.crossing_fraction < p.release_fraction
            && (p.trigger_area_px == 0 || r.crossing_area_px < p.trigger_area_px / 2);
        if clear {
            self.clear_frames += 1;
            if self.clear_frames >= p.hold_frames.max(1) {
                self.extended = false;
                self.clear_frames = 0;
            }
        } else {
            self.clear_frames = 0;
        }
        false
    }
}

/// What a frame saw at its plan's fence: pixels closer than the fence but farther than the configured
/// near range, from the frame's fence confidence, selective labels and disparity (all `[H·W]`).
pub fn fence_report(
    plan: &AdaptivePlan,
    width: usize,
    height: usize,
    fence_conf: &[f32],
    labels: &[u8],
    disparity: &[f32],
) -> FenceReport {
    let near_min = plan.near_min_px as f32;
    let crossing: Vec<bool> = fence_conf
        .iter()
        .zip(labels)
        .zip(disparity)
        .map(|((&c, &l), &d)| {
            c >= 0.5 && (l == LABEL_FARTHER || (l == LABEL_IN_RANGE && d < near_min))
        })
        .collect();
    let n = crossing.len().max(1) as f64;
    FenceReport {
        crossing_fraction: crossing.iter().filter(|&&c| c).count() as f64 / n,
        crossing_area_px: largest_component(&crossing, width, height),
        fence_fraction_closer: fence_conf.iter().filter(|&&c| c >= 0.5).count() as f64 / n,
    }
}

/// Size of the largest 4-connected component of `mask` (`[H·W]`).
pub fn largest_component(mask: &[bool], width: usize, height: usize) -> u32 {
    let mut seen = vec![false; mask.len()];
    let mut best = 0u32;
    let mut stack = Vec::new();
    for start in 0..mask.len() {
        if !mask[start] || seen[start] {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        let mut size = 0u32;
        while let Some(i) = stack.pop() {
            size += 1;
            let (x, y) = (i % width, i / width);
            let mut visit = |j: usize| {
                if mask[j] && !seen[j] {
                    seen[j] = true;
                    stack.push(j);
                }
            };
            if x > 0 {
                visit(i - 1);
            }
            if x + 1 < width {
                visit(i + 1);
            }
            if y > 0 {
                visit(i - width);
            }
            if y + 1 < height {
                visit(i + width);
            }
        }
        best = best.max(size);
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    const RULES: PlaneRules = PlaneRules {
        plane_step: 3,
        max_disparity: 192,
        range_multiple: 3,
    };

    fn policy() -> AdaptivePolicy {
        AdaptivePolicy {
            near_min_px: 30.0,
            near_max_px: 60.0,
            fence_px: 12.0,
            plane_budget: 11,
            trigger_fraction: 0.01,
            trigger_area_px: 0,
            hold_frames: 3,
            release_fraction: 0.005,
        }
    }

    #[test]
    fn extends_with_the_same_budget_and_shrinks_after_hold() {
        let mut a = Adaptive::new(policy(), &RULES, true).unwrap();
        assert_eq!(
            a.plan(),
            AdaptivePlan {
                d_min_px: 30,
                d_max_px: 60,
                step_px: 3,
                fence_px: 12,
                extended: false,
                near_min_px: 30,
            }
        );
        let hit = FenceReport {
            crossing_fraction: 0.05,
            ..Default::default()
        };
        let clear = FenceReport::default();
        assert!(!a.observe(&clear));
        assert!(a.observe(&hit));
        let wide = a.plan();
        assert_eq!(
            wide,
            AdaptivePlan {
                d_min_px: 12,
                d_max_px: 60,
                step_px: 6,
                fence_px: 12,
                extended: true,
                near_min_px: 30,
            }
        );
        assert!(wide.d_max_px.abs_diff(wide.d_min_px) / wide.step_px < 11);
        // hysteresis: two clear frames are not enough, a hit resets the count
        a.observe(&clear);
        a.observe(&clear);
        a.observe(&hit);
        a.observe(&clear);
        a.observe(&clear);
        assert!(a.is_extended());
        a.observe(&clear);
        assert!(!a.is_extended());
    }

    #[test]
    fn area_trigger_and_reports() {
        let mut p = policy();
        p.trigger_fraction = 1.0;
        p.trigger_area_px = 4;
        let mut a = Adaptive::new(p, &RULES, true).unwrap();
        // 3x3 image: a 2x2 block closer than the fence and farther than the near range, one lone pixel
        let conf = [0.9, 0.9, 0.1, 0.9, 0.9, 0.1, 0.1, 0.1, 0.9];
        let labels = [
            LABEL_FARTHER,
            LABEL_FARTHER,
            1,
            LABEL_IN_RANGE,
            LABEL_FARTHER,
            1,
            1,
            1,
            LABEL_FARTHER,
        ];
        let disp = [
            f32::NAN,
            f32::NAN,
            40.0,
            20.0,
            f32::NAN,
            40.0,
            40.0,
            40.0,
            f32::NAN,
        ];
        let r = fence_report(&a.plan(), 3, 3, &conf, &labels, &disp);
        assert_eq!(r.crossing_area_px, 4);
        assert!((r.crossing_fraction - 5.0 / 9.0).abs() < 1e-9);
        assert!(a.observe(&r));
    }

    #[test]
    fn bad_policies_are_refused() {
        let mut p = policy();
        p.fence_px = 29.0; // snaps to 30, the near range's first plane
        assert!(Adaptive::new(p, &RULES, true)
            .unwrap_err()
            .to_string()
            .contains("inside the near range"));
        // without coarser steps the wide range [12, 60] needs 17 planes > 11
        assert!(Adaptive::new(policy(), &RULES, false)
            .unwrap_err()
            .to_string()
            .contains("17 planes"));
    }

    #[test]
    fn components() {
        let m = [true, false, true, true, false, true, false, false, true];
        assert_eq!(largest_component(&m, 3, 3), 3);
    }
}
