//! Device-resident stage hand-off (`--stage-io device`, the default on the GPU providers).
//!
//! On the host path every stage reads host slices and its outputs come back to host memory. On a
//! GPU that costs two PCIe crossings per stage for tensors the next stage reads on the device: the
//! features, the per-pair matching cost, the SegRefine guide and the SegNet logits. With a
//! [`DeviceIo`] a stage runs through ONNX Runtime's IoBinding instead:
//!
//! - uploads (the normalised views, the left image for the continuous head) are written into
//!   page-locked host memory where the provider has it (CUDA), so the copy to the device is a DMA;
//! - outputs another stage reads are bound to the device and handed on as [`Rows`] of the stage's
//!   output value, never copied to the host;
//! - where a stage's batch reads rows of several earlier outputs (planes of several requests, the
//!   planes of a range computed in several SegNet runs), one small graph (built on first use)
//!   (Gather per source, Concat, Reshape) assembles them on the device: a device-to-device copy;
//!   a whole output read as it is is bound as it is;
//! - only what the answer needs is bound to host memory: the refined confidences and the
//!   continuous head's maps.
//!
//! The same code runs with host memory as its "device" on the CPU provider, which is how the
//! tests check it against the host path.

use std::collections::BTreeMap;
use std::sync::Arc;

use ort::editor::{Graph, Model, Node, Opset, ONNX_DOMAIN};
use ort::environment::Environment;
use ort::memory::{AllocationDevice, Allocator, AllocatorType, MemoryInfo, MemoryType};
use ort::operator::Attribute;
use ort::session::Session;
use ort::value::{
    DynValue, Outlet, Shape, SymbolicDimensions, Tensor, TensorElementType, ValueType,
};

use super::runtime::{self, ExecutionProvider, SessionConfig};
use crate::batch::StageError;

/// Where stage tensors live between stages (`--stage-io`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum StageIo {
    /// `device` on CUDA and TensorRT, `host` on the CPU providers.
    Auto,
    /// Every stage's outputs come back to host memory (ONNX Runtime's plain `run`).
    Host,
    /// Outputs stay where the provider computed them (IoBinding); on the CPU provider that is host
    /// memory, which exercises the same path.
    Device,
}

impl StageIo {
    /// Whether stages hand tensors on in device memory with this provider.
    pub fn resolve(self, provider: ExecutionProvider) -> bool {
        match self {
            StageIo::Auto => matches!(
                provider,
                ExecutionProvider::Cuda | ExecutionProvider::Tensorrt
            ),
            StageIo::Host => false,
            StageIo::Device => true,
        }
    }

    pub fn as_str(resident: bool) -> &'static str {
        if resident {
            "device"
        } else {
            "host"
        }
    }
}

/// Rows `start..start + n` of a stage output `[R, ...]`, wherever the stage left it.
#[derive(Clone)]
pub struct Rows {
    pub value: Arc<DynValue>,
    pub start: usize,
    pub n: usize,
}

impl Rows {
    /// All rows of `value`.
    pub fn all(value: Arc<DynValue>) -> Result<Rows, StageError> {
        let n = dims(&value)?.first().copied().unwrap_or(0) as usize;
        Ok(Rows { value, start: 0, n })
    }
}

impl std::fmt::Debug for Rows {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Rows({}..{})", self.start, self.start + self.n)
    }
}

fn ort_error(e: impl std::fmt::Display) -> StageError {
    StageError::Runtime(e.to_string())
}

fn dims(value: &DynValue) -> Result<Vec<i64>, StageError> {
    match value.dtype() {
        ValueType::Tensor { shape, .. } => Ok(shape.iter().copied().collect()),
        other => Err(StageError::Runtime(format!(
            "expected a tensor, got {other:?}"
        ))),
    }
}

/// How rows of several sources become one tensor: maximal runs of consecutive rows of one source
/// value, each a (source, row indices) slot of the assembling graph. Pure index arithmetic.
fn slots(parts: &[(usize, usize, usize)]) -> Vec<(usize, Vec<i64>)> {
    let mut out: Vec<(usize, Vec<i64>)> = Vec::new();
    for &(source, start, n) in parts {
        let rows = (start..start + n).map(|r| r as i64);
        match out.last_mut() {
            Some((s, idx)) if *s == source => idx.extend(rows),
            _ => out.push((source, rows.collect())),
        }
    }
    out
}

/// One output of a bound run and where it goes.
pub enum Out<'a> {
    /// Stays in the stage's device memory.
    Device(&'a str),
    /// Comes back to host memory (what the answer needs).
    Host(&'a str),
}

/// A stage's device-resident I/O: where outputs stay, page-locked upload memory, and the graphs
/// that assemble rows of several outputs.
pub struct DeviceIo {
    env: Environment,
    /// The provider the assembling graphs run on (CUDA for TensorRT: two-node graphs gain nothing
    /// from an engine build).
    cfg: SessionConfig,
    device: MemoryInfo<'static>,
    host: MemoryInfo<'static>,
    /// Page-locked host memory for uploads, made from the stage's first session (CUDA only).
    pinned: Option<Allocator>,
    pinned_tried: bool,
    /// Assembling graphs by their number of source slots.
    assemble: BTreeMap<usize, Session>,
}

impl DeviceIo {
    pub fn new(env: &Environment, cfg: &SessionConfig) -> Result<DeviceIo, StageError> {
        let gpu = matches!(
            cfg.provider,
            ExecutionProvider::Cuda | ExecutionProvider::Tensorrt
        );
        let device = if gpu {
            MemoryInfo::new(
                AllocationDevice::CUDA,
                cfg.device_id,
                AllocatorType::Device,
                MemoryType::Default,
            )
        } else {
            MemoryInfo::new(
                AllocationDevice::CPU,
                0,
                AllocatorType::Device,
                MemoryType::Default,
            )
        }
        .map_err(ort_error)?;
        let host = MemoryInfo::new(
            AllocationDevice::CPU,
            0,
            AllocatorType::Device,
            MemoryType::Default,
        )
        .map_err(ort_error)?;
        let cfg = SessionConfig {
            provider: if gpu {
                ExecutionProvider::Cuda
            } else {
                ExecutionProvider::Cpu
            },
            ..cfg.clone()
        };
        Ok(DeviceIo {
            env: env.clone(),
            cfg,
            device,
            host,
            pinned: None,
            pinned_tried: false,
            assemble: BTreeMap::new(),
        })
    }

    /// A host tensor of `shape` filled by `fill`, in page-locked memory when the provider has it.
    pub fn upload(
        &mut self,
        session: &Session,
        shape: [usize; 4],
        fill: impl FnOnce(&mut [f32]),
    ) -> Result<DynValue, StageError> {
        if !self.pinned_tried {
            self.pinned_tried = true;
            if self.cfg.provider == ExecutionProvider::Cuda {
                let info = MemoryInfo::new(
                    AllocationDevice::CUDA_PINNED,
                    self.cfg.device_id,
                    AllocatorType::Device,
                    MemoryType::CPUInput,
                )
                .map_err(ort_error)?;
                match Allocator::new(session, info) {
                    Ok(a) => self.pinned = Some(a),
                    Err(e) => {
                        tracing::warn!(error = %e, "no page-locked upload memory; uploads from pageable memory")
                    }
                }
            }
        }
        let mut t = match &self.pinned {
            Some(a) => Tensor::<f32>::new(a, shape).map_err(ort_error)?,
            None => Tensor::<f32>::new(&Allocator::default(), shape).map_err(ort_error)?,
        };
        fill(t.extract_tensor_mut().1);
        Ok(t.into_dyn())
    }

    /// Runs `session` with `inputs` bound as they are (device or host values; ONNX Runtime copies
    /// host ones to the device) and each output bound where `outputs` says.
    pub fn run(
        &self,
        session: &mut Session,
        inputs: &[(&str, &DynValue)],
        outputs: &[Out<'_>],
    ) -> Result<Vec<DynValue>, StageError> {
        let mut binding = session.create_binding().map_err(ort_error)?;
        for (name, value) in inputs {
            binding.bind_input(*name, *value).map_err(ort_error)?;
        }
        for o in outputs {
            let (name, info) = match o {
                Out::Device(n) => (n, &self.device),
                Out::Host(n) => (n, &self.host),
            };
            binding
                .bind_output_to_device(*name, info)
                .map_err(ort_error)?;
        }
        let options = super::runtime::run_options(self.cfg.cpu_arena)
            .map_err(|e| StageError::Runtime(e.to_string()))?;
        let mut result = session
            .run_binding_with_options(&binding, &options)
            .map_err(ort_error)?;
        outputs
            .iter()
            .map(|o| {
                let name = match o {
                    Out::Device(n) | Out::Host(n) => n,
                };
                result
                    .remove(*name)
                    .ok_or_else(|| StageError::Runtime(format!("the graph has no output {name}")))
            })
            .collect()
    }

    /// The rows of `parts`, in order, as one tensor of `shape` (the rows' own dims when None): a
    /// single whole source as it is, otherwise assembled on the device.
    pub fn gather(
        &mut self,
        parts: &[Rows],
        shape: Option<[usize; 4]>,
    ) -> Result<Arc<DynValue>, StageError> {
        let first = parts
            .first()
            .ok_or_else(|| StageError::Runtime("nothing to gather".into()))?;
        let src_dims = dims(&first.value)?;
        let rows: usize = parts.iter().map(|p| p.n).sum();
        let out_dims: Vec<i64> = match shape {
            Some(s) => s.iter().map(|&d| d as i64).collect(),
            None => std::iter::once(rows as i64)
                .chain(src_dims.iter().skip(1).copied())
                .collect(),
        };
        // a whole source read as it is: bound as it is
        if parts.len() == 1
            && first.start == 0
            && src_dims.first() == Some(&(first.n as i64))
            && out_dims == src_dims
        {
            return Ok(first.value.clone());
        }
        // distinct source values, by identity
        let mut sources: Vec<&Arc<DynValue>> = Vec::new();
        let described: Vec<(usize, usize, usize)> = parts
            .iter()
            .map(|p| {
                let s = match sources.iter().position(|v| Arc::ptr_eq(v, &p.value)) {
                    Some(s) => s,
                    None => {
                        sources.push(&p.value);
                        sources.len() - 1
                    }
                };
                (s, p.start, p.n)
            })
            .collect();
        let slots = slots(&described);
        let k = slots.len();
        if !self.assemble.contains_key(&k) {
            let s = self.assembling_graph(k)?;
            self.assemble.insert(k, s);
        }
        let indices: Vec<DynValue> = slots
            .iter()
            .map(|(_, idx)| {
                Tensor::from_array(([idx.len()], idx.clone()))
                    .map(|t| t.into_dyn())
                    .map_err(ort_error)
            })
            .collect::<Result<_, _>>()?;
        if out_dims.len() != 4 || src_dims.len() != 4 {
            return Err(StageError::Runtime(format!(
                "rows of a {src_dims:?} tensor into {out_dims:?}: the assembling graph takes 4-d tensors"
            )));
        }
        let shape_value = Tensor::from_array(([4usize], out_dims))
            .map_err(ort_error)?
            .into_dyn();
        let names: Vec<(String, String)> =
            (0..k).map(|j| (format!("x{j}"), format!("i{j}"))).collect();
        let mut inputs: Vec<(&str, &DynValue)> = Vec::with_capacity(2 * k + 1);
        for (j, (source, _)) in slots.iter().enumerate() {
            inputs.push((names[j].0.as_str(), sources[*source].as_ref()));
            inputs.push((names[j].1.as_str(), &indices[j]));
        }
        inputs.push(("shape", &shape_value));
        let mut session = self.assemble.remove(&k).expect("built above when missing");
        let out = self.run(&mut session, &inputs, &[Out::Device("y")]);
        self.assemble.insert(k, session);
        Ok(Arc::new(out?.remove(0)))
    }

    /// `y = Reshape(Concat(Gather(x0, i0), …, Gather(xk-1, ik-1)), shape)`, all dims dynamic.
    fn assembling_graph(&self, k: usize) -> Result<Session, StageError> {
        let e = |x: ort::Error| StageError::Runtime(format!("assembling graph: {x}"));
        let float4 = || ValueType::Tensor {
            ty: TensorElementType::Float32,
            shape: Shape::new([-1, -1, -1, -1]),
            dimension_symbols: SymbolicDimensions::empty(4),
        };
        let index = |n: i64| ValueType::Tensor {
            ty: TensorElementType::Int64,
            shape: Shape::new([n]),
            dimension_symbols: SymbolicDimensions::empty(1),
        };
        let mut graph = Graph::new().map_err(e)?;
        let mut inputs = Vec::new();
        for j in 0..k {
            inputs.push(Outlet::new(format!("x{j}"), float4()));
            inputs.push(Outlet::new(format!("i{j}"), index(-1)));
        }
        inputs.push(Outlet::new("shape", index(4)));
        graph.set_inputs(inputs).map_err(e)?;
        graph.set_outputs([Outlet::new("y", float4())]).map_err(e)?;
        let gathered: Vec<String> = (0..k).map(|j| format!("g{j}")).collect();
        for (j, g) in gathered.iter().enumerate() {
            graph
                .add_node(
                    Node::new(
                        "Gather",
                        ONNX_DOMAIN,
                        format!("gather{j}"),
                        [format!("x{j}"), format!("i{j}")],
                        [g.clone()],
                        [],
                    )
                    .map_err(e)?,
                )
                .map_err(e)?;
        }
        graph
            .add_node(
                Node::new(
                    "Concat",
                    ONNX_DOMAIN,
                    "concat",
                    &gathered,
                    ["c"],
                    [Attribute::new("axis", 0_i64).map_err(e)?],
                )
                .map_err(e)?,
            )
            .map_err(e)?;
        graph
            .add_node(
                Node::new("Reshape", ONNX_DOMAIN, "reshape", ["c", "shape"], ["y"], [])
                    .map_err(e)?,
            )
            .map_err(e)?;
        let mut model = Model::new([Opset::new(ONNX_DOMAIN, 17).map_err(e)?]).map_err(e)?;
        model.set_graph(graph).map_err(e)?;
        let builder = runtime::session_builder(&self.env, &self.cfg, None)
            .map_err(|x| StageError::Runtime(x.to_string()))?;
        model.into_session(&builder).map_err(e)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn consecutive_rows_of_one_source_share_a_slot() {
        // rows 0 of A, 0 of B, 1..3 of B, 2 of A
        let s = slots(&[(0, 0, 1), (1, 0, 1), (1, 1, 2), (0, 2, 1)]);
        assert_eq!(s, vec![(0, vec![0]), (1, vec![0, 1, 2]), (0, vec![2])]);
    }

    #[test]
    fn auto_is_device_only_on_gpus() {
        use ExecutionProvider::*;
        assert!(StageIo::Auto.resolve(Cuda) && StageIo::Auto.resolve(Tensorrt));
        assert!(!StageIo::Auto.resolve(Cpu) && !StageIo::Auto.resolve(Openvino));
        assert!(StageIo::Device.resolve(Cpu) && !StageIo::Host.resolve(Cuda));
    }
}
