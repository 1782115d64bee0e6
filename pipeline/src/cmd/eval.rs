//! `neft eval`: MPJPE per future frame of a checkpoint on the test subject, or a
//! side-by-side comparison of evaluated runs.

use anyhow::Context;
use model::eval::{self, Protocol};
use std::path::PathBuf;

#[derive(clap::Args, Clone, Debug)]
pub struct EvalArgs {
    /// Checkpoint folder (config.json + model.safetensors).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Data folder (raw or retimed) holding the test subject S5.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Output folder (mpjpe.json, mpjpe.csv, mpjpe.md, predictions.csv, mpjpe.png).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Anchor CSV giving the cycle periods when the folder has no manifest.json.
    #[arg(long)]
    pub anchors: Option<PathBuf>,
    /// srnn256 (the benchmark) or dense.
    #[arg(long, default_value = "srnn256")]
    pub protocol: String,
    /// Start-frame step of the dense protocol (1 to 100000; default 5).
    #[arg(long, value_parser = crate::limits::count(1, 100_000))]
    pub dense_step: Option<usize>,
    /// Compare evaluated runs (folders with mpjpe.json) instead.
    #[arg(long, num_args = 1.., conflicts_with_all = ["checkpoint", "data", "out", "anchors", "zero_older"])]
    pub compare: Vec<PathBuf>,
    /// With --compare: also plot MPJPE per future frame to this PNG.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Precision of the matrix products: f32 (the default: the reported error
    /// is the weights', whatever they were trained in), or bf16 (f32
    /// accumulation, as `neft predict` serves a bf16-trained checkpoint).
    #[arg(long, default_value = "f32")]
    pub precision: model::Precision,
    /// Evaluate a `stack` checkpoint of more than one window with its older
    /// windows zeroed (the `--zero-older` control's input): what the same
    /// weights predict without them. The report names the model `…-zeroed`.
    #[arg(long)]
    pub zero_older: bool,
}

/// The dense protocol's start-frame step when `--dense-step` is not given.
const DENSE_STEP: usize = 5;

pub fn run(a: &EvalArgs) -> anyhow::Result<()> {
    model::runtime::configure_threads();
    anyhow::ensure!(
        a.plot.is_none() || !a.compare.is_empty(),
        "--plot draws a comparison: give the evaluated runs with --compare"
    );
    if !a.compare.is_empty() {
        let mut runs = Vec::new();
        for r in &a.compare {
            let name = r
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| r.display().to_string());
            runs.push((name, eval::read_report(r)?));
        }
        print!("{}", eval::compare_table(&runs));
        if let Some(p) = &a.plot {
            let series: Vec<(String, Vec<f64>)> = runs
                .iter()
                .map(|(n, r)| (n.clone(), r.average.clone()))
                .collect();
            plots::mpjpe_per_frame(
                p,
                "MPJPE per future frame (S5, average)",
                &runs[0].1.frames_ms,
                &series,
            )?;
        }
        return Ok(());
    }
    let ckpt = a
        .checkpoint
        .as_ref()
        .context("--checkpoint is required (or --compare RUN...)")?;
    let data_dir = a.data.as_ref().context("--data is required")?;
    let out = a.out.as_ref().context("--out is required")?;
    let protocol = match a.protocol.as_str() {
        "srnn256" => {
            // srnn256's start frames are fixed: a step would be silently ignored.
            anyhow::ensure!(
                a.dense_step.is_none(),
                "--dense-step applies to --protocol dense only (srnn256's 256 start frames are fixed)"
            );
            Protocol::Srnn256
        }
        "dense" => Protocol::Dense {
            step: a.dense_step.unwrap_or(DENSE_STEP),
        },
        p => anyhow::bail!("unknown --protocol `{p}` (expected srnn256 or dense)"),
    };
    // Claimed before the work: never over a folder the user owns or an input.
    let mut inputs = vec![ckpt.as_path(), data_dir.as_path()];
    inputs.extend(a.anchors.as_deref());
    motion::atomic::check_output(out, "eval", &inputs)?;
    let net = if a.zero_older {
        model::checkpoint::load_model_zero_older(ckpt)?
    } else {
        model::checkpoint::load_model(ckpt)?
    };
    net.set_precision(a.precision);
    let periods = model::data::PeriodSource::for_folder(data_dir, a.anchors.as_deref())?;
    let seqs = model::data::load(data_dir, &motion::skeleton::TEST_SUBJECTS, &periods)?;
    let mut ev = eval::evaluate(&net, &seqs, protocol)?;
    // Gait phases only mean something where every cycle lasts exactly one period.
    if matches!(periods, model::data::PeriodSource::Manifest(..)) {
        ev.set_phases(&seqs)?;
    }
    ev.report.checkpoint = ckpt.display().to_string();
    ev.report.data = data_dir.display().to_string();
    eval::write_evaluation(out, &ev, &crate::figures::Plots)?;
    print!("{}", eval::markdown_table(&ev.report));
    Ok(())
}
