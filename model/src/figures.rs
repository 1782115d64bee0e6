//! Figures a run writes beside its numbers. This crate draws nothing itself (a
//! predictor library has no business with fonts): the caller passes what draws
//! them, and they are written into the run's staging folder, so that they appear
//! with the run, atomically.

use std::path::Path;

pub trait Figures: Sync {
    /// Training loss and validation MPJPE per epoch of a checkpoint folder,
    /// redrawn after every epoch.
    fn training(
        &self,
        path: &Path,
        model: &str,
        train_loss: &[f64],
        val_mpjpe: &[f64],
    ) -> anyhow::Result<()>;

    /// MPJPE per future frame of an evaluation, one series per model.
    fn evaluation(
        &self,
        path: &Path,
        title: &str,
        frames_ms: &[f64],
        series: &[(String, Vec<f64>)],
    ) -> anyhow::Result<()>;
}

/// Numbers only, no figures (tests, and callers that draw their own).
pub struct NoFigures;

impl Figures for NoFigures {
    fn training(&self, _: &Path, _: &str, _: &[f64], _: &[f64]) -> anyhow::Result<()> {
        Ok(())
    }

    fn evaluation(
        &self,
        _: &Path,
        _: &str,
        _: &[f64],
        _: &[(String, Vec<f64>)],
    ) -> anyhow::Result<()> {
        Ok(())
    }
}
