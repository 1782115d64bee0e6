//! `neft all`: the pipeline end to end, with caching.
//!
//! Stages run in order into `<runs>/<name>/<stage>/`. Each stage's cache key is the
//! SHA-256 of its name, the program version, its full argument list and the content
//! of its inputs (the upstream stage's `manifest.json`, or every file of a raw data
//! folder). A stage whose key matches the one recorded after its last successful run,
//! and whose output still has the manifest recorded then, is skipped; anything else
//! reruns it, and since its manifest then changes, every stage after it.

use crate::config::Config;
use anyhow::{bail, Context, Result};
use clap::Args;
use retime::manifest::{sha256_hex, MANIFEST_FILE};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Stages in pipeline order (synth runs only for the synthetic data).
/// `diffuse` runs only when a ComfyUI server is configured (`[comfy] server = …`).
pub const STAGES: &[&str] = &[
    "synth", "retime", "train", "eval", "export", "render", "sheets", "diffuse",
];

#[derive(clap::Args, Clone, Debug)]
pub struct AllArgs {
    /// Configuration file, which must exist (default: ./neft.toml if present, else the built-in one).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Human3.6M folder instead of the synthetic data.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Anchor CSV for real data.
    #[arg(long)]
    pub anchors: Option<PathBuf>,
    /// Run name (outputs in <runs>/<name>/).
    #[arg(long)]
    pub name: Option<String>,
    /// Override a configuration value: section.key=value (repeatable).
    #[arg(long = "set")]
    pub set: Vec<String>,
    /// Rerun every stage.
    #[arg(long)]
    pub force: bool,
    /// Stop after this stage.
    #[arg(long)]
    pub until: Option<String>,
}

/// Every flag of a stage: (name, default, takes a value).
pub fn stage_flags(stage: &str) -> Vec<(String, Option<String>, bool)> {
    let cmd = stage_command(stage);
    cmd.get_arguments()
        .filter_map(|a| {
            let name = a.get_long()?.to_string();
            let default = a
                .get_default_values()
                .iter()
                .map(|v| v.to_string_lossy().into_owned())
                .collect::<Vec<_>>();
            let takes = a.get_action().takes_values();
            Some((
                name,
                (!default.is_empty()).then(|| default.join(",")),
                takes,
            ))
        })
        .collect()
}

fn command_of<T: Args>(name: &'static str) -> clap::Command {
    T::augment_args(clap::Command::new(name).no_binary_name(true))
}

pub fn stage_command(stage: &str) -> clap::Command {
    match stage {
        "synth" => command_of::<crate::data_cmds::SynthArgs>("synth"),
        "retime" => command_of::<crate::data_cmds::RetimeArgs>("retime"),
        "train" => command_of::<crate::train::TrainArgs>("train"),
        "eval" => command_of::<crate::eval::EvalArgs>("eval"),
        "export" => command_of::<crate::export_cmd::ExportArgs>("export"),
        "render" => command_of::<crate::render::RenderArgs>("render"),
        "sheets" => command_of::<crate::sheets::SheetsArgs>("sheets"),
        "diffuse" => command_of::<crate::comfy::SubmitArgs>("diffuse"),
        _ => unreachable!("unknown stage {stage}"),
    }
}

fn parse<T: Args>(stage: &'static str, argv: &[String]) -> Result<T> {
    let m = command_of::<T>(stage)
        .try_get_matches_from(argv)
        .map_err(|e| anyhow::anyhow!("stage {stage}: bad parameters {argv:?}: {e}"))?;
    Ok(T::from_arg_matches(&m)?)
}

fn run_stage(stage: &'static str, argv: &[String]) -> Result<()> {
    match stage {
        "synth" => crate::data_cmds::synth(&parse(stage, argv)?),
        "retime" => crate::data_cmds::retime(&parse(stage, argv)?),
        "train" => crate::train::run(&parse(stage, argv)?),
        "eval" => crate::eval::run(&parse(stage, argv)?),
        "export" => crate::export_cmd::run(&parse(stage, argv)?),
        "render" => crate::render::run(&parse(stage, argv)?),
        "sheets" => crate::sheets::run(&parse(stage, argv)?),
        "diffuse" => crate::comfy::submit_cmd(&parse(stage, argv)?),
        _ => unreachable!(),
    }
}

/// What the orchestrator records after a stage succeeded.
#[derive(Serialize, Deserialize, PartialEq, Debug)]
struct StageRecord {
    stage: String,
    key: String,
    argv: Vec<String>,
    output_manifest_sha256: String,
    seconds: f64,
}

/// Content hash of a stage input: its manifest if it has one, else every file.
fn input_hash(path: &Path) -> Result<String> {
    let manifest = path.join(MANIFEST_FILE);
    if manifest.is_file() {
        return Ok(sha256_hex(&std::fs::read(&manifest)?));
    }
    if path.is_file() {
        return Ok(sha256_hex(&std::fs::read(path)?));
    }
    let mut files = Vec::new();
    collect_files(path, &mut files).with_context(|| format!("reading {}", path.display()))?;
    files.sort();
    let mut h = Sha256::new();
    for f in files {
        h.update(
            f.strip_prefix(path)
                .unwrap_or(&f)
                .to_string_lossy()
                .as_bytes(),
        );
        h.update([0]);
        h.update(std::fs::read(&f)?);
    }
    Ok(hex::encode(h.finalize()))
}

fn collect_files(dir: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    for e in std::fs::read_dir(dir)? {
        let p = e?.path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        if name.starts_with('.') {
            continue;
        }
        if p.is_dir() {
            collect_files(&p, out)?;
        } else {
            out.push(p);
        }
    }
    Ok(())
}

pub(crate) struct Plan {
    pub(crate) stage: &'static str,
    pub(crate) argv: Vec<String>,
    inputs: Vec<PathBuf>,
    out: PathBuf,
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

pub(crate) fn plan(cfg: &Config, root: &Path) -> Result<Vec<Plan>> {
    let dir = |stage: &str| root.join(stage);
    let mut plans = Vec::new();
    let (data, anchors): (PathBuf, Option<PathBuf>) = if cfg.run.data == "synth" {
        let mut argv = vec![
            "--out".into(),
            s(&dir("synth")),
            "--seed".into(),
            cfg.run.seed.to_string(),
        ];
        argv.extend(cfg.stage_args("synth"));
        plans.push(Plan {
            stage: "synth",
            argv,
            inputs: vec![],
            out: dir("synth"),
        });
        (dir("synth"), Some(dir("synth").join("anchors.csv")))
    } else {
        let data = PathBuf::from(&cfg.run.data);
        if !data.is_dir() {
            bail!(
                "[run] data: {} is not a folder (expected \"synth\" or a Human3.6M folder)",
                data.display()
            );
        }
        let anchors = if !cfg.run.anchors.is_empty() {
            let a = PathBuf::from(&cfg.run.anchors);
            if !a.is_file() {
                bail!("[run] anchors: {} does not exist", a.display());
            }
            Some(a)
        } else {
            let beside = data.join("../annotations/human3.6_retimed_interpolation_NeFT_net.csv");
            beside.is_file().then_some(beside)
        };
        (data, anchors)
    };
    let mut argv = vec!["--data".into(), s(&data), "--out".into(), s(&dir("retime"))];
    let mut inputs = vec![data.clone()];
    match &anchors {
        Some(a) => {
            argv.extend(["--anchors".into(), s(a)]);
            inputs.push(a.clone());
        }
        None => argv.push("--detect".into()),
    }
    argv.extend(cfg.stage_args("retime"));
    plans.push(Plan {
        stage: "retime",
        argv,
        inputs,
        out: dir("retime"),
    });
    let retimed = dir("retime");
    let train_cfg = cfg.stage_args("train");
    let mut argv = vec![
        "--data".into(),
        s(&retimed),
        "--out".into(),
        s(&dir("train")),
    ];
    if !train_cfg.iter().any(|a| a == "--seed") {
        argv.extend(["--seed".into(), cfg.run.seed.to_string()]);
    }
    argv.extend(train_cfg);
    plans.push(Plan {
        stage: "train",
        argv,
        inputs: vec![retimed.clone()],
        out: dir("train"),
    });
    let ckpt = dir("train");
    let mut argv = vec![
        "--checkpoint".into(),
        s(&ckpt),
        "--data".into(),
        s(&retimed),
        "--out".into(),
        s(&dir("eval")),
    ];
    argv.extend(cfg.stage_args("eval"));
    plans.push(Plan {
        stage: "eval",
        argv,
        inputs: vec![retimed.clone(), ckpt.clone()],
        out: dir("eval"),
    });
    let mut argv = vec![
        "--data".into(),
        s(&retimed),
        "--checkpoint".into(),
        s(&ckpt),
        "--out".into(),
        s(&dir("export")),
    ];
    argv.extend(cfg.stage_args("export"));
    plans.push(Plan {
        stage: "export",
        argv,
        inputs: vec![retimed.clone(), ckpt.clone()],
        out: dir("export"),
    });
    let mut argv = vec![
        "--input".into(),
        s(&dir("export")),
        "--out".into(),
        s(&dir("render")),
    ];
    argv.extend(cfg.stage_args("render"));
    // BVH files an artist names in [render] bvh are inputs too: a changed file reruns the stage.
    let mut render_inputs = vec![dir("export")];
    if let Some(list) = cfg.stages.get("render").and_then(|f| f.get("bvh")) {
        render_inputs.extend(list.split(',').filter(|f| !f.is_empty()).map(PathBuf::from));
    }
    plans.push(Plan {
        stage: "render",
        argv,
        inputs: render_inputs,
        out: dir("render"),
    });
    let mut argv = vec![
        "--render".into(),
        s(&dir("render")),
        "--out".into(),
        s(&dir("sheets")),
    ];
    argv.extend(cfg.stage_args("sheets"));
    plans.push(Plan {
        stage: "sheets",
        argv,
        inputs: vec![dir("render")],
        out: dir("sheets"),
    });
    if let Some(server) = cfg.comfy_server() {
        // Checked now, not after the stages before it have run.
        export::comfy::client::check_url(server)
            .with_context(|| format!("{}: [comfy] server", cfg.source))?;
        let mut argv = vec![
            "--dir".into(),
            s(&dir("sheets")),
            "--out".into(),
            s(&dir("diffuse")),
        ];
        argv.extend(cfg.stage_args("diffuse"));
        plans.push(Plan {
            stage: "diffuse",
            argv,
            inputs: vec![dir("sheets")],
            out: dir("diffuse"),
        });
    }
    Ok(plans)
}

fn key_of(p: &Plan) -> Result<String> {
    let mut h = Sha256::new();
    h.update(p.stage.as_bytes());
    h.update([0]);
    h.update(env!("CARGO_PKG_VERSION").as_bytes());
    for a in &p.argv {
        h.update([0]);
        h.update(a.as_bytes());
    }
    for i in &p.inputs {
        h.update([1]);
        h.update(input_hash(i)?.as_bytes());
    }
    Ok(hex::encode(h.finalize()))
}

/// A flag parser's error on one line, without its usage hints.
pub fn clap_message(e: &clap::Error) -> String {
    e.to_string()
        .lines()
        .map(str::trim)
        .take_while(|l| !l.starts_with("Usage:") && !l.starts_with("For more information"))
        .filter(|l| !l.is_empty())
        .collect::<Vec<_>>()
        .join(" ")
        .trim_start_matches("error: ")
        .to_string()
}

pub fn run(a: &AllArgs) -> Result<()> {
    let started = Instant::now();
    let mut cfg = Config::load(a.config.as_deref())?;
    for s in &a.set {
        cfg.set(s)?;
    }
    if let Some(d) = &a.data {
        cfg.run.data = d.display().to_string();
        if cfg.run.name == "default" && a.name.is_none() {
            cfg.run.name = "h36m".into();
        }
    }
    if let Some(x) = &a.anchors {
        cfg.run.anchors = x.display().to_string();
    }
    if let Some(n) = &a.name {
        retime::names::safe_component(n, "--name").map_err(|e| anyhow::anyhow!("{e}"))?;
        cfg.run.name = n.clone();
    }
    if let Some(u) = &a.until {
        if !STAGES.contains(&u.as_str()) {
            bail!(
                "--until {u}: unknown stage (expected one of {})",
                STAGES.join(", ")
            );
        }
    }
    let root = cfg.run.runs.join(&cfg.run.name);
    // Every stage's parameters are checked before the run folder is touched.
    let plans = plan(&cfg, &root)?;
    for p in &plans {
        stage_command(p.stage)
            .try_get_matches_from(&p.argv)
            .map_err(|e| {
                anyhow::anyhow!("[{}] {} (from {})", p.stage, clap_message(&e), cfg.source)
            })?;
    }
    // The run folder: new, empty, or an earlier run's; never an input's.
    let mut inputs: Vec<PathBuf> = Vec::new();
    if cfg.run.data != "synth" {
        inputs.push(PathBuf::from(&cfg.run.data));
    }
    if !cfg.run.anchors.is_empty() {
        inputs.push(PathBuf::from(&cfg.run.anchors));
    }
    let inputs: Vec<&Path> = inputs.iter().map(PathBuf::as_path).collect();
    retime::atomic::claim_in_place(&root, "all", &inputs)?;
    let state = root.join(".state");
    std::fs::create_dir_all(&state)
        .with_context(|| format!("cannot create {}", state.display()))?;
    let _lock = crate::lock::RunLock::acquire(&root.join(".state").join("lock"))?;
    let mut summary: Vec<(String, &'static str, f64)> = Vec::new();
    let mut upstream_ran = false;
    for p in &plans {
        let key = key_of(p)?;
        let record_path = state.join(format!("{}.json", p.stage));
        let previous: Option<StageRecord> = std::fs::read(&record_path)
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok());
        // A stage's output is identified by its manifest (or, lacking one, its files).
        let manifest_hash = |out: &Path| out.is_dir().then(|| input_hash(out).ok()).flatten();
        let fresh = !a.force
            && !upstream_ran
            && previous.as_ref().is_some_and(|r| {
                r.key == key
                    && manifest_hash(&p.out).as_deref() == Some(r.output_manifest_sha256.as_str())
            });
        if fresh {
            eprintln!("[{}] unchanged, skipped", p.stage);
            summary.push((p.stage.to_string(), "skipped", 0.0));
        } else {
            eprintln!(
                "[{}] running: neft {} {}",
                p.stage,
                p.stage,
                p.argv.join(" ")
            );
            let t = Instant::now();
            run_stage(p.stage, &p.argv).with_context(|| format!("stage {} failed", p.stage))?;
            let secs = t.elapsed().as_secs_f64();
            let mh = manifest_hash(&p.out).with_context(|| {
                format!(
                    "stage {} wrote no output folder {}",
                    p.stage,
                    p.out.display()
                )
            })?;
            let rec = StageRecord {
                stage: p.stage.into(),
                key,
                argv: p.argv.clone(),
                output_manifest_sha256: mh,
                seconds: secs,
            };
            retime::atomic::write_file(
                &record_path,
                serde_json::to_string_pretty(&rec)?.as_bytes(),
            )?;
            summary.push((p.stage.to_string(), "ran", secs));
            upstream_ran = true;
        }
        if a.until.as_deref() == Some(p.stage) {
            break;
        }
    }
    if cfg.comfy_server().is_none() && a.until.as_deref().is_none_or(|u| u == "diffuse") {
        eprintln!("[diffuse] off: no ComfyUI server configured ([comfy] server = \"http://…\")");
        summary.push(("diffuse".into(), "off", 0.0));
    }
    println!(
        "\nrun {} ({:.1} s)",
        root.display(),
        started.elapsed().as_secs_f64()
    );
    for (stage, what, secs) in &summary {
        let secs = if *what == "ran" {
            format!("{secs:.1} s")
        } else {
            String::new()
        };
        println!(
            "  {stage:<8} {what:<8} {secs:>9}  {}",
            root.join(stage).display()
        );
    }
    let show = |label: &str, p: PathBuf| {
        if p.exists() {
            println!("  {label:<22} {}", p.display());
        }
    };
    show("MPJPE table", root.join("eval/mpjpe.md"));
    show("MPJPE (JSON)", root.join("eval/mpjpe.json"));
    show("training plot", root.join("train/training.png"));
    show("exports (BVH, glb)", root.join("export"));
    show("depth maps", root.join("render"));
    show("sheets + workflows", root.join("sheets"));
    show("generated images", root.join("diffuse"));
    Ok(())
}
