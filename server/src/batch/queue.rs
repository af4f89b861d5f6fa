//! The batching policy of one stage, as a plain struct (no threads, no clocks of its own) so that
//! its decisions can be unit-tested.
//!
//! A batch is the oldest waiting job plus every later job with the same key (same padded resolution
//! and graph), in arrival order, up to `max_cost` (images or planes). It closes when it is full, or
//! when `max_wait` has passed since its *first* job arrived, or at once where nothing could join it. Jobs whose client went away, or whose
//! deadline passed, are taken out before they cost compute.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// Something a stage can run in a batch.
pub trait Job {
    type Key: PartialEq + Clone;
    /// Jobs batch together only when their keys are equal.
    fn key(&self) -> Self::Key;
    /// Size in the stage's batch unit (image pairs, planes, requests).
    fn cost(&self) -> usize;
    /// The requester stopped waiting (client disconnected, request cancelled).
    fn abandoned(&self) -> bool;
    /// When the requester stops caring.
    fn deadline(&self) -> Option<Instant>;
}

#[derive(Debug, Clone, Copy)]
pub struct Policy {
    pub max_cost: usize,
    pub max_wait: Duration,
    pub capacity: usize,
}

pub struct Queued<J> {
    pub job: J,
    pub enqueued: Instant,
}

/// Why a job left the queue without running.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dropped {
    Abandoned,
    DeadlineExceeded,
}

pub enum Decision<J> {
    /// Run these now (non-empty, same key, FIFO order).
    Run(Vec<Queued<J>>),
    /// Nothing is ready; look again at this instant (or earlier if work arrives).
    WaitUntil(Instant),
    /// The queue is empty.
    Idle,
}

pub struct BatchQueue<J: Job> {
    items: VecDeque<Queued<J>>,
    cost: usize,
    pub policy: Policy,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QueueFull {
    pub queued_cost: usize,
    pub capacity: usize,
}

impl<J: Job> BatchQueue<J> {
    pub fn new(policy: Policy) -> Self {
        BatchQueue {
            items: VecDeque::new(),
            cost: 0,
            policy,
        }
    }

    pub fn len(&self) -> usize {
        self.items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// Total cost waiting (the queue-depth gauge).
    pub fn queued_cost(&self) -> usize {
        self.cost
    }

    /// Admits a job unless that would exceed the capacity. A job larger than the whole capacity is
    /// admitted into an empty queue so that it can never be starved.
    pub fn push(&mut self, job: J, now: Instant) -> Result<(), (J, QueueFull)> {
        let c = job.cost();
        if self.cost + c > self.policy.capacity && !self.items.is_empty() {
            return Err((
                job,
                QueueFull {
                    queued_cost: self.cost,
                    capacity: self.policy.capacity,
                },
            ));
        }
        self.cost += c;
        self.items.push_back(Queued { job, enqueued: now });
        Ok(())
    }

    /// Removes abandoned and expired jobs, handing each to `on_drop`.
    pub fn sweep(&mut self, now: Instant, mut on_drop: impl FnMut(Queued<J>, Dropped)) {
        let mut kept = VecDeque::with_capacity(self.items.len());
        while let Some(q) = self.items.pop_front() {
            // a request whose deadline passed is dropped by its own timeout too (so it also looks
            // abandoned); the deadline is the reason
            let why = if q.job.deadline().is_some_and(|d| d <= now) {
                Some(Dropped::DeadlineExceeded)
            } else if q.job.abandoned() {
                Some(Dropped::Abandoned)
            } else {
                None
            };
            match why {
                Some(w) => {
                    self.cost -= q.job.cost();
                    on_drop(q, w)
                }
                None => kept.push_back(q),
            }
        }
        self.items = kept;
    }

    /// The batching decision at `now`; `run_now` runs whatever is there without waiting (shutdown,
    /// or no other request that could bring more work).
    pub fn next_batch(&mut self, now: Instant, run_now: bool) -> Decision<J> {
        let Some(first) = self.items.front() else {
            return Decision::Idle;
        };
        let key = first.job.key();
        let opened = first.enqueued;
        let max = self.policy.max_cost.max(1);
        // Plan the batch: indices of same-key jobs, oldest first, within max cost.
        let mut picked = Vec::new();
        let mut total = 0usize;
        // the next waiting job of this key does not fit: the batch cannot grow, so it is full
        let mut blocked = false;
        for (i, q) in self.items.iter().enumerate() {
            if q.job.key() != key {
                continue;
            }
            let c = q.job.cost();
            if !picked.is_empty() && total + c > max {
                blocked = true;
                break;
            }
            picked.push(i);
            total += c;
            if total >= max {
                break;
            }
        }
        let full = total >= max || blocked;
        let due = opened + self.policy.max_wait;
        if !(full || run_now || now >= due) {
            return Decision::WaitUntil(due);
        }
        let mut batch = Vec::with_capacity(picked.len());
        for (removed, i) in picked.into_iter().enumerate() {
            let q = self
                .items
                .remove(i - removed)
                .expect("picked index is in range");
            self.cost -= q.job.cost();
            batch.push(q);
        }
        Decision::Run(batch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::Cell;
    use std::rc::Rc;

    struct T {
        key: u32,
        cost: usize,
        gone: Rc<Cell<bool>>,
        deadline: Option<Instant>,
        id: u32,
    }

    impl Job for T {
        type Key = u32;
        fn key(&self) -> u32 {
            self.key
        }
        fn cost(&self) -> usize {
            self.cost
        }
        fn abandoned(&self) -> bool {
            self.gone.get()
        }
        fn deadline(&self) -> Option<Instant> {
            self.deadline
        }
    }

    fn t(id: u32, key: u32, cost: usize) -> T {
        T {
            key,
            cost,
            gone: Rc::new(Cell::new(false)),
            deadline: None,
            id,
        }
    }

    fn q(max_cost: usize, wait_ms: u64, capacity: usize) -> BatchQueue<T> {
        BatchQueue::new(Policy {
            max_cost,
            max_wait: Duration::from_millis(wait_ms),
            capacity,
        })
    }

    fn ids(d: Decision<T>) -> Vec<u32> {
        match d {
            Decision::Run(b) => b.into_iter().map(|q| q.job.id).collect(),
            Decision::WaitUntil(_) => panic!("expected a batch, got wait"),
            Decision::Idle => panic!("expected a batch, got idle"),
        }
    }

    #[test]
    fn closes_on_size() {
        let now = Instant::now();
        let mut q = q(8, 1000, 100);
        for i in 0..3 {
            q.push(t(i, 0, 3), now).ok().unwrap();
        }
        // 3+3 = 6 fits, the third would make 9 > 8: a full batch of two, at once
        assert_eq!(ids(q.next_batch(now, false)), vec![0, 1]);
        assert_eq!(q.queued_cost(), 3);
        // the remaining one waits for its deadline
        assert!(matches!(q.next_batch(now, false), Decision::WaitUntil(_)));
    }

    #[test]
    fn closes_on_deadline_of_first_item() {
        let t0 = Instant::now();
        let mut q = q(16, 5, 100);
        q.push(t(0, 0, 1), t0).ok().unwrap();
        q.push(t(1, 0, 1), t0 + Duration::from_millis(4))
            .ok()
            .unwrap();
        match q.next_batch(t0 + Duration::from_millis(1), false) {
            Decision::WaitUntil(at) => assert_eq!(at, t0 + Duration::from_millis(5)),
            _ => panic!("should wait"),
        }
        assert_eq!(
            ids(q.next_batch(t0 + Duration::from_millis(5), false)),
            vec![0, 1]
        );
        assert!(matches!(q.next_batch(t0, false), Decision::Idle));
    }

    #[test]
    fn groups_by_key_without_reordering_a_key() {
        let now = Instant::now();
        let mut q = q(10, 0, 100);
        q.push(t(0, 7, 1), now).ok().unwrap();
        q.push(t(1, 9, 1), now).ok().unwrap();
        q.push(t(2, 7, 1), now).ok().unwrap();
        q.push(t(3, 9, 1), now).ok().unwrap();
        assert_eq!(ids(q.next_batch(now, false)), vec![0, 2]);
        assert_eq!(ids(q.next_batch(now, false)), vec![1, 3]);
    }

    #[test]
    fn zero_wait_runs_alone_and_closing_flushes() {
        let now = Instant::now();
        let mut q = q(10, 0, 100);
        q.push(t(0, 0, 1), now).ok().unwrap();
        assert_eq!(ids(q.next_batch(now, false)), vec![0]);
        let mut q2 = super::BatchQueue::new(Policy {
            max_cost: 10,
            max_wait: Duration::from_secs(60),
            capacity: 100,
        });
        q2.push(t(1, 0, 1), now).ok().unwrap();
        assert_eq!(ids(q2.next_batch(now, true)), vec![1]);
    }

    #[test]
    fn capacity_is_bounded_but_a_big_job_is_not_starved() {
        let now = Instant::now();
        let mut q = q(4, 0, 5);
        q.push(t(0, 0, 3), now).ok().unwrap();
        let (_, full) = q.push(t(1, 0, 3), now).err().unwrap();
        assert_eq!(
            full,
            QueueFull {
                queued_cost: 3,
                capacity: 5
            }
        );
        q.push(t(2, 0, 2), now).ok().unwrap();
        let mut q = self::q(4, 0, 5);
        q.push(t(3, 0, 50), now).ok().unwrap();
        assert_eq!(ids(q.next_batch(now, false)), vec![3]);
    }

    #[test]
    fn sweep_drops_abandoned_and_expired() {
        let now = Instant::now();
        let mut q = q(10, 1000, 100);
        let a = t(0, 0, 2);
        let gone = a.gone.clone();
        q.push(a, now).ok().unwrap();
        let mut b = t(1, 0, 3);
        b.deadline = Some(now + Duration::from_millis(1));
        q.push(b, now).ok().unwrap();
        q.push(t(2, 0, 1), now).ok().unwrap();
        gone.set(true);
        let mut dropped = vec![];
        q.sweep(now + Duration::from_millis(2), |x, why| {
            dropped.push((x.job.id, why))
        });
        assert_eq!(
            dropped,
            vec![(0, Dropped::Abandoned), (1, Dropped::DeadlineExceeded)]
        );
        assert_eq!(q.queued_cost(), 1);
        assert_eq!(q.len(), 1);
    }
}
