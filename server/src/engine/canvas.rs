//! SegNet's input built by the server: the plane-sweep canvas and its matching cues, which the
//! bundle's `segnet` graph otherwise assembles itself from the features and the pair's matching
//! cost before its first convolution (`kernel: {op: plane_sweep_cues, …}` of the trunk's
//! `segnet_canvas` graph, which runs the same network on the canvas).
//!
//! What the graph does there is data movement: a zero-padded copy of the left features, the right
//! features shifted by each plane's shift, 65 rows gathered from the matching cost (a third of them
//! kept, the rest reduced to eight band maxima) and one mean-absolute-difference cue. On ONNX
//! Runtime's and OpenVINO's generic Gather, Pad, Concat and Reduce kernels that was a fifth to a
//! third of a plane on a 2-core CPU; here it is one pass over each output row, rows over threads.
//! It serves the host stage hand-off; a device-resident run keeps the `segnet` graph, which builds
//! the canvas where the features are.

use super::cost::{median, rows_by_image_row, spread, KernelSpec};

/// Where one (plane, row) of the canvas reads: a feature channel's row of the plane's pair, and the
/// matching cost's row at a cue offset (at the plane's shift).
struct Rows<'a> {
    left: &'a dyn Fn(usize) -> &'a [f32],
    right: &'a dyn Fn(usize) -> &'a [f32],
    cost: &'a dyn Fn(i64) -> &'a [f32],
}

/// The canvas `[P, 2C + local + 1 + groups, h, w + max_shift]` of plane `p` (request `q`, shift `s`,
/// clamped to `0..=max_shift`), column `j`, row `y`, in channel order:
/// - `0..C`: left feature `j` of request `q` (0 for `j >= w`);
/// - `C..2C`: right feature `j - s` (0 where that column does not exist);
/// - the next `local`: the matching cost of request `q` at channel `d_hi - s + offsets[k]` (0 for
///   `j >= w`);
/// - one: `mean|l - r| / (mean|l| + mean|r| + eps)` over the two halves above, per column;
/// - per group `[a, b)`: the maximum of the cost at the channels of `offsets[a..b]` (0 for `j >= w`).
#[derive(Debug, Clone, PartialEq)]
pub struct CanvasKernel {
    /// Feature channels C (the manifest's `feature_channels`).
    pub features: usize,
    pub max_shift: usize,
    pub d_hi: i64,
    /// The matching cost's channels, `d_hi - d_lo + 1`.
    pub cost_channels: usize,
    pub offsets: Vec<i64>,
    pub local: usize,
    pub groups: Vec<[usize; 2]>,
    pub eps: f32,
}

impl CanvasKernel {
    /// The kernel of a canvas graph's `kernel` entry for features of `features` channels: `Ok(None)`
    /// for an op this server does not know (the trunk's `segnet` graph runs), an error for a
    /// `plane_sweep_cues` entry that is incomplete or gathers outside the cost.
    pub fn from_spec(spec: &KernelSpec, features: usize) -> Result<Option<CanvasKernel>, String> {
        if spec.op != "plane_sweep_cues" {
            return Ok(None);
        }
        let (
            Some(max_shift),
            Some(d_lo),
            Some(d_hi),
            Some(eps),
            Some(offsets),
            Some(local),
            Some(groups),
        ) = (
            spec.max_shift,
            spec.d_lo,
            spec.d_hi,
            spec.eps,
            spec.offsets.clone(),
            spec.local,
            spec.groups.clone(),
        )
        else {
            return Err(
                "kernel plane_sweep_cues needs max_shift, d_lo, d_hi, eps, offsets, local and groups"
                    .into(),
            );
        };
        if !(eps.is_finite() && eps > 0.0) || d_lo > d_hi || features == 0 {
            return Err(format!(
                "kernel plane_sweep_cues: eps {eps} must be finite and positive, d_lo {d_lo} must not exceed d_hi {d_hi}"
            ));
        }
        if local > offsets.len() || groups.iter().any(|&[a, b]| a >= b || b > offsets.len()) {
            return Err(format!(
                "kernel plane_sweep_cues: local {local} and groups {groups:?} must lie within the {} offsets",
                offsets.len()
            ));
        }
        let (Some(&lo), Some(&hi)) = (offsets.iter().min(), offsets.iter().max()) else {
            return Err("kernel plane_sweep_cues: no offsets".into());
        };
        let Ok(max_shift) = usize::try_from(max_shift) else {
            return Err(format!(
                "kernel plane_sweep_cues: max_shift {max_shift} is negative"
            ));
        };
        // every plane shift 0..=max_shift finds each offset's channel d_hi - shift + o in the cost
        if d_hi - max_shift as i64 + lo < 0 || d_hi + hi > d_hi - d_lo {
            return Err(format!(
                "kernel plane_sweep_cues: offsets {lo}..{hi} at shifts 0..{max_shift} reach outside the cost's disparities {d_lo}..{d_hi}"
            ));
        }
        Ok(Some(CanvasKernel {
            features,
            max_shift,
            d_hi,
            cost_channels: (d_hi - d_lo + 1) as usize,
            offsets,
            local,
            groups,
            eps: eps as f32,
        }))
    }

    /// The canvas's channels.
    pub fn channels(&self) -> usize {
        2 * self.features + self.local + 1 + self.groups.len()
    }

    /// The canvas of `request.len()` planes over `r` pairs' features `[r, C, h, w]` (`left`,
    /// `right`) and matching cost `[r, D, h, w]`, as `[P, channels, h, w + max_shift]`, on up to
    /// `threads` threads.
    #[allow(clippy::too_many_arguments)]
    pub fn compute(
        &self,
        left: &[f32],
        right: &[f32],
        cost: &[f32],
        [r, h, w]: [usize; 3],
        request: &[i64],
        shift: &[i64],
        threads: usize,
    ) -> Result<Vec<f32>, String> {
        let (c, nd) = (self.features, self.cost_channels);
        if left.len() != r * c * h * w
            || right.len() != left.len()
            || cost.len() != r * nd * h * w
            || request.len() != shift.len()
        {
            return Err(format!(
                "canvas: {} left, {} right and {} cost values for {r} pairs of {c}x{h}x{w} features and {nd} cost channels, {} requests and {} shifts",
                left.len(),
                right.len(),
                cost.len(),
                request.len(),
                shift.len()
            ));
        }
        if let Some(q) = request.iter().find(|&&q| q < 0 || q as usize >= r) {
            return Err(format!("canvas: plane request {q} is not one of {r} pairs"));
        }
        let (p, cin, wc) = (request.len(), self.channels(), w + self.max_shift);
        let mut out = vec![0f32; p * cin * h * wc];
        if out.is_empty() {
            return Ok(out);
        }
        // each (plane, row) owns its cin output rows, one in each channel's plane
        let mut rows = rows_by_image_row(&mut out, cin, h, wc);
        spread(&mut rows, threads, |first, chunk| {
            // the difference cue's channel sums, one set per thread
            let mut sums = [vec![0f32; wc], vec![0f32; wc], vec![0f32; wc]];
            for (n, outs) in chunk.iter_mut().enumerate() {
                let (i, y) = ((first + n) / h, (first + n) % h);
                let q = request[i] as usize;
                let s = shift[i].clamp(0, self.max_shift as i64) as usize;
                let feature = |ch: usize| {
                    let at = ((q * c + ch) * h + y) * w;
                    at..at + w
                };
                let cost_row = |o: i64| {
                    let d = (self.d_hi - s as i64 + o) as usize;
                    let at = ((q * nd + d) * h + y) * w;
                    &cost[at..at + w]
                };
                let rows = Rows {
                    left: &|ch| &left[feature(ch)],
                    right: &|ch| &right[feature(ch)],
                    cost: &cost_row,
                };
                self.row(outs, s, w, &rows, &mut sums);
            }
        });
        Ok(out)
    }

    /// One row of every channel of one plane (`outs`: its `channels()` rows of `w + max_shift`,
    /// zero-filled), at shift `s`, from `src`'s rows (`sums`: three rows of scratch).
    fn row(
        &self,
        outs: &mut [&mut [f32]],
        s: usize,
        w: usize,
        src: &Rows<'_>,
        sums: &mut [Vec<f32>; 3],
    ) {
        let (left, right, cost_row) = (src.left, src.right, src.cost);
        let c = self.features;
        let (l, rest) = outs.split_at_mut(c);
        let (r, cues) = rest.split_at_mut(c);
        for ch in 0..c {
            l[ch][..w].copy_from_slice(left(ch));
            r[ch][s..s + w].copy_from_slice(right(ch));
        }
        let (local, rest) = cues.split_at_mut(self.local);
        for (o, &off) in local.iter_mut().zip(&self.offsets) {
            o[..w].copy_from_slice(cost_row(off));
        }
        let (diff, bands) = rest.split_first_mut().expect("one difference cue");
        // mean|l - r| / (mean|l| + mean|r| + eps), the sums over channels in the graph's order
        let [sd, sl, sr] = sums;
        for v in [&mut *sd, &mut *sl, &mut *sr] {
            v.fill(0.0);
        }
        for ch in 0..c {
            for (((d, a), b), (lv, rv)) in sd
                .iter_mut()
                .zip(sl.iter_mut())
                .zip(sr.iter_mut())
                .zip(l[ch].iter().zip(r[ch].iter()))
            {
                *d += (lv - rv).abs();
                *a += lv.abs();
                *b += rv.abs();
            }
        }
        let inv = 1.0 / c as f32;
        for (((o, d), a), b) in diff.iter_mut().zip(&*sd).zip(&*sl).zip(&*sr) {
            *o = (d * inv) / (a * inv + b * inv + self.eps);
        }
        for (o, &[a, b]) in bands.iter_mut().zip(&self.groups) {
            let o = &mut o[..w];
            o.copy_from_slice(cost_row(self.offsets[a]));
            for &off in &self.offsets[a + 1..b] {
                for (m, v) in o.iter_mut().zip(cost_row(off)) {
                    *m = m.max(*v);
                }
            }
        }
    }
}

/// The kernel with the trunk's canvas graph against the trunk's `segnet` graph, on the same
/// features and matching cost (`bi3d-bench`'s row, and the parity test).
#[derive(Debug, Clone)]
pub struct CanvasCheck {
    /// The canvas's shape `[P, Cin, h, w + max_shift]`.
    pub canvas: [usize; 4],
    /// Median time of a run, ms: the `segnet` graph (gathers and network), the canvas graph on the
    /// kernel's canvas, and the kernel, on the engine's provider and kernel threads.
    pub segnet_ms: f64,
    pub canvas_graph_ms: f64,
    pub kernel_ms: f64,
    /// Largest difference of a logit between the two ways.
    pub max_abs_diff: f32,
}

impl super::Engine {
    /// Runs the first trunk's `segnet` graph and its canvas graph on the kernel's canvas over the
    /// same pseudo-random features of `h x w` feature pixels (the matching cost from them by the
    /// server's cost kernel) at `planes` shifts spread over 0..=max_shift, `runs` times each after
    /// one unmeasured run, with the engine's provider on host memory. `None` when no trunk has a
    /// canvas graph whose canvas this server builds.
    pub fn canvas_check(
        &self,
        planes: usize,
        h: usize,
        w: usize,
        runs: usize,
    ) -> Result<Option<CanvasCheck>, super::EngineError> {
        use super::runtime::{self, SessionConfig};
        use ort::value::TensorRef;
        let m = &self.bundle.manifest;
        let c = m.feature_channels as usize;
        let found = m.trunks.values().find_map(|t| {
            let cg = t.segnet_canvas.as_ref()?;
            let kernel = CanvasKernel::from_spec(m.graphs[cg].kernel.as_ref()?, c).ok()??;
            let cost = m.graphs[t.pair_graph.as_ref()?].kernel.as_ref()?;
            let cost = super::cost::CosineCost::from_spec(cost).ok()??;
            Some((t, cg, kernel, cost))
        });
        let Some((trunk, cg, kernel, cost)) = found else {
            return Ok(None);
        };
        let e = |x: ort::Error| super::EngineError::Runtime(format!("canvas check: {x}"));
        let cfg = SessionConfig {
            device_resident: false,
            ..self.sessions.clone()
        };
        let session = |g: &str| {
            runtime::build_session(&self.env, &self.bundle.graph_path(g), &m.graphs[g], &cfg)
        };
        let (mut segnet, mut canvas_graph) = (session(&trunk.segnet)?, session(cg)?);
        let pads = trunk.left_border.is_some();
        let cost_input = trunk.pair_inputs.first().cloned().unwrap_or_default();
        let shape = [1, c, h, w];
        let n = c * h * w;
        let left = super::cost::pseudo_features(n, h * w, 5);
        let right = super::cost::pseudo_features(n, h * w, 9);
        let threads = self.sessions.kernel_threads;
        let pair = cost.compute(&left, &right, shape, threads);
        let s = kernel.max_shift;
        let request = vec![0i64; planes];
        let shift: Vec<i64> = (0..planes)
            .map(|i| (i * s / planes.saturating_sub(1).max(1)) as i64)
            .collect();
        let pad = vec![0i64; planes];
        let canvas_shape = [planes, kernel.channels(), h, w + s];
        let logits =
            |o: &ort::session::SessionOutputs<'_>| -> Result<Vec<f32>, super::EngineError> {
                Ok(o["logits"]
                    .try_extract_tensor::<f32>()
                    .map_err(e)?
                    .1
                    .to_vec())
            };
        let (mut seg_ms, mut graph_ms, mut kernel_ms) = (Vec::new(), Vec::new(), Vec::new());
        let mut max_abs_diff = 0f32;
        for i in 0..=runs.max(1) {
            let t = std::time::Instant::now();
            let mut inputs = ort::inputs![
                "left_features" => TensorRef::from_array_view((shape, &left[..])).map_err(e)?,
                "right_features" => TensorRef::from_array_view((shape, &right[..])).map_err(e)?,
                "plane_request" => TensorRef::from_array_view(([planes], &request[..])).map_err(e)?,
                "plane_shift" => TensorRef::from_array_view(([planes], &shift[..])).map_err(e)?,
                cost_input.as_str() => TensorRef::from_array_view(([1, kernel.cost_channels, h, w], &pair[..])).map_err(e)?,
            ];
            if pads {
                inputs.push((
                    "plane_pad_left".into(),
                    TensorRef::from_array_view(([planes], &pad[..]))
                        .map_err(e)?
                        .into(),
                ));
            }
            let theirs = logits(&segnet.run(inputs).map_err(e)?)?;
            let seg_t = t.elapsed();
            let t = std::time::Instant::now();
            let canvas = kernel
                .compute(&left, &right, &pair, [1, h, w], &request, &shift, threads)
                .map_err(super::EngineError::Runtime)?;
            let kernel_t = t.elapsed();
            let t = std::time::Instant::now();
            let mut inputs = ort::inputs![
                "canvas" => TensorRef::from_array_view((canvas_shape, &canvas[..])).map_err(e)?,
            ];
            if pads {
                inputs.push((
                    "plane_shift".into(),
                    TensorRef::from_array_view(([planes], &shift[..]))
                        .map_err(e)?
                        .into(),
                ));
                inputs.push((
                    "plane_pad_left".into(),
                    TensorRef::from_array_view(([planes], &pad[..]))
                        .map_err(e)?
                        .into(),
                ));
            }
            let ours = logits(&canvas_graph.run(inputs).map_err(e)?)?;
            let graph_t = t.elapsed();
            if theirs.len() != ours.len() || ours.len() != planes * h * w {
                return Err(super::EngineError::Runtime(format!(
                    "canvas check: graph {} gave {} logits, graph {cg} on the kernel's canvas {}",
                    trunk.segnet,
                    theirs.len(),
                    ours.len()
                )));
            }
            max_abs_diff = ours
                .iter()
                .zip(&theirs)
                .map(|(a, b)| (a - b).abs())
                .fold(max_abs_diff, f32::max);
            if i > 0 {
                seg_ms.push(seg_t.as_secs_f64() * 1e3);
                graph_ms.push(graph_t.as_secs_f64() * 1e3);
                kernel_ms.push(kernel_t.as_secs_f64() * 1e3);
            }
        }
        Ok(Some(CanvasCheck {
            canvas: canvas_shape,
            segnet_ms: median(seg_ms),
            canvas_graph_ms: median(graph_ms),
            kernel_ms: median(kernel_ms),
            max_abs_diff,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> KernelSpec {
        KernelSpec {
            op: "plane_sweep_cues".into(),
            output: "canvas".into(),
            max_shift: Some(4),
            d_lo: Some(-2),
            d_hi: Some(6),
            eps: Some(1e-6),
            offsets: Some(vec![-1, 0, 1, -2, 2]),
            local: Some(3),
            groups: Some(vec![[3, 4], [4, 5]]),
            ..Default::default()
        }
    }

    #[test]
    fn the_canvas_holds_what_its_spec_says() {
        let k = CanvasKernel::from_spec(&spec(), 2).unwrap().unwrap();
        assert_eq!(k.channels(), 2 * 2 + 3 + 1 + 2);
        let (r, c, h, w, nd) = (2, 2, 3, 5, 9);
        let val = |t: usize, n: usize| ((n * 7 + t * 13) % 11) as f32 / 5.0 - 1.0;
        let left: Vec<f32> = (0..r * c * h * w).map(|n| val(1, n)).collect();
        let right: Vec<f32> = (0..r * c * h * w).map(|n| val(2, n)).collect();
        let cost: Vec<f32> = (0..r * nd * h * w).map(|n| val(3, n)).collect();
        let (request, shift) = ([1i64, 0, 1], [0i64, 3, 9]);
        let out = k
            .compute(&left, &right, &cost, [r, h, w], &request, &shift, 2)
            .unwrap();
        let (cin, wc) = (k.channels(), w + 4);
        assert_eq!(out.len(), 3 * cin * h * wc);
        for (p, (&q, &s)) in request.iter().zip(&shift).enumerate() {
            let (q, s) = (q as usize, s.clamp(0, 4) as usize);
            for y in 0..h {
                for j in 0..wc {
                    let at = |ch: usize| out[((p * cin + ch) * h + y) * wc + j];
                    let f = |t: &[f32], ch: usize, x: usize| t[((q * c + ch) * h + y) * w + x];
                    let l = |ch| if j < w { f(&left, ch, j) } else { 0.0 };
                    let rv = |ch| {
                        if j >= s && j - s < w {
                            f(&right, ch, j - s)
                        } else {
                            0.0
                        }
                    };
                    let cv = |o: i64| {
                        if j < w {
                            cost[((q * nd + (6 - s as i64 + o) as usize) * h + y) * w + j]
                        } else {
                            0.0
                        }
                    };
                    for ch in 0..c {
                        assert_eq!(at(ch), l(ch));
                        assert_eq!(at(c + ch), rv(ch));
                    }
                    for (k, o) in [-1, 0, 1].into_iter().enumerate() {
                        assert_eq!(at(2 * c + k), cv(o));
                    }
                    let mean = |g: &dyn Fn(usize) -> f32| (0..c).map(g).sum::<f32>() / c as f32;
                    let want = mean(&|ch| (l(ch) - rv(ch)).abs())
                        / (mean(&|ch| l(ch).abs()) + mean(&|ch| rv(ch).abs()) + 1e-6);
                    assert!((at(2 * c + 3) - want).abs() <= 1e-6 * want.abs().max(1.0));
                    assert_eq!(at(2 * c + 4), cv(-2));
                    assert_eq!(at(2 * c + 5), cv(2));
                }
            }
        }
        assert!(k
            .compute(&left, &right, &cost, [r, h, w], &[2], &[0], 1)
            .is_err());
    }

    #[test]
    fn specs_that_gather_outside_the_cost_are_refused() {
        let other = KernelSpec {
            op: "census".into(),
            ..spec()
        };
        assert_eq!(CanvasKernel::from_spec(&other, 2), Ok(None));
        for bad in [
            KernelSpec {
                d_hi: Some(5),
                ..spec()
            },
            KernelSpec {
                max_shift: Some(5),
                ..spec()
            },
            KernelSpec {
                groups: Some(vec![[4, 6]]),
                ..spec()
            },
            KernelSpec {
                local: Some(6),
                ..spec()
            },
            KernelSpec {
                offsets: None,
                ..spec()
            },
            KernelSpec {
                eps: Some(0.0),
                ..spec()
            },
        ] {
            assert!(CanvasKernel::from_spec(&bad, 2).is_err(), "{bad:?}");
        }
    }
}
