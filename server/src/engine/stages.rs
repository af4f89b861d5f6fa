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

// ---------------------------------------------------------------------------------------------------
// FeatNet

/// FeatNet for one pair, on graph `graph` (batches with pairs of the same graph and size).
pub struct FeatInput {
    pub graph: usize,
    pub pair: PairTensor,
}

impl JobInput for FeatInput {
    type Output = Arc<Features>;
    type Key = (usize, usize, usize);
    fn key(&self) -> Self::Key {
        (self.graph, self.pair.height, self.pair.width)
    }
    fn cost(&self) -> usize {
        1
    }
}

pub type FeatJob = StageJob<FeatInput>;

pub struct FeatRunner {
    /// Device-resident outputs (declared first: its allocators go before the sessions).
    pub io: Option<DeviceIo>,
    pub sessions: Vec<Session>,
    pub stride: usize,
    pub channels: usize,
    pub guide_channels: Vec<Option<usize>>,
    /// Per graph: the per-pair graph run right after it (the matching cost), and its outputs that
    /// SegNet takes, with their channel counts.
    pub pair_sessions: Vec<Option<Session>>,
    pub pair_outputs: Vec<Vec<(String, usize)>>,
    /// Every run's options (`--cpu-arena shrink`: the CPU arena shrunk at its end).
    pub run_options: RunOptions,
}

impl FeatRunner {
    fn run_graph(
        &mut self,
        graph: usize,
        jobs: &[Queued<FeatJob>],
    ) -> Result<Vec<Features>, StageError> {
        if self.io.is_some() {
            return self.run_graph_device(graph, jobs);
        }
        let (hh, ww) = (jobs[0].job.input.pair.height, jobs[0].job.input.pair.width);
        let r = jobs.len();
        let plane = 3 * hh * ww;
        let mut left = Vec::with_capacity(r * plane);
        let mut right = Vec::with_capacity(r * plane);
        for q in jobs {
            left.extend_from_slice(&q.job.input.pair.left);
            right.extend_from_slice(&q.job.input.pair.right);
        }
        let (h, w) = (hh / self.stride, ww / self.stride);
        let c = self.channels;
        let guide_c = self.guide_channels[graph];
        let session = &mut self.sessions[graph];
        let mut outputs = session
            .run_with_options(ort::inputs![
                "left" => TensorRef::from_array_view(([r, 3, hh, ww], &left[..])).map_err(ort_error)?,
                "right" => TensorRef::from_array_view(([r, 3, hh, ww], &right[..])).map_err(ort_error)?,
            ], &self.run_options)
            .map_err(ort_error)?;
        let mut pairs: Vec<Vec<PairInput>> = (0..r).map(|_| Vec::new()).collect();
        if let Some(pair_session) = self.pair_sessions[graph].as_mut() {
            let lf = outputs["left_features"]
                .try_extract_tensor::<f32>()
                .map_err(ort_error)?
                .1;
            let rf = outputs["right_features"]
                .try_extract_tensor::<f32>()
                .map_err(ort_error)?
                .1;
            let mut pair_out = pair_session
                .run_with_options(ort::inputs![
                    "left_features" => TensorRef::from_array_view(([r, c, h, w], lf)).map_err(ort_error)?,
                    "right_features" => TensorRef::from_array_view(([r, c, h, w], rf)).map_err(ort_error)?,
                ], &self.run_options)
                .map_err(ort_error)?;
            for (name, pc) in &self.pair_outputs[graph] {
                let slabs = Slab::split(&mut pair_out, name, r, pc * h * w)?;
                for (slot, data) in pairs.iter_mut().zip(slabs) {
                    slot.push(PairInput {
                        name: name.clone(),
                        channels: *pc,
                        data,
                    });
                }
            }
        }
        let mut take = |name: &str| {
            outputs
                .remove(name)
                .ok_or_else(|| StageError::Runtime(format!("the graph has no output {name}")))
        };
        let (lf, rf) = (take("left_features")?, take("right_features")?);
        let guide = match guide_c {
            Some(_) => Some(take("left_guide")?),
            None => None,
        };
        per_pair(lf, rf, guide_c, guide, pairs, jobs, (c, r, h, w, hh, ww))
    }

    /// The device-resident run: the views uploaded from page-locked memory, every output left on
    /// the device (the features and guide for SegNet and SegRefine, the matching cost computed
    /// from the features where they are).
    fn run_graph_device(
        &mut self,
        graph: usize,
        jobs: &[Queued<FeatJob>],
    ) -> Result<Vec<Features>, StageError> {
        let io = self.io.as_mut().expect("checked by run_graph");
        let (hh, ww) = (jobs[0].job.input.pair.height, jobs[0].job.input.pair.width);
        let r = jobs.len();
        let plane = 3 * hh * ww;
        let (h, w) = (hh / self.stride, ww / self.stride);
        let c = self.channels;
        let guide_c = self.guide_channels[graph];
        let session = &mut self.sessions[graph];
        let fill = |side: fn(&PairTensor) -> &[f32]| {
            move |buf: &mut [f32]| {
                for (q, dst) in jobs.iter().zip(buf.chunks_mut(plane)) {
                    dst.copy_from_slice(side(&q.job.input.pair));
                }
            }
        };
        let left = io.upload(session, [r, 3, hh, ww], fill(|p| &p.left))?;
        let right = io.upload(session, [r, 3, hh, ww], fill(|p| &p.right))?;
        let mut wanted = vec![Out::Device("left_features"), Out::Device("right_features")];
        if guide_c.is_some() {
            wanted.push(Out::Device("left_guide"));
        }
        let mut outs = io
            .run(session, &[("left", &left), ("right", &right)], &wanted)?
            .into_iter();
        let (lf, rf) = (outs.next(), outs.next());
        let (Some(lf), Some(rf)) = (lf, rf) else {
            return Err(StageError::Runtime("featnet gave no features".into()));
        };
        let guide = outs.next();
        let mut pairs: Vec<Vec<PairInput>> = (0..r).map(|_| Vec::new()).collect();
        if let Some(pair_session) = self.pair_sessions[graph].as_mut() {
            let names: Vec<Out<'_>> = self.pair_outputs[graph]
                .iter()
                .map(|(n, _)| Out::Device(n.as_str()))
                .collect();
            let values = io.run(
                pair_session,
                &[("left_features", &lf), ("right_features", &rf)],
                &names,
            )?;
            for ((name, pc), value) in self.pair_outputs[graph].iter().zip(values) {
                let slabs = Slab::split_value(value, name, r, pc * h * w)?;
                for (slot, data) in pairs.iter_mut().zip(slabs) {
                    slot.push(PairInput {
                        name: name.clone(),
                        channels: *pc,
                        data,
                    });
                }
            }
        }
        per_pair(lf, rf, guide_c, guide, pairs, jobs, (c, r, h, w, hh, ww))
    }
}

/// FeatNet's outputs of a run over `r` pairs (features of `c` channels, and the guide with its
/// channel count) split per pair, with each pair's per-pair tensors and its job's left padding.
fn per_pair(
    lf: DynValue,
    rf: DynValue,
    guide_c: Option<usize>,
    guide: Option<DynValue>,
    pairs: Vec<Vec<PairInput>>,
    jobs: &[Queued<FeatJob>],
    (c, r, h, w, hh, ww): (usize, usize, usize, usize, usize, usize),
) -> Result<Vec<Features>, StageError> {
    let lf = Slab::split_value(lf, "left_features", r, c * h * w)?;
    let rf = Slab::split_value(rf, "right_features", r, c * h * w)?;
    let guides: Vec<Option<(usize, Slab)>> = match guide_c.zip(guide) {
        Some((g, v)) => Slab::split_value(v, "left_guide", r, g * hh * ww)?
            .into_iter()
            .map(|v| Some((g, v)))
            .collect(),
        None => (0..r).map(|_| None).collect(),
    };
    Ok(lf
        .into_iter()
        .zip(rf)
        .zip(guides)
        .zip(pairs)
        .zip(jobs)
        .map(|((((left, right), guide), pair), q)| Features {
            channels: c,
            h,
            w,
            height: hh,
            width: ww,
            pad_left: q.job.input.pair.pad_left,
            left,
            right,
            guide,
            pair,
        })
        .collect())
}

impl Runner for FeatRunner {
    type Job = FeatJob;
    fn run(&mut self, batch: Vec<Queued<FeatJob>>, started: Instant) -> usize {
        let graph = batch[0].job.input.graph;
        let cost = batch.len();
        let out = self
            .run_graph(graph, &batch)
            .map(|f| f.into_iter().map(Arc::new).collect());
        finish(batch, out, started, cost);
        0
    }
}

// ---------------------------------------------------------------------------------------------------
// SegNet (+ SegRefine)

/// What a plane job gets back.
#[derive(Debug)]
pub enum PlaneOutput {
    /// `[n, H, W]` refined confidence of "closer" (binary head).
    Confidence(Vec<f32>),
    /// `[n, h, w]` raw SegNet logits (continuous head).
    Logits(Planes),
}

/// Planes a request's jobs produced: host values, and rows of SegNet outputs left on the device
/// (device-resident hand-off: the continuous head reads them there).
#[derive(Debug, Default)]
pub struct Planes {
    pub host: Vec<f32>,
    pub device: Vec<Rows>,
}

impl Planes {
    /// The values, when they are in host memory.
    pub fn host(&self) -> Result<&[f32], StageError> {
        if self.device.is_empty() {
            Ok(&self.host)
        } else {
            Err(StageError::Runtime(
                "planes left on the device were read as host values".into(),
            ))
        }
    }

    pub fn extend(&mut self, other: Planes) {
        self.host.extend_from_slice(&other.host);
        self.device.extend(other.device);
    }

    /// A copy of the values in host memory, read from rows left on the device where the provider's
    /// memory is the host's (ONNX Runtime's CPU and OpenVINO providers); an error where it is not.
    pub fn to_host_vec(&self) -> Result<Vec<f32>, StageError> {
        if self.device.is_empty() {
            return Ok(self.host.clone());
        }
        if !self.host.is_empty() {
            return Err(StageError::Runtime(
                "planes are partly on the host and partly on the device".into(),
            ));
        }
        let mut out = Vec::new();
        for r in &self.device {
            let (shape, values) = r.value.try_extract_tensor::<f32>().map_err(ort_error)?;
            let rows = shape.first().copied().unwrap_or(0).max(1) as usize;
            let per = values.len() / rows;
            out.extend_from_slice(&values[r.start * per..(r.start + r.n) * per]);
        }
        Ok(out)
    }

    /// The planes as rows of values `[1, h, w]` each, host ones uploaded as one value.
    fn rows(&self, h: usize, w: usize) -> Result<Vec<Rows>, StageError> {
        let mut out = self.device.clone();
        if !self.host.is_empty() {
            let n = self.host.len() / (h * w);
            let t = Tensor::from_array(([n, 1, h, w], self.host.clone())).map_err(ort_error)?;
            out.push(Rows::all(Arc::new(t.into_dyn()))?);
        }
        Ok(out)
    }
}

/// Planes of one request: SegNet on graph `graph` at these feature shifts, and SegRefine after it
/// when `refine` (binary confidences) — batches with planes of any request of the same graph and
/// feature size.
pub struct SegInput {
    pub graph: usize,
    pub features: Arc<Features>,
    pub shifts: Vec<i64>,
    pub refine: bool,
}

impl JobInput for SegInput {
    type Output = PlaneOutput;
    type Key = (usize, usize, usize);
    fn key(&self) -> Self::Key {
        (self.graph, self.features.h, self.features.w)
    }
    fn cost(&self) -> usize {
        self.shifts.len()
    }
}

pub type SegJob = StageJob<SegInput>;

pub struct SegRunner {
    /// Device-resident hand-off (declared first: dropped before the sessions).
    pub io: Option<DeviceIo>,
    pub segnet: Vec<Session>,
    /// SegRefine session for graphs whose trunk feeds the binary head.
    pub segrefine: Vec<Option<Session>>,
    /// Per SegNet graph: whether it takes `plane_pad_left` (its trunk has a `left_border`).
    pub pad_input: Vec<bool>,
    /// Every run's options (`--cpu-arena shrink`: the CPU arena shrunk at its end).
    pub run_options: RunOptions,
}

/// One tensor of the distinct feature sets of a batch, concatenated; borrowed when there is one set
/// (the matching cost of a pair is tens of MB, so the common single-request batch copies nothing).
fn concat<'a>(
    uniq: &[&'a Arc<Features>],
    part: impl Fn(&'a Features) -> &'a [f32],
) -> Cow<'a, [f32]> {
    match uniq {
        [one] => Cow::Borrowed(part(one)),
        many => {
            let mut v = Vec::with_capacity(many.iter().map(|f| part(f).len()).sum());
            for f in many {
                v.extend_from_slice(part(f));
            }
            Cow::Owned(v)
        }
    }
}

/// Packs the distinct feature sets of a batch: index per job, and the concatenated tensors.
fn pack_features<'a>(
    feats: impl Iterator<Item = &'a Arc<Features>>,
) -> (Vec<usize>, Vec<&'a Arc<Features>>) {
    let mut uniq: Vec<&Arc<Features>> = Vec::new();
    let mut index = Vec::new();
    for f in feats {
        let i = match uniq.iter().position(|u| Arc::ptr_eq(u, f)) {
            Some(i) => i,
            None => {
                uniq.push(f);
                uniq.len() - 1
            }
        };
        index.push(i);
    }
    (index, uniq)
}

/// A SegNet batch's distinct feature sets and how its planes are packed over them.
fn pack_jobs(jobs: &[Queued<SegJob>]) -> (Vec<&Arc<Features>>, SegPacking) {
    let (set_of_job, uniq) = pack_features(jobs.iter().map(|q| &q.job.input.features));
    let described: Vec<JobPlanes<'_>> = jobs
        .iter()
        .zip(&set_of_job)
        .map(|(q, &set)| JobPlanes {
            set,
            shifts: &q.job.input.shifts[..],
            refine: q.job.input.refine,
            pad_left: q.job.input.features.pad_left as i64,
        })
        .collect();
    (uniq, SegPacking::new(&described))
}

/// One job of a SegNet batch as [`SegPacking`] sees it.
struct JobPlanes<'a> {
    /// The index of its feature set among the batch's distinct ones.
    set: usize,
    shifts: &'a [i64],
    /// Whether it wants SegRefine.
    refine: bool,
    /// Its pair's left padding, px.
    pad_left: i64,
}

/// How one SegNet batch is packed (pure index arithmetic, unit-tested below).
#[derive(Debug, Clone, PartialEq, Eq)]
struct SegPacking {
    /// Per plane of the SegNet run: the distinct feature set it reads, its feature shift and its
    /// pair's left padding.
    plane_request: Vec<i64>,
    plane_shift: Vec<i64>,
    plane_pad_left: Vec<i64>,
    /// Per job: its first plane in the run and its plane count.
    spans: Vec<(usize, usize)>,
    /// The SegRefine run over the jobs that want binary confidences: the feature sets it reads
    /// (indices into the SegNet run's), per plane the index into that list, and per job its first
    /// plane in the refine run (None: the job wants logits).
    refine_sets: Vec<usize>,
    refine_request: Vec<i64>,
    refine_start: Vec<Option<usize>>,
}

impl SegPacking {
    fn new(jobs: &[JobPlanes<'_>]) -> SegPacking {
        let mut p = SegPacking {
            plane_request: Vec::new(),
            plane_shift: Vec::new(),
            plane_pad_left: Vec::new(),
            spans: Vec::new(),
            refine_sets: Vec::new(),
            refine_request: Vec::new(),
            refine_start: Vec::new(),
        };
        for &JobPlanes {
            set,
            shifts,
            refine,
            pad_left,
        } in jobs
        {
            p.spans.push((p.plane_shift.len(), shifts.len()));
            p.plane_request
                .extend(std::iter::repeat_n(set as i64, shifts.len()));
            p.plane_shift.extend_from_slice(shifts);
            p.plane_pad_left
                .extend(std::iter::repeat_n(pad_left, shifts.len()));
            if refine {
                let k = match p.refine_sets.iter().position(|&s| s == set) {
                    Some(k) => k,
                    None => {
                        p.refine_sets.push(set);
                        p.refine_sets.len() - 1
                    }
                };
                p.refine_start.push(Some(p.refine_request.len()));
                p.refine_request
                    .extend(std::iter::repeat_n(k as i64, shifts.len()));
            } else {
                p.refine_start.push(None);
            }
        }
        p
    }
}

impl SegRunner {
    fn run_graph(
        &mut self,
        graph: usize,
        jobs: &[Queued<SegJob>],
    ) -> Result<Vec<PlaneOutput>, StageError> {
        if self.io.is_some() {
            return self.run_graph_device(graph, jobs);
        }
        let f0 = &jobs[0].job.input.features;
        let (c, h, w, hh, ww) = (f0.channels, f0.h, f0.w, f0.height, f0.width);
        let (uniq, pack) = pack_jobs(jobs);
        let r = uniq.len();
        let lf = concat(&uniq, |f| f.left.data());
        let rf = concat(&uniq, |f| f.right.data());
        let p = pack.plane_request.len();
        // The per-pair tensors (matching cost), packed like the features.
        let pair: Vec<(&str, usize, Cow<'_, [f32]>)> = f0
            .pair
            .iter()
            .enumerate()
            .map(|(k, t0)| {
                (
                    t0.name.as_str(),
                    t0.channels,
                    concat(&uniq, |f| f.pair[k].data.data()),
                )
            })
            .collect();
        let logits: Vec<f32> = {
            let mut inputs = ort::inputs![
                "left_features" => TensorRef::from_array_view(([r, c, h, w], &lf[..])).map_err(ort_error)?,
                "right_features" => TensorRef::from_array_view(([r, c, h, w], &rf[..])).map_err(ort_error)?,
                "plane_request" => TensorRef::from_array_view(([p], &pack.plane_request[..])).map_err(ort_error)?,
                "plane_shift" => TensorRef::from_array_view(([p], &pack.plane_shift[..])).map_err(ort_error)?,
            ];
            if self.pad_input[graph] {
                inputs.push((
                    "plane_pad_left".into(),
                    TensorRef::from_array_view(([p], &pack.plane_pad_left[..]))
                        .map_err(ort_error)?
                        .into(),
                ));
            }
            for (name, pc, data) in &pair {
                inputs.push((
                    name.to_string().into(),
                    TensorRef::from_array_view(([r, *pc, h, w], &data[..]))
                        .map_err(ort_error)?
                        .into(),
                ));
            }
            let outputs = self.segnet[graph]
                .run_with_options(inputs, &self.run_options)
                .map_err(ort_error)?;
            let (_, data) = outputs["logits"]
                .try_extract_tensor::<f32>()
                .map_err(ort_error)?;
            if data.len() != p * h * w {
                return Err(StageError::Runtime(format!(
                    "segnet logits have {} values, expected {}",
                    data.len(),
                    p * h * w
                )));
            }
            data.to_vec()
        };
        let planes_of = |(start, n): (usize, usize)| &logits[start * h * w..(start + n) * h * w];
        // SegRefine for the jobs that want binary confidences, packed by `pack`.
        let mut refined: Option<Vec<f32>> = None;
        if !pack.refine_sets.is_empty() {
            let Some(session) = self.segrefine[graph].as_mut() else {
                return Err(StageError::Runtime(
                    "this trunk has no SegRefine graph".into(),
                ));
            };
            let mut guide = Vec::new();
            let mut g = 0;
            for &set in &pack.refine_sets {
                let Some((gc, data)) = &uniq[set].guide else {
                    return Err(StageError::Runtime(
                        "features of this trunk carry no guide for SegRefine".into(),
                    ));
                };
                g = *gc;
                guide.extend_from_slice(data.data());
            }
            let mut sel_logits = Vec::with_capacity(pack.refine_request.len() * h * w);
            for (span, start) in pack.spans.iter().zip(&pack.refine_start) {
                if start.is_some() {
                    sel_logits.extend_from_slice(planes_of(*span));
                }
            }
            let pr = pack.refine_request.len();
            let outputs = session
                .run_with_options(ort::inputs![
                    "logits" => TensorRef::from_array_view(([pr, 1, h, w], &sel_logits[..])).map_err(ort_error)?,
                    "left_guide" => TensorRef::from_array_view(([pack.refine_sets.len(), g, hh, ww], &guide[..])).map_err(ort_error)?,
                    "plane_request" => TensorRef::from_array_view(([pr], &pack.refine_request[..])).map_err(ort_error)?,
                ], &self.run_options)
                .map_err(ort_error)?;
            refined = Some(confidence(&outputs["confidence"], pr * hh * ww)?);
        }
        Ok(answers(&pack, refined.as_deref(), hh * ww, |start, n| {
            Planes {
                host: planes_of((start, n)).to_vec(),
                device: Vec::new(),
            }
        }))
    }

    /// The device-resident run: features, matching cost and guide read where FeatNet left them
    /// (rows of several FeatNet runs assembled on the device), the logits kept there for SegRefine
    /// and the continuous head; only the refined confidences come back to the host.
    fn run_graph_device(
        &mut self,
        graph: usize,
        jobs: &[Queued<SegJob>],
    ) -> Result<Vec<PlaneOutput>, StageError> {
        let io = self.io.as_mut().expect("checked by run_graph");
        let f0 = &jobs[0].job.input.features;
        let (hh, ww) = (f0.height, f0.width);
        let (uniq, pack) = pack_jobs(jobs);
        let lf = io.gather(
            &uniq.iter().map(|f| f.left.rows()).collect::<Vec<_>>(),
            None,
        )?;
        let rf = io.gather(
            &uniq.iter().map(|f| f.right.rows()).collect::<Vec<_>>(),
            None,
        )?;
        let mut pair = Vec::new();
        for k in 0..f0.pair.len() {
            let rows: Vec<Rows> = uniq.iter().map(|f| f.pair[k].data.rows()).collect();
            pair.push((f0.pair[k].name.as_str(), io.gather(&rows, None)?));
        }
        let p = pack.plane_request.len();
        let request = Tensor::from_array(([p], pack.plane_request.clone()))
            .map_err(ort_error)?
            .into_dyn();
        let shift = Tensor::from_array(([p], pack.plane_shift.clone()))
            .map_err(ort_error)?
            .into_dyn();
        // only for a SegNet that takes it
        let pad = if self.pad_input[graph] {
            let t = Tensor::from_array(([p], pack.plane_pad_left.clone())).map_err(ort_error)?;
            Some(t.into_dyn())
        } else {
            None
        };
        let mut inputs: Vec<(&str, &DynValue)> = vec![
            ("left_features", &lf),
            ("right_features", &rf),
            ("plane_request", &request),
            ("plane_shift", &shift),
        ];
        if let Some(pad) = &pad {
            inputs.push(("plane_pad_left", pad));
        }
        for (name, v) in &pair {
            inputs.push((name, v));
        }
        let logits = io
            .run(&mut self.segnet[graph], &inputs, &[Out::Device("logits")])?
            .remove(0);
        let logits = Arc::new(logits);
        let mut refined: Option<Vec<f32>> = None;
        if !pack.refine_sets.is_empty() {
            let Some(session) = self.segrefine[graph].as_mut() else {
                return Err(StageError::Runtime(
                    "this trunk has no SegRefine graph".into(),
                ));
            };
            let selected: Vec<Rows> = pack
                .spans
                .iter()
                .zip(&pack.refine_start)
                .filter(|(_, start)| start.is_some())
                .map(|(&(start, n), _)| Rows {
                    value: logits.clone(),
                    start,
                    n,
                })
                .collect();
            let sel = io.gather(&selected, None)?;
            let mut guides = Vec::new();
            for &set in &pack.refine_sets {
                let Some((_, g)) = &uniq[set].guide else {
                    return Err(StageError::Runtime(
                        "features of this trunk carry no guide for SegRefine".into(),
                    ));
                };
                guides.push(g.rows());
            }
            let guide = io.gather(&guides, None)?;
            let pr = pack.refine_request.len();
            let request = Tensor::from_array(([pr], pack.refine_request.clone()))
                .map_err(ort_error)?
                .into_dyn();
            let conf = io
                .run(
                    session,
                    &[
                        ("logits", &sel),
                        ("left_guide", &guide),
                        ("plane_request", &request),
                    ],
                    &[Out::Host("confidence")],
                )?
                .remove(0);
            refined = Some(confidence(&conf, pr * hh * ww)?);
        }
        Ok(answers(&pack, refined.as_deref(), hh * ww, |start, n| {
            Planes {
                host: Vec::new(),
                device: vec![Rows {
                    value: logits.clone(),
                    start,
                    n,
                }],
            }
        }))
    }
}

/// SegRefine's confidence output (host memory), checked to hold `len` values.
fn confidence(value: &DynValue, len: usize) -> Result<Vec<f32>, StageError> {
    let (_, conf) = value.try_extract_tensor::<f32>().map_err(ort_error)?;
    if conf.len() != len {
        return Err(StageError::Runtime(
            "segrefine confidence has an unexpected size".into(),
        ));
    }
    Ok(conf.to_vec())
}

/// Each job's answer from a SegNet (+ SegRefine) run packed by `pack`: its refined confidences
/// (`plane` values a plane), or the logits of its planes `start..start + n` as `logits` gives them.
fn answers(
    pack: &SegPacking,
    refined: Option<&[f32]>,
    plane: usize,
    logits: impl Fn(usize, usize) -> Planes,
) -> Vec<PlaneOutput> {
    pack.spans
        .iter()
        .zip(&pack.refine_start)
        .map(|(&(start, n), refine)| match (refine, refined) {
            (Some(r0), Some(conf)) => {
                PlaneOutput::Confidence(conf[r0 * plane..(r0 + n) * plane].to_vec())
            }
            _ => PlaneOutput::Logits(logits(start, n)),
        })
        .collect()
}

impl Runner for SegRunner {
    type Job = SegJob;
    fn run(&mut self, batch: Vec<Queued<SegJob>>, started: Instant) -> usize {
        let graph = batch[0].job.input.graph;
        let cost: usize = batch.iter().map(|q| q.job.input.shifts.len()).sum();
        let out = self.run_graph(graph, &batch);
        finish(batch, out, started, cost);
        cost
    }
}

// ---------------------------------------------------------------------------------------------------
// RegNet (continuous head)

/// Continuous head outputs, `[H, W]` each at padded size.
#[derive(Debug)]
pub struct ContinuousOutput {
    pub disparity: Vec<f32>,
    pub confidence_min: Vec<f32>,
    pub confidence_max: Vec<f32>,
}

pub struct RegInput {
    /// `[N, h, w]` logits of the uniform planes d_min, d_min + step, ...
    pub logits: Planes,
    /// Run the head's paper graph (raw curve + DispRefine) instead of the monotone AUC.
    pub paper: bool,
    pub planes: usize,
    pub d_min: f32,
    /// Plane spacing, px (the trained plane step or a multiple of it).
    pub d_step: f32,
    pub features: Arc<Features>,
    pub left_image: Arc<[f32]>,
}

impl JobInput for RegInput {
    type Output = ContinuousOutput;
    // d_min and d_step are per-request graph inputs, so they need not match within a batch.
    type Key = (bool, usize, usize, usize);
    fn key(&self) -> Self::Key {
        (
            self.paper,
            self.planes,
            self.features.height,
            self.features.width,
        )
    }
    fn cost(&self) -> usize {
        1
    }
}

pub type RegJob = StageJob<RegInput>;

pub struct RegRunner {
    /// Device-resident hand-off (declared first: dropped before the sessions).
    pub io: Option<DeviceIo>,
    pub session: Session,
    /// The head's paper graph (`cdf=paper`), when the bundle has one; same inputs and outputs.
    pub paper: Option<Session>,
    /// RegNet3D graphs also take the left features.
    pub wants_features: bool,
    /// Graphs with a `d_step` input accept plane spacings other than the trained one.
    pub takes_step: bool,
    /// Every run's options (`--cpu-arena shrink`: the CPU arena shrunk at its end).
    pub run_options: RunOptions,
}

impl RegRunner {
    fn run_batch(&mut self, jobs: &[Queued<RegJob>]) -> Result<Vec<ContinuousOutput>, StageError> {
        if self.io.is_some() {
            return self.run_batch_device(jobs);
        }
        let j0 = &jobs[0].job.input;
        let f0 = &j0.features;
        let (n, c, h, w, hh, ww) = (j0.planes, f0.channels, f0.h, f0.w, f0.height, f0.width);
        let r = jobs.len();
        let mut logits = Vec::with_capacity(r * n * h * w);
        let mut image = Vec::with_capacity(r * 3 * hh * ww);
        let mut d_min = Vec::with_capacity(r);
        let mut d_step = Vec::with_capacity(r);
        let mut feats = Vec::new();
        for q in jobs {
            logits.extend_from_slice(q.job.input.logits.host()?);
            image.extend_from_slice(&q.job.input.left_image);
            d_min.push(q.job.input.d_min);
            d_step.push(q.job.input.d_step);
            if self.wants_features {
                feats.extend_from_slice(q.job.input.features.left.data());
            }
        }
        let mut inputs = ort::inputs![
            "logits" => TensorRef::from_array_view(([r, n, h, w], &logits[..])).map_err(ort_error)?,
            "left_image" => TensorRef::from_array_view(([r, 3, hh, ww], &image[..])).map_err(ort_error)?,
            "d_min" => TensorRef::from_array_view(([r], &d_min[..])).map_err(ort_error)?,
        ];
        if self.takes_step {
            inputs.push((
                "d_step".into(),
                TensorRef::from_array_view(([r], &d_step[..]))
                    .map_err(ort_error)?
                    .into(),
            ));
        }
        if self.wants_features {
            inputs.push((
                "left_features".into(),
                TensorRef::from_array_view(([r, c, h, w], &feats[..]))
                    .map_err(ort_error)?
                    .into(),
            ));
        }
        let session = head_session(&mut self.session, self.paper.as_mut(), j0.paper)?;
        let outputs = session
            .run_with_options(inputs, &self.run_options)
            .map_err(ort_error)?;
        split_continuous(
            CONTINUOUS_OUTPUTS.map(|name| (name, &outputs[name])),
            r,
            hh * ww,
        )
    }

    /// The device-resident run: the logits and features read where SegNet and FeatNet left them,
    /// the left image uploaded from page-locked memory, the maps back to the host.
    fn run_batch_device(
        &mut self,
        jobs: &[Queued<RegJob>],
    ) -> Result<Vec<ContinuousOutput>, StageError> {
        let io = self.io.as_mut().expect("checked by run_batch");
        let j0 = &jobs[0].job.input;
        let f0 = &j0.features;
        let (n, h, w, hh, ww) = (j0.planes, f0.h, f0.w, f0.height, f0.width);
        let r = jobs.len();
        let mut rows = Vec::new();
        for q in jobs {
            rows.extend(q.job.input.logits.rows(h, w)?);
        }
        let logits = io.gather(&rows, Some([r, n, h, w]))?;
        let session = head_session(&mut self.session, self.paper.as_mut(), j0.paper)?;
        let plane = 3 * hh * ww;
        let image = io.upload(session, [r, 3, hh, ww], |buf| {
            for (q, dst) in jobs.iter().zip(buf.chunks_mut(plane)) {
                dst.copy_from_slice(&q.job.input.left_image);
            }
        })?;
        let d_min = Tensor::from_array((
            [r],
            jobs.iter().map(|q| q.job.input.d_min).collect::<Vec<f32>>(),
        ))
        .map_err(ort_error)?
        .into_dyn();
        let d_step = Tensor::from_array((
            [r],
            jobs.iter()
                .map(|q| q.job.input.d_step)
                .collect::<Vec<f32>>(),
        ))
        .map_err(ort_error)?
        .into_dyn();
        let feats = if self.wants_features {
            let rows: Vec<Rows> = jobs
                .iter()
                .map(|q| q.job.input.features.left.rows())
                .collect();
            Some(io.gather(&rows, None)?)
        } else {
            None
        };
        let mut inputs: Vec<(&str, &DynValue)> = vec![
            ("logits", &logits),
            ("left_image", &image),
            ("d_min", &d_min),
        ];
        if self.takes_step {
            inputs.push(("d_step", &d_step));
        }
        if let Some(f) = &feats {
            inputs.push(("left_features", f));
        }
        let outs = io.run(session, &inputs, &CONTINUOUS_OUTPUTS.map(Out::Host))?;
        let named = std::array::from_fn(|i| (CONTINUOUS_OUTPUTS[i], &outs[i]));
        split_continuous(named, r, hh * ww)
    }
}

/// The continuous head's outputs, in the order `split_continuous` takes them.
const CONTINUOUS_OUTPUTS: [&str; 3] = ["disparity", "confidence_min", "confidence_max"];

/// The continuous head's graph: its paper graph (`cdf=paper`) or the monotone one.
fn head_session<'a>(
    monotone: &'a mut Session,
    paper_graph: Option<&'a mut Session>,
    paper: bool,
) -> Result<&'a mut Session, StageError> {
    match (paper, paper_graph) {
        (false, _) => Ok(monotone),
        (true, Some(s)) => Ok(s),
        (true, None) => Err(StageError::Runtime(
            "this bundle's continuous head has no paper graph".into(),
        )),
    }
}

/// The continuous head's three host outputs (named) of `r` requests, `per` values each, per request.
fn split_continuous(
    outputs: [(&str, &DynValue); 3],
    r: usize,
    per: usize,
) -> Result<Vec<ContinuousOutput>, StageError> {
    let split = |(name, v): (&str, &DynValue)| -> Result<Vec<Vec<f32>>, StageError> {
        let (_, d) = v.try_extract_tensor::<f32>().map_err(ort_error)?;
        if d.len() != r * per {
            return Err(StageError::Runtime(format!(
                "regnet output {name} has an unexpected size"
            )));
        }
        Ok(d.chunks(per).map(|c| c.to_vec()).collect())
    };
    let disp = split(outputs[0])?;
    let cmin = split(outputs[1])?;
    let cmax = split(outputs[2])?;
    Ok(disp
        .into_iter()
        .zip(cmin)
        .zip(cmax)
        .map(
            |((disparity, confidence_min), confidence_max)| ContinuousOutput {
                disparity,
                confidence_min,
                confidence_max,
            },
        )
        .collect())
}

impl Runner for RegRunner {
    type Job = RegJob;
    fn run(&mut self, batch: Vec<Queued<RegJob>>, started: Instant) -> usize {
        let cost = batch.len();
        let out = self.run_batch(&batch);
        finish(batch, out, started, cost);
        0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `jobs` as (feature set, shifts, refine); each set's pair has 7 × its index columns of padding.
    fn packing(jobs: &[(usize, &[i64], bool)]) -> SegPacking {
        let described: Vec<JobPlanes<'_>> = jobs
            .iter()
            .map(|&(set, shifts, refine)| JobPlanes {
                set,
                shifts,
                refine,
                pad_left: 7 * set as i64,
            })
            .collect();
        SegPacking::new(&described)
    }

    #[test]
    fn one_request_packs_its_planes_in_order() {
        let p = packing(&[(0, &[4, 8, 12], true)]);
        assert_eq!(p.plane_request, vec![0, 0, 0]);
        assert_eq!(p.plane_shift, vec![4, 8, 12]);
        assert_eq!(p.spans, vec![(0, 3)]);
        assert_eq!(p.refine_sets, vec![0]);
        assert_eq!(p.refine_request, vec![0, 0, 0]);
        assert_eq!(p.refine_start, vec![Some(0)]);
    }

    #[test]
    fn planes_of_several_requests_in_one_run() {
        // three requests (feature sets 0, 1, 2), the second sending two chunks that share its set
        let p = packing(&[
            (0, &[10, 20], true),
            (1, &[5], true),
            (1, &[6, 7], true),
            (2, &[1, 2, 3], true),
        ]);
        assert_eq!(p.plane_request, vec![0, 0, 1, 1, 1, 2, 2, 2]);
        assert_eq!(p.plane_shift, vec![10, 20, 5, 6, 7, 1, 2, 3]);
        // every plane carries its own pair's left padding
        assert_eq!(p.plane_pad_left, vec![0, 0, 7, 7, 7, 14, 14, 14]);
        assert_eq!(p.spans, vec![(0, 2), (2, 1), (3, 2), (5, 3)]);
        assert_eq!(p.refine_sets, vec![0, 1, 2]);
        assert_eq!(p.refine_request, p.plane_request);
        assert_eq!(p.refine_start, vec![Some(0), Some(2), Some(3), Some(5)]);
    }

    #[test]
    fn mixed_heads_refine_only_the_binary_jobs() {
        // a shared trunk: a continuous range (logits) of set 0, then binary planes of sets 1 and 0
        let p = packing(&[(0, &[0, 1, 2, 3], false), (1, &[9], true), (0, &[4], true)]);
        assert_eq!(p.plane_request, vec![0, 0, 0, 0, 1, 0]);
        assert_eq!(p.spans, vec![(0, 4), (4, 1), (5, 1)]);
        // the refine run reads sets 1 and 0, in that order, and only the binary jobs' planes
        assert_eq!(p.refine_sets, vec![1, 0]);
        assert_eq!(p.refine_request, vec![0, 1]);
        assert_eq!(p.refine_start, vec![None, Some(0), Some(1)]);
    }

    #[test]
    fn logits_only_batches_run_no_refine() {
        let p = packing(&[(0, &[1], false), (1, &[2, 3], false)]);
        assert!(p.refine_sets.is_empty() && p.refine_request.is_empty());
        assert_eq!(p.refine_start, vec![None, None]);
        assert_eq!(p.spans, vec![(0, 1), (1, 2)]);
    }
}
