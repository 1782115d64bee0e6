//! `neft synth`, `neft retime`, `neft fk`: the data stage.

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use motion::fk::{flatten, positions, FkOptions};
use retime::warp::{AnchorSource, PeriodRounding, RetimeOptions};
use std::io::Write;
use std::path::PathBuf;

#[derive(clap::Args, Clone, Debug)]
pub struct SynthArgs {
    /// Output folder (S<subject>/<action>_<subaction>.txt plus anchors.csv and manifest.json).
    #[arg(long)]
    pub out: PathBuf,
    /// Random seed; the same seed gives byte-identical files.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn synth(a: &SynthArgs) -> Result<()> {
    let opts = retime::synth::SynthOptions {
        seed: a.seed,
        ..Default::default()
    };
    let seqs = retime::synth::write_dataset(&a.out, &opts)?;
    let frames: usize = seqs.iter().map(|s| s.motion.len()).sum();
    eprintln!(
        "wrote {} synthetic sequences ({} frames at 50 Hz) and anchors.csv to {}",
        seqs.len(),
        frames,
        a.out.display()
    );
    Ok(())
}

#[derive(clap::Args, Clone, Debug)]
pub struct RetimeArgs {
    /// Data folder in the Human3.6M layout.
    #[arg(long)]
    pub data: PathBuf,
    /// The authors' anchor CSV.
    #[arg(long, conflicts_with = "detect", required_unless_present = "detect")]
    pub anchors: Option<PathBuf>,
    /// Detect right-foot placements instead of reading a CSV.
    #[arg(long)]
    pub detect: bool,
    /// Output folder (same layout plus manifest.json); it appears atomically.
    #[arg(long)]
    pub out: PathBuf,
    /// Period rounding: even (half the period is a whole number of 25 Hz frames) or none.
    #[arg(long, default_value = "even")]
    pub period_rounding: PeriodRounding,
    /// Treat repeated anchors as errors instead of repairing them.
    #[arg(long)]
    pub strict: bool,
}

pub fn retime_options(a: &RetimeArgs) -> RetimeOptions {
    RetimeOptions {
        anchors: match &a.anchors {
            Some(p) => AnchorSource::Csv(p.clone()),
            None => AnchorSource::Detect,
        },
        rounding: a.period_rounding,
        strict: a.strict,
        ..Default::default()
    }
}

pub fn retime(a: &RetimeArgs) -> Result<()> {
    let n = motion::dataset::discover(&a.data)?.len();
    let bar = ProgressBar::new(n as u64).with_style(
        ProgressStyle::with_template(
            "retime {bar:30} {pos}/{len} files  {elapsed} (eta {eta})  {msg}",
        )
        .unwrap(),
    );
    let manifest = retime::warp::retime_dataset(&a.data, &a.out, &retime_options(a), &|id| {
        bar.set_message(id.to_string());
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    let corrections: usize = manifest.sequences.iter().map(|s| s.corrections.len()).sum();
    eprintln!(
        "retimed {} sequences into {} ({} anchor corrections, see manifest.json) in {:.2} s",
        manifest.sequences.len(),
        a.out.display(),
        corrections,
        manifest.seconds
    );
    for s in &manifest.sequences {
        for c in &s.corrections {
            eprintln!("  {}: {}: {}", s.id, c.kind, c.detail);
        }
    }
    Ok(())
}

#[derive(clap::Args, Clone, Debug)]
pub struct FkArgs {
    /// A file in the expmap format.
    pub file: PathBuf,
    /// Keep every n-th frame (the protocol: 2, i.e. 25 Hz; 1 to 1000).
    #[arg(long, default_value_t = 2, value_parser = crate::limits::count(1, 1000))]
    pub every: usize,
    /// Keep the global root trajectory instead of zeroing it (the protocol zeroes it).
    #[arg(long)]
    pub keep_root: bool,
}

pub fn fk(a: &FkArgs) -> Result<()> {
    if a.every == 0 {
        bail!("--every must be at least 1");
    }
    let m = motion::format::read_motion(&a.file)?;
    let poses = positions(
        &m,
        FkOptions {
            every: a.every,
            keep_root: a.keep_root,
        },
    );
    let stdout = std::io::stdout();
    let mut w = std::io::BufWriter::new(stdout.lock());
    // Every position is checked before anything is printed: no partial output.
    for (t, p) in poses.iter().enumerate() {
        if let Some(j) = p.iter().position(|q| !q.is_finite()) {
            bail!(
                "{}: output frame {} joint {j}: forward kinematics gave a non-finite position",
                a.file.display(),
                t + 1
            );
        }
    }
    for p in &poses {
        let v = flatten(p);
        let line: Vec<String> = v.iter().map(|x| format!("{x:.4}")).collect();
        writeln!(w, "{}", line.join(",")).context("writing to stdout")?;
    }
    w.flush()?;
    Ok(())
}
