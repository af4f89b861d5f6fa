//! This machine's own matrix-product peak, measured through the same runtime and provider the
//! bundle's graphs run on, so a stage's throughput can be judged as a share of what the cores reach
//! at its precision (`bi3d-bench`). One square product, built in memory: `MatMul` in f32 on the
//! engine's provider (OpenVINO with its bf16 hint computes it in bf16 where the CPU has bf16
//! arithmetic) and on ONNX Runtime's CPU kernels (OpenVINO's f32 product of two runtime inputs
//! measured a third of MLAS's on an AVX2 CPU, below what its own convolutions reach: the f32 peak is
//! the faster of the two), and `MatMulInteger` (u8 x i8 -> i32) on ONNX Runtime's CPU kernels, which
//! use VNNI or AMX-int8 where the CPU has them.

use std::time::Instant;

use ort::editor::{Graph, Model, Node, Opset, ONNX_DOMAIN};
use ort::value::{Outlet, Shape, SymbolicDimensions, Tensor, TensorElementType, ValueType};

use super::runtime::{self, ExecutionProvider, InferencePrecision, SessionConfig};
use super::{Engine, EngineError};

/// Which product: the bundle's float graphs' arithmetic, or int8.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Operands {
    /// `MatMul` of f32 tensors on the engine's provider and precision.
    Float,
    /// `MatMul` of f32 tensors on ONNX Runtime's CPU kernels (MLAS).
    FloatOnCpu,
    /// `MatMulInteger` of u8 and i8 tensors on ONNX Runtime's CPU provider.
    Int8,
}

/// One measured peak.
#[derive(Debug, Clone)]
pub struct MatmulPeak {
    /// `f32`, `bf16` or `int8`: what the product computed in.
    pub precision: &'static str,
    /// Where it ran (`cpu`, `openvino`).
    pub provider: &'static str,
    /// Side of the square product.
    pub n: usize,
    /// Operations a second (a multiply-add is 2) of the fastest run, in billions.
    pub gops: f64,
}

impl Engine {
    /// Measures this machine's peak for `operands`: a `n x n x n` product (`n` a multiple of 64)
    /// run `runs` times after two unmeasured runs; the fastest run counts. Blocking, about a second.
    pub fn matmul_peak(
        &self,
        operands: Operands,
        n: usize,
        runs: usize,
    ) -> Result<MatmulPeak, EngineError> {
        let e = |x: ort::Error| EngineError::Runtime(format!("matmul peak: {x}"));
        let (cfg, in_ty, w_ty, op, precision) = match operands {
            Operands::Float => {
                let precision = match (self.sessions.provider, self.sessions.precision) {
                    (ExecutionProvider::Openvino, InferencePrecision::Bf16) => "bf16",
                    (ExecutionProvider::Cuda | ExecutionProvider::Tensorrt, _) => "f32 (GPU)",
                    _ => "f32",
                };
                let ty = TensorElementType::Float32;
                (self.sessions.clone(), ty, ty, "MatMul", precision)
            }
            Operands::FloatOnCpu => {
                let ty = TensorElementType::Float32;
                let cfg = SessionConfig {
                    provider: ExecutionProvider::Cpu,
                    ..self.sessions.clone()
                };
                (cfg, ty, ty, "MatMul", "f32")
            }
            Operands::Int8 => (
                SessionConfig {
                    provider: ExecutionProvider::Cpu,
                    ..self.sessions.clone()
                },
                TensorElementType::Uint8,
                TensorElementType::Int8,
                "MatMulInteger",
                "int8",
            ),
        };
        let square = |ty| ValueType::Tensor {
            ty,
            shape: Shape::new([n as i64, n as i64]),
            dimension_symbols: SymbolicDimensions::empty(2),
        };
        let out_ty = match operands {
            Operands::Float | Operands::FloatOnCpu => TensorElementType::Float32,
            Operands::Int8 => TensorElementType::Int32,
        };
        let mut graph = Graph::new().map_err(e)?;
        graph
            .set_inputs([
                Outlet::new("a", square(in_ty)),
                Outlet::new("b", square(w_ty)),
            ])
            .map_err(e)?;
        graph
            .set_outputs([Outlet::new("y", square(out_ty))])
            .map_err(e)?;
        graph
            .add_node(Node::new(op, ONNX_DOMAIN, "product", ["a", "b"], ["y"], []).map_err(e)?)
            .map_err(e)?;
        let mut model = Model::new([Opset::new(ONNX_DOMAIN, 17).map_err(e)?]).map_err(e)?;
        model.set_graph(graph).map_err(e)?;
        let builder = runtime::session_builder(&self.env, &cfg, None)?;
        let mut session = model.into_session(&builder).map_err(e)?;
        let shape = [n, n];
        let mut best = f64::INFINITY;
        for i in 0..runs + 2 {
            // fresh inputs each run, out of the timing: a provider may not cache on their address
            let inputs = match operands {
                Operands::Float | Operands::FloatOnCpu => {
                    let v: Vec<f32> = (0..n * n).map(|k| ((k % 7) as f32 - 3.0) * 0.25).collect();
                    ort::inputs![
                        "a" => Tensor::from_array((shape, v.clone())).map_err(e)?,
                        "b" => Tensor::from_array((shape, v)).map_err(e)?,
                    ]
                }
                Operands::Int8 => {
                    let a: Vec<u8> = (0..n * n).map(|k| (k % 251) as u8).collect();
                    let b: Vec<i8> = (0..n * n).map(|k| (k % 17) as i8 - 8).collect();
                    ort::inputs![
                        "a" => Tensor::from_array((shape, a)).map_err(e)?,
                        "b" => Tensor::from_array((shape, b)).map_err(e)?,
                    ]
                }
            };
            let t = Instant::now();
            drop(session.run(inputs).map_err(e)?);
            if i >= 2 {
                best = best.min(t.elapsed().as_secs_f64());
            }
        }
        Ok(MatmulPeak {
            precision,
            provider: cfg.provider.as_str(),
            n,
            gops: 2.0 * (n as f64).powi(3) / best / 1e9,
        })
    }
}
