//! The aggregated head (`head=sgm`): semi-global aggregation over the binary head's monotone plane
//! confidences (Hirschmüller, PAMI 2008, with Bi3D's plane probabilities as the matching cost).
//!
//! Over N ascending planes, C_i = P(d > d_i) made non-increasing is a survival function; the mass of
//! the bin between two planes (the quantization bins [0, d_1], ..., [d_N, max]) is a probability and
//! its negative log a cost. Costs are aggregated along 4 or 8 scanlines with a penalty P1 for a
//! one-bin change and P2 (lowered across colour edges) for a jump; the winner bin of the summed costs
//! and a parabola through its neighbours give the disparity. The arithmetic is integer (16-bit, so a
//! SIMD register holds 16 bins) and matches the reference `bi3d_model.aggregate` bit for bit on the
//! same confidences; the cost's logarithm is the mass's exponent plus a polynomial of its mantissa in
//! float32, evaluated the same way on both sides.
//!
//! Work: a cost pass (rows in parallel, the table lookups eight at a time with AVX2), two sweeps in
//! parallel (top-down: left-to-right, down and the two down diagonals; bottom-up: the mirrors), each
//! summing its paths per pixel, and a winner pass over the sum (rows in parallel). Each sweep reads the
//! cost volume once and writes one sum; the volumes are pooled between requests.

use std::sync::{Arc, Mutex, OnceLock};

use bi3d_api::aggregate::{Fill, SgmParams};

use crate::codec::decode::RgbImage;

const SENTINEL: i16 = i16::MAX;

/// The aggregated head's answer at the image's size.
#[derive(Debug, Clone)]
pub struct Aggregated {
    /// The winner bin of each pixel (0 = farther than the first plane).
    pub bins: Vec<u16>,
    /// Disparity, px (pixels that failed a check filled as the parameters say).
    pub disparity: Vec<f32>,
    /// Pixels that failed the uniqueness or left-right check (before the fill).
    pub invalid: Vec<bool>,
}

/// log2(1 + f) on [0, 1) as f·(A1 + f·(A2 + f·(A3 + f·A4))) (least squares, within 2e-4: 0.004 cost
/// units at 32 units a nat). The reference evaluates the same polynomial in the same order.
const LOG2_POLY: [f32; 4] = [1.438_548_2, -0.678_091_2, 0.323_649_9, -0.084_296_81];

/// The cost rule and the penalties in units: built once per parameter set.
#[derive(Debug, Clone)]
pub struct CostTable {
    /// −ln 2 · scale: cost units per unit of log2 of the mass.
    units_per_log2: f32,
    max_cost: i16,
    p1: i16,
    /// P2 by colour difference 0..255.
    p2: [i16; 256],
}

impl CostTable {
    pub fn new(params: &SgmParams) -> CostTable {
        let max_cost = params.units(params.max_cost) as i16;
        let (p1, p2) = (params.units(params.p1), params.units(params.p2));
        let mut table = [p2 as i16; 256];
        if params.tau > 0.0 {
            for (g, t) in table.iter_mut().enumerate() {
                let v = (p2 as f64 / (1.0 + g as f64 / params.tau) + 0.5).floor();
                *t = v.max(p1 as f64) as i16;
            }
        }
        CostTable {
            units_per_log2: (-std::f64::consts::LN_2 * params.scale as f64) as f32,
            max_cost,
            p1: p1 as i16,
            p2: table,
        }
    }

    /// The cost of a bin of mass `m`: min(floor(−ln m · scale + 0.5), max cost), ln from the exponent
    /// and [`LOG2_POLY`] of the mantissa (float32); zero and negative masses cost the most.
    #[inline(always)]
    fn cost(&self, m: f32) -> i16 {
        let bits = m.to_bits();
        if (bits as i32) <= 0 {
            return self.max_cost;
        }
        let e = ((bits >> 23) & 0xff) as i32 - 127;
        let f = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000) - 1.0;
        let [a1, a2, a3, a4] = LOG2_POLY;
        let log2 = e as f32 + f * (a1 + f * (a2 + f * (a3 + f * a4)));
        let c = (log2 * self.units_per_log2 + 0.5).floor();
        c.clamp(0.0, self.max_cost as f32) as i16
    }
}

/// The cost table of a parameter set, built once per process (a bundle has one set).
pub fn cost_table(params: &SgmParams) -> std::sync::Arc<CostTable> {
    static TABLES: Mutex<Vec<(SgmParams, Arc<CostTable>)>> = Mutex::new(Vec::new());
    let mut tables = TABLES.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((_, t)) = tables.iter().find(|(p, _)| p == params) {
        return t.clone();
    }
    let t = Arc::new(CostTable::new(params));
    tables.push((*params, t.clone()));
    t
}

/// The largest colour difference between two pixels (0..255): round(255 * max_c |a_c - b_c|).
#[inline(always)]
fn colour_step(px: &[f32], a: usize, b: usize) -> usize {
    let d = (px[3 * a] - px[3 * b])
        .abs()
        .max((px[3 * a + 1] - px[3 * b + 1]).abs())
        .max((px[3 * a + 2] - px[3 * b + 2]).abs());
    ((d * 255.0 + 0.5).floor() as usize).min(255)
}

/// One scanline step: L = cost + min(prev, prev±1 + P1, min(prev) + P2) - min(prev), into `out`
/// (padded like `prev`: one sentinel each side), added to `sum` (`ADD`) or written to it (the
/// pixel's first path); returns min(L).
#[inline(always)]
fn step<const ADD: bool>(
    cost: &[i16],
    prev: &[i16],
    prev_min: i16,
    p1: i16,
    p2: i16,
    out: &mut [i16],
    sum: &mut [i16],
) -> i16 {
    let k = cost.len();
    let (lo, mid, hi) = (&prev[..k], &prev[1..k + 1], &prev[2..k + 2]);
    let jump = prev_min + p2;
    let mut new_min = SENTINEL;
    for (((((&c, &l), &m), &h), o), s) in cost
        .iter()
        .zip(lo)
        .zip(mid)
        .zip(hi)
        .zip(out[1..k + 1].iter_mut())
        .zip(sum[..k].iter_mut())
    {
        let best = m.min(l.min(h).saturating_add(p1)).min(jump);
        let v = c + best - prev_min;
        *o = v;
        *s = if ADD { *s + v } else { v };
        new_min = new_min.min(v);
    }
    new_min
}

/// One direction's running state over a row: L of each pixel (padded with a zero pixel each side, so
/// a path's first pixel takes its cost) and its minimum.
struct RowState {
    l: Vec<i16>,
    min: Vec<i16>,
}

impl RowState {
    fn new(width: usize, kp: usize) -> RowState {
        let mut l = vec![0i16; (width + 2) * kp];
        for px in l.chunks_exact_mut(kp) {
            px[0] = SENTINEL;
            px[kp - 1] = SENTINEL;
        }
        RowState {
            l,
            min: vec![0; width + 2],
        }
    }
}

/// Pixels a block of the cost row holds: their costs (`BLOCK·K` values) stay in L2 while each plane's
/// confidences are read along the row.
const BLOCK: usize = 1024;

/// Costs of one bin for `above.len()` pixels (masses `above - below`) into `out`.
#[inline(always)]
fn bin_costs(table: &CostTable, above: &[f32], below: &[f32], out: &mut [i32]) {
    for ((o, &a), &b) in out.iter_mut().zip(above).zip(below) {
        *o = table.cost(a - b) as i32;
    }
}

/// [`bin_costs`] eight pixels at a time with AVX2; the same float32 operations in the same order.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn bin_costs_avx2(table: &CostTable, above: &[f32], below: &[f32], out: &mut [i32]) {
    use std::arch::x86_64::*;
    let n = above.len().min(below.len()).min(out.len());
    let lanes = n / 8 * 8;
    let [a1, a2, a3, a4] = LOG2_POLY.map(|a| _mm256_set1_ps(a));
    let zero = _mm256_setzero_si256();
    let one = _mm256_set1_ps(1.0);
    let half = _mm256_set1_ps(0.5);
    let k = _mm256_set1_ps(table.units_per_log2);
    let cmax = _mm256_set1_epi32(table.max_cost as i32);
    let mantissa = _mm256_set1_epi32(0x007f_ffff);
    let exponent_one = _mm256_set1_epi32(0x3f80_0000);
    let byte = _mm256_set1_epi32(0xff);
    let bias = _mm256_set1_epi32(127);
    for j in (0..lanes).step_by(8) {
        // SAFETY: j + 8 <= n, within all three slices.
        unsafe {
            let m = _mm256_sub_ps(
                _mm256_loadu_ps(above.as_ptr().add(j)),
                _mm256_loadu_ps(below.as_ptr().add(j)),
            );
            let bits = _mm256_castps_si256(m);
            let positive = _mm256_cmpgt_epi32(bits, zero);
            let e = _mm256_sub_epi32(_mm256_and_si256(_mm256_srli_epi32::<23>(bits), byte), bias);
            let f = _mm256_sub_ps(
                _mm256_castsi256_ps(_mm256_or_si256(
                    _mm256_and_si256(bits, mantissa),
                    exponent_one,
                )),
                one,
            );
            let p = _mm256_add_ps(a3, _mm256_mul_ps(f, a4));
            let p = _mm256_add_ps(a2, _mm256_mul_ps(f, p));
            let p = _mm256_add_ps(a1, _mm256_mul_ps(f, p));
            let log2 = _mm256_add_ps(_mm256_cvtepi32_ps(e), _mm256_mul_ps(f, p));
            let c = _mm256_floor_ps(_mm256_add_ps(_mm256_mul_ps(log2, k), half));
            let c = _mm256_max_ps(c, _mm256_setzero_ps());
            let c = _mm256_min_epi32(_mm256_cvttps_epi32(c), cmax);
            // zero and negative masses cost the most
            let c = _mm256_blendv_epi8(cmax, c, positive);
            _mm256_storeu_si256(out.as_mut_ptr().add(j) as *mut __m256i, c);
        }
    }
    bin_costs(
        table,
        &above[lanes..n],
        &below[lanes..n],
        &mut out[lanes..n],
    );
}

/// Planes a pass over a row reads together: few enough streams for the hardware prefetcher.
const GROUP: usize = 8;

/// Row `y`'s bin costs `[W·K]` from the monotone confidences `[N][H·W]`: a few planes at a time, a
/// block of pixels at a time, each plane's row read in order and its costs written into the bins.
#[inline(always)]
fn cost_row(
    conf: &[f32],
    y: usize,
    (height, width, k): (usize, usize, usize),
    table: &CostTable,
    out: &mut [i16],
) {
    let pixels = height * width;
    let n = k - 1;
    let row = |b: usize| &conf[b * pixels + y * width..b * pixels + (y + 1) * width];
    let ones = [1.0f32; BLOCK];
    let zeros = [0.0f32; BLOCK];
    let mut costs = [0i32; BLOCK];
    #[cfg(target_arch = "x86_64")]
    let avx2 = std::arch::is_x86_feature_detected!("avx2");
    for g in (0..k).step_by(GROUP) {
        for x0 in (0..width).step_by(BLOCK) {
            let len = BLOCK.min(width - x0);
            let block = &mut out[x0 * k..(x0 + len) * k];
            for b in g..(g + GROUP).min(k) {
                let above = if b == 0 {
                    &ones[..len]
                } else {
                    &row(b - 1)[x0..x0 + len]
                };
                let below = if b < n {
                    &row(b)[x0..x0 + len]
                } else {
                    &zeros[..len]
                };
                #[cfg(target_arch = "x86_64")]
                if avx2 {
                    // SAFETY: the CPU has AVX2 (checked above).
                    unsafe { bin_costs_avx2(table, above, below, &mut costs[..len]) };
                } else {
                    bin_costs(table, above, below, &mut costs[..len]);
                }
                #[cfg(not(target_arch = "x86_64"))]
                bin_costs(table, above, below, &mut costs[..len]);
                for (j, &c) in costs[..len].iter().enumerate() {
                    block[j * k + b] = c as i16;
                }
            }
        }
    }
}

/// The cost volume `[H·W·K]`, rows in parallel (both sweeps read it).
fn cost_volume(conf: &[f32], dims: (usize, usize, usize), table: &CostTable) -> Vec<i16> {
    let (height, width, k) = dims;
    let mut cost = volume(height * width * k);
    let rows_per = height.div_ceil(threads()).max(1);
    std::thread::scope(|s| {
        for (i, part) in cost.chunks_mut(rows_per * width * k).enumerate() {
            s.spawn(move || {
                for (r, row) in part.chunks_mut(width * k).enumerate() {
                    cost_row(conf, i * rows_per + r, dims, table, row);
                }
            });
        }
    });
    cost
}

/// A sweep over the rows in one vertical direction (`down`: top to bottom), writing the sum of its
/// paths into `sum` ([H·W·K]): the horizontal path in the direction rows are scanned (left to right
/// going down, right to left going up), the vertical path, and with `diagonals` the two diagonals.
#[inline(always)]
fn sweep(
    cost: &[i16],
    image: &[f32],
    dims: (usize, usize, usize),
    table: &CostTable,
    down: bool,
    diagonals: bool,
    sum: &mut [i16],
) {
    let (height, width, k) = dims;
    let kp = k + 2;
    let p1 = table.p1;
    let dirs: &[isize] = if diagonals { &[0, -1, 1] } else { &[0] };
    let mut prev: Vec<RowState> = dirs.iter().map(|_| RowState::new(width, kp)).collect();
    let mut next: Vec<RowState> = dirs.iter().map(|_| RowState::new(width, kp)).collect();
    let mut horiz = [RowState::new(0, kp), RowState::new(0, kp)];
    for r in 0..height {
        let y = if down { r } else { height - 1 - r };
        let py = if down { y.wrapping_sub(1) } else { y + 1 };
        let cost = &cost[y * width * k..(y + 1) * width * k];
        let sums = &mut sum[y * width * k..(y + 1) * width * k];
        let mut h_min = 0i16;
        horiz[0].l[1..kp - 1].fill(0);
        for i in 0..width {
            // going down, left to right; going up, right to left
            let x = if down { i } else { width - 1 - i };
            let p = y * width + x;
            let c = &cost[x * k..(x + 1) * k];
            let s = &mut sums[x * k..(x + 1) * k];
            // horizontal: predecessor x - 1 (down) or x + 1 (up)
            let hp = if i == 0 {
                table.p2[0]
            } else {
                let q = if down { p - 1 } else { p + 1 };
                table.p2[colour_step(image, p, q)]
            };
            let [a, b] = &mut horiz;
            h_min = step::<false>(c, &a.l, h_min, p1, hp, &mut b.l, s);
            horiz.swap(0, 1);
            // vertical and diagonals: predecessors (x, py), (x - 1, py), (x + 1, py)
            for (d, &dx) in dirs.iter().enumerate() {
                let qx = x as isize + dx; // the predecessor's column
                let inside = r > 0 && qx >= 0 && (qx as usize) < width;
                // outside: the padded row's zero pixel, so the path starts here with the cost
                let (slot, p2) = if inside {
                    let q = py * width + qx as usize;
                    ((qx + 1) as usize, table.p2[colour_step(image, p, q)])
                } else {
                    (0, table.p2[0])
                };
                let pv = &prev[d].l[slot * kp..(slot + 1) * kp];
                let pm = prev[d].min[slot];
                let o = &mut next[d];
                let out = &mut o.l[(x + 1) * kp..(x + 2) * kp];
                o.min[x + 1] = step::<true>(c, pv, pm, p1, p2, out, s);
            }
        }
        std::mem::swap(&mut prev, &mut next);
    }
}

/// A sweep, dispatched to AVX2 where the CPU has it (the loops over the bins vectorise 16 bins a
/// register there).
fn sweep_fast(
    cost: &[i16],
    image: &[f32],
    dims: (usize, usize, usize),
    table: &CostTable,
    down: bool,
    diagonals: bool,
    sum: &mut [i16],
) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2")]
        unsafe fn avx2(
            cost: &[i16],
            image: &[f32],
            dims: (usize, usize, usize),
            table: &CostTable,
            down: bool,
            diagonals: bool,
            sum: &mut [i16],
        ) {
            sweep(cost, image, dims, table, down, diagonals, sum)
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { avx2(cost, image, dims, table, down, diagonals, sum) };
        }
    }
    sweep(cost, image, dims, table, down, diagonals, sum)
}

/// Aggregated-cost volumes kept between requests: a fresh volume of tens of MB costs more in page
/// faults than its sweep does. At most two are kept, the largest needed last, each at most
/// [`POOLED_VOLUME_BYTES`].
static VOLUMES: Mutex<Vec<Vec<i16>>> = Mutex::new(Vec::new());

/// The largest volume kept for the next request: 128 MiB holds 65 planes at 1280x768 (a KITTI frame
/// takes 62 MB). A larger one costs more in its sweep than in its page faults (1080p: 287 MB in a
/// request of tens of seconds), and kept it would hold the resident set up by gigabytes after a
/// large request (two 3840x2304 volumes: 2.3 GB).
const POOLED_VOLUME_BYTES: usize = 128 << 20;

/// A volume of `len` values (its content is whatever it held: every sweep writes all of it).
fn volume(len: usize) -> Vec<i16> {
    let mut pool = VOLUMES.lock().unwrap_or_else(|e| e.into_inner());
    let pick = pool
        .iter()
        .position(|v| v.capacity() >= len)
        .or(if pool.is_empty() { None } else { Some(0) });
    let mut v = pick.map(|i| pool.swap_remove(i)).unwrap_or_default();
    drop(pool);
    v.resize(len, 0);
    v
}

fn give_back(v: Vec<i16>) {
    if v.capacity() * std::mem::size_of::<i16>() > POOLED_VOLUME_BYTES {
        return;
    }
    let mut pool = VOLUMES.lock().unwrap_or_else(|e| e.into_inner());
    pool.push(v);
    if pool.len() > 2 {
        pool.sort_by_key(|v| std::cmp::Reverse(v.capacity()));
        pool.truncate(2);
    }
}

/// Threads for the row-parallel passes.
fn threads() -> usize {
    static N: OnceLock<usize> = OnceLock::new();
    *N.get_or_init(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
            .min(8)
    })
}

/// The winner bin (first of least cost) and the parabola's sub-bin disparity of one pixel.
#[inline(always)]
fn winner(s: &[i16], mids: &[f32]) -> (usize, f32) {
    let k = s.len();
    let mut best = 0;
    for b in 1..k {
        if s[b] < s[best] {
            best = b;
        }
    }
    if best == 0 || best == k - 1 {
        return (best, mids[best]);
    }
    let (sm, s0, sp) = (s[best - 1] as f32, s[best] as f32, s[best + 1] as f32);
    let den = sm - 2.0 * s0 + sp;
    let delta = if den > 0.0 {
        (sm - sp) / (2.0 * den)
    } else {
        0.0
    };
    let half = (mids[best + 1] - mids[best - 1]) * 0.5;
    (best, mids[best] + delta * half)
}

/// A bin two or more from the winner within `percent` % of its cost.
fn not_unique(s: &[i16], best: usize, percent: u32) -> bool {
    let s1 = s[best] as i64;
    let s2 = s
        .iter()
        .enumerate()
        .filter(|(b, _)| b.abs_diff(best) > 1)
        .map(|(_, &v)| v as i64)
        .min();
    s2.is_some_and(|s2| 100 * (s2 - s1) < percent as i64 * s1)
}

/// The aggregated head on monotone confidences `conf` `[N][H·W]` at ascending `planes` (px), with
/// the bins' midpoints `mids` (N + 1); `image` is the left view at the same size.
pub fn aggregate(
    conf: &[f32],
    planes: &[u32],
    mids: &[f32],
    image: &RgbImage,
    params: &SgmParams,
    table: &CostTable,
) -> Aggregated {
    let (height, width) = (image.height as usize, image.width as usize);
    let pixels = height * width;
    let n = planes.len();
    let k = n + 1;
    assert_eq!(conf.len(), n * pixels, "one confidence per plane and pixel");
    assert_eq!(mids.len(), k, "one midpoint per bin");
    let dims = (height, width, k);
    let diagonals = params.paths == 8;
    let cost = cost_volume(conf, dims, table);
    let mut down = volume(pixels * k);
    let mut up = volume(pixels * k);
    std::thread::scope(|s| {
        let (image, cost) = (&image.pixels[..], &cost[..]);
        let d = &mut down;
        s.spawn(move || sweep_fast(cost, image, dims, table, true, diagonals, d));
        sweep_fast(cost, image, dims, table, false, diagonals, &mut up);
    });
    give_back(cost);
    let mut bins = vec![0u16; pixels];
    let mut disparity = vec![0f32; pixels];
    let mut invalid = vec![false; pixels];
    let per = height.div_ceil(threads()).max(1) * width;
    std::thread::scope(|s| {
        let sweeps = (&down[..], &up[..]);
        let chunks = bins
            .chunks_mut(per)
            .zip(disparity.chunks_mut(per))
            .zip(invalid.chunks_mut(per));
        for (i, ((b, d), inv)) in chunks.enumerate() {
            s.spawn(move || winner_rows(sweeps, i * per / width, dims, mids, params, (b, d, inv)));
        }
    });
    give_back(down);
    give_back(up);
    if invalid.iter().any(|&v| v) {
        match params.fill {
            Fill::Auc if n > 1 => {
                let step = (planes[1] - planes[0]) as f32;
                let d0 = planes[0] as f32;
                for p in (0..pixels).filter(|&p| invalid[p]) {
                    let sum: f32 = (0..n).map(|i| conf[i * pixels + p]).sum();
                    disparity[p] = sum * step + d0 - 0.5 * step;
                }
            }
            _ => fill_background(&mut disparity, &invalid, width),
        }
    }
    Aggregated {
        bins,
        disparity,
        invalid,
    }
}

/// The winner pass over rows from `y0` on (as many as `out` holds): each pixel's summed costs of both
/// sweeps, its winner bin and disparity, and the checks.
fn winner_rows(
    (down, up): (&[i16], &[i16]),
    y0: usize,
    (_, width, k): (usize, usize, usize),
    mids: &[f32],
    params: &SgmParams,
    (bins, disparity, invalid): (&mut [u16], &mut [f32], &mut [bool]),
) {
    let mut row = vec![0i16; width * k];
    for r in 0..bins.len() / width {
        let span = (y0 + r) * width * k..(y0 + r + 1) * width * k;
        for ((t, &a), &b) in row.iter_mut().zip(&down[span.clone()]).zip(&up[span]) {
            *t = a + b;
        }
        let px = r * width..(r + 1) * width;
        let (b, d, inv) = (
            &mut bins[px.clone()],
            &mut disparity[px.clone()],
            &mut invalid[px],
        );
        for x in 0..width {
            let sx = &row[x * k..(x + 1) * k];
            let (best, disp) = winner(sx, mids);
            b[x] = best as u16;
            d[x] = disp;
            if params.uniqueness > 0 && not_unique(sx, best, params.uniqueness) {
                inv[x] = true;
            }
        }
        if params.lr_max_diff > 0.0 {
            lr_check(&row, width, k, mids, d, inv, params.lr_max_diff as f32);
        }
    }
}

/// Marks pixels of one row whose right-view winner disagrees: the right pixel x_r's cost at bin b is
/// the left pixel x_r + round(mid_b)'s (`row`: the row's summed costs).
fn lr_check(
    row: &[i16],
    width: usize,
    k: usize,
    mids: &[f32],
    disparity: &[f32],
    invalid: &mut [bool],
    max_diff: f32,
) {
    let shifts: Vec<usize> = mids.iter().map(|m| (m + 0.5).floor() as usize).collect();
    let right: Vec<f32> = (0..width)
        .map(|xr| {
            let mut best = (i32::MAX, 0usize);
            for (b, &sh) in shifts.iter().enumerate() {
                let x = xr + sh;
                if x < width {
                    let v = row[x * k + b] as i32;
                    if v < best.0 {
                        best = (v, b);
                    }
                }
            }
            mids[best.1]
        })
        .collect();
    for x in 0..width {
        let xr = x as i64 - (disparity[x] + 0.5).floor() as i64;
        if xr >= 0 && (disparity[x] - right[xr as usize]).abs() > max_diff {
            invalid[x] = true;
        }
    }
}

/// Each invalid pixel takes the smaller of its nearest valid neighbours on the row.
fn fill_background(disparity: &mut [f32], invalid: &[bool], width: usize) {
    for (d, inv) in disparity.chunks_mut(width).zip(invalid.chunks(width)) {
        let orig = d.to_vec();
        let mut left = vec![f32::INFINITY; width];
        let mut last = f32::INFINITY;
        for x in 0..width {
            if !inv[x] {
                last = orig[x];
            }
            left[x] = last;
        }
        let mut last = f32::INFINITY;
        for x in (0..width).rev() {
            if !inv[x] {
                last = orig[x];
            } else if left[x].is_finite() || last.is_finite() {
                d[x] = left[x].min(last);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> SgmParams {
        SgmParams {
            p1: 0.5,
            p2: 4.0,
            paths: 8,
            tau: 0.0,
            scale: 32,
            max_cost: 9.0,
            uniqueness: 0,
            lr_max_diff: 0.0,
            fill: Fill::Auc,
        }
    }

    fn image(w: u32, h: u32) -> RgbImage {
        RgbImage {
            width: w,
            height: h,
            pixels: vec![0.5; (w * h * 3) as usize],
        }
    }

    #[test]
    fn the_cost_table_is_minus_log_mass() {
        let p = params();
        let t = CostTable::new(&p);
        assert_eq!(t.cost(1.0), 0);
        assert_eq!(t.cost(0.0), 288);
        assert_eq!(t.cost(-0.1), 288);
        // -ln(0.5) * 32 = 22.18
        assert_eq!(t.cost(0.5), 22);
        // the polynomial's logarithm: within a unit of the exact cost everywhere
        for i in 1..1000 {
            let m = i as f32 / 1000.0;
            let exact = (-(m as f64).ln() * 32.0 + 0.5).floor() as i16;
            assert!((t.cost(m) - exact).abs() <= 1, "{m}");
        }
        // tiny and subnormal masses cost the most
        assert_eq!(t.cost(1e-30), 288);
        assert_eq!(t.cost(f32::from_bits(1)), 288);
    }

    #[test]
    fn the_simd_costs_are_the_scalar_ones() {
        let t = CostTable::new(&params());
        let above: Vec<f32> = (0..1000)
            .map(|i| 1.0 - (i as f32 / 997.0).powi(3))
            .collect();
        let below: Vec<f32> = (0..1000)
            .map(|i| 1.0 - ((i + 3) as f32 / 997.0).powi(2))
            .collect();
        let mut scalar = vec![0; 1000];
        bin_costs(&t, &above, &below, &mut scalar);
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            let mut simd = vec![0; 1000];
            // SAFETY: the CPU has AVX2 (checked).
            unsafe { bin_costs_avx2(&t, &above, &below, &mut simd) };
            assert_eq!(simd, scalar);
        }
        assert!(scalar.contains(&288) && scalar.iter().any(|&c| c < 100));
    }

    #[test]
    fn a_confident_pixel_takes_its_bin_and_a_guess_takes_its_neighbours() {
        // planes 0, 3, 6, 9 (bins [0,0] [0,3] [3,6] [6,9] [9,12]); 3x2 image: every pixel sure its
        // disparity is in [3, 6] but the middle of the top row, which has no idea (flat curve)
        let planes = [0u32, 3, 6, 9];
        let mids = bi3d_api::planes::bin_midpoints(&planes, 12);
        let (w, h) = (3usize, 2usize);
        let sure = [1.0f32, 1.0, 0.0, 0.0];
        let mut conf = vec![0f32; 4 * w * h];
        for i in 0..4 {
            for p in 0..w * h {
                conf[i * w * h + p] = if p == 1 {
                    1.0 - 0.2 * (i + 1) as f32
                } else {
                    sure[i]
                };
            }
        }
        let out = aggregate(
            &conf,
            &planes,
            &mids,
            &image(3, 2),
            &params(),
            &CostTable::new(&params()),
        );
        assert!(out.bins.iter().all(|&b| b == 2), "{:?}", out.bins);
        for d in &out.disparity {
            assert!((d - 4.5).abs() <= 1.5, "{d}");
        }
        assert!(out.invalid.iter().all(|v| !v));
    }

    #[test]
    fn the_parabola_moves_toward_the_cheaper_neighbour() {
        let mids = [0.0, 1.5, 4.5, 7.5, 10.5];
        let (b, d) = winner(&[100, 40, 10, 20, 100], &mids);
        assert_eq!(b, 2);
        // (40 - 20) / (2 * (40 - 20 + 20)) = 0.25 of half the neighbours' distance (3)
        assert!((d - (4.5 + 0.25 * 3.0)).abs() < 1e-6, "{d}");
        assert_eq!(winner(&[5, 9, 9, 9, 9], &mids), (0, 0.0));
    }

    #[test]
    fn uniqueness_and_background_fill() {
        assert!(not_unique(&[10, 50, 11, 50, 50], 0, 20));
        assert!(!not_unique(&[10, 11, 50, 50, 50], 0, 20));
        let mut d = vec![5.0, 9.0, 2.0, 7.0];
        fill_background(&mut d, &[false, true, false, true], 4);
        assert_eq!(d, vec![5.0, 2.0, 2.0, 2.0]);
    }
}
