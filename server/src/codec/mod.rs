//! Decoding uploads into network inputs and encoding results.

pub mod decode;
pub mod encode;
pub mod render;
