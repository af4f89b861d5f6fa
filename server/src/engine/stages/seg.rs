//! SegNet's (+ SegRefine's) runner: the planes of any requests of one feature size packed into one
//! run, and the confidences split back per request.

use super::*;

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
    pub(super) fn rows(&self, h: usize, w: usize) -> Result<Vec<Rows>, StageError> {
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
    /// SegRefine for graphs whose trunk feeds the binary head.
    pub segrefine: Vec<Option<Refiner>>,
    /// Per SegNet graph: the kernel that builds its canvas, where its session is the trunk's canvas
    /// graph (host stage hand-off only).
    pub canvas: Vec<Option<crate::engine::canvas::CanvasKernel>>,
    /// Threads the server's own kernels spread over.
    pub kernel_threads: usize,
    /// Per SegNet graph: whether it takes `plane_pad_left` (its trunk has a `left_border`).
    pub pad_input: Vec<bool>,
    /// Every run's options (`--cpu-arena shrink`: the CPU arena shrunk at its end).
    pub run_options: RunOptions,
}

/// Who computes SegRefine: the bundle's graph, or the server's kernel (host stage hand-off only).
pub enum Refiner {
    Graph(Session),
    Kernel(crate::engine::refine::RefineKernel),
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
        // with a canvas kernel the server builds SegNet's input and the session is the canvas graph
        let canvas = match &self.canvas[graph] {
            Some(kernel) => {
                let [(_, _, cost)] = &pair[..] else {
                    return Err(StageError::Runtime(
                        "a SegNet canvas kernel reads one per-pair tensor, the matching cost"
                            .into(),
                    ));
                };
                let values = kernel
                    .compute(
                        &lf,
                        &rf,
                        cost,
                        [r, h, w],
                        &pack.plane_request,
                        &pack.plane_shift,
                        self.kernel_threads,
                    )
                    .map_err(StageError::Runtime)?;
                Some(([p, kernel.channels(), h, w + kernel.max_shift], values))
            }
            None => None,
        };
        let logits: Vec<f32> = {
            let mut inputs = match &canvas {
                Some((shape, values)) => {
                    let mut inputs = ort::inputs![
                        "canvas" => TensorRef::from_array_view((*shape, &values[..])).map_err(ort_error)?,
                    ];
                    // a canvas graph takes the shifts with a left border (checked at load)
                    if self.pad_input[graph] {
                        inputs.push((
                            "plane_shift".into(),
                            TensorRef::from_array_view(([p], &pack.plane_shift[..]))
                                .map_err(ort_error)?
                                .into(),
                        ));
                    }
                    inputs
                }
                None => {
                    let mut inputs = ort::inputs![
                        "left_features" => TensorRef::from_array_view(([r, c, h, w], &lf[..])).map_err(ort_error)?,
                        "right_features" => TensorRef::from_array_view(([r, c, h, w], &rf[..])).map_err(ort_error)?,
                        "plane_request" => TensorRef::from_array_view(([p], &pack.plane_request[..])).map_err(ort_error)?,
                        "plane_shift" => TensorRef::from_array_view(([p], &pack.plane_shift[..])).map_err(ort_error)?,
                    ];
                    for (name, pc, data) in &pair {
                        inputs.push((
                            name.to_string().into(),
                            TensorRef::from_array_view(([r, *pc, h, w], &data[..]))
                                .map_err(ort_error)?
                                .into(),
                        ));
                    }
                    inputs
                }
            };
            if self.pad_input[graph] {
                inputs.push((
                    "plane_pad_left".into(),
                    TensorRef::from_array_view(([p], &pack.plane_pad_left[..]))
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
            let Some(refiner) = self.segrefine[graph].as_mut() else {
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
            refined = Some(match refiner {
                Refiner::Kernel(kernel) => kernel
                    .compute(
                        &sel_logits,
                        (h, w),
                        &guide,
                        (hh, ww),
                        &pack.refine_request,
                        self.kernel_threads,
                    )
                    .map_err(StageError::Runtime)?,
                Refiner::Graph(session) => {
                    let outputs = session
                        .run_with_options(ort::inputs![
                            "logits" => TensorRef::from_array_view(([pr, 1, h, w], &sel_logits[..])).map_err(ort_error)?,
                            "left_guide" => TensorRef::from_array_view(([pack.refine_sets.len(), g, hh, ww], &guide[..])).map_err(ort_error)?,
                            "plane_request" => TensorRef::from_array_view(([pr], &pack.refine_request[..])).map_err(ort_error)?,
                        ], &self.run_options)
                        .map_err(ort_error)?;
                    confidence(&outputs["confidence"], pr * hh * ww)?
                }
            });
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
            let Some(Refiner::Graph(session)) = self.segrefine[graph].as_mut() else {
                return Err(StageError::Runtime(
                    "this trunk has no SegRefine graph (a device-resident run has no kernel)"
                        .into(),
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
