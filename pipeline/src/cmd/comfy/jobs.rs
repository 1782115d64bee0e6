//! The diffusion stage's jobs: the sheets folder's manifest and each sheet's JSON,
//! checked (file names stay inside the folder, the workflow is complete) before
//! the server is asked anything.

use anyhow::{bail, Context, Result};
use export::comfy::client::Models;
use export::comfy::validate_workflow;
use serde_json::Value;
use std::collections::BTreeSet;
use std::path::{Component, Path, PathBuf};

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
    let bytes =
        export::comfy::read_small_file(path, export::comfy::MAX_WORKFLOW_BYTES, "the file")?;
    serde_json::from_slice(&bytes).map_err(|e| {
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
pub(super) fn model_names(wf: &Value) -> (BTreeSet<String>, BTreeSet<String>) {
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
pub(super) fn check_models(jobs: &[SheetJob], have: &Models, server: &str) -> Result<()> {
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
