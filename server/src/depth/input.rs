//! Network input preparation: a decoded pair normalised as the bundle says, padded (top/left) to the
//! model's multiple, and the crop that takes results back to the image's size.

use std::sync::Arc;

use crate::codec::decode::RgbImage;
use crate::engine::bundle::InputSpec;

/// Where the image sits inside the padded network input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Crop {
    pub padded_height: usize,
    pub padded_width: usize,
    pub top: usize,
    pub left: usize,
    pub height: usize,
    pub width: usize,
}

impl Crop {
    pub fn new(height: u32, width: u32, padded: (u32, u32)) -> Crop {
        let (ph, pw) = (padded.0 as usize, padded.1 as usize);
        Crop {
            padded_height: ph,
            padded_width: pw,
            top: ph - height as usize,
            left: pw - width as usize,
            height: height as usize,
            width: width as usize,
        }
    }

    /// The image region of one padded `[H, W]` plane.
    pub fn apply<T: Copy>(&self, plane: &[T]) -> Vec<T> {
        let mut out = Vec::with_capacity(self.height * self.width);
        for y in self.top..self.top + self.height {
            let row = y * self.padded_width;
            out.extend_from_slice(&plane[row + self.left..row + self.left + self.width]);
        }
        out
    }
}

/// Normalised `[3, H, W]` network input with top/left padding (the reference pads after normalising).
pub fn to_network_input(img: &RgbImage, spec: &InputSpec, crop: &Crop) -> Arc<[f32]> {
    let (ph, pw) = (crop.padded_height, crop.padded_width);
    let mut out = vec![spec.pad.value; 3 * ph * pw];
    let w = img.width as usize;
    for c in 0..3 {
        let (mean, std) = (spec.mean[c], spec.std[c]);
        let plane = &mut out[c * ph * pw..(c + 1) * ph * pw];
        for y in 0..img.height as usize {
            let dst =
                &mut plane[(y + crop.top) * pw + crop.left..(y + crop.top) * pw + crop.left + w];
            let src = &img.pixels[y * w * 3..(y + 1) * w * 3];
            for (x, d) in dst.iter_mut().enumerate() {
                *d = (src[x * 3 + c] - mean) / std;
            }
        }
    }
    out.into()
}

/// Source samples `(i0, i1, weight of i1)` of an `s`-times upsampling of `n` samples, on pixel
/// centres, the edge sample repeated (the Python reference's `upscale._axis`).
fn upsample_axis(n: usize, s: u32) -> Vec<(usize, usize, f32)> {
    let last = n.saturating_sub(1) as f64;
    (0..n * s as usize)
        .map(|o| {
            let src = (o as f64 + 0.5) / s as f64 - 0.5;
            let lo = src.floor();
            let f = (src - lo) as f32;
            (
                lo.clamp(0.0, last) as usize,
                (lo + 1.0).clamp(0.0, last) as usize,
                f,
            )
        })
        .collect()
}

/// The image upsampled `s` times (bilinear on pixel centres; rows first, then columns, each as
/// `a·(1−f) + b·f` in f32, as `bi3d_model.upscale.upsample` does).
pub fn upsample(img: &RgbImage, s: u32) -> RgbImage {
    let (h, w) = (img.height as usize, img.width as usize);
    let (sh, sw) = (h * s as usize, w * s as usize);
    let mut rows = vec![0f32; sh * w * 3];
    for (oy, &(i0, i1, f)) in upsample_axis(h, s).iter().enumerate() {
        let a = &img.pixels[i0 * w * 3..(i0 + 1) * w * 3];
        let b = &img.pixels[i1 * w * 3..(i1 + 1) * w * 3];
        for ((d, &a), &b) in rows[oy * w * 3..(oy + 1) * w * 3].iter_mut().zip(a).zip(b) {
            *d = a * (1.0 - f) + b * f;
        }
    }
    let xs = upsample_axis(w, s);
    let mut pixels = vec![0f32; sh * sw * 3];
    for oy in 0..sh {
        let row = &rows[oy * w * 3..(oy + 1) * w * 3];
        let dst = &mut pixels[oy * sw * 3..(oy + 1) * sw * 3];
        for (ox, &(j0, j1, f)) in xs.iter().enumerate() {
            for c in 0..3 {
                dst[ox * 3 + c] = row[j0 * 3 + c] * (1.0 - f) + row[j1 * 3 + c] * f;
            }
        }
    }
    RgbImage {
        width: sw as u32,
        height: sh as u32,
        pixels,
    }
}

/// A `[s·height, s·width]` plane back to `[height, width]`: the mean of each `s`×`s` block (at
/// factor 1 the plane itself, not a copy).
pub fn box_down(plane: Vec<f32>, height: usize, width: usize, s: u32) -> Vec<f32> {
    let s = s as usize;
    if s == 1 {
        return plane;
    }
    let sw = width * s;
    let mut out = vec![0f32; height * width];
    for y in 0..height {
        let o = &mut out[y * width..(y + 1) * width];
        for dy in 0..s {
            let row = &plane[(y * s + dy) * sw..(y * s + dy + 1) * sw];
            for (x, v) in o.iter_mut().enumerate() {
                *v += row[x * s..(x + 1) * s].iter().sum::<f32>();
            }
        }
    }
    let n = (s * s) as f32;
    out.iter_mut().for_each(|v| *v /= n);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn upsampling_interpolates_between_pixel_centres_and_box_down_inverts_it_on_average() {
        // one row: 0 and 1 -> x2 samples at -0.25, 0.25, 0.75, 1.25 (edges repeated)
        let img = RgbImage {
            width: 2,
            height: 1,
            pixels: vec![0.0, 0.0, 0.0, 1.0, 1.0, 1.0],
        };
        let up = upsample(&img, 2);
        assert_eq!((up.width, up.height), (4, 2));
        let red: Vec<f32> = up.pixels.iter().step_by(3).copied().collect();
        assert_eq!(&red[..4], &[0.0, 0.25, 0.75, 1.0]);
        assert_eq!(&red[..4], &red[4..], "both rows sample the one source row");
        assert_eq!(box_down(red, 1, 2, 2), vec![0.125, 0.875]);
        assert_eq!(box_down(vec![1.0, 2.0, 3.0, 4.0], 1, 1, 2), vec![2.5]);
        let three = upsample(&img, 3);
        assert_eq!((three.width, three.height), (6, 3));
    }

    #[test]
    fn pads_top_left_after_normalising_and_crops_back() {
        let img = RgbImage {
            width: 2,
            height: 1,
            pixels: vec![1.0, 0.5, 0.0, 0.0, 0.0, 0.0],
        };
        let spec: InputSpec = serde_json::from_value(serde_json::json!({
            "color": "RGB", "layout": "NCHW", "mean": [0.5, 0.5, 0.5], "std": [0.5, 0.5, 0.5],
            "pad": {"multiple": 3, "side": "top_left", "value": 0.0, "min_height": 3, "min_width": 3}
        }))
        .unwrap();
        let crop = Crop::new(1, 2, (3, 3));
        assert_eq!((crop.top, crop.left), (2, 1));
        let t = to_network_input(&img, &spec, &crop);
        // channel 0: row 2 holds [pad, 1.0, -1.0]
        assert_eq!(&t[6..9], &[0.0, 1.0, -1.0]);
        assert_eq!(&t[..6], &[0.0; 6]);
        assert_eq!(crop.apply(&t[..9]), vec![1.0, -1.0]);
    }
}
