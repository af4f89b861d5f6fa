//! One request's metric lifecycle: created when a transport hands the request over, it records
//! exactly one outcome — success with its stage times, a failure with its reason, or, when dropped
//! unfinished (the client went away and the transport dropped the future), a cancellation — and
//! logs it once, inside the request's span (which carries the request id).

use std::time::Instant;

use super::admission::Slot;
use super::{ms, Answer, Transport};
use crate::error::ServiceError;
use crate::metrics::Metrics;

pub(super) struct RequestGuard<'a> {
    metrics: &'a Metrics,
    transport: Transport,
    mode: &'static str,
    started: Instant,
    /// The admitted request's slot, released when the request ends.
    pub slot: Option<Slot>,
    finished: bool,
}

impl<'a> RequestGuard<'a> {
    pub(super) fn new(metrics: &'a Metrics, transport: Transport, mode: &'static str) -> Self {
        RequestGuard {
            metrics,
            transport,
            mode,
            started: Instant::now(),
            slot: None,
            finished: false,
        }
    }

    pub(super) fn succeeded(&mut self, a: &Answer) {
        self.finished = true;
        let m = self.metrics;
        let t = &a.result.timings;
        m.request_stage("decode", a.decode);
        m.request_stage("featnet", t.featnet);
        m.request_stage("planes", t.planes);
        m.request_stage("head", t.head);
        m.request_stage("encode", a.encode);
        m.request_done(
            self.mode,
            self.transport.as_str(),
            a.total.as_secs_f64(),
            a.result.planes.len(),
            t.planes.as_secs_f64(),
        );
        tracing::info!(
            mode = self.mode,
            transport = self.transport.as_str(),
            planes = a.result.planes.len(),
            ms = ms(self.started.elapsed()),
            "answered"
        );
    }

    pub(super) fn failed(&mut self, e: ServiceError) -> ServiceError {
        self.finished = true;
        if let ServiceError::BudgetTooSmall { .. } = e {
            self.metrics.budget_rejected(self.mode);
        }
        self.metrics
            .request_failed(self.mode, self.transport.as_str(), e.reason());
        let (mode, transport, code) = (self.mode, self.transport.as_str(), e.code());
        if e.http_status().is_server_error() {
            tracing::warn!(mode, transport, code, error = %e, "request failed");
        } else {
            tracing::info!(mode, transport, code, error = %e, "request refused");
        }
        e
    }
}

impl Drop for RequestGuard<'_> {
    fn drop(&mut self) {
        if !self.finished {
            self.metrics
                .request_failed(self.mode, self.transport.as_str(), "cancelled");
            tracing::info!(
                mode = self.mode,
                transport = self.transport.as_str(),
                ms = ms(self.started.elapsed()),
                "the client went away before the answer; its queued work is dropped"
            );
        }
    }
}
