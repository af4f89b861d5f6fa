//! The plan a request runs: the factor its pair is upsampled by (`upscale=`), and under a latency
//! budget the rung of its ladder predicted to finish in time, with its predicted work put in the
//! queue the cost model keeps.

use std::time::Instant;

use bi3d_api::upscale::Upscale;
use bi3d_api::RequestError;

use super::{Service, Work};
use crate::budget::Reservation;
use crate::error::ServiceError;

/// What a budget granted a request, before it ran.
#[derive(Debug, Clone, Copy)]
pub(super) struct Grant {
    pub budget_ms: f64,
    pub predicted_ms: f64,
    pub queued_ms: f64,
    pub planes_asked: usize,
    /// binary / quantized: the factor the request's `upscale` came to before the budget.
    pub upscale_asked: Option<u32>,
}

/// The plan a request runs: its work (the rung a budget chose), the factor its pair runs upsampled
/// by, the padded network input at that factor, what a budget granted, and its place in the queue.
pub(super) struct Planned {
    pub work: Work,
    pub upscale: u32,
    pub padded: (u32, u32),
    pub grant: Option<Grant>,
    pub reservation: Reservation,
}

impl Service {
    /// Chooses the plan a request runs and puts its predicted work in the queue. Without a budget
    /// the work as asked, at `upscale`; with one, the first option predicted to finish within the
    /// budget (from `arrived`), or `BudgetTooSmall` with the cheapest option's prediction. The options,
    /// best first: the rungs of the work's ladder at `upscale`; under `upscale=auto` instead the
    /// planes asked at `upscale` and at each smaller factor, then the ladder at the input's size (a
    /// budget gives up resolution before it gives up planes).
    pub(super) fn plan(
        &self,
        work: &Work,
        (height, width): (u32, u32),
        upscale: u32,
        arrived: Instant,
    ) -> Result<Planned, ServiceError> {
        let head = work.cost_head();
        let padded_at = |s: u32| self.engine.bundle.padded_size(height * s, width * s);
        let padded = padded_at(upscale);
        let Some(budget_ms) = work.budget_ms() else {
            let n = work.plane_count();
            let ((), reservation) = self
                .cost
                .reserve::<_, ServiceError>(padded, head, |p| Ok(((), p.work_ms(n))))?;
            return Ok(Planned {
                work: work.clone(),
                upscale,
                padded,
                grant: None,
                reservation,
            });
        };
        let ladder = work.ladder(&self.capabilities);
        let auto = matches!(work, Work::Depth(r) if r.upscale == Upscale::Auto);
        let mut options: Vec<(u32, &Work)> = Vec::new();
        if auto {
            options.extend((2..=upscale).rev().map(|s| (s, &ladder[0])));
        }
        let base = if auto { 1 } else { upscale };
        options.extend(ladder.iter().map(|rung| (base, rung)));
        let planes_asked = work.plane_count();
        let upscale_asked = work.upscales().then_some(upscale);
        let spent_ms = arrived.elapsed().as_secs_f64() * 1e3;
        let grant = |predicted_ms, queued_ms| Grant {
            budget_ms,
            predicted_ms,
            queued_ms,
            planes_asked,
            upscale_asked,
        };
        let ((chosen, s, grant), reservation) = self.cost.reserve(padded, head, |p| {
            let queued_ms = p.queued_ms;
            let mut cheapest = None;
            for &(s, rung) in &options {
                let Some(work_ms) = p.work_ms_at(padded_at(s), rung.plane_count()) else {
                    break;
                };
                // fits when it would nine times in ten (the margin), not on average
                let needed_ms = spent_ms + (queued_ms + work_ms) * p.margin;
                if needed_ms <= budget_ms {
                    let g = grant(spent_ms + queued_ms + work_ms, queued_ms);
                    return Ok(((rung.clone(), s, g), Some(work_ms)));
                }
                cheapest = Some((rung, s, needed_ms, work_ms));
            }
            match cheapest {
                Some((rung, s, predicted_ms, work_ms)) => Err(ServiceError::BudgetTooSmall {
                    message: bi3d_api::budget::too_small_message(
                        budget_ms,
                        predicted_ms,
                        &rung.describe(padded_at(s)),
                        work_ms,
                        queued_ms,
                        spent_ms,
                    ),
                    predicted_min_ms: (predicted_ms * 10.0).round() / 10.0,
                }),
                // nothing measured for this head yet (no warm-up): the cheapest option, unpredicted
                None => {
                    let &(s, rung) = options.last().expect("a ladder has a rung");
                    Ok((
                        (rung.clone(), s, grant(spent_ms + queued_ms, queued_ms)),
                        None,
                    ))
                }
            }
        })?;
        Ok(Planned {
            work: chosen,
            upscale: s,
            padded: padded_at(s),
            grant: Some(grant),
            reservation,
        })
    }

    /// The factor a request's pair runs upsampled by (`upscale=`): the request's fixed factor, or
    /// `auto`'s from the bundle's rule, lowered until the largest plane fits the head and the
    /// upsampled pair fits the server's input limits (`--max-pixels`, TensorRT's profiles); a fixed
    /// factor over those limits is refused with the reason.
    pub(super) fn upscale_factor(
        &self,
        work: &Work,
        height: u32,
        width: u32,
    ) -> Result<u32, ServiceError> {
        let Work::Depth(r) = work else {
            return Ok(1);
        };
        let Some(rules) = self.capabilities.rules(r.mode()) else {
            return Ok(1);
        };
        let max_plane = r.plan.planes().last().copied().unwrap_or(0);
        let rule = self.capabilities.upscale.as_ref();
        let fits = |s: u32| {
            self.size_limit
                .check("upscale", width * s, height * s)
                .is_ok()
        };
        let s = r
            .upscale
            .factor(rule, height, width, max_plane, rules.max_disparity, fits);
        // only a fixed factor comes back over the limits
        if s > 1 && !fits(s) {
            return Err(RequestError::Upscale(format!(
                "upscale {s} makes the {width}x{height} pair {}x{}, over the server's input limit \
                 ({} pixels of padded network input, --max-pixels, or the TensorRT profiles); \
                 use a smaller factor or upscale=auto",
                width * s,
                height * s,
                self.size_limit.max_pixels
            ))
            .into());
        }
        Ok(s)
    }
}
