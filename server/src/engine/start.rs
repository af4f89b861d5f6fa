//! Starting the engine, in named steps: what the bundle's graphs are ([`Graphs`]), which session
//! settings each kind of graph runs with ([`Configs`]), the runners of each stage built from them
//! ([`Builder`]), and the three batched stages started over the runners ([`Engine::start`]).

use super::*;

/// What the bundle's graphs are, as the runners need them.
struct Graphs {
    /// The distinct FeatNet and SegNet graphs (one of each for a shared trunk, two for separate trunks).
    featnet: Vec<String>,
    segnet: Vec<String>,
    /// Which SegNet graphs take each plane's left padding (a trunk with a left border; checked
    /// against the graph's inputs when the bundle loaded).
    pad_input: Vec<bool>,
    /// Each FeatNet graph's left-guide channels, if it has that output.
    guide_channels: Vec<Option<usize>>,
    /// Each FeatNet graph's per-pair graph (the matching cost), and the outputs SegNet takes from it.
    pair_graph: Vec<Option<String>>,
    pair_outputs: Vec<Vec<(String, usize)>>,
    /// Each SegNet graph's canvas graph (a trunk's `segnet_canvas`), where it has one.
    canvas: Vec<Option<String>>,
}

impl Graphs {
    fn of(bundle: &Bundle) -> Graphs {
        let m = &bundle.manifest;
        let mut featnet: Vec<String> = Vec::new();
        let mut segnet: Vec<String> = Vec::new();
        for t in m.trunks.values() {
            if !featnet.contains(&t.featnet) {
                featnet.push(t.featnet.clone());
            }
            if !segnet.contains(&t.segnet) {
                segnet.push(t.segnet.clone());
            }
        }
        let pad_input = segnet
            .iter()
            .map(|g| m.graphs[g].has_input("plane_pad_left"))
            .collect();
        let guide_channels = featnet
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
        let pair_trunks: Vec<Option<&bundle::TrunkSpec>> = featnet
            .iter()
            .map(|g| {
                m.trunks
                    .values()
                    .find(|t| &t.featnet == g && t.pair_graph.is_some())
            })
            .collect();
        let pair_outputs = pair_trunks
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
        let canvas = segnet
            .iter()
            .map(|g| {
                m.trunks
                    .values()
                    .find(|t| &t.segnet == g)
                    .and_then(|t| t.segnet_canvas.clone())
            })
            .collect();
        Graphs {
            canvas,
            pair_graph: pair_trunks
                .iter()
                .map(|t| t.and_then(|t| t.pair_graph.clone()))
                .collect(),
            featnet,
            segnet,
            pad_input,
            guide_channels,
            pair_outputs,
        }
    }

    /// Each FeatNet graph's matching-cost kernel, where the server computes the per-pair cost
    /// itself instead of running the pair graph (`--pair-cost`, resolved): the pair graph says what
    /// it computes (its manifest `kernel`), that is all SegNet takes of it, and the stage tensors
    /// are handed on in host memory.
    fn pair_kernels(
        &self,
        bundle: &Bundle,
        sessions: &runtime::SessionConfig,
    ) -> Result<Vec<Option<cost::CosineCost>>, EngineError> {
        let mut kernels = Vec::new();
        for (pg, outputs) in self.pair_graph.iter().zip(&self.pair_outputs) {
            let Some(pg) = pg else {
                kernels.push(None);
                continue;
            };
            let spec = bundle.manifest.graphs[pg].kernel.as_ref();
            let kernel = spec
                .filter(|k| outputs.len() == 1 && outputs[0].0 == k.output)
                .and_then(|k| cost::CosineCost::from_spec(k).ok().flatten());
            kernels.push(choose(
                "--pair-cost",
                sessions.pair_cost,
                kernel,
                sessions.device_resident,
                || format!("graph {pg} names no matching-cost kernel this server has for what SegNet takes of it"),
            )?);
        }
        Ok(kernels)
    }

    /// Each SegNet graph's canvas kernel, where the server builds SegNet's input itself and runs the
    /// trunk's canvas graph on it (`--segnet-canvas`, resolved): the canvas graph says what its
    /// input holds (its manifest `kernel`, checked against the cost when the bundle loaded) and the
    /// stage tensors are handed on in host memory.
    fn canvas_kernels(
        &self,
        bundle: &Bundle,
        sessions: &runtime::SessionConfig,
    ) -> Result<Vec<Option<canvas::CanvasKernel>>, EngineError> {
        let m = &bundle.manifest;
        self.segnet
            .iter()
            .zip(&self.canvas)
            .map(|(seg, cg)| {
                let kernel = cg.as_ref().and_then(|cg| {
                    let k = m.graphs[cg].kernel.as_ref()?;
                    canvas::CanvasKernel::from_spec(k, m.feature_channels as usize)
                        .ok()
                        .flatten()
                });
                choose(
                    "--segnet-canvas",
                    sessions.segnet_canvas,
                    kernel,
                    sessions.device_resident,
                    || format!("graph {seg}'s trunk names no canvas graph whose canvas this server builds"),
                )
            })
            .collect()
    }

    /// The binary head's SegRefine kernel, where the server computes it instead of running its
    /// graph (`--segrefine`, resolved): the graph says what it computes (its manifest `kernel`, with
    /// the head's guided filter; checked when the bundle loaded) and the stage tensors are handed
    /// on in host memory.
    fn refine_kernel(
        bundle: &Bundle,
        sessions: &runtime::SessionConfig,
    ) -> Result<Option<refine::RefineKernel>, EngineError> {
        let Some(head) = &bundle.manifest.heads.binary else {
            return Ok(None);
        };
        let kernel = bundle.manifest.graphs[&head.graph]
            .kernel
            .as_ref()
            .and_then(|k| {
                refine::RefineKernel::from_spec(k, head.guided_filter.as_ref())
                    .ok()
                    .flatten()
            });
        choose(
            "--segrefine",
            sessions.segrefine,
            kernel,
            sessions.device_resident,
            || {
                format!(
                    "graph {} names no SegRefine kernel this server has",
                    head.graph
                )
            },
        )
    }

    fn index(graphs: &[String]) -> BTreeMap<String, usize> {
        graphs
            .iter()
            .cloned()
            .enumerate()
            .map(|(i, g)| (g, i))
            .collect()
    }
}

/// Whether a graph's kernel runs (`flag`'s choice `choice`): `kernel` is what the graph says it
/// computes where this server has a kernel for it (`none`: why not); a kernel serves the host stage
/// hand-off only. `kernel` asked where it cannot apply is an error that says why.
fn choose<K>(
    flag: &str,
    choice: cost::KernelUse,
    kernel: Option<K>,
    device_resident: bool,
    none: impl FnOnce() -> String,
) -> Result<Option<K>, EngineError> {
    let why_not = match (&kernel, device_resident) {
        (None, _) => Some(none()),
        (Some(_), true) => Some(
            "stage tensors stay in device memory (--stage-io device), where the graph computes it"
                .to_string(),
        ),
        (Some(_), false) => None,
    };
    match (choice, why_not) {
        (cost::KernelUse::Graph, _) | (cost::KernelUse::Auto, Some(_)) => Ok(None),
        (cost::KernelUse::Kernel, Some(why)) => Err(EngineError::Runtime(format!(
            "{flag} kernel cannot apply: {why}"
        ))),
        (_, None) => Ok(kernel),
    }
}

/// The session settings of each kind of graph.
pub(super) struct Configs {
    /// FeatNet and SegNet: the provider and precision asked.
    main: runtime::SessionConfig,
    /// The memory-bound graphs (the matching cost, the continuous head, the paper head).
    memory_bound: runtime::SessionConfig,
    /// SegRefine.
    pub(super) refine: runtime::SessionConfig,
}

impl Configs {
    pub(super) fn for_bundle(sessions: &runtime::SessionConfig, bundle: &Bundle) -> Configs {
        // OpenVINO's CPU plugin runs memory-bound graphs slower than ONNX Runtime's own kernels: the
        // matching cost's reshapes and transposes (90 vs 42 ms at 1248x384) and the continuous head's
        // full-resolution volume (65 planes: 883 vs 550 ms), so with OpenVINO those graphs stay on
        // ONNX Runtime's CPU provider (in f32); every other provider runs them itself.
        let memory_bound = match sessions.provider {
            ExecutionProvider::Openvino => runtime::SessionConfig {
                provider: ExecutionProvider::Cpu,
                precision: InferencePrecision::F32,
                ..sessions.clone()
            },
            _ => sessions.clone(),
        };
        // A binary head with a guided filter fits a 3x3 colour covariance per window; in bf16 (or
        // fp16) the variance's cancellation is as large as the filter's eps, so that graph runs in
        // f32, and with OpenVINO on ONNX Runtime's CPU kernels like the memory-bound graphs above (its
        // full-resolution element-wise work: +29 ms a plane at 1248x384 on OpenVINO, +12 on those).
        let guided = bundle
            .manifest
            .heads
            .binary
            .as_ref()
            .is_some_and(|h| h.guided_filter.is_some());
        let refine = match (guided, sessions.provider) {
            (true, ExecutionProvider::Openvino) => memory_bound.clone(),
            (true, _) => runtime::SessionConfig {
                precision: InferencePrecision::F32,
                trt_fp16: false,
                ..sessions.clone()
            },
            (false, _) => sessions.clone(),
        };
        Configs {
            main: sessions.clone(),
            memory_bound,
            refine,
        }
    }
}

/// Builds one runner of each stage at a time (a stage gets `--sessions-per-stage` of them).
struct Builder<'a> {
    env: &'a ort::environment::Environment,
    bundle: &'a Bundle,
    graphs: &'a Graphs,
    configs: &'a Configs,
    /// Per FeatNet graph: the matching-cost kernel that replaces its pair graph.
    pair_kernels: &'a [Option<cost::CosineCost>],
    /// The kernel that replaces the binary head's SegRefine graph.
    refine_kernel: Option<&'a refine::RefineKernel>,
    /// Per SegNet graph: the kernel that builds its canvas (its canvas graph runs instead).
    canvas_kernels: &'a [Option<canvas::CanvasKernel>],
}

impl Builder<'_> {
    fn session(
        &self,
        graph: &str,
        config: &runtime::SessionConfig,
    ) -> Result<ort::session::Session, EngineError> {
        runtime::build_session(
            self.env,
            &self.bundle.graph_path(graph),
            &self.bundle.manifest.graphs[graph],
            config,
        )
    }

    /// One device-resident I/O per runner (each owns its allocators and assembling graphs).
    fn io(&self) -> Result<Option<resident::DeviceIo>, EngineError> {
        let sessions = &self.configs.main;
        if !sessions.device_resident {
            return Ok(None);
        }
        resident::DeviceIo::new(self.env, sessions)
            .map(Some)
            .map_err(|e| EngineError::Runtime(format!("device-resident stage I/O: {e}")))
    }

    fn run_options(&self) -> Result<ort::session::RunOptions, EngineError> {
        runtime::run_options(self.configs.main.cpu_arena)
    }

    fn feat_runner(&self) -> Result<FeatRunner, EngineError> {
        let m = &self.bundle.manifest;
        let g = self.graphs;
        Ok(FeatRunner {
            run_options: self.run_options()?,
            io: self.io()?,
            pair_sessions: g
                .pair_graph
                .iter()
                .zip(self.pair_kernels)
                .map(|(p, kernel)| {
                    p.as_deref()
                        .filter(|_| kernel.is_none())
                        .map(|p| self.session(p, &self.configs.memory_bound))
                        .transpose()
                })
                .collect::<Result<_, _>>()?,
            pair_kernels: self.pair_kernels.to_vec(),
            kernel_threads: self.configs.main.kernel_threads,
            sessions: g
                .featnet
                .iter()
                .map(|f| self.session(f, &self.configs.main))
                .collect::<Result<_, _>>()?,
            stride: m.feature_stride as usize,
            channels: m.feature_channels as usize,
            guide_channels: g.guide_channels.clone(),
            pair_outputs: g.pair_outputs.clone(),
        })
    }

    fn seg_runner(&self) -> Result<SegRunner, EngineError> {
        let m = &self.bundle.manifest;
        let binary = m
            .heads
            .binary
            .as_ref()
            .map(|h| (&m.trunks[&h.trunk].segnet, &h.graph));
        let mut segnet = Vec::new();
        let mut segrefine = Vec::new();
        for (i, g) in self.graphs.segnet.iter().enumerate() {
            let run = match (&self.canvas_kernels[i], &self.graphs.canvas[i]) {
                (Some(_), Some(cg)) => cg,
                _ => g,
            };
            segnet.push(self.session(run, &self.configs.main)?);
            segrefine.push(match binary {
                Some((trunk_segnet, graph)) if trunk_segnet == g => {
                    Some(match self.refine_kernel {
                        Some(k) => Refiner::Kernel(k.clone()),
                        None => Refiner::Graph(self.session(graph, &self.configs.refine)?),
                    })
                }
                _ => None,
            });
        }
        Ok(SegRunner {
            run_options: self.run_options()?,
            io: self.io()?,
            segnet,
            segrefine,
            canvas: self.canvas_kernels.to_vec(),
            kernel_threads: self.configs.main.kernel_threads,
            pad_input: self.graphs.pad_input.clone(),
        })
    }

    /// The continuous head's runner, where the bundle has that head.
    fn reg_runner(&self) -> Result<Option<RegRunner>, EngineError> {
        let Some(h) = &self.bundle.manifest.heads.continuous else {
            return Ok(None);
        };
        let g = &self.bundle.manifest.graphs[&h.graph];
        Ok(Some(RegRunner {
            run_options: self.run_options()?,
            io: self.io()?,
            session: self.session(&h.graph, &self.configs.memory_bound)?,
            paper: h
                .paper_graph
                .as_deref()
                .map(|p| self.session(p, &self.configs.memory_bound))
                .transpose()?,
            wants_features: g.has_input("left_features"),
            takes_step: g.has_input("d_step"),
        }))
    }
}

impl Engine {
    /// Loads every session of `bundle` and starts the three batched stages over them.
    pub fn start(
        bundle: Bundle,
        env: &ort::environment::Environment,
        sessions: &runtime::SessionConfig,
        batching: &BatchConfig,
        metrics: Arc<Metrics>,
    ) -> Result<Engine, EngineError> {
        let graphs = Graphs::of(&bundle);
        let configs = Configs::for_bundle(sessions, &bundle);
        let pair_kernels = graphs.pair_kernels(&bundle, sessions)?;
        let refine_kernel = Graphs::refine_kernel(&bundle, sessions)?;
        let canvas_kernels = graphs.canvas_kernels(&bundle, sessions)?;
        let builder = Builder {
            canvas_kernels: &canvas_kernels,
            env,
            bundle: &bundle,
            graphs: &graphs,
            configs: &configs,
            pair_kernels: &pair_kernels,
            refine_kernel: refine_kernel.as_ref(),
        };
        let (mut feat, mut seg, mut reg) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..batching.sessions_per_stage {
            feat.push(builder.feat_runner()?);
            seg.push(builder.seg_runner()?);
            reg.extend(builder.reg_runner()?);
        }
        let policy = |max: usize| Policy {
            max_cost: max,
            max_wait: batching.max_wait,
            capacity: batching.queue_capacity,
        };
        let admitted = Admitted::default();
        let featnet = Stage::start(
            "featnet",
            policy(batching.featnet_max_batch),
            feat,
            admitted.clone(),
            metrics.clone(),
        );
        let segnet = Stage::start(
            "segnet",
            policy(batching.segnet_max_batch),
            seg,
            admitted.clone(),
            metrics.clone(),
        );
        let regnet = (!reg.is_empty()).then(|| {
            Stage::start(
                "regnet",
                policy(batching.regnet_max_batch),
                reg,
                admitted.clone(),
                metrics.clone(),
            )
        });
        let segrefine = ComputedBy::of(
            refine_kernel.is_some(),
            bundle.manifest.heads.binary.is_some(),
        );
        Ok(Engine {
            featnet_index: Graphs::index(&graphs.featnet),
            segnet_index: Graphs::index(&graphs.segnet),
            bundle,
            provider: sessions.provider,
            precision: sessions.precision,
            device_resident: sessions.device_resident,
            featnet,
            segnet,
            regnet,
            admitted,
            segnet_chunk: batching.segnet_max_batch,
            sweeper: (sessions.cpu_arena == runtime::CpuArena::Shrink)
                .then(|| runtime::ArenaSweeper::new(env, sessions))
                .transpose()?,
            env: env.clone(),
            sessions: sessions.clone(),
            pair_cost: ComputedBy::of(
                pair_kernels.iter().any(Option::is_some),
                graphs.pair_graph.iter().any(Option::is_some),
            ),
            segrefine,
            segnet_canvas: ComputedBy::of(
                canvas_kernels.iter().any(Option::is_some),
                graphs.canvas.iter().any(Option::is_some),
            ),
        })
    }
}
