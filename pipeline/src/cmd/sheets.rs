//! `neft sheets`: ControlNet depth-conditioning sheets from a render folder, each
//! with its ComfyUI workflow.
//!
//! For every sequence and every window of K consecutive frames: `sheet_NNNN.png`
//! (8-bit grayscale, sides multiples of 64, ground-truth row above the prediction
//! row when there is one), `sheet_NNNN.json` (sequence, frames, model, cell
//! placement, seeds, which workflow inputs take the seed and the image) and
//! `sheet_NNNN.workflow.json` (API format, filled with the first seed). The whole
//! folder is built aside and renamed into place.

use crate::manifest::{
    self, GaitCycle, InputFile, Kind, OverlayStrip, RenderManifest, SheetEntry, SheetInfo,
    SheetSelection, SheetsManifest, SheetsParams, SheetsTimings, SkeletonFile, SKELETON_FILE,
};
use anyhow::{bail, Context, Result};
use export::comfy::{Template, NEGATIVE_PROMPT, POSITIVE_PROMPT};
use export::render::DepthImage;
use export::sheets::{compose, windows};
use indicatif::{ProgressBar, ProgressStyle};
use motion::manifest::{sha256_file, sha256_hex, MANIFEST_FILE};
use rayon::prelude::*;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The template shipped with the project, used unless --template names another.
pub const DEFAULT_TEMPLATE: &str = include_str!("../../../comfy_workflows/depth_sheet.json");
/// The SDXL depth-ControlNet template (`--preset sdxl`).
pub const SDXL_TEMPLATE: &str = include_str!("../../../comfy_workflows/depth_sheet_sdxl.json");

/// A model family: its template and the defaults that suit it.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq)]
pub enum Preset {
    /// Stable Diffusion 1.5 with its depth ControlNet: 256-px cells, so a sheet of
    /// two rows of four is 1024×512, near the model's 512-px training size.
    Sd15,
    /// SDXL with a depth ControlNet: 384-px cells (1536×768, about the one
    /// megapixel SDXL was trained at).
    Sdxl,
}

/// The defaults of a preset.
pub struct PresetDefaults {
    pub template: (&'static str, &'static str),
    pub cell: u32,
    pub checkpoint: &'static str,
    pub controlnet: &'static str,
    pub strength: f64,
    pub steps: u32,
    pub cfg: f64,
    pub sampler: &'static str,
    pub scheduler: &'static str,
}

impl Preset {
    pub fn defaults(self) -> PresetDefaults {
        match self {
            Preset::Sd15 => PresetDefaults {
                template: ("comfy_workflows/depth_sheet.json", DEFAULT_TEMPLATE),
                cell: 256,
                checkpoint: "v1-5-pruned-emaonly.safetensors",
                controlnet: "control_v11f1p_sd15_depth.pth",
                strength: 1.0,
                steps: 25,
                cfg: 7.0,
                sampler: "euler",
                scheduler: "normal",
            },
            Preset::Sdxl => PresetDefaults {
                template: ("comfy_workflows/depth_sheet_sdxl.json", SDXL_TEMPLATE),
                cell: 384,
                checkpoint: "sd_xl_base_1.0.safetensors",
                controlnet: "diffusers_xl_depth_full.safetensors",
                strength: 0.8,
                steps: 30,
                cfg: 6.0,
                sampler: "dpmpp_2m",
                scheduler: "karras",
            },
        }
    }
}

#[derive(clap::Args, Clone, Debug)]
pub struct SheetsArgs {
    /// A render folder (from `neft render`).
    #[arg(long)]
    pub render: PathBuf,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Frames per sheet (1 to 64).
    #[arg(long, default_value_t = 4, value_parser = crate::limits::count(1, 64))]
    pub k: usize,
    #[command(flatten)]
    pub selection: SheetFrames,
    /// Workflow template (ComfyUI API format with {{placeholders}}); default: the
    /// project's comfy_workflows/depth_sheet.json.
    #[arg(long)]
    pub template: Option<PathBuf>,
    /// Seeds to sample each sheet with (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "1,2,3,4")]
    pub seeds: Vec<u64>,
    /// Model family: its template and defaults for the cell size, models and sampler.
    #[arg(long, value_enum, default_value_t = Preset::Sd15)]
    pub preset: Preset,
    /// Side of one cell in pixels (each render frame is resampled to it; 16 to 2048);
    /// default: the preset's (sd15 256, sdxl 384).
    #[arg(long)]
    pub cell: Option<u32>,
    /// Checkpoint file name on the ComfyUI server (default: the preset's).
    #[arg(long)]
    pub checkpoint: Option<String>,
    /// ControlNet file name on the ComfyUI server (default: the preset's).
    #[arg(long)]
    pub controlnet: Option<String>,
    /// ControlNet strength (default: the preset's, sd15 1.0, sdxl 0.8).
    #[arg(long)]
    pub strength: Option<f64>,
    /// Sampling steps (default: the preset's, sd15 25, sdxl 30).
    #[arg(long)]
    pub steps: Option<u32>,
    /// Classifier-free guidance scale (default: the preset's, sd15 7, sdxl 6).
    #[arg(long)]
    pub cfg: Option<f64>,
    #[arg(long, default_value = POSITIVE_PROMPT)]
    pub positive: String,
    #[arg(long, default_value = NEGATIVE_PROMPT)]
    pub negative: String,
}

/// Which frames make a sheet.
#[derive(clap::Args, Clone, Debug)]
pub struct SheetFrames {
    /// `cycle`: each sheet holds K frames spread evenly over one gait cycle (the
    /// cycle the render manifest records); `consecutive`: K consecutive frames.
    /// `cycle` falls back to `consecutive`, saying so, where the render has no cycle
    /// or not its frames.
    #[arg(long = "frames", default_value = "cycle", value_parser = ["cycle", "consecutive"])]
    pub frames: String,
}

impl Default for SheetFrames {
    fn default() -> Self {
        SheetFrames {
            frames: "cycle".into(),
        }
    }
}

struct Job {
    sequence: String,
    index: usize,
    frames: Vec<usize>,
    rows: Vec<(Kind, PathBuf)>,
}

impl Job {
    /// The render folder of one row.
    fn row(&self, kind: Kind) -> Option<&(Kind, PathBuf)> {
        self.rows.iter().find(|r| r.0 == kind)
    }
}

/// Largest overlay cell side (pixels) read from a skeleton file.
const MAX_OVERLAY_SIDE: u32 = 8192;

fn read_skeleton(dir: &Path) -> Result<SkeletonFile> {
    let path = dir.join(SKELETON_FILE);
    let text =
        motion::format::read_text(&path).with_context(|| format!("reading {}", path.display()))?;
    let v: SkeletonFile = serde_json::from_str(&text).map_err(|e| {
        anyhow::anyhow!("{}:{}: not a skeleton file: {e}", path.display(), e.line())
    })?;
    for (k, n) in [("width", v.width), ("height", v.height)] {
        anyhow::ensure!(
            (1..=MAX_OVERLAY_SIDE).contains(&n),
            "{}: {k} {n} out of range 1..={MAX_OVERLAY_SIDE}",
            path.display()
        );
    }
    Ok(v)
}

/// The overlay of one set of frames: per frame, the prediction (red) over the
/// ground truth (green), cells side by side.
fn overlay(gt: &SkeletonFile, pred: &SkeletonFile, frames: &[usize]) -> Result<Vec<u8>> {
    use export::sheets::{draw_skeletons, strip, Skeleton, GROUND_TRUTH_GREEN, PREDICTION_RED};
    let mut cells = Vec::new();
    for f in frames {
        let (Some(g), Some(p)) = (gt.joints2d.get(f), pred.joints2d.get(f)) else {
            bail!("frame {f}: no skeleton in the render's skeleton.json (rerun `neft render`)");
        };
        cells.push(draw_skeletons(
            gt.width,
            gt.height,
            &[
                Skeleton {
                    joints: g,
                    bones: &gt.bones,
                    colour: GROUND_TRUTH_GREEN,
                },
                Skeleton {
                    joints: p,
                    bones: &pred.bones,
                    colour: PREDICTION_RED,
                },
            ],
        ));
    }
    export::sheets::rgb_png(&strip(&cells))
}

fn load_template(a: &SheetsArgs) -> Result<Template> {
    match &a.template {
        Some(p) => Template::load(p),
        None => {
            let (path, text) = a.preset.defaults().template;
            let value: Value = serde_json::from_str(text)?;
            let t = Template {
                path: PathBuf::from(path),
                text: text.to_string(),
                value,
            };
            t.check_placeholders()?;
            Ok(t)
        }
    }
}

/// Frames present in a render sub-folder (frame_NNNN.png), sorted.
fn frames_in(dir: &Path) -> Result<Vec<usize>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let name = e?.file_name().to_string_lossy().into_owned();
        if let Some(n) = name
            .strip_prefix("frame_")
            .and_then(|s| s.strip_suffix(".png"))
        {
            if let Ok(f) = n.parse::<usize>() {
                out.push(f);
            }
        }
    }
    out.sort_unstable();
    Ok(out)
}

/// `neft sheets`' flags resolved against the preset, checked, with the template.
struct Settings {
    cell: u32,
    checkpoint: String,
    controlnet: String,
    strength: f64,
    steps: u32,
    cfg: f64,
    sampler: &'static str,
    scheduler: &'static str,
    template: Template,
}

/// The checks of `neft sheets`' flags that need no input (for `neft all`, before
/// any stage runs); [`run`] makes them too.
pub fn check_args(a: &SheetsArgs) -> Result<()> {
    settings(a).map(drop)
}

fn settings(a: &SheetsArgs) -> Result<Settings> {
    anyhow::ensure!(a.k >= 1, "--k must be at least 1");
    anyhow::ensure!(!a.seeds.is_empty(), "--seeds: give at least one seed");
    let d = a.preset.defaults();
    let cell = a.cell.unwrap_or(d.cell);
    anyhow::ensure!(
        (16..=2048).contains(&cell),
        "--cell {cell}: expected 16 to 2048 pixels"
    );
    let mut seeds = a.seeds.clone();
    seeds.sort_unstable();
    if let Some(w) = seeds.windows(2).find(|w| w[0] == w[1]) {
        bail!("--seeds: {} is given twice (each seed makes one job)", w[0]);
    }
    for (flag, v) in [
        ("--checkpoint", &a.checkpoint),
        ("--controlnet", &a.controlnet),
    ] {
        anyhow::ensure!(
            v.as_deref().is_none_or(|v| !v.trim().is_empty()),
            "{flag}: an empty model name"
        );
    }
    let strength = a.strength.unwrap_or(d.strength);
    let steps = a.steps.unwrap_or(d.steps);
    let cfg = a.cfg.unwrap_or(d.cfg);
    anyhow::ensure!(
        strength.is_finite() && (0.0..=10.0).contains(&strength),
        "--strength {strength}: expected 0 to 10"
    );
    anyhow::ensure!(
        (1..=10_000).contains(&steps),
        "--steps {steps}: expected 1 to 10000"
    );
    anyhow::ensure!(
        cfg.is_finite() && (0.0..=100.0).contains(&cfg),
        "--cfg {cfg}: expected 0 to 100"
    );
    Ok(Settings {
        cell,
        checkpoint: a.checkpoint.clone().unwrap_or_else(|| d.checkpoint.into()),
        controlnet: a.controlnet.clone().unwrap_or_else(|| d.controlnet.into()),
        strength,
        steps,
        cfg,
        sampler: d.sampler,
        scheduler: d.scheduler,
        template: load_template(a)?,
    })
}

pub fn run(a: &SheetsArgs) -> Result<()> {
    let t0 = Instant::now();
    let Settings {
        cell,
        checkpoint,
        controlnet,
        strength,
        steps,
        cfg,
        sampler,
        scheduler,
        template,
    } = settings(a)?;
    let (manifest_path, manifest): (PathBuf, RenderManifest) =
        manifest::read(&a.render, "no render manifest (run `neft render` first)")?;
    let sequences = &manifest.sequences;
    anyhow::ensure!(
        !sequences.is_empty(),
        "{}: no sequences were rendered",
        manifest_path.display()
    );
    let model = manifest.model.clone();

    let mut jobs = Vec::new();
    let mut selections = Vec::new();
    for (si, seq) in sequences.iter().enumerate() {
        let name = seq.name.clone();
        // The name becomes a folder here and in the output: it must stay inside both.
        motion::names::safe_relative(&name, "sequence name").map_err(|e| {
            anyhow::anyhow!("{}: sequences[{si}].name: {e}", manifest_path.display())
        })?;
        let mut rows = Vec::new();
        let mut common: Option<Vec<usize>> = None;
        // The prediction's leading frames that are copied ground truth (left out).
        let mut copied = 0usize;
        for kind in Kind::ALL {
            let Some(info) = seq.kinds.get(&kind) else {
                continue;
            };
            // The frames rendered: a list, or (older manifests) a range.
            let listed_all: Vec<usize> = match (&info.frame_list, info.frames) {
                (Some(l), _) => l.clone(),
                (None, Some([first, end])) => (first..end).collect(),
                (None, None) => bail!(
                    "{}: sequences[{si}].kinds.{kind}.frames missing",
                    manifest_path.display()
                ),
            };
            let dir = a.render.join(&name).join(kind);
            let present = frames_in(&dir)?;
            // The manifest promises these frames; a missing one is an error, not a gap.
            if let Some(m) = listed_all
                .iter()
                .find(|f| present.binary_search(f).is_err())
            {
                bail!(
                    "{}: frame {m} of {name} ({kind}) is missing (the render manifest lists it); rerun `neft render`",
                    dir.join(format!("frame_{m:04}.png")).display(),
                );
            }
            // Leading prediction frames that are copied ground truth make no comparison.
            let first = info.copied_frames.unwrap_or(0);
            copied = copied.max(first);
            let listed: Vec<usize> = listed_all.into_iter().filter(|&f| f >= first).collect();
            common = Some(match common {
                None => listed,
                Some(c) => c
                    .into_iter()
                    .filter(|f| listed.binary_search(f).is_ok())
                    .collect(),
            });
            rows.push((kind, dir));
        }
        anyhow::ensure!(
            !rows.is_empty(),
            "{}: sequence {name} has no rendered frames",
            manifest_path.display()
        );
        let frames = common.unwrap_or_default();
        let total = seq
            .kinds
            .get(&Kind::GroundTruth)
            .map_or(0, |g| g.total_frames);
        let cycle = seq.cycle.as_ref().map(|c| (c.start, c.period));
        let mut wins = Vec::new();
        if a.selection.frames == "cycle" {
            match cycle {
                Some((start, period)) => {
                    wins = export::sheets::cycle_windows(start, period, a.k, total)
                        .into_iter()
                        .filter(|w| w.iter().all(|f| frames.binary_search(f).is_ok()))
                        .collect();
                    if wins.is_empty() {
                        eprintln!("sequence {name}: no whole gait cycle of {period} frames among the rendered frames; sheets of consecutive frames instead");
                    }
                }
                None => eprintln!(
                    "sequence {name}: the render manifest records no gait cycle; sheets of consecutive frames instead"
                ),
            }
        }
        let by_cycle = !wins.is_empty();
        let mut kind = if by_cycle { "cycle" } else { "consecutive" };
        if !by_cycle {
            wins = windows(&frames, a.k);
            if wins.is_empty() && frames.len() >= a.k {
                // Frames rendered apart (`--frames every=N`, a cycle's frames):
                // sheets of the rendered frames in order, K to a sheet.
                wins = frames
                    .chunks(a.k)
                    .filter(|w| w.len() == a.k)
                    .map(<[usize]>::to_vec)
                    .collect();
                kind = "rendered";
                eprintln!(
                    "sequence {name}: no {} consecutive rendered frames; {} sheet(s) of the {} rendered frames in order, {} to a sheet",
                    a.k,
                    wins.len(),
                    frames.len(),
                    a.k
                );
            }
        }
        selections.push(SheetSelection {
            sequence: name.clone(),
            frames: kind,
            cycle: cycle.map(|(start, period)| GaitCycle {
                start,
                period,
                source: None,
            }),
        });
        anyhow::ensure!(
            !wins.is_empty(),
            "sequence {name}: {} rendered frame(s) in common, fewer than the {} a sheet shows (--k {}): render at least {} frames (K consecutive ones, or a whole cycle's){}",
            frames.len(),
            a.k,
            a.k,
            a.k,
            if copied > 0 {
                format!(
                    " (frames 0..{copied} of the prediction are ground truth copied before the first full history, and are left out: render frames from {copied} on)"
                )
            } else {
                String::new()
            }
        );
        for (index, w) in wins.into_iter().enumerate() {
            jobs.push(Job {
                sequence: name.clone(),
                index,
                frames: w,
                rows: rows.clone(),
            });
        }
    }

    let staging = motion::atomic::StagingDir::for_stage(&a.out, "sheets", &[&a.render])?;
    let root = staging.path().to_path_buf();
    let pb = ProgressBar::new(jobs.len() as u64);
    pb.set_style(
        ProgressStyle::with_template("sheets [{bar:30}] {pos}/{len}, ETA {eta}")
            .unwrap()
            .progress_chars("=> "),
    );
    let render_manifest_sha = sha256_file(&manifest_path)?;
    let entries: Vec<SheetEntry> = jobs
        .par_iter()
        .map(|job| -> Result<SheetEntry> {
            let mut images: Vec<Vec<DepthImage>> = Vec::new();
            for (_, dir) in &job.rows {
                let imgs = job
                    .frames
                    .iter()
                    .map(|f| {
                        DepthImage::read_png(&dir.join(format!("frame_{f:04}.png")))
                            .map(|img| export::sheets::resample(&img, cell))
                    })
                    .collect::<Result<Vec<_>>>()?;
                images.push(imgs);
            }
            let rows: Vec<(&str, &[usize], &[DepthImage])> = job
                .rows
                .iter()
                .zip(&images)
                .map(|((k, _), imgs)| (k.name(), job.frames.as_slice(), imgs.as_slice()))
                .collect();
            let sheet = compose(&rows)
                .with_context(|| format!("sequence {} sheet {}", job.sequence, job.index))?;
            let dir = root.join(&job.sequence);
            std::fs::create_dir_all(&dir)?;
            let stem = format!("sheet_{:04}", job.index);
            // Fig. 6(a): the prediction over the ground truth, same camera.
            let overlay_name = match (job.row(Kind::GroundTruth), job.row(Kind::Prediction)) {
                (Some(g), Some(p)) => {
                    let png = overlay(&read_skeleton(&g.1)?, &read_skeleton(&p.1)?, &job.frames)
                        .with_context(|| {
                            format!("sequence {} sheet {}: overlay", job.sequence, job.index)
                        })?;
                    motion::atomic::write_file(&dir.join(format!("{stem}.overlay.png")), &png)?;
                    Some(format!("{stem}.overlay.png"))
                }
                _ => None,
            };
            let png = sheet.to_png()?;
            motion::atomic::write_file(&dir.join(format!("{stem}.png")), &png)?;
            let upload_name = format!("{}_{stem}.png", job.sequence.replace('/', "_"));
            let values: BTreeMap<String, Value> = [
                ("sheet", json!(upload_name)),
                ("seed", json!(a.seeds[0])),
                ("width", json!(sheet.image.width())),
                ("height", json!(sheet.image.height())),
                ("positive", json!(a.positive)),
                ("negative", json!(a.negative)),
                ("checkpoint", json!(checkpoint)),
                ("controlnet", json!(controlnet)),
                ("strength", json!(strength)),
                ("steps", json!(steps)),
                ("cfg", json!(cfg)),
                ("sampler", json!(sampler)),
                ("scheduler", json!(scheduler)),
                (
                    "prefix",
                    json!(format!("{}_{stem}", job.sequence.replace('/', "_"))),
                ),
            ]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
            let filled = template.fill(&values)?;
            let wf_text = serde_json::to_string_pretty(&filled.workflow)?;
            motion::atomic::write_file(
                &dir.join(format!("{stem}.workflow.json")),
                wf_text.as_bytes(),
            )?;
            let info = SheetInfo {
                sequence: job.sequence.clone(),
                index: job.index,
                frames: job.frames.clone(),
                rows: job.rows.iter().map(|(k, _)| *k).collect(),
                model: model.clone(),
                width: sheet.image.width(),
                height: sheet.image.height(),
                cells: sheet.cells.clone(),
                sheet: format!("{stem}.png"),
                overlay: overlay_name,
                sheet_sha256: sha256_hex(&png),
                upload_name,
                workflow: format!("{stem}.workflow.json"),
                seeds: a.seeds.clone(),
                seed_inputs: filled.inputs_of("seed"),
                image_inputs: filled.inputs_of("sheet"),
            };
            manifest::write(&dir.join(format!("{stem}.json")), &info)?;
            pb.inc(1);
            Ok(SheetEntry {
                sequence: job.sequence.clone(),
                index: job.index,
                json: format!("{}/{stem}.json", job.sequence),
            })
        })
        .collect::<Result<Vec<_>>>()?;
    pb.finish_and_clear();
    // The whole sequence's overlay as one image strip (at most 16 frames, evenly spread).
    let mut strips = Vec::new();
    let mut seen = std::collections::BTreeSet::new();
    for job in &jobs {
        if !seen.insert(job.sequence.clone()) {
            continue;
        }
        let (Some(g), Some(p)) = (job.row(Kind::GroundTruth), job.row(Kind::Prediction)) else {
            continue;
        };
        let (gs, ps) = (read_skeleton(&g.1)?, read_skeleton(&p.1)?);
        let common: Vec<usize> = gs
            .joints2d
            .keys()
            .copied()
            .filter(|f| ps.joints2d.contains_key(f))
            .collect();
        let copied = jobs
            .iter()
            .filter(|j| j.sequence == job.sequence)
            .flat_map(|j| j.frames.iter())
            .min()
            .copied()
            .unwrap_or(0);
        let common: Vec<usize> = common.into_iter().filter(|&f| f >= copied).collect();
        let n = common.len().min(16);
        let picked: Vec<usize> = (0..n)
            .map(|i| common[i * (common.len() - 1) / (n - 1).max(1)])
            .collect();
        let png = overlay(&gs, &ps, &picked)
            .with_context(|| format!("sequence {}: overlay strip", job.sequence))?;
        let rel = format!("{}/overlay_strip.png", job.sequence);
        motion::atomic::write_file(&root.join(&rel), &png)?;
        strips.push(OverlayStrip {
            sequence: job.sequence.clone(),
            strip: rel,
            frames: picked,
        });
    }
    let manifest = SheetsManifest {
        stage: "sheets".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        inputs: vec![InputFile {
            path: manifest_path,
            sha256: render_manifest_sha,
            kind: None,
        }],
        template: InputFile {
            path: template.path.clone(),
            sha256: sha256_hex(template.text.as_bytes()),
            kind: None,
        },
        params: SheetsParams {
            k: a.k,
            frames: a.selection.frames.clone(),
            seeds: a.seeds.clone(),
            preset: format!("{:?}", a.preset).to_lowercase(),
            cell,
            checkpoint,
            controlnet,
            strength,
            steps,
            cfg,
            sampler: sampler.into(),
            scheduler: scheduler.into(),
            positive: a.positive.clone(),
            negative: a.negative.clone(),
        },
        model,
        sheets: entries,
        selection: selections,
        overlays: strips,
        timings: SheetsTimings {
            total_s: t0.elapsed().as_secs_f64(),
        },
    };
    manifest::write(&root.join(MANIFEST_FILE), &manifest)?;
    staging.commit()?;
    eprintln!(
        "wrote {} sheet(s) with workflows to {}",
        jobs.len(),
        a.out.display()
    );
    Ok(())
}
