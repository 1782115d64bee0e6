//! `neft comfy`: the diffusion stage on a ComfyUI server.
//!
//! `submit` checks that the server has every checkpoint and ControlNet the
//! workflows load, uploads each sheet under exactly the name its workflow loads
//! (replacing an earlier upload, so a rerun adds nothing to ComfyUI's input folder),
//! queues one prompt per sheet and seed, follows every prompt to its end
//! (`/history/<id>`), and downloads each output image to
//! `<out>/<sheet>_seed<N>.png` with a `manifest.json` (prompt id, seed, model names).
//! Any prompt that fails makes the command fail, after the others finished.
//! `models` lists what the server can load.

mod jobs;
#[cfg(test)]
mod tests;

use jobs::{check_models, model_names, read_sheets};

pub use crate::manifest::PromptRecord;
use crate::manifest::{self, DiffuseManifest, InputFile, PromptImage};
use anyhow::{bail, Context, Result};
use export::comfy::client::{Client, ClientOptions, ImageRef, Outcome};
use export::comfy::set_input;
use indicatif::{ProgressBar, ProgressStyle};
use motion::manifest::{sha256_file, sha256_hex, MANIFEST_FILE};
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::Duration;

#[derive(clap::Subcommand, Clone, Debug)]
pub enum ComfyCommand {
    /// Upload every sheet, queue its workflow once per seed, wait for the results and download them.
    Submit(SubmitArgs),
    /// List the checkpoints and ControlNets the server can load.
    Models(ModelsArgs),
}

/// How to reach the server.
#[derive(clap::Args, Clone, Debug)]
pub struct ServerArgs {
    /// The ComfyUI server, e.g. http://127.0.0.1:8188 or https://gpu.example/comfy
    #[arg(long)]
    pub server: String,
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
    /// How often to ask the server about unfinished prompts, in ms (10 to 60000).
    #[arg(long, default_value_t = 500)]
    pub poll_ms: u64,
}

impl ServerArgs {
    pub fn client(&self) -> Result<Client> {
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
        Client::new(
            &self.server,
            &ClientOptions {
                request_timeout: Duration::from_secs_f64(self.request_timeout_s),
                connect_timeout: Duration::from_secs_f64(self.request_timeout_s.min(10.0)),
                max_reply_bytes: self.max_reply_mb << 20,
                ca_cert: self.ca_cert.clone(),
            },
        )
    }
}

pub fn run(c: &ComfyCommand) -> Result<()> {
    match c {
        ComfyCommand::Submit(a) => submit_cmd(a),
        ComfyCommand::Models(a) => {
            let m = a.conn.client()?.models()?;
            println!("checkpoints ({}):", m.checkpoints.len());
            for c in &m.checkpoints {
                println!("  {c}");
            }
            println!("controlnets ({}):", m.controlnets.len());
            for c in &m.controlnets {
                println!("  {c}");
            }
            Ok(())
        }
    }
}

/// `neft comfy submit` and the `diffuse` stage of `neft all`.
pub fn submit_cmd(a: &SubmitArgs) -> Result<()> {
    let results = submit(a)?;
    let failed: Vec<&PromptRecord> = results.iter().filter(|r| !r.ok()).collect();
    if a.no_wait {
        eprintln!(
            "queued {} prompt(s) on {}",
            results.len() - failed.len(),
            a.conn.server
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

/// A server-given file location for `/view`: a plain file name and a subfolder of plain names.
fn check_server_name(img: &ImageRef) -> Result<()> {
    let bad = |s: &str| {
        s.is_empty()
            || s == "."
            || s == ".."
            || s.contains(['/', '\\'])
            || s.chars().any(char::is_control)
    };
    anyhow::ensure!(
        !bad(&img.filename) && (img.subfolder.is_empty() || !img.subfolder.split('/').any(bad)),
        "the server named an output image {:?} in subfolder {:?}: not a plain file name",
        img.filename,
        img.subfolder
    );
    Ok(())
}

/// The output folder: a new one, or one an earlier submit wrote.
fn check_out(out: &Path) -> Result<()> {
    if !out.exists() {
        return Ok(());
    }
    anyhow::ensure!(
        out.is_dir(),
        "--out {}: exists and is not a folder",
        out.display()
    );
    let empty = std::fs::read_dir(out)
        .with_context(|| format!("reading {}", out.display()))?
        .next()
        .is_none();
    if empty || motion::manifest::stage_of(out).as_deref() == Some("diffuse") {
        return Ok(());
    }
    bail!(
        "--out {}: a folder that `neft comfy submit` did not write (no diffuse manifest.json); choose another",
        out.display()
    )
}

/// Submit every sheet of `a.dir`; returns one record per prompt.
pub fn submit(a: &SubmitArgs) -> Result<Vec<PromptRecord>> {
    anyhow::ensure!(
        a.deadline_s.is_finite() && a.deadline_s > 0.0 && a.deadline_s <= 604800.0,
        "--deadline-s {}: expected 0 < seconds ≤ 604800",
        a.deadline_s
    );
    anyhow::ensure!(
        (10..=60_000).contains(&a.poll_ms),
        "--poll-ms {}: expected 10 to 60000",
        a.poll_ms
    );
    let mut client = a.conn.client()?;
    client.set_deadline(Duration::from_secs_f64(a.deadline_s));
    let out = a.out.clone().unwrap_or_else(|| a.dir.join("generated"));
    if !a.no_wait {
        check_out(&out)?;
    }
    let (manifest_path, mut jobs) = read_sheets(&a.dir)?;
    check_models(&jobs, &client.models()?, &client.url)?;
    let client_id = a
        .client_id
        .clone()
        .unwrap_or_else(|| format!("neft-{}", std::process::id()));

    // Upload and queue everything first, so the server works while we wait.
    let mut results = Vec::new();
    for job in &mut jobs {
        if !a.no_upload {
            let name = client
                .upload_image(&job.png, &job.upload_name)
                .with_context(|| format!("uploading {}", job.png.display()))?;
            if name != job.upload_name {
                eprintln!(
                    "note: the server stored {} as {name:?}, not {:?}; the workflow loads {name:?}",
                    job.png.display(),
                    job.upload_name
                );
            }
            for (node, input) in job.image_inputs.clone() {
                set_input(&mut job.workflow, &node, &input, json!(name))?;
            }
        }
        let (ck, cn) = model_names(&job.workflow);
        for &seed in &job.seeds {
            for (node, input) in &job.seed_inputs {
                set_input(&mut job.workflow, node, input, json!(seed))?;
            }
            let mut r = PromptRecord {
                sequence: job.sequence.clone(),
                index: job.index,
                stem: job.stem().to_string(),
                seed,
                prompt_id: None,
                status: "queued",
                message: None,
                images: Vec::new(),
                checkpoints: ck.iter().cloned().collect(),
                controlnets: cn.iter().cloned().collect(),
            };
            match client.queue_prompt(&job.workflow, &client_id) {
                Ok(id) => r.prompt_id = Some(id),
                Err(e) => {
                    let msg = format!("{e:#}");
                    // Only ComfyUI's refusal is a per-prompt failure; a transport error ends the submit.
                    if !msg.starts_with("ComfyUI rejected") && !msg.starts_with("ComfyUI reported")
                    {
                        return Err(e.context(format!(
                            "submitting {} with seed {seed}",
                            job.workflow_path.display()
                        )));
                    }
                    r.status = "refused";
                    r.message = Some(msg);
                }
            }
            results.push(r);
        }
    }
    if a.no_wait {
        for r in &results {
            match &r.prompt_id {
                Some(id) => println!(
                    "{} sheet {} seed {}: queued, prompt {id}",
                    r.sequence, r.index, r.seed
                ),
                None => println!(
                    "{} sheet {} seed {}: refused: {}",
                    r.sequence,
                    r.index,
                    r.seed,
                    r.message.as_deref().unwrap_or("")
                ),
            }
        }
        return Ok(results);
    }

    wait_and_fetch(&client, &mut results, &out, a.poll_ms)?;
    let manifest = DiffuseManifest {
        stage: "diffuse".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        server: client.url.clone(),
        inputs: vec![InputFile {
            path: manifest_path.clone(),
            sha256: sha256_file(&manifest_path)
                .with_context(|| format!("reading {}", manifest_path.display()))?,
            kind: None,
        }],
        prompts: results.clone(),
    };
    manifest::write(&out.join(MANIFEST_FILE), &manifest)
        .with_context(|| format!("writing {}", out.join(MANIFEST_FILE).display()))?;
    Ok(results)
}

/// Follow every queued prompt to its end, printing each outcome, and download its images.
fn wait_and_fetch(
    client: &Client,
    results: &mut [PromptRecord],
    out: &Path,
    poll_ms: u64,
) -> Result<()> {
    for r in results.iter().filter(|r| r.status == "refused") {
        println!(
            "{} sheet {} seed {}: FAILED: {}",
            r.sequence,
            r.index,
            r.seed,
            r.message.as_deref().unwrap_or("")
        );
    }
    let pending = results.iter().filter(|r| r.status == "queued").count();
    let pb = ProgressBar::new(pending as u64);
    pb.set_style(
        ProgressStyle::with_template("diffuse [{bar:30}] {pos}/{len} prompt(s), {elapsed} {msg}")
            .unwrap()
            .progress_chars("=> "),
    );
    loop {
        let mut waiting = 0;
        for r in results.iter_mut().filter(|r| r.status == "queued") {
            let id = r.prompt_id.clone().expect("queued prompts have an id");
            let Some(outcome) = client
                .history(&id)
                .with_context(|| format!("asking about prompt {id}"))?
            else {
                waiting += 1;
                continue;
            };
            let line = match outcome {
                Outcome::Failed {
                    node,
                    node_type,
                    message,
                } => {
                    r.status = "failed";
                    let at = if node.is_empty() {
                        String::new()
                    } else {
                        format!(" at node {node} ({node_type})")
                    };
                    r.message = Some(format!("{message}{at}"));
                    format!(
                        "{} sheet {} seed {}: prompt {id} FAILED{at}: {message}",
                        r.sequence, r.index, r.seed
                    )
                }
                Outcome::Success(images) => match fetch_images(client, r, &images, out) {
                    Ok(files) => {
                        r.status = "success";
                        format!(
                            "{} sheet {} seed {}: prompt {id} done: {}",
                            r.sequence,
                            r.index,
                            r.seed,
                            if files.is_empty() {
                                "no output image".to_string()
                            } else {
                                files.join(", ")
                            }
                        )
                    }
                    Err(e) => {
                        r.status = "failed";
                        r.message = Some(format!("{e:#}"));
                        format!(
                            "{} sheet {} seed {}: prompt {id} FAILED: {e:#}",
                            r.sequence, r.index, r.seed
                        )
                    }
                },
            };
            pb.suspend(|| println!("{line}"));
            pb.inc(1);
        }
        if waiting == 0 {
            break;
        }
        pb.set_message(format!("{waiting} waiting"));
        let left = client.time_left()?.unwrap_or(Duration::MAX);
        std::thread::sleep(Duration::from_millis(poll_ms).min(left));
    }
    pb.finish_and_clear();
    Ok(())
}

/// Download a prompt's output images to `<out>/<sheet>_seed<N>[_i].png`, each atomically.
fn fetch_images(
    client: &Client,
    r: &mut PromptRecord,
    images: &[ImageRef],
    out: &Path,
) -> Result<Vec<String>> {
    let outputs: Vec<&ImageRef> = images.iter().filter(|i| i.kind == "output").collect();
    for img in &outputs {
        check_server_name(img)?;
    }
    let mut files = Vec::new();
    for (i, img) in outputs.iter().enumerate() {
        let bytes = client.view(img)?;
        anyhow::ensure!(
            bytes.starts_with(b"\x89PNG\r\n\x1a\n"),
            "output {:?} (subfolder {:?}) is not a PNG image",
            img.filename,
            img.subfolder
        );
        let name = if i == 0 {
            format!("{}_seed{}.png", r.stem, r.seed)
        } else {
            format!("{}_seed{}_{i}.png", r.stem, r.seed)
        };
        let path = out.join(&name);
        motion::atomic::write_file(&path, &bytes)
            .with_context(|| format!("writing {}", path.display()))?;
        r.images.push(PromptImage {
            file: name,
            sha256: sha256_hex(&bytes),
            server: (*img).clone(),
        });
        files.push(path.display().to_string());
    }
    Ok(files)
}
