//! The stage-tensor memory budget (`--device-memory-budget-mb`): what a request's stage tensors hold
//! at the size they run at, reserved before its planes run and returned when it ends.

use std::sync::Arc;

use prometheus_client::metrics::gauge::Gauge;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use super::{Admit, Work};
use crate::engine::Engine;
use crate::error::ServiceError;

/// Permits of 1 KiB.
pub(super) struct MemoryBudget {
    permits: Arc<Semaphore>,
    kib: u32,
    reserved: Gauge,
}

/// A request's reservation of the memory budget, returned when it ends.
pub(super) struct MemoryHold {
    _permit: OwnedSemaphorePermit,
    bytes: i64,
    reserved: Gauge,
}

impl Drop for MemoryHold {
    fn drop(&mut self) {
        self.reserved.dec_by(self.bytes);
    }
}

fn mib(kib: u64) -> f64 {
    kib as f64 / 1024.0
}

impl MemoryBudget {
    /// None when `bytes` is 0 (no budget). `reserved`: the gauge of bytes reserved.
    pub(super) fn new(bytes: u64, reserved: Gauge) -> Option<MemoryBudget> {
        (bytes > 0).then(|| {
            let kib = (bytes >> 10).min(u32::MAX as u64) as u32;
            MemoryBudget {
                permits: Arc::new(Semaphore::new(kib as usize)),
                kib,
                reserved,
            }
        })
    }

    /// Reserves what `work`'s stage tensors hold at `padded` size: refused when it alone is over the
    /// budget (413), or when requests in flight hold the rest and `admit` refuses (429); stream
    /// frames wait for it (the caller bounds the wait by the request's deadline).
    pub(super) async fn reserve(
        &self,
        engine: &Engine,
        work: &Work,
        padded: (u32, u32),
        admit: Admit,
    ) -> Result<MemoryHold, ServiceError> {
        let (heads, binary_planes, range_planes) = work.footprint();
        let bytes = engine
            .request_bytes(&heads, padded, binary_planes, range_planes)
            .map_err(|e| ServiceError::Internal(format!("stage tensor sizes: {e}")))?;
        let kib = bytes.div_ceil(1024);
        let budget_kib = self.kib as u64;
        if kib > budget_kib {
            return Err(ServiceError::OverMemoryBudget {
                height: padded.0,
                width: padded.1,
                planes: work.plane_count(),
                need_mib: mib(kib),
                budget_mib: mib(budget_kib),
            });
        }
        let n = kib as u32;
        let permit = match admit {
            Admit::Refuse => self
                .permits
                .clone()
                .try_acquire_many_owned(n)
                .map_err(|_| {
                    let free = self.permits.available_permits() as u64;
                    ServiceError::Overloaded(format!(
                        "requests in flight hold {:.1} of the {:.1} MiB stage-tensor budget \
                     (--device-memory-budget-mb) and this one needs {:.1}",
                        mib(budget_kib - free.min(budget_kib)),
                        mib(budget_kib),
                        mib(kib)
                    ))
                })?,
            Admit::StreamFrame => self
                .permits
                .clone()
                .acquire_many_owned(n)
                .await
                .map_err(|_| ServiceError::Unavailable("the server is shutting down".into()))?,
        };
        let bytes = (kib << 10) as i64;
        self.reserved.inc_by(bytes);
        Ok(MemoryHold {
            _permit: permit,
            bytes,
            reserved: self.reserved.clone(),
        })
    }
}
