//! Model folders: `config.json` (the model config) and `model.safetensors`
//! (weights + batch-norm running statistics). Training runs add their state to
//! the same folder (see `train::state`). Every save builds the whole folder
//! beside the target and renames it into place.

use crate::config::ModelConfig;
use crate::net::Net;
use anyhow::Context;
use candle_core::{Device, Tensor};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "model.safetensors";

pub(crate) fn write_net(dir: &Path, net: &Net) -> anyhow::Result<()> {
    let cfg = serde_json::to_string_pretty(&net.cfg)?;
    motion::atomic::write_file(&dir.join(CONFIG_FILE), cfg.as_bytes())?;
    let tensors: HashMap<String, Tensor> = net.tensors()?.into_iter().collect();
    let wpath = dir.join(WEIGHTS_FILE);
    candle_core::safetensors::save(&tensors, &wpath)
        .with_context(|| format!("{}: cannot write", wpath.display()))?;
    Ok(())
}

/// Save a bare model (config + weights) as the folder `dir`, atomically.
pub fn save_model(dir: &Path, net: &Net) -> anyhow::Result<()> {
    let staging = motion::atomic::StagingDir::for_stage(dir, "train", &[])
        .with_context(|| format!("creating {}", dir.display()))?;
    write_net(staging.path(), net)?;
    staging
        .commit()
        .with_context(|| format!("committing {}", dir.display()))?;
    Ok(())
}

fn read_config(dir: &Path) -> anyhow::Result<ModelConfig> {
    anyhow::ensure!(
        dir.is_dir(),
        "checkpoint {} does not exist (or is not a folder)",
        dir.display()
    );
    let path = dir.join(CONFIG_FILE);
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("checkpoint {}: cannot read {CONFIG_FILE}", dir.display()))?;
    parse_config(&text, &path)
}

/// Parse and check a checkpoint's `config.json`; `path` names it in errors.
pub fn parse_config(text: &str, path: &Path) -> anyhow::Result<ModelConfig> {
    let cfg: ModelConfig = serde_json::from_str(text)
        .map_err(|e| anyhow::anyhow!("{}:{}: field config: {e}", path.display(), e.line()))?;
    cfg.validate()
        .with_context(|| format!("{}", path.display()))?;
    Ok(cfg)
}

pub(crate) fn read_tensors(path: &Path) -> anyhow::Result<BTreeMap<String, Tensor>> {
    anyhow::ensure!(path.is_file(), "{} is missing", path.display());
    let t = candle_core::safetensors::load(path, &Device::Cpu)
        .map_err(|e| anyhow::anyhow!("{}: not a valid safetensors file: {e}", path.display()))?;
    Ok(t.into_iter().collect())
}

/// Load a model (config + weights) from a checkpoint folder, checking that the
/// weights match the config.
pub fn load_model(dir: &Path) -> anyhow::Result<Net> {
    load_with(dir, read_config(dir)?)
}

/// [`load_model`] for a `stack` checkpoint of more than one window, with its older
/// windows zeroed (the input of the `--zero-older` control): what the same weights
/// predict without the older windows. The model's name gains `-zeroed`.
pub fn load_model_zero_older(dir: &Path) -> anyhow::Result<Net> {
    let mut cfg = read_config(dir)?;
    anyhow::ensure!(
        cfg.windows > 1 && cfg.fusion == crate::config::Fusion::Stack,
        "checkpoint {} is a {} model: zeroing the older windows needs a `stack` model of \
         more than one window",
        dir.display(),
        cfg.name()
    );
    cfg.zero_older = true;
    load_with(dir, cfg)
}

fn load_with(dir: &Path, cfg: ModelConfig) -> anyhow::Result<Net> {
    let path = dir.join(WEIGHTS_FILE);
    let tensors = read_tensors(&path)?;
    // Weights that are not finite would predict NaN everywhere: refused at once.
    for (name, tensor) in &tensors {
        let values = tensor
            .to_dtype(candle_core::DType::F32)
            .and_then(|t| t.flatten_all()?.to_vec1::<f32>())
            .map_err(|e| anyhow::anyhow!("{}: tensor `{name}`: {e}", path.display()))?;
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            anyhow::bail!(
                "{}: tensor `{name}`: value {i} is {} (the weights are not finite)",
                path.display(),
                values[i]
            );
        }
    }
    Net::from_tensors(&cfg, &tensors).with_context(|| {
        format!(
            "{}: weights do not match {} ({} windows, {})",
            path.display(),
            dir.join(CONFIG_FILE).display(),
            cfg.windows,
            cfg.fusion
        )
    })
}
