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

#[cfg(test)]
mod tests {
    use super::*;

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
