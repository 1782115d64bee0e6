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

use anyhow::{bail, Context, Result};
use export::comfy::client::{Client, ClientOptions, ImageRef, Models, Outcome};
use export::comfy::{set_input, validate_workflow};
use indicatif::{ProgressBar, ProgressStyle};
use retime::manifest::{sha256_file, sha256_hex, MANIFEST_FILE};
use serde_json::{json, Value};
use std::collections::BTreeSet;
use std::path::{Component, Path, PathBuf};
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
    let failed: Vec<&PromptResult> = results.iter().filter(|r| !r.ok()).collect();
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

/// One sheet as its JSON describes it, every local path checked to lie in the sheets folder.
#[derive(Clone, Debug)]
pub struct SheetJob {
    pub sequence: String,
    pub index: u64,
    /// The sheet image, inside the sheets folder.
    pub png: PathBuf,
    /// The name the workflow's LoadImage loads (and the upload's name).
    pub upload_name: String,
    pub workflow_path: PathBuf,
    pub workflow: Value,
    pub seeds: Vec<u64>,
    pub seed_inputs: Vec<(String, String)>,
    pub image_inputs: Vec<(String, String)>,
}

impl SheetJob {
    /// `<upload name without .png>`: the stem of the generated files.
    pub fn stem(&self) -> &str {
        self.upload_name
            .strip_suffix(".png")
            .unwrap_or(&self.upload_name)
    }
}

/// A name that must be one file name: no separators, not `.`/`..`, no control characters.
pub fn plain_name(name: &str, what: &str, file: &Path) -> Result<()> {
    anyhow::ensure!(
        !name.is_empty()
            && name != "."
            && name != ".."
            && !name.contains(['/', '\\'])
            && !name.chars().any(char::is_control),
        "{}: {what} {name:?} must be one file name (no folders, no \"..\")",
        file.display()
    );
    Ok(())
}

/// `root/rel`, where `rel` is relative and made of plain names, and the file it
/// resolves to (links followed) lies inside `root`.
fn inside(root: &Path, rel: &str, what: &str, file: &Path) -> Result<PathBuf> {
    let p = Path::new(rel);
    anyhow::ensure!(
        !rel.is_empty()
            && !rel.contains('\\')
            && p.components().all(|c| matches!(c, Component::Normal(_))),
        "{}: {what} {rel:?} must be a relative path inside the sheets folder (no \"..\", not absolute)",
        file.display()
    );
    let joined = root.join(p);
    let real_root = root
        .canonicalize()
        .with_context(|| format!("{}: cannot resolve the folder", root.display()))?;
    let real = joined.canonicalize().with_context(|| {
        format!(
            "{}: {what} {}: cannot read it",
            file.display(),
            joined.display()
        )
    })?;
    anyhow::ensure!(
        real.starts_with(&real_root),
        "{}: {what} {rel:?} resolves to {}, outside the sheets folder {}",
        file.display(),
        real.display(),
        real_root.display()
    );
    Ok(joined)
}

fn field<'a>(v: &'a Value, key: &str, file: &Path) -> Result<&'a Value> {
    v.get(key)
        .with_context(|| format!("{}: field {key:?} missing", file.display()))
}

fn str_field<'a>(v: &'a Value, key: &str, file: &Path) -> Result<&'a str> {
    field(v, key, file)?
        .as_str()
        .with_context(|| format!("{}: field {key:?} is not a string", file.display()))
}

fn read_json(path: &Path) -> Result<Value> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| {
        anyhow::anyhow!(
            "{}:{}:{}: not valid JSON: {e}",
            path.display(),
            e.line(),
            e.column()
        )
    })
}

/// Read one sheet's JSON (`neft sheets` writes it): every name it gives is checked
/// before anything is read through it or sent anywhere.
pub fn read_sheet(dir: &Path, info_path: &Path) -> Result<SheetJob> {
    let info = read_json(info_path)?;
    anyhow::ensure!(
        info.is_object(),
        "{}: expected a JSON object",
        info_path.display()
    );
    let base = info_path.parent().unwrap_or(dir);
    let sheet = str_field(&info, "sheet", info_path)?;
    plain_name(sheet, "field \"sheet\"", info_path)?;
    let png = inside(dir, &rel_of(dir, base, sheet), "field \"sheet\"", info_path)?;
    let wf_name = str_field(&info, "workflow", info_path)?;
    plain_name(wf_name, "field \"workflow\"", info_path)?;
    let workflow_path = inside(
        dir,
        &rel_of(dir, base, wf_name),
        "field \"workflow\"",
        info_path,
    )?;
    let upload_name = str_field(&info, "upload_name", info_path)?.to_string();
    plain_name(&upload_name, "field \"upload_name\"", info_path)?;
    let workflow = read_json(&workflow_path)?;
    validate_workflow(&workflow)
        .with_context(|| format!("{}: invalid workflow", workflow_path.display()))?;
    let pairs = |key: &str| -> Result<Vec<(String, String)>> {
        let v: Vec<(String, String)> =
            serde_json::from_value(field(&info, key, info_path)?.clone()).with_context(|| {
                format!(
                    "{}: field {key:?} is not a list of [node, input]",
                    info_path.display()
                )
            })?;
        for (node, input) in &v {
            anyhow::ensure!(
                workflow
                    .get(node)
                    .and_then(|n| n.get("inputs"))
                    .and_then(|i| i.get(input))
                    .is_some(),
                "{}: field {key:?} names input {input:?} of node {node:?}, which {} does not have",
                info_path.display(),
                workflow_path.display()
            );
        }
        Ok(v)
    };
    let seeds: Vec<u64> = serde_json::from_value(field(&info, "seeds", info_path)?.clone())
        .with_context(|| {
            format!(
                "{}: field \"seeds\" is not a list of whole numbers ≥ 0",
                info_path.display()
            )
        })?;
    anyhow::ensure!(
        !seeds.is_empty() && seeds.len() <= 10_000,
        "{}: field \"seeds\": expected 1 to 10000 seeds, found {}",
        info_path.display(),
        seeds.len()
    );
    let seed_inputs = pairs("seed_inputs")?;
    let image_inputs = pairs("image_inputs")?;
    anyhow::ensure!(
        !seed_inputs.is_empty() && !image_inputs.is_empty(),
        "{}: fields \"seed_inputs\" and \"image_inputs\" must name at least one input each",
        info_path.display()
    );
    let sequence = str_field(&info, "sequence", info_path)?.to_string();
    let index = field(&info, "index", info_path)?
        .as_u64()
        .with_context(|| {
            format!(
                "{}: field \"index\" is not a whole number",
                info_path.display()
            )
        })?;
    Ok(SheetJob {
        sequence,
        index,
        png,
        upload_name,
        workflow_path,
        workflow,
        seeds,
        seed_inputs,
        image_inputs,
    })
}

/// `name` in `base`, as a path relative to `dir`.
fn rel_of(dir: &Path, base: &Path, name: &str) -> String {
    match base.strip_prefix(dir) {
        Ok(r) if !r.as_os_str().is_empty() => format!("{}/{name}", r.display()),
        _ => name.to_string(),
    }
}

/// Every sheet of a sheets folder, in manifest order.
pub fn read_sheets(dir: &Path) -> Result<(PathBuf, Vec<SheetJob>)> {
    let (manifest_path, manifest) =
        crate::manifest::read::<Value>(dir, "no sheets manifest (run `neft sheets` first)")?;
    let sheets = field(&manifest, "sheets", &manifest_path)?
        .as_array()
        .with_context(|| format!("{}: \"sheets\" is not a list", manifest_path.display()))?;
    anyhow::ensure!(
        !sheets.is_empty(),
        "{}: no sheets to submit",
        manifest_path.display()
    );
    let mut jobs: Vec<SheetJob> = Vec::new();
    for (i, s) in sheets.iter().enumerate() {
        let rel = s.get("json").and_then(Value::as_str).with_context(|| {
            format!(
                "{}: sheets[{i}] has no \"json\" path",
                manifest_path.display()
            )
        })?;
        let info_path = inside(dir, rel, &format!("sheets[{i}].json"), &manifest_path)?;
        let job = read_sheet(dir, &info_path)?;
        if let Some(other) = jobs.iter().find(|j| j.upload_name == job.upload_name) {
            bail!(
                "{} and {}: two sheets with the upload name {:?}",
                other.png.display(),
                job.png.display(),
                job.upload_name
            );
        }
        jobs.push(job);
    }
    Ok((manifest_path, jobs))
}

/// The model names a workflow loads: (checkpoints, ControlNets).
fn model_names(wf: &Value) -> (BTreeSet<String>, BTreeSet<String>) {
    let mut ck = BTreeSet::new();
    let mut cn = BTreeSet::new();
    if let Some(nodes) = wf.as_object() {
        for n in nodes.values() {
            let class = n.get("class_type").and_then(Value::as_str);
            let input = |k: &str| {
                n.pointer(&format!("/inputs/{k}"))
                    .and_then(Value::as_str)
                    .map(str::to_string)
            };
            match class {
                Some("CheckpointLoaderSimple") => ck.extend(input("ckpt_name")),
                Some("ControlNetLoader") => cn.extend(input("control_net_name")),
                _ => {}
            }
        }
    }
    (ck, cn)
}

/// Every configured model must be on the server; says which are missing and which exist.
fn check_models(jobs: &[SheetJob], have: &Models, server: &str) -> Result<()> {
    let mut missing = Vec::new();
    for (kind, want, list) in jobs.iter().fold(
        vec![
            ("checkpoint", BTreeSet::new(), &have.checkpoints),
            ("ControlNet", BTreeSet::new(), &have.controlnets),
        ],
        |mut acc, j| {
            let (ck, cn) = model_names(&j.workflow);
            acc[0].1.extend(ck);
            acc[1].1.extend(cn);
            acc
        },
    ) {
        for name in want {
            if list.contains(&name) {
                eprintln!("{kind} {name}: on the server");
            } else {
                missing.push(format!(
                    "{kind} {name:?} (the server has: {})",
                    if list.is_empty() {
                        "none".to_string()
                    } else {
                        list.join(", ")
                    }
                ));
            }
        }
    }
    if !missing.is_empty() {
        bail!(
            "the ComfyUI server at {server} lacks {}; nothing was queued (see `neft comfy models --server {server}`, and `neft sheets --checkpoint/--controlnet`)",
            missing.join("; ")
        );
    }
    Ok(())
}

/// What became of one prompt.
#[derive(Clone, Debug)]
pub struct PromptResult {
    pub sequence: String,
    pub index: u64,
    pub stem: String,
    pub seed: u64,
    pub prompt_id: Option<String>,
    pub status: &'static str,
    pub message: Option<String>,
    pub images: Vec<Value>,
    pub checkpoints: Vec<String>,
    pub controlnets: Vec<String>,
}

impl PromptResult {
    fn ok(&self) -> bool {
        matches!(self.status, "success" | "queued")
    }

    fn to_json(&self) -> Value {
        json!({
            "sequence": self.sequence, "index": self.index, "sheet": self.stem,
            "seed": self.seed, "prompt_id": self.prompt_id, "status": self.status,
            "message": self.message, "checkpoints": self.checkpoints,
            "controlnets": self.controlnets, "images": self.images,
        })
    }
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
    if empty || retime::manifest::stage_of(out).as_deref() == Some("diffuse") {
        return Ok(());
    }
    bail!(
        "--out {}: a folder that `neft comfy submit` did not write (no diffuse manifest.json); choose another",
        out.display()
    )
}

/// Submit every sheet of `a.dir`; returns one record per prompt.
pub fn submit(a: &SubmitArgs) -> Result<Vec<PromptResult>> {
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
            let mut r = PromptResult {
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
    let manifest = json!({
        "stage": "diffuse",
        "version": env!("CARGO_PKG_VERSION"),
        "server": client.url,
        "inputs": [{"path": manifest_path, "sha256": sha256_file(&manifest_path)
            .with_context(|| format!("reading {}", manifest_path.display()))?}],
        "prompts": results.iter().map(PromptResult::to_json).collect::<Vec<_>>(),
    });
    retime::atomic::write_file(
        &out.join(MANIFEST_FILE),
        serde_json::to_string_pretty(&manifest)?.as_bytes(),
    )
    .with_context(|| format!("writing {}", out.join(MANIFEST_FILE).display()))?;
    Ok(results)
}

/// Follow every queued prompt to its end, printing each outcome, and download its images.
fn wait_and_fetch(
    client: &Client,
    results: &mut [PromptResult],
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
    r: &mut PromptResult,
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
        retime::atomic::write_file(&path, &bytes)
            .with_context(|| format!("writing {}", path.display()))?;
        r.images.push(json!({
            "file": name, "sha256": sha256_hex(&bytes),
            "server": {"node": img.node, "filename": img.filename, "subfolder": img.subfolder, "type": img.kind},
        }));
        files.push(path.display().to_string());
    }
    Ok(files)
}
#[cfg(test)]
mod tests {
    //! The render → sheets chain on a small generated sequence, and the sheet-JSON reader.
    use super::*;
    use crate::render::{self, Engine, RenderArgs};
    use crate::sheets::{self, SheetsArgs};
    use retime::dataset::SequenceId;
    use std::path::Path;

    fn data_dir(dir: &Path, frames: usize) -> PathBuf {
        let id = SequenceId::new(5, "walking", 1);
        let opts = retime::synth::SynthOptions {
            min_frames: 400,
            max_frames: 400,
            ..Default::default()
        };
        let mut motion = retime::synth::generate_sequence(&id, &opts).motion;
        motion.frames.truncate(frames);
        let data = dir.join("data");
        retime::format::write_motion(&id.path_in(&data), &motion).unwrap();
        data
    }

    fn render_args(data: &Path, out: &Path, frames: &str) -> RenderArgs {
        RenderArgs {
            input: None,
            data: Some(data.to_path_buf()),
            sequence: vec!["S5/walking_1".into()],
            out: out.to_path_buf(),
            engine: Engine::Builtin,
            size: 48,
            frames: Some(frames.into()),
            keep_root: false,
            threads: 2,
            artist: Default::default(),
        }
    }

    fn sheets_args(render: &Path, out: &Path) -> SheetsArgs {
        SheetsArgs {
            render: render.to_path_buf(),
            out: out.to_path_buf(),
            k: 4,
            selection: Default::default(),
            template: None,
            seeds: vec![7, 8],
            preset: sheets::Preset::Sd15,
            cell: Some(48),
            checkpoint: Some("ckpt.safetensors".into()),
            controlnet: Some("depth.pth".into()),
            strength: None,
            steps: Some(20),
            cfg: None,
            positive: "person walking forward, side view, consistent lighting".into(),
            negative: "bad".into(),
        }
    }

    #[test]
    fn render_sheets_read_back() {
        let tmp = tempfile::tempdir().unwrap();
        let data = data_dir(tmp.path(), 60);
        let rdir = tmp.path().join("render");
        render::run(&render_args(&data, &rdir, "0..9")).unwrap();
        let frame = rdir.join("S5/walking_1/gt/frame_0003.png");
        assert!(frame.is_file());
        // A rerun renders only what is missing.
        std::fs::remove_file(&frame).unwrap();
        let before = std::fs::metadata(rdir.join("S5/walking_1/gt/frame_0000.png"))
            .unwrap()
            .modified()
            .unwrap();
        render::run(&render_args(&data, &rdir, "0..9")).unwrap();
        assert!(frame.is_file());
        let after = std::fs::metadata(rdir.join("S5/walking_1/gt/frame_0000.png"))
            .unwrap()
            .modified()
            .unwrap();
        assert_eq!(before, after, "an existing frame was rendered again");

        let sdir = tmp.path().join("sheets");
        sheets::run(&sheets_args(&rdir, &sdir)).unwrap();
        // 9 frames, K = 4: two complete windows.
        let info: Value = serde_json::from_str(
            &std::fs::read_to_string(sdir.join("S5/walking_1/sheet_0001.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(info["frames"], json!([4, 5, 6, 7]));
        assert_eq!(info["rows"], json!(["gt"]));
        assert!(!sdir.join("S5/walking_1/sheet_0002.json").exists());
        let img = export::render::DepthImage::read_png(&sdir.join("S5/walking_1/sheet_0000.png"))
            .unwrap();
        assert_eq!((img.width, img.height), (192, 64));

        // Every sheet JSON reads back with its names inside the folder.
        let (_, jobs) = read_sheets(&sdir).unwrap();
        assert_eq!(jobs.len(), 2);
        assert_eq!(jobs[0].upload_name, "S5_walking_1_sheet_0000.png");
        assert_eq!(jobs[1].seeds, [7, 8]);

        // A frame the render manifest lists but is gone: a clear error, no output.
        std::fs::remove_file(rdir.join("S5/walking_1/gt/frame_0005.png")).unwrap();
        let sdir2 = tmp.path().join("sheets2");
        let e = sheets::run(&sheets_args(&rdir, &sdir2)).unwrap_err();
        let msg = format!("{e:#}");
        assert!(
            msg.contains("frame_0005.png") && msg.contains("missing"),
            "{msg}"
        );
        assert!(!sdir2.exists(), "partial sheets output left behind");
    }

    #[test]
    fn bad_render_input_is_a_clear_error() {
        let tmp = tempfile::tempdir().unwrap();
        let data = data_dir(tmp.path(), 0);
        let e = render::run(&render_args(&data, &tmp.path().join("r"), "0..4")).unwrap_err();
        let msg = format!("{e:#}");
        assert!(
            msg.contains("walking_1.txt") && msg.contains("empty"),
            "{msg}"
        );
        let data = data_dir(tmp.path(), 20);
        let e = render::run(&render_args(&data, &tmp.path().join("r"), "0..40")).unwrap_err();
        assert!(format!("{e:#}").contains("only 10 frames"), "{e:#}");
        let e = sheets::run(&sheets_args(
            &tmp.path().join("nothing"),
            &tmp.path().join("s"),
        ))
        .unwrap_err();
        assert!(format!("{e:#}").contains("manifest.json"), "{e:#}");
    }

    /// A small deterministic generator for the mutation test.
    struct XorShift(u64);
    impl XorShift {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
        fn below(&mut self, n: usize) -> usize {
            (self.next() % n.max(1) as u64) as usize
        }
    }

    fn listing(dir: &Path) -> Vec<(PathBuf, u64)> {
        let mut out = Vec::new();
        let mut stack = vec![dir.to_path_buf()];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    let len = std::fs::metadata(&p).unwrap().len();
                    out.push((p, len));
                }
            }
        }
        out.sort();
        out
    }

    /// The sheet-JSON reader on 2,500 seeded mutations of a real sheet JSON
    /// (flipped, inserted and deleted bytes, truncation, huge and non-finite
    /// numbers, names leading out of the folder): it never panics, never writes,
    /// and every refusal names the file it read.
    #[test]
    fn mutated_sheet_json_never_panics_nor_writes() {
        let tmp = tempfile::tempdir().unwrap();
        let data = data_dir(tmp.path(), 60);
        let rdir = tmp.path().join("render");
        render::run(&render_args(&data, &rdir, "0..4")).unwrap();
        let sdir = tmp.path().join("sheets");
        sheets::run(&sheets_args(&rdir, &sdir)).unwrap();
        let info_path = sdir.join("S5/walking_1/sheet_0000.json");
        let original = std::fs::read(&info_path).unwrap();
        read_sheet(&sdir, &info_path).unwrap();
        std::fs::write(tmp.path().join("outside.png"), b"secret").unwrap();
        let text = String::from_utf8(original.clone()).unwrap();
        let swaps: &[(&str, &str)] = &[
            ("\"sheet_0000.png\"", "\"../../../outside.png\""),
            ("\"sheet_0000.png\"", "\"/etc/passwd\""),
            ("\"sheet_0000.png\"", "\"..\""),
            (
                "\"sheet_0000.workflow.json\"",
                "\"../walking_1/sheet_0000.workflow.json\"",
            ),
            ("\"S5_walking_1_sheet_0000.png\"", "\"../x.png\""),
            ("\"S5_walking_1_sheet_0000.png\"", "\"\""),
            ("7,", "1e400,"),
            ("7,", "-1,"),
            ("7,", "18446744073709551616,"),
            ("7,", "NaN,"),
            ("\"index\": 0", "\"index\": 1e308"),
        ];
        let before = listing(tmp.path());
        let mut rng = XorShift(0x5eed_c0ff_ee15_0012);
        let (mut accepted, mut refused) = (0, 0);
        for case in 0..2500 {
            let mut bytes = original.clone();
            let edits = 1 + rng.below(4);
            for _ in 0..edits {
                match rng.below(6) {
                    0 if !bytes.is_empty() => {
                        let i = rng.below(bytes.len());
                        bytes[i] ^= 1 << rng.below(8);
                    }
                    1 => {
                        let i = rng.below(bytes.len() + 1);
                        bytes.insert(i, rng.next() as u8);
                    }
                    2 if !bytes.is_empty() => {
                        let i = rng.below(bytes.len());
                        bytes.remove(i);
                    }
                    3 => {
                        let n = rng.below(bytes.len() + 1);
                        bytes.truncate(n);
                    }
                    _ => {
                        let (from, to) = swaps[rng.below(swaps.len())];
                        bytes = text.replacen(from, to, 1).into_bytes();
                    }
                }
            }
            std::fs::write(&info_path, &bytes).unwrap();
            let r = std::panic::catch_unwind(|| read_sheet(&sdir, &info_path));
            let r = r.unwrap_or_else(|_| {
                panic!(
                    "case {case} panicked on {:?}",
                    String::from_utf8_lossy(&bytes)
                )
            });
            match r {
                Ok(job) => {
                    accepted += 1;
                    // Whatever was accepted stays inside the folder.
                    assert!(job
                        .png
                        .canonicalize()
                        .unwrap()
                        .starts_with(sdir.canonicalize().unwrap()));
                    assert!(!job.upload_name.contains(['/', '\\']) && job.upload_name != "..");
                }
                Err(e) => {
                    refused += 1;
                    let msg = format!("{e:#}");
                    assert!(msg.contains("sheet_0000"), "case {case}: {msg}");
                }
            }
        }
        std::fs::write(&info_path, &original).unwrap();
        assert_eq!(
            listing(tmp.path()),
            before,
            "the reader wrote or removed files"
        );
        assert!(
            refused > 1000 && accepted > 10,
            "accepted {accepted}, refused {refused}"
        );
        for (from, to) in &swaps[..6] {
            std::fs::write(&info_path, text.replacen(from, to, 1)).unwrap();
            let e = read_sheet(&sdir, &info_path).unwrap_err();
            assert!(format!("{e:#}").contains("sheet_0000.json"), "{e:#}");
        }
        // A link inside the folder that leads out of it is refused too.
        #[cfg(unix)]
        {
            let link = sdir.join("S5/walking_1/link.png");
            std::os::unix::fs::symlink(tmp.path().join("outside.png"), &link).unwrap();
            std::fs::write(
                &info_path,
                text.replacen("\"sheet_0000.png\"", "\"link.png\"", 1),
            )
            .unwrap();
            let e = format!("{:#}", read_sheet(&sdir, &info_path).unwrap_err());
            assert!(e.contains("outside the sheets folder"), "{e}");
        }
    }
}
