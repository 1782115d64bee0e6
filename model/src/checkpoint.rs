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
    let text = motion::format::read_text(&path)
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

/// Read a safetensors file of at most `max_bytes` whole (the optimizer state,
/// whose tensors the caller checks by name and size).
pub(crate) fn read_tensors_bounded(
    path: &Path,
    max_bytes: u64,
) -> anyhow::Result<BTreeMap<String, Tensor>> {
    anyhow::ensure!(path.is_file(), "{} is missing", path.display());
    let size = std::fs::metadata(path)
        .with_context(|| format!("{}: cannot read", path.display()))?
        .len();
    anyhow::ensure!(
        size <= max_bytes,
        "{}: {size} bytes, more than the {max_bytes} this model's state can take; not loaded",
        path.display()
    );
    let t = candle_core::safetensors::load(path, &Device::Cpu)
        .map_err(|e| anyhow::anyhow!("{}: not a valid safetensors file: {e}", path.display()))?;
    Ok(t.into_iter().collect())
}

/// Most bytes of a safetensors header (names, dtypes, shapes and offsets).
const MAX_HEADER_BYTES: u64 = 1 << 20;

/// Read the weights of a model of configuration `cfg`. The file's header is
/// checked against the tensors the configuration needs (names, shapes, f32)
/// and its size against theirs before any tensor is read, so a file holding
/// anything else is refused without loading it.
pub(crate) fn read_tensors(
    path: &Path,
    cfg: &ModelConfig,
) -> anyhow::Result<BTreeMap<String, Tensor>> {
    use std::io::Read;
    anyhow::ensure!(path.is_file(), "{} is missing", path.display());
    let wanted: BTreeMap<String, Vec<usize>> = Net::new(cfg, 0)?
        .tensors()?
        .into_iter()
        .map(|(k, t)| (k, t.dims().to_vec()))
        .collect();
    let data_bytes: u64 = wanted
        .values()
        .map(|d| d.iter().product::<usize>() as u64 * 4)
        .sum();
    let size = std::fs::metadata(path)
        .with_context(|| format!("{}: cannot read", path.display()))?
        .len();
    anyhow::ensure!(
        size <= data_bytes + 8 + MAX_HEADER_BYTES,
        "{}: {size} bytes, more than the {data_bytes} bytes of weights the config needs (and a header); not loaded",
        path.display()
    );
    let mut f =
        std::fs::File::open(path).with_context(|| format!("{}: cannot read", path.display()))?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len)
        .map_err(|e| anyhow::anyhow!("{}: not a valid safetensors file: {e}", path.display()))?;
    let len = u64::from_le_bytes(len);
    anyhow::ensure!(
        len <= MAX_HEADER_BYTES.min(size.saturating_sub(8)),
        "{}: not a valid safetensors file: a header of {len} bytes",
        path.display()
    );
    let mut header = vec![0u8; len as usize];
    f.read_exact(&mut header)
        .map_err(|e| anyhow::anyhow!("{}: not a valid safetensors file: {e}", path.display()))?;
    let header: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&header)
        .map_err(|e| anyhow::anyhow!("{}: not a valid safetensors header: {e}", path.display()))?;
    for (name, entry) in &header {
        if name == "__metadata__" {
            continue;
        }
        let shown = motion::names::shown(name);
        let Some(dims) = wanted.get(name) else {
            anyhow::bail!(
                "{}: weights do not match the config: they hold tensor `{shown}` that the config does not use",
                path.display()
            );
        };
        let dtype = entry
            .get("dtype")
            .and_then(|d| d.as_str())
            .unwrap_or("none");
        anyhow::ensure!(
            dtype == "F32",
            "{}: weights do not match the config: tensor `{shown}` is stored as {}, but checkpoints hold F32 weights",
            path.display(),
            motion::names::shown(dtype)
        );
        let shape: Option<Vec<usize>> = entry.get("shape").and_then(|s| {
            s.as_array()?
                .iter()
                .map(|d| d.as_u64().map(|d| d as usize))
                .collect()
        });
        anyhow::ensure!(
            shape.as_ref() == Some(dims),
            "{}: weights do not match the config: tensor `{shown}` has shape {shape:?} but the config needs {dims:?}",
            path.display()
        );
    }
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
    let tensors = read_tensors(&path, &cfg)?;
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
