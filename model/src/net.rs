//! The network: attention over sliding sub-sequences (History Repeats Itself), its
//! N-window fusions, and the residual graph convolution network in the DCT domain.
//!
//! Two implementations of the same function share the parameters:
//! the *fast* path (the GCN as one hand-scheduled op, see `kernels/gcn`; attention
//! applied before the DCT by linearity; im2col convolutions) and the
//! *plain* path, an op-for-op transcription of the reference (batch-major, one DCT
//! per sub-sequence, stock candle ops). Tests check they agree.

use crate::config::{Fusion, ModelConfig, CONV_K1, CONV_K2};
use crate::kernels::gcn::{BufferPool, GcnGrads, GcnWeights};
use crate::kernels::ops::{BatchStats, Dropout};
use crate::kernels::unit::{self, Unit};
use crate::rng::Rng;
use anyhow::Context;
use candle_core::{Device, Tensor, Var, D};
use params::{Params, Running};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

mod fast;
mod infer;
mod params;
mod plain;

/// Orthonormal DCT-II matrix of size n: D[k, i] = w_k cos(π (i + ½) k / n).
pub(crate) fn dct_matrix(n: usize) -> Vec<f64> {
    let mut d = vec![0.0; n * n];
    for k in 0..n {
        let w = if k == 0 {
            (1.0 / n as f64).sqrt()
        } else {
            (2.0 / n as f64).sqrt()
        };
        for i in 0..n {
            d[k * n + i] =
                w * (std::f64::consts::PI * (i as f64 + 0.5) * k as f64 / n as f64).cos();
        }
    }
    d
}

/// Forward mode.
#[derive(Clone, Copy, Debug)]
pub enum Mode {
    /// Batch statistics and dropout; masks from `seed`, indexed as if this batch
    /// started at sample `batch_offset` of a larger one.
    Train { seed: u64, batch_offset: usize },
    /// Running statistics, no dropout.
    Eval,
}

pub struct Forward {
    /// Predicted M + future frames [B, M + future, features] (last M observed, then the future).
    pub frames: Tensor,
    /// Batch statistics per batch-norm layer (training mode only), in layer order.
    pub stats: Vec<BatchStats>,
    /// Fast path in training mode: the GCN parameters' gradients arrive here
    /// after the backward pass (see [`Net::gradients`]).
    pub(crate) gcn_grads: Option<Arc<Mutex<Option<GcnGrads>>>>,
}

pub struct Net {
    pub(crate) cfg: ModelConfig,
    /// Trainable parameters, layer by layer: what both paths read.
    pub(crate) params: Params,
    /// The same parameters by name, in name order (checkpoints, the optimizer,
    /// gradients); derived from `params` at construction.
    pub(crate) vars: BTreeMap<String, Var>,
    /// Batch-norm running statistics per batch-normalised layer, in layer order
    /// (not trained).
    pub(crate) running: Mutex<Vec<Running>>,
    /// The GCN's parameters as plain arrays for the fast path; rebuilt after
    /// any parameter or statistics change (see [`Net::invalidate`]).
    gcn_cache: Mutex<Option<Arc<GcnWeights>>>,
    att_cache: Mutex<Option<Arc<infer::AttentionWeights>>>,
    pool: Arc<BufferPool>,
    /// Threads of one evaluation-mode GCN forward (1 or 2).
    eval_threads: AtomicUsize,
    /// Evaluation-mode GCN products on the AMX tile unit where there is one.
    eval_tiles: std::sync::atomic::AtomicBool,
    /// Precision of the fast path's matrix products, and the unit they run on.
    products: Mutex<(crate::Precision, Unit)>,
    dct: Tensor,
    idct: Tensor,
    device: Device,
}

impl Net {
    /// A freshly initialised network (PyTorch's default initialisations: graph
    /// convolutions uniform ±1/√out, convolutions uniform ±1/√fan_in, BN γ=1, β=0).
    pub fn new(cfg: &ModelConfig, seed: u64) -> anyhow::Result<Net> {
        cfg.validate()?;
        let mut fresh = params::Fresh {
            rng: Rng::new(seed ^ 0x0005_eed0_f9e7),
            device: Device::Cpu,
        };
        let params = Params::build(cfg, &mut fresh)?;
        let running = Params::build_running(cfg, &mut fresh)?;
        Self::assemble(cfg.clone(), params, running)
    }

    fn assemble(cfg: ModelConfig, params: Params, running: Vec<Running>) -> anyhow::Result<Net> {
        let dev = Device::Cpu;
        let t = cfg.subseq();
        // Without the DCT (an ablation) its matrix is the identity: the values,
        // the last frames and the output are frames.
        let full = if cfg.dct {
            dct_matrix(t)
        } else {
            (0..t * t)
                .map(|i| if i / t == i % t { 1.0 } else { 0.0 })
                .collect()
        };
        let dct: Vec<f32> = full[..cfg.dct_n * t].iter().map(|&x| x as f32).collect();
        // Inverse of the orthonormal DCT = its transpose; keep the first dct_n columns.
        let mut idct = vec![0f32; t * cfg.dct_n];
        for i in 0..t {
            for k in 0..cfg.dct_n {
                idct[i * cfg.dct_n + k] = full[k * t + i] as f32;
            }
        }
        Ok(Net {
            dct: Tensor::from_vec(dct, (cfg.dct_n, t), &dev)?,
            idct: Tensor::from_vec(idct, (t, cfg.dct_n), &dev)?,
            cfg,
            vars: params.named(),
            params,
            running: Mutex::new(running),
            gcn_cache: Mutex::new(None),
            att_cache: Mutex::new(None),
            pool: Arc::new(BufferPool::default()),
            eval_threads: AtomicUsize::new(
                std::thread::available_parallelism().map_or(1, |n| n.get().min(2)),
            ),
            eval_tiles: std::sync::atomic::AtomicBool::new(true),
            products: Mutex::new((crate::Precision::F32, Unit::F32)),
            device: dev,
        })
    }

    /// The same network on another device (parameters copied). The fused CPU
    /// kernels of the fast path run on the CPU only; elsewhere `forward` takes
    /// the plain path.
    pub fn to_device(self, device: &Device) -> anyhow::Result<Net> {
        if device.same_device(&self.device) {
            return Ok(self);
        }
        let params = self
            .params
            .try_map(&|v| Ok(Var::from_tensor(&v.as_tensor().to_device(device)?)?))?;
        let running = self.running.into_inner().unwrap();
        let mut net = Self::assemble(self.cfg, params, running)?;
        net.dct = net.dct.to_device(device)?;
        net.idct = net.idct.to_device(device)?;
        net.device = device.clone();
        Ok(net)
    }

    /// Rebuild from named tensors (weights and running statistics), checking every
    /// name and shape against the configuration.
    pub fn from_tensors(
        cfg: &ModelConfig,
        tensors: &BTreeMap<String, Tensor>,
    ) -> anyhow::Result<Net> {
        cfg.validate()?;
        let mut saved = params::Saved {
            tensors,
            used: Default::default(),
        };
        let params = Params::build(cfg, &mut saved)?;
        let running = Params::build_running(cfg, &mut saved)?;
        if let Some(name) = saved.unused() {
            anyhow::bail!("weights hold tensor `{name}` that the config does not use");
        }
        Self::assemble(cfg.clone(), params, running)
    }

    /// All tensors to save: parameters and running statistics.
    pub fn tensors(&self) -> anyhow::Result<BTreeMap<String, Tensor>> {
        let mut out = BTreeMap::new();
        for (k, v) in &self.vars {
            out.insert(k.clone(), v.as_tensor().to_device(&Device::Cpu)?);
        }
        let shape = (self.cfg.nodes(), self.cfg.hidden);
        let running = self.running.lock().unwrap();
        for (l, r) in params::bn_layer_names(self.cfg.stages)
            .iter()
            .zip(running.iter())
        {
            for (which, values) in [("running_mean", &r.mean), ("running_var", &r.var)] {
                out.insert(
                    format!("{l}.bn.{which}"),
                    Tensor::from_vec(values.clone(), shape, &Device::Cpu)?,
                );
            }
        }
        Ok(out)
    }

    /// Trainable parameter count (batch-norm running statistics excluded).
    pub fn parameter_count(&self) -> usize {
        self.vars.values().map(|v| v.elem_count()).sum()
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// Trainable parameters by name, in the order of [`Net::gradients`].
    pub fn parameters(&self) -> &BTreeMap<String, Var> {
        &self.vars
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Update running statistics from the batch statistics of one step (PyTorch's
    /// rule: momentum 0.1, unbiased variance). With data-parallel workers each
    /// worker normalises by its own part's statistics; the parts' statistics are
    /// averaged here.
    pub fn update_running(&self, parts: &[Vec<BatchStats>]) {
        self.invalidate();
        let mut running = self.running.lock().unwrap();
        for (li, r) in running.iter_mut().enumerate() {
            let k = parts.len() as f32;
            let mut mean = vec![0f32; parts[0][li].mean.len()];
            let mut var = vec![0f32; mean.len()];
            for p in parts {
                let s = &p[li];
                let unbias = s.count as f32 / (s.count.max(2) - 1) as f32;
                for i in 0..mean.len() {
                    mean[i] += s.mean[i] / k;
                    var[i] += s.var[i] * unbias / k;
                }
            }
            r.mean
                .iter_mut()
                .zip(&mean)
                .for_each(|(r, m)| *r = 0.9 * *r + 0.1 * m);
            r.var
                .iter_mut()
                .zip(&var)
                .for_each(|(r, v)| *r = 0.9 * *r + 0.1 * v);
        }
    }

    /// Frames of the older windows as the fusion sees them (`stack`: gated by
    /// exp(−‖Δ‖/τ) per frame, Δ = difference to the next newer window, and
    /// weighted 0.95, 0.8, …; or zeroed in the control). No gradient flows here.
    fn prepared_windows(&self, windows: &[Tensor]) -> anyhow::Result<Vec<Tensor>> {
        let h = self.cfg.history;
        let raw: Vec<Tensor> = windows
            .iter()
            .map(|w| -> anyhow::Result<Tensor> {
                let l = w.dim(1)?;
                anyhow::ensure!(l >= h, "window has {l} frames, needs {h}");
                Ok(w.narrow(1, 0, h)?.contiguous()?)
            })
            .collect::<anyhow::Result<_>>()?;
        if self.cfg.fusion != Fusion::Stack || raw.len() == 1 {
            return Ok(raw);
        }
        let mut out = vec![raw[0].clone()];
        for i in 1..raw.len() {
            if self.cfg.zero_older {
                out.push(raw[i].zeros_like()?);
                continue;
            }
            let dist = (&raw[i] - &raw[i - 1])?.sqr()?.sum_keepdim(2)?.sqrt()?;
            let gate = (dist * (-1.0 / self.cfg.tau))?.exp()?;
            let w = ModelConfig::stack_weight(i);
            out.push((raw[i].broadcast_mul(&gate)? * w)?);
        }
        Ok(out)
    }

    /// Two convolutions (k6, k5, no bias) + ReLU over time-major frames [B, L, C]
    /// as im2col matmuls; returns [B, L − 9, channels].
    fn conv_stack(
        &self,
        x: &Tensor,
        part: &params::ConvStack,
        fast: bool,
    ) -> anyhow::Result<Tensor> {
        let mut h = x.contiguous()?;
        for (k, w) in [(CONV_K1, &part.w1), (CONV_K2, &part.w2)] {
            let (b, l, c) = h.dims3()?;
            let lo = l + 1 - k;
            let col = if fast {
                h.apply_op1(crate::kernels::ops::Im2Col { k })?
            } else {
                let cols: Vec<Tensor> = (0..k)
                    .map(|j| h.narrow(1, j, lo))
                    .collect::<candle_core::Result<_>>()?;
                Tensor::cat(&cols, 2)?
            };
            let col = col.reshape((b * lo, k * c))?;
            let wt = w.as_tensor();
            let unit = self.product_unit();
            let prod = if fast && unit != Unit::F32 {
                col.apply_op2(wt, crate::kernels::bf16::Matmul { unit })?
            } else {
                col.matmul(wt)?
            };
            h = prod.relu()?.reshape((b, lo, wt.dim(1)?))?;
        }
        Ok(h)
    }

    /// DCT along the frame axis: [B, T, C] → [B, dct_n, C].
    fn dct_frames(&self, x: &Tensor) -> anyhow::Result<Tensor> {
        let b = x.dim(0)?;
        Ok(self.dct.broadcast_left(b)?.matmul(&x.contiguous()?)?)
    }

    /// The DCT of the last M frames padded by repeating the last frame `future` times.
    fn dct_last(&self, x: &Tensor) -> anyhow::Result<Tensor> {
        let (_, l, _) = x.dims3()?;
        let m = self.cfg.kernel;
        let last = x.narrow(1, l - 1, 1)?;
        let mut parts = vec![x.narrow(1, l - m, m)?];
        for _ in 0..self.cfg.future {
            parts.push(last.clone());
        }
        self.dct_frames(&Tensor::cat(&parts, 1)?)
    }

    /// Attention of `query` [B, 1, C] over the window `x` [B, L, 66]: weights
    /// (qᵀk + 1e-15)/Σ over the sliding sub-sequences, and the weighted sum of the
    /// sub-sequences' DCTs [B, dct_n, 66]. Returns (weights [B, P, 1], sum).
    pub fn attend(
        &self,
        x: &Tensor,
        query: &Tensor,
        fast: bool,
    ) -> anyhow::Result<(Tensor, Tensor)> {
        let cfg = &self.cfg;
        let key = self.conv_stack(
            &x.narrow(1, 0, cfg.history - cfg.future)?,
            &self.params.key,
            fast,
        )?;
        let score = (key.matmul(&query.transpose(1, 2)?)? + 1e-15)?;
        let att = score.broadcast_div(&score.sum_keepdim(1)?)?;
        let (b, _, c) = x.dims3()?;
        let (p, t) = (cfg.positions(), cfg.subseq());
        let subs: Vec<Tensor> = (0..p)
            .map(|s| x.narrow(1, s, t))
            .collect::<candle_core::Result<_>>()?;
        let subs = Tensor::stack(&subs, 1)?; // [B, P, T, C]
        let att_t = att.transpose(1, 2)?; // [B, 1, P]
        let sum = if fast {
            // Σ_s a_s·DCT(x_s) = DCT(Σ_s a_s·x_s): one DCT instead of P.
            let w = att_t
                .matmul(&subs.reshape((b, p, t * c))?)?
                .reshape((b, t, c))?;
            self.dct_frames(&w)?
        } else {
            let vals = self.dct_frames(&subs.reshape((b * p, t, c))?)?; // [B·P, dct_n, C]
            let vals = vals.reshape((b, p, cfg.dct_n * c))?;
            att_t.matmul(&vals)?.reshape((b, cfg.dct_n, c))?
        };
        Ok((att, sum))
    }

    /// GCN input [B, 2·dct_n, nodes] (batch-major, features then nodes).
    fn gcn_input(&self, windows: &[Tensor], fast: bool) -> anyhow::Result<Tensor> {
        let cfg = &self.cfg;
        let w = self.prepared_windows(windows)?;
        anyhow::ensure!(
            w.len() == cfg.windows,
            "model expects {} windows, got {}",
            cfg.windows,
            w.len()
        );
        let h = cfg.history;
        let query_of = |x: &Tensor| {
            self.conv_stack(
                &x.narrow(1, h - cfg.kernel, cfg.kernel)?,
                &self.params.query,
                fast,
            )
        };
        let per_window = |x: &Tensor, q: &Tensor| -> anyhow::Result<Tensor> {
            let (_, s) = self.attend(x, q, fast)?;
            Ok(s)
        };
        let input = if cfg.fusion == Fusion::Stack || cfg.windows == 1 {
            let mut blocks = Vec::new();
            for x in &w {
                let q = query_of(x)?;
                blocks.push(Tensor::cat(&[self.dct_last(x)?, per_window(x, &q)?], 1)?);
            }
            Tensor::cat(&blocks, 2)? // nodes: window 0's 66 first
        } else {
            let q = query_of(&w[0])?;
            let alpha = candle_nn::ops::softmax(self.alpha()?, 0)?;
            let mut mixed: Option<Tensor> = None;
            for (i, x) in w.iter().enumerate() {
                let s = per_window(x, &q)?.broadcast_mul(&alpha.narrow(0, i, 1)?)?;
                mixed = Some(match mixed {
                    None => s,
                    Some(m) => (m + s)?,
                });
            }
            Tensor::cat(&[self.dct_last(&w[0])?, mixed.unwrap()], 1)?
        };
        Ok(input)
    }

    fn layer_dropout(&self, mode: Mode, layer: usize) -> Option<Dropout> {
        match mode {
            Mode::Train { seed, batch_offset } => Some(Dropout {
                p: self.cfg.dropout as f32,
                seed: crate::rng::mix(seed, layer as u64) as u32,
                batch_offset,
            }),
            Mode::Eval => None,
        }
    }

    /// Replace a parameter's values (and drop the snapshots built from the old ones).
    pub fn set_parameter(&self, name: &str, values: &Tensor) -> anyhow::Result<()> {
        let var = self
            .vars
            .get(name)
            .with_context(|| format!("no parameter `{name}`"))?;
        var.set(values)?;
        self.invalidate();
        Ok(())
    }

    /// Forget cached parameter snapshots: call after changing parameters or
    /// running statistics (the optimizer and [`Net::update_running`] do).
    pub fn invalidate(&self) {
        *self.gcn_cache.lock().unwrap() = None;
        *self.att_cache.lock().unwrap() = None;
    }

    /// Threads used by one evaluation-mode forward of the GCN (1 or 2; default:
    /// 2 where the machine has two cores). Training workers use one each.
    pub fn set_eval_threads(&self, threads: usize) {
        self.eval_threads
            .store(threads.clamp(1, 2), Ordering::Relaxed);
    }

    pub fn eval_threads(&self) -> usize {
        self.eval_threads.load(Ordering::Relaxed)
    }

    /// Whether evaluation-mode GCN products may use the AMX tile unit (default:
    /// yes; used only where [`crate::runtime::amx_available`]). Off, they run on the
    /// vector units (tests compare the two).
    #[cfg(any(test, feature = "testing"))]
    pub fn set_eval_tiles(&self, tiles: bool) {
        self.eval_tiles.store(tiles, Ordering::Relaxed);
    }

    /// Precision of the fast path's matrix products, in training and
    /// evaluation (default f32). bf16 runs on [`Unit::selected`];
    /// the plain path always computes in f32.
    pub fn set_precision(&self, precision: crate::Precision) {
        *self.products.lock().unwrap() = (precision, unit::unit_for(precision));
    }

    /// bf16 products on `unit` (or the best unit below it that this CPU has):
    /// for tests and comparisons of the units.
    #[cfg(any(test, feature = "testing"))]
    pub fn force_unit(&self, unit: Unit) {
        let unit = [unit, Unit::Avx512Bf16, Unit::F32]
            .into_iter()
            .find(|u| *u <= unit && u.usable())
            .unwrap_or(Unit::F32);
        *self.products.lock().unwrap() = (crate::Precision::Bf16, unit);
    }

    pub fn precision(&self) -> crate::Precision {
        self.products.lock().unwrap().0
    }

    /// The unit the fast path's products run on (`Unit::F32` for f32).
    pub fn product_unit(&self) -> Unit {
        self.products.lock().unwrap().1
    }

    /// Whether evaluation-mode GCN products run on the tile unit.
    pub fn eval_tiles(&self) -> bool {
        self.eval_tiles.load(Ordering::Relaxed) && unit::amx_available()
    }

    fn values(var: &Var) -> anyhow::Result<Vec<f32>> {
        Ok(var.as_tensor().flatten_all()?.to_vec1::<f32>()?)
    }

    /// The `attend` fusion's window logits.
    fn alpha(&self) -> anyhow::Result<&Tensor> {
        Ok(self
            .params
            .alpha
            .as_ref()
            .context("the attend fusion of more than one window has no window weights")?
            .as_tensor())
    }

    /// Forward pass. `windows[i]` = window i (0 = current) as [B, ≥history, 66]
    /// frames, oldest first; only the first `history` frames of each are used.
    /// The fast path on the CPU, the plain path elsewhere.
    pub fn forward(&self, windows: &[Tensor], mode: Mode) -> anyhow::Result<Forward> {
        self.forward_path(windows, mode, true)
    }

    /// [`Net::forward`] on the path chosen: `fast: false` is the plain path
    /// everywhere (tests compare the two).
    #[cfg(any(test, feature = "testing"))]
    pub fn forward_with(
        &self,
        windows: &[Tensor],
        mode: Mode,
        fast: bool,
    ) -> anyhow::Result<Forward> {
        self.forward_path(windows, mode, fast)
    }

    pub(crate) fn forward_path(
        &self,
        windows: &[Tensor],
        mode: Mode,
        fast: bool,
    ) -> anyhow::Result<Forward> {
        let fast = fast && self.device.is_cpu();
        let windows: Vec<Tensor> = windows
            .iter()
            .map(|w| w.to_device(&self.device))
            .collect::<candle_core::Result<_>>()?;
        if fast && matches!(mode, Mode::Eval) {
            return Ok(Forward {
                frames: self.eval_native(&windows)?,
                stats: Vec::new(),
                gcn_grads: None,
            });
        }
        let input = self.gcn_input(&windows, fast)?;
        let mut stats = Vec::new();
        let mut gcn_grads = None;
        let coefs = if fast {
            self.gcn_fast(&input, mode, &mut stats, &mut gcn_grads)?
        } else {
            self.gcn_plain(&input, mode, &mut stats)?
        };
        let b = coefs.dim(0)?;
        let frames = self.idct.broadcast_left(b)?.matmul(&coefs)?;
        Ok(Forward {
            frames,
            stats,
            gcn_grads,
        })
    }
}

/// Mean per-joint L2 distance between predicted and target frames [B, T, 3·J].
///
/// Where a joint is hit exactly (distance 0) the norm's gradient d/‖d‖ is
/// undefined and sqrt's backward would give ∞·0 = NaN; there it is 0 instead
/// (torch.norm's choice). This does happen: late in training the M observed
/// frames are reproduced to ~0.02 mm on average, so all three f32 coordinates
/// of a joint can coincide with the target's.
/// Flooring the squared distance at the smallest normal f32 leaves every
/// non-zero squared distance of real coordinates unchanged, and the floor's
/// gradient is 0 below it.
pub fn mpjpe_loss(pred: &Tensor, target: &Tensor) -> anyhow::Result<Tensor> {
    let (b, t, f) = pred.dims3()?;
    let d = (pred - target)?.reshape((b, t, f / 3, 3))?;
    let sq = d.sqr()?.sum(D::Minus1)?;
    Ok(sq.maximum(f32::MIN_POSITIVE)?.sqrt()?.mean_all()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dct_matrix_is_orthonormal() {
        for n in [5, 20] {
            let d = dct_matrix(n);
            for i in 0..n {
                for j in 0..n {
                    let dot: f64 = (0..n).map(|k| d[i * n + k] * d[j * n + k]).sum();
                    let want = if i == j { 1.0 } else { 0.0 };
                    assert!((dot - want).abs() < 1e-12, "row {i}·row {j} = {dot}");
                }
            }
        }
    }

    /// `dct: false` (the `--no-dct` ablation): the values and the padded last
    /// frames are the frames themselves; with the DCT they are not.
    #[test]
    fn without_the_dct_the_network_sees_frames() {
        let small = ModelConfig {
            hidden: 8,
            stages: 1,
            conv_channels: 8,
            ..Default::default()
        };
        let nodct = ModelConfig {
            dct: false,
            ..small.clone()
        };
        nodct.validate().unwrap();
        assert_eq!(nodct.name(), "1w-nodct");
        let t = small.subseq();
        let x = Tensor::randn(0f32, 1.0, (2, t, 66), &Device::Cpu).unwrap();
        let same = |net: &Net| {
            let y = net.dct_frames(&x).unwrap();
            (y - &x)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        assert_eq!(same(&Net::new(&nodct, 1).unwrap()), 0.0);
        assert!(same(&Net::new(&small, 1).unwrap()) > 0.1);
        // dct_n must then be M + future.
        let bad = ModelConfig { dct_n: 10, ..nodct };
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("without the DCT"));
    }
}
