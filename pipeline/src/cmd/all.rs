//! `neft all`: the pipeline end to end, with caching.
//!
//! Stages run in order into `<runs>/<name>/<stage>/`. Each stage's cache key is the
//! SHA-256 of its name, the build that runs it (the executable's own hash, and the
//! product units or render engine it resolves to here), its full argument list and
//! the content of its inputs (the upstream stage's `manifest.json`, or every file of a raw data
//! folder). A stage whose key matches the one recorded after its last successful run,
//! and whose output still has the manifest recorded then, is skipped; anything else
//! reruns it, and since its manifest then changes, every stage after it.

use crate::config::Config;
use crate::stage::{clap_message, Stage};
use anyhow::{bail, Context, Result};
use motion::manifest::{sha256_hex, MANIFEST_FILE};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::time::Instant;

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

/// What made a stage's output besides its arguments and inputs: the program
/// itself and the hardware paths it takes, which change numbers.
#[derive(Serialize, Deserialize, PartialEq, Debug, Clone)]
struct Build {
    /// SHA-256 of the running `neft` executable: any change to the code is a new build.
    executable_sha256: String,
    /// The units the model's matrix products run on here, per precision
    /// (train, eval and export only).
    #[serde(skip_serializing_if = "Option::is_none")]
    product_units: Option<String>,
    /// The renderer `--engine` resolves to, with bpy's version (render only).
    #[serde(skip_serializing_if = "Option::is_none")]
    render_engine: Option<String>,
}

/// SHA-256 of the running executable, read once.
fn executable_sha256() -> Result<&'static str> {
    static HASH: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    if let Some(h) = HASH.get() {
        return Ok(h);
    }
    let exe = std::env::current_exe().context("finding the running neft executable")?;
    let mut f = std::fs::File::open(&exe)
        .with_context(|| format!("{}: cannot read the running executable", exe.display()))?;
    let mut h = Sha256::new();
    std::io::copy(&mut f, &mut h)
        .with_context(|| format!("{}: cannot read the running executable", exe.display()))?;
    Ok(HASH.get_or_init(|| hex::encode(h.finalize())))
}

fn build_of(cfg: &Config, stage: Stage) -> Result<Build> {
    let product_units = matches!(stage, Stage::Train | Stage::Eval | Stage::Export).then(|| {
        use model::runtime::product_unit;
        format!(
            "f32:{} bf16:{}",
            product_unit(model::Precision::F32).name(),
            product_unit(model::Precision::Bf16).name()
        )
    });
    let render_engine = (stage == Stage::Render).then(|| {
        let asked = cfg.flag(stage, "engine").unwrap_or("auto");
        match (asked, export::blender::find_bpy()) {
            ("builtin", _) => "builtin".to_string(),
            (_, Ok((_, version))) => format!("blender (bpy {version})"),
            // `blender` without bpy fails in the stage itself, with its message.
            (_, Err(_)) => "builtin".to_string(),
        }
    });
    Ok(Build {
        executable_sha256: executable_sha256()?.to_string(),
        product_units,
        render_engine,
    })
}

/// What the orchestrator records after a stage succeeded.
#[derive(Serialize, Deserialize, PartialEq, Debug)]
struct StageRecord {
    stage: String,
    key: String,
    build: Build,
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
    pub(crate) stage: Stage,
    pub(crate) argv: Vec<String>,
    inputs: Vec<PathBuf>,
    out: PathBuf,
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// The motion data and anchor CSV the retiming reads: the synthetic stage's
/// output, or the configured Human3.6M folder (and its anchors, if any).
fn sources(cfg: &Config, synth: &Path) -> Result<(PathBuf, Option<PathBuf>)> {
    if cfg.run.data == "synth" {
        return Ok((synth.to_path_buf(), Some(synth.join("anchors.csv"))));
    }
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
    Ok((data, anchors))
}

/// Every stage to run, with its argument list: the paths between stages, then
/// the stage's configuration.
pub(crate) fn plan(cfg: &Config, root: &Path) -> Result<Vec<Plan>> {
    let dir = |stage: Stage| root.join(stage.name());
    let (data, anchors) = sources(cfg, &dir(Stage::Synth))?;
    let seed = || ["--seed".to_string(), cfg.run.seed.to_string()];
    let mut plans = Vec::new();
    for stage in Stage::ALL {
        let mut inputs: Vec<PathBuf> = stage.upstream().iter().map(|&u| dir(u)).collect();
        let out = ["--out".to_string(), s(&dir(stage))];
        let mut argv: Vec<String> = Vec::new();
        match stage {
            Stage::Synth => {
                if cfg.run.data != "synth" {
                    continue;
                }
                argv.extend(out);
                argv.extend(seed());
            }
            Stage::Retime => {
                argv.extend(["--data".into(), s(&data)]);
                argv.extend(out);
                inputs.push(data.clone());
                match &anchors {
                    Some(a) => {
                        argv.extend(["--anchors".into(), s(a)]);
                        inputs.push(a.clone());
                    }
                    None => argv.push("--detect".into()),
                }
            }
            Stage::Train => {
                argv.extend(["--data".into(), s(&dir(Stage::Retime))]);
                argv.extend(out);
                if !cfg.stage_args(stage).iter().any(|a| a == "--seed") {
                    argv.extend(seed());
                }
            }
            Stage::Eval => {
                argv.extend(["--checkpoint".into(), s(&dir(Stage::Train))]);
                argv.extend(["--data".into(), s(&dir(Stage::Retime))]);
                argv.extend(out);
            }
            Stage::Export => {
                argv.extend(["--data".into(), s(&dir(Stage::Retime))]);
                argv.extend(["--checkpoint".into(), s(&dir(Stage::Train))]);
                argv.extend(out);
            }
            Stage::Render => {
                argv.extend(["--input".into(), s(&dir(Stage::Export))]);
                argv.extend(out);
                // BVH files an artist names in [render] bvh are inputs too: a changed file reruns the stage.
                if let Some(list) = cfg.flag(stage, "bvh") {
                    inputs.extend(list.split(',').filter(|f| !f.is_empty()).map(PathBuf::from));
                }
            }
            Stage::Sheets => {
                argv.extend(["--render".into(), s(&dir(Stage::Render))]);
                argv.extend(out);
            }
            Stage::Diffuse => {
                let Some(server) = cfg.comfy_server() else {
                    continue;
                };
                // Checked now, not after the stages before it have run.
                for server in server.split(',') {
                    export::comfy::client::check_url(server.trim())
                        .with_context(|| format!("{}: [comfy] server", cfg.source))?;
                }
                argv.extend(["--dir".into(), s(&dir(Stage::Sheets))]);
                argv.extend(out);
            }
        }
        argv.extend(cfg.stage_args(stage));
        plans.push(Plan {
            stage,
            argv,
            inputs,
            out: dir(stage),
        });
    }
    Ok(plans)
}

fn key_of(p: &Plan, build: &Build) -> Result<String> {
    let mut h = Sha256::new();
    h.update(p.stage.name().as_bytes());
    h.update([0]);
    h.update(serde_json::to_string(build)?.as_bytes());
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
        motion::names::safe_component(n, "--name").map_err(|e| anyhow::anyhow!("{e}"))?;
        cfg.run.name = n.clone();
    }
    let until = match &a.until {
        Some(u) => Some(Stage::from_name(u).with_context(|| {
            format!(
                "--until {u}: unknown stage (expected one of {})",
                Stage::ALL.map(Stage::name).join(", ")
            )
        })?),
        None => None,
    };
    let root = cfg.run.runs.join(&cfg.run.name);
    // Every stage's parameters are checked before the run folder is touched.
    // Where the values came from, for errors: the file, and the flags over it.
    let source = if a.set.is_empty() {
        cfg.source.clone()
    } else {
        format!("{} with --set {}", cfg.source, a.set.join(" --set "))
    };
    let mut plans = Vec::new();
    for p in plan(&cfg, &root)? {
        let args = p
            .stage
            .parse(&p.argv)
            .map_err(|e| anyhow::anyhow!("[{}] {} (from {source})", p.stage, clap_message(&e)))?;
        args.check()
            .map_err(|e| anyhow::anyhow!("[{}] {e:#} (from {source})", p.stage))?;
        plans.push((p, args));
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
    let _claim = motion::atomic::claim_in_place(&root, "all", &inputs)?;
    let state = root.join(".state");
    std::fs::create_dir_all(&state)
        .with_context(|| format!("cannot create {}", state.display()))?;
    let _lock = crate::lock::RunLock::acquire(&root.join(".state").join("lock"))?;
    // Stage records a killed run had half written.
    motion::atomic::remove_stale_temp_files(&state);
    let mut summary: Vec<(Stage, &'static str, f64)> = Vec::new();
    let mut upstream_ran = false;
    for (p, args) in &plans {
        let build = build_of(&cfg, p.stage)?;
        let key = key_of(p, &build)?;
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
            summary.push((p.stage, "skipped", 0.0));
        } else {
            eprintln!(
                "[{}] running: neft {} {}",
                p.stage,
                p.stage,
                p.argv.join(" ")
            );
            let t = Instant::now();
            args.run()
                .with_context(|| format!("stage {} failed", p.stage))?;
            let secs = t.elapsed().as_secs_f64();
            let mh = manifest_hash(&p.out).with_context(|| {
                format!(
                    "stage {} wrote no output folder {}",
                    p.stage,
                    p.out.display()
                )
            })?;
            let rec = StageRecord {
                stage: p.stage.name().into(),
                key,
                build,
                argv: p.argv.clone(),
                output_manifest_sha256: mh,
                seconds: secs,
            };
            motion::atomic::write_file(
                &record_path,
                serde_json::to_string_pretty(&rec)?.as_bytes(),
            )?;
            summary.push((p.stage, "ran", secs));
            upstream_ran = true;
        }
        if until == Some(p.stage) {
            break;
        }
    }
    if cfg.comfy_server().is_none() && until.is_none_or(|u| u == Stage::Diffuse) {
        eprintln!("[diffuse] off: no ComfyUI server configured ([comfy] server = \"http://…\")");
        summary.push((Stage::Diffuse, "off", 0.0));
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
            "  {:<8} {what:<8} {secs:>9}  {}",
            stage.name(),
            root.join(stage.name()).display()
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
