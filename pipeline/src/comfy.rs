//! `neft comfy submit`: queue the workflows of a sheets folder on a ComfyUI server,
//! one prompt per sheet and seed, and report ComfyUI's prompt ids (or its error).

use anyhow::{Context, Result};
use export::comfy::{set_input, validate_workflow, Server};
use retime::manifest::MANIFEST_FILE;
use serde_json::{json, Value};
use std::path::PathBuf;

#[derive(clap::Subcommand, Clone, Debug)]
pub enum ComfyCommand {
    /// Upload every sheet and queue its workflow once per seed.
    Submit(SubmitArgs),
}

#[derive(clap::Args, Clone, Debug)]
pub struct SubmitArgs {
    /// The ComfyUI server, e.g. http://127.0.0.1:8188
    #[arg(long)]
    pub server: String,
    /// A sheets folder (from `neft sheets`).
    #[arg(long, default_value = "sheets")]
    pub dir: PathBuf,
    /// Do not upload the sheets (they are already in ComfyUI's input folder).
    #[arg(long)]
    pub no_upload: bool,
    /// ComfyUI client id (default: neft-<process id>).
    #[arg(long)]
    pub client_id: Option<String>,
}

pub fn run(c: &ComfyCommand) -> Result<()> {
    match c {
        ComfyCommand::Submit(a) => {
            let results = submit(a)?;
            for r in &results {
                println!(
                    "{} sheet {} seed {}: prompt {}",
                    r["sequence"].as_str().unwrap_or("?"),
                    r["index"],
                    r["seed"],
                    r["prompt_id"].as_str().unwrap_or("?")
                );
            }
            eprintln!("queued {} prompt(s) on {}", results.len(), a.server);
            Ok(())
        }
    }
}

fn field<'a>(v: &'a Value, key: &str, file: &std::path::Path) -> Result<&'a Value> {
    v.get(key)
        .with_context(|| format!("{}: field {key:?} missing", file.display()))
}

/// Submit every sheet of `a.dir`; returns one record per queued prompt.
pub fn submit(a: &SubmitArgs) -> Result<Vec<Value>> {
    let server = Server::parse(&a.server)?;
    let manifest_path = a.dir.join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&manifest_path).with_context(|| {
        format!(
            "{}: no sheets manifest (run `neft sheets` first)",
            manifest_path.display()
        )
    })?;
    let manifest: Value = serde_json::from_str(&text).map_err(|e| {
        anyhow::anyhow!(
            "{}:{}: not valid JSON: {e}",
            manifest_path.display(),
            e.line()
        )
    })?;
    let sheets = field(&manifest, "sheets", &manifest_path)?
        .as_array()
        .with_context(|| format!("{}: \"sheets\" is not a list", manifest_path.display()))?;
    anyhow::ensure!(
        !sheets.is_empty(),
        "{}: no sheets to submit",
        manifest_path.display()
    );
    let client_id = a
        .client_id
        .clone()
        .unwrap_or_else(|| format!("neft-{}", std::process::id()));
    let mut out = Vec::new();
    for s in sheets {
        let rel = field(s, "json", &manifest_path)?
            .as_str()
            .with_context(|| {
                format!(
                    "{}: sheet entry without a json path",
                    manifest_path.display()
                )
            })?;
        let info_path = a.dir.join(rel);
        let info: Value = serde_json::from_str(
            &std::fs::read_to_string(&info_path)
                .with_context(|| format!("reading {}", info_path.display()))?,
        )
        .with_context(|| format!("{}: not valid JSON", info_path.display()))?;
        let base = info_path.parent().unwrap_or(&a.dir).to_path_buf();
        let wf_path = base.join(
            field(&info, "workflow", &info_path)?
                .as_str()
                .with_context(|| {
                    format!("{}: \"workflow\" is not a file name", info_path.display())
                })?,
        );
        let mut workflow: Value = serde_json::from_str(
            &std::fs::read_to_string(&wf_path)
                .with_context(|| format!("reading {}", wf_path.display()))?,
        )
        .with_context(|| format!("{}: not valid JSON", wf_path.display()))?;
        validate_workflow(&workflow)
            .with_context(|| format!("{}: invalid workflow", wf_path.display()))?;
        let pairs = |key: &str| -> Result<Vec<(String, String)>> {
            serde_json::from_value(field(&info, key, &info_path)?.clone()).with_context(|| {
                format!(
                    "{}: field {key:?} is not a list of [node, input]",
                    info_path.display()
                )
            })
        };
        if !a.no_upload {
            let png = base.join(field(&info, "sheet", &info_path)?.as_str().with_context(
                || format!("{}: \"sheet\" is not a file name", info_path.display()),
            )?);
            // Uploaded under a name unique across sequences, which the workflow then loads.
            let upload = info
                .get("upload_name")
                .and_then(Value::as_str)
                .map(|n| png.with_file_name(n));
            let tmp;
            let file = match upload {
                Some(u) if u != png => {
                    tmp = std::env::temp_dir().join(format!(
                        "neft-{}-{}",
                        std::process::id(),
                        u.file_name().unwrap().to_string_lossy()
                    ));
                    std::fs::copy(&png, &tmp)
                        .with_context(|| format!("reading {}", png.display()))?;
                    tmp.clone()
                }
                _ => png.clone(),
            };
            let name = server.upload_image(&file);
            if file != png {
                let _ = std::fs::remove_file(&file);
            }
            let name = name?;
            for (node, input) in pairs("image_inputs")? {
                set_input(&mut workflow, &node, &input, json!(name))?;
            }
        }
        let seeds: Vec<u64> = serde_json::from_value(field(&info, "seeds", &info_path)?.clone())
            .with_context(|| {
                format!(
                    "{}: \"seeds\" is not a list of integers",
                    info_path.display()
                )
            })?;
        let seed_inputs = pairs("seed_inputs")?;
        for seed in seeds {
            for (node, input) in &seed_inputs {
                set_input(&mut workflow, node, input, json!(seed))?;
            }
            let id = server
                .queue_prompt(&workflow, &client_id)
                .with_context(|| format!("submitting {} with seed {seed}", wf_path.display()))?;
            out.push(json!({
                "sequence": info.get("sequence"),
                "index": info.get("index"),
                "seed": seed,
                "prompt_id": id,
            }));
        }
    }
    Ok(out)
}
