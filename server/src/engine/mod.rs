//! The engine: a loaded bundle, its ONNX Runtime sessions and the three batched stages. It knows
//! tensors, graphs and sessions, never HTTP or gRPC.

pub mod bundle;
pub mod profiles;
pub mod resident;
pub mod runtime;
pub mod stages;

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use thiserror::Error;
use tokio::sync::oneshot;

pub use bundle::Bundle;
pub use runtime::{ExecutionProvider, InferencePrecision};
pub use stages::{ContinuousOutput, Features, PairTensor, PlaneOutput, Planes};

use crate::batch::{JobTiming, Policy, Stage, StageError};
use crate::metrics::Metrics;
use bi3d_api::request::Cdf;
use stages::{
    FeatInput, FeatJob, FeatRunner, RegInput, RegJob, RegRunner, SegInput, SegJob, SegRunner,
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
    /// graph name -> index into the featnet / segnet session lists
    featnet_index: BTreeMap<String, usize>,
    segnet_index: BTreeMap<String, usize>,
    segnet_chunk: usize,
    /// `--cpu-arena shrink`: shrinks the environment's CPU arena when the server goes idle.
    sweeper: Option<runtime::ArenaSweeper>,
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
    pub fn start(
        bundle: Bundle,
        env: &ort::environment::Environment,
        sessions: &runtime::SessionConfig,
        batching: &BatchConfig,
        metrics: Arc<Metrics>,
    ) -> Result<Engine, EngineError> {
        let m = &bundle.manifest;
        let stride = m.feature_stride as usize;
        let channels = m.feature_channels as usize;
        // The distinct featnet / segnet graphs (one of each for a shared trunk, two for separate trunks).
        let mut featnet_graphs: Vec<String> = Vec::new();
        let mut segnet_graphs: Vec<String> = Vec::new();
        for t in m.trunks.values() {
            if !featnet_graphs.contains(&t.featnet) {
                featnet_graphs.push(t.featnet.clone());
            }
            if !segnet_graphs.contains(&t.segnet) {
                segnet_graphs.push(t.segnet.clone());
            }
        }
        // which SegNet graphs take each plane's left padding (a trunk with a left border; checked
        // against the graph's inputs when the bundle loaded)
        let pad_input: Vec<bool> = segnet_graphs
            .iter()
            .map(|g| m.graphs[g].has_input("plane_pad_left"))
            .collect();
        let binary_trunk = m.heads.binary.as_ref().map(|h| m.trunks[&h.trunk].clone());
        let guide_channels: Vec<Option<usize>> = featnet_graphs
            .iter()
            .map(|g| {
                m.graphs[g]
                    .outputs
                    .iter()
                    .find(|o| o.name == "left_guide")
                    .and_then(|o| o.shape.get(1))
                    .and_then(|v| v.as_u64())
                    .map(|v| v as usize)
            })
            .collect();
        // The per-pair graph of each FeatNet graph (the matching cost) and the outputs SegNet takes.
        let pair_graphs: Vec<Option<&bundle::TrunkSpec>> = featnet_graphs
            .iter()
            .map(|g| {
                m.trunks
                    .values()
                    .find(|t| &t.featnet == g && t.pair_graph.is_some())
            })
            .collect();
        let pair_outputs: Vec<Vec<(String, usize)>> = pair_graphs
            .iter()
            .map(|t| match t {
                Some(t) => {
                    let pg = t.pair_graph.as_deref().expect("found with a pair graph");
                    t.pair_inputs
                        .iter()
                        .map(|name| (name.clone(), bundle.pair_channels(pg, name)))
                        .collect()
                }
                None => Vec::new(),
            })
            .collect();
        // OpenVINO's CPU plugin runs memory-bound graphs slower than ONNX Runtime's own kernels: the
        // matching cost's reshapes and transposes (90 vs 42 ms at 1248x384) and the continuous head's
        // full-resolution volume (65 planes: 883 vs 550 ms), so with OpenVINO those two graphs stay on
        // ONNX Runtime's CPU provider (in f32); every other provider runs them itself.
        let memory_bound_cfg = match sessions.provider {
            ExecutionProvider::Openvino => runtime::SessionConfig {
                provider: ExecutionProvider::Cpu,
                precision: InferencePrecision::F32,
                ..sessions.clone()
            },
            _ => sessions.clone(),
        };
        // a session for a graph the bundle may have (the pair cost, the paper head), on ONNX Runtime's
        // kernels under OpenVINO as above
        let optional_session =
            |graph: Option<&str>| -> Result<Option<ort::session::Session>, EngineError> {
                graph
                    .map(|g| {
                        runtime::build_session(
                            env,
                            &bundle.graph_path(g),
                            &m.graphs[g],
                            &memory_bound_cfg,
                        )
                    })
                    .transpose()
            };
        // A binary head with a guided filter fits a 3x3 colour covariance per window; in bf16 (or fp16)
        // the variance's cancellation is as large as the filter's eps, so that graph runs in f32, and
        // with OpenVINO on ONNX Runtime's CPU kernels like the memory-bound graphs above (its
        // full-resolution element-wise work: +29 ms a plane at 1248x384 on OpenVINO, +12 on those).
        let refine_cfg = match m
            .heads
            .binary
            .as_ref()
            .and_then(|h| h.guided_filter.as_ref())
        {
            Some(_) if sessions.provider == ExecutionProvider::Openvino => memory_bound_cfg.clone(),
            Some(_) => runtime::SessionConfig {
                precision: InferencePrecision::F32,
                trt_fp16: false,
                ..sessions.clone()
            },
            None => sessions.clone(),
        };
        let n = batching.sessions_per_stage;
        // one device-resident I/O per runner (each owns its allocators and assembling graphs)
        let io = || -> Result<Option<resident::DeviceIo>, EngineError> {
            if sessions.device_resident {
                resident::DeviceIo::new(env, sessions)
                    .map(Some)
                    .map_err(|e| EngineError::Runtime(format!("device-resident stage I/O: {e}")))
            } else {
                Ok(None)
            }
        };
        let mut feat_runners = Vec::new();
        let mut seg_runners = Vec::new();
        let mut reg_runners = Vec::new();
        for _ in 0..n {
            let mut fs = Vec::new();
            for g in &featnet_graphs {
                fs.push(runtime::build_session(
                    env,
                    &bundle.graph_path(g),
                    &m.graphs[g],
                    sessions,
                )?);
            }
            let mut ps = Vec::new();
            for t in &pair_graphs {
                ps.push(optional_session(t.and_then(|t| t.pair_graph.as_deref()))?);
            }
            feat_runners.push(FeatRunner {
                run_options: runtime::run_options(sessions.cpu_arena)?,
                io: io()?,
                pair_sessions: ps,
                sessions: fs,
                stride,
                channels,
                guide_channels: guide_channels.clone(),
                pair_outputs: pair_outputs.clone(),
            });
            let mut ss = Vec::new();
            let mut rs = Vec::new();
            for g in &segnet_graphs {
                ss.push(runtime::build_session(
                    env,
                    &bundle.graph_path(g),
                    &m.graphs[g],
                    sessions,
                )?);
                let refine = match (&binary_trunk, &m.heads.binary) {
                    (Some(t), Some(h)) if &t.segnet == g => Some(runtime::build_session(
                        env,
                        &bundle.graph_path(&h.graph),
                        &m.graphs[&h.graph],
                        &refine_cfg,
                    )?),
                    _ => None,
                };
                rs.push(refine);
            }
            seg_runners.push(SegRunner {
                run_options: runtime::run_options(sessions.cpu_arena)?,
                io: io()?,
                segnet: ss,
                segrefine: rs,
                pad_input: pad_input.clone(),
            });
            if let Some(h) = &m.heads.continuous {
                let g = &m.graphs[&h.graph];
                let paper = optional_session(h.paper_graph.as_deref())?;
                reg_runners.push(RegRunner {
                    run_options: runtime::run_options(sessions.cpu_arena)?,
                    io: io()?,
                    session: runtime::build_session(
                        env,
                        &bundle.graph_path(&h.graph),
                        &m.graphs[&h.graph],
                        &memory_bound_cfg,
                    )?,
                    paper,
                    wants_features: g.has_input("left_features"),
                    takes_step: g.has_input("d_step"),
                });
            }
        }
        let policy = |max: usize| Policy {
            max_cost: max,
            max_wait: batching.max_wait,
            capacity: batching.queue_capacity,
        };
        let featnet = Stage::start(
            "featnet",
            policy(batching.featnet_max_batch),
            feat_runners,
            metrics.clone(),
        );
        let segnet = Stage::start(
            "segnet",
            policy(batching.segnet_max_batch),
            seg_runners,
            metrics.clone(),
        );
        let regnet = if reg_runners.is_empty() {
            None
        } else {
            Some(Stage::start(
                "regnet",
                policy(batching.regnet_max_batch),
                reg_runners,
                metrics.clone(),
            ))
        };
        Ok(Engine {
            featnet_index: featnet_graphs
                .iter()
                .cloned()
                .enumerate()
                .map(|(i, g)| (g, i))
                .collect(),
            segnet_index: segnet_graphs
                .iter()
                .cloned()
                .enumerate()
                .map(|(i, g)| (g, i))
                .collect(),
            bundle,
            provider: sessions.provider,
            precision: sessions.precision,
            device_resident: sessions.device_resident,
            featnet,
            segnet,
            regnet,
            segnet_chunk: batching.segnet_max_batch,
            sweeper: (sessions.cpu_arena == runtime::CpuArena::Shrink)
                .then(|| runtime::ArenaSweeper::new(env, sessions))
                .transpose()?,
        })
    }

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
