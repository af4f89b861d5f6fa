//! What the client tools (`bi3d-load`, `bi3d-budget`) share.

/// The `q` quantile of ascending `sorted` values (nearest rank); NaN when there are none.
pub fn pct(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// A file's bytes, shared by a tool's client tasks.
pub type Shared = std::sync::Arc<Vec<u8>>;

/// The PNG files of a pair folder (`left.png`, `right.png`).
pub fn read_pair(dir: &std::path::Path) -> anyhow::Result<(Shared, Shared)> {
    let read = |name: &str| -> anyhow::Result<Shared> {
        let p = dir.join(name);
        Ok(std::sync::Arc::new(
            std::fs::read(&p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?,
        ))
    };
    Ok((read("left.png")?, read("right.png")?))
}
