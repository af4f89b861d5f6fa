//! FeatNet's runner: R pairs of one padded size in one run, split back into each pair's features
//! (and left guide).

use super::*;
use crate::engine::cost::CosineCost;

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
    /// Per graph: the server's matching-cost kernel, where it replaces the pair graph (host
    /// hand-off only; its one output is `pair_outputs`' one), and the threads it spreads over.
    pub pair_kernels: Vec<Option<CosineCost>>,
    pub kernel_threads: usize,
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
        if let Some(kernel) = &self.pair_kernels[graph] {
            let feature = |name: &str| {
                outputs[name]
                    .try_extract_tensor::<f32>()
                    .map(|(_, v)| v)
                    .map_err(ort_error)
            };
            let (lf, rf) = (feature("left_features")?, feature("right_features")?);
            if lf.len() != r * c * h * w || rf.len() != lf.len() {
                return Err(StageError::Runtime(format!(
                    "featnet gave {} and {} feature values, the matching cost expects {r}x{c}x{h}x{w}",
                    lf.len(),
                    rf.len()
                )));
            }
            let cost = kernel.compute(lf, rf, [r, c, h, w], self.kernel_threads);
            let (name, pc) = &self.pair_outputs[graph][0];
            let value = Tensor::from_array(([r, *pc, h, w], cost))
                .map_err(ort_error)?
                .into_dyn();
            for (slot, data) in pairs
                .iter_mut()
                .zip(Slab::split_value(value, name, r, pc * h * w)?)
            {
                slot.push(PairInput {
                    name: name.clone(),
                    channels: *pc,
                    data,
                });
            }
        } else if let Some(pair_session) = self.pair_sessions[graph].as_mut() {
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
