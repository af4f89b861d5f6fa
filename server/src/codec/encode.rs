//! Encoding results: 8/16-bit PNG data products (mask, level index, KITTI disparity), colour
//! pictures for people, lossless float32 `.npy`.

use std::io::Cursor;

use image::{DynamicImage, ImageBuffer, ImageFormat, Luma, Rgb};

/// 8-bit single-channel PNG.
pub fn png_gray8(width: usize, height: usize, data: Vec<u8>) -> Vec<u8> {
    let img = ImageBuffer::<Luma<u8>, _>::from_raw(width as u32, height as u32, data)
        .expect("buffer matches its size");
    write_png(DynamicImage::ImageLuma8(img))
}

/// 16-bit single-channel PNG.
pub fn png_gray16(width: usize, height: usize, data: Vec<u16>) -> Vec<u8> {
    let img = ImageBuffer::<Luma<u16>, _>::from_raw(width as u32, height as u32, data)
        .expect("buffer matches its size");
    write_png(DynamicImage::ImageLuma16(img))
}

pub fn png_rgb8(width: usize, height: usize, data: Vec<u8>) -> Vec<u8> {
    let img = ImageBuffer::<Rgb<u8>, _>::from_raw(width as u32, height as u32, data)
        .expect("buffer matches its size");
    write_png(DynamicImage::ImageRgb8(img))
}

fn write_png(img: DynamicImage) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), ImageFormat::Png)
        .expect("PNG encoding into memory cannot fail");
    out
}

/// KITTI disparity PNG encoding: value = round(d·256) as uint16, 0 = no disparity. A valid disparity
/// below 1/256 px is stored as 1 so that it stays distinguishable from "none".
pub fn kitti_disparity(disparity: &[f32]) -> Vec<u16> {
    disparity
        .iter()
        .map(|&d| {
            if d.is_finite() {
                (d.max(0.0) * 256.0).round().clamp(1.0, 65535.0) as u16
            } else {
                0
            }
        })
        .collect()
}

/// REP 118 16UC1 depth: millimetres, 0 = no depth (unknown, out of range, or beyond 65.535 m).
pub fn depth_mm(depth_m: &[f32]) -> Vec<u16> {
    depth_m
        .iter()
        .map(|&z| {
            let mm = (z as f64 * 1000.0).round();
            if z.is_finite() && (1.0..=65535.0).contains(&mm) {
                mm as u16
            } else {
                0
            }
        })
        .collect()
}

/// Portable float map (Middlebury's disparity format): `Pf`, width height, scale −1 (little-endian),
/// then float32 rows from the bottom row to the top.
pub fn pfm(width: usize, height: usize, data: &[f32]) -> Vec<u8> {
    let header = format!("Pf\n{width} {height}\n-1.0\n");
    let mut out = Vec::with_capacity(header.len() + data.len() * 4);
    out.extend_from_slice(header.as_bytes());
    for row in data.chunks_exact(width.max(1)).rev() {
        for v in row {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Binary little-endian PLY of coloured points: x y z float32, red green blue uint8.
pub fn ply(points: &[[f32; 3]], colors: &[[u8; 3]], comment: &str) -> Vec<u8> {
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment {comment}\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        points.len()
    );
    let mut out = Vec::with_capacity(header.len() + points.len() * 15);
    out.extend_from_slice(header.as_bytes());
    for (p, c) in points.iter().zip(colors) {
        for v in p {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(c);
    }
    out
}

/// NumPy `.npy` (format 1.0) of a little-endian float32 array.
pub fn npy_f32(shape: &[usize], data: &[f32]) -> Vec<u8> {
    let dims = match shape.len() {
        1 => format!("({},)", shape[0]),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {dims}, }}");
    // magic (6) + version (2) + header length (2) + header, padded with spaces to a multiple of 64, ending in \n
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * 4);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// A turbo-like colour ramp (dark blue = far / low, dark red = near / high), piecewise linear.
pub const RAMP: [(f32, [f32; 3]); 9] = [
    (0.000, [48.0, 18.0, 59.0]),
    (0.125, [65.0, 85.0, 205.0]),
    (0.250, [56.0, 150.0, 250.0]),
    (0.375, [26.0, 210.0, 210.0]),
    (0.500, [80.0, 245.0, 120.0]),
    (0.625, [175.0, 245.0, 55.0]),
    (0.750, [245.0, 190.0, 50.0]),
    (0.875, [235.0, 95.0, 25.0]),
    (1.000, [122.0, 4.0, 3.0]),
];

pub fn ramp(t: f32) -> [u8; 3] {
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let i = RAMP
        .iter()
        .position(|(x, _)| *x >= t)
        .unwrap_or(RAMP.len() - 1)
        .max(1);
    let (x0, c0) = RAMP[i - 1];
    let (x1, c1) = RAMP[i];
    let f = (t - x0) / (x1 - x0);
    [0, 1, 2].map(|k| (c0[k] + f * (c1[k] - c0[k])).round() as u8)
}

/// Colours disparities over [lo, hi] with the ramp.
pub fn colorize(values: &[f32], lo: f32, hi: f32) -> Vec<u8> {
    let span = (hi - lo).max(1e-6);
    values.iter().flat_map(|&v| ramp((v - lo) / span)).collect()
}

/// The binary geo-fence over the input: closer pixels tinted red, farther ones blue, on a dimmed
/// grey copy of the left image.
pub fn fence_overlay(left_rgb8: &[u8], closer: &[bool]) -> Vec<u8> {
    let mut out = Vec::with_capacity(left_rgb8.len());
    for (p, &c) in left_rgb8.chunks_exact(3).zip(closer) {
        let g = (p[0] as f32 * 0.299 + p[1] as f32 * 0.587 + p[2] as f32 * 0.114) * 0.6;
        let tint = if c {
            [255.0, 40.0, 40.0]
        } else {
            [30.0, 70.0, 160.0]
        };
        out.extend(tint.iter().map(|t| (0.45 * g + 0.55 * t).round() as u8));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_header_is_aligned_and_readable() {
        let b = npy_f32(&[2, 3], &[0.0, 1.0, 2.0, 3.0, 4.0, 5.5]);
        assert_eq!(&b[..8], b"\x93NUMPY\x01\x00");
        let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hl) % 64, 0);
        let header = std::str::from_utf8(&b[10..10 + hl]).unwrap();
        assert!(header.contains("'shape': (2, 3)") && header.ends_with('\n'));
        assert_eq!(&b[10 + hl + 20..], &5.5f32.to_le_bytes());
    }

    #[test]
    fn kitti_encoding() {
        assert_eq!(
            kitti_disparity(&[f32::NAN, 0.0, 1.5, 300.0]),
            vec![0, 1, 384, 65535]
        );
    }

    #[test]
    fn png_round_trip() {
        let p = png_gray16(3, 1, vec![0, 256, 65535]);
        let img = image::load_from_memory(&p).unwrap().into_luma16();
        assert_eq!(img.as_raw(), &vec![0, 256, 65535]);
        assert_eq!(ramp(0.0), [48, 18, 59]);
        assert_eq!(ramp(1.0), [122, 4, 3]);
    }
}
