//! `cargo xtask`: maintainer tools, kept out of the `neft` binary users install.
//!
//! - `cargo xtask results collect|report`: a finished training run collected into
//!   `docs/results/<run>/`, and docs/results.md's tables and figures regenerated
//!   from those folders.
//! - `cargo xtask torch-ref --out FILE`: the PyTorch reference's figures for
//!   `neft bench model --torch-ref FILE`.

use clap::{Parser, Subcommand};

mod questions;
mod results;
mod torch_ref;

#[derive(Parser)]
#[command(name = "xtask", about = "Maintainer tools of the NeFT-Net pipeline")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Committed results: collect a finished run, regenerate docs/results.md's tables and figures.
    #[command(subcommand)]
    Results(results::ResultsCommand),
    /// Time the PyTorch reference on the workloads of `neft bench model`.
    TorchRef(torch_ref::TorchRefArgs),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Results(c) => results::run(&c),
        Command::TorchRef(a) => torch_ref::run(&a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
