//! Bytes <-> pixels: decoding uploads (PNG, JPEG, raw arrays) into RGB images with size limits, and
//! encoding arrays as PNG and `.npy`; rectifying raw pairs. Nothing here knows the model or the
//! results.

pub mod decode;
pub mod encode;
pub mod rectify;

/// Two pieces of CPU work at once: `second` on a scoped thread of its own while this thread runs
/// `first` (the two views of a pair, decoded or normalised). A panic in `second` goes on as the
/// same panic here.
pub fn both<A: Send, B: Send>(
    first: impl FnOnce() -> A + Send,
    second: impl FnOnce() -> B + Send,
) -> (A, B) {
    std::thread::scope(|s| {
        let b = s.spawn(second);
        let a = first();
        (a, b.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
    })
}
