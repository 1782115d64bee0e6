//! `neft fk`: forward kinematics of one file, one CSV row per frame.

use anyhow::{bail, Context, Result};
use motion::fk::{flatten, positions, FkOptions};
use std::io::Write;
use std::path::PathBuf;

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

pub fn run(a: &FkArgs) -> Result<()> {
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
