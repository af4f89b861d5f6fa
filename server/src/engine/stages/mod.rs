//! The three stage runners: each owns its ONNX Runtime session(s) and turns a batch of jobs into one
//! `run`, then splits the outputs back per job.
//!
//! - FeatNet: R pairs of one padded size -> left/right features (+ left guide) per pair.
//! - SegNet (+ SegRefine): planes of any requests of one feature size, packed into one run; the
//!   graph's `plane_request` input says which request each plane belongs to. Jobs that want binary
//!   confidences get SegRefine on their planes in a second run with the same packing.
//! - RegNet: continuous head per request (requests with the same plane count and size batch).

use std::borrow::Cow;
use std::sync::Arc;
use std::time::Instant;

use ort::session::{RunOptions, Session};
use ort::value::{DynValue, Tensor, TensorRef};
use tokio::sync::oneshot;

use super::resident::{DeviceIo, Out, Rows};
use crate::batch::{Job, JobTiming, Queued, Reject, Runner, StageError};

mod feat;
mod reg;
mod seg;

pub use feat::*;
pub use reg::*;
pub use seg::*;

/// Normalised, padded views of one pair, `[3, H, W]` each.
#[derive(Debug, Clone)]
pub struct PairTensor {
    pub height: usize,
    pub width: usize,
    /// Padding columns left of the image (the pad side is top-left), which a SegNet with a left
    /// border takes per plane as `plane_pad_left`.
    pub pad_left: usize,
    pub left: Arc<[f32]>,
    pub right: Arc<[f32]>,
}

/// FeatNet outputs of one pair.
#[derive(Debug)]
pub struct Features {
    pub channels: usize,
    pub h: usize,
    pub w: usize,
    pub height: usize,
    pub width: usize,
    /// The pair's padding columns left of the image ([`PairTensor::pad_left`]).
    pub pad_left: usize,
    pub left: Slab,
    pub right: Slab,
    /// `[G, H, W]` guide features for SegRefine, when the trunk feeds the binary head.
    pub guide: Option<(usize, Slab)>,
    /// Per-pair tensors SegNet takes besides the features (the trunk's `pair_inputs`, e.g. the
    /// matching cost), computed once per pair by FeatNet.
    pub pair: Vec<PairInput>,
}

/// One per-pair output that SegNet consumes, `[channels, h, w]`.
#[derive(Debug)]
pub struct PairInput {
    pub name: String,
    pub channels: usize,
    pub data: Slab,
}

/// Pair `index` of a stage's batch output, kept in ONNX Runtime's memory: the matching cost is tens
/// of MB a pair, and a copy into a fresh allocation costs more in page faults than the copy itself.
pub struct Slab {
    batch: Arc<ort::value::DynValue>,
    index: usize,
    len: usize,
}

impl Slab {
    /// Splits output `name` of a run over `r` pairs into one slab per pair, `per` values each.
    fn split(
        outputs: &mut ort::session::SessionOutputs,
        name: &str,
        r: usize,
        per: usize,
    ) -> Result<Vec<Slab>, StageError> {
        let value = outputs
            .remove(name)
            .ok_or_else(|| StageError::Runtime(format!("the graph has no output {name}")))?;
        Slab::split_value(value, name, r, per)
    }

    /// Splits a stage output of `r` pairs, `per` values each, wherever it lives (the size is
    /// checked from its shape: a device value cannot be read here).
    fn split_value(
        value: DynValue,
        name: &str,
        r: usize,
        per: usize,
    ) -> Result<Vec<Slab>, StageError> {
        let (shape, f32s): (Vec<i64>, bool) = match value.dtype() {
            ort::value::ValueType::Tensor { shape, ty, .. } => (
                shape.iter().copied().collect(),
                *ty == ort::value::TensorElementType::Float32,
            ),
            _ => (Vec::new(), false),
        };
        if !f32s
            || shape.iter().product::<i64>() != (r * per) as i64
            || shape.first() != Some(&(r as i64))
        {
            return Err(StageError::Runtime(format!(
                "output {name} has shape {shape:?}, expected {r}x{per} float32"
            )));
        }
        let batch = Arc::new(value);
        Ok((0..r)
            .map(|index| Slab {
                batch: batch.clone(),
                index,
                len: per,
            })
            .collect())
    }

    /// This pair's row of the stage output, for a device-resident hand-off.
    pub fn rows(&self) -> Rows {
        Rows {
            value: self.batch.clone(),
            start: self.index,
            n: 1,
        }
    }

    /// The values (host memory: the host path's outputs).
    pub fn data(&self) -> &[f32] {
        let (_, all) = self
            .batch
            .try_extract_tensor::<f32>()
            .expect("checked to be f32 of the batch's size in split");
        &all[self.index * self.len..(self.index + 1) * self.len]
    }
}

impl std::fmt::Debug for Slab {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Slab(pair {}, {} values)", self.index, self.len)
    }
}

type Reply<T> = oneshot::Sender<Result<(T, JobTiming), StageError>>;

fn answer<T>(reply: Reply<T>, value: Result<T, StageError>, timing: JobTiming) {
    // The requester may be gone; then there is nobody to tell.
    let _ = reply.send(value.map(|v| (v, timing)));
}

fn ort_error(e: impl std::fmt::Display) -> StageError {
    StageError::Runtime(e.to_string())
}

fn timing(q: &Instant, started: Instant, cost: usize) -> JobTiming {
    JobTiming {
        queue_wait: started.saturating_duration_since(*q),
        compute: started.elapsed(),
        batch_cost: cost,
    }
}

/// What a stage job carries besides its reply and deadline: how it batches (key, cost) and what it
/// gets back.
pub trait JobInput: Send + 'static {
    type Output: Send + 'static;
    type Key: PartialEq + Clone;
    /// Jobs batch together only when their keys are equal.
    fn key(&self) -> Self::Key;
    /// Size in the stage's batch unit.
    fn cost(&self) -> usize;
}

/// One job of any stage: its input, its deadline and where its answer goes.
pub struct StageJob<I: JobInput> {
    pub input: I,
    pub deadline: Option<Instant>,
    pub reply: Reply<I::Output>,
}

impl<I: JobInput> Job for StageJob<I> {
    type Key = I::Key;
    fn key(&self) -> I::Key {
        self.input.key()
    }
    fn cost(&self) -> usize {
        self.input.cost()
    }
    fn abandoned(&self) -> bool {
        self.reply.is_closed()
    }
    fn deadline(&self) -> Option<Instant> {
        self.deadline
    }
}

impl<I: JobInput> Reject for StageJob<I> {
    fn reject(self, err: StageError) {
        answer(self.reply, Err(err), JobTiming::default());
    }
}

/// Answers every job of a batch with its share of the batch's outputs, or all with the batch's error.
fn finish<I: JobInput>(
    batch: Vec<Queued<StageJob<I>>>,
    outputs: Result<Vec<I::Output>, StageError>,
    started: Instant,
    cost: usize,
) {
    match outputs {
        Ok(outs) => {
            for (q, o) in batch.into_iter().zip(outs) {
                let t = timing(&q.enqueued, started, cost);
                answer(q.job.reply, Ok(o), t);
            }
        }
        Err(e) => {
            for q in batch {
                let t = timing(&q.enqueued, started, cost);
                answer(q.job.reply, Err(e.clone()), t);
            }
        }
    }
}
