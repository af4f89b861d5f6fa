//! The per-pair matching cost computed by the server's own kernel instead of the bundle's `paircost`
//! graph, where the manifest says what that graph computes (`kernel: {op: cosine_cost, …}`).
//!
//! The graph computes it as batched matrix products over blocks of columns, with reshapes and
//! transposes around them, on ONNX Runtime's generic kernels (≈ 45 ms a KITTI-size pair). What it
//! computes is small: for every feature pixel and each of D disparities, one dot product of two
//! unit vectors of C channels. The kernel does that directly, a feature row at a time (both views'
//! rows normalised once, then each disparity's row of the cost as C fused multiply-adds over
//! contiguous columns), rows spread over threads, compiled for AVX-512 and AVX2 + FMA and picked at
//! run time. It serves the host stage hand-off; a device-resident run keeps the graph, which
//! computes the cost where the features are.

use serde::Deserialize;

/// Who computes a graph the server has a kernel for: the per-pair matching cost (`--pair-cost`) and
/// the binary head's SegRefine (`--segrefine`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum KernelUse {
    /// The kernel where stage tensors are handed on in host memory and the bundle's graph says it
    /// computes what this server has a kernel for; the graph otherwise.
    Auto,
    /// The server's kernel (a start-up error where it cannot apply).
    Kernel,
    /// The bundle's graph, on ONNX Runtime.
    Graph,
}

impl KernelUse {
    pub fn as_str(self) -> &'static str {
        match self {
            KernelUse::Auto => "auto",
            KernelUse::Kernel => "kernel",
            KernelUse::Graph => "graph",
        }
    }
}

/// What a per-pair graph computes, as its manifest entry's `kernel` says (bundle format 2).
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
pub struct KernelSpec {
    /// `cosine_cost`, `segrefine` and `plane_sweep_cues` are the ones this server knows; a graph
    /// naming another keeps running as a graph.
    pub op: String,
    /// The graph output the kernel replaces (`plane_sweep_cues`: the graph input it builds).
    pub output: String,
    #[serde(default)]
    pub d_lo: Option<i64>,
    #[serde(default)]
    pub d_hi: Option<i64>,
    #[serde(default)]
    pub eps: Option<f64>,
    /// `segrefine`: its two 3x3 convolutions, the first's leaky slope, and how many of the guide's
    /// last channels are the guided filter's colour image ([`super::refine::RefineKernel`]).
    #[serde(default)]
    pub conv1: Option<super::refine::ConvSpec>,
    #[serde(default)]
    pub classif1: Option<super::refine::ConvSpec>,
    #[serde(default)]
    pub slope: Option<f64>,
    #[serde(default)]
    pub image_channels: Option<usize>,
    /// `plane_sweep_cues`: the planes' largest shift, the matching cues' offsets (columns), how
    /// many of them are cues of their own, and the index ranges of the rest whose maximum is one
    /// cue each ([`super::canvas::CanvasKernel`]).
    #[serde(default)]
    pub max_shift: Option<i64>,
    #[serde(default)]
    pub offsets: Option<Vec<i64>>,
    #[serde(default)]
    pub local: Option<usize>,
    #[serde(default)]
    pub groups: Option<Vec<[usize; 2]>>,
}

/// The cosine matching cost `[R, D, h, w]` of left and right features `[R, C, h, w]`: channel `j`
/// is the cosine similarity of left feature column `x` with right feature column `x - d` at
/// `d = d_hi - j` (each vector divided by its norm + `eps`), 0 where `x - d` is outside the row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CosineCost {
    pub d_lo: i64,
    pub d_hi: i64,
    pub eps: f32,
}

impl CosineCost {
    /// The kernel of a manifest's `kernel` entry: `Ok(None)` for an op this server does not know
    /// (its graph runs), an error for a `cosine_cost` entry without a sound range or eps.
    pub fn from_spec(spec: &KernelSpec) -> Result<Option<CosineCost>, String> {
        if spec.op != "cosine_cost" {
            return Ok(None);
        }
        let (Some(d_lo), Some(d_hi), Some(eps)) = (spec.d_lo, spec.d_hi, spec.eps) else {
            return Err("kernel cosine_cost needs d_lo, d_hi and eps".into());
        };
        if d_lo > d_hi || !(eps.is_finite() && eps >= 0.0) {
            return Err(format!(
                "kernel cosine_cost: d_lo {d_lo} must not exceed d_hi {d_hi}, and eps {eps} must be finite and not negative"
            ));
        }
        Ok(Some(CosineCost {
            d_lo,
            d_hi,
            eps: eps as f32,
        }))
    }

    /// D, the cost's channels.
    pub fn channels(&self) -> usize {
        (self.d_hi - self.d_lo + 1) as usize
    }

    /// The cost of `r` pairs of `[c, h, w]` features (`left`, `right`: `[r, c, h, w]`), as
    /// `[r, D, h, w]`, on up to `threads` threads.
    pub fn compute(
        &self,
        left: &[f32],
        right: &[f32],
        [r, c, h, w]: [usize; 4],
        threads: usize,
    ) -> Vec<f32> {
        assert_eq!(left.len(), r * c * h * w, "left features");
        assert_eq!(right.len(), r * c * h * w, "right features");
        let nd = self.channels();
        let mut out = vec![0f32; r * nd * h * w];
        if out.is_empty() {
            return out;
        }
        // each feature row (pair i, row y) owns its D output rows, one in each channel's plane
        let mut rows = rows_by_image_row(&mut out, nd, h, w);
        let plane = c * h * w;
        spread(&mut rows, threads, |first, chunk| {
            let (mut ln, mut rn, mut norm) = (vec![0f32; c * w], vec![0f32; c * w], vec![0f32; w]);
            for (n, outs) in chunk.iter_mut().enumerate() {
                let (i, y) = ((first + n) / h, (first + n) % h);
                let at = |ch: usize| i * plane + ch * h * w + y * w;
                normalise(|ch| &left[at(ch)..at(ch) + w], &mut ln, &mut norm, self.eps);
                normalise(
                    |ch| &right[at(ch)..at(ch) + w],
                    &mut rn,
                    &mut norm,
                    self.eps,
                );
                cost_rows(&ln, &rn, c, w, self.d_hi, outs);
            }
        });
        out
    }
}

/// The rows of `out` (`[n, channels, h, w]`) grouped by image row: entry `i * h + y` holds image
/// `i`'s row `y` of every channel, in channel order, so that one task can own them all.
pub(super) fn rows_by_image_row(
    out: &mut [f32],
    channels: usize,
    h: usize,
    w: usize,
) -> Vec<Vec<&mut [f32]>> {
    let n = out.len() / (channels * h * w).max(1);
    let mut rows: Vec<Vec<&mut [f32]>> = (0..n * h).map(|_| Vec::with_capacity(channels)).collect();
    for (k, row) in out.chunks_mut(w).enumerate() {
        let (i, y) = (k / (channels * h), k % h);
        rows[i * h + y].push(row);
    }
    rows
}

/// `work(first, chunk)` over `items` split into up to `threads` contiguous chunks (`first`: the
/// chunk's first index), the first chunk on this thread and the others on scoped threads.
pub(super) fn spread<T: Send>(
    items: &mut [T],
    threads: usize,
    work: impl Fn(usize, &mut [T]) + Sync,
) {
    let per = items
        .len()
        .div_ceil(threads.clamp(1, items.len().max(1)))
        .max(1);
    let work = &work;
    std::thread::scope(|s| {
        let mut chunks = items.chunks_mut(per).enumerate();
        let first = chunks.next();
        for (t, chunk) in chunks {
            s.spawn(move || work(t * per, chunk));
        }
        if let Some((_, chunk)) = first {
            work(0, chunk);
        }
    });
}

/// The median of a check's timings.
pub(super) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// One feature row (`row(ch)`: channel `ch`'s `w` values) into `dst` `[c, w]`, each column divided
/// by its norm + `eps` (`norm`: `w` values of scratch).
fn normalise<'a>(row: impl Fn(usize) -> &'a [f32], dst: &mut [f32], norm: &mut [f32], eps: f32) {
    let w = norm.len();
    let c = dst.len() / w;
    norm.fill(0.0);
    for ch in 0..c {
        for (n, v) in norm.iter_mut().zip(row(ch)) {
            *n += v * v;
        }
    }
    for n in norm.iter_mut() {
        *n = 1.0 / (n.sqrt() + eps);
    }
    for ch in 0..c {
        for ((d, v), n) in dst[ch * w..(ch + 1) * w]
            .iter_mut()
            .zip(row(ch))
            .zip(norm.iter())
        {
            *d = v * n;
        }
    }
}

/// The instruction sets the kernel is compiled for, best first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(super) enum Isa {
    Avx512,
    Avx2Fma,
    /// NEON on aarch64 (fused multiply-add is in its base set), a multiply and an add elsewhere.
    Base,
}

/// The best of [`Isa`] this CPU has (the standard library caches what it detects).
pub(super) fn isa() -> Isa {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        if has!("avx512f") && has!("fma") {
            return Isa::Avx512;
        }
        if has!("avx2") && has!("fma") {
            return Isa::Avx2Fma;
        }
    }
    Isa::Base
}

/// The D output rows of one feature row from its normalised left and right rows (`[c, w]` each):
/// `outs[j][x] = Σ_ch ln[ch][x] · rn[ch][x - d]`, `d = d_hi - j`, for the columns with a match.
fn cost_rows(ln: &[f32], rn: &[f32], c: usize, w: usize, d_hi: i64, outs: &mut [&mut [f32]]) {
    match isa() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU has the features the function is compiled for (isa() checked them).
        Isa::Avx512 => unsafe { cost_rows_avx512(ln, rn, c, w, d_hi, outs) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Avx2Fma => unsafe { cost_rows_avx2(ln, rn, c, w, d_hi, outs) },
        _ => cost_rows_body::<{ cfg!(target_arch = "aarch64") }>(ln, rn, c, w, d_hi, outs),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
fn cost_rows_avx512(
    ln: &[f32],
    rn: &[f32],
    c: usize,
    w: usize,
    d_hi: i64,
    outs: &mut [&mut [f32]],
) {
    cost_rows_body::<true>(ln, rn, c, w, d_hi, outs)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn cost_rows_avx2(ln: &[f32], rn: &[f32], c: usize, w: usize, d_hi: i64, outs: &mut [&mut [f32]]) {
    cost_rows_body::<true>(ln, rn, c, w, d_hi, outs)
}

/// Columns per accumulator block: four 16-lane registers, so a block's sums over the channels
/// stay in registers and each output value is written once.
const BLOCK: usize = 64;

/// [`cost_rows`]' arithmetic, inlined into each instruction-set variant (`FMA`: fused
/// multiply-adds, which the variants' features make single instructions). Every value of every
/// output row is written (0 where there is no match).
#[inline(always)]
fn cost_rows_body<const FMA: bool>(
    ln: &[f32],
    rn: &[f32],
    c: usize,
    w: usize,
    d_hi: i64,
    outs: &mut [&mut [f32]],
) {
    let madd = |a: f32, b: f32, s: f32| if FMA { a.mul_add(b, s) } else { s + a * b };
    for (j, out) in outs.iter_mut().enumerate() {
        let d = d_hi - j as i64;
        // columns x with 0 <= x - d < w
        let lo = (d.max(0) as usize).min(w);
        let hi = (w as i64 + d.min(0)).clamp(lo as i64, w as i64) as usize;
        out[..lo].fill(0.0);
        out[hi..].fill(0.0);
        // right column of left column x: x - d = x - lo + shift
        let shift = (lo as i64 - d) as usize;
        let mut x = lo;
        while x + BLOCK <= hi {
            let mut acc = [0f32; BLOCK];
            for ch in 0..c {
                let a: &[f32; BLOCK] = ln[ch * w + x..][..BLOCK].try_into().expect("BLOCK values");
                let b: &[f32; BLOCK] = rn[ch * w + x - lo + shift..][..BLOCK]
                    .try_into()
                    .expect("BLOCK values");
                for k in 0..BLOCK {
                    acc[k] = madd(a[k], b[k], acc[k]);
                }
            }
            out[x..x + BLOCK].copy_from_slice(&acc);
            x += BLOCK;
        }
        if x < hi {
            let len = hi - x;
            let mut acc = [0f32; BLOCK];
            for ch in 0..c {
                let a = &ln[ch * w + x..][..len];
                let b = &rn[ch * w + x - lo + shift..][..len];
                for ((s, a), b) in acc[..len].iter_mut().zip(a).zip(b) {
                    *s = madd(*a, *b, *s);
                }
            }
            out[x..hi].copy_from_slice(&acc[..len]);
        }
    }
}

/// Which instruction-set variant of the kernel this CPU runs.
pub fn simd() -> &'static str {
    match isa() {
        Isa::Avx512 => "AVX-512",
        Isa::Avx2Fma => "AVX2 + FMA",
        Isa::Base if cfg!(target_arch = "aarch64") => "NEON",
        Isa::Base => "portable",
    }
}

/// The kernel against the bundle's pair graph on the same features (`bi3d-bench`'s row, and the
/// parity test).
#[derive(Debug, Clone)]
pub struct PairCostCheck {
    /// The features' shape `[1, C, h, w]`.
    pub features: [usize; 4],
    pub channels: usize,
    /// Median time of a run, ms: the graph on ONNX Runtime's CPU provider in f32 (where the host
    /// path runs it), and the kernel on the engine's kernel threads.
    pub graph_ms: f64,
    pub kernel_ms: f64,
    /// Largest difference of a cost value between the two.
    pub max_abs_diff: f32,
}

impl super::Engine {
    /// Threads the server's own kernels spread over.
    pub fn kernel_threads(&self) -> usize {
        self.sessions.kernel_threads
    }

    /// Runs the bundle's first pair graph that names a kernel and the kernel on the same
    /// pseudo-random features of `h x w` feature pixels (a few all-zero vectors among them), `runs`
    /// times each after one unmeasured run. `None` when no pair graph names a kernel.
    pub fn pair_cost_check(
        &self,
        h: usize,
        w: usize,
        runs: usize,
    ) -> Result<Option<PairCostCheck>, super::EngineError> {
        use super::runtime::{self, ExecutionProvider, InferencePrecision, SessionConfig};
        use ort::value::TensorRef;
        let m = &self.bundle.manifest;
        let found = m.graphs.iter().find_map(|(name, g)| {
            let k = g.kernel.as_ref()?;
            Some((name, g, k, CosineCost::from_spec(k).ok()??))
        });
        let Some((name, spec, k, kernel)) = found else {
            return Ok(None);
        };
        let e = |x: ort::Error| super::EngineError::Runtime(format!("matching-cost check: {x}"));
        let cfg = SessionConfig {
            provider: ExecutionProvider::Cpu,
            precision: InferencePrecision::F32,
            device_resident: false,
            ..self.sessions.clone()
        };
        let mut session =
            runtime::build_session(&self.env, &self.bundle.graph_path(name), spec, &cfg)?;
        let shape = [1, m.feature_channels as usize, h, w];
        let n: usize = shape.iter().product();
        let (left, right) = (pseudo_features(n, h * w, 7), pseudo_features(n, h * w, 11));
        let (mut graph_ms, mut kernel_ms) = (Vec::new(), Vec::new());
        let mut max_abs_diff = 0f32;
        for i in 0..=runs.max(1) {
            let t = std::time::Instant::now();
            let outputs = session
                .run(ort::inputs![
                    "left_features" => TensorRef::from_array_view((shape, &left[..])).map_err(e)?,
                    "right_features" => TensorRef::from_array_view((shape, &right[..])).map_err(e)?,
                ])
                .map_err(e)?;
            let graph_t = t.elapsed();
            let t = std::time::Instant::now();
            let ours = kernel.compute(&left, &right, shape, self.sessions.kernel_threads);
            let kernel_t = t.elapsed();
            let (_, theirs) = outputs[k.output.as_str()]
                .try_extract_tensor::<f32>()
                .map_err(e)?;
            if theirs.len() != ours.len() {
                return Err(super::EngineError::Runtime(format!(
                    "matching-cost check: graph {name} gave {} values, the kernel {}",
                    theirs.len(),
                    ours.len()
                )));
            }
            max_abs_diff = ours
                .iter()
                .zip(theirs)
                .map(|(a, b)| (a - b).abs())
                .fold(max_abs_diff, f32::max);
            if i > 0 {
                graph_ms.push(graph_t.as_secs_f64() * 1e3);
                kernel_ms.push(kernel_t.as_secs_f64() * 1e3);
            }
        }
        Ok(Some(PairCostCheck {
            features: shape,
            channels: kernel.channels(),
            graph_ms: median(graph_ms),
            kernel_ms: median(kernel_ms),
            max_abs_diff,
        }))
    }
}

/// Deterministic features `[.., C, h, w]` (`plane`: h x w) in [-0.5, 0.5), the whole vector of
/// every 97th pixel 0 (where the eps keeps the cost 0).
pub(super) fn pseudo_features(n: usize, plane: usize, seed: u32) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|k| {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            if (k % plane).is_multiple_of(97) {
                0.0
            } else {
                (s >> 8) as f32 / (1u32 << 24) as f32 - 0.5
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition, one dot product at a time.
    fn naive(k: &CosineCost, l: &[f32], r: &[f32], [rr, c, h, w]: [usize; 4]) -> Vec<f32> {
        let nd = k.channels();
        let mut out = vec![0f32; rr * nd * h * w];
        let at =
            |f: &[f32], i: usize, ch: usize, y: usize, x: usize| f[((i * c + ch) * h + y) * w + x];
        for i in 0..rr {
            for y in 0..h {
                for x in 0..w {
                    for j in 0..nd {
                        let d = k.d_hi - j as i64;
                        let xr = x as i64 - d;
                        if xr < 0 || xr >= w as i64 {
                            continue;
                        }
                        let xr = xr as usize;
                        let (mut dot, mut nl, mut nr) = (0f64, 0f64, 0f64);
                        for ch in 0..c {
                            let (a, b) = (at(l, i, ch, y, x) as f64, at(r, i, ch, y, xr) as f64);
                            dot += a * b;
                            nl += a * a;
                            nr += b * b;
                        }
                        let e = k.eps as f64;
                        out[((i * nd + j) * h + y) * w + x] =
                            (dot / ((nl.sqrt() + e) * (nr.sqrt() + e))) as f32;
                    }
                }
            }
        }
        out
    }

    #[test]
    fn the_kernel_is_the_definition_at_every_disparity_and_edge() {
        // the shipped range (D = 193) on rows narrower than it (every d past the row is all 0),
        // two pairs, rows spread over 1 and 3 threads
        let k = CosineCost {
            d_lo: -64,
            d_hi: 128,
            eps: 1e-6,
        };
        for (shape, threads) in [
            ([2, 16, 3, 100], 3),
            ([1, 16, 2, 200], 1),
            ([1, 5, 4, 7], 2),
        ] {
            let n: usize = shape.iter().product();
            let plane = shape[2] * shape[3];
            let (l, r) = (pseudo_features(n, plane, 1), pseudo_features(n, plane, 2));
            let got = k.compute(&l, &r, shape, threads);
            let want = naive(&k, &l, &r, shape);
            assert_eq!(got.len(), want.len());
            let worst = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(
                worst <= 1e-5,
                "{shape:?}: differs from the definition by {worst}"
            );
        }
    }

    #[test]
    fn a_manifest_entry_becomes_a_kernel_only_when_it_is_one_this_server_knows() {
        let spec = |op: &str, d_lo, d_hi, eps| KernelSpec {
            op: op.into(),
            output: "pair_cost".into(),
            d_lo,
            d_hi,
            eps,
            ..Default::default()
        };
        let k = CosineCost::from_spec(&spec("cosine_cost", Some(-64), Some(128), Some(1e-6)))
            .unwrap()
            .unwrap();
        assert_eq!(k.channels(), 193);
        assert_eq!(
            CosineCost::from_spec(&spec("census", None, None, None)),
            Ok(None)
        );
        assert!(CosineCost::from_spec(&spec("cosine_cost", Some(5), Some(1), Some(1e-6))).is_err());
        assert!(CosineCost::from_spec(&spec("cosine_cost", Some(0), Some(1), None)).is_err());
        assert!(
            CosineCost::from_spec(&spec("cosine_cost", Some(0), Some(1), Some(f64::NAN))).is_err()
        );
    }
}
