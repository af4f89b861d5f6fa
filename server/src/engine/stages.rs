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

use ort::session::Session;
use ort::value::TensorRef;
use tokio::sync::oneshot;

use crate::batch::{Job, JobTiming, Queued, Reject, Runner, StageError};

/// Normalised, padded views of one pair, `[3, H, W]` each.
#[derive(Debug, Clone)]
pub struct PairTensor {
    pub height: usize,
    pub width: usize,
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
        let (shape, data) = value.try_extract_tensor::<f32>().map_err(ort_error)?;
        if data.len() != r * per {
            return Err(StageError::Runtime(format!(
                "output {name} has shape {shape:?}, expected {r}x{per}"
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

/// A stage job: its reply channel and its deadline.
pub trait Replies {
    type Out;
    fn reply(&self) -> &Reply<Self::Out>;
    fn into_reply(self) -> Reply<Self::Out>;
    fn deadline_at(&self) -> Option<Instant>;
}

/// Answers every job of a batch with its share of the batch's outputs, or all with the batch's error.
fn finish<J: Replies>(
    batch: Vec<Queued<J>>,
    outputs: Result<Vec<J::Out>, StageError>,
    started: Instant,
    cost: usize,
) {
    match outputs {
        Ok(outs) => {
            for (q, o) in batch.into_iter().zip(outs) {
                let t = timing(&q.enqueued, started, cost);
                answer(q.job.into_reply(), Ok(o), t);
            }
        }
        Err(e) => {
            for q in batch {
                let t = timing(&q.enqueued, started, cost);
                answer(q.job.into_reply(), Err(e.clone()), t);
            }
        }
    }
}

/// The queue-facing half of every stage job (key, cost, abandoned, deadline, reject).
macro_rules! stage_job {
    ($job:ty, $out:ty, $key:ty, |$s:ident| $key_expr:expr, |$c:ident| $cost_expr:expr) => {
        impl Replies for $job {
            type Out = $out;
            fn reply(&self) -> &Reply<$out> {
                &self.reply
            }
            fn into_reply(self) -> Reply<$out> {
                self.reply
            }
            fn deadline_at(&self) -> Option<Instant> {
                self.deadline
            }
        }
        impl Job for $job {
            type Key = $key;
            fn key(&self) -> Self::Key {
                let $s = self;
                $key_expr
            }
            fn cost(&self) -> usize {
                let $c = self;
                $cost_expr
            }
            fn abandoned(&self) -> bool {
                self.reply().is_closed()
            }
            fn deadline(&self) -> Option<Instant> {
                self.deadline_at()
            }
        }
        impl Reject for $job {
            fn reject(self, err: StageError) {
                answer(self.into_reply(), Err(err), JobTiming::default());
            }
        }
    };
}

// ---------------------------------------------------------------------------------------------------
// FeatNet

pub struct FeatJob {
    pub graph: usize,
    pub pair: PairTensor,
    pub deadline: Option<Instant>,
    pub reply: Reply<Arc<Features>>,
}

stage_job!(
    FeatJob,
    Arc<Features>,
    (usize, usize, usize),
    |j| (j.graph, j.pair.height, j.pair.width),
    |_j| 1
);

pub struct FeatRunner {
    pub sessions: Vec<Session>,
    pub stride: usize,
    pub channels: usize,
    pub guide_channels: Vec<Option<usize>>,
    /// Per graph: the per-pair graph run right after it (the matching cost), and its outputs that
    /// SegNet takes, with their channel counts.
    pub pair_sessions: Vec<Option<Session>>,
    pub pair_outputs: Vec<Vec<(String, usize)>>,
}

impl FeatRunner {
    fn run_graph(
        &mut self,
        graph: usize,
        jobs: &[Queued<FeatJob>],
    ) -> Result<Vec<Features>, StageError> {
        let (hh, ww) = (jobs[0].job.pair.height, jobs[0].job.pair.width);
        let r = jobs.len();
        let plane = 3 * hh * ww;
        let mut left = Vec::with_capacity(r * plane);
        let mut right = Vec::with_capacity(r * plane);
        for q in jobs {
            left.extend_from_slice(&q.job.pair.left);
            right.extend_from_slice(&q.job.pair.right);
        }
        let (h, w) = (hh / self.stride, ww / self.stride);
        let c = self.channels;
        let guide_c = self.guide_channels[graph];
        let session = &mut self.sessions[graph];
        let mut outputs = session
            .run(ort::inputs![
                "left" => TensorRef::from_array_view(([r, 3, hh, ww], &left[..])).map_err(ort_error)?,
                "right" => TensorRef::from_array_view(([r, 3, hh, ww], &right[..])).map_err(ort_error)?,
            ])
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
                .run(ort::inputs![
                    "left_features" => TensorRef::from_array_view(([r, c, h, w], lf)).map_err(ort_error)?,
                    "right_features" => TensorRef::from_array_view(([r, c, h, w], rf)).map_err(ort_error)?,
                ])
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
        let lf = Slab::split(&mut outputs, "left_features", r, c * h * w)?;
        let rf = Slab::split(&mut outputs, "right_features", r, c * h * w)?;
        let guides: Vec<Option<(usize, Slab)>> = match guide_c {
            Some(g) => Slab::split(&mut outputs, "left_guide", r, g * hh * ww)?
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
            .map(|(((left, right), guide), pair)| Features {
                channels: c,
                h,
                w,
                height: hh,
                width: ww,
                left,
                right,
                guide,
                pair,
            })
            .collect())
    }
}

impl Runner for FeatRunner {
    type Job = FeatJob;
    fn run(&mut self, batch: Vec<Queued<FeatJob>>, started: Instant) -> usize {
        let graph = batch[0].job.graph;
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
    Logits(Vec<f32>),
}

pub struct SegJob {
    pub graph: usize,
    pub features: Arc<Features>,
    pub shifts: Vec<i64>,
    pub refine: bool,
    pub deadline: Option<Instant>,
    pub reply: Reply<PlaneOutput>,
}

stage_job!(
    SegJob,
    PlaneOutput,
    (usize, usize, usize),
    |j| (j.graph, j.features.h, j.features.w),
    |j| j.shifts.len()
);

pub struct SegRunner {
    pub segnet: Vec<Session>,
    /// SegRefine session for graphs whose trunk feeds the binary head.
    pub segrefine: Vec<Option<Session>>,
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

impl SegRunner {
    fn run_graph(
        &mut self,
        graph: usize,
        jobs: &[Queued<SegJob>],
    ) -> Result<Vec<PlaneOutput>, StageError> {
        let f0 = &jobs[0].job.features;
        let (c, h, w, hh, ww) = (f0.channels, f0.h, f0.w, f0.height, f0.width);
        let (req_of_job, uniq) = pack_features(jobs.iter().map(|q| &q.job.features));
        let r = uniq.len();
        let lf = concat(&uniq, |f| f.left.data());
        let rf = concat(&uniq, |f| f.right.data());
        let mut plane_request = Vec::new();
        let mut plane_shift = Vec::new();
        for (q, &ri) in jobs.iter().zip(&req_of_job) {
            for &s in &q.job.shifts {
                plane_request.push(ri as i64);
                plane_shift.push(s);
            }
        }
        let p = plane_request.len();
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
                "plane_request" => TensorRef::from_array_view(([p], &plane_request[..])).map_err(ort_error)?,
                "plane_shift" => TensorRef::from_array_view(([p], &plane_shift[..])).map_err(ort_error)?,
            ];
            for (name, pc, data) in &pair {
                inputs.push((
                    name.to_string().into(),
                    TensorRef::from_array_view(([r, *pc, h, w], &data[..]))
                        .map_err(ort_error)?
                        .into(),
                ));
            }
            let outputs = self.segnet[graph].run(inputs).map_err(ort_error)?;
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
        // Refinement for the jobs that want binary confidences, packed the same way.
        let refine_jobs: Vec<usize> = (0..jobs.len()).filter(|&i| jobs[i].job.refine).collect();
        let mut refined: Vec<Option<Vec<f32>>> = vec![None; jobs.len()];
        if !refine_jobs.is_empty() {
            let Some(session) = self.segrefine[graph].as_mut() else {
                return Err(StageError::Runtime(
                    "this trunk has no SegRefine graph".into(),
                ));
            };
            let (req_of_refine, uniq_r) =
                pack_features(refine_jobs.iter().map(|&i| &jobs[i].job.features));
            let mut guide = Vec::new();
            let mut g = 0;
            for f in &uniq_r {
                let Some((gc, data)) = &f.guide else {
                    return Err(StageError::Runtime(
                        "features of this trunk carry no guide for SegRefine".into(),
                    ));
                };
                g = *gc;
                guide.extend_from_slice(data.data());
            }
            let mut sel_logits = Vec::new();
            let mut sel_req = Vec::new();
            let mut offsets = Vec::new();
            let mut offset = 0usize;
            let mut plane_start = 0usize;
            let starts: Vec<usize> = jobs
                .iter()
                .map(|q| {
                    let s = plane_start;
                    plane_start += q.job.shifts.len();
                    s
                })
                .collect();
            for (k, &i) in refine_jobs.iter().enumerate() {
                let n = jobs[i].job.shifts.len();
                sel_logits.extend_from_slice(&logits[starts[i] * h * w..(starts[i] + n) * h * w]);
                sel_req.extend(std::iter::repeat_n(req_of_refine[k] as i64, n));
                offsets.push(offset);
                offset += n;
            }
            let pr = sel_req.len();
            let outputs = session
                .run(ort::inputs![
                    "logits" => TensorRef::from_array_view(([pr, 1, h, w], &sel_logits[..])).map_err(ort_error)?,
                    "left_guide" => TensorRef::from_array_view(([uniq_r.len(), g, hh, ww], &guide[..])).map_err(ort_error)?,
                    "plane_request" => TensorRef::from_array_view(([pr], &sel_req[..])).map_err(ort_error)?,
                ])
                .map_err(ort_error)?;
            let (_, conf) = outputs["confidence"]
                .try_extract_tensor::<f32>()
                .map_err(ort_error)?;
            if conf.len() != pr * hh * ww {
                return Err(StageError::Runtime(
                    "segrefine confidence has an unexpected size".into(),
                ));
            }
            for (k, &i) in refine_jobs.iter().enumerate() {
                let n = jobs[i].job.shifts.len();
                refined[i] = Some(conf[offsets[k] * hh * ww..(offsets[k] + n) * hh * ww].to_vec());
            }
        }
        let mut out = Vec::with_capacity(jobs.len());
        let mut start = 0usize;
        for (q, r) in jobs.iter().zip(refined) {
            let n = q.job.shifts.len();
            out.push(match r {
                Some(conf) => PlaneOutput::Confidence(conf),
                None => PlaneOutput::Logits(logits[start * h * w..(start + n) * h * w].to_vec()),
            });
            start += n;
        }
        Ok(out)
    }
}

impl Runner for SegRunner {
    type Job = SegJob;
    fn run(&mut self, batch: Vec<Queued<SegJob>>, started: Instant) -> usize {
        let graph = batch[0].job.graph;
        let cost: usize = batch.iter().map(|q| q.job.shifts.len()).sum();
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

pub struct RegJob {
    /// `[N, h, w]` logits of the uniform planes d_min, d_min + step, ...
    pub logits: Vec<f32>,
    /// Run the head's paper graph (raw curve + DispRefine) instead of the monotone AUC.
    pub paper: bool,
    pub planes: usize,
    pub d_min: f32,
    /// Plane spacing, px (the trained plane step or a multiple of it).
    pub d_step: f32,
    pub features: Arc<Features>,
    pub left_image: Arc<[f32]>,
    pub deadline: Option<Instant>,
    pub reply: Reply<ContinuousOutput>,
}

// d_min and d_step are per-request graph inputs, so they need not match within a batch.
stage_job!(
    RegJob,
    ContinuousOutput,
    (bool, usize, usize, usize),
    |j| (j.paper, j.planes, j.features.height, j.features.width),
    |_j| 1
);

pub struct RegRunner {
    pub session: Session,
    /// The head's paper graph (`cdf=paper`), when the bundle has one; same inputs and outputs.
    pub paper: Option<Session>,
    /// RegNet3D graphs also take the left features.
    pub wants_features: bool,
    /// Graphs with a `d_step` input accept plane spacings other than the trained one.
    pub takes_step: bool,
}

impl RegRunner {
    fn run_batch(&mut self, jobs: &[Queued<RegJob>]) -> Result<Vec<ContinuousOutput>, StageError> {
        let j0 = &jobs[0].job;
        let f0 = &j0.features;
        let (n, c, h, w, hh, ww) = (j0.planes, f0.channels, f0.h, f0.w, f0.height, f0.width);
        let r = jobs.len();
        let mut logits = Vec::with_capacity(r * n * h * w);
        let mut image = Vec::with_capacity(r * 3 * hh * ww);
        let mut d_min = Vec::with_capacity(r);
        let mut d_step = Vec::with_capacity(r);
        let mut feats = Vec::new();
        for q in jobs {
            logits.extend_from_slice(&q.job.logits);
            image.extend_from_slice(&q.job.left_image);
            d_min.push(q.job.d_min);
            d_step.push(q.job.d_step);
            if self.wants_features {
                feats.extend_from_slice(q.job.features.left.data());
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
        let session = match (j0.paper, self.paper.as_mut()) {
            (false, _) => &mut self.session,
            (true, Some(s)) => s,
            (true, None) => {
                return Err(StageError::Runtime(
                    "this bundle's continuous head has no paper graph".into(),
                ))
            }
        };
        let outputs = session.run(inputs).map_err(ort_error)?;
        let per = hh * ww;
        let split = |name: &str| -> Result<Vec<Vec<f32>>, StageError> {
            let (_, d) = outputs[name]
                .try_extract_tensor::<f32>()
                .map_err(ort_error)?;
            if d.len() != r * per {
                return Err(StageError::Runtime(format!(
                    "regnet output {name} has an unexpected size"
                )));
            }
            Ok(d.chunks(per).map(|c| c.to_vec()).collect())
        };
        let disp = split("disparity")?;
        let cmin = split("confidence_min")?;
        let cmax = split("confidence_max")?;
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
