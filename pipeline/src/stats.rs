//! Summaries of timings and errors that several commands print.

/// The `q`-quantile (0 to 1) of `sorted` (ascending), by the nearest rank; NaN
/// for no values.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}
