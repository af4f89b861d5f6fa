//! Dynamic batching per stage: one worker thread per ONNX Runtime session owns that session (its
//! `run` needs `&mut`) and takes batches from the stage's bounded queue (policy in [`queue`]).

pub mod queue;

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use thiserror::Error;

use queue::{BatchQueue, Decision};
pub use queue::{Dropped, Job, Policy, QueueFull, Queued};

use crate::metrics::Metrics;

/// The requests the service holds admitted, from admission to answer (each holds an [`Entered`]).
/// A stage holds a batch open for more work only while another request is admitted that could
/// bring some: a lone request's jobs run at once instead of waiting out `max_wait` at every stage.
#[derive(Debug, Clone, Default)]
pub struct Admitted(Arc<AtomicUsize>);

/// One admitted request, counted in [`Admitted`] until dropped.
#[derive(Debug)]
pub struct Entered(Arc<AtomicUsize>);

impl Admitted {
    pub fn enter(&self) -> Entered {
        self.0.fetch_add(1, Ordering::AcqRel);
        Entered(self.0.clone())
    }

    pub fn count(&self) -> usize {
        self.0.load(Ordering::Acquire)
    }
}

impl Drop for Entered {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Why a stage did not produce a result for a job.
#[derive(Debug, Clone, Error, PartialEq)]
pub enum StageError {
    #[error("the request was cancelled before it ran")]
    Cancelled,
    #[error("the request's deadline passed while it waited")]
    DeadlineExceeded,
    #[error("the server is shutting down")]
    ShuttingDown,
    #[error("the {stage} queue is full ({queued} of {capacity} queued)")]
    QueueFull {
        stage: &'static str,
        queued: usize,
        capacity: usize,
    },
    #[error("inference failed: {0}")]
    Runtime(String),
}

/// Timing of one job inside a stage.
#[derive(Debug, Clone, Copy, Default)]
pub struct JobTiming {
    pub queue_wait: Duration,
    pub compute: Duration,
    /// Cost of the whole batch the job ran in.
    pub batch_cost: usize,
}

/// A job that can be answered with an error without running.
pub trait Reject {
    fn reject(self, err: StageError);
}

/// What a stage worker does with a batch. It must answer every job, with a result or an error.
pub trait Runner: Send + 'static {
    type Job: Job + Reject + Send + 'static;
    /// Runs the batch; returns how many planes it computed (for the per-plane metrics; 0 if none).
    fn run(&mut self, batch: Vec<Queued<Self::Job>>, started: Instant) -> usize;
}

struct Shared<J: Job> {
    queue: Mutex<BatchQueue<J>>,
    wake: Condvar,
    closing: AtomicBool,
    admitted: Admitted,
}

/// One stage: its queue and its workers.
pub struct Stage<J: Job + Reject + Send + 'static> {
    pub name: &'static str,
    shared: Arc<Shared<J>>,
    workers: Mutex<Vec<JoinHandle<()>>>,
    metrics: Arc<Metrics>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A worker that panicked mid-batch must not take the whole stage down with a poisoned lock.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn reason(d: Dropped) -> (&'static str, StageError) {
    match d {
        Dropped::Abandoned => ("abandoned", StageError::Cancelled),
        Dropped::DeadlineExceeded => ("deadline", StageError::DeadlineExceeded),
    }
}

impl<J: Job + Reject + Send + 'static> Stage<J> {
    pub fn start<R: Runner<Job = J>>(
        name: &'static str,
        policy: Policy,
        runners: Vec<R>,
        admitted: Admitted,
        metrics: Arc<Metrics>,
    ) -> Stage<J> {
        let shared = Arc::new(Shared {
            queue: Mutex::new(BatchQueue::new(policy)),
            wake: Condvar::new(),
            closing: AtomicBool::new(false),
            admitted,
        });
        let mut workers = Vec::new();
        for (i, runner) in runners.into_iter().enumerate() {
            let shared = shared.clone();
            let metrics = metrics.clone();
            let h = std::thread::Builder::new()
                .name(format!("{name}-{i}"))
                .spawn(move || worker(name, shared, runner, metrics))
                .expect("spawning a stage worker thread");
            workers.push(h);
        }
        metrics.queue_depth(name, 0);
        metrics.sessions_busy(name, 0);
        Stage {
            name,
            shared,
            workers: Mutex::new(workers),
            metrics,
        }
    }

    /// Queues a job; a full queue hands it back (the caller answers 429 / RESOURCE_EXHAUSTED).
    pub fn submit(&self, job: J) -> Result<(), StageError> {
        if self.shared.closing.load(Ordering::Acquire) {
            return Err(StageError::ShuttingDown);
        }
        let mut q = lock(&self.shared.queue);
        match q.push(job, Instant::now()) {
            Ok(()) => {
                self.metrics.queue_depth(self.name, q.queued_cost());
                drop(q);
                self.shared.wake.notify_one();
                Ok(())
            }
            Err((_job, full)) => Err(StageError::QueueFull {
                stage: self.name,
                queued: full.queued_cost,
                capacity: full.capacity,
            }),
        }
    }

    /// Work waiting, in the stage's batch unit.
    pub fn queued(&self) -> usize {
        lock(&self.shared.queue).queued_cost()
    }

    /// Stops taking jobs; workers run what is queued without waiting for fuller batches, then exit.
    pub fn close(&self) {
        self.shared.closing.store(true, Ordering::Release);
        self.shared.wake.notify_all();
    }

    pub fn join(&self) {
        for h in lock(&self.workers).drain(..) {
            let _ = h.join();
        }
    }
}

impl<J: Job + Reject + Send + 'static> Drop for Stage<J> {
    fn drop(&mut self) {
        self.close();
        self.join();
    }
}

fn worker<R: Runner>(
    name: &'static str,
    shared: Arc<Shared<R::Job>>,
    mut runner: R,
    metrics: Arc<Metrics>,
) {
    loop {
        let mut q = lock(&shared.queue);
        let batch = loop {
            let now = Instant::now();
            let mut dropped = 0u64;
            q.sweep(now, |job, why| {
                let (label, err) = reason(why);
                metrics.dropped(name, label, 1);
                dropped += 1;
                job.job.reject(err);
            });
            let closing = shared.closing.load(Ordering::Acquire);
            // no other admitted request could join the batch: waiting only delays this one
            let alone = shared.admitted.count() <= 1;
            match q.next_batch(now, closing || alone) {
                Decision::Run(b) => break Some(b),
                Decision::WaitUntil(at) => {
                    let wait = at.saturating_duration_since(now);
                    q = shared
                        .wake
                        .wait_timeout(q, wait)
                        .unwrap_or_else(|p| p.into_inner())
                        .0;
                }
                Decision::Idle if closing => break None,
                Decision::Idle => {
                    if dropped > 0 {
                        metrics.queue_depth(name, q.queued_cost());
                    }
                    q = shared.wake.wait(q).unwrap_or_else(|p| p.into_inner());
                }
            }
        };
        metrics.queue_depth(name, q.queued_cost());
        drop(q);
        let Some(batch) = batch else { return };
        let started = Instant::now();
        let size: usize = batch.iter().map(|q| q.job.cost()).sum();
        for q in &batch {
            metrics.queue_wait(name, started.saturating_duration_since(q.enqueued));
        }
        metrics.sessions_busy(name, 1);
        // A panic inside a run drops its jobs' reply channels (their requesters see an error, never a
        // hang) and must not take the worker, and with it the stage, down.
        let planes = match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            runner.run(batch, started)
        })) {
            Ok(p) => p,
            Err(_) => {
                tracing::error!(
                    stage = name,
                    "a batch run panicked; its jobs were answered with an error"
                );
                0
            }
        };
        metrics.sessions_busy(name, -1);
        metrics.batch_run(name, size, started.elapsed(), planes);
        // Another worker may be waiting on a batch this one just made possible.
        shared.wake.notify_one();
    }
}
