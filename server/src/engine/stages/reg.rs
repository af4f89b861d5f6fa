//! RegNet's runner: the continuous head per request (requests with the same plane count and size
//! batch).

use super::*;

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
