//! `neft retime`: every sequence retimed so that each right-foot cycle lasts one period.

use anyhow::Result;
use indicatif::{ProgressBar, ProgressStyle};
use retime::warp::{AnchorSource, PeriodRounding, RetimeOptions};
use std::path::PathBuf;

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

pub fn run(a: &RetimeArgs) -> Result<()> {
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
