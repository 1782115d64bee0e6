//! `neft`: the NeFT-Net pipeline, one subcommand per stage, and `all`.

use clap::{Parser, Subcommand};

mod cmd;
mod config;
mod figures;
mod limits;
mod lock;
mod manifest;
#[cfg(test)]
mod mutation_tests;
mod stage;
mod stats;

use cmd::*;

#[derive(Parser)]
#[command(
    name = "neft",
    version,
    about = "NeFT-Net: rhythmic human-motion prediction from retimed walking"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write a synthetic walking dataset in the Human3.6M layout, with its anchor CSV.
    Synth(synth::SynthArgs),
    /// Retime every sequence so that each right-foot cycle lasts exactly one period.
    Retime(retime::RetimeArgs),
    /// Right-foot anchors: detect them, or compare detection with an annotated CSV.
    #[command(subcommand)]
    Anchors(anchors::AnchorsCommand),
    /// Forward kinematics of one file: one CSV row of 96 values (32 joints × xyz, mm) per frame.
    Fk(fk::FkArgs),
    /// Train a predictor.
    Train(train::TrainArgs),
    /// Evaluate a checkpoint (MPJPE per future frame), or compare evaluated runs.
    Eval(eval::EvalArgs),
    /// Streaming prediction: read frames on stdin, write the next 10 frames for each.
    Predict(predict::PredictArgs),
    /// Predict live VMC performers ahead of the network delay (VMC in and out over UDP).
    Serve(serve::ServeArgs),
    /// Play a sequence as a VMC performer over UDP, through an emulated network link.
    Stream(stream::StreamArgs),
    /// Export ground truth and predictions as BVH and glTF.
    Export(export::ExportArgs),
    /// Compare a BVH, through its own forward kinematics, with ground truth.
    CheckBvh(check_bvh::CheckBvhArgs),
    /// Render depth maps (Blender, or the built-in renderer).
    Render(render::RenderArgs),
    /// Compose ControlNet depth-conditioning sheets and their ComfyUI workflows.
    Sheets(sheets::SheetsArgs),
    /// ComfyUI: submit workflows to a running server.
    #[command(subcommand)]
    Comfy(comfy::ComfyCommand),
    /// Benchmarks (throughput and latency; not tests).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Run the whole pipeline with caching.
    All(all::AllArgs),
    /// The pipeline configuration.
    #[command(subcommand)]
    Config(cmd::config::ConfigCommand),
}

/// Settings read from the environment, checked before any work.
fn check_environment() -> anyhow::Result<()> {
    check_amx()?;
    check_rayon_threads()?;
    let var = model::runtime::UNIT_VAR;
    match std::env::var(var) {
        Err(std::env::VarError::NotPresent) => Ok(()),
        Err(std::env::VarError::NotUnicode(v)) => {
            anyhow::bail!("{var}={v:?}: must be amx, avx512bf16 or f32")
        }
        Ok(v) => {
            let unit = model::runtime::Unit::parse(&v)?;
            anyhow::ensure!(
                unit.usable(),
                "{var}={v}: this CPU (or NEFT_AMX=0) does not allow that unit; the best here is {}",
                model::runtime::Unit::selected().name()
            );
            Ok(())
        }
    }
}

/// Most threads `RAYON_NUM_THREADS` may ask for: thread pools are started from
/// it, and a huge value takes minutes of thread creation before any work.
const MAX_RAYON_THREADS: usize = 256;

fn check_rayon_threads() -> anyhow::Result<()> {
    let var = "RAYON_NUM_THREADS";
    match std::env::var(var) {
        Err(std::env::VarError::NotPresent) => Ok(()),
        Ok(v) if v.parse::<usize>().is_ok_and(|n| n <= MAX_RAYON_THREADS) => Ok(()),
        Ok(v) => anyhow::bail!(
            "{var}={}: must be a whole number from 0 (one thread per core) to {MAX_RAYON_THREADS}",
            motion::names::shown(&v)
        ),
        Err(std::env::VarError::NotUnicode(v)) => anyhow::bail!(
            "{var}={v:?}: must be a whole number from 0 (one thread per core) to {MAX_RAYON_THREADS}"
        ),
    }
}

fn check_amx() -> anyhow::Result<()> {
    match std::env::var("NEFT_AMX") {
        Ok(v) if v == "0" || v == "1" => Ok(()),
        Err(std::env::VarError::NotPresent) => Ok(()),
        Ok(v) => anyhow::bail!(
            "NEFT_AMX={v}: must be 0 (matrix products on the vector units) or 1 (on the AMX tile unit where the CPU has one, the default)"
        ),
        Err(std::env::VarError::NotUnicode(v)) => {
            anyhow::bail!("NEFT_AMX={v:?}: must be 0 or 1")
        }
    }
}

fn main() {
    // Rust ignores SIGPIPE, so printing into a closed pipe would panic; the
    // default action ends the process quietly, as `head` expects.
    #[cfg(unix)]
    // SAFETY: setting a signal's disposition to its default, before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    // Before any other thread starts: interrupted runs remove their unfinished
    // folders.
    motion::atomic::clean_up_on_interrupt();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("NEFT_LOG")
                .unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    // Paths go into JSON manifests, which hold text only: a name that is not
    // UTF-8 is refused before anything runs, not after the work is done.
    if let Some((i, a)) = std::env::args_os()
        .enumerate()
        .skip(1)
        .find(|(_, a)| a.to_str().is_none())
    {
        eprintln!(
            "error: argument {i} ({}) is not UTF-8 text; neft records the paths it reads and writes in JSON manifests, so rename it",
            a.to_string_lossy()
        );
        std::process::exit(2);
    }
    let cli = Cli::parse();
    if let Err(e) = check_environment() {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
    let result = match cli.command {
        Command::Synth(a) => synth::run(&a),
        Command::Retime(a) => retime::run(&a),
        Command::Anchors(c) => anchors::run(&c),
        Command::Fk(a) => fk::run(&a),
        Command::Train(a) => train::run(&a),
        Command::Eval(a) => eval::run(&a),
        Command::Predict(a) => predict::run(&a),
        Command::Serve(a) => serve::run(&a),
        Command::Stream(a) => stream::run(&a),
        Command::Export(a) => export::run(&a),
        Command::CheckBvh(a) => check_bvh::run(&a),
        Command::Render(a) => render::run(&a),
        Command::Sheets(a) => sheets::run(&a),
        Command::Comfy(c) => comfy::run(&c),
        Command::Bench(c) => bench::run(&c),
        Command::All(a) => all::run(&a),
        Command::Config(c) => cmd::config::run(&c),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// `neft <subcommand>` lives in `cmd/<subcommand>.rs` (dashes as
    /// underscores), and `cmd/` holds nothing else: the layout the
    /// architecture document promises.
    #[test]
    fn every_subcommand_lives_in_its_own_file() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src/cmd");
        let mut want: Vec<String> = super::Cli::command()
            .get_subcommands()
            .map(|c| format!("{}.rs", c.get_name().replace('-', "_")))
            .collect();
        want.push("mod.rs".into());
        want.sort();
        let mut have: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap())
            .filter(|e| e.file_type().unwrap().is_file())
            .map(|e| e.file_name().into_string().unwrap())
            .collect();
        have.sort();
        assert_eq!(have, want);
    }
}
