//! Decoding uploads: PNG or JPEG, 8- or 16-bit, gray/RGB/RGBA, or raw strided arrays -> RGB in [0, 1]
//! (normalising and padding for the network is `depth::input`).
//!
//! Size limits are checked on the header before a single pixel is decoded, so a decompression bomb
//! (a tiny file claiming a huge image) costs nothing.

use std::io::Cursor;

use image::{DynamicImage, ImageFormat, ImageReader, Limits};
use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum DecodeError {
    #[error("{field}: not a PNG or JPEG image ({detail})")]
    NotAnImage { field: &'static str, detail: String },
    #[error("{field}: the image is truncated or corrupt ({detail})")]
    Corrupt { field: &'static str, detail: String },
    #[error("{field}: {width}x{height} {}, over the limit of {limit} (--max-pixels); downscale it (and its disparities) first",
        if (*padded_width, *padded_height) == (*width as u64, *height as u64) {
            format!("is {pixels} pixels")
        } else {
            format!("becomes a {padded_width}x{padded_height} network input ({pixels} pixels, padded to multiples of {multiple})")
        })]
    TooLarge {
        field: &'static str,
        width: u32,
        height: u32,
        padded_width: u64,
        padded_height: u64,
        multiple: u32,
        /// Pixels of the padded network input.
        pixels: u64,
        limit: u64,
    },
    #[error("{field}: {width}x{height} becomes a {padded_width}x{padded_height} network input, over the {max_width}x{max_height} the TensorRT engines were built for (--trt-max-size); downscale it (and its disparities) first")]
    OverProfile {
        field: &'static str,
        width: u32,
        height: u32,
        padded_width: u64,
        padded_height: u64,
        max_width: u32,
        max_height: u32,
    },
    #[error("{field}: the image is empty (0 pixels)")]
    Empty { field: &'static str },
    #[error("{field}: unsupported pixel type {detail}; send 8- or 16-bit gray, RGB or RGBA")]
    PixelType { field: &'static str, detail: String },
    #[error("left is {lw}x{lh} but right is {rw}x{rh}; the views of a rectified pair have the same size")]
    SizeMismatch { lw: u32, lh: u32, rw: u32, rh: u32 },
}

impl DecodeError {
    pub fn code(&self) -> &'static str {
        match self {
            DecodeError::NotAnImage { .. } => "not_an_image",
            DecodeError::Corrupt { .. } => "corrupt_image",
            DecodeError::TooLarge { .. } | DecodeError::OverProfile { .. } => "image_too_large",
            DecodeError::Empty { .. } => "empty_image",
            DecodeError::PixelType { .. } => "unsupported_pixel_type",
            DecodeError::SizeMismatch { .. } => "size_mismatch",
        }
    }
}

/// One decoded view: RGB in [0, 1], interleaved `[H, W, 3]`, plus 8-bit RGB for pictures.
#[derive(Debug, Clone)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<f32>,
}

impl RgbImage {
    /// 8-bit RGB of the image (for the colour outputs that blend with the input).
    pub fn to_rgb8(&self) -> Vec<u8> {
        self.pixels
            .iter()
            .map(|&v| (v * 255.0).round().clamp(0.0, 255.0) as u8)
            .collect()
    }
}

/// How large an image a request may send, checked on its header before a pixel is decoded. The limit
/// is on the network input the image becomes (padded up to a multiple, at least a minimum size),
/// since that is what every stage allocates for: a 1x300000 image is 0.3 M pixels, but 28.8 M once
/// padded to 96 rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SizeLimit {
    /// Most pixels of the padded input.
    pub max_pixels: u64,
    pub multiple: u32,
    pub min_height: u32,
    pub min_width: u32,
    /// The largest padded input (height, width) the engines take (TensorRT's profiles), if bounded.
    pub max_input: Option<(u32, u32)>,
}

impl SizeLimit {
    /// A limit on the image itself (no padding).
    pub fn unpadded(max_pixels: u64) -> SizeLimit {
        SizeLimit {
            max_pixels,
            multiple: 1,
            min_height: 0,
            min_width: 0,
            max_input: None,
        }
    }

    /// `(width, height)` of the padded input.
    pub fn padded(&self, width: u32, height: u32) -> (u64, u64) {
        let m = self.multiple.max(1) as u64;
        let up = |v: u32, min: u32| ((v as u64).div_ceil(m) * m).max(min as u64);
        (up(width, self.min_width), up(height, self.min_height))
    }

    pub fn check(&self, field: &'static str, width: u32, height: u32) -> Result<(), DecodeError> {
        if width == 0 || height == 0 {
            return Err(DecodeError::Empty { field });
        }
        let (pw, ph) = self.padded(width, height);
        let pixels = pw.saturating_mul(ph);
        if pixels > self.max_pixels {
            return Err(DecodeError::TooLarge {
                field,
                width,
                height,
                padded_width: pw,
                padded_height: ph,
                multiple: self.multiple,
                pixels,
                limit: self.max_pixels,
            });
        }
        if let Some((max_height, max_width)) = self.max_input {
            if pw > max_width as u64 || ph > max_height as u64 {
                return Err(DecodeError::OverProfile {
                    field,
                    width,
                    height,
                    padded_width: pw,
                    padded_height: ph,
                    max_width,
                    max_height,
                });
            }
        }
        Ok(())
    }
}

/// The two views of a rectified pair, which must have the same size.
pub fn same_size(left: RgbImage, right: RgbImage) -> Result<(RgbImage, RgbImage), DecodeError> {
    if (left.width, left.height) != (right.width, right.height) {
        return Err(DecodeError::SizeMismatch {
            lw: left.width,
            lh: left.height,
            rw: right.width,
            rh: right.height,
        });
    }
    Ok((left, right))
}

/// Both views of a pair, decoded at once: the right one on a thread of its own while this thread
/// decodes the left (a KITTI-size PNG pair: 6.6-8.8 ms one after the other), then checked to be of
/// the same size. A left view that fails is the error reported, as when they ran in turn.
pub fn both_views<E>(
    left: impl FnOnce() -> Result<RgbImage, E> + Send,
    right: impl FnOnce() -> Result<RgbImage, E> + Send,
) -> Result<(RgbImage, RgbImage), E>
where
    E: From<DecodeError> + Send,
{
    let (l, r) = super::both(left, right);
    let (l, r) = (l?, r?);
    Ok(same_size(l, r)?)
}

/// Raw pixel layouts a gRPC client may send.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RawFormat {
    Gray8,
    Rgb8,
    Bgr8,
}

pub fn decode_encoded(
    bytes: &[u8],
    field: &'static str,
    limit: SizeLimit,
) -> Result<RgbImage, DecodeError> {
    let reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| DecodeError::NotAnImage {
            field,
            detail: e.to_string(),
        })?;
    match reader.format() {
        Some(ImageFormat::Png) | Some(ImageFormat::Jpeg) => {}
        Some(other) => {
            return Err(DecodeError::NotAnImage {
                field,
                detail: format!("{other:?} is not accepted"),
            });
        }
        None => {
            return Err(DecodeError::NotAnImage {
                field,
                detail: format!("{} bytes of unknown content", bytes.len()),
            });
        }
    }
    // the header alone, without the decoder's allocation limits (a huge claimed size is ours to
    // refuse, as too large, not the decoder's, as corrupt)
    let mut header = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| DecodeError::NotAnImage {
            field,
            detail: e.to_string(),
        })?;
    header.no_limits();
    let (width, height) = header.into_dimensions().map_err(|e| DecodeError::Corrupt {
        field,
        detail: e.to_string(),
    })?;
    limit.check(field, width, height)?;
    if reader.format() == Some(ImageFormat::Jpeg) {
        return decode_jpeg(bytes, field);
    }
    png_structure(bytes).map_err(|detail| DecodeError::Corrupt { field, detail })?;
    let mut reader = reader;
    let mut limits = Limits::default();
    limits.max_image_width = Some(width);
    limits.max_image_height = Some(height);
    // 16-bit RGBA is the largest decoded form: 8 bytes a pixel, plus slack for the decoder.
    limits.max_alloc = Some(width as u64 * height as u64 * 8 + (16 << 20));
    reader.limits(limits);
    let img = reader.decode().map_err(|e| DecodeError::Corrupt {
        field,
        detail: e.to_string(),
    })?;
    to_rgb(img, field)
}

/// A JPEG, decoded strictly: the stream must reach its end-of-image marker through well-formed
/// segments ([`jpeg_structure`]), and zune-jpeg runs in strict mode, so data that is missing or out
/// of place is an error. (`image` runs it leniently, as browsers do: a file cut after 700 of its
/// 33,000 bytes decodes to grey below the cut, and a depth map of that is no answer.)
fn decode_jpeg(bytes: &[u8], field: &'static str) -> Result<RgbImage, DecodeError> {
    let corrupt = |detail: String| DecodeError::Corrupt { field, detail };
    jpeg_structure(bytes).map_err(corrupt)?;
    let options = zune_core::options::DecoderOptions::default()
        .set_strict_mode(true)
        .set_max_width(usize::MAX)
        .set_max_height(usize::MAX)
        .jpeg_set_out_colorspace(zune_core::colorspace::ColorSpace::RGB);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(
        zune_core::bytestream::ZCursor::new(bytes),
        options,
    );
    let rgb = decoder.decode().map_err(|e| corrupt(e.to_string()))?;
    let (width, height) = decoder
        .dimensions()
        .ok_or_else(|| corrupt("no frame header".into()))?;
    let (width, height) = (width as u32, height as u32);
    if rgb.len() != width as usize * height as usize * 3 {
        return Err(corrupt(format!(
            "{} decoded bytes for {width}x{height} RGB",
            rgb.len()
        )));
    }
    Ok(RgbImage {
        width,
        height,
        pixels: rgb.iter().map(|&v| v as f32 / 255.0).collect(),
    })
}

/// Walks a JPEG's markers from start-of-image to end-of-image: every segment's length within the
/// data, each scan's entropy-coded bytes up to the marker after them. A stream cut anywhere (or a
/// segment length pointing past its end) fails here, whatever a lenient decoder would make of it;
/// bytes after the end-of-image marker are ignored (some cameras append data there).
pub fn jpeg_structure(b: &[u8]) -> Result<(), String> {
    let cut = |at: &str| {
        format!(
            "the data ends after {} bytes, {at}, before the end-of-image marker",
            b.len()
        )
    };
    if b.len() < 2 || b[..2] != [0xFF, 0xD8] {
        return Err("no start-of-image marker".into());
    }
    let mut i = 2;
    loop {
        match b.get(i) {
            None => return Err(cut("between segments")),
            Some(0xFF) => {}
            Some(_) => return Err(format!("byte {i} should start a marker")),
        }
        // fill bytes before a marker
        while b.get(i) == Some(&0xFF) {
            i += 1;
        }
        let Some(&marker) = b.get(i) else {
            return Err(cut("in a marker"));
        };
        i += 1;
        match marker {
            0xD9 => return Ok(()),
            // markers without a length
            0x01 | 0xD0..=0xD7 => continue,
            0x00 => return Err(format!("byte {} is a stuffed zero outside a scan", i - 1)),
            _ => {}
        }
        let Some(len) = b.get(i..i + 2) else {
            return Err(cut("in a segment length"));
        };
        let len = u16::from_be_bytes([len[0], len[1]]) as usize;
        if len < 2 {
            return Err(format!("segment {marker:#04x} has length {len}"));
        }
        if i + len > b.len() {
            return Err(cut(&format!(
                "inside segment {marker:#04x} of {len} bytes at byte {i}"
            )));
        }
        i += len;
        if marker == 0xDA {
            // entropy-coded data: up to the next marker that is neither a stuffed 0xFF00 nor a
            // restart marker
            loop {
                let Some(at) = b[i..].iter().position(|&v| v == 0xFF) else {
                    return Err(cut("inside a scan's data"));
                };
                let j = i + at;
                match b.get(j + 1) {
                    None => return Err(cut("inside a scan's data")),
                    Some(0x00 | 0xD0..=0xD7) => i = j + 2,
                    Some(0xFF) => i = j + 1,
                    Some(_) => {
                        i = j;
                        break;
                    }
                }
            }
        }
    }
}

/// Walks a PNG's chunks from the signature to `IEND`, each within the data: a file cut anywhere
/// fails here, even after its last pixel row (a decoder stops reading once it has the rows it
/// needs). Bytes after `IEND` are ignored; chunk CRCs are the decoder's to check.
pub fn png_structure(b: &[u8]) -> Result<(), String> {
    const SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];
    if b.get(..8) != Some(&SIGNATURE[..]) {
        return Err("no PNG signature".into());
    }
    let mut i = 8;
    loop {
        let Some(head) = b.get(i..i + 8) else {
            return Err(format!(
                "the data ends after {} bytes, at a chunk header, before the IEND chunk",
                b.len()
            ));
        };
        let len = u32::from_be_bytes([head[0], head[1], head[2], head[3]]) as usize;
        let kind = String::from_utf8_lossy(&head[4..8]).into_owned();
        // the chunk's data and its CRC
        let end = i.saturating_add(8).saturating_add(len).saturating_add(4);
        if end > b.len() {
            return Err(format!(
                "the data ends after {} bytes, inside the {kind} chunk of {len} bytes at byte {i}, before the IEND chunk",
                b.len()
            ));
        }
        if &head[4..8] == b"IEND" {
            return Ok(());
        }
        i = end;
    }
}

/// A raw image: exactly `height` rows of `row_stride` bytes (the last row's padding may be left
/// off), each holding `width` pixels of `format`. Fewer bytes or more are refused: trailing bytes
/// mean the client's idea of the layout is not the server's.
pub fn decode_raw(
    bytes: &[u8],
    field: &'static str,
    width: u32,
    height: u32,
    format: RawFormat,
    row_stride: usize,
    limit: SizeLimit,
) -> Result<RgbImage, DecodeError> {
    limit.check(field, width, height)?;
    let ch = match format {
        RawFormat::Gray8 => 1,
        RawFormat::Rgb8 | RawFormat::Bgr8 => 3,
    };
    let row = width as usize * ch;
    let stride = if row_stride == 0 { row } else { row_stride };
    if stride < row {
        return Err(DecodeError::Corrupt {
            field,
            detail: format!("row_stride {stride} is shorter than a row of {row} bytes"),
        });
    }
    let need = stride * (height as usize - 1) + row;
    let padded = stride * height as usize;
    if bytes.len() != need && bytes.len() != padded {
        let expected = if need == padded {
            format!("{need}")
        } else {
            format!("{need} (or {padded} with the last row's padding)")
        };
        return Err(DecodeError::Corrupt {
            field,
            detail: format!(
                "{} bytes for {width}x{height} {format:?} at stride {stride}; exactly {expected} expected",
                bytes.len()
            ),
        });
    }
    let mut pixels = Vec::with_capacity(width as usize * height as usize * 3);
    for y in 0..height as usize {
        let r = &bytes[y * stride..y * stride + row];
        match format {
            RawFormat::Gray8 => {
                for &v in r {
                    let f = v as f32 / 255.0;
                    pixels.extend_from_slice(&[f, f, f]);
                }
            }
            RawFormat::Rgb8 => pixels.extend(r.iter().map(|&v| v as f32 / 255.0)),
            RawFormat::Bgr8 => {
                for p in r.chunks_exact(3) {
                    pixels.extend_from_slice(&[
                        p[2] as f32 / 255.0,
                        p[1] as f32 / 255.0,
                        p[0] as f32 / 255.0,
                    ]);
                }
            }
        }
    }
    Ok(RgbImage {
        width,
        height,
        pixels,
    })
}

fn to_rgb(img: DynamicImage, field: &'static str) -> Result<RgbImage, DecodeError> {
    let (width, height) = (img.width(), img.height());
    let n = width as usize * height as usize;
    let mut pixels = Vec::with_capacity(n * 3);
    // The same arithmetic as the reference pipeline: value / type max, in f32.
    let u8v = |v: u8| v as f32 / 255.0;
    let u16v = |v: u16| v as f32 / 65535.0;
    match img {
        DynamicImage::ImageLuma8(b) => b
            .as_raw()
            .iter()
            .for_each(|&v| pixels.extend_from_slice(&[u8v(v); 3])),
        DynamicImage::ImageLumaA8(b) => b
            .as_raw()
            .chunks_exact(2)
            .for_each(|p| pixels.extend_from_slice(&[u8v(p[0]); 3])),
        DynamicImage::ImageRgb8(b) => pixels.extend(b.as_raw().iter().map(|&v| u8v(v))),
        DynamicImage::ImageRgba8(b) => b
            .as_raw()
            .chunks_exact(4)
            .for_each(|p| pixels.extend(p[..3].iter().map(|&v| u8v(v)))),
        DynamicImage::ImageLuma16(b) => b
            .as_raw()
            .iter()
            .for_each(|&v| pixels.extend_from_slice(&[u16v(v); 3])),
        DynamicImage::ImageLumaA16(b) => b
            .as_raw()
            .chunks_exact(2)
            .for_each(|p| pixels.extend_from_slice(&[u16v(p[0]); 3])),
        DynamicImage::ImageRgb16(b) => pixels.extend(b.as_raw().iter().map(|&v| u16v(v))),
        DynamicImage::ImageRgba16(b) => b
            .as_raw()
            .chunks_exact(4)
            .for_each(|p| pixels.extend(p[..3].iter().map(|&v| u16v(v)))),
        other => {
            return Err(DecodeError::PixelType {
                field,
                detail: format!("{:?}", other.color()),
            })
        }
    }
    Ok(RgbImage {
        width,
        height,
        pixels,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{ImageBuffer, Luma, Rgba};

    fn png<P: image::Pixel<Subpixel = S> + image::PixelWithColorType, S: image::Primitive>(
        img: ImageBuffer<P, Vec<S>>,
    ) -> Vec<u8>
    where
        [S]: image::EncodableLayout,
    {
        let mut v = Vec::new();
        img.write_to(&mut Cursor::new(&mut v), ImageFormat::Png)
            .unwrap();
        v
    }

    #[test]
    fn gray16_and_rgba_become_rgb() {
        let g = ImageBuffer::<Luma<u16>, _>::from_fn(4, 2, |x, _| Luma([(x * 20000) as u16]));
        let img = decode_encoded(&png(g), "left", SizeLimit::unpadded(100)).unwrap();
        assert_eq!((img.width, img.height), (4, 2));
        assert_eq!(&img.pixels[3..6], &[20000.0 / 65535.0; 3]);
        let rgba = ImageBuffer::<Rgba<u8>, _>::from_fn(2, 2, |_, _| Rgba([255, 0, 51, 7]));
        let img = decode_encoded(&png(rgba), "right", SizeLimit::unpadded(100)).unwrap();
        assert_eq!(&img.pixels[..3], &[1.0, 0.0, 0.2]);
    }

    #[test]
    fn both_views_decode_together_and_report_the_left_failure_first() {
        let limit = SizeLimit::unpadded(1 << 20);
        let a = png(ImageBuffer::<Luma<u8>, _>::from_fn(6, 4, |x, _| {
            Luma([x as u8])
        }));
        let b = png(ImageBuffer::<Luma<u8>, _>::from_fn(6, 4, |_, y| {
            Luma([y as u8])
        }));
        let (l, r) = both_views(
            || decode_encoded(&a, "left", limit),
            || decode_encoded(&b, "right", limit),
        )
        .unwrap();
        assert_eq!((l.width, l.height, r.width, r.height), (6, 4, 6, 4));
        assert_eq!((l.pixels[3], r.pixels[3 * 6]), (1.0 / 255.0, 1.0 / 255.0));
        let e = both_views(
            || decode_encoded(b"nope", "left", limit),
            || decode_encoded(b"nope", "right", limit),
        )
        .unwrap_err();
        assert!(e.to_string().contains("left"), "{e}");
        let small = png(ImageBuffer::<Luma<u8>, _>::from_fn(3, 4, |_, _| Luma([0])));
        let e = both_views(
            || decode_encoded(&a, "left", limit),
            || decode_encoded(&small, "right", limit),
        )
        .unwrap_err();
        assert_eq!(e.code(), "size_mismatch");
    }

    #[test]
    fn refuses_bad_uploads_with_reasons() {
        assert_eq!(
            decode_encoded(b"hello", "left", SizeLimit::unpadded(100))
                .unwrap_err()
                .code(),
            "not_an_image"
        );
        let g = ImageBuffer::<Luma<u8>, _>::from_fn(64, 64, |x, y| Luma([(x ^ y) as u8]));
        let bytes = png(g);
        assert_eq!(
            decode_encoded(
                &bytes[..bytes.len() / 2],
                "left",
                SizeLimit::unpadded(1 << 20)
            )
            .unwrap_err()
            .code(),
            "corrupt_image"
        );
        let e = decode_encoded(&bytes, "left", SizeLimit::unpadded(100)).unwrap_err();
        assert_eq!(e.code(), "image_too_large");
        assert!(e.to_string().contains("64x64 is 4096 pixels"), "{e}");
    }

    #[test]
    fn the_limit_is_on_the_padded_input_and_the_header_is_enough() {
        let padded = SizeLimit {
            max_pixels: 96 * 4096,
            multiple: 96,
            min_height: 96,
            min_width: 96,
            max_input: None,
        };
        // a thin strip is small as an image but pads to 96 rows
        let g = ImageBuffer::<Luma<u8>, _>::from_fn(8192, 1, |x, _| Luma([x as u8]));
        let e = decode_encoded(&png(g), "left", padded).unwrap_err();
        assert_eq!(e.code(), "image_too_large");
        assert!(
            e.to_string().contains("becomes a 8256x96 network input"),
            "{e}"
        );
        let g = ImageBuffer::<Luma<u8>, _>::from_fn(4000, 1, |x, _| Luma([x as u8]));
        assert!(decode_encoded(&png(g), "left", padded).is_ok());
        // a header claiming 2147483647x1 is refused as too large from the header alone
        let one = png(ImageBuffer::<Luma<u8>, _>::from_fn(1, 1, |_, _| Luma([0])));
        let huge = png_claiming(2147483647, 1, one);
        let e = decode_encoded(&huge, "left", padded).unwrap_err();
        assert_eq!(e.code(), "image_too_large", "{e}");
    }

    /// A 1x1 PNG whose header claims `width` x `height` (IHDR patched, its CRC recomputed).
    fn png_claiming(width: u32, height: u32, one_pixel: Vec<u8>) -> Vec<u8> {
        let mut v = one_pixel;
        v[16..20].copy_from_slice(&width.to_be_bytes());
        v[20..24].copy_from_slice(&height.to_be_bytes());
        let mut c: u32 = 0xffff_ffff;
        for &b in &v[12..29] {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    (c >> 1) ^ 0xedb8_8320
                } else {
                    c >> 1
                };
            }
        }
        v[29..33].copy_from_slice(&(!c).to_be_bytes());
        v
    }

    fn jpeg(w: u32, h: u32, quality: u8) -> Vec<u8> {
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([
                (x * 7 % 256) as u8,
                (y * 5 % 256) as u8,
                ((x ^ y) % 256) as u8,
            ])
        });
        let mut v = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut v, quality)
            .encode_image(&img)
            .unwrap();
        v
    }

    #[test]
    fn a_complete_jpeg_decodes_as_the_lenient_decoder_does() {
        let bytes = jpeg(97, 61, 90);
        let strict = decode_encoded(&bytes, "left", SizeLimit::unpadded(1 << 20)).unwrap();
        let lenient = image::load_from_memory(&bytes).unwrap().to_rgb8();
        assert_eq!((strict.width, strict.height), (97, 61));
        assert_eq!(strict.to_rgb8(), lenient.into_raw());
        // bytes after the end-of-image marker (a camera's trailer) are not the image's
        let mut trailer = bytes.clone();
        trailer.extend_from_slice(b"vendor trailer");
        assert!(decode_encoded(&trailer, "left", SizeLimit::unpadded(1 << 20)).is_ok());
    }

    #[test]
    fn a_jpeg_or_png_cut_anywhere_is_corrupt() {
        let limit = SizeLimit::unpadded(1 << 20);
        let j = jpeg(160, 120, 85);
        // every cut from inside the headers to the last byte (the header alone can no longer be
        // read for the shortest ones: not_an_image or corrupt, never an answer)
        for cut in (20..j.len()).step_by(7).chain([j.len() - 2, j.len() - 1]) {
            let e = decode_encoded(&j[..cut], "left", limit).unwrap_err();
            assert!(
                matches!(e.code(), "corrupt_image" | "not_an_image"),
                "JPEG cut at {cut} of {}: {e}",
                j.len()
            );
        }
        let e = decode_encoded(&j[..700], "left", limit).unwrap_err();
        assert_eq!(e.code(), "corrupt_image");
        assert!(
            e.to_string().contains("before the end-of-image marker"),
            "{e}"
        );
        let g = ImageBuffer::<Luma<u8>, _>::from_fn(64, 64, |x, y| Luma([(x ^ y) as u8]));
        let p = png(g);
        for cut in (40..p.len()).step_by(5).chain([p.len() - 12, p.len() - 1]) {
            let e = decode_encoded(&p[..cut], "left", limit).unwrap_err();
            assert_eq!(
                e.code(),
                "corrupt_image",
                "PNG cut at {cut} of {}: {e}",
                p.len()
            );
        }
        // a flipped byte inside the JPEG's scan data: strict decoding or the structure says so, or
        // the pixels differ (a flipped coefficient bit is not detectable), never a panic
        let mut flipped = j.clone();
        let mid = flipped.len() / 2;
        flipped[mid] ^= 0xFF;
        let _ = decode_encoded(&flipped, "left", limit);
    }

    #[test]
    fn raw_strided_bgr() {
        // 2x2 BGR with 2 padding bytes per row
        let bytes = [1u8, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12, 0, 0];
        let img = decode_raw(
            &bytes,
            "left",
            2,
            2,
            RawFormat::Bgr8,
            8,
            SizeLimit::unpadded(100),
        )
        .unwrap();
        assert_eq!(img.to_rgb8(), vec![3, 2, 1, 6, 5, 4, 9, 8, 7, 12, 11, 10]);
        // the last row's padding may be left off; nothing else may differ from the layout
        let short = decode_raw(
            &bytes[..14],
            "left",
            2,
            2,
            RawFormat::Bgr8,
            8,
            SizeLimit::unpadded(100),
        )
        .unwrap();
        assert_eq!(short.to_rgb8(), img.to_rgb8());
        for len in [13, 15, 17] {
            let mut b = bytes.to_vec();
            b.resize(len, 0);
            let e = decode_raw(
                &b,
                "left",
                2,
                2,
                RawFormat::Bgr8,
                8,
                SizeLimit::unpadded(100),
            )
            .unwrap_err();
            assert_eq!(e.code(), "corrupt_image", "{len} bytes");
            assert!(e.to_string().contains("exactly 14 (or 16"), "{e}");
        }
        assert_eq!(
            decode_raw(
                &bytes[..10],
                "left",
                2,
                2,
                RawFormat::Bgr8,
                8,
                SizeLimit::unpadded(100)
            )
            .unwrap_err()
            .code(),
            "corrupt_image"
        );
    }

    #[test]
    fn inputs_over_the_tensorrt_profile_are_refused_on_the_header() {
        let limit = SizeLimit {
            max_pixels: u64::MAX,
            multiple: 96,
            min_height: 96,
            min_width: 96,
            max_input: Some((1152, 1920)),
        };
        assert!(limit.check("left", 1920, 1080).is_ok());
        let e = limit.check("left", 1921, 1080).unwrap_err();
        assert_eq!(e.code(), "image_too_large");
        let msg = e.to_string();
        assert!(
            msg.contains("2016x1152")
                && msg.contains("1920x1152")
                && msg.contains("--trt-max-size"),
            "{msg}"
        );
        assert!(limit.check("left", 1000, 1153).is_err());
    }
}
