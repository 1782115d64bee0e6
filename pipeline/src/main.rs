//! `neft`: the NeFT-Net pipeline, one subcommand per stage, and `all`.

use clap::{Parser, Subcommand};

mod all;
mod anchors_cmd;
mod bench_data;
mod bench_parse;
mod bench_serve;
mod check_bvh;
mod comfy;
mod config;
mod data_cmds;
mod eval;
mod export_cmd;
mod limits;
mod lock;
mod manifest;
mod model_cmds;
#[cfg(test)]
mod mutation_tests;
mod render;
mod results;
mod serve;
mod sheets;
mod stage;
mod stream;
mod torch_ref;
mod train;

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
    Synth(data_cmds::SynthArgs),
    /// Retime every sequence so that each right-foot cycle lasts exactly one period.
    Retime(data_cmds::RetimeArgs),
    /// Right-foot anchors: detect them, or compare detection with an annotated CSV.
    #[command(subcommand)]
    Anchors(anchors_cmd::AnchorsCommand),
    /// Forward kinematics of one file: one CSV row of 96 values (32 joints × xyz, mm) per frame.
    Fk(data_cmds::FkArgs),
    /// Train a predictor.
    Train(train::TrainArgs),
    /// Evaluate a checkpoint (MPJPE per future frame), or compare evaluated runs.
    Eval(eval::EvalArgs),
    /// Streaming prediction: read frames on stdin, write the next 10 frames for each.
    Predict(model_cmds::PredictArgs),
    /// Predict live VMC performers ahead of the network delay (VMC in and out over UDP).
    Serve(serve::ServeArgs),
    /// Play a sequence as a VMC performer over UDP, through an emulated network link.
    Stream(stream::StreamArgs),
    /// Export ground truth and predictions as BVH and glTF.
    Export(export_cmd::ExportArgs),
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
    Bench(BenchCommand),
    /// Committed results: collect a finished run, regenerate docs/results.md's tables and figures.
    #[command(subcommand)]
    Results(results::ResultsCommand),
    /// Run the whole pipeline with caching.
    All(all::AllArgs),
    /// The pipeline configuration.
    #[command(subcommand)]
    Config(config::ConfigCommand),
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Reading and retiming speed of a data folder.
    Data(bench_data::BenchDataArgs),
    /// Training throughput and prediction latency of the models.
    Model(model_cmds::BenchModelArgs),
    /// Rendering speed (built-in and Blender).
    Render(render::BenchRenderArgs),
    /// That every reader parses in linear time (inputs of size S and 2S).
    Parse(bench_parse::BenchParseArgs),
    /// Live prediction over a delayed link: the viewer's error and the server's cost.
    Serve(bench_serve::BenchServeArgs),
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

/// Freed memory stays with the process for reuse. A training step frees and
/// allocates the same tens of megabytes every time; with glibc's defaults,
/// blocks above its mmap threshold go back to the kernel on free and the top of
/// the heap is trimmed, so each step faulted its pages in again (measured on an
/// Intel Xeon with AMX: about a tenth of a 1-window bf16 step, in page faults).
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; called before any thread starts.
    unsafe {
        // 32 MiB is glibc's largest mmap threshold; setting it also stops the
        // threshold from moving. Trimming: never.
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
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
    keep_freed_memory();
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
        Command::Synth(a) => data_cmds::synth(&a),
        Command::Retime(a) => data_cmds::retime(&a),
        Command::Anchors(c) => anchors_cmd::run(&c),
        Command::Fk(a) => data_cmds::fk(&a),
        Command::Train(a) => train::run(&a),
        Command::Eval(a) => eval::run(&a),
        Command::Predict(a) => model_cmds::predict(&a),
        Command::Serve(a) => serve::run(&a),
        Command::Stream(a) => stream::run(&a),
        Command::Export(a) => export_cmd::run(&a),
        Command::CheckBvh(a) => check_bvh::run(&a),
        Command::Render(a) => render::run(&a),
        Command::Sheets(a) => sheets::run(&a),
        Command::Comfy(c) => comfy::run(&c),
        Command::Bench(BenchCommand::Data(a)) => bench_data::run(&a),
        Command::Bench(BenchCommand::Model(a)) => model_cmds::bench(&a),
        Command::Bench(BenchCommand::Render(a)) => render::bench(&a),
        Command::Bench(BenchCommand::Parse(a)) => bench_parse::run(&a),
        Command::Bench(BenchCommand::Serve(a)) => bench_serve::run(&a),
        Command::Results(c) => results::run(&c),
        Command::All(a) => all::run(&a),
        Command::Config(c) => config::run(&c),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
