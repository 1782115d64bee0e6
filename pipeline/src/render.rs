//! `neft render`: depth maps of ground truth (and predictions) per sequence, with
//! Blender (`bpy`) or the built-in ray caster; `neft bench render`.
//!
//! Inputs: an export folder (`--input`), a Human3.6M data folder (`--data`), and/or
//! BVH files of any rig (`--bvh`, see [`export::rig`]: units, body from the
//! hierarchy, root travel removed). The camera ([`View`]) frames the whole clip;
//! `--frames cycle` picks K frames over each gait cycle (retiming period, else foot
//! contacts).
//!
//! Output: `OUT/<sequence>/<gt|pred>/frame_NNNN.png` (16-bit, near = bright,
//! background 0), `OUT/<sequence>/<gt|pred>/skeleton.json` (bones and the joints'
//! pixel positions per rendered frame, for the overlay), `OUT/<sequence>/scene.json`
//! (camera, depth range, body) and `OUT/manifest.json` (with each sequence's gait
//! cycle), written last. Every frame is written atomically; a rerun with the same
//! scene renders only the frames that are missing, and a changed scene (size, body,
//! inputs, engine) starts its sequence afresh.

use anyhow::{bail, Context, Result};
use export::blender;
use export::body::BodySpec;
use export::bvh::Bvh;
use export::render::render_pose;
use export::rig::{Rig, Units};
use export::scene::{side_view_axes, Scene, View};
use glam::DVec3;
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use retime::dataset::SequenceId;
use retime::fk::Pose;
use retime::manifest::{sha256_file, sha256_hex, MANIFEST_FILE};
use serde_json::json;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Engine {
    /// Blender if its Python module is installed, else built-in.
    Auto,
    Builtin,
    Blender,
}

#[derive(clap::Args, Clone, Debug)]
pub struct RenderArgs {
    /// An export folder (BVH files of ground truth and predictions, from `neft export`).
    #[arg(long, conflicts_with = "data", required_unless_present_any = ["data", "bvh"])]
    pub input: Option<PathBuf>,
    /// A data folder in the Human3.6M layout (ground truth only); needs --sequence.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Sequences to render, e.g. S5/walking_1 (repeatable); with --input, a filter.
    #[arg(long)]
    pub sequence: Vec<String>,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value_t = Engine::Auto)]
    pub engine: Engine,
    /// Image side in pixels (square images), 16 to 4096.
    #[arg(long, default_value_t = 512, value_parser = clap::value_parser!(u32).range(16..=4096))]
    pub size: u32,
    /// Frames to render: `cycle` (or `cycle=K`: K frames spread evenly over each
    /// whole gait cycle, K = 4 by default), `every=N`, a..b (b excluded), a..=b or a
    /// single index (25 Hz indices for exports and data, the file's own frames for
    /// --bvh). Default: every frame. Camera and depth range always cover the whole sequence.
    #[arg(long)]
    pub frames: Option<String>,
    /// Keep the root trajectory (default: root zeroed, the walker stays in place
    /// facing one way, as in the benchmark protocol and the predictions; for --bvh
    /// files only the root's horizontal travel is removed).
    #[arg(long)]
    pub keep_root: bool,
    /// Render threads (0 = all cores, at most 1024).
    #[arg(long, default_value_t = 0, value_parser = crate::limits::count(0, 1024))]
    pub threads: usize,
    #[command(flatten)]
    pub artist: ArtistArgs,
}

/// Any motion an artist brings, and how to look at it.
#[derive(clap::Args, Clone, Debug)]
pub struct ArtistArgs {
    /// BVH files of any rig (Mixamo, CMU, MotionBuilder, Rokoko, Blender …), each
    /// rendered as its own sequence named after the file (space- or comma-separated;
    /// in neft.toml `[render] bvh = ["walk.bvh"]`).
    #[arg(long, num_args = 1.., value_delimiter = ',', value_name = "FILE")]
    pub bvh: Vec<PathBuf>,
    /// Length units of the --bvh files: auto (from the figure's height), mm, cm, m or in.
    #[arg(long, default_value = "auto")]
    pub units: String,
    /// Camera: side (side-on to the walking direction, or to the facing when the
    /// figure does not travel), front, back, three-quarter or azimuth=DEG (from the
    /// front towards the figure's right; 90 = side).
    #[arg(long, default_value = "side")]
    pub view: String,
}

impl Default for ArtistArgs {
    fn default() -> Self {
        ArtistArgs {
            bvh: Vec::new(),
            units: "auto".into(),
            view: "side".into(),
        }
    }
}

#[derive(clap::Args, Clone, Debug)]
pub struct BenchRenderArgs {
    /// Data folder (default: a generated synthetic sequence).
    #[arg(long)]
    pub data: Option<PathBuf>,
    #[arg(long, default_value = "S5/walking_1")]
    pub sequence: String,
    /// Image side in pixels, 16 to 4096.
    #[arg(long, default_value_t = 512, value_parser = clap::value_parser!(u32).range(16..=4096))]
    pub size: u32,
    /// Frames rendered per engine (1 to 100000).
    #[arg(long, default_value_t = 48, value_parser = crate::limits::count(1, 100_000))]
    pub frames: usize,
    /// Skip Blender even if it is installed.
    #[arg(long)]
    pub no_blender: bool,
}

/// One animation to render: its poses (mm) and, for Blender, a BVH.
pub struct Source {
    pub kind: &'static str,
    pub poses: Vec<Vec<DVec3>>,
    pub bvh: Option<PathBuf>,
    /// The file it came from (hashed into the manifest).
    pub file: PathBuf,
    pub zero_root: bool,
}

/// A sequence: ground truth and, if exported, the prediction.
pub struct Clip {
    pub name: String,
    pub sources: Vec<Source>,
    /// A rig other than Human3.6M (from --bvh).
    pub rig: Option<Rig>,
    /// The gait cycle: first frame, period (frames), where it came from.
    pub cycle: Option<(usize, f64, String)>,
}

/// Which frames to render.
#[derive(Clone, Debug, PartialEq)]
pub enum FrameSelection {
    All,
    Range(std::ops::Range<usize>),
    Every(usize),
    /// K frames spread evenly over each whole gait cycle.
    Cycle(usize),
}

/// Most frames per cycle `--frames cycle=K` may ask for.
pub const MAX_CYCLE_FRAMES: usize = 64;

impl FrameSelection {
    pub fn parse(spec: Option<&str>) -> Result<FrameSelection> {
        let Some(s) = spec.map(str::trim) else {
            return Ok(FrameSelection::All);
        };
        if s == "cycle" {
            return Ok(FrameSelection::Cycle(4));
        }
        if let Some(k) = s.strip_prefix("cycle=") {
            let k: usize = k
                .trim()
                .parse()
                .ok()
                .filter(|k| (1..=MAX_CYCLE_FRAMES).contains(k))
                .with_context(|| {
                    format!("--frames {s:?}: cycle=K needs a whole K from 1 to {MAX_CYCLE_FRAMES}")
                })?;
            return Ok(FrameSelection::Cycle(k));
        }
        if let Some(n) = s.strip_prefix("every=") {
            let n: usize = n
                .trim()
                .parse()
                .ok()
                .filter(|n| *n >= 1)
                .with_context(|| format!("--frames {s:?}: every=N needs a whole N ≥ 1"))?;
            return Ok(FrameSelection::Every(n));
        }
        Ok(FrameSelection::Range(parse_frames(s)?))
    }

    /// The frames of a clip of `n` frames with gait `cycle` (start, period).
    pub fn frames(&self, n: usize, cycle: Option<(usize, f64)>, what: &str) -> Result<Vec<usize>> {
        Ok(match self {
            FrameSelection::All => (0..n).collect(),
            FrameSelection::Every(k) => (0..n).step_by(*k).collect(),
            FrameSelection::Range(r) => {
                anyhow::ensure!(
                    r.end <= n,
                    "--frames {}..{}: {what} has only {n} frames",
                    r.start,
                    r.end
                );
                r.clone().collect()
            }
            FrameSelection::Cycle(k) => {
                let (start, period) = cycle.with_context(|| {
                    format!("--frames cycle: no gait cycle found in {what} (no retiming period and no regular foot contacts); use --frames every=N or a range")
                })?;
                let f = cycle_frames(start, period, *k, n);
                anyhow::ensure!(
                    !f.is_empty(),
                    "--frames cycle: {what} ({n} frames) holds no whole gait cycle of {period} frames from frame {start}"
                );
                f
            }
        })
    }
}

/// K frames spread evenly over each whole cycle of `period` frames from `start`.
pub fn cycle_frames(start: usize, period: f64, k: usize, n: usize) -> Vec<usize> {
    export::sheets::cycle_windows(start, period, k, n)
        .into_iter()
        .flatten()
        .collect()
}

/// Parse `a..b`, `a..=b` or `a` into a half-open range.
pub fn parse_frames(spec: &str) -> Result<std::ops::Range<usize>> {
    let bad = || format!("--frames {spec:?}: expected a..b, a..=b or a single frame index");
    let s = spec.trim();
    let r = if let Some((a, b)) = s.split_once("..=") {
        let (a, b): (usize, usize) = (
            a.trim().parse().with_context(bad)?,
            b.trim().parse().with_context(bad)?,
        );
        a..b + 1
    } else if let Some((a, b)) = s.split_once("..") {
        let a: usize = if a.trim().is_empty() {
            0
        } else {
            a.trim().parse().with_context(bad)?
        };
        let b: usize = b.trim().parse().with_context(bad)?;
        a..b
    } else {
        let a: usize = s.parse().with_context(bad)?;
        a..a + 1
    };
    anyhow::ensure!(r.start < r.end, "--frames {spec:?} is empty");
    Ok(r)
}

/// Which of ground truth / prediction a BVH file of an export folder is, and the
/// sequence name left when that marker is removed from its relative path
/// (`S5/walking_1/gt.bvh`, `S5/walking_1_pred.bvh`, `pred/S5/walking_1.bvh` …).
pub fn classify(rel: &Path) -> (String, &'static str) {
    let mut parts: Vec<String> = rel
        .with_extension("")
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    let markers: [(&str, &[&str]); 2] = [
        ("pred", &["pred", "prediction", "predicted"]),
        ("gt", &["gt", "ground_truth", "groundtruth", "truth"]),
    ];
    for (kind, names) in markers {
        if let Some(i) = parts
            .iter()
            .position(|p| names.contains(&p.to_ascii_lowercase().as_str()))
        {
            parts.remove(i);
            return (parts.join("/"), kind);
        }
        if let Some(last) = parts.last_mut() {
            for n in names {
                for sep in ['_', '.', '-'] {
                    let suffix = format!("{sep}{n}");
                    if last.to_ascii_lowercase().ends_with(&suffix) {
                        last.truncate(last.len() - suffix.len());
                        return (parts.join("/"), kind);
                    }
                }
            }
        }
    }
    (parts.join("/"), "gt")
}

fn find_bvh(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .flatten()
        .collect();
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') {
            continue;
        }
        let p = e.path();
        if p.is_dir() {
            find_bvh(&p, out)?;
        } else if p.extension().is_some_and(|x| x.eq_ignore_ascii_case("bvh")) {
            out.push(p);
        }
    }
    Ok(())
}

/// Poses of a BVH file, with the root zeroed unless `keep_root`.
fn bvh_poses(path: &Path, keep_root: bool) -> Result<Vec<Pose>> {
    let mut bvh = Bvh::read(path)?;
    if !keep_root {
        // The root's channels (position and rotation) are what the protocol zeroes.
        if let Some(root) = bvh.joints.iter().find(|j| j.parent.is_none()) {
            let (a, n) = (root.first_channel, root.channels.len());
            for f in &mut bvh.frames {
                for v in &mut f[a..a + n] {
                    *v = 0.0;
                }
            }
        }
    }
    Ok(bvh.h36m_positions()?)
}

fn to_vecs(poses: Vec<Pose>) -> Vec<Vec<DVec3>> {
    poses.into_iter().map(|p| p.to_vec()).collect()
}

/// Up axis of Human3.6M poses (as the side view takes it).
fn h36m_up(poses: &[Vec<DVec3>]) -> DVec3 {
    let p: Vec<&Pose> = poses
        .iter()
        .filter_map(|p| p.as_slice().try_into().ok())
        .collect();
    side_view_axes(&p).1
}

/// The gait cycle of Human3.6M poses: `period` (25 Hz frames) when known, else
/// from the right foot's contacts; the start is the first right-foot contact.
fn h36m_cycle(poses: &[Vec<DVec3>], period: Option<(f64, String)>) -> Option<(usize, f64, String)> {
    let up = h36m_up(poses);
    let toe = retime::skeleton::RIGHT_TOE;
    let h: Vec<f64> = poses.iter().map(|p| p[toe].dot(up)).collect();
    let found = export::rig::contact_cycle(&h);
    match period {
        Some((p, src)) if p.is_finite() && p >= 1.0 => Some((found.map_or(0, |(s, _)| s), p, src)),
        _ => found.map(|(s, p)| (s, p, "right-foot contacts".to_string())),
    }
}

/// The cycle period (25 Hz frames) an export folder's manifest gives, if any.
fn export_period(dir: &Path, name: &str) -> Option<(f64, String)> {
    let text = std::fs::read_to_string(dir.join(MANIFEST_FILE)).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    if let Some(p) = v
        .get("prediction")
        .and_then(|p| p.get("period_25hz"))
        .and_then(|p| p.as_f64())
    {
        return Some((p, "export manifest (retiming period)".into()));
    }
    // The retiming manifest the export read.
    let inputs = v.get("inputs")?.as_array()?;
    let m = inputs
        .iter()
        .find(|i| i.get("kind").and_then(|k| k.as_str()) == Some("retiming manifest"))?;
    let path = PathBuf::from(m.get("path")?.as_str()?);
    let id: SequenceId = name.parse().ok()?;
    let rm = retime::manifest::RetimeManifest::read(path.parent()?).ok()?;
    Some((rm.sequence(&id)?.period_25hz(), "retiming manifest".into()))
}

/// A sequence name for a --bvh file: its stem, with anything but letters, digits,
/// `-`, `_` and `.` replaced by `_`.
fn bvh_sequence_name(path: &Path) -> String {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let clean: String = stem
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "-_.".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect();
    let clean = clean.trim_start_matches('.').to_string();
    if clean.is_empty() || clean == MANIFEST_FILE {
        format!("{clean}motion")
    } else {
        clean
    }
}

/// The clips of --bvh files of any rig.
fn load_bvh_clips(a: &RenderArgs) -> Result<Vec<Clip>> {
    let units = Units::parse(&a.artist.units)?;
    let mut clips: Vec<Clip> = Vec::new();
    let mut names: BTreeMap<String, PathBuf> = BTreeMap::new();
    for f in &a.artist.bvh {
        let name = bvh_sequence_name(f);
        if let Some(other) = names.get(&name) {
            bail!(
                "--bvh {} and {}: both would be sequence {name:?}; rename one",
                other.display(),
                f.display()
            );
        }
        names.insert(name.clone(), f.clone());
        let bvh = Bvh::read(f)?;
        let rig = Rig::from_bvh(&bvh, units, a.keep_root)?;
        eprintln!(
            "{}: {} joints, {:.0} fps, {} frames, units {} ({}), figure {:.2} m tall, {}",
            f.display(),
            rig.joints.len(),
            1.0 / rig.frame_time,
            rig.poses.len(),
            rig.units.name(),
            if rig.units_detected {
                "from its height"
            } else {
                "--units"
            },
            rig.height_mm / 1000.0,
            if rig.h36m {
                "Human3.6M body"
            } else {
                "body from its hierarchy"
            }
        );
        let cycle = rig
            .cycle()
            .map(|(s, p)| (s, p, "foot contacts".to_string()));
        clips.push(Clip {
            name,
            sources: vec![Source {
                kind: "gt",
                poses: rig.poses.clone(),
                bvh: Some(f.clone()),
                file: f.clone(),
                zero_root: false,
            }],
            rig: Some(rig),
            cycle,
        });
    }
    Ok(clips)
}

/// The clips of an export folder, a data folder and --bvh files.
pub fn load_clips(a: &RenderArgs, work: &Path) -> Result<Vec<Clip>> {
    let mut clips = if a.input.is_some() || a.data.is_some() {
        load_h36m_clips(a, work)?
    } else {
        Vec::new()
    };
    for c in load_bvh_clips(a)? {
        if clips.iter().any(|o| o.name == c.name) {
            bail!(
                "--bvh {}: sequence name {:?} is already taken by the export or data input",
                c.sources[0].file.display(),
                c.name
            );
        }
        clips.push(c);
    }
    anyhow::ensure!(
        !clips.is_empty(),
        "nothing to render: give --input EXPORT_DIR, --data DIR or --bvh FILE…"
    );
    Ok(clips)
}

fn load_h36m_clips(a: &RenderArgs, work: &Path) -> Result<Vec<Clip>> {
    if let Some(input) = &a.input {
        anyhow::ensure!(input.is_dir(), "--input {}: not a folder", input.display());
        let mut files = Vec::new();
        find_bvh(input, &mut files)?;
        anyhow::ensure!(
            !files.is_empty(),
            "{}: no .bvh files (is it a `neft export` folder?)",
            input.display()
        );
        let mut by_name: BTreeMap<String, Vec<Source>> = BTreeMap::new();
        for f in files {
            let rel = f.strip_prefix(input).unwrap_or(&f);
            let (name, kind) = classify(rel);
            if !a.sequence.is_empty() && !a.sequence.contains(&name) {
                continue;
            }
            let poses = to_vecs(bvh_poses(&f, a.keep_root)?);
            let list = by_name.entry(name.clone()).or_default();
            if list.iter().any(|s| s.kind == kind) {
                bail!(
                    "{}: a second {kind} file for sequence {name:?}",
                    f.display()
                );
            }
            list.push(Source {
                kind,
                poses,
                bvh: Some(f.clone()),
                file: f,
                zero_root: !a.keep_root,
            });
        }
        for s in &a.sequence {
            anyhow::ensure!(
                by_name.contains_key(s),
                "{}: no BVH files for sequence {s:?}",
                input.display()
            );
        }
        let mut clips = Vec::new();
        for (name, mut sources) in by_name {
            anyhow::ensure!(
                sources.iter().any(|s| s.kind == "gt"),
                "{}: sequence {name:?} has a prediction but no ground truth",
                input.display()
            );
            sources.sort_by_key(|s| if s.kind == "gt" { 0 } else { 1 });
            let cycle = h36m_cycle(&sources[0].poses, export_period(input, &name));
            clips.push(Clip {
                name,
                sources,
                rig: None,
                cycle,
            });
        }
        return Ok(clips);
    }
    let data = a
        .data
        .as_ref()
        .context("give --input EXPORT_DIR or --data DIR")?;
    anyhow::ensure!(
        !a.sequence.is_empty(),
        "--data needs --sequence (e.g. S5/walking_1)"
    );
    let retimed = if data.join(MANIFEST_FILE).is_file() {
        retime::manifest::RetimeManifest::read(data).ok()
    } else {
        None
    };
    let mut clips = Vec::new();
    for s in &a.sequence {
        let id: SequenceId = s
            .parse()
            .map_err(|e| anyhow::anyhow!("--sequence {s:?}: {e}"))?;
        let path = id.path_in(data);
        let motion = retime::format::read_motion(&path)?;
        anyhow::ensure!(
            !motion.is_empty(),
            "{}: the sequence has no frames",
            path.display()
        );
        let sk = export::skeletal::from_motion(&motion, 2, a.keep_root);
        let bvh = work.join(format!("{}.gt.bvh", id.to_string().replace('/', "_")));
        export::bvh::write_bvh(&bvh, &sk).with_context(|| format!("writing {}", bvh.display()))?;
        let poses = to_vecs(sk.positions());
        let period = retimed
            .as_ref()
            .and_then(|m| m.sequence(&id))
            .map(|q| (q.period_25hz(), "retiming manifest".to_string()));
        let cycle = h36m_cycle(&poses, period);
        clips.push(Clip {
            name: id.to_string(),
            sources: vec![Source {
                kind: "gt",
                poses,
                bvh: Some(bvh),
                file: path,
                zero_root: false,
            }],
            rig: None,
            cycle,
        });
    }
    Ok(clips)
}

fn bar(total: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(total);
    pb.set_style(
        ProgressStyle::with_template(
            "{msg:30} [{bar:30}] {pos}/{len} frames, {per_sec}, ETA {eta}",
        )
        .unwrap()
        .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

fn frame_file(dir: &Path, f: usize) -> PathBuf {
    dir.join(format!("frame_{f:04}.png"))
}

/// Runs in this process (keeps concurrent runs' scratch folders apart).
static RUNS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

pub fn run(a: &RenderArgs) -> Result<()> {
    let t0 = Instant::now();
    let engine = match a.engine {
        Engine::Auto => {
            if blender::available() {
                Engine::Blender
            } else {
                Engine::Builtin
            }
        }
        e => e,
    };
    if engine == Engine::Blender {
        blender::find_python()?;
    }
    let engine_name = if engine == Engine::Blender {
        "blender"
    } else {
        "builtin"
    };
    anyhow::ensure!(
        (8..=export::scene::MAX_SIZE).contains(&a.size),
        "--size {}: must be between 8 and {} pixels",
        a.size,
        export::scene::MAX_SIZE
    );
    let selection = FrameSelection::parse(a.frames.as_deref())?;
    let view = View::parse(&a.artist.view)?;
    // Scratch space (BVH files of --data input), removed however the run ends.
    let work = retime::atomic::StagingDir::new(&std::env::temp_dir().join(format!(
        "neft-render-{}-{}",
        std::process::id(),
        RUNS.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    )))?;
    let clips = load_clips(a, work.path())?;
    let h36m_body = BodySpec::h36m_default();
    // Check every input (and choose every frame) before anything is written.
    let mut chosen: Vec<Vec<Vec<usize>>> = Vec::new();
    for clip in &clips {
        let mut per = Vec::new();
        for s in &clip.sources {
            let n = s.poses.len();
            anyhow::ensure!(n > 0, "{}: the sequence has no frames", s.file.display());
            let what = format!("sequence {} ({})", clip.name, s.kind);
            per.push(selection.frames(n, clip.cycle.as_ref().map(|c| (c.0, c.1)), &what)?);
        }
        chosen.push(per);
    }
    let inputs: Vec<&Path> = a
        .input
        .iter()
        .chain(&a.data)
        .map(PathBuf::as_path)
        .collect();
    retime::atomic::claim_in_place(&a.out, "render", &inputs)?;

    let mut inputs = Vec::new();
    let mut seq_entries = Vec::new();
    let mut rendered_total = 0usize;
    let mut render_secs = 0.0;
    for (clip, clip_frames) in clips.iter().zip(&chosen) {
        let all: Vec<&[Vec<DVec3>]> = clip.sources.iter().map(|s| s.poses.as_slice()).collect();
        let scene = match &clip.rig {
            Some(rig) => {
                // By name: a Human3.6M file lists its joints in its own order.
                let joints = Some(rig.names());
                Scene::frame_axes(
                    &rig.body(),
                    joints,
                    &all,
                    a.size,
                    view.axes(rig.up, rig.forward),
                )
            }
            None => {
                let poses: Vec<&Pose> = all
                    .iter()
                    .flat_map(|c| c.iter())
                    .filter_map(|p| p.as_slice().try_into().ok())
                    .collect();
                // The side view's image right is the walker's facing.
                let (right, up, _) = side_view_axes(&poses);
                Scene::frame_axes(&h36m_body, None, &all, a.size, view.axes(up, right))
            }
        }
        .with_context(|| format!("sequence {}", clip.name))?;
        let seq_dir = a.out.join(&clip.name);
        std::fs::create_dir_all(&seq_dir)?;
        let mut hashes = BTreeMap::new();
        for s in &clip.sources {
            let h =
                sha256_file(&s.file).with_context(|| format!("hashing {}", s.file.display()))?;
            inputs
                .push(json!({"path": s.file, "sha256": h, "sequence": clip.name, "kind": s.kind}));
            hashes.insert(s.kind, h);
        }
        // Frames on disk are valid only for the very same scene, inputs and engine.
        let scene_doc = json!({
            "engine": engine_name,
            "scene": scene,
            "inputs": hashes,
            "keep_root": a.keep_root,
            "units": clip.rig.as_ref().map(|r| r.units.name()),
            "script_sha256": if engine == Engine::Blender { Some(sha256_hex(blender::SCRIPT.as_bytes())) } else { None },
        });
        let scene_text = serde_json::to_string_pretty(&scene_doc)?;
        let scene_path = seq_dir.join("scene.json");
        let same = std::fs::read_to_string(&scene_path)
            .map(|t| t == scene_text)
            .unwrap_or(false);
        if !same {
            for s in &clip.sources {
                let d = seq_dir.join(s.kind);
                if d.exists() {
                    std::fs::remove_dir_all(&d)
                        .with_context(|| format!("removing stale {}", d.display()))?;
                }
            }
            retime::atomic::write_file(&scene_path, scene_text.as_bytes())?;
        }
        let bones: Vec<(usize, usize)> = match &clip.rig {
            Some(rig) => rig
                .joints
                .iter()
                .enumerate()
                .filter_map(|(c, j)| j.parent.map(|p| (p, c)))
                .collect(),
            None => (0..retime::skeleton::NUM_JOINTS)
                .filter_map(|c| retime::skeleton::PARENTS[c].map(|p| (p, c)))
                .collect(),
        };
        let mut kinds = serde_json::Map::new();
        for (s, frames) in clip.sources.iter().zip(clip_frames) {
            let n = s.poses.len();
            let frames = frames.clone();
            let dir = seq_dir.join(s.kind);
            std::fs::create_dir_all(&dir)?;
            let todo: Vec<usize> = frames
                .iter()
                .copied()
                .filter(|&f| !frame_file(&dir, f).exists())
                .collect();
            let pb = bar(frames.len() as u64, &format!("{} {}", clip.name, s.kind));
            pb.set_position((frames.len() - todo.len()) as u64);
            let t = Instant::now();
            match engine {
                Engine::Blender => {
                    let bvh = s.bvh.as_ref().context("Blender needs a BVH file")?;
                    let check_frames = [0, n / 2, n - 1];
                    let (check, rig) = match &clip.rig {
                        Some(rig) => (
                            BTreeMap::new(),
                            Some(blender::RigJob::from_rig(rig, &check_frames)),
                        ),
                        None => (
                            check_frames
                                .into_iter()
                                .filter_map(|f| Some((f, s.poses[f].as_slice().try_into().ok()?)))
                                .collect(),
                            None,
                        ),
                    };
                    let job = blender::Job {
                        scene: &scene,
                        bvh,
                        frames: &frames,
                        out_dir: &dir,
                        zero_root: s.zero_root,
                        check,
                        check_tolerance: 1.0,
                        threads: a.threads,
                        rig,
                    };
                    blender::render(&job, |e| {
                        if let blender::Event::Frame { done, .. } = e {
                            pb.set_position(*done as u64);
                        }
                    })?;
                }
                _ => {
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(a.threads)
                        .build()?;
                    pool.install(|| {
                        todo.par_iter().try_for_each(|&f| -> Result<()> {
                            render_pose(&scene, &s.poses[f]).write_png(&frame_file(&dir, f))?;
                            pb.inc(1);
                            Ok(())
                        })
                    })?;
                }
            }
            render_secs += t.elapsed().as_secs_f64();
            rendered_total += todo.len();
            pb.finish_and_clear();
            // The skeleton seen by the same camera, for the prediction/ground-truth overlay.
            let joints2d: serde_json::Map<String, serde_json::Value> = frames
                .iter()
                .map(|&f| {
                    let pts: Vec<[f64; 2]> = s.poses[f]
                        .iter()
                        .map(|p| {
                            let (i, j) = scene.project(*p);
                            [(i * 10.0).round() / 10.0, (j * 10.0).round() / 10.0]
                        })
                        .collect();
                    (f.to_string(), json!(pts))
                })
                .collect();
            retime::atomic::write_file(
                &dir.join("skeleton.json"),
                serde_json::to_string(&json!({"bones": bones, "width": a.size, "height": a.size, "joints2d": joints2d}))?
                    .as_bytes(),
            )?;
            let contiguous = frames.windows(2).all(|w| w[1] == w[0] + 1);
            let mut entry = json!({"frame_list": frames, "total_frames": n,
                "rendered_now": todo.len(), "dir": format!("{}/{}", clip.name, s.kind)});
            if contiguous {
                entry["frames"] = json!([frames[0], frames[frames.len() - 1] + 1]);
            }
            if s.kind == "pred" {
                // Frames before the first full history are ground truth copied into
                // the prediction; sheets leave them out.
                if let Some(c) = a.input.as_ref().and_then(|d| export_copied_frames(d)) {
                    entry["copied_frames"] = json!(c);
                }
            }
            kinds.insert(s.kind.to_string(), entry);
        }
        seq_entries.push(json!({
            "name": clip.name,
            "kinds": kinds,
            "cycle": clip.cycle.as_ref().map(|(start, period, source)| json!({"start": start, "period": period, "source": source})),
            "rig": clip.rig.as_ref().map(|r| json!({"units": r.units.name(), "units_detected": r.units_detected,
                "height_mm": r.height_mm, "up": r.up, "forward": r.forward, "travels": r.travels,
                "fps": 1.0 / r.frame_time, "joints": r.joints, "h36m_body": r.h36m})),
            "view": a.artist.view,
            "near": scene.near,
            "far": scene.far,
            "camera": scene.camera,
        }));
    }
    drop(work);
    let model = a.input.as_ref().and_then(|d| export_model_name(d));
    let manifest = json!({
        "stage": "render",
        "version": env!("CARGO_PKG_VERSION"),
        "engine": engine_name,
        "params": {"size": a.size, "frames": a.frames, "keep_root": a.keep_root,
                   "projection": "orthographic", "depth": "near = bright, 16-bit, background 0"},
        "model": model,
        "inputs": inputs,
        "sequences": seq_entries,
        "timings": {"total_s": t0.elapsed().as_secs_f64(), "render_s": render_secs,
                    "frames_rendered": rendered_total,
                    "frames_per_s": if render_secs > 0.0 { rendered_total as f64 / render_secs } else { 0.0 }},
    });
    retime::atomic::write_file(
        &a.out.join(MANIFEST_FILE),
        serde_json::to_string_pretty(&manifest)?.as_bytes(),
    )?;
    eprintln!(
        "rendered {rendered_total} frames of {} sequence(s) with the {engine_name} renderer in {:.1} s into {}",
        clips.len(),
        t0.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(())
}

/// How many leading prediction frames an export folder's manifest says are copied ground truth.
fn export_copied_frames(dir: &Path) -> Option<u64> {
    let text = std::fs::read_to_string(dir.join(MANIFEST_FILE)).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    v.get("prediction")?.get("copied_frames")?.as_u64()
}

/// The model named by an export folder's manifest, if it says.
fn export_model_name(dir: &Path) -> Option<String> {
    let text = std::fs::read_to_string(dir.join(MANIFEST_FILE)).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    for key in ["model", "run", "checkpoint"] {
        match v
            .get(key)
            .or_else(|| v.get("prediction").and_then(|p| p.get(key)))
            .or_else(|| v.get("params").and_then(|p| p.get(key)))
        {
            Some(serde_json::Value::String(s)) => return Some(s.clone()),
            Some(serde_json::Value::Object(o)) => {
                if let Some(s) = o.get("name").and_then(|n| n.as_str()) {
                    return Some(s.to_string());
                }
            }
            _ => {}
        }
    }
    None
}

pub fn bench(a: &BenchRenderArgs) -> Result<()> {
    let id: SequenceId = a
        .sequence
        .parse()
        .map_err(|e| anyhow::anyhow!("--sequence {:?}: {e}", a.sequence))?;
    let motion = match &a.data {
        Some(d) => retime::format::read_motion(&id.path_in(d))?,
        None => {
            let opts = retime::synth::SynthOptions {
                min_frames: 800,
                max_frames: 800,
                ..Default::default()
            };
            retime::synth::generate_sequence(&id, &opts).motion
        }
    };
    let sk = export::skeletal::from_motion(&motion, 2, false);
    let poses = sk.positions();
    anyhow::ensure!(
        poses.len() >= a.frames,
        "the sequence has only {} frames at 25 Hz",
        poses.len()
    );
    let scene = Scene::frame(&BodySpec::h36m_default(), &[&poses], a.size)?;
    let frames: Vec<usize> = (0..a.frames).collect();
    let threads = rayon::current_num_threads();

    let t = Instant::now();
    let covered: usize = frames
        .par_iter()
        .map(|&f| render_pose(&scene, &poses[f]).coverage())
        .sum();
    let secs = t.elapsed().as_secs_f64();
    let t1 = Instant::now();
    for &f in frames.iter().take(8) {
        std::hint::black_box(render_pose(&scene, &poses[f]));
    }
    let single = 8.min(frames.len()) as f64 / t1.elapsed().as_secs_f64();
    println!(
        "builtin  {}x{}: {:.1} frames/s on {threads} threads ({:.1} frames/s on one thread), {:.0} body pixels/frame",
        a.size,
        a.size,
        frames.len() as f64 / secs,
        single,
        covered as f64 / frames.len() as f64
    );
    if a.no_blender {
        return Ok(());
    }
    match blender::find_python() {
        Err(e) => println!("blender: not measured ({e:#})"),
        Ok(_) => {
            let dir =
                std::env::temp_dir().join(format!("neft-bench-render-{}", std::process::id()));
            std::fs::create_dir_all(&dir)?;
            let result = (|| -> Result<(f64, f64)> {
                let bvh = dir.join("bench.bvh");
                export::bvh::write_bvh(&bvh, &sk)?;
                let mut first: Option<Instant> = None;
                let t = Instant::now();
                let job = blender::Job {
                    scene: &scene,
                    bvh: &bvh,
                    frames: &frames,
                    out_dir: &dir.join("frames"),
                    zero_root: false,
                    check: BTreeMap::new(),
                    check_tolerance: 1.0,
                    threads: 0,
                    rig: None,
                };
                blender::render(&job, |e| {
                    if let blender::Event::Frame { done: 1, .. } = e {
                        first = Some(Instant::now());
                    }
                })?;
                let total = t.elapsed().as_secs_f64();
                let steady = first.map(|f| f.elapsed().as_secs_f64()).unwrap_or(total);
                Ok((
                    frames.len() as f64 / total,
                    (frames.len() - 1).max(1) as f64 / steady,
                ))
            })();
            let _ = std::fs::remove_dir_all(&dir);
            let (overall, steady) = result?;
            println!(
                "blender  {}x{}: {overall:.2} frames/s including start-up, {steady:.2} frames/s after the first frame (Cycles, CPU)",
                a.size, a.size
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classifies_export_files() {
        assert_eq!(
            classify(Path::new("S5/walking_1/gt.bvh")),
            ("S5/walking_1".into(), "gt")
        );
        assert_eq!(
            classify(Path::new("S5/walking_1/pred.bvh")),
            ("S5/walking_1".into(), "pred")
        );
        assert_eq!(
            classify(Path::new("S5_walking_1_pred.bvh")),
            ("S5_walking_1".into(), "pred")
        );
        assert_eq!(
            classify(Path::new("pred/S5/walking_1.bvh")),
            ("S5/walking_1".into(), "pred")
        );
        assert_eq!(
            classify(Path::new("S5/walking_1.bvh")),
            ("S5/walking_1".into(), "gt")
        );
    }

    #[test]
    fn parses_frame_ranges() {
        assert_eq!(parse_frames("2..5").unwrap(), 2..5);
        assert_eq!(parse_frames("2..=5").unwrap(), 2..6);
        assert_eq!(parse_frames("7").unwrap(), 7..8);
        assert!(parse_frames("5..5").is_err());
        assert!(parse_frames("a..b").is_err());
    }
}
