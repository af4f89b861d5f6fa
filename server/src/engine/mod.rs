//! The engine: a loaded bundle, its ONNX Runtime sessions and the three batched stages. It knows
//! tensors, graphs and sessions, never HTTP or gRPC.

pub mod bundle;
pub mod canvas;
pub mod cost;
pub mod peak;
pub mod profiles;
pub mod refine;
pub mod resident;
pub mod runtime;
pub mod stages;
mod start;

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use thiserror::Error;
use tokio::sync::oneshot;

pub use bundle::Bundle;
pub use runtime::{ExecutionProvider, InferencePrecision};
pub use stages::{ContinuousOutput, Features, PairTensor, PlaneOutput, Planes};

use crate::batch::{Admitted, JobTiming, Policy, Stage, StageError};
use crate::metrics::Metrics;
use bi3d_api::request::Cdf;
use stages::{
    FeatInput, FeatJob, FeatRunner, Refiner, RegInput, RegJob, RegRunner, SegInput, SegJob,
    SegRunner,
};

#[derive(Debug, Error)]
pub enum EngineError {
    #[error("model bundle {0}")]
    Bundle(String),
    #[error("{0}")]
    Runtime(String),
}

/// Which head a trunk's planes feed: binary planes go through SegRefine, continuous ones return logits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Head {
    Binary,
    Continuous,
}

/// Batching knobs of the three stages.
#[derive(Debug, Clone)]
pub struct BatchConfig {
    pub featnet_max_batch: usize,
    pub segnet_max_batch: usize,
    pub regnet_max_batch: usize,
    pub max_wait: Duration,
    /// Sessions (worker threads) per stage, resolved (at least 1).
    pub sessions_per_stage: usize,
    pub queue_capacity: usize,
}

pub struct Engine {
    pub bundle: Bundle,
    pub provider: ExecutionProvider,
    pub precision: InferencePrecision,
    /// Stages hand tensors on where the provider computed them (`--stage-io device`).
    pub device_resident: bool,
    featnet: Stage<FeatJob>,
    segnet: Stage<SegJob>,
    regnet: Option<Stage<RegJob>>,
    /// The service's admitted requests, which the stages read to decide whether a batch waits for more.
    pub admitted: Admitted,
    /// graph name -> index into the featnet / segnet session lists
    featnet_index: BTreeMap<String, usize>,
    segnet_index: BTreeMap<String, usize>,
    segnet_chunk: usize,
    /// `--cpu-arena shrink`: shrinks the environment's CPU arena when the server goes idle.
    sweeper: Option<runtime::ArenaSweeper>,
    /// The environment and session options the graphs were loaded with (for [`Engine::matmul_peak`]).
    env: ort::environment::Environment,
    sessions: runtime::SessionConfig,
    /// Who computes the per-pair matching cost (`--pair-cost`, resolved).
    pub pair_cost: ComputedBy,
    /// Who computes the binary head's SegRefine (`--segrefine`, resolved).
    pub segrefine: ComputedBy,
    /// Who builds SegNet's canvas and matching cues (`--segnet-canvas`, resolved).
    pub segnet_canvas: ComputedBy,
}

/// Who computes a graph's work, resolved for the bundle (`/v1/model` `pair_cost`, `segrefine`,
/// `segnet_canvas`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ComputedBy {
    /// The server's kernel ([`cost::CosineCost`], [`refine::RefineKernel`],
    /// [`canvas::CanvasKernel`]).
    Kernel,
    /// The bundle's graph, on ONNX Runtime.
    Graph,
    /// The bundle has no such graph.
    None,
}

impl ComputedBy {
    /// The kernel where one runs, the graph where the bundle has one, else none.
    pub fn of(kernel: bool, graph: bool) -> ComputedBy {
        match (kernel, graph) {
            (true, _) => ComputedBy::Kernel,
            (false, true) => ComputedBy::Graph,
            (false, false) => ComputedBy::None,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            ComputedBy::Kernel => "kernel",
            ComputedBy::Graph => "graph",
            ComputedBy::None => "none",
        }
    }
}

/// The SegNet logits of a range's uniform planes, for the continuous head.
#[derive(Debug)]
pub struct RangeLogits {
    /// `[N, h, w]`, planes d_min, d_min + d_step, ... (on the device with `--stage-io device`)
    pub logits: Planes,
    pub planes: usize,
    pub d_min: f32,
    pub d_step: f32,
    /// Monotone curve and its AUC (default), or the paper's head graph.
    pub cdf: Cdf,
}

/// Stage timing of one request part, summed over its jobs.
#[derive(Debug, Clone, Copy, Default)]
pub struct PartTiming {
    pub wall: Duration,
    pub queue: Duration,
}

/// The time a request's planes spent waiting, not computing: the chunks are queued together, so
/// summing their waits would count a chunk's wait for its own request's earlier chunks (and could
/// exceed the part's wall time). The part's wall time less its chunks' compute is the time it
/// waited behind other work, bounded by its longest single wait (with several sessions its chunks
/// compute in parallel, and the difference says nothing).
fn planes_queue_time(wall: Duration, compute: Duration, longest_wait: Duration) -> Duration {
    wall.saturating_sub(compute).min(longest_wait)
}

impl Engine {
    fn trunk(&self, head: Head) -> Result<&bundle::TrunkSpec, StageError> {
        let m = &self.bundle.manifest;
        let h = match head {
            Head::Binary => m.heads.binary.as_ref(),
            Head::Continuous => m.heads.continuous.as_ref(),
        }
        .ok_or_else(|| StageError::Runtime(format!("the bundle has no {head:?} head")))?;
        Ok(&m.trunks[&h.trunk])
    }

    /// FeatNet for one pair on the trunk of `head`.
    pub async fn features(
        &self,
        head: Head,
        pair: PairTensor,
        deadline: Option<Instant>,
    ) -> Result<(Arc<Features>, PartTiming), StageError> {
        let t0 = Instant::now();
        let graph = self.featnet_index[&self.trunk(head)?.featnet];
        let (tx, rx) = oneshot::channel();
        self.featnet.submit(FeatJob {
            input: FeatInput { graph, pair },
            deadline,
            reply: tx,
        })?;
        let (f, t) = rx
            .await
            .map_err(|_| StageError::Runtime("the featnet worker failed".into()))??;
        Ok((
            f,
            PartTiming {
                wall: t0.elapsed(),
                queue: t.queue_wait,
            },
        ))
    }

    /// SegNet (+ SegRefine for the binary head) for the given integer feature shifts, split into
    /// chunks of at most one batch each so other requests' planes interleave.
    pub async fn planes(
        &self,
        head: Head,
        features: &Arc<Features>,
        shifts: &[i64],
        deadline: Option<Instant>,
    ) -> Result<(Planes, PartTiming), StageError> {
        let t0 = Instant::now();
        let graph = self.segnet_index[&self.trunk(head)?.segnet];
        let refine = head == Head::Binary;
        let mut waits = Vec::new();
        for chunk in shifts.chunks(self.segnet_chunk.max(1)) {
            let (tx, rx) = oneshot::channel();
            self.segnet.submit(SegJob {
                input: SegInput {
                    graph,
                    features: features.clone(),
                    shifts: chunk.to_vec(),
                    refine,
                },
                deadline,
                reply: tx,
            })?;
            waits.push(rx);
        }
        let mut out = Planes::default();
        let (mut longest_wait, mut compute) = (Duration::ZERO, Duration::ZERO);
        for rx in waits {
            let (o, t): (PlaneOutput, JobTiming) = rx
                .await
                .map_err(|_| StageError::Runtime("the segnet worker failed".into()))??;
            longest_wait = longest_wait.max(t.queue_wait);
            compute += t.compute;
            match o {
                PlaneOutput::Confidence(v) => out.host.extend_from_slice(&v),
                PlaneOutput::Logits(p) => out.extend(p),
            }
        }
        let wall = t0.elapsed();
        Ok((
            out,
            PartTiming {
                wall,
                queue: planes_queue_time(wall, compute, longest_wait),
            },
        ))
    }

    /// The continuous head over the logits of uniform planes starting at `d_min`.
    pub async fn continuous(
        &self,
        features: &Arc<Features>,
        range: RangeLogits,
        left_image: Arc<[f32]>,
        deadline: Option<Instant>,
    ) -> Result<(ContinuousOutput, PartTiming), StageError> {
        let RangeLogits {
            logits,
            planes,
            d_min,
            d_step,
            cdf,
        } = range;
        let paper = cdf == Cdf::Paper;
        if paper && !self.paper_head() {
            return Err(StageError::Runtime(
                "this bundle's continuous head has no paper graph".into(),
            ));
        }
        let t0 = Instant::now();
        let stage = self
            .regnet
            .as_ref()
            .ok_or_else(|| StageError::Runtime("the bundle has no continuous head".into()))?;
        let (tx, rx) = oneshot::channel();
        stage.submit(RegJob {
            input: RegInput {
                logits,
                paper,
                planes,
                d_min,
                d_step,
                features: features.clone(),
                left_image,
            },
            deadline,
            reply: tx,
        })?;
        let (o, t) = rx
            .await
            .map_err(|_| StageError::Runtime("the regnet worker failed".into()))??;
        Ok((
            o,
            PartTiming {
                wall: t0.elapsed(),
                queue: t.queue_wait,
            },
        ))
    }

    /// Bytes of stage tensors one request holds on the device (with `--stage-io device`) or in host
    /// memory while it is in flight, from the manifest's output shapes at `padded` size: per trunk
    /// it uses, its pair's FeatNet outputs (features, guide) and per-pair matching cost; with the
    /// continuous head, the SegNet logits of its `range_planes` (kept until the head runs); with
    /// the binary head, one SegNet run's logits (`binary_planes`, at most a batch).
    pub fn request_bytes(
        &self,
        heads: &[Head],
        padded: (u32, u32),
        binary_planes: usize,
        range_planes: usize,
    ) -> Result<u64, String> {
        let m = &self.bundle.manifest;
        let stride = m.feature_stride.max(1) as u64;
        let (hh, ww) = (padded.0 as u64, padded.1 as u64);
        let bytes = |t: &bundle::TensorSpec, planes: u64| -> Result<u64, String> {
            let size: u64 = match t.dtype.as_str() {
                "float32" | "int32" => 4,
                "float16" | "bfloat16" => 2,
                "int64" | "float64" => 8,
                other => return Err(format!("{}: dtype {other}", t.name)),
            };
            let dims = t
                .dims(|s| match s {
                    "R" => Ok(1),
                    "P" | "N" => Ok(planes),
                    "H" => Ok(hh),
                    "W" => Ok(ww),
                    "h" => Ok(hh / stride),
                    "w" => Ok(ww / stride),
                    other => Err(format!("unknown dimension {other:?}")),
                })
                .map_err(|e| format!("{}: {e}", t.name))?;
            Ok(size * dims.iter().product::<u64>())
        };
        let mut featnets: Vec<&str> = Vec::new();
        let mut total = 0;
        for &head in heads {
            let t = self.trunk(head).map_err(|e| e.to_string())?;
            if !featnets.contains(&t.featnet.as_str()) {
                featnets.push(&t.featnet);
                for o in &m.graphs[&t.featnet].outputs {
                    total += bytes(o, 0)?;
                }
                if let Some(pg) = &t.pair_graph {
                    for o in m.graphs[pg]
                        .outputs
                        .iter()
                        .filter(|o| t.pair_inputs.contains(&o.name))
                    {
                        total += bytes(o, 0)?;
                    }
                }
            }
            let planes = match head {
                Head::Binary => binary_planes.min(self.segnet_chunk.max(1)),
                Head::Continuous => range_planes,
            } as u64;
            if let Some(o) = m.graphs[&t.segnet]
                .outputs
                .iter()
                .find(|o| o.name == "logits")
            {
                total += bytes(o, planes)?;
            }
        }
        Ok(total)
    }

    /// Hands the CPU arena's free regions back to the allocator (`--cpu-arena shrink`; blocking,
    /// a run of a one-node graph): called when nothing is in flight.
    pub fn shrink_arena(&self) {
        if let Some(s) = &self.sweeper {
            if let Err(e) = s.sweep() {
                tracing::warn!("{e}");
            }
        }
    }

    /// Whether the binary and continuous heads share one FeatNet graph (so one FeatNet run serves both).
    /// Why the graphs run at their precision (`--inference-precision` as given, or auto's rule).
    pub fn precision_rule(&self) -> &str {
        &self.sessions.precision_reason
    }

    pub fn same_trunk_features(&self) -> bool {
        let m = &self.bundle.manifest;
        match (&m.heads.binary, &m.heads.continuous) {
            (Some(b), Some(c)) => m.trunks[&b.trunk].featnet == m.trunks[&c.trunk].featnet,
            _ => false,
        }
    }

    /// Whether the continuous head has the paper's graph (`cdf=paper`).
    pub fn paper_head(&self) -> bool {
        self.bundle
            .manifest
            .heads
            .continuous
            .as_ref()
            .is_some_and(|h| h.paper_graph.is_some())
    }

    /// Whether the continuous head accepts plane spacings coarser than its trained step (a `d_step` input).
    pub fn coarser_steps(&self) -> bool {
        let m = &self.bundle.manifest;
        m.heads
            .continuous
            .as_ref()
            .is_some_and(|h| m.graphs[&h.graph].has_input("d_step"))
    }

    /// Work queued in all stages (for readiness and draining).
    pub fn queued(&self) -> usize {
        self.featnet.queued()
            + self.segnet.queued()
            + self.regnet.as_ref().map_or(0, |s| s.queued())
    }

    /// Stops the stages after they have run what is queued.
    pub fn shutdown(&self) {
        self.featnet.close();
        self.segnet.close();
        if let Some(r) = &self.regnet {
            r.close();
        }
        self.featnet.join();
        self.segnet.join();
        if let Some(r) = &self.regnet {
            r.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_requests_plane_wait_never_exceeds_its_wall_time() {
        let ms = Duration::from_millis;
        // 4 chunks queued together on one session, 100 ms each, behind 50 ms of other work: each
        // chunk's own wait is 50, 150, 250, 350 ms, but the part waited 50 ms
        assert_eq!(planes_queue_time(ms(450), ms(400), ms(350)), ms(50));
        // one chunk: its wait
        assert_eq!(planes_queue_time(ms(130), ms(100), ms(30)), ms(30));
        // two sessions computing chunks side by side: compute exceeds wall; nothing is claimed
        assert_eq!(planes_queue_time(ms(220), ms(400), ms(20)), Duration::ZERO);
    }
}
