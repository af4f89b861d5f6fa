//! Mode heads on the CPU side: the CDF bins of quantized depth and the labels of selective depth.
//! Arithmetic is f32 in the same order as the reference pipeline (`bi3d_model.pipeline`), so the
//! two agree bit for bit on the same confidences.

/// Selective labels.
pub const LABEL_FARTHER: u8 = 0;
pub const LABEL_IN_RANGE: u8 = 1;
pub const LABEL_CLOSER: u8 = 2;
/// Quantized: a level an uncertainty bound made invalid.
pub const LEVEL_INVALID: u8 = 255;

use super::input::Crop;

/// Quantized depth (paper eqs. 5-6): confidences `[N, P]` of "closer than d_i" for N ascending planes
/// over P pixels -> per pixel the argmax bin of the CDF F = 1 - S with S_0 = 1 (d = 0) and
/// S_{N+1} = 0 (d = max), and that bin's midpoint disparity, over S as given: the paper's, or made
/// non-increasing over the planes first ([`running_min`]; `Cdf::Monotone`), so every bin mass is >= 0. Plane after
/// plane over every pixel, so that each pass reads two planes' rows in order: bin k's mass is
/// (1 - S_{k+1}) - (1 - S_k), in that order, and the first maximum wins (numpy argmax).
pub fn argmax_bins(conf: &[f32], planes: usize, midpoints: &[f32]) -> (Vec<u8>, Vec<f32>) {
    assert_eq!(midpoints.len(), planes + 1, "one midpoint per bin");
    let px = conf.len() / planes.max(1);
    let plane = |k: usize| &conf[k * px..(k + 1) * px];
    let mut best = vec![0u8; px];
    let mut best_mass = vec![f32::NEG_INFINITY; px];
    // one pass per bin; `s_k` and `s_k1` are S_k and S_{k+1} of a pixel
    fn pass(
        best: &mut [u8],
        best_mass: &mut [f32],
        k: u8,
        s_k: impl Fn(usize) -> f32,
        s_k1: impl Fn(usize) -> f32,
    ) {
        for (p, (b, m)) in best.iter_mut().zip(best_mass.iter_mut()).enumerate() {
            let mass = (1.0 - s_k1(p)) - (1.0 - s_k(p));
            if mass > *m {
                *m = mass;
                *b = k;
            }
        }
    }
    for k in 0..=planes {
        let (m, b) = (&mut best_mass[..], &mut best[..]);
        match (k, k == planes) {
            (0, true) => pass(b, m, 0, |_| 1.0, |_| 0.0),
            (0, false) => {
                let hi = plane(0);
                pass(b, m, 0, |_| 1.0, |p| hi[p])
            }
            (_, true) => {
                let lo = plane(k - 1);
                pass(b, m, k as u8, |p| lo[p], |_| 0.0)
            }
            _ => {
                let (lo, hi) = (plane(k - 1), plane(k));
                pass(b, m, k as u8, |p| lo[p], |p| hi[p])
            }
        }
    }
    let disp = best.iter().map(|&b| midpoints[b as usize]).collect();
    (best, disp)
}

/// `[N, P]` -> each plane's confidence no larger than any nearer plane's (exact: min only picks).
pub fn running_min(conf: &[f32], planes: usize, px: usize) -> Vec<f32> {
    let mut out = conf.to_vec();
    make_monotone(&mut out, planes, px);
    out
}

/// [`running_min`] in place.
pub fn make_monotone(conf: &mut [f32], planes: usize, px: usize) {
    for k in 1..planes {
        let (prev, cur) = conf.split_at_mut(k * px);
        let prev = &prev[(k - 1) * px..];
        for (c, p) in cur[..px].iter_mut().zip(prev) {
            *c = c.min(*p);
        }
    }
}

/// Planes `[N]` of padded size cropped to the image and made non-increasing in one pass: plane `i`'s
/// row is copied and held under plane `i − 1`'s (`[N][H·W]`, as [`running_min`] of the crops).
pub fn monotone_crop(padded: &[f32], planes: usize, crop: &Crop) -> Vec<f32> {
    let (w, px) = (crop.width, crop.width * crop.height);
    let hw = crop.padded_height * crop.padded_width;
    let mut out = vec![0f32; planes * px];
    for i in 0..planes {
        let (done, cur) = out.split_at_mut(i * px);
        let prev = done.get((i.max(1) - 1) * px..);
        for y in 0..crop.height {
            let src = i * hw + (crop.top + y) * crop.padded_width + crop.left;
            let row = &mut cur[y * w..(y + 1) * w];
            row.copy_from_slice(&padded[src..src + w]);
            if let (Some(prev), true) = (prev, i > 0) {
                for (c, &p) in row.iter_mut().zip(&prev[y * w..(y + 1) * w]) {
                    *c = c.min(p);
                }
            }
        }
    }
    out
}

/// Selective labels from the minimum and maximum confidence over the range: closer if it never drops
/// below 0.5, farther if it never reaches 0.5.
pub fn range_labels(cmin: &[f32], cmax: &[f32]) -> Vec<u8> {
    cmin.iter()
        .zip(cmax)
        .map(|(&lo, &hi)| {
            if hi < 0.5 {
                LABEL_FARTHER
            } else if lo >= 0.5 {
                LABEL_CLOSER
            } else {
                LABEL_IN_RANGE
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use bi3d_api::request::Cdf;

    /// [`argmax_bins`] by the CDF a request names, as the served quantized head computes it.
    fn quantize(conf: &[f32], planes: usize, midpoints: &[f32], cdf: Cdf) -> (Vec<u8>, Vec<f32>) {
        match cdf {
            Cdf::Paper => argmax_bins(conf, planes, midpoints),
            Cdf::Monotone => {
                let px = conf.len() / planes.max(1);
                argmax_bins(&running_min(conf, planes, px), planes, midpoints)
            }
        }
    }

    #[test]
    fn the_bins_plane_after_plane_are_the_per_pixel_argmax() {
        // 7 planes over 500 pixels of quarter steps (so masses tie) and a NaN: each pixel's first
        // largest mass, computed pixel by pixel as the reference does
        let (planes, px) = (7, 500);
        let conf: Vec<f32> = (0..planes * px)
            .map(|i| match (i * 7919) % 13 {
                12 => f32::NAN,
                v => (v % 5) as f32 * 0.25,
            })
            .collect();
        let mids: Vec<f32> = (0..=planes).map(|k| k as f32 * 3.0).collect();
        let (labels, disp) = argmax_bins(&conf, planes, &mids);
        for p in 0..px {
            let s = |k: usize| match k {
                0 => 1.0,
                k if k == planes + 1 => 0.0,
                k => conf[(k - 1) * px + p],
            };
            let (mut best, mut best_mass) = (0, f32::NEG_INFINITY);
            for k in 0..=planes {
                let mass = (1.0 - s(k + 1)) - (1.0 - s(k));
                if mass > best_mass {
                    (best, best_mass) = (k, mass);
                }
            }
            assert_eq!(labels[p] as usize, best, "pixel {p}");
            assert_eq!(disp[p], mids[best]);
        }
    }

    #[test]
    fn cdf_bins_by_hand() {
        // two pixels, planes 24, 48, 96: pixel 0 closer than 24 and 48 only; pixel 1 farther than all
        let conf = [0.9, 0.1, 0.8, 0.2, 0.1, 0.05];
        let mids = [12.0, 36.0, 72.0, 144.0];
        for cdf in [Cdf::Paper, Cdf::Monotone] {
            let (l, d) = quantize(&conf, 3, &mids, cdf);
            assert_eq!(l, vec![2, 0]);
            assert_eq!(d, vec![72.0, 12.0]);
            // one plane: closer iff C > 0.5 (ties go to the farther bin, as numpy's argmax does)
            let (l, _) = quantize(&[0.7, 0.3, 0.5], 1, &[5.0, 100.0], cdf);
            assert_eq!(l, vec![1, 0, 0]);
        }
    }

    #[test]
    fn a_pixel_closer_than_a_far_plane_but_farther_than_a_nearer_one() {
        // planes 24, 48, 96, 144: pixel 0 is "farther" than 48 (0.1) yet "closer" than 96 (0.95): the
        // paper's argmax puts it in the far-off bin 96-144 (mass 0.95 - 0.05 = 0.9 against 0.55 for
        // 0-24); made monotone it is farther than 96 too and lands in bin 0-24. Pixel 1 is monotone.
        let conf = [0.45, 0.9, 0.1, 0.8, 0.95, 0.6, 0.05, 0.1];
        let mids = [12.0, 36.0, 72.0, 120.0, 168.0];
        let (paper, _) = quantize(&conf, 4, &mids, Cdf::Paper);
        let (mono, d) = quantize(&conf, 4, &mids, Cdf::Monotone);
        assert_eq!(paper, vec![3, 3]);
        assert_eq!(mono, vec![0, 3]);
        assert_eq!(d, vec![12.0, 120.0]);
        assert_eq!(
            running_min(&conf, 4, 2),
            vec![0.45, 0.9, 0.1, 0.8, 0.1, 0.6, 0.05, 0.1]
        );
    }

    #[test]
    fn monotone_crops_are_the_running_minimum_of_the_crops() {
        // two planes of a 3x4 padded canvas holding a 2x2 image at its bottom right
        let crop = Crop::new(2, 2, (3, 4));
        let padded: Vec<f32> = (0..24).map(|i| ((i * 7) % 11) as f32 / 10.0).collect();
        let crops: Vec<f32> = (0..2)
            .flat_map(|i| crop.apply(&padded[i * 12..(i + 1) * 12]))
            .collect();
        assert_eq!(monotone_crop(&padded, 2, &crop), running_min(&crops, 2, 4));
    }

    #[test]
    fn labels() {
        assert_eq!(
            range_labels(&[0.6, 0.1, 0.2], &[0.9, 0.4, 0.8]),
            vec![LABEL_CLOSER, LABEL_FARTHER, LABEL_IN_RANGE]
        );
    }
}
