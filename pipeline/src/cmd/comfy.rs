//! `neft comfy`: the diffusion stage on one or several ComfyUI servers.
//!
//! `submit` checks each server against its own `/object_info` (every node type
//! the workflows use, every checkpoint and ControlNet they load): a server that
//! lacks one is left out, saying why. Prompts (one per sheet and seed) go to the
//! server with the shortest queue, at most `--per-server` in flight on each, so a
//! faster server takes more; each sheet is uploaded to the server that runs its
//! prompt, under exactly the name its workflow loads (replacing an earlier upload,
//! so a rerun adds nothing to ComfyUI's input folder). Progress comes live over
//! each server's WebSocket (polling `/history` where there is none); a server that
//! stops answering hands its unfinished prompts to the others. Each output image
//! is downloaded to `<out>/<sheet>_seed<N>.png`, checked to decode, and recorded as
//! it comes in (`progress.jsonl`), so an interrupted submit resumes: a rerun into
//! the same folder skips prompts whose images are there and whole. At the end,
//! `manifest.json` (prompt id, seed, model names, the server that made each image).
//! Any prompt that fails makes the command fail, after the others finished.
//! `models` lists what each server can load; `bench` measures the throughput
//! over 1, 2, … of the servers given.

mod jobs;
mod schedule;
#[cfg(test)]
mod tests;

pub use crate::manifest::PromptRecord;
use anyhow::{bail, Result};
use export::comfy::client::{Client, ClientOptions};
use std::path::PathBuf;
use std::time::Duration;

/// The most servers one submit spreads over.
pub const MAX_SERVERS: usize = 64;

#[derive(clap::Subcommand, Clone, Debug)]
pub enum ComfyCommand {
    /// Upload every sheet, queue its workflow once per seed, wait for the results and download them.
    Submit(SubmitArgs),
    /// List the checkpoints and ControlNets each server can load.
    Models(ModelsArgs),
    /// Prompts per second over the first 1, 2, … of the servers given, and the client's time per prompt.
    Bench(BenchArgs),
}

/// How a submit shows its progress.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq)]
pub enum ProgressMode {
    /// A progress bar over all prompts (steps and ETA), and a line per prompt.
    Bar,
    /// One JSON object per line on stdout (events: server, queued, progress, done, failed, server_down, summary).
    Json,
    /// Only the line per prompt.
    None,
}

/// How to reach the server.
#[derive(clap::Args, Clone, Debug)]
pub struct ServerArgs {
    /// A ComfyUI server, e.g. http://127.0.0.1:8188 or https://gpu.example/comfy;
    /// give it several times to spread the prompts over several servers.
    #[arg(long)]
    pub server: Vec<String>,
    /// More servers, comma-separated (what `[comfy] servers = [...]` sets).
    #[arg(long, value_delimiter = ',')]
    pub servers: Vec<String>,
    /// PEM certificate(s) to trust for https (a server with its own certificate);
    /// when given, only these are trusted.
    #[arg(long)]
    pub ca_cert: Option<PathBuf>,
    /// Deadline of one request in seconds, from connecting to the last byte (0 < s ≤ 86400).
    #[arg(long, default_value_t = 60.0)]
    pub request_timeout_s: f64,
    /// The largest reply read, in MiB (1 to 4096).
    #[arg(long, default_value_t = 64)]
    pub max_reply_mb: u64,
}

#[derive(clap::Args, Clone, Debug)]
pub struct ModelsArgs {
    #[command(flatten)]
    pub conn: ServerArgs,
}

#[derive(clap::Args, Clone, Debug)]
pub struct SubmitArgs {
    #[command(flatten)]
    pub conn: ServerArgs,
    /// A sheets folder (from `neft sheets`).
    #[arg(long, default_value = "sheets")]
    pub dir: PathBuf,
    /// Where the generated images and their manifest go (default: <dir>/generated).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Do not upload the sheets (they are already in ComfyUI's input folder, under the names the workflows load).
    #[arg(long)]
    pub no_upload: bool,
    /// Only queue the prompts and print their ids; do not wait or download.
    #[arg(long)]
    pub no_wait: bool,
    /// ComfyUI client id (default: neft-<process id>).
    #[arg(long)]
    pub client_id: Option<String>,
    /// Deadline of the whole submit in seconds, waiting included (0 < s ≤ 604800).
    #[arg(long, default_value_t = 3600.0)]
    pub deadline_s: f64,
    /// How often to ask the server about unfinished prompts, in ms (10 to 60000);
    /// with live events (the WebSocket) ten times less often.
    #[arg(long, default_value_t = 500)]
    pub poll_ms: u64,
    /// Prompts in flight on each server at most (1 to 64): a faster server finishes sooner and so takes more.
    #[arg(long, default_value_t = 2)]
    pub per_server: usize,
    /// Progress display: bar, json (JSON lines on stdout) or none.
    #[arg(long, value_enum, default_value_t = ProgressMode::Bar)]
    pub progress: ProgressMode,
    /// Follow prompts by polling /history only, without the WebSocket's live events.
    #[arg(long)]
    pub no_ws: bool,
}

#[derive(clap::Args, Clone, Debug)]
pub struct BenchArgs {
    #[command(flatten)]
    pub conn: ServerArgs,
    /// A sheets folder (from `neft sheets`); every prompt of it runs once per server count.
    #[arg(long, default_value = "sheets")]
    pub dir: PathBuf,
    /// Prompts in flight on each server at most (1 to 64).
    #[arg(long, default_value_t = 2)]
    pub per_server: usize,
    /// Polling interval in ms (10 to 60000), as for submit.
    #[arg(long, default_value_t = 500)]
    pub poll_ms: u64,
}

impl ServerArgs {
    /// Every server given (`--server`, then `--servers`), checked: 1 to
    /// [`MAX_SERVERS`], each an http(s) URL, none twice.
    pub fn urls(&self) -> Result<Vec<String>> {
        let mut out: Vec<String> = Vec::new();
        for u in self.server.iter().chain(&self.servers) {
            let u = export::comfy::client::check_url(u.trim())?;
            anyhow::ensure!(!out.contains(&u), "the server {u} is given twice");
            out.push(u);
        }
        anyhow::ensure!(
            !out.is_empty(),
            "no ComfyUI server given (--server URL, or [comfy] server / servers in neft.toml)"
        );
        anyhow::ensure!(
            out.len() <= MAX_SERVERS,
            "{} servers given; at most {MAX_SERVERS}",
            out.len()
        );
        Ok(out)
    }

    /// A client for each server.
    pub fn clients(&self) -> Result<Vec<Client>> {
        let opts = self.options()?;
        self.urls()?.iter().map(|u| Client::new(u, &opts)).collect()
    }

    fn options(&self) -> Result<ClientOptions> {
        anyhow::ensure!(
            self.request_timeout_s.is_finite()
                && self.request_timeout_s > 0.0
                && self.request_timeout_s <= 86400.0,
            "--request-timeout-s {}: expected 0 < seconds ≤ 86400",
            self.request_timeout_s
        );
        anyhow::ensure!(
            (1..=4096).contains(&self.max_reply_mb),
            "--max-reply-mb {}: expected 1 to 4096",
            self.max_reply_mb
        );
        Ok(ClientOptions {
            request_timeout: Duration::from_secs_f64(self.request_timeout_s),
            connect_timeout: Duration::from_secs_f64(self.request_timeout_s.min(10.0)),
            max_reply_bytes: self.max_reply_mb << 20,
            ca_cert: self.ca_cert.clone(),
        })
    }
}

pub fn run(c: &ComfyCommand) -> Result<()> {
    match c {
        ComfyCommand::Submit(a) => diffuse(a),
        ComfyCommand::Bench(a) => schedule::bench(a),
        ComfyCommand::Models(a) => {
            let clients = a.conn.clients()?;
            let several = clients.len() > 1;
            for client in clients {
                let m = client.models()?;
                let pad = if several {
                    println!("{}:", client.url);
                    "  "
                } else {
                    ""
                };
                println!("{pad}checkpoints ({}):", m.checkpoints.len());
                for c in &m.checkpoints {
                    println!("{pad}  {c}");
                }
                println!("{pad}controlnets ({}):", m.controlnets.len());
                for c in &m.controlnets {
                    println!("{pad}  {c}");
                }
            }
            Ok(())
        }
    }
}

/// `neft comfy submit` and the `diffuse` stage of `neft all`.
pub fn diffuse(a: &SubmitArgs) -> Result<()> {
    let results = submit(a)?;
    let failed: Vec<&PromptRecord> = results.iter().filter(|r| !r.ok()).collect();
    if a.no_wait {
        eprintln!(
            "queued {} prompt(s) on {}",
            results.len() - failed.len(),
            a.conn.urls()?.join(", ")
        );
    }
    if !failed.is_empty() {
        bail!(
            "{} of {} prompt(s) failed (see above)",
            failed.len(),
            results.len()
        );
    }
    Ok(())
}

/// Submit every sheet of `a.dir`; returns one record per prompt.
pub fn submit(a: &SubmitArgs) -> Result<Vec<PromptRecord>> {
    schedule::submit(a).map(|(records, _)| records)
}
