//! What the client tools (`bi3d-load`, `bi3d-budget`) share.

/// The `q` quantile of ascending `sorted` values (nearest rank); NaN when there are none.
pub fn pct(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// The PNG files of a pair folder (`left.png`, `right.png`), shared by the tool's client tasks.
pub fn read_pair(
    dir: &std::path::Path,
) -> anyhow::Result<(std::sync::Arc<Vec<u8>>, std::sync::Arc<Vec<u8>>)> {
    let read = |name: &str| -> anyhow::Result<std::sync::Arc<Vec<u8>>> {
        let p = dir.join(name);
        Ok(std::sync::Arc::new(
            std::fs::read(&p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?,
        ))
    };
    Ok((read("left.png")?, read("right.png")?))
}
