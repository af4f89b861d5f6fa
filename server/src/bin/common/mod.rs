//! What the client tools (`bi3d-load`, `bi3d-budget`) share.

/// The `q` quantile of ascending `sorted` values (nearest rank); NaN when there are none.
pub fn pct(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}
