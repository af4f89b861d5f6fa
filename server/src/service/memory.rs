//! The memory budgets: the stage-tensor budget (`--device-memory-budget-mb`: what a request's stage
//! tensors hold at the size they run at, from the manifest's shapes) and the host-memory budget
//! (`--memory-budget-mb`: the peak growth of the server's resident set a request's work is measured
//! to cause), each reserved before a request's planes run and returned when it ends.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::gauge::Gauge;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use super::{Admit, Work};
use crate::budget::CostHead;
use crate::engine::Engine;
use crate::error::ServiceError;
use crate::memory::{self, PeakModel};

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

/// `kib` permits of a budget's 1 KiB permits, as `admit` says: a request is refused at once when
/// they are not free (`held(free permits)` says why), a stream frame waits for them (the caller
/// bounds the wait by its deadline).
async fn acquire(
    permits: &Arc<Semaphore>,
    kib: u64,
    admit: Admit,
    held: impl FnOnce(u64) -> ServiceError,
) -> Result<OwnedSemaphorePermit, ServiceError> {
    let n = kib as u32;
    match admit {
        Admit::Refuse => permits
            .clone()
            .try_acquire_many_owned(n)
            .map_err(|_| held(permits.available_permits() as u64)),
        Admit::StreamFrame => permits
            .clone()
            .acquire_many_owned(n)
            .await
            .map_err(|_| ServiceError::Unavailable("the server is shutting down".into())),
    }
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
        let permit = acquire(&self.permits, kib, admit, |free| {
            ServiceError::Overloaded(format!(
                "requests in flight hold {:.1} of the {:.1} MiB stage-tensor budget \
                 (--device-memory-budget-mb) and this one needs {:.1}",
                mib(budget_kib - free.min(budget_kib)),
                mib(budget_kib),
                mib(kib)
            ))
        })
        .await?;
        let bytes = (kib << 10) as i64;
        self.reserved.inc_by(bytes);
        Ok(MemoryHold {
            _permit: permit,
            bytes,
            reserved: self.reserved.clone(),
        })
    }
}

/// The host-memory budget (`--memory-budget-mb`): each request reserves its predicted peak growth
/// of the server's resident set before it runs, from the budget less what the warmed-up idle server
/// holds; the prediction is [`PeakModel`]'s, learned from the requests that run alone. Permits of
/// 1 KiB, none until [`HostBudget::open`] has measured the idle server.
pub(super) struct HostBudget {
    /// Bytes the resident set may reach (0: no budget, nothing is refused; peaks are still learned).
    pub budget: u64,
    pub rule: String,
    permits: Arc<Semaphore>,
    /// The budget less the idle resident set, KiB (0 until open).
    capacity_kib: AtomicU64,
    idle: AtomicU64,
    /// The lowest resident set, less the request's own pair, that a request running alone began
    /// at: what its peak is measured from. Not its own starting point: memory a previous request
    /// left (an arena region, a pooled volume) is reused by the next one, and its peak above its
    /// own start would understate what it needs from an idle server.
    floor: AtomicU64,
    pub model: PeakModel,
    solo: Arc<Mutex<Solo>>,
    reserved: Gauge,
    /// Shrinks ONNX Runtime's CPU arena when the server goes idle.
    engine: Arc<Engine>,
    /// `bi3d_host_memory_refusals_total` by `metrics::HOST_MEMORY_REFUSALS`.
    refusals: [Counter; 2],
}

/// Requests that have begun and not ended, and how many have begun: a request ran alone when none
/// was in flight as it began and none began before it ended.
#[derive(Debug, Default)]
struct Solo {
    inflight: usize,
    begun: u64,
}

/// What a request measures when it runs alone: the floor its peak counts from (its pair added).
struct Measure {
    begun: u64,
    base: u64,
    head: CostHead,
    padded: (u32, u32),
    planes: usize,
}

/// A request's reservation of the host-memory budget and, when it runs alone, its measurement; on
/// drop the reservation is returned, the measured peak taught to the model, and when nothing is left
/// in flight the allocator's free memory is handed back to the kernel.
pub(super) struct HostHold<'a> {
    _permit: Option<OwnedSemaphorePermit>,
    bytes: i64,
    budget: &'a HostBudget,
    measure: Option<Measure>,
}

impl Drop for HostHold<'_> {
    fn drop(&mut self) {
        let b = self.budget;
        b.reserved.dec_by(self.bytes);
        let mut solo = b.solo.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(m) = self.measure.take().filter(|m| m.begun == solo.begun) {
            if let Some(r) = memory::resident() {
                b.model
                    .observe(m.head, m.padded, m.planes, r.peak.saturating_sub(m.base));
            }
        }
        solo.inflight = solo.inflight.saturating_sub(1);
        if solo.inflight == 0 {
            // off the request's path (its answer is still to be sent); the next request to run
            // alone trims again before its starting point is read, which is quick when this has run
            let engine = b.engine.clone();
            let release = move || {
                engine.shrink_arena();
                memory::trim();
            };
            match tokio::runtime::Handle::try_current() {
                Ok(rt) => drop(rt.spawn_blocking(release)),
                Err(_) => release(),
            }
        }
    }
}

impl HostBudget {
    pub(super) fn new(
        engine: Arc<Engine>,
        budget: u64,
        rule: String,
        reserved: Gauge,
        refusals: [Counter; 2],
    ) -> HostBudget {
        HostBudget {
            budget,
            rule,
            permits: Arc::new(Semaphore::new(0)),
            capacity_kib: AtomicU64::new(0),
            idle: AtomicU64::new(0),
            floor: AtomicU64::new(u64::MAX),
            model: PeakModel::default(),
            solo: Arc::default(),
            reserved,
            engine,
            refusals,
        }
    }

    /// After the warm-up: the idle server's resident set (trimmed) is what requests' reservations
    /// come on top of. An idle server already over the budget fails start-up: it would refuse every
    /// request.
    pub(super) fn open(&self) -> anyhow::Result<()> {
        self.engine.shrink_arena();
        memory::trim();
        let idle = memory::resident().map_or(0, |r| r.now);
        self.idle.store(idle, Ordering::Relaxed);
        self.floor.fetch_min(idle, Ordering::Relaxed);
        if self.budget == 0 {
            tracing::info!(idle_mib = idle >> 20, rule = %self.rule, "no host-memory budget");
            return Ok(());
        }
        if idle >= self.budget {
            anyhow::bail!(
                "the idle server holds {} MiB, over the host-memory budget of {} MiB ({}): raise --memory-budget-mb",
                idle >> 20,
                self.budget >> 20,
                self.rule
            );
        }
        let kib = (self.budget - idle) >> 10;
        self.capacity_kib.store(kib, Ordering::Relaxed);
        self.permits
            .add_permits(kib.min(Semaphore::MAX_PERMITS as u64 / 2) as usize);
        tracing::info!(
            budget_mib = self.budget >> 20,
            idle_mib = idle >> 20,
            for_requests_mib = kib >> 10,
            rule = %self.rule,
            "host-memory budget"
        );
        Ok(())
    }

    pub(super) fn idle_bytes(&self) -> u64 {
        self.idle.load(Ordering::Relaxed)
    }

    /// What requests in flight have reserved now, bytes.
    pub(super) fn reserved_bytes(&self) -> u64 {
        self.reserved.get().max(0) as u64
    }

    /// The predicted peak growth of `work` at `padded`, bytes: the model's, never less than its
    /// stage tensors (`floor`: what a head the warm-up has not measured holds at least).
    fn predict(&self, work: &Work, padded: (u32, u32), floor: u64) -> u64 {
        self.model
            .predict(work.cost_head(), padded, work.plane_count())
            .unwrap_or(0)
            .max(floor)
    }

    /// Begins `work` at `padded`: with `admit` (a request, not the warm-up) and a budget, reserves
    /// its predicted peak plus `held` (its decoded pair, allocated before it began) — refused with 413
    /// when that is over what the budget leaves for requests, and with 429 when requests in flight
    /// hold too much of it for now (stream frames wait; the caller bounds the wait by the deadline).
    pub(super) async fn begin(
        &self,
        work: &Work,
        padded: (u32, u32),
        floor: u64,
        held: u64,
        admit: Option<Admit>,
    ) -> Result<HostHold<'_>, ServiceError> {
        let capacity = self.capacity_kib.load(Ordering::Relaxed);
        let mut hold = HostHold {
            _permit: None,
            bytes: 0,
            budget: self,
            measure: None,
        };
        if let (Some(admit), true) = (admit, self.budget > 0 && capacity > 0) {
            let need = self.predict(work, padded, floor) + held;
            let kib = need.div_ceil(1024).max(1);
            if kib > capacity {
                self.refusals[0].inc();
                return Err(ServiceError::OverHostMemory {
                    height: padded.0,
                    width: padded.1,
                    planes: work.plane_count(),
                    need_mib: mib(kib),
                    for_requests_mib: mib(capacity),
                    budget_mib: (self.budget >> 20) as f64,
                });
            }
            let permit = acquire(&self.permits, kib, admit, |free| {
                self.refusals[1].inc();
                let free = free.min(capacity);
                ServiceError::Overloaded(format!(
                    "requests in flight hold {:.0} of the {:.0} MiB of host memory the budget \
                     (--memory-budget-mb) leaves for requests, and this one is predicted to need {:.0}",
                    mib(capacity - free),
                    mib(capacity),
                    mib(kib)
                ))
            })
            .await?;
            hold._permit = Some(permit);
            hold.bytes = (kib << 10) as i64;
            self.reserved.inc_by(hold.bytes);
        }
        let mut solo = self.solo.lock().unwrap_or_else(|p| p.into_inner());
        solo.begun += 1;
        solo.inflight += 1;
        if solo.inflight == 1 {
            memory::trim();
            memory::reset_peak();
            if let Some(r) = memory::resident() {
                let start = r.now.saturating_sub(held);
                let floor = self.floor.fetch_min(start, Ordering::Relaxed).min(start);
                hold.measure = Some(Measure {
                    begun: solo.begun,
                    base: floor + held,
                    head: work.cost_head(),
                    padded,
                    planes: work.plane_count(),
                });
            }
        }
        Ok(hold)
    }
}
