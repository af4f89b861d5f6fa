//! The binary head's SegRefine computed by the server's own kernel instead of the bundle's graph,
//! where the manifest says what that graph computes (`kernel: {op: segrefine, …}`).
//!
//! The graph turns each plane's logits `[h, w]` into a confidence at full padded resolution
//! `[H, W]`: the logit up-sampled bilinearly, two 3x3 convolutions with the left guide (a handful of
//! channels: 5 -> 4 -> 1 in the shipped model), a sigmoid, and with the head's guided filter the
//! colour guided filter on the left image. On ONNX Runtime's CPU kernels that is ≈ 12-14 ms a plane
//! at KITTI size, nearly all of it element-wise passes over full-resolution tensors (and the image's
//! own window statistics, the same for every plane, computed again for each). The kernel makes one
//! pass per convolution over rows held in cache, computes the image's statistics once per pair for
//! all its planes, and spreads rows over threads; compiled for AVX-512 and AVX2 + FMA and picked at
//! run time. It serves the host stage hand-off; a device-resident run keeps the graph.

use serde::Deserialize;

use super::bundle::GuidedFilterSpec;
use super::cost::{isa, median, Isa, KernelSpec};

/// A 3x3 convolution's weights as the manifest gives them: `shape` `[out, in, 3, 3]`, `weight` in
/// that order, `bias` `[out]` (absent: none).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct ConvSpec {
    pub shape: Vec<usize>,
    pub weight: Vec<f32>,
    #[serde(default)]
    pub bias: Option<Vec<f32>>,
}

#[derive(Debug, Clone, PartialEq)]
struct Conv {
    cout: usize,
    cin: usize,
    /// `[out][in][ky][kx]`
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl Conv {
    fn from_spec(name: &str, spec: &ConvSpec) -> Result<Conv, String> {
        let [cout, cin, 3, 3] = spec.shape[..] else {
            return Err(format!(
                "{name}: shape {:?} is not [out, in, 3, 3]",
                spec.shape
            ));
        };
        if cout == 0 || cin == 0 || spec.weight.len() != cout * cin * 9 {
            return Err(format!(
                "{name}: {} weights for shape {:?}",
                spec.weight.len(),
                spec.shape
            ));
        }
        let bias = spec.bias.clone().unwrap_or_else(|| vec![0.0; cout]);
        if bias.len() != cout {
            return Err(format!("{name}: {} biases for {cout} outputs", bias.len()));
        }
        if spec.weight.iter().chain(&bias).any(|v| !v.is_finite()) {
            return Err(format!("{name}: weights must be finite"));
        }
        Ok(Conv {
            cout,
            cin,
            weight: spec.weight.clone(),
            bias,
        })
    }
}

/// The guided filter on the subsampled grid: window radius there, eps, subsample factor.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Filter {
    radius: usize,
    eps: f32,
    subsample: usize,
}

/// SegRefine with its guided filter: `confidence = GF(sigmoid(classif1(leaky(conv1([up(logit),
/// guide[..g - image]])))), guide[g - image..])`, every convolution 3x3 with zero padding, the
/// up-sampling bilinear on half-pixel centres (as the graph's `Resize`), the filter's windows
/// clipped at the borders (the graph's `AveragePool` without padding counted).
#[derive(Debug, Clone, PartialEq)]
pub struct RefineKernel {
    conv1: Conv,
    slope: f32,
    classif1: Conv,
    /// The guide's last channels that are the filter's colour image (0 without a filter).
    image_channels: usize,
    filter: Option<Filter>,
}

impl RefineKernel {
    /// The kernel of a manifest's `kernel` entry with the binary head's guided filter: `Ok(None)`
    /// for an op this server does not know (its graph runs), an error for a `segrefine` entry that
    /// does not describe a sound network.
    pub fn from_spec(
        spec: &KernelSpec,
        guided: Option<&GuidedFilterSpec>,
    ) -> Result<Option<RefineKernel>, String> {
        if spec.op != "segrefine" {
            return Ok(None);
        }
        let (Some(c1), Some(c2), Some(slope)) = (&spec.conv1, &spec.classif1, spec.slope) else {
            return Err("kernel segrefine needs conv1, classif1 and slope".into());
        };
        let conv1 = Conv::from_spec("kernel segrefine conv1", c1)?;
        let classif1 = Conv::from_spec("kernel segrefine classif1", c2)?;
        if classif1.cin != conv1.cout || classif1.cout != 1 {
            return Err(format!(
                "kernel segrefine: classif1 takes {} channels to {}, conv1 gives {} (want {} to 1)",
                classif1.cin, classif1.cout, conv1.cout, conv1.cout
            ));
        }
        if !slope.is_finite() {
            return Err(format!("kernel segrefine: slope {slope} is not finite"));
        }
        let image_channels = spec.image_channels.unwrap_or(0);
        let filter = match guided {
            Some(g) => {
                if image_channels != 3 {
                    return Err(format!(
                        "kernel segrefine: the guided filter fits colour (3 image channels), the kernel names {image_channels}"
                    ));
                }
                if g.subsample == 0 || g.radius == 0 || g.radius % g.subsample != 0 {
                    return Err(format!(
                        "kernel segrefine: guided filter radius {} must be a positive multiple of subsample {}",
                        g.radius, g.subsample
                    ));
                }
                if !(g.eps.is_finite() && g.eps > 0.0) {
                    return Err(format!(
                        "kernel segrefine: guided filter eps {} must be positive",
                        g.eps
                    ));
                }
                Some(Filter {
                    radius: (g.radius / g.subsample) as usize,
                    eps: g.eps as f32,
                    subsample: g.subsample as usize,
                })
            }
            None if image_channels != 0 => {
                return Err(format!(
                    "kernel segrefine names {image_channels} image channels but the head has no guided filter"
                ))
            }
            None => None,
        };
        Ok(Some(RefineKernel {
            conv1,
            slope: slope as f32,
            classif1,
            image_channels,
            filter,
        }))
    }

    /// The left guide's channel count the kernel takes.
    pub fn guide_channels(&self) -> usize {
        self.conv1.cin - 1 + self.image_channels
    }

    /// Confidences `[P, H, W]` of `P` planes' logits (`[P, h, w]`) with left guides
    /// `[S, G, H, W]` (`guide`), plane `k` refined with guide `request[k]`, on up to `threads`
    /// threads.
    pub fn compute(
        &self,
        logits: &[f32],
        (h, w): (usize, usize),
        guide: &[f32],
        (hh, ww): (usize, usize),
        request: &[i64],
        threads: usize,
    ) -> Result<Vec<f32>, String> {
        let g = self.guide_channels();
        let p = request.len();
        let full = hh * ww;
        if h == 0 || w == 0 || hh == 0 || ww == 0 {
            return Err("segrefine kernel: empty plane".into());
        }
        if logits.len() != p * h * w {
            return Err(format!(
                "segrefine kernel: {} logits for {p} planes of {h}x{w}",
                logits.len()
            ));
        }
        if guide.is_empty() || !guide.len().is_multiple_of(g * full) {
            return Err(format!(
                "segrefine kernel: {} guide values are not whole guides of {g}x{hh}x{ww}",
                guide.len()
            ));
        }
        if let Some(f) = &self.filter {
            if hh < f.subsample || ww < f.subsample {
                return Err(format!(
                    "segrefine kernel: {hh}x{ww} is smaller than the guided filter's {} px grid",
                    f.subsample
                ));
            }
        }
        let sets = guide.len() / (g * full);
        if let Some(bad) = request.iter().find(|&&r| r < 0 || r as usize >= sets) {
            return Err(format!(
                "segrefine kernel: plane asks for guide {bad} of {sets}"
            ));
        }
        let mut out = vec![0f32; p * full];
        let rows = Rows {
            threads: threads.max(1),
        };
        let mut stats: Vec<Option<Stats>> = (0..sets).map(|_| None).collect();
        let up = Resample::new((h, w), (hh, ww));
        // the confidence before the filter, reused over the planes
        let mut conf = Vec::new();
        for (k, &set) in request.iter().enumerate() {
            let set = set as usize;
            let guide = &guide[set * g * full..(set + 1) * g * full];
            if let (Some(f), None) = (&self.filter, &stats[set]) {
                stats[set] = Some(Stats::new(f, &guide[(g - 3) * full..], (hh, ww)));
            }
            self.plane(
                &logits[k * h * w..(k + 1) * h * w],
                &up,
                guide,
                stats[set].as_ref(),
                &mut out[k * full..(k + 1) * full],
                &mut conf,
                &rows,
            );
        }
        Ok(out)
    }

    /// One plane into `out` `[H, W]`.
    #[allow(clippy::too_many_arguments)]
    fn plane(
        &self,
        logit: &[f32],
        up: &Resample,
        guide: &[f32],
        stats: Option<&Stats>,
        out: &mut [f32],
        conf: &mut Vec<f32>,
        rows: &Rows,
    ) {
        let (hh, ww) = up.to;
        let full = hh * ww;
        let classify = |dst: &mut [f32]| {
            rows.run(
                dst,
                ww,
                &Op::Refine {
                    kernel: self,
                    logit,
                    up,
                    guide,
                },
            )
        };
        let (Some(f), Some(stats)) = (&self.filter, stats) else {
            classify(out);
            return;
        };
        conf.resize(full, 0.0);
        classify(conf);
        let ab = stats.coefficients(f, conf);
        let image = &guide[(self.guide_channels() - 3) * full..];
        rows.run(
            out,
            ww,
            &Op::Combine {
                ab: &ab,
                up: &stats.up,
                image,
            },
        );
    }
}

/// Bilinear resampling from `from` to `to` (`(rows, cols)`) on half-pixel centres, as ONNX's
/// `Resize(linear, half_pixel)`: source coordinate `(x + 0.5) · in / out − 0.5`, clamped to the
/// source.
#[derive(Debug, Clone)]
struct Resample {
    from: (usize, usize),
    to: (usize, usize),
    ys: Vec<(u32, u32, f32)>,
    xs: Vec<(u32, u32, f32)>,
}

impl Resample {
    fn new(from: (usize, usize), to: (usize, usize)) -> Resample {
        let axis = |n_in: usize, n_out: usize| -> Vec<(u32, u32, f32)> {
            let scale = n_out as f32 / n_in as f32;
            (0..n_out)
                .map(|x| {
                    let s = ((x as f32 + 0.5) / scale - 0.5).clamp(0.0, (n_in - 1) as f32);
                    let i0 = (s.floor() as usize).min(n_in - 1);
                    let i1 = (i0 + 1).min(n_in - 1);
                    (i0 as u32, i1 as u32, s - i0 as f32)
                })
                .collect()
        };
        Resample {
            from,
            to,
            ys: axis(from.0, to.0),
            xs: axis(from.1, to.1),
        }
    }
}

/// The image's window statistics on the filter's grid, the same for every plane of a pair.
struct Stats {
    /// grid size
    hs: usize,
    ws: usize,
    /// the subsampled colour `[3][hs·ws]`, its window means, the adjugate of the window's
    /// covariance + eps I (`a00 a01 a02 a11 a12 a22`) and its determinant
    small: [Vec<f32>; 3],
    mean: [Vec<f32>; 3],
    adj: [Vec<f32>; 6],
    det: Vec<f32>,
    /// grid -> full resolution
    up: Resample,
}

impl Stats {
    fn new(f: &Filter, image: &[f32], (hh, ww): (usize, usize)) -> Stats {
        let (hs, ws) = (hh / f.subsample, ww / f.subsample);
        let full = hh * ww;
        let small: [Vec<f32>; 3] =
            std::array::from_fn(|c| pool(&image[c * full..(c + 1) * full], (hh, ww), f.subsample));
        let b = |x: &[f32]| boxed(x, (hs, ws), f.radius);
        let mean: [Vec<f32>; 3] = std::array::from_fn(|c| b(&small[c]));
        let prod = |i: usize, j: usize| -> Vec<f32> {
            let p: Vec<f32> = small[i].iter().zip(&small[j]).map(|(a, b)| a * b).collect();
            let mut s = b(&p);
            for ((v, mi), mj) in s.iter_mut().zip(&mean[i]).zip(&mean[j]) {
                *v -= mi * mj;
                if i == j {
                    *v += f.eps;
                }
            }
            s
        };
        let (s00, s01, s02, s11, s12, s22) = (
            prod(0, 0),
            prod(0, 1),
            prod(0, 2),
            prod(1, 1),
            prod(1, 2),
            prod(2, 2),
        );
        let n = hs * ws;
        let mut adj: [Vec<f32>; 6] = std::array::from_fn(|_| vec![0f32; n]);
        let mut det = vec![0f32; n];
        for k in 0..n {
            let a00 = s11[k] * s22[k] - s12[k] * s12[k];
            let a01 = s02[k] * s12[k] - s01[k] * s22[k];
            let a02 = s01[k] * s12[k] - s02[k] * s11[k];
            let a11 = s00[k] * s22[k] - s02[k] * s02[k];
            let a12 = s01[k] * s02[k] - s00[k] * s12[k];
            let a22 = s00[k] * s11[k] - s01[k] * s01[k];
            det[k] = s00[k] * a00 + s01[k] * a01 + s02[k] * a02;
            for (a, v) in adj.iter_mut().zip([a00, a01, a02, a11, a12, a22]) {
                a[k] = v;
            }
        }
        Stats {
            hs,
            ws,
            small,
            mean,
            adj,
            det,
            up: Resample::new((hs, ws), (hh, ww)),
        }
    }

    /// The filter's window-averaged linear coefficients `[a0, a1, a2, b]` on the grid for one
    /// plane's confidence `conf` `[H, W]`.
    fn coefficients(&self, f: &Filter, conf: &[f32]) -> [Vec<f32>; 4] {
        let (hh, ww) = self.up.to;
        let (hs, ws) = (self.hs, self.ws);
        let b = |x: &[f32]| boxed(x, (hs, ws), f.radius);
        let ps = pool(conf, (hh, ww), f.subsample);
        let mp = b(&ps);
        let cov: [Vec<f32>; 3] = std::array::from_fn(|c| {
            let ip: Vec<f32> = self.small[c].iter().zip(&ps).map(|(i, p)| i * p).collect();
            let mut v = b(&ip);
            for ((v, m), mp) in v.iter_mut().zip(&self.mean[c]).zip(&mp) {
                *v -= m * mp;
            }
            v
        });
        let n = hs * ws;
        let mut a: [Vec<f32>; 4] = std::array::from_fn(|_| vec![0f32; n]);
        let [a00, a01, a02, a11, a12, a22] = &self.adj;
        let [m0, m1, m2] = &self.mean;
        let [c0, c1, c2] = &cov;
        for k in 0..n {
            let d = self.det[k];
            let x0 = (a00[k] * c0[k] + a01[k] * c1[k] + a02[k] * c2[k]) / d;
            let x1 = (a01[k] * c0[k] + a11[k] * c1[k] + a12[k] * c2[k]) / d;
            let x2 = (a02[k] * c0[k] + a12[k] * c1[k] + a22[k] * c2[k]) / d;
            a[0][k] = x0;
            a[1][k] = x1;
            a[2][k] = x2;
            a[3][k] = mp[k] - (x0 * m0[k] + x1 * m1[k] + x2 * m2[k]);
        }
        std::array::from_fn(|c| b(&a[c]))
    }
}

/// `fn name(args) -> ret` that runs the instruction-set variant this CPU has: `fma` (an
/// `#[inline(always)]` body) compiled for AVX-512 and for AVX2 + FMA as the functions `avx512` and
/// `avx2`, `base` elsewhere.
macro_rules! dispatched {
    ($(#[$doc:meta])* fn $name:ident($($arg:ident: $ty:ty),*) -> $ret:ty =
        $fma:expr, $base:expr; $avx512:ident, $avx2:ident) => {
        $(#[$doc])*
        fn $name($($arg: $ty),*) -> $ret {
            match isa() {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: the CPU has the features the function is compiled for (isa() checked them).
                Isa::Avx512 => unsafe { $avx512($($arg),*) },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: as above.
                Isa::Avx2Fma => unsafe { $avx2($($arg),*) },
                _ => $base($($arg),*),
            }
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f,fma")]
        fn $avx512($($arg: $ty),*) -> $ret {
            $fma($($arg),*)
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        fn $avx2($($arg: $ty),*) -> $ret {
            $fma($($arg),*)
        }
    };
}

dispatched!(
    /// [`pool_body`] in this CPU's variant.
    fn pool(x: &[f32], size: (usize, usize), s: usize) -> Vec<f32> =
        pool_body, pool_body; pool_avx512, pool_avx2
);
dispatched!(
    /// [`boxed_body`] in this CPU's variant.
    fn boxed(x: &[f32], size: (usize, usize), r: usize) -> Vec<f32> =
        boxed_body, boxed_body; boxed_avx512, boxed_avx2
);

/// Means of `s x s` blocks of `x` `[H, W]` (the rows and columns past the last whole block dropped).
#[inline(always)]
fn pool_body(x: &[f32], (hh, ww): (usize, usize), s: usize) -> Vec<f32> {
    let (hs, ws) = (hh / s, ww / s);
    let mut out = vec![0f32; hs * ws];
    let inv = 1.0 / (s * s) as f32;
    let mut row = vec![0f32; ws * s];
    for (y, dst) in out.chunks_mut(ws.max(1)).enumerate().take(hs) {
        row.fill(0.0);
        for r in 0..s {
            for (a, v) in row.iter_mut().zip(&x[(y * s + r) * ww..][..ws * s]) {
                *a += v;
            }
        }
        for (d, block) in dst.iter_mut().zip(row.chunks(s)) {
            *d = block.iter().sum::<f32>() * inv;
        }
    }
    out
}

/// The mean over the `(2r+1)^2` window of `x` `[h, w]`, clipped at the borders: along rows, then
/// along columns, each dividing by the values it had (as `AveragePool` without padding counted).
#[inline(always)]
fn boxed_body(x: &[f32], (h, w): (usize, usize), r: usize) -> Vec<f32> {
    let mut across = vec![0f32; h * w];
    for (dst, src) in across.chunks_mut(w).zip(x.chunks(w)) {
        for k in 0..=2 * r {
            // dst[x] += src[x + k - r] where 0 <= x + k - r < w
            if k >= r {
                let s = k - r;
                if s < w {
                    for (d, v) in dst[..w - s].iter_mut().zip(&src[s..]) {
                        *d += v;
                    }
                }
            } else {
                let s = r - k;
                if s < w {
                    for (d, v) in dst[s..].iter_mut().zip(&src[..w - s]) {
                        *d += v;
                    }
                }
            }
        }
        for (x, d) in dst.iter_mut().enumerate() {
            *d /= (x.min(r) + (w - 1 - x).min(r) + 1) as f32;
        }
    }
    let mut out = vec![0f32; h * w];
    for (y, dst) in out.chunks_mut(w).enumerate() {
        let (lo, hi) = (y.saturating_sub(r), (y + r).min(h - 1));
        for src in across[lo * w..(hi + 1) * w].chunks(w) {
            for (d, v) in dst.iter_mut().zip(src) {
                *d += v;
            }
        }
        let n = (hi - lo + 1) as f32;
        for d in dst.iter_mut() {
            *d /= n;
        }
    }
    out
}

/// What a band of output rows is computed from (one row is `row` values of the destination).
enum Op<'a> {
    /// SegRefine's confidence before the filter, dst `[H][W]`: the logit up-sampled, conv1 and its
    /// leaky activation, classif1 and the sigmoid, row by row (the rows of the first two that the
    /// next reads held in rings of three)
    Refine {
        kernel: &'a RefineKernel,
        logit: &'a [f32],
        up: &'a Resample,
        guide: &'a [f32],
    },
    /// the filter's output: `Σ_c up(a_c) · image_c + up(b)`, clipped to [0, 1]
    Combine {
        ab: &'a [Vec<f32>; 4],
        up: &'a Resample,
        image: &'a [f32],
    },
}

/// Spreads bands of rows over threads, each band computed by the instruction-set variant this CPU
/// has.
struct Rows {
    threads: usize,
}

impl Rows {
    /// Fills `dst` (rows of `row` values) by `op`, bands of rows on up to `threads` threads.
    fn run(&self, dst: &mut [f32], row: usize, op: &Op<'_>) {
        let n = dst.len() / row;
        let threads = self.threads.clamp(1, n.max(1));
        let per = n.div_ceil(threads);
        std::thread::scope(|s| {
            let mut bands = dst.chunks_mut(per * row).enumerate();
            let first = bands.next();
            for (t, band) in bands {
                s.spawn(move || band_rows(op, t * per, band));
            }
            if let Some((_, band)) = first {
                band_rows(op, 0, band);
            }
        });
    }
}

dispatched!(
    /// A band of output rows from row `y0` by `op`.
    fn band_rows(op: &Op<'_>, y0: usize, dst: &mut [f32]) -> () =
        band_body::<true>, band_body::<false>; band_avx512, band_avx2
);

/// A band of output rows from row `y0`, inlined into each instruction-set variant (`FMA`: fused
/// multiply-adds, which the variants' features make single instructions; NEON has them too).
#[inline(always)]
fn band_body<const FMA: bool>(op: &Op<'_>, y0: usize, dst: &mut [f32]) {
    match *op {
        Op::Refine {
            kernel,
            logit,
            up,
            guide,
        } => {
            let (hh, ww) = up.to;
            let full = hh * ww;
            let (conv1, classif1) = (&kernel.conv1, &kernel.classif1);
            let c1 = conv1.cout;
            let mut logits = RowCache::new(logit, up);
            // rings of three rows: the up-sampled logit [3][W] and conv1's output [3][c1][W],
            // each slot tagged with the row it holds
            let mut up_rows = (vec![0f32; 3 * ww], [usize::MAX; 3]);
            let mut hidden = (vec![0f32; 3 * c1 * ww], [usize::MAX; 3]);
            let near = |y: usize| y.saturating_sub(1)..(y + 2).min(hh);
            for (k, out) in dst.chunks_mut(ww).enumerate() {
                let y = y0 + k;
                for hy in near(y) {
                    if hidden.1[hy % 3] == hy {
                        continue;
                    }
                    for uy in near(hy) {
                        if up_rows.1[uy % 3] != uy {
                            logits.row(uy, &mut up_rows.0[uy % 3 * ww..][..ww]);
                            up_rows.1[uy % 3] = uy;
                        }
                    }
                    let slot = &mut hidden.0[hy % 3 * c1 * ww..][..c1 * ww];
                    // conv1's input channel 0 is the up-sampled logit, then the guide's channels
                    let ups = &up_rows.0;
                    conv_row::<FMA>(
                        conv1,
                        |ci, yy| match ci {
                            0 => &ups[yy % 3 * ww..][..ww],
                            _ => &guide[(ci - 1) * full + yy * ww..][..ww],
                        },
                        hy,
                        hh,
                        ww,
                        slot,
                    );
                    // the slope in a local: read through `kernel` the loop reloaded it for every
                    // value and stayed scalar, with a branch per value
                    let slope = kernel.slope;
                    for v in slot.iter_mut() {
                        *v = if *v < 0.0 { *v * slope } else { *v };
                    }
                    hidden.1[hy % 3] = hy;
                }
                let hid = &hidden.0;
                conv_row::<FMA>(
                    classif1,
                    |ci, yy| &hid[(yy % 3 * c1 + ci) * ww..][..ww],
                    y,
                    hh,
                    ww,
                    out,
                );
                // the logit clamped as ONNX Runtime's logistic kernel clamps it: the confidence
                // stays a normal float (1.5e-8 at least), never a subnormal that would slow
                // every later pass over it
                for v in out.iter_mut() {
                    *v = 1.0 / (1.0 + exp(-v.clamp(-SIGMOID_RANGE, SIGMOID_RANGE)));
                }
            }
        }
        Op::Combine { ab, up, image } => {
            let (hh, ww) = up.to;
            let full = hh * ww;
            let mut rows: [RowCache<'_>; 4] = std::array::from_fn(|c| RowCache::new(&ab[c], up));
            let mut coef = vec![0f32; ww];
            for (k, out) in dst.chunks_mut(ww).enumerate() {
                let y = y0 + k;
                let at = y * ww;
                // Σ_c a_c · I_c in the graph's order, then + b, then the clip
                for (c, rows) in rows.iter_mut().enumerate() {
                    rows.row(y, &mut coef);
                    if c == 3 {
                        for (o, b) in out.iter_mut().zip(&coef) {
                            *o = (*o + b).clamp(0.0, 1.0);
                        }
                        continue;
                    }
                    let img = &image[c * full + at..][..ww];
                    if c == 0 {
                        for ((o, a), i) in out.iter_mut().zip(&coef).zip(img) {
                            *o = a * i;
                        }
                    } else {
                        for ((o, a), i) in out.iter_mut().zip(&coef).zip(img) {
                            *o += a * i;
                        }
                    }
                }
            }
        }
    }
}

/// Rows of `src` resampled by `up`, output row by output row: each source row is resampled along
/// its columns once (kept for the output rows after it that read it), then two of them are blended.
struct RowCache<'a> {
    src: &'a [f32],
    up: &'a Resample,
    /// source row index and its columns resampled
    rows: [(usize, Vec<f32>); 2],
}

impl<'a> RowCache<'a> {
    fn new(src: &'a [f32], up: &'a Resample) -> RowCache<'a> {
        let row = || (usize::MAX, vec![0f32; up.to.1]);
        RowCache {
            src,
            up,
            rows: [row(), row()],
        }
    }

    /// The slot holding source row `y` resampled along its columns (`keep`: a slot not to reuse).
    #[inline(always)]
    fn source(&mut self, y: usize, keep: Option<usize>) -> usize {
        if let Some(k) = self.rows.iter().position(|(r, _)| *r == y) {
            return k;
        }
        let k = match keep {
            Some(0) => 1,
            _ => 0,
        };
        let w = self.up.from.1;
        let src = &self.src[y * w..][..w];
        let (r, dst) = &mut self.rows[k];
        for (d, &(x0, x1, lx)) in dst.iter_mut().zip(&self.up.xs) {
            let (p, q) = (src[x0 as usize], src[x1 as usize]);
            *d = p + (q - p) * lx;
        }
        *r = y;
        k
    }

    /// Output row `y` into `out`.
    #[inline(always)]
    fn row(&mut self, y: usize, out: &mut [f32]) {
        let (y0, y1, ly) = self.up.ys[y];
        let a = self.source(y0 as usize, None);
        let b = self.source(y1 as usize, Some(a));
        let (a, b) = (&self.rows[a].1, &self.rows[b].1);
        for ((o, a), b) in out.iter_mut().zip(a).zip(b) {
            *o = a + (b - a) * ly;
        }
    }
}

/// Output row `y` of a 3x3 convolution with zero padding into `out` `[cout][W]`; `input(ci, yy)`
/// is input channel `ci`'s row `yy`. In the AVX2 + FMA and AVX-512 variants ([`conv_row_simd`]):
/// blocks of outputs x columns with their sums in registers; elsewhere [`conv_row_passes`]. Both
/// sum each output in the same order (bias, then input channel, row and tap), so with fused
/// multiply-adds they give the same bits. Both read the rows [`conv_rows`] picks.
#[inline(always)]
fn conv_row<'a, const FMA: bool>(
    conv: &Conv,
    input: impl Fn(usize, usize) -> &'a [f32],
    y: usize,
    height: usize,
    ww: usize,
    out: &mut [f32],
) {
    let rows = conv_rows(conv.cin, input, y, height, ww);
    #[cfg(target_arch = "x86_64")]
    if FMA {
        // SAFETY: FMA is true only in the AVX-512 and AVX2 + FMA variants, which run where isa()
        // found those features (AVX-512F implies AVX2 and FMA).
        unsafe { conv_row_simd(conv, &rows, ww, out) };
        return;
    }
    conv_row_passes::<FMA>(conv, &rows, ww, out)
}

/// The input rows output row `y` of a 3x3 convolution reads: `[ci * 3 + ky]` is input channel
/// `ci`'s row `y + ky - 1` (its first `ww` values), `None` where that row is outside the image's
/// `height` rows (the zero padding).
#[inline(always)]
fn conv_rows<'a>(
    cin: usize,
    input: impl Fn(usize, usize) -> &'a [f32],
    y: usize,
    height: usize,
    ww: usize,
) -> Vec<Option<&'a [f32]>> {
    (0..cin * 3)
        .map(|k| {
            let yy = (y + k % 3).checked_sub(1).filter(|&yy| yy < height);
            yy.map(|yy| &input(k / 3, yy)[..ww])
        })
        .collect()
}

/// [`conv_row`] as one pass of multiply-adds over the row (held in cache) for each output, input
/// row and tap. Blocks of columns with their sums held in registers, left to the compiler,
/// measured slower: it kept the sums of 4 outputs x 64 columns on the stack.
#[inline(always)]
fn conv_row_passes<const FMA: bool>(
    conv: &Conv,
    rows: &[Option<&[f32]>],
    ww: usize,
    out: &mut [f32],
) {
    let fma = FMA || cfg!(target_arch = "aarch64");
    let madd = |k: f32, v: f32, d: f32| if fma { k.mul_add(v, d) } else { d + k * v };
    for (o, dst) in out.chunks_mut(ww).enumerate().take(conv.cout) {
        dst.fill(conv.bias[o]);
        for ci in 0..conv.cin {
            for ky in 0..3 {
                let Some(src) = rows[ci * 3 + ky] else {
                    continue;
                };
                let k = &conv.weight[((o * conv.cin + ci) * 3 + ky) * 3..][..3];
                // dst[x] += k0·src[x-1] + k1·src[x] + k2·src[x+1]
                for (d, v) in dst[1..].iter_mut().zip(&src[..ww - 1]) {
                    *d = madd(k[0], *v, *d);
                }
                for (d, v) in dst.iter_mut().zip(src) {
                    *d = madd(k[1], *v, *d);
                }
                for (d, v) in dst[..ww - 1].iter_mut().zip(&src[1..]) {
                    *d = madd(k[2], *v, *d);
                }
            }
        }
    }
}

/// [`conv_row`] with AVX2 intrinsics on the rows [`conv_rows`] picks. Outputs go in groups of up to 4 and the inner columns in blocks of
/// 8-32 (up to 8 sums in registers, each tap's input loaded once for the whole group, each
/// weight broadcast once for the block); the first column and the last few, whose taps reach the
/// zero padding, one by one.
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn conv_row_simd(conv: &Conv, rows: &[Option<&[f32]>], ww: usize, out: &mut [f32]) {
    let mut o = 0;
    while o < conv.cout {
        let n = (conv.cout - o).min(4);
        let dst = &mut out[o * ww..(o + n) * ww];
        // SAFETY: the caller's CPU has AVX2 and FMA.
        unsafe {
            match n {
                4 => conv_block::<4, 2>(conv, o, rows, ww, dst),
                3 => conv_block::<3, 2>(conv, o, rows, ww, dst),
                2 => conv_block::<2, 3>(conv, o, rows, ww, dst),
                _ => conv_block::<1, 4>(conv, o, rows, ww, dst),
            }
        }
        o += n;
    }
}

/// Outputs `o0..o0 + CO` of [`conv_row_simd`] into `dst` `[CO][W]`, `CX` vectors of 8 columns a
/// block.
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn conv_block<const CO: usize, const CX: usize>(
    conv: &Conv,
    o0: usize,
    rows: &[Option<&[f32]>],
    ww: usize,
    dst: &mut [f32],
) {
    use std::arch::x86_64::{_mm256_fmadd_ps, _mm256_loadu_ps, _mm256_set1_ps, _mm256_storeu_ps};
    let cin = conv.cin;
    let taps =
        |o: usize, ci: usize, ky: usize| &conv.weight[(((o0 + o) * cin + ci) * 3 + ky) * 3..][..3];
    let block = 8 * CX;
    // column x reads x - 1 ..= x + 1: a block from x = 1 reads up to x + block, which must be < W
    let mut x = 1;
    while x + block < ww {
        let mut acc: [[_; CX]; CO] =
            std::array::from_fn(|o| [_mm256_set1_ps(conv.bias[o0 + o]); CX]);
        for ci in 0..cin {
            for ky in 0..3 {
                let Some(src) = rows[ci * 3 + ky] else {
                    continue;
                };
                for kx in 0..3 {
                    let at = x + kx - 1;
                    // SAFETY: the loads read at..at + block, and at + block <= x + 1 + block <= W
                    // = src.len()
                    let v: [_; CX] = std::array::from_fn(|j| unsafe {
                        _mm256_loadu_ps(src.as_ptr().add(at + 8 * j))
                    });
                    for (o, a) in acc.iter_mut().enumerate() {
                        let k = _mm256_set1_ps(taps(o, ci, ky)[kx]);
                        for (a, v) in a.iter_mut().zip(&v) {
                            *a = _mm256_fmadd_ps(k, *v, *a);
                        }
                    }
                }
            }
        }
        for (o, a) in acc.iter().enumerate() {
            let row = &mut dst[o * ww..][..ww];
            for (j, a) in a.iter().enumerate() {
                // SAFETY: x + 8 j + 8 <= x + block < W
                unsafe { _mm256_storeu_ps(row.as_mut_ptr().add(x + 8 * j), *a) };
            }
        }
        x += block;
    }
    // the columns left: 0 and x..W, each tap inside the row
    for col in std::iter::once(0).chain(x..ww) {
        for o in 0..CO {
            let mut s = conv.bias[o0 + o];
            for ci in 0..cin {
                for ky in 0..3 {
                    let Some(src) = rows[ci * 3 + ky] else {
                        continue;
                    };
                    for (kx, k) in taps(o, ci, ky).iter().enumerate() {
                        if let Some(v) = (col + kx).checked_sub(1).and_then(|i| src.get(i)) {
                            s = k.mul_add(*v, s);
                        }
                    }
                }
            }
            dst[o * ww + col] = s;
        }
    }
}

/// The logit range the sigmoid is computed over (ONNX Runtime's logistic kernel's).
const SIGMOID_RANGE: f32 = 18.0;

/// `e^x` to about 2e-7 relative, in arithmetic a loop vectorises (the standard library's is a call
/// per value): `x = n ln 2 + f` with `|f| <= ln 2 / 2`, `e^f` by its Taylor polynomial of degree 7,
/// `2^n` in the exponent bits. `x` is clamped to [-87, 88], where `e^x` is a normal float.
#[inline(always)]
fn exp(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let x = x.clamp(-87.0, 88.0);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let f = x - n * LN2_HI - n * LN2_LO;
    let mut p = 1.0 / 5040.0;
    for c in [
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ] {
        p = p * f + c;
    }
    p * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// The kernel against the bundle's SegRefine graph on the same inputs (`bi3d-bench`'s row, and the
/// parity test).
#[derive(Debug, Clone)]
pub struct RefineCheck {
    /// Planes, and the full-resolution size `[P, H, W]` of the confidences.
    pub planes: [usize; 3],
    /// Median time of a run, ms: the graph on the session settings the engine runs it with, and the
    /// kernel on the engine's kernel threads.
    pub graph_ms: f64,
    pub kernel_ms: f64,
    /// Largest difference of a confidence between the two.
    pub max_abs_diff: f32,
    /// Mean difference.
    pub mean_abs_diff: f64,
}

impl super::Engine {
    /// Runs the binary head's SegRefine graph and its kernel on the same pseudo-random logits of
    /// `planes` planes of `h x w` feature pixels and a guide at full resolution (features in
    /// [-2, 2), colour in [0, 1] with edges), `runs` times each after one unmeasured run. `None`
    /// when the head's graph names no kernel.
    pub fn refine_check(
        &self,
        planes: usize,
        h: usize,
        w: usize,
        runs: usize,
    ) -> Result<Option<RefineCheck>, super::EngineError> {
        use super::runtime::{self, SessionConfig};
        use ort::value::TensorRef;
        let m = &self.bundle.manifest;
        let Some(head) = &m.heads.binary else {
            return Ok(None);
        };
        let spec = &m.graphs[&head.graph];
        let Some(kernel) = spec
            .kernel
            .as_ref()
            .and_then(|k| RefineKernel::from_spec(k, head.guided_filter.as_ref()).ok()?)
        else {
            return Ok(None);
        };
        let e = |x: ort::Error| super::EngineError::Runtime(format!("segrefine check: {x}"));
        // the graph with the settings the engine runs it with (with OpenVINO: ONNX Runtime's CPU
        // kernels in f32), on host memory
        let cfg = SessionConfig {
            device_resident: false,
            ..super::start::Configs::for_bundle(&self.sessions, &self.bundle).refine
        };
        let mut session =
            runtime::build_session(&self.env, &self.bundle.graph_path(&head.graph), spec, &cfg)?;
        let stride = m.feature_stride as usize;
        let (hh, ww) = (h * stride, w * stride);
        let g = kernel.guide_channels();
        let mut s = 17u32;
        let mut next = || {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (s >> 8) as f32 / (1u32 << 24) as f32
        };
        let logits: Vec<f32> = (0..planes * h * w).map(|_| next() * 8.0 - 4.0).collect();
        let mut guide = vec![0f32; g * hh * ww];
        for (c, ch) in guide.chunks_mut(hh * ww).enumerate() {
            for (k, v) in ch.iter_mut().enumerate() {
                *v = if c + kernel.image_channels < g {
                    next() * 4.0 - 2.0
                } else {
                    // colour: blocks with edges, and noise
                    let (y, x) = (k / ww, k % ww);
                    let block = (((y / 23) * 7 + (x / 31) * 3 + c) % 5) as f32 / 4.0;
                    (0.8 * block + 0.2 * next()).clamp(0.0, 1.0)
                };
            }
        }
        let request: Vec<i64> = vec![0; planes];
        let (mut graph_ms, mut kernel_ms) = (Vec::new(), Vec::new());
        let (mut max_abs_diff, mut sum) = (0f32, 0f64);
        let threads = self.sessions.kernel_threads;
        for i in 0..=runs.max(1) {
            let t = std::time::Instant::now();
            let outputs = session
                .run(ort::inputs![
                    "logits" => TensorRef::from_array_view(([planes, 1, h, w], &logits[..])).map_err(e)?,
                    "left_guide" => TensorRef::from_array_view(([1, g, hh, ww], &guide[..])).map_err(e)?,
                    "plane_request" => TensorRef::from_array_view(([planes], &request[..])).map_err(e)?,
                ])
                .map_err(e)?;
            let graph_t = t.elapsed();
            let t = std::time::Instant::now();
            let ours = kernel
                .compute(&logits, (h, w), &guide, (hh, ww), &request, threads)
                .map_err(super::EngineError::Runtime)?;
            let kernel_t = t.elapsed();
            let out = spec
                .outputs
                .first()
                .map_or("confidence", |o| o.name.as_str());
            let (_, theirs) = outputs[out].try_extract_tensor::<f32>().map_err(e)?;
            if theirs.len() != ours.len() {
                return Err(super::EngineError::Runtime(format!(
                    "segrefine check: graph {} gave {} values, the kernel {}",
                    head.graph,
                    theirs.len(),
                    ours.len()
                )));
            }
            sum = 0.0;
            for (a, b) in ours.iter().zip(theirs) {
                let d = (a - b).abs();
                max_abs_diff = max_abs_diff.max(d);
                sum += d as f64;
            }
            if i > 0 {
                graph_ms.push(graph_t.as_secs_f64() * 1e3);
                kernel_ms.push(kernel_t.as_secs_f64() * 1e3);
            }
        }
        Ok(Some(RefineCheck {
            planes: [planes, hh, ww],
            graph_ms: median(graph_ms),
            kernel_ms: median(kernel_ms),
            max_abs_diff,
            mean_abs_diff: sum / (planes * hh * ww) as f64,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(cin: usize) -> KernelSpec {
        let conv = |shape: Vec<usize>, bias: bool| {
            let n: usize = shape.iter().product();
            ConvSpec {
                weight: (0..n)
                    .map(|k| ((k * 37 % 11) as f32 - 5.0) / 10.0)
                    .collect(),
                bias: bias.then(|| (0..shape[0]).map(|k| k as f32 / 10.0).collect()),
                shape,
            }
        };
        KernelSpec {
            op: "segrefine".into(),
            output: "confidence".into(),
            conv1: Some(conv(vec![4, cin, 3, 3], true)),
            classif1: Some(conv(vec![1, 4, 3, 3], false)),
            slope: Some(0.1),
            image_channels: Some(3),
            ..Default::default()
        }
    }

    fn filter() -> GuidedFilterSpec {
        GuidedFilterSpec {
            radius: 12,
            eps: 1e-3,
            subsample: 4,
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_simd_convolution_gives_the_passes_bits() {
        if !(std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma"))
        {
            return;
        }
        let mut s = 5u32;
        let mut next = || {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (s >> 8) as f32 / (1u32 << 24) as f32 * 2.0 - 1.0
        };
        // every output group size (1-4, and 5 = 4 + 1), widths below, at and past a block, rows
        // at the top, inside and at the bottom
        for (cout, cin) in [(1, 4), (2, 3), (3, 1), (4, 5), (5, 2)] {
            let conv = Conv {
                cout,
                cin,
                weight: (0..cout * cin * 9).map(|_| next()).collect(),
                bias: (0..cout).map(|_| next()).collect(),
            };
            for ww in [1, 2, 9, 17, 18, 25, 33, 34, 100] {
                let height = 4;
                let input: Vec<f32> = (0..cin * height * ww).map(|_| next()).collect();
                let row = |ci: usize, yy: usize| &input[(ci * height + yy) * ww..][..ww];
                for y in 0..height {
                    let rows = conv_rows(cin, row, y, height, ww);
                    let mut want = vec![f32::NAN; cout * ww];
                    conv_row_passes::<true>(&conv, &rows, ww, &mut want);
                    let mut got = vec![f32::NAN; cout * ww];
                    // SAFETY: checked above that the CPU has AVX2 and FMA
                    unsafe { conv_row_simd(&conv, &rows, ww, &mut got) };
                    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(
                        bits(&got),
                        bits(&want),
                        "{cout}x{cin} outputs, {ww} columns, row {y}"
                    );
                }
            }
        }
    }

    #[test]
    fn exp_is_within_3e_7_of_the_standard_library() {
        for k in -8700..=8800 {
            let x = k as f32 / 100.0;
            let (a, b) = (exp(x), x.exp());
            assert!(((a - b) / b).abs() <= 3e-7, "exp({x}) = {a}, want {b}");
        }
        assert!(exp(-1e4) > 0.0 && exp(1e4).is_finite());
    }

    #[test]
    fn a_manifest_entry_becomes_a_kernel_only_when_it_is_sound() {
        let k = RefineKernel::from_spec(&spec(5), Some(&filter()))
            .unwrap()
            .unwrap();
        assert_eq!(k.guide_channels(), 7);
        let other = KernelSpec {
            op: "cosine_cost".into(),
            ..spec(5)
        };
        assert_eq!(RefineKernel::from_spec(&other, None), Ok(None));
        // the filter's colour image without a filter, a filter without one, a bad radius
        assert!(RefineKernel::from_spec(&spec(5), None).is_err());
        let plain = KernelSpec {
            image_channels: Some(0),
            ..spec(5)
        };
        assert!(RefineKernel::from_spec(&plain, Some(&filter())).is_err());
        assert_eq!(
            RefineKernel::from_spec(&plain, None)
                .unwrap()
                .unwrap()
                .guide_channels(),
            4
        );
        let odd = GuidedFilterSpec {
            radius: 10,
            ..filter()
        };
        assert!(RefineKernel::from_spec(&spec(5), Some(&odd)).is_err());
        // classif1 must take conv1's channels to one
        let mut wrong = spec(5);
        wrong.classif1.as_mut().unwrap().shape = vec![1, 3, 3, 3];
        assert!(RefineKernel::from_spec(&wrong, None).is_err());
    }

    #[test]
    fn answers_do_not_depend_on_threads_and_bad_inputs_are_errors() {
        let k = RefineKernel::from_spec(&spec(5), Some(&filter()))
            .unwrap()
            .unwrap();
        let (h, w, hh, ww) = (10, 14, 30, 42);
        let logits: Vec<f32> = (0..2 * h * w)
            .map(|k| ((k * 13 % 17) as f32 - 8.0) / 2.0)
            .collect();
        let guide: Vec<f32> = (0..2 * 7 * hh * ww)
            .map(|k| (k * 7 % 23) as f32 / 22.0)
            .collect();
        let request = [1, 0];
        let one = k
            .compute(&logits, (h, w), &guide, (hh, ww), &request, 1)
            .unwrap();
        let three = k
            .compute(&logits, (h, w), &guide, (hh, ww), &request, 3)
            .unwrap();
        assert_eq!(one, three);
        assert_eq!(one.len(), 2 * hh * ww);
        assert!(one.iter().all(|v| (0.0..=1.0).contains(v)));
        // the planes read their own guide: swapping the guides swaps the answers
        let swapped = k
            .compute(&logits, (h, w), &guide, (hh, ww), &[0, 1], 2)
            .unwrap();
        assert_ne!(one, swapped);
        for bad in [
            k.compute(&logits[1..], (h, w), &guide, (hh, ww), &request, 1),
            k.compute(&logits, (h, w), &guide[1..], (hh, ww), &request, 1),
            k.compute(&logits, (h, w), &guide, (hh, ww), &[2, 0], 1),
            k.compute(&logits[..2], (1, 1), &guide[..21], (3, 1), &[0, 0], 1),
        ] {
            assert!(bad.is_err(), "{bad:?}");
        }
    }
}
