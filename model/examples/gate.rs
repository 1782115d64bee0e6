//! How much of the older windows the `stack` fusion's gate lets through.
//!
//! For every start frame of every sequence with complete history (as
//! training samples are drawn, but with no skipping), the distance ‖Δ‖ (mm, over
//! the 66 model values) between each frame of window i and the same frame of
//! window i − 1, and the gate exp(−‖Δ‖/τ) that multiplies window i's frames.
//!
//! `cargo run --release -p model --example gate -- RETIMED_DIR [WINDOWS] [TAU_MM]`
//! (defaults 3 and 1, the faithful setting).

use model::data::{self, PeriodSource};
use model::{Fusion, ModelConfig};
use std::path::PathBuf;

fn main() {
    if let Err(e) = run() {
        eprintln!("gate: {e:#}");
        std::process::exit(2);
    }
}

fn run() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let usage = "usage: gate RETIMED_DIR [WINDOWS] [TAU_MM]";
    let dir = PathBuf::from(args.next().ok_or_else(|| anyhow::anyhow!(usage))?);
    let windows: usize = match args.next() {
        Some(w) => w
            .parse()
            .ok()
            .filter(|w| (2..=8).contains(w))
            .ok_or_else(|| anyhow::anyhow!("WINDOWS `{w}`: expected 2 to 8"))?,
        None => 3,
    };
    let tau: f64 = match args.next() {
        Some(t) => t
            .parse()
            .ok()
            .filter(|t: &f64| t.is_finite() && *t > 0.0)
            .ok_or_else(|| anyhow::anyhow!("TAU_MM `{t}`: expected a positive number"))?,
        None => 1.0,
    };
    let cfg = ModelConfig {
        windows,
        fusion: Fusion::Stack,
        tau,
        ..ModelConfig::default()
    };
    let periods = PeriodSource::for_folder(&dir, None)?;
    println!("{windows} windows, τ = {tau} mm, {}", dir.display());
    println!("| subjects | gated frames | ‖Δ‖ min | 1 % | median | 99 % | largest gate | median gate | frames with gate > 1e-7 |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for (name, subjects) in [
        ("S1, S6, S7, S8, S9 (training)", vec![1u32, 6, 7, 8, 9]),
        ("S11 (validation)", vec![11]),
        ("S5 (test)", vec![5]),
    ] {
        let seqs = data::load(&dir, &subjects, &periods)?;
        let samples = data::training_samples(&seqs, &cfg, 1)?;
        let mut dist = Vec::new();
        for s in &samples {
            let seq = &seqs[s.seq];
            let shift = data::shift_for(seq, &cfg)?;
            for i in 1..windows {
                for t in 0..cfg.history {
                    // Complete history: start ≥ (windows − 1)·shift.
                    let newer = s.start + t - (i - 1) * shift;
                    let older = newer - shift;
                    let row = |f: usize| &seq.frames[f * 66..(f + 1) * 66];
                    let d2: f64 = row(older)
                        .iter()
                        .zip(row(newer))
                        .map(|(a, b)| (*a as f64 - *b as f64).powi(2))
                        .sum();
                    dist.push(d2.sqrt());
                }
            }
        }
        dist.sort_by(f64::total_cmp);
        let q = |p: f64| dist[((dist.len() - 1) as f64 * p).round() as usize];
        let gate = |d: f64| (-d / tau).exp();
        let open = dist.iter().filter(|&&d| gate(d) > 1e-7).count();
        println!(
            "| {name} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2e} | {:.2e} | {open} ({:.2} %) |",
            dist.len(),
            dist[0],
            q(0.01),
            q(0.5),
            q(0.99),
            gate(dist[0]),
            gate(q(0.5)),
            100.0 * open as f64 / dist.len() as f64
        );
    }
    Ok(())
}
