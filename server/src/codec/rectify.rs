//! Rectifying a raw pair with its cameras' calibration ([`bi3d_api::cameras`]): each camera's map
//! (where every rectified pixel samples the raw image) is built once per calibration and size and
//! kept in a bounded cache ([`Rectifier`]); a pair is resampled through its two maps (bilinear;
//! outside the raw image, black). The rectified pictures have the raw pictures' size.

use std::sync::{Arc, Mutex};

use bi3d_api::cameras::{Camera, StereoCameras};
use bi3d_api::RequestError;

use super::decode::RgbImage;

/// Where each rectified pixel samples the raw image, px, row-major (NaN: behind the camera).
pub struct RectifyMap {
    pub width: u32,
    pub height: u32,
    source: Vec<[f32; 2]>,
}

/// Rows in parallel: one chunk of rows per thread the machine has (at most `rows`).
fn by_rows<T: Send>(out: &mut [T], width: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    let rows = out.len() / width.max(1);
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(rows.max(1));
    let per = rows.div_ceil(threads).max(1);
    std::thread::scope(|s| {
        for (i, chunk) in out.chunks_mut(per * width).enumerate() {
            let f = &f;
            s.spawn(move || f(i * per, chunk));
        }
    });
}

impl RectifyMap {
    /// The map of `camera` for rectified pictures of `width` x `height`.
    pub fn build(camera: &Camera, width: u32, height: u32) -> RectifyMap {
        let inv_p = camera.inverse_projection();
        let w = width as usize;
        let mut source = vec![[0f32; 2]; w * height as usize];
        by_rows(&mut source, w, |first_row, chunk| {
            for (i, s) in chunk.iter_mut().enumerate() {
                let (u, v) = ((i % w) as f64, (first_row + i / w) as f64);
                *s = match camera.source_of(&inv_p, u, v) {
                    Some((x, y)) => [x as f32, y as f32],
                    None => [f32::NAN; 2],
                };
            }
        });
        RectifyMap {
            width,
            height,
            source,
        }
    }

    /// Bytes the map holds.
    pub fn bytes(&self) -> usize {
        self.source.len() * std::mem::size_of::<[f32; 2]>()
    }

    /// Where rectified pixel (u, v) samples the raw image.
    pub fn source(&self, u: u32, v: u32) -> [f32; 2] {
        self.source[v as usize * self.width as usize + u as usize]
    }

    /// Resamples a raw image of `channels` samples a pixel (`stride` samples a row): bilinear,
    /// black outside it. `to` turns an interpolated sample back into the pixel type.
    pub fn remap<T: Copy + Default + Send + Sync + Into<f32>>(
        &self,
        data: &[T],
        (width, height): (u32, u32),
        stride: usize,
        channels: usize,
        to: impl Fn(f32) -> T + Sync,
    ) -> Vec<T> {
        let (w, h) = (width as usize, height as usize);
        let mut out = vec![T::default(); self.source.len() * channels];
        if w == 0 || h == 0 {
            return out;
        }
        let row = self.width as usize * channels;
        by_rows(&mut out, row, |first_row, chunk| {
            let at = first_row * self.width as usize;
            let pixels = chunk.len() / channels;
            for (o, &[sx, sy]) in chunk
                .chunks_exact_mut(channels)
                .zip(&self.source[at..at + pixels])
            {
                if !(sx >= 0.0 && sy >= 0.0 && sx <= (w - 1) as f32 && sy <= (h - 1) as f32) {
                    continue;
                }
                let (x0, y0) = (sx.floor() as usize, sy.floor() as usize);
                let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
                let (fx, fy) = (sx - x0 as f32, sy - y0 as f32);
                for (c, o) in o.iter_mut().enumerate() {
                    let px = |x: usize, y: usize| data[y * stride + x * channels + c].into();
                    let top = px(x0, y0) * (1.0 - fx) + px(x1, y0) * fx;
                    let bottom = px(x0, y1) * (1.0 - fx) + px(x1, y1) * fx;
                    *o = to(top * (1.0 - fy) + bottom * fy);
                }
            }
        });
        out
    }
}

/// The two maps of one rig at one size.
pub struct PairMaps {
    pub left: RectifyMap,
    pub right: RectifyMap,
}

impl PairMaps {
    pub fn build(cameras: &StereoCameras, (width, height): (u32, u32)) -> PairMaps {
        std::thread::scope(|s| {
            let right = s.spawn(|| RectifyMap::build(&cameras.right, width, height));
            let left = RectifyMap::build(&cameras.left, width, height);
            PairMaps {
                left,
                right: right.join().expect("building a map does not panic"),
            }
        })
    }

    fn bytes(&self) -> usize {
        self.left.bytes() + self.right.bytes()
    }
}

struct Entry {
    cameras: Arc<StereoCameras>,
    size: (u32, u32),
    maps: Arc<PairMaps>,
    used: u64,
}

/// Rectifies pairs, keeping the maps of the calibrations used most recently within `max_bytes`
/// (a map larger than that is built for its pair and not kept).
pub struct Rectifier {
    max_bytes: usize,
    cache: Mutex<(Vec<Entry>, u64)>,
}

/// What the cache holds (for the metrics): maps, bytes, and lookups answered from it and not.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CacheState {
    pub maps: usize,
    pub bytes: usize,
}

impl Rectifier {
    pub fn new(max_bytes: usize) -> Rectifier {
        Rectifier {
            max_bytes,
            cache: Mutex::new((Vec::new(), 0)),
        }
    }

    pub fn state(&self) -> CacheState {
        let cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
        CacheState {
            maps: cache.0.len(),
            bytes: cache.0.iter().map(|e| e.maps.bytes()).sum(),
        }
    }

    /// The maps of `cameras` at `size`: from the cache, or built (and kept). True when built.
    pub fn maps(&self, cameras: &Arc<StereoCameras>, size: (u32, u32)) -> (Arc<PairMaps>, bool) {
        {
            let mut cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
            let (entries, clock) = &mut *cache;
            *clock += 1;
            if let Some(e) = entries.iter_mut().find(|e| {
                e.size == size && (Arc::ptr_eq(&e.cameras, cameras) || e.cameras == *cameras)
            }) {
                e.used = *clock;
                return (e.maps.clone(), false);
            }
        }
        // built outside the lock: other pairs are rectified meanwhile
        let maps = Arc::new(PairMaps::build(cameras, size));
        if maps.bytes() <= self.max_bytes {
            let mut cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
            let (entries, clock) = &mut *cache;
            if !entries
                .iter()
                .any(|e| e.size == size && e.cameras == *cameras)
            {
                while entries.iter().map(|e| e.maps.bytes()).sum::<usize>() + maps.bytes()
                    > self.max_bytes
                {
                    let oldest = (0..entries.len())
                        .min_by_key(|&i| entries[i].used)
                        .expect("over the limit with a map to spare");
                    entries.swap_remove(oldest);
                }
                entries.push(Entry {
                    cameras: cameras.clone(),
                    size,
                    maps: maps.clone(),
                    used: *clock,
                });
            }
        }
        (maps, true)
    }

    /// The raw pair rectified with `cameras` (the pictures the calibration is for: its size, when
    /// it names one). True when the maps were built for it.
    pub fn rectify(
        &self,
        cameras: &Arc<StereoCameras>,
        left: RgbImage,
        right: RgbImage,
    ) -> Result<(RgbImage, RgbImage, bool), RequestError> {
        let size = (left.width, left.height);
        if let Some((w, h)) = cameras.size() {
            if (w, h) != size {
                return Err(RequestError::Calibration(format!(
                    "the cameras are calibrated for {w}x{h} pictures, the pair is {}x{}: rectify the pictures the calibration was made for",
                    size.0, size.1
                )));
            }
        }
        let (maps, built) = self.maps(cameras, size);
        let remap = |map: &RectifyMap, image: &RgbImage| RgbImage {
            width: map.width,
            height: map.height,
            pixels: map.remap(&image.pixels, size, size.0 as usize * 3, 3, |v| v),
        };
        let (l, r) = std::thread::scope(|s| {
            let r = s.spawn(|| remap(&maps.right, &right));
            (
                remap(&maps.left, &left),
                r.join().expect("remapping does not panic"),
            )
        });
        Ok((l, r, built))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bi3d_api::cameras::DistortionModel;

    fn camera(d: &[f64], tx: f64) -> Camera {
        Camera::new(
            "cam",
            (64, 48),
            DistortionModel::PlumbBob,
            d,
            &[50.0, 0.0, 31.5, 0.0, 50.0, 23.5, 0.0, 0.0, 1.0],
            &[],
            &[
                50.0, 0.0, 31.5, tx, 0.0, 50.0, 23.5, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
        )
        .unwrap()
    }

    fn picture(seed: u32) -> RgbImage {
        RgbImage {
            width: 64,
            height: 48,
            pixels: (0..64 * 48 * 3)
                .map(|i| ((i as u32 * 7 + seed) % 251) as f32 / 251.0)
                .collect(),
        }
    }

    #[test]
    fn an_undistorted_camera_maps_every_pixel_onto_itself() {
        let m = RectifyMap::build(&camera(&[], 0.0), 64, 48);
        for v in 0..48 {
            for u in 0..64 {
                let [x, y] = m.source(u, v);
                assert!((x - u as f32).abs() < 1e-4 && (y - v as f32).abs() < 1e-4);
            }
        }
        let img: Vec<u8> = (0..64 * 48).map(|i| (i % 251) as u8).collect();
        let same = m.remap(&img, (64, 48), 64, 1, |v| v.round() as u8);
        assert_eq!(same, img);
    }

    #[test]
    fn maps_are_kept_within_the_cache_and_sizes_are_checked() {
        let rig = |k1: f64| {
            Arc::new(StereoCameras::new(camera(&[k1], 0.0), camera(&[k1], -5.0)).unwrap())
        };
        let one_pair = 2 * 64 * 48 * 8;
        let r = Rectifier::new(2 * one_pair);
        let (a, b, c) = (rig(-0.1), rig(-0.2), rig(-0.3));
        let (l, _, built) = r.rectify(&a, picture(1), picture(2)).unwrap();
        assert!(built && (l.width, l.height) == (64, 48));
        // barrel distortion: the rectified corner samples the raw picture inside it, not black
        assert!(l.pixels[..3].iter().any(|&v| v > 0.0));
        // the same calibration again (another Arc, equal fields): from the cache, the same pixels
        let (l2, _, built) = r.rectify(&rig(-0.1), picture(1), picture(2)).unwrap();
        assert!(!built && l2.pixels == l.pixels);
        r.rectify(&b, picture(1), picture(2)).unwrap();
        assert_eq!(
            r.state(),
            CacheState {
                maps: 2,
                bytes: 2 * one_pair
            }
        );
        // a third evicts the least recently used (a), not b
        r.rectify(&c, picture(1), picture(2)).unwrap();
        assert!(!r.maps(&b, (64, 48)).1);
        assert!(r.maps(&a, (64, 48)).1);
        assert_eq!(r.state().maps, 2);
        // a map over the whole cache is built and not kept
        let small = Rectifier::new(one_pair - 1);
        small.rectify(&a, picture(1), picture(2)).unwrap();
        assert_eq!(small.state().maps, 0);
        // pictures of another size than the calibration's are refused with both sizes
        let wide = RgbImage {
            width: 80,
            height: 48,
            pixels: vec![0.0; 80 * 48 * 3],
        };
        let e = r.rectify(&a, wide.clone(), wide).unwrap_err();
        assert!(
            e.to_string().contains("64x48") && e.to_string().contains("80x48"),
            "{e}"
        );
    }
}
