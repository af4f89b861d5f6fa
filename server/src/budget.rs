//! The latency budget's cost model: how long a request's own work takes at a padded input size, per
//! head and plane count, learned online from the stage timings every request already measures
//! (seeded by the warm-up), and how long the work of other requests queued ahead of a new one delays it.
//!
//! - **Own work** is learned from requests that had the server to themselves (nothing in flight when
//!   they were planned, nothing admitted while they ran): their time from the plan to the encoded
//!   answer. A request that shares the machine runs slower in every stage (on two CPU cores the stages
//!   of different requests contend for them; batching interleaves their planes), so its time says more
//!   about the load than about its work: it teaches the queue factor instead.
//! - Per (padded size, head) the model keeps an exponentially weighted mean of the own work at each
//!   plane count seen, and predicts `n` planes with the least-squares line through those means
//!   (`fixed + n · per_plane`). A size measured at one plane count borrows the slope of the nearest
//!   measured size, scaled by the pixel count; an unmeasured size scales the nearest size's line.
//! - **Work ahead** is a fluid queue in the same unit: every admitted request adds its predicted own
//!   work, the server drains it at one ms per ms, it never holds more than the predicted work of the
//!   requests still in flight (batching runs several at once, faster than one ms of own work per ms:
//!   drained by the clock alone it would grow without bound under sustained load), and it empties when
//!   nothing is in flight. The queue
//!   factor — how many ms a request is delayed per ms of work ahead (below 1 where stages overlap on the
//!   cores, above 1 where they contend) — is learned from requests that had work ahead: (time from
//!   plan to answer − predicted own work) / work ahead.
//! - A prediction is a mean; a plan fits when its prediction times the **margin** does: the margin
//!   tracks the 90th percentile of (time taken / time predicted) over the answered requests (a
//!   stochastic quantile estimate), so about nine in ten answers come within their budget whatever
//!   the machine's noise.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use bi3d_api::response::CostEntry;
use serde::{Deserialize, Serialize};

/// What a cost line is measured for: the trunk that runs the planes and the head that reads them
/// (the aggregated head runs the binary trunk's planes, then its aggregation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CostHead {
    Binary,
    Continuous,
    Aggregated,
}

impl CostHead {
    pub fn as_str(self) -> &'static str {
        match self {
            CostHead::Binary => "binary",
            CostHead::Continuous => "continuous",
            CostHead::Aggregated => "aggregated",
        }
    }
}

/// Weight of a new measurement in a plane count's smoothed time.
const ALPHA: f64 = 0.25;
/// Weight of a new measurement in the queue factor.
const QUEUE_ALPHA: f64 = 0.2;
/// One padded size's and head's measured own work, as a calibration cache keeps it: each plane
/// count's smoothed ms and how many answers it was smoothed over, and the answers the size has seen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CostPoints {
    pub head: CostHead,
    pub padded: [u32; 2],
    pub samples: u64,
    /// `(planes, ms, answers)`
    pub planes: Vec<(u32, f64, u64)>,
}

/// Work ahead below this (ms) teaches nothing about queueing.
const MIN_AHEAD_MS: f64 = 5.0;
/// The quantile of (taken / predicted) the margin tracks, and its step per answer.
const MARGIN_QUANTILE: f64 = 0.9;
const MARGIN_STEP: f64 = 0.02;

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
struct Key {
    height: u32,
    width: u32,
    head: CostHead,
}

impl Key {
    fn new(padded: (u32, u32), head: CostHead) -> Key {
        Key {
            height: padded.0,
            width: padded.1,
            head,
        }
    }

    fn pixels(&self) -> f64 {
        self.height as f64 * self.width as f64
    }
}

#[derive(Debug, Clone, Copy)]
struct Smoothed {
    ms: f64,
    count: u64,
}

#[derive(Debug, Default)]
struct Entry {
    /// plane count -> smoothed own work, ms
    by_planes: BTreeMap<u32, Smoothed>,
    samples: u64,
}

impl Entry {
    /// `(fixed, per_plane)`: the weighted least-squares line through the plane counts seen (at
    /// least two), both clamped at 0.
    fn line(&self) -> Option<(f64, f64)> {
        if self.by_planes.len() < 2 {
            return None;
        }
        weighted_line(
            self.by_planes
                .iter()
                .map(|(&n, s)| (n as f64, s.ms, s.count.min(8) as f64)),
        )
    }
}

/// The weighted least-squares line `y = fixed + slope * x` through `(x, y, weight)` points, both
/// parts clamped at 0 (a cost or a size is never negative); None when the points fix no line (fewer
/// than two distinct x). The cost model fits time per plane with it, the host-memory model bytes.
pub fn weighted_line(points: impl Iterator<Item = (f64, f64, f64)>) -> Option<(f64, f64)> {
    let (mut sw, mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (x, y, w) in points {
        sw += w;
        sx += w * x;
        sy += w * y;
        sxx += w * x * x;
        sxy += w * x * y;
    }
    let det = sw * sxx - sx * sx;
    if det <= f64::EPSILON {
        return None;
    }
    let slope = ((sw * sxy - sx * sy) / det).max(0.0);
    let fixed = ((sy - slope * sx) / sw).max(0.0);
    Some((fixed, slope))
}

#[derive(Debug)]
struct Queue {
    work_ms: f64,
    at: Instant,
    inflight: usize,
    /// The predicted own work of the requests in flight, ms: the most `work_ms` can be.
    inflight_ms: f64,
    /// Reservations made so far (a request ran alone when none was made while it ran).
    epoch: u64,
}

impl Queue {
    fn drain(&mut self, now: Instant) {
        let gone = now.saturating_duration_since(self.at).as_secs_f64() * 1e3;
        self.work_ms = (self.work_ms - gone).max(0.0);
        self.at = now;
    }
}

#[derive(Debug)]
struct Inner {
    entries: BTreeMap<Key, Entry>,
    queue: Queue,
    queue_factor: f64,
    /// Predictions are multiplied by this before they are compared with a budget.
    margin: f64,
}

impl Inner {
    /// Every measurement gone, the queue factor and margin back at their starting values.
    fn forget(&mut self) {
        self.entries.clear();
        self.queue_factor = 1.0;
        self.margin = 1.1;
    }

    /// The line of `key`, or one borrowed from the nearest measured size (scaled by pixel count).
    fn line(&self, key: Key) -> Option<(f64, f64)> {
        let own = self.entries.get(&key);
        if let Some(l) = own.and_then(Entry::line) {
            return Some(l);
        }
        // the nearest other size of the same head with a line of its own
        let nearest = self
            .entries
            .iter()
            .filter(|(k, _)| k.head == key.head && **k != key)
            .filter_map(|(k, e)| e.line().map(|l| (k, l)))
            .min_by(|a, b| {
                let d = |k: &Key| (k.pixels() / key.pixels()).ln().abs();
                d(a.0).total_cmp(&d(b.0))
            });
        let one_point = own.and_then(|e| e.by_planes.iter().next().map(|(&n, s)| (n, s.ms)));
        match (one_point, nearest) {
            (Some((n, ms)), Some((k, (_, slope)))) => {
                let slope = slope * key.pixels() / k.pixels();
                Some(((ms - slope * n as f64).max(0.0), slope))
            }
            // one plane count and nothing to borrow: assume the fixed part costs one plane
            (Some((n, ms)), None) => {
                let slope = ms / (n as f64 + 1.0);
                Some((slope, slope))
            }
            (None, Some((k, (fixed, slope)))) => {
                let r = key.pixels() / k.pixels();
                Some((fixed * r, slope * r))
            }
            (None, None) => None,
        }
    }

    fn work_ms(&self, key: Key, planes: usize) -> Option<f64> {
        self.line(key)
            .map(|(fixed, slope)| fixed + slope * planes as f64)
    }
}

/// What a request's plan is chosen with: the model's predictions and the work queued ahead of it.
pub struct Predictor<'a> {
    inner: &'a Inner,
    padded: (u32, u32),
    head: CostHead,
    /// Predicted wait for the work ahead, ms.
    pub queued_ms: f64,
    /// What a prediction is multiplied by to be met nine times in ten.
    pub margin: f64,
}

impl Predictor<'_> {
    /// Predicted own work of `planes` planes, ms (None: nothing measured for this head yet).
    pub fn work_ms(&self, planes: usize) -> Option<f64> {
        self.work_ms_at(self.padded, planes)
    }

    /// The same at another padded size (a budgeted `upscale=auto` weighs the smaller factors).
    pub fn work_ms_at(&self, padded: (u32, u32), planes: usize) -> Option<f64> {
        self.inner.work_ms(Key::new(padded, self.head), planes)
    }
}

/// A request's place in the work queue: its predicted work counts as ahead of later requests until
/// it is drained or the server has nothing in flight.
pub struct Reservation {
    model: Arc<CostModel>,
    /// The raw work ahead when the plan was made, ms.
    pub ahead_ms: f64,
    /// The predicted own work of the plan chosen, ms (None: nothing measured yet).
    work_ms: Option<f64>,
    /// The predicted wait for the work ahead, ms.
    queued_ms: f64,
    /// Nothing else was in flight when the plan was made.
    first: bool,
    epoch: u64,
}

impl Drop for Reservation {
    fn drop(&mut self) {
        let mut g = self.model.lock();
        let q = &mut g.queue;
        q.inflight = q.inflight.saturating_sub(1);
        q.inflight_ms = (q.inflight_ms - self.work_ms.unwrap_or(0.0).max(0.0)).max(0.0);
        if q.inflight == 0 {
            q.inflight_ms = 0.0;
        }
        // a finished request's work is no longer ahead of anyone
        q.work_ms = q.work_ms.min(q.inflight_ms);
    }
}

#[derive(Debug)]
pub struct CostModel {
    inner: Mutex<Inner>,
}

impl Default for CostModel {
    fn default() -> Self {
        CostModel {
            inner: Mutex::new(Inner {
                entries: BTreeMap::new(),
                queue: Queue {
                    work_ms: 0.0,
                    at: Instant::now(),
                    inflight: 0,
                    inflight_ms: 0.0,
                    epoch: 0,
                },
                queue_factor: 1.0,
                margin: 1.1,
            }),
        }
    }
}

impl CostModel {
    fn lock(&self) -> MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Chooses a plan and joins the work queue in one step (so two requests planning at once each see
    /// the other): `choose` gets the predictions and the wait for the work ahead and returns its
    /// choice with its predicted own work (ms; None when nothing is measured), or why nothing fits.
    pub fn reserve<T, E>(
        self: &Arc<Self>,
        padded: (u32, u32),
        head: CostHead,
        choose: impl FnOnce(&Predictor<'_>) -> Result<(T, Option<f64>), E>,
    ) -> Result<(T, Reservation), E> {
        let mut g = self.lock();
        g.queue.drain(Instant::now());
        let ahead = g.queue.work_ms;
        let queued_ms = ahead * g.queue_factor;
        let p = Predictor {
            inner: &g,
            padded,
            head,
            queued_ms,
            margin: g.margin,
        };
        let (choice, work) = choose(&p)?;
        let work_ms = work.unwrap_or(0.0).max(0.0);
        g.queue.work_ms += work_ms;
        g.queue.inflight_ms += work_ms;
        let first = g.queue.inflight == 0;
        g.queue.inflight += 1;
        g.queue.epoch += 1;
        Ok((
            choice,
            Reservation {
                model: self.clone(),
                ahead_ms: ahead,
                work_ms: work,
                queued_ms,
                first,
                epoch: g.queue.epoch,
            },
        ))
    }

    /// A finished request: `planes` planes ran in `run` (plan to encoded answer). Alone on the
    /// server, it teaches its own work; with work ahead, the queue factor.
    pub fn observe(
        &self,
        r: &Reservation,
        padded: (u32, u32),
        head: CostHead,
        planes: usize,
        run: Duration,
    ) {
        let mut g = self.lock();
        if let Some(work) = r.work_ms.filter(|w| *w > 0.0) {
            let taken = run.as_secs_f64() * 1e3 / (work + r.queued_ms);
            let step = if taken > g.margin {
                MARGIN_STEP * MARGIN_QUANTILE
            } else {
                -MARGIN_STEP * (1.0 - MARGIN_QUANTILE)
            };
            g.margin = (g.margin + step).clamp(1.0, 3.0);
        }
        let alone = r.first && g.queue.epoch == r.epoch;
        if alone {
            let ms = run.as_secs_f64() * 1e3;
            let e = g.entries.entry(Key::new(padded, head)).or_default();
            e.samples += 1;
            e.by_planes
                .entry(planes as u32)
                .and_modify(|s| {
                    s.ms += ALPHA * (ms - s.ms);
                    s.count += 1;
                })
                .or_insert(Smoothed { ms, count: 1 });
        } else if let (Some(work), true) = (r.work_ms, r.ahead_ms >= MIN_AHEAD_MS) {
            // a request that beat its own predicted work says the work model is high (the machine
            // was slower when it was measured), not that queueing is free: no lesson for the factor
            let delay = run.as_secs_f64() * 1e3 - work;
            if delay > 0.0 {
                let ratio = (delay / r.ahead_ms).clamp(0.25, 4.0);
                g.queue_factor += QUEUE_ALPHA * (ratio - g.queue_factor);
            }
        }
    }

    /// Forgets every measurement (the warm-up's first runs pay one-off costs that no request will).
    pub fn forget(&self) {
        self.lock().forget();
    }

    /// Every measured point, for a calibration cache.
    pub fn points(&self) -> Vec<CostPoints> {
        let g = self.lock();
        g.entries
            .iter()
            .map(|(k, e)| CostPoints {
                head: k.head,
                padded: [k.height, k.width],
                samples: e.samples,
                planes: e
                    .by_planes
                    .iter()
                    .map(|(&n, s)| (n, s.ms, s.count))
                    .collect(),
            })
            .collect()
    }

    /// Starts over from `points` (a calibration cache's), as if they had just been measured.
    pub fn seed(&self, points: &[CostPoints]) {
        let mut g = self.lock();
        g.forget();
        for p in points {
            let e = g
                .entries
                .entry(Key::new((p.padded[0], p.padded[1]), p.head))
                .or_default();
            e.samples = p.samples;
            for &(n, ms, count) in &p.planes {
                e.by_planes.insert(n, Smoothed { ms, count });
            }
        }
    }

    /// Predicted own work, ms, outside any plan (what an unbudgeted request queues).
    pub fn work_ms(&self, padded: (u32, u32), head: CostHead, planes: usize) -> Option<f64> {
        self.lock().work_ms(Key::new(padded, head), planes)
    }

    pub fn queue_factor(&self) -> f64 {
        self.lock().queue_factor
    }

    pub fn margin(&self) -> f64 {
        self.lock().margin
    }

    /// The model as `/v1/model` reports it.
    pub fn snapshot(&self) -> Vec<CostEntry> {
        let g = self.lock();
        g.entries
            .iter()
            .map(|(k, e)| {
                let (fixed, slope) = g.line(*k).unwrap_or((0.0, 0.0));
                CostEntry {
                    padded: [k.height, k.width],
                    head: k.head.as_str().into(),
                    fixed_ms: round3(fixed),
                    per_plane_ms: round3(slope),
                    measured: e
                        .by_planes
                        .iter()
                        .map(|(&n, s)| [n as f64, round3(s.ms)])
                        .collect(),
                    samples: e.samples,
                }
            })
            .collect()
    }
}

fn round3(v: f64) -> f64 {
    (v * 1e3).round() / 1e3
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(v: f64) -> Duration {
        Duration::from_secs_f64(v / 1e3)
    }

    /// One request alone on the server: planned, then finished in `run` ms.
    fn alone(m: &Arc<CostModel>, padded: (u32, u32), planes: usize, run: f64) {
        let ((), r) = m
            .reserve::<_, ()>(padded, CostHead::Binary, |p| Ok(((), p.work_ms(planes))))
            .unwrap();
        m.observe(&r, padded, CostHead::Binary, planes, ms(run));
    }

    #[test]
    fn seeded_points_predict_what_the_measured_ones_did() {
        let m = Arc::new(CostModel::default());
        for _ in 0..2 {
            alone(&m, (384, 1248), 1, 50.0);
            alone(&m, (384, 1248), 4, 141.0);
        }
        alone(&m, (192, 624), 2, 30.0);
        let points = m.points();
        let round_trip: Vec<CostPoints> =
            serde_json::from_str(&serde_json::to_string(&points).unwrap()).unwrap();
        assert_eq!(round_trip, points);
        let seeded = CostModel::default();
        seeded.seed(&round_trip);
        assert_eq!(seeded.snapshot(), m.snapshot());
        for (size, planes) in [((384, 1248), 7), ((192, 624), 6), ((96, 312), 3)] {
            assert_eq!(
                seeded.work_ms(size, CostHead::Binary, planes),
                m.work_ms(size, CostHead::Binary, planes)
            );
        }
        // seeding starts over: what was there before is gone
        seeded.seed(&round_trip[..1]);
        assert_eq!(seeded.points().len(), 1);
    }

    #[test]
    fn learns_a_line_per_size_and_borrows_for_new_sizes() {
        let m = Arc::new(CostModel::default());
        let kitti = (384, 1248);
        assert_eq!(m.work_ms(kitti, CostHead::Binary, 1), None);
        // 20 ms fixed + 30 ms a plane
        for _ in 0..3 {
            alone(&m, kitti, 1, 50.0);
            alone(&m, kitti, 4, 140.0);
        }
        let w = m.work_ms(kitti, CostHead::Binary, 7).unwrap();
        assert!((w - 230.0).abs() < 1e-6, "{w}");
        // the continuous head has its own model
        assert_eq!(m.work_ms(kitti, CostHead::Continuous, 7), None);
        // a size with a quarter of the pixels, never seen: the line scaled
        let w = m.work_ms((192, 624), CostHead::Binary, 7).unwrap();
        assert!((w - 57.5).abs() < 1e-6, "{w}");
        // the same size seen once at 2 planes (30 ms): the slope borrowed (7.5 ms), the rest fixed
        alone(&m, (192, 624), 2, 30.0);
        let w = m.work_ms((192, 624), CostHead::Binary, 6).unwrap();
        assert!((w - 60.0).abs() < 1e-6, "{w}");
        // new measurements move the smoothed times
        for _ in 0..40 {
            alone(&m, kitti, 4, 200.0);
        }
        assert!(m.work_ms(kitti, CostHead::Binary, 4).unwrap() > 190.0);
        let s = m.snapshot();
        assert_eq!(s.len(), 2);
        assert_eq!(s[1].padded, [384, 1248]);
        assert_eq!(s[1].samples, 46);
    }

    #[test]
    fn work_ahead_drains_empties_and_teaches_the_queue_factor() {
        let m = Arc::new(CostModel::default());
        for _ in 0..3 {
            alone(&m, (96, 96), 1, 10.0);
            alone(&m, (96, 96), 3, 30.0);
        }
        let (_, r1) = m
            .reserve::<_, ()>((96, 96), CostHead::Binary, |p| {
                assert_eq!(p.queued_ms, 0.0);
                Ok(((), Some(500.0)))
            })
            .unwrap();
        let (ahead, r2) = m
            .reserve::<_, ()>((96, 96), CostHead::Binary, |p| {
                Ok((p.queued_ms, Some(100.0)))
            })
            .unwrap();
        assert!(ahead > 490.0 && ahead <= 500.0, "{ahead}");
        assert_eq!(r2.ahead_ms, ahead);
        // neither ran alone: the line stays as it was; r2 waited 250 ms for 500 ms ahead
        m.observe(&r1, (96, 96), CostHead::Binary, 1, ms(900.0));
        m.observe(&r2, (96, 96), CostHead::Binary, 3, ms(350.0));
        assert!((m.work_ms((96, 96), CostHead::Binary, 1).unwrap() - 10.0).abs() < 1e-9);
        let f = m.queue_factor();
        assert!((f - 0.9).abs() < 1e-3, "{f}");
        drop(r1);
        drop(r2);
        // nothing in flight: nothing ahead
        let (ahead, _r) = m
            .reserve::<_, ()>((96, 96), CostHead::Binary, |p| Ok((p.queued_ms, Some(1.0))))
            .unwrap();
        assert_eq!(ahead, 0.0);
        // a refusal queues nothing
        let e = m.reserve::<(), _>((96, 96), CostHead::Binary, |_| Err("too small"));
        assert!(e.is_err());
    }

    #[test]
    fn work_ahead_is_bounded_by_the_work_in_flight() {
        let m = Arc::new(CostModel::default());
        let reserve = |work: f64| {
            m.reserve::<_, ()>((96, 96), CostHead::Binary, |p| {
                Ok((p.queued_ms, Some(work)))
            })
            .unwrap()
        };
        // two clients back to back, each answer finishing faster than the clock drains its work
        // (batching): what is ahead never exceeds the other client's request
        let (_, mut a) = reserve(100.0);
        let (_, mut b) = reserve(100.0);
        for _ in 0..50 {
            drop(a);
            let (ahead, next) = reserve(100.0);
            assert!(
                ahead <= 100.0 + 1e-9,
                "{ahead} ms ahead with one request in flight"
            );
            (a, b) = (b, next);
        }
        drop(a);
        drop(b);
        let (ahead, _r) = reserve(1.0);
        assert_eq!(ahead, 0.0);
    }

    #[test]
    fn the_margin_tracks_the_ninetieth_percentile_of_overruns() {
        let m = Arc::new(CostModel::default());
        // answers take 0.8x to 1.7x their 100 ms prediction, evenly: the 90th percentile is 1.61x
        for i in 0..4000 {
            let r = Reservation {
                model: m.clone(),
                ahead_ms: 0.0,
                work_ms: Some(100.0),
                queued_ms: 0.0,
                first: false,
                epoch: 0,
            };
            let taken = 0.8 + 0.9 * ((i * 37) % 100) as f64 / 99.0;
            m.observe(&r, (96, 96), CostHead::Binary, 1, ms(100.0 * taken));
        }
        let margin = m.margin();
        assert!((margin - 1.61).abs() < 0.05, "{margin}");
        // it teaches nothing else: the request was not alone
        assert_eq!(m.work_ms((96, 96), CostHead::Binary, 1), None);
    }
}
