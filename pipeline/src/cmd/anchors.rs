//! `neft anchors detect|compare`.

use anyhow::Result;
use retime::anchors::{detect, matched, read_csv, strip_end_marker, DetectOptions};
use std::path::PathBuf;

#[derive(clap::Subcommand, Clone, Debug)]
pub enum AnchorsCommand {
    /// Print the right-foot placements detected in one file (50 Hz frames).
    Detect { file: PathBuf },
    /// Per file, how many annotated anchors a detected one matches within ±tolerance frames.
    Compare {
        #[arg(long)]
        data: PathBuf,
        #[arg(long)]
        anchors: PathBuf,
        /// Tolerance in 50 Hz frames.
        #[arg(long, default_value_t = 3)]
        tolerance: usize,
    },
}

pub fn run(c: &AnchorsCommand) -> Result<()> {
    match c {
        AnchorsCommand::Detect { file } => {
            let m = motion::format::read_motion(file)?;
            let a = detect(&m, DetectOptions::default());
            println!(
                "{}",
                a.iter()
                    .map(|x| x.to_string())
                    .collect::<Vec<_>>()
                    .join(",")
            );
            Ok(())
        }
        AnchorsCommand::Compare {
            data,
            anchors,
            tolerance,
        } => {
            let table = read_csv(anchors)?;
            // Every row's sequence present before anything is printed.
            for e in &table.entries {
                anyhow::ensure!(
                    e.id.path_in(data).is_file(),
                    "{}:{}: Dataset: {} names {}, which is not in {}",
                    anchors.display(),
                    e.line,
                    e.id.csv_name(),
                    e.id,
                    data.display()
                );
            }
            let (mut hit, mut total) = (0, 0);
            println!(
                "{:<24} {:>8} {:>8} {:>8} {:>7}",
                "sequence", "csv", "detected", "matched", "%"
            );
            for e in &table.entries {
                let path = e.id.path_in(data);
                let m = motion::format::read_motion(&path)?;
                let d = detect(&m, DetectOptions::default());
                // An end marker (the sequence's last frame) is not a placement.
                let (e, _) = strip_end_marker(e, m.len());
                let k = matched(&e.anchors, &d, *tolerance);
                println!(
                    "{:<24} {:>8} {:>8} {:>8} {:>6.1}%",
                    e.id.to_string(),
                    e.anchors.len(),
                    d.len(),
                    k,
                    100.0 * k as f64 / e.anchors.len() as f64
                );
                hit += k;
                total += e.anchors.len();
            }
            println!(
                "total: {hit} of {total} annotated anchors matched within ±{tolerance} frames ({:.1}%)",
                100.0 * hit as f64 / total.max(1) as f64
            );
            Ok(())
        }
    }
}
