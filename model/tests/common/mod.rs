#![allow(dead_code)]

use model::data::Sequence;
use model::glam::DVec3;
use model::{Fusion, ModelConfig};
use motion::dataset::SequenceId;
use motion::fk::Pose;
use motion::skeleton::{JOINTS_COPIED, JOINTS_USED_22};
use std::path::{Path, PathBuf};

/// A tiny network of the same structure (so tests stay fast).
pub fn tiny(windows: usize, fusion: Fusion) -> ModelConfig {
    ModelConfig {
        windows,
        fusion,
        tau: 200.0,
        conv_channels: 8,
        hidden: 16,
        stages: 2,
        ..ModelConfig::default()
    }
}

/// Periodic "walking": each value a sum of two harmonics of a 40-frame cycle
/// with a slow drift of tempo, plus a per-sequence phase.
pub fn synth_sequence(subject: u32, action: &str, sub: u32, frames: usize) -> Sequence {
    let mut v = vec![0f32; frames * 66];
    let phase = (subject * 7 + sub * 3) as f64 * 0.37;
    for t in 0..frames {
        let th = 2.0 * std::f64::consts::PI * t as f64 / 40.0 + phase;
        for j in 0..66 {
            let a = 40.0 + (j % 7) as f64 * 15.0;
            let c = (j as f64 - 33.0) * 12.0;
            v[t * 66 + j] = (c
                + a * (th + j as f64 * 0.2).sin()
                + 0.3 * a * (2.0 * th + j as f64).cos()) as f32;
        }
    }
    let poses: Vec<Pose> = (0..frames)
        .map(|t| {
            let mut p = [DVec3::ZERO; 32];
            for (k, &j) in JOINTS_USED_22.iter().enumerate() {
                let r = &v[(t * 66 + 3 * k)..(t * 66 + 3 * k + 3)];
                p[j] = DVec3::new(r[0] as f64, r[1] as f64, r[2] as f64);
            }
            for (d, s) in JOINTS_COPIED {
                p[d] = p[s];
            }
            p
        })
        .collect();
    Sequence {
        id: SequenceId::new(subject, action, sub),
        path: PathBuf::from(format!("synthetic/S{subject}/{action}_{sub}.txt")),
        poses,
        frames: v,
        period_25hz: Some(40.0),
    }
}

/// Both actions × both subactions of one subject.
pub fn synth_subject(subject: u32, frames: usize) -> Vec<Sequence> {
    let mut out = Vec::new();
    for a in ["walking", "walkingtogether"] {
        for s in [1, 2] {
            out.push(synth_sequence(subject, a, s, frames));
        }
    }
    out
}

/// max |a − b| / max |b|.
pub fn rel_diff(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0f64, |m, x| m.max(x.abs() as f64)).max(1e-12);
    let d = a
        .iter()
        .zip(b)
        .fold(0f64, |m, (x, y)| m.max((x - y).abs() as f64));
    d / scale
}

/// Gradients agree: max |a − b| within 1e-4 of max(max |b|, 1e-3 · `global`),
/// `global` the largest gradient of the model. (The bias before a training-mode
/// batch norm has an exactly-zero true gradient; its computed value is rounding noise.)
pub fn grads_close(a: &[f32], b: &[f32], global: f64) -> bool {
    let scale = b
        .iter()
        .fold(0f64, |m, x| m.max(x.abs() as f64))
        .max(1e-3 * global);
    let d = a
        .iter()
        .zip(b)
        .fold(0f64, |m, (x, y)| m.max((x - y).abs() as f64));
    d <= 1e-4 * scale
}

/// Figures written as the text of what they would show.
pub struct Recorder;

impl model::Figures for Recorder {
    fn training(
        &self,
        path: &Path,
        model: &str,
        train_loss: &[f64],
        val_mpjpe: &[f64],
    ) -> anyhow::Result<()> {
        std::fs::write(path, format!("{model} {train_loss:?} {val_mpjpe:?}"))?;
        Ok(())
    }

    fn evaluation(
        &self,
        path: &Path,
        _: &str,
        _: &[f64],
        series: &[(String, Vec<f64>)],
    ) -> anyhow::Result<()> {
        let [(name, values)] = series else {
            anyhow::bail!("one series expected, got {}", series.len())
        };
        std::fs::write(path, format!("{name} {values:?}"))?;
        Ok(())
    }
}
