//! `neft train`: train a predictor on a data folder (raw or retimed).

use anyhow::Context;
use model::{data, Fusion, ModelConfig, TrainConfig};
use std::path::PathBuf;

#[derive(clap::Args, Clone, Debug)]
pub struct TrainArgs {
    /// Data folder (raw H3.6M layout or `neft retime` output).
    #[arg(long)]
    pub data: PathBuf,
    /// Checkpoint folder to write (rewritten atomically after every epoch).
    #[arg(long)]
    pub out: PathBuf,
    /// Anchor CSV giving the cycle periods when the folder has no manifest.json.
    #[arg(long)]
    pub anchors: Option<PathBuf>,
    /// `quick` (a few minutes) or `paper` (50 epochs, every start frame).
    #[arg(long, default_value = "quick")]
    pub preset: String,
    /// Number of windows N (1 to 16).
    #[arg(long, default_value_t = 1, value_parser = crate::limits::count(1, model::config::MAX_WINDOWS))]
    pub windows: usize,
    /// Fusion of N >= 2 windows: stack or attend.
    #[arg(long, default_value = "stack")]
    pub fusion: String,
    /// Extra shift (25 Hz frames) of each older window beyond the period.
    #[arg(long, default_value_t = 0, allow_hyphen_values = true, value_parser = crate::limits::signed(-1000, 1000))]
    pub offset: i64,
    /// Gate scale τ (mm) of the stack fusion (above 0, at most 1e6).
    #[arg(long, default_value_t = 1.0, value_parser = crate::limits::positive(1e6))]
    pub tau: f64,
    /// Stack control: older windows replaced by zeros.
    #[arg(long)]
    pub zero_older: bool,
    /// Ablation: the identity instead of the DCT (frames in, frames out; the same
    /// network otherwise).
    #[arg(long)]
    pub no_dct: bool,
    /// GCN hidden features (256 in the paper; 1 to 4096).
    #[arg(long, value_parser = crate::limits::count(1, model::config::MAX_WIDTH))]
    pub hidden: Option<usize>,
    /// Residual GCN blocks (12 in the paper; 1 to 256).
    #[arg(long, value_parser = crate::limits::count(1, model::config::MAX_STAGES))]
    pub stages: Option<usize>,
    /// Key/query convolution channels (256 in the paper; 1 to 4096).
    #[arg(long, value_parser = crate::limits::count(1, model::config::MAX_WIDTH))]
    pub conv_channels: Option<usize>,
    /// Epochs (1 to 100000).
    #[arg(long, value_parser = crate::limits::count(1, 100_000))]
    pub epochs: Option<usize>,
    /// Step between training start frames (1 to 100000).
    #[arg(long, value_parser = crate::limits::count(1, 100_000))]
    pub skip: Option<usize>,
    /// Step between validation start frames (1 to 100000).
    #[arg(long, value_parser = crate::limits::count(1, 100_000))]
    pub val_skip: Option<usize>,
    /// Samples per batch (1 to 65536).
    #[arg(long, value_parser = crate::limits::count(1, 65_536))]
    pub batch: Option<usize>,
    /// Learning rate (finite, above 0, at most 10).
    #[arg(long, value_parser = crate::limits::positive(10.0))]
    pub lr: Option<f64>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// Data-parallel workers (one per core; 1 to 1024).
    #[arg(long, value_parser = crate::limits::count(1, 1024))]
    pub workers: Option<usize>,
    /// Stop after this many epochs in total (checkpointed; continue with --resume; 1 to 100000).
    #[arg(long, value_parser = crate::limits::count(1, 100_000))]
    pub stop_after: Option<usize>,
    /// Compute device: cpu, or cuda[:N] in builds with the `cuda` feature.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Precision of the matrix products: bf16 (bf16 operands, f32
    /// accumulation; weights, optimizer, batch norm and loss stay f32) or f32.
    /// Default: bf16 on a CPU with the AMX tile unit, else f32; with --resume,
    /// the checkpoint's.
    #[arg(long)]
    pub precision: Option<model::Precision>,
    /// Continue the run stored in --out exactly.
    #[arg(long)]
    pub resume: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

impl TrainArgs {
    pub fn model_config(&self) -> anyhow::Result<ModelConfig> {
        let d = ModelConfig::default();
        let cfg = ModelConfig {
            windows: self.windows,
            fusion: self.fusion.parse::<Fusion>()?,
            offset: self.offset,
            tau: self.tau,
            zero_older: self.zero_older,
            dct: !self.no_dct,
            hidden: self.hidden.unwrap_or(d.hidden),
            stages: self.stages.unwrap_or(d.stages),
            conv_channels: self.conv_channels.unwrap_or(d.conv_channels),
            ..d
        };
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn train_config(&self) -> anyhow::Result<TrainConfig> {
        let p = TrainConfig::preset(&self.preset)?;
        Ok(TrainConfig {
            epochs: self.epochs.unwrap_or(p.epochs),
            skip: self.skip.unwrap_or(p.skip),
            val_skip: self.val_skip.unwrap_or(p.val_skip),
            batch: self.batch.unwrap_or(p.batch),
            lr: self.lr.unwrap_or(p.lr),
            seed: self.seed.unwrap_or(p.seed),
            workers: self.workers.unwrap_or(p.workers),
            precision: self
                .precision
                .unwrap_or_else(|| match self.device.as_str() {
                    "cpu" => default_precision(),
                    // The GPU runs the plain path, whose products are f32.
                    _ => model::Precision::F32,
                }),
            ..p
        })
    }
}

/// Precision of `neft train` unless told otherwise: bf16 where bf16 products run
/// on the AMX tile unit, f32 elsewhere. A full e50s4 run in bf16 on the tile unit
/// ended below the f32 run's MPJPE at every frame (by 0.34–1.13 %,
/// docs/results.md) at 1.3× its training speed; on AVX512-BF16 alone the products
/// measured slower than f32 here, so that unit stays opt-in.
pub fn default_precision() -> model::Precision {
    match model::runtime::product_unit(model::Precision::Bf16) {
        model::runtime::Unit::Amx => model::Precision::Bf16,
        _ => model::Precision::F32,
    }
}

pub fn run(a: &TrainArgs) -> anyhow::Result<()> {
    model::runtime::configure_threads();
    let cfg = a.model_config()?;
    let mut tc = a.train_config()?;
    if a.resume && a.precision.is_none() {
        // A resumed run keeps the precision it was started with.
        if let Some(state) = model::train::read_state(&a.out)? {
            tc.precision = state.train.precision;
        }
    }
    anyhow::ensure!(
        tc.epochs >= 1 && tc.batch >= 1 && tc.skip >= 1 && tc.val_skip >= 1 && tc.workers >= 1,
        "--epochs, --batch, --skip, --val-skip and --workers must be >= 1"
    );
    anyhow::ensure!(
        tc.lr.is_finite() && tc.lr > 0.0,
        "--lr {}: must be a finite number above 0",
        tc.lr
    );
    // The checkpoint folder is rewritten every epoch: claim it before any work.
    let mut inputs = vec![a.data.as_path()];
    inputs.extend(a.anchors.as_deref());
    motion::atomic::check_output(&a.out, "train", &inputs)?;
    // One training writes this checkpoint at a time, from the first epoch to the last.
    let _hold = motion::atomic::hold_output(&a.out)?;
    let periods = data::PeriodSource::for_folder(&a.data, a.anchors.as_deref())?;
    if cfg.windows > 1 {
        anyhow::ensure!(
            !matches!(periods, data::PeriodSource::None),
            "{}: a {}-window model needs cycle periods: the folder has no manifest.json, give --anchors CSV",
            a.data.display(),
            cfg.windows
        );
    }
    let train_seqs = data::load(&a.data, &motion::skeleton::TRAIN_SUBJECTS, &periods)
        .with_context(|| format!("loading training subjects from {}", a.data.display()))?;
    let val_seqs = data::load(&a.data, &motion::skeleton::VALIDATION_SUBJECTS, &periods)
        .with_context(|| format!("loading validation subject from {}", a.data.display()))?;
    let inputs = model::train::TrainInputs {
        model: cfg.clone(),
        train: tc.clone(),
        train_seqs: &train_seqs,
        val_seqs: &val_seqs,
        data_desc: a.data.display().to_string(),
        stop_after: a.stop_after,
        device: model::select_device(&a.device)?,
    };
    let net_params = model::Net::new(&cfg, 0)?.parameter_count();
    eprintln!(
        "training {} ({} parameters) on {}: {} epochs, skip {}, batch {}, {} workers, {} products ({})",
        cfg.name(),
        net_params,
        a.data.display(),
        tc.epochs,
        tc.skip,
        tc.batch,
        tc.workers,
        tc.precision,
        model::runtime::product_unit(tc.precision).name()
    );
    let state = model::train::train(&inputs, &a.out, a.resume, !a.quiet, &crate::figures::Plots)?;
    eprintln!(
        "done: {} epochs, last train loss {:.2} mm, val MPJPE {:.2} mm -> {}",
        state.epoch,
        state.train_loss.last().copied().unwrap_or(f64::NAN),
        state.val_mpjpe.last().copied().unwrap_or(f64::NAN),
        a.out.display()
    );
    Ok(())
}
