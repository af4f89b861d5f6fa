//! Bytes <-> pixels: decoding uploads (PNG, JPEG, raw arrays) into RGB images with size limits, and
//! encoding arrays as PNG and `.npy`; rectifying raw pairs. Nothing here knows the model or the
//! results.

pub mod decode;
pub mod encode;
pub mod rectify;
