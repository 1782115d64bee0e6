//! The figures of training and evaluation runs, drawn by the `plots` crate.

use std::path::Path;

/// Draws a run's PNG figures with the embedded font.
pub struct Plots;

impl model::Figures for Plots {
    fn training(
        &self,
        path: &Path,
        model: &str,
        train_loss: &[f64],
        val_mpjpe: &[f64],
    ) -> anyhow::Result<()> {
        plots::training_curves(path, model, train_loss, val_mpjpe)
    }

    fn evaluation(
        &self,
        path: &Path,
        title: &str,
        frames_ms: &[f64],
        series: &[(String, Vec<f64>)],
    ) -> anyhow::Result<()> {
        plots::mpjpe_per_frame(path, title, frames_ms, series)
    }
}
