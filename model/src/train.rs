//! Training: mean per-joint L2 loss over the M + future output frames, Adam
//! (candle-nn's AdamW update with weight decay 0, re-implemented so its moments can
//! be checkpointed), lr × 0.2^(1/epochs) per epoch, global gradient-norm clipping,
//! data parallelism over single-threaded workers, a checkpoint folder committed
//! atomically after every epoch, and exact resumption.

use crate::config::ModelConfig;
use crate::data::{self, Sample, Sequence};
use crate::kernels::ops::BatchStats;
use crate::net::{mpjpe_loss, Mode, Net};
use crate::rng::{mix, Rng};
use anyhow::Context;
use candle_core::Tensor;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

mod state;
pub use state::{read_state, TrainState, OPTIMIZER_FILE, PLOT_FILE, STATE_FILE};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub epochs: usize,
    /// Use every `skip`-th start frame of the training sequences.
    pub skip: usize,
    pub batch: usize,
    pub lr: f64,
    /// Global gradient-norm limit.
    pub max_norm: f64,
    pub seed: u64,
    /// Data-parallel workers (one per core), each on its share of the batch.
    pub workers: usize,
    /// Every `val_skip`-th start frame of the validation sequences.
    pub val_skip: usize,
    /// Precision of the matrix products (see `kernels/bf16.rs`); checkpoints from
    /// before the choice existed were trained in f32.
    #[serde(default)]
    pub precision: crate::Precision,
}

impl TrainConfig {
    /// `paper`: 50 epochs over every start frame. `quick`: a few minutes on two
    /// cores (4 epochs, every 20th start frame).
    pub fn preset(name: &str) -> anyhow::Result<TrainConfig> {
        let base = TrainConfig {
            epochs: 50,
            skip: 1,
            batch: 32,
            lr: 5e-4,
            max_norm: 1.0,
            seed: 1,
            workers: 2,
            val_skip: 5,
            precision: crate::Precision::F32,
        };
        match name {
            "paper" => Ok(base),
            "quick" => Ok(TrainConfig {
                epochs: 4,
                skip: 20,
                val_skip: 25,
                ..base
            }),
            _ => anyhow::bail!("unknown preset `{name}` (expected paper or quick)"),
        }
    }
    /// Learning rate of epoch `e` (0-based): lr · (0.2^(1/epochs))^e.
    pub fn lr_at(&self, epoch: usize) -> f64 {
        self.lr * 0.2f64.powf(epoch as f64 / self.epochs as f64)
    }
}

/// Adam moments, in the network's parameter order.
#[derive(Clone, Debug, PartialEq)]
pub struct Adam {
    pub step: u64,
    pub m: Vec<Vec<f32>>,
    pub v: Vec<Vec<f32>>,
}

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const ADAM_EPS: f64 = 1e-8;

impl Adam {
    pub fn new(net: &Net) -> Adam {
        let sizes: Vec<usize> = net.vars.values().map(|v| v.elem_count()).collect();
        Adam {
            step: 0,
            m: sizes.iter().map(|&n| vec![0.0; n]).collect(),
            v: sizes.iter().map(|&n| vec![0.0; n]).collect(),
        }
    }

    /// One update with gradients `g` (parameter order).
    pub fn update(&mut self, net: &Net, g: &[Vec<f32>], lr: f64) -> anyhow::Result<()> {
        let vars: Vec<_> = net.vars.iter().collect();
        anyhow::ensure!(
            g.len() == vars.len() && self.m.len() == vars.len() && self.v.len() == vars.len(),
            "Adam: {} parameters, {} gradients, {} moments",
            vars.len(),
            g.len(),
            self.m.len().min(self.v.len())
        );
        net.invalidate();
        self.step += 1;
        let bc1 = 1.0 - BETA1.powi(self.step as i32);
        let bc2 = 1.0 - BETA2.powi(self.step as i32);
        let step_size = (lr / bc1) as f32;
        let bc2_sqrt = bc2.sqrt() as f32;
        let (b1, b2) = (BETA1 as f32, BETA2 as f32);
        // Parameters are independent: updated in parallel on the current rayon
        // pool (the same values whatever the thread count).
        use rayon::prelude::*;
        vars.par_iter()
            .zip(self.m.par_iter_mut())
            .zip(self.v.par_iter_mut())
            .zip(g.par_iter())
            .try_for_each(|(((&(name, var), m), v), gk)| -> anyhow::Result<()> {
                let mut p = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
                anyhow::ensure!(
                    m.len() == p.len() && v.len() == p.len() && gk.len() == p.len(),
                    "Adam: `{name}` has {} values, its gradient {} and moments {}",
                    p.len(),
                    gk.len(),
                    m.len()
                );
                for (((p, m), v), &gi) in p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(gk) {
                    *m = b1 * *m + (1.0 - b1) * gi;
                    *v = b2 * *v + (1.0 - b2) * gi * gi;
                    *p -= step_size * *m / (v.sqrt() / bc2_sqrt + ADAM_EPS as f32);
                }
                net.set_parameter(name, &Tensor::from_vec(p, var.dims(), var.device())?)
            })?;
        Ok(())
    }
}

/// Loss, gradients (parameter order, flattened) and batch statistics of one
/// worker's part of a batch.
pub struct PartResult {
    pub loss: f32,
    pub grads: Vec<Vec<f32>>,
    pub stats: Vec<BatchStats>,
    pub samples: usize,
}

/// Forward + backward on one part of a batch.
pub fn part_gradients(
    net: &Net,
    seqs: &[Sequence],
    part: &[Sample],
    batch_offset: usize,
    seed: u64,
) -> anyhow::Result<PartResult> {
    part_gradients_path(net, seqs, part, batch_offset, seed, true)
}

/// [`part_gradients`] on the path chosen (`fast: false`: the plain path; tests
/// compare the two).
#[cfg(any(test, feature = "testing"))]
pub fn part_gradients_with(
    net: &Net,
    seqs: &[Sequence],
    part: &[Sample],
    batch_offset: usize,
    seed: u64,
    fast: bool,
) -> anyhow::Result<PartResult> {
    part_gradients_path(net, seqs, part, batch_offset, seed, fast)
}

fn part_gradients_path(
    net: &Net,
    seqs: &[Sequence],
    part: &[Sample],
    batch_offset: usize,
    seed: u64,
    fast: bool,
) -> anyhow::Result<PartResult> {
    let (windows, target) = data::gather(seqs, part, &net.cfg, true)?;
    let fwd = net.forward_path(&windows, Mode::Train { seed, batch_offset }, fast)?;
    let target = target.as_ref().unwrap().to_device(net.device())?;
    let loss = mpjpe_loss(&fwd.frames, &target)?;
    let grads = loss.backward()?;
    let out = net.gradients(&fwd, &grads)?;
    Ok(PartResult {
        loss: loss.to_scalar::<f32>()?,
        grads: out,
        stats: fwd.stats,
        samples: part.len(),
    })
}

/// (mean loss, gradients in parameter order, batch statistics per worker).
pub type BatchGradients = (f32, Vec<Vec<f32>>, Vec<Vec<BatchStats>>);

/// Gradients of a whole batch: split over `workers` single-threaded workers (each
/// normalising by its own part's batch statistics), combined as the
/// sample-weighted mean so they equal the full-batch mean loss's gradient.
pub fn batch_gradients(
    net: &Net,
    seqs: &[Sequence],
    batch: &[Sample],
    seed: u64,
    workers: usize,
    pool: Option<&rayon::ThreadPool>,
) -> anyhow::Result<BatchGradients> {
    let workers = workers.max(1).min(batch.len() / 2).max(1);
    let per = batch.len().div_ceil(workers);
    let parts: Vec<(usize, &[Sample])> = batch
        .chunks(per)
        .enumerate()
        .map(|(i, c)| (i * per, c))
        .collect();
    let results: Vec<anyhow::Result<PartResult>> = match pool {
        Some(pool) if parts.len() > 1 => pool.install(|| {
            use rayon::prelude::*;
            parts
                .par_iter()
                .map(|(off, p)| part_gradients(net, seqs, p, *off, seed))
                .collect()
        }),
        _ => parts
            .iter()
            .map(|(off, p)| part_gradients(net, seqs, p, *off, seed))
            .collect(),
    };
    let results: Vec<PartResult> = results.into_iter().collect::<anyhow::Result<_>>()?;
    let total = batch.len() as f32;
    let mut results = results.into_iter();
    let first = results.next().context("a batch without samples")?;
    // The first part's gradients, scaled in place, accumulate the others.
    let w = first.samples as f32 / total;
    let mut loss = w * first.loss;
    let mut grads = first.grads;
    grads.iter_mut().flatten().for_each(|a| *a *= w);
    let mut stats = vec![first.stats];
    for r in results {
        let w = r.samples as f32 / total;
        loss += w * r.loss;
        for (acc, g) in grads.iter_mut().zip(&r.grads) {
            acc.iter_mut().zip(g).for_each(|(a, x)| *a += w * x);
        }
        stats.push(r.stats);
    }
    Ok((loss, grads, stats))
}

/// One optimisation step's settings.
pub struct Step {
    /// Dropout seed of the step.
    pub seed: u64,
    pub workers: usize,
    pub lr: f64,
    pub max_norm: f64,
}

impl Step {
    /// One step on `batch`: gradients over the workers ([`batch_gradients`]),
    /// global-norm clipping, Adam (on `pool`'s threads) and the running
    /// statistics. Returns the batch's mean loss; a non-finite loss is an error
    /// and changes nothing.
    pub fn run(
        &self,
        net: &Net,
        adam: &mut Adam,
        seqs: &[Sequence],
        batch: &[Sample],
        pool: &rayon::ThreadPool,
    ) -> anyhow::Result<f32> {
        let (loss, mut grads, stats) =
            batch_gradients(net, seqs, batch, self.seed, self.workers, Some(pool))?;
        anyhow::ensure!(loss.is_finite(), "training diverged: loss {loss}");
        clip_global_norm(&mut grads, self.max_norm);
        pool.install(|| adam.update(net, &grads, self.lr))?;
        net.update_running(&stats);
        Ok(loss)
    }
}

/// Scale gradients so their global L2 norm is at most `max_norm` (PyTorch's
/// clip_grad_norm_). Returns the norm before clipping.
pub fn clip_global_norm(grads: &mut [Vec<f32>], max_norm: f64) -> f64 {
    // Eight running sums: one chain of dependent adds would be latency-bound.
    let mut lanes = [0f64; 8];
    for g in grads.iter() {
        let chunks = g.chunks_exact(8);
        for (i, &x) in chunks.remainder().iter().enumerate() {
            lanes[i] += (x as f64) * (x as f64);
        }
        for c in chunks {
            for (l, &x) in lanes.iter_mut().zip(c) {
                *l += (x as f64) * (x as f64);
            }
        }
    }
    let norm = lanes.iter().sum::<f64>().sqrt();
    let coef = max_norm / (norm + 1e-6);
    if coef < 1.0 {
        for g in grads.iter_mut() {
            g.iter_mut().for_each(|x| *x *= coef as f32);
        }
    }
    norm
}

/// Everything a training run needs.
pub struct TrainInputs<'a> {
    pub model: ModelConfig,
    pub train: TrainConfig,
    pub train_seqs: &'a [Sequence],
    pub val_seqs: &'a [Sequence],
    /// Human-readable description of the data (recorded in the checkpoint).
    pub data_desc: String,
    /// Stop (after checkpointing) once this many epochs are complete; resume later.
    pub stop_after: Option<usize>,
    /// Where the network runs (CPU: data-parallel workers; a GPU: one stream).
    pub device: candle_core::Device,
}

/// The fields in which two configurations differ, as `name: stored in the
/// checkpoint, X requested` (for the resume error).
fn differences<T: serde::Serialize>(stored: &T, asked: &T) -> String {
    let (Ok(serde_json::Value::Object(a)), Ok(serde_json::Value::Object(b))) =
        (serde_json::to_value(stored), serde_json::to_value(asked))
    else {
        return "the settings differ".into();
    };
    let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
    keys.sort();
    keys.dedup();
    let null = serde_json::Value::Null;
    keys.into_iter()
        .filter(|k| a.get(*k) != b.get(*k))
        .map(|k| {
            format!(
                "{k}: {} in the checkpoint, {} requested",
                a.get(k).unwrap_or(&null),
                b.get(k).unwrap_or(&null)
            )
        })
        .collect::<Vec<_>>()
        .join("; ")
}

/// Train into the checkpoint folder `out` (committed atomically after each
/// epoch). With `resume`, continue the run stored in `out` exactly.
/// Returns the final state.
pub fn train(
    inputs: &TrainInputs,
    out: &Path,
    resume: bool,
    progress: bool,
    figures: &dyn crate::Figures,
) -> anyhow::Result<TrainState> {
    let (net, mut adam, mut state) = if resume {
        let (net, adam, state) = state::load_training(out)?;
        anyhow::ensure!(
            net.cfg == inputs.model,
            "{}: the checkpoint's model config differs from the one requested ({}); resume with the run's own settings",
            out.display(),
            differences(&net.cfg, &inputs.model)
        );
        anyhow::ensure!(
            state.train.precision == inputs.train.precision,
            "{}: the run was trained in {} and resumes only in {} (asked for {})",
            out.display(),
            state.train.precision,
            state.train.precision,
            inputs.train.precision
        );
        anyhow::ensure!(
            state.train == inputs.train,
            "{}: the checkpoint's training config differs from the one requested ({}); resume with the run's own settings",
            out.display(),
            differences(&state.train, &inputs.train)
        );
        (net, adam, state)
    } else {
        let net = Net::new(&inputs.model, inputs.train.seed)?;
        let adam = Adam::new(&net);
        let state = TrainState {
            units: vec![],
            epoch: 0,
            rng: Rng::new(mix(inputs.train.seed, 0x7a11)),
            train: inputs.train.clone(),
            data: inputs.data_desc.clone(),
            train_loss: vec![],
            val_mpjpe: vec![],
            seconds: vec![],
            samples_per_s: vec![],
        };
        (net, adam, state)
    };
    let net = net.to_device(&inputs.device)?;
    let tc = &inputs.train;
    net.set_precision(tc.precision);
    // The fused CPU kernels (where the precision applies) run on the CPU only.
    let unit = if inputs.device.is_cpu() {
        net.product_unit().name()
    } else {
        "f32"
    };
    // Data parallelism is over CPU cores; a GPU takes the whole batch at once.
    let workers = if inputs.device.is_cpu() {
        tc.workers
    } else {
        1
    };
    let samples = data::training_samples(inputs.train_seqs, &net.cfg, tc.skip)?;
    let val = data::training_samples(inputs.val_seqs, &net.cfg, tc.val_skip)
        .context("validation sequences")?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(workers.max(1))
        .build()
        .context("starting worker threads")?;
    let steps = samples.len().div_ceil(tc.batch);
    let last = inputs.stop_after.unwrap_or(tc.epochs).min(tc.epochs);
    while state.epoch < last {
        let epoch = state.epoch;
        let lr = tc.lr_at(epoch);
        let mut order = samples.clone();
        state.rng.shuffle(&mut order);
        let epoch_seed = state.rng.next_u64();
        let bar = if progress {
            let b = indicatif::ProgressBar::new(steps as u64);
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "{prefix} [{bar:30}] {pos}/{len} {msg} ETA {eta}",
                )
                .unwrap()
                .progress_chars("=> "),
            );
            b.set_prefix(format!(
                "{} epoch {}/{}",
                net.cfg.name(),
                epoch + 1,
                tc.epochs
            ));
            b
        } else {
            indicatif::ProgressBar::hidden()
        };
        let t0 = Instant::now();
        let (mut loss_sum, mut n) = (0.0f64, 0usize);
        for (k, batch) in order.chunks(tc.batch).enumerate() {
            let step = Step {
                seed: mix(epoch_seed, k as u64),
                workers,
                lr,
                max_norm: tc.max_norm,
            };
            let loss = step
                .run(&net, &mut adam, inputs.train_seqs, batch, &pool)
                .with_context(|| format!("epoch {} step {k}", epoch + 1))?;
            loss_sum += loss as f64 * batch.len() as f64;
            n += batch.len();
            let el = t0.elapsed().as_secs_f64();
            bar.set_message(format!(
                "loss {:.2} mm | {:.0} samples/s",
                loss_sum / n as f64,
                n as f64 / el
            ));
            bar.inc(1);
        }
        bar.finish_and_clear();
        let secs = t0.elapsed().as_secs_f64();
        let v = crate::eval::mean_future_mpjpe(&net, inputs.val_seqs, &val)?;
        state.train_loss.push(loss_sum / n as f64);
        state.val_mpjpe.push(v);
        state.seconds.push(secs);
        state.samples_per_s.push(n as f64 / secs);
        state.units.push(unit.to_string());
        state.epoch += 1;
        if progress {
            eprintln!(
                "{} epoch {}/{}: train loss {:.2} mm, val MPJPE {:.2} mm, {:.0} samples/s, lr {:.2e}",
                net.cfg.name(),
                epoch + 1,
                tc.epochs,
                loss_sum / n as f64,
                v,
                n as f64 / secs,
                lr
            );
        }
        state::save_training(out, &net, &adam, &state, figures)?;
    }
    Ok(state)
}
