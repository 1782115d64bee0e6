//! The NeFT-Net predictor: the History Repeats Itself baseline (attention over
//! sliding sub-sequences + a residual GCN in the DCT domain) and its N-window
//! fusions (`stack`, `attend`), with the protocol's dataset, training and
//! evaluation.
//!
//! Public: the network ([`Net`], [`Mode`]) and its configurations ([`config`]),
//! [`Predictor`], [`train`], [`eval`], model folders ([`checkpoint`]), the
//! dataset ([`data`]), the [`Figures`] a caller draws and [`runtime`], where callers
//! choose threads and learn which units the products run on. The switches
//! between the fast and the plain path and between product units
//! (`Net::forward_with`, `Net::force_unit`, `Net::set_eval_tiles`,
//! `train::part_gradients_with`) exist only with the `testing` feature, which
//! this crate's tests turn on.
//!
//! Internal: `kernels` (matrix products, fused rows, the GCN engine) and `mt`
//! (the protocol's numpy-equal draws). Dependencies point one way:
//! `config`, `rng` ← `kernels` ← `net` ← `checkpoint` ← `train`; `data`, `mt`,
//! `figures` ← `eval` ← `train`.

pub mod checkpoint;
pub mod config;
pub mod data;
pub mod eval;
mod figures;
mod kernels;
mod mt;
pub mod net;
pub mod rng;
pub mod runtime;
pub mod train;

pub use candle_core::Device;
pub use config::{Fusion, ModelConfig, Precision, ProductCount};
pub use figures::{Figures, NoFigures};
pub use glam;
pub use net::{Mode, Net};
pub use train::TrainConfig;

use candle_core::Tensor;
use motion::fk::Pose;
use std::path::Path;

/// A trained model ready to predict from 32-joint poses.
pub struct Predictor {
    net: Net,
}

impl Predictor {
    /// Load a checkpoint folder (config.json + model.safetensors).
    pub fn load(checkpoint_dir: &Path) -> anyhow::Result<Predictor> {
        Ok(Predictor {
            net: checkpoint::load_model(checkpoint_dir)?,
        })
    }

    pub fn from_net(net: Net) -> Predictor {
        Predictor { net }
    }

    /// The same predictor on another device.
    pub fn on_device(self, device: &Device) -> anyhow::Result<Predictor> {
        Ok(Predictor {
            net: self.net.to_device(device)?,
        })
    }

    pub fn config(&self) -> &ModelConfig {
        &self.net.cfg
    }

    pub fn net(&self) -> &Net {
        &self.net
    }

    /// 25 Hz frames of history needed, including older windows (the period is
    /// rounded to whole 25 Hz frames, see [`ModelConfig::shift`]).
    pub fn history_frames(&self, period_25hz: f64) -> usize {
        self.net.cfg.history_frames(period_25hz)
    }

    /// Frames predicted per call (10).
    pub fn future_frames(&self) -> usize {
        self.net.cfg.future
    }

    /// history: 32-joint poses (mm, root zeroed, 25 Hz), oldest first, len >= history_frames(period).
    /// Returns the next future_frames() 32-joint poses (22 predicted, JOINTS_COPIED filled, others as in the last observed frame).
    pub fn predict(&self, history: &[Pose], period_25hz: f64) -> anyhow::Result<Vec<Pose>> {
        Ok(self
            .predict_batch(&[history], period_25hz)?
            .pop()
            .expect("one history gives one prediction"))
    }

    /// [`Predictor::predict`] for several histories in one forward pass (one
    /// batch): each history as `predict` takes it, one prediction per history.
    pub fn predict_batch(
        &self,
        histories: &[&[Pose]],
        period_25hz: f64,
    ) -> anyhow::Result<Vec<Vec<Pose>>> {
        let cfg = &self.net.cfg;
        let need = self.history_frames(period_25hz);
        if histories.is_empty() {
            return Ok(Vec::new());
        }
        if cfg.windows > 1 {
            config::check_period(period_25hz)?;
        }
        for (b, history) in histories.iter().enumerate() {
            let which = if histories.len() > 1 {
                format!("history {}: ", b + 1)
            } else {
                String::new()
            };
            anyhow::ensure!(
                history.len() >= need,
                "{which}history has {} frames, the {} model needs {need} (period {period_25hz} frames at 25 Hz)",
                history.len(),
                cfg.name()
            );
            if let Some((t, j)) = history.iter().enumerate().find_map(|(t, p)| {
                p.iter()
                    .position(|q| !q.is_finite() || q.abs().max_element() > 1e7)
                    .map(|j| (t, j))
            }) {
                anyhow::bail!(
                    "{which}history frame {}: joint {j}: position is not finite or beyond ±1e7 mm",
                    t + 1
                );
            }
        }
        let shift = if cfg.windows > 1 {
            cfg.shift(period_25hz)
        } else {
            0
        };
        let batch = histories.len();
        let mut windows = Vec::with_capacity(cfg.windows);
        for i in 0..cfg.windows {
            let mut buf = Vec::with_capacity(batch * cfg.history * 66);
            for history in histories {
                let first = history.len() - cfg.history - i * shift;
                for p in &history[first..first + cfg.history] {
                    buf.extend_from_slice(&data::used_values(p));
                }
            }
            windows.push(Tensor::from_vec(
                buf,
                (batch, cfg.history, 66),
                self.net.device(),
            )?);
        }
        let fwd = self.net.forward(&windows, Mode::Eval)?;
        let v = fwd.frames.flatten_all()?.to_vec1::<f32>()?;
        let per = v.len() / batch;
        let mut out = Vec::with_capacity(batch);
        for (b, history) in histories.iter().enumerate() {
            let poses = eval::fill_poses(
                &v[b * per..(b + 1) * per],
                cfg.kernel,
                cfg.future,
                &history[history.len() - 1],
            );
            // A prediction that overflowed is an error, never an output.
            anyhow::ensure!(
                poses.iter().all(|p| p.iter().all(|q| q.is_finite())),
                "the {} model predicted a non-finite position (weights or input out of range)",
                cfg.name()
            );
            out.push(poses);
        }
        Ok(out)
    }
}

/// The compute device named on the command line: `cpu`, or `cuda` / `cuda:N`
/// (builds with the `cuda` feature only).
pub fn select_device(name: &str) -> anyhow::Result<Device> {
    let (kind, ordinal) = match name.split_once(':') {
        Some((k, o)) => (
            k,
            o.parse::<usize>()
                .map_err(|_| anyhow::anyhow!("device `{name}`: `{o}` is not a GPU number"))?,
        ),
        None => (name, 0),
    };
    match kind {
        "cpu" => Ok(Device::Cpu),
        "cuda" if cfg!(feature = "cuda") => Device::new_cuda(ordinal)
            .map_err(|e| anyhow::anyhow!("device `{name}`: CUDA is not usable here: {e}")),
        "cuda" => anyhow::bail!(
            "device `{name}`: this build has no CUDA support; rebuild with `bash scripts/build-cuda.sh` (cargo build --release --features cuda, with nvcc from pinned wheels)"
        ),
        _ => anyhow::bail!("unknown device `{name}` (expected cpu, cuda or cuda:N)"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_names() {
        assert!(select_device("cpu").unwrap().is_cpu());
        let e = select_device("gpu").unwrap_err().to_string();
        assert!(e.contains("unknown device `gpu`"), "{e}");
        let e = select_device("cuda:x").unwrap_err().to_string();
        assert!(e.contains("not a GPU number"), "{e}");
        if !cfg!(feature = "cuda") {
            let e = select_device("cuda").unwrap_err().to_string();
            assert!(e.contains("--features cuda"), "{e}");
        }
    }
}
