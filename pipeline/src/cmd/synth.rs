//! `neft synth`: a synthetic walking dataset in the Human3.6M layout.

use anyhow::Result;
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

pub fn run(a: &SynthArgs) -> Result<()> {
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
