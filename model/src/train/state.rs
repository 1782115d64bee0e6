//! A training run's checkpoint folder: the model folder of `checkpoint.rs`
//! plus `optimizer.safetensors` (Adam moments), `state.json` (epoch,
//! generator state, per-epoch history) and `training.png`.

use super::{Adam, TrainConfig};
use crate::checkpoint;
use crate::net::Net;
use crate::rng::Rng;
use anyhow::Context;
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
pub const STATE_FILE: &str = "state.json";
pub const PLOT_FILE: &str = "training.png";

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Epochs completed.
    pub epoch: usize,
    /// Generator state after the last completed epoch.
    pub rng: Rng,
    pub train: TrainConfig,
    pub data: String,
    pub train_loss: Vec<f64>,
    pub val_mpjpe: Vec<f64>,
    pub seconds: Vec<f64>,
    pub samples_per_s: Vec<f64>,
    /// Per epoch, the unit its matrix products ran on (`amx`, `avx512bf16`
    /// or `f32`, see `kernels/bf16.rs`); empty in checkpoints from before it was kept.
    #[serde(default)]
    pub units: Vec<String>,
}

/// Save a training checkpoint as the folder `dir`, atomically.
pub(crate) fn save_training(
    dir: &Path,
    net: &Net,
    adam: &Adam,
    state: &TrainState,
    figures: &dyn crate::Figures,
) -> anyhow::Result<()> {
    let staging = motion::atomic::StagingDir::for_stage(dir, "train", &[])
        .with_context(|| format!("creating {}", dir.display()))?;
    let p = staging.path();
    checkpoint::write_net(p, net)?;
    let mut opt = HashMap::new();
    for (k, name) in net.vars.keys().enumerate() {
        let n = adam.m[k].len();
        opt.insert(
            format!("m.{name}"),
            Tensor::from_vec(adam.m[k].clone(), n, &Device::Cpu)?,
        );
        opt.insert(
            format!("v.{name}"),
            Tensor::from_vec(adam.v[k].clone(), n, &Device::Cpu)?,
        );
    }
    opt.insert(
        "step".into(),
        Tensor::from_vec(vec![adam.step as i64], 1, &Device::Cpu)?,
    );
    let opath = p.join(OPTIMIZER_FILE);
    candle_core::safetensors::save(&opt, &opath)
        .with_context(|| format!("{}: cannot write", opath.display()))?;
    motion::atomic::write_file(
        &p.join(STATE_FILE),
        serde_json::to_string_pretty(state)?.as_bytes(),
    )?;
    if !state.train_loss.is_empty() {
        figures.training(
            &p.join(PLOT_FILE),
            &net.cfg.name(),
            &state.train_loss,
            &state.val_mpjpe,
        )?;
    }
    staging
        .commit()
        .with_context(|| format!("committing {}", dir.display()))?;
    Ok(())
}

/// The training state of a checkpoint folder, where it has one (a bare model
/// folder has none).
pub fn read_state(dir: &Path) -> anyhow::Result<Option<TrainState>> {
    let spath = dir.join(STATE_FILE);
    if !spath.is_file() {
        return Ok(None);
    }
    let text = motion::format::read_text(&spath)
        .with_context(|| format!("checkpoint {}: cannot read {STATE_FILE}", dir.display()))?;
    let state: TrainState = serde_json::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{}:{}: field state: {e}", spath.display(), e.line()))?;
    Ok(Some(state))
}

/// Load everything needed to resume training.
pub(crate) fn load_training(dir: &Path) -> anyhow::Result<(Net, Adam, TrainState)> {
    let net = checkpoint::load_model(dir)?;
    let spath = dir.join(STATE_FILE);
    let text = motion::format::read_text(&spath).with_context(|| {
        format!(
            "checkpoint {}: cannot read {STATE_FILE} (nothing to resume)",
            dir.display()
        )
    })?;
    let state: TrainState = serde_json::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{}:{}: field state: {e}", spath.display(), e.line()))?;
    let opath = dir.join(OPTIMIZER_FILE);
    // Adam's two moments per parameter, the step, and a header.
    let max_bytes = 2 * 4 * net.parameter_count() as u64 + (2 << 20);
    let t = checkpoint::read_tensors_bounded(&opath, max_bytes)?;
    let mut adam = Adam::new(&net);
    for (k, (name, var)) in net.vars.iter().enumerate() {
        for (which, dst) in [("m", &mut adam.m[k]), ("v", &mut adam.v[k])] {
            let key = format!("{which}.{name}");
            let v = t
                .get(&key)
                .with_context(|| format!("{}: lacks `{key}`", opath.display()))?
                .to_vec1::<f32>()?;
            anyhow::ensure!(
                v.len() == var.elem_count(),
                "{}: `{key}` has the wrong size",
                opath.display()
            );
            *dst = v;
        }
    }
    adam.step = t
        .get("step")
        .with_context(|| format!("{}: lacks `step`", opath.display()))?
        .to_vec1::<i64>()?[0] as u64;
    Ok((net, adam, state))
}
