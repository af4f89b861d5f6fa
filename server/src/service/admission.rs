//! Admission: readiness, the `--max-inflight` slots of HTTP and unary calls, the stream-wide frame
//! slots, and the `--max-streams` places. A request holds its [`Slot`] from admission to its end; a
//! stream holds its [`StreamSlot`] from the moment the call arrives.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use prometheus_client::metrics::gauge::Gauge;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use super::Transport;
use crate::batch::{Admitted, Entered};
use crate::error::ServiceError;
use crate::metrics::Metrics;

/// Which slots a request takes, and what happens when every one is taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admit {
    /// One of `--max-inflight`, or refused at once (429 / RESOURCE_EXHAUSTED): HTTP and unary calls.
    Refuse,
    /// One of the stream-wide `--stream-frame-slots`, waiting for it: stream frames apply
    /// backpressure instead of failing, and never take the slots HTTP and unary calls need.
    StreamFrame,
}

/// The service's doors.
pub(super) struct Admission {
    ready: AtomicBool,
    inflight: Arc<Semaphore>,
    max_inflight: usize,
    stream_frames: Arc<Semaphore>,
    streams: Arc<Semaphore>,
    /// The count the engine's stages batch by.
    admitted: Admitted,
    metrics: Arc<Metrics>,
}

/// Holds one admitted request's slot, its in-flight gauge and its place in the stages' count.
pub(super) struct Slot {
    _permit: OwnedSemaphorePermit,
    _entered: Entered,
    gauge: Gauge,
}

impl Drop for Slot {
    fn drop(&mut self) {
        self.gauge.dec();
    }
}

fn not_ready() -> ServiceError {
    ServiceError::Unavailable("the model is warming up or the server is shutting down".into())
}

impl Admission {
    pub(super) fn new(
        max_inflight: usize,
        stream_frame_slots: usize,
        max_streams: usize,
        admitted: Admitted,
        metrics: Arc<Metrics>,
    ) -> Admission {
        Admission {
            ready: AtomicBool::new(false),
            inflight: Arc::new(Semaphore::new(max_inflight)),
            max_inflight,
            stream_frames: Arc::new(Semaphore::new(stream_frame_slots)),
            streams: Arc::new(Semaphore::new(max_streams)),
            admitted,
            metrics,
        }
    }

    pub(super) fn is_ready(&self) -> bool {
        self.ready.load(Ordering::Acquire)
    }

    pub(super) fn set_ready(&self, ready: bool) {
        self.ready.store(ready, Ordering::Release);
        self.metrics.set_ready(ready);
    }

    /// A slot for one request: at once or refused (`Admit::Refuse`), or when one frees
    /// (`Admit::StreamFrame`).
    pub(super) async fn admit(
        &self,
        transport: Transport,
        admit: Admit,
    ) -> Result<Slot, ServiceError> {
        // a stream was admitted when it opened: its frames still run while the server drains
        if admit == Admit::Refuse && !self.is_ready() {
            return Err(not_ready());
        }
        let permit = match admit {
            Admit::Refuse => self.inflight.clone().try_acquire_owned().map_err(|_| {
                ServiceError::Overloaded(format!(
                    "{} requests in flight, the configured maximum (--max-inflight)",
                    self.max_inflight
                ))
            })?,
            Admit::StreamFrame => self
                .stream_frames
                .clone()
                .acquire_owned()
                .await
                .map_err(|_| ServiceError::Unavailable("the server is shutting down".into()))?,
        };
        let gauge = self.metrics.inflight(transport.as_str());
        gauge.inc();
        Ok(Slot {
            _permit: permit,
            _entered: self.admitted.enter(),
            gauge,
        })
    }

    /// A place for one stream among `--max-streams`, from the moment the call arrives (before its
    /// config) to its end, counted in the open-streams gauge.
    pub(super) fn open_stream(&self) -> Result<StreamSlot, ServiceError> {
        if !self.is_ready() {
            return Err(not_ready());
        }
        let permit = self.streams.clone().try_acquire_owned().map_err(|_| {
            ServiceError::Overloaded(
                "the server's limit of open streams (--max-streams) is reached".into(),
            )
        })?;
        self.metrics.stream_opened();
        Ok(StreamSlot {
            _permit: permit,
            metrics: self.metrics.clone(),
            answered: 0,
        })
    }
}

/// An open stream's place (see [`super::Service::open_stream`]); its events go to the stream metrics.
pub struct StreamSlot {
    _permit: OwnedSemaphorePermit,
    metrics: Arc<Metrics>,
    answered: u64,
}

impl StreamSlot {
    /// A frame's answer was sent.
    pub fn answered(&mut self) {
        self.answered += 1;
    }

    /// The latest-frame policy dropped a waiting frame.
    pub fn dropped(&self) {
        self.metrics.stream_dropped(1);
    }

    /// An adaptive stream extended its range.
    pub fn extended(&self) {
        self.metrics.adaptive_extended();
    }

    pub fn answered_frames(&self) -> u64 {
        self.answered
    }
}

impl Drop for StreamSlot {
    fn drop(&mut self) {
        self.metrics.stream_closed(self.answered);
    }
}
