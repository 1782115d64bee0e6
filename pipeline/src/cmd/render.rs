//! `neft render`: depth maps of ground truth (and predictions) per sequence, with
//! Blender (`bpy`) or the built-in ray caster; `neft bench render`.
//!
//! Inputs: an export folder (`--input`), a Human3.6M data folder (`--data`), and/or
//! BVH files of any rig (`--bvh`, see [`export::rig`]: units, body from the
//! hierarchy, root travel removed). The camera ([`View`]) frames the whole clip
//! (one per gait cycle, following the heading, where a --bvh walk turns);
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

mod clips;
mod frames;

use clips::{load_clips, Clip, Source};
use frames::FrameSelection;

use crate::manifest::{
    self, ExportManifest, GaitCycle, Kind, RenderInput, RenderManifest, RenderParams,
    RenderTimings, RenderedFrames, RenderedSequence, RigInfo, SceneFile, SkeletonFile,
    SKELETON_FILE,
};
use anyhow::{Context, Result};
use export::blender;
use export::body::BodySpec;
use export::render::render_pose;
use export::scene::{side_view_axes, Scene, View};
use glam::DVec3;
use indicatif::{ProgressBar, ProgressStyle};
use motion::fk::Pose;
use motion::manifest::{sha256_file, sha256_hex, MANIFEST_FILE};
use rayon::prelude::*;
use serde_json::json;
use std::collections::BTreeMap;
use std::ops::Range;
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
    /// --bvh). Default: every frame. Camera and depth range always cover the whole sequence (for a walk that turns, one camera per gait cycle, following its heading)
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
    /// The --bvh files' up axis (from the feet to the head): auto (from the motion,
    /// else the rest pose), x, y, z, -x, -y or -z.
    #[arg(long, default_value = "auto")]
    pub up: String,
}

impl Default for ArtistArgs {
    fn default() -> Self {
        ArtistArgs {
            bvh: Vec::new(),
            units: "auto".into(),
            view: "side".into(),
            up: "auto".into(),
        }
    }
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

/// The record, in each frame folder, of the frame files `neft render` wrote
/// there. Frames are named like files anyone could put there (`frame_0005.png`):
/// only those the record lists are ever replaced, reused or removed.
const FRAMES_RECORD: &str = ".neft-frames.json";

/// Whether `name` is a frame file's name (`frame_` four or more digits `.png`).
fn is_frame_name(name: &str) -> bool {
    name.strip_prefix("frame_")
        .and_then(|r| r.strip_suffix(".png"))
        .is_some_and(|n| n.len() >= 4 && n.bytes().all(|b| b.is_ascii_digit()))
}

/// The frame files of `dir` that this program wrote. A folder from before the
/// record was kept (it has our scene file but no record) has its frame files
/// adopted as ours; a folder without either has none of ours.
fn rendered_frames(dir: &Path, legacy: bool) -> Result<std::collections::BTreeSet<String>> {
    let path = dir.join(FRAMES_RECORD);
    match std::fs::symlink_metadata(&path) {
        Ok(_) => {
            let text = motion::format::read_text(&path)?;
            let names: Vec<String> = serde_json::from_str(&text).map_err(|e| {
                anyhow::anyhow!(
                    "{}:{}: not a record of rendered frames: {e}",
                    path.display(),
                    e.line()
                )
            })?;
            anyhow::ensure!(
                names.iter().all(|n| is_frame_name(n)),
                "{}: not a record of rendered frames (it lists names that are not frame files)",
                path.display()
            );
            Ok(names.into_iter().collect())
        }
        Err(_) if !legacy => Ok(Default::default()),
        Err(_) => {
            let mut names = std::collections::BTreeSet::new();
            if let Ok(entries) = std::fs::read_dir(dir) {
                for e in entries {
                    let e = e.with_context(|| format!("reading {}", dir.display()))?;
                    let name = e.file_name().to_string_lossy().into_owned();
                    if is_frame_name(&name) && e.file_type().is_ok_and(|t| t.is_file()) {
                        names.insert(name);
                    }
                }
            }
            Ok(names)
        }
    }
}

fn write_frames_record(dir: &Path, names: &std::collections::BTreeSet<String>) -> Result<()> {
    let names: Vec<&String> = names.iter().collect();
    motion::atomic::write_file(
        &dir.join(FRAMES_RECORD),
        serde_json::to_string(&names)?.as_bytes(),
    )?;
    Ok(())
}

/// Refuse, before anything changes, a file of someone else's where a frame of
/// `frames` goes.
fn check_no_foreign_frames(
    dir: &Path,
    frames: &[usize],
    ours: &std::collections::BTreeSet<String>,
) -> Result<()> {
    for &f in frames {
        let p = frame_file(dir, f);
        let name = p
            .file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .into_owned();
        if std::fs::symlink_metadata(&p).is_ok() && !ours.contains(&name) {
            anyhow::bail!(
                "{}: is named like a rendered frame but was not written by neft render; nothing was changed (move it away, or render into another folder)",
                p.display()
            );
        }
    }
    Ok(())
}

/// Remove what a render wrote into the frame folder `dir` (the frames its record
/// lists, its skeleton file and temporary frames), for a scene that changed;
/// anything else there (the user's) stays, and so does the folder.
fn remove_rendered(dir: &Path, ours: &std::collections::BTreeSet<String>) -> Result<()> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(());
    };
    for e in entries {
        let e = e.with_context(|| format!("reading {}", dir.display()))?;
        let name = e.file_name().to_string_lossy().into_owned();
        let mine = ours.contains(&name) || name == SKELETON_FILE || name.starts_with(".frame_");
        if mine && e.file_type().is_ok_and(|t| t.is_file()) {
            std::fs::remove_file(e.path())
                .with_context(|| format!("removing stale {}", e.path().display()))?;
        }
    }
    write_frames_record(dir, &Default::default())
}

/// The engine `--engine` asks for: `auto` is Blender where its Python module is installed.
fn engine_of(a: &RenderArgs) -> Result<Engine> {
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
    Ok(engine)
}

impl Engine {
    /// The name in manifests (never `auto`).
    fn name(self) -> &'static str {
        if self == Engine::Blender {
            "blender"
        } else {
            "builtin"
        }
    }
}

/// The cameras of a clip, each with the frames it sees: one framing every pose of
/// every source, or, for a walk that turns, one per gait cycle following its
/// heading (at one scale and depth range).
fn clip_scenes(clip: &Clip, view: &View, size: u32) -> Result<Vec<(Range<usize>, Scene)>> {
    let all: Vec<&[Vec<DVec3>]> = clip.sources.iter().map(|s| s.poses.as_slice()).collect();
    let n = all.iter().map(|c| c.len()).max().unwrap_or(0);
    match &clip.rig {
        Some(rig) => {
            // By name: a Human3.6M file lists its joints in its own order.
            let joints = Some(rig.names());
            let spans = heading_spans(clip);
            let axes: Vec<_> = spans.iter().map(|h| view.axes(rig.up, h.forward)).collect();
            let scenes = Scene::frame_spans(&rig.body(), joints, &all, size, &axes)?;
            Ok::<_, anyhow::Error>(spans.into_iter().map(|h| h.frames).zip(scenes).collect())
        }
        None => {
            let poses: Vec<&Pose> = all
                .iter()
                .flat_map(|c| c.iter())
                .filter_map(|p| p.as_slice().try_into().ok())
                .collect();
            // The side view's image right is the walker's facing.
            let (right, up, _) = side_view_axes(&poses);
            let scene = Scene::frame_axes(
                &BodySpec::h36m_default(),
                None,
                &all,
                size,
                view.axes(up, right),
            )?;
            Ok(vec![(0..n, scene)])
        }
    }
    .with_context(|| format!("sequence {}", clip.name))
}

/// Where a rig clip's camera follows the walk (see [`export::rig::Rig::heading_spans`]).
fn heading_spans(clip: &Clip) -> Vec<export::rig::HeadingSpan> {
    match &clip.rig {
        Some(rig) => rig.heading_spans(clip.cycle.as_ref().map(|(s, p, _)| (*s, *p))),
        None => Vec::new(),
    }
}

/// The frames of `frames` inside `span`.
fn within(frames: &[usize], span: &Range<usize>) -> Vec<usize> {
    frames
        .iter()
        .copied()
        .filter(|f| span.contains(f))
        .collect()
}

/// The scene of frame `f`: the span that holds it (the last one past the end).
fn scene_of(scenes: &[(Range<usize>, Scene)], f: usize) -> &Scene {
    &scenes
        .iter()
        .find(|(r, _)| r.contains(&f))
        .unwrap_or(&scenes[scenes.len() - 1])
        .1
}

/// Bones of a clip's skeleton as (parent, child) joint indices.
fn bones_of(clip: &Clip) -> Vec<(usize, usize)> {
    match &clip.rig {
        Some(rig) => rig
            .joints
            .iter()
            .enumerate()
            .filter_map(|(c, j)| j.parent.map(|p| (p, c)))
            .collect(),
        None => (0..motion::skeleton::NUM_JOINTS)
            .filter_map(|c| motion::skeleton::PARENTS[c].map(|p| (p, c)))
            .collect(),
    }
}

/// Render `todo` (of `frames`) of one source into `dir`.
#[allow(clippy::too_many_arguments)]
fn render_frames(
    a: &RenderArgs,
    engine: Engine,
    scene: &Scene,
    clip: &Clip,
    s: &Source,
    frames: &[usize],
    todo: &[usize],
    dir: &Path,
    pb: &ProgressBar,
) -> Result<()> {
    match engine {
        Engine::Blender => {
            let n = s.poses.len();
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
                scene,
                bvh,
                frames,
                out_dir: dir,
                zero_root: s.zero_root,
                check,
                check_tolerance: 1.0,
                threads: a.threads,
                rig,
            };
            let base = pb.position();
            blender::render(&job, |e| {
                if let blender::Event::Frame { done, .. } = e {
                    pb.set_position(base + *done as u64);
                }
            })?;
        }
        _ => {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(a.threads)
                .build()?;
            pool.install(|| {
                todo.par_iter().try_for_each(|&f| -> Result<()> {
                    render_pose(scene, &s.poses[f]).write_png(&frame_file(dir, f))?;
                    pb.inc(1);
                    Ok(())
                })
            })?;
        }
    }
    Ok(())
}

/// The skeleton seen by the same camera, for the prediction/ground-truth overlay.
fn write_skeleton(
    dir: &Path,
    scenes: &[(Range<usize>, Scene)],
    s: &Source,
    frames: &[usize],
    bones: &[(usize, usize)],
    size: u32,
) -> Result<()> {
    let joints2d = frames
        .iter()
        .map(|&f| {
            let scene = scene_of(scenes, f);
            let pts: Vec<[f64; 2]> = s.poses[f]
                .iter()
                .map(|p| {
                    let (i, j) = scene.project(*p);
                    [(i * 10.0).round() / 10.0, (j * 10.0).round() / 10.0]
                })
                .collect();
            (f, pts)
        })
        .collect();
    let file = SkeletonFile {
        bones: bones.to_vec(),
        width: size,
        height: size,
        joints2d,
    };
    motion::atomic::write_file(
        &dir.join(SKELETON_FILE),
        manifest::to_compact(&file)?.as_bytes(),
    )?;
    Ok(())
}

/// What a --bvh file's rig was taken to be, for the manifest.
fn rig_info(r: &export::rig::Rig) -> RigInfo {
    RigInfo {
        units: r.units_name().to_string(),
        units_note: r.units_note(),
        mm_per_unit: r.mm_per_unit,
        body_root: r.joints[r.body_root].name.clone(),
        up_source: r.up_source.to_string(),
        units_detected: r.units_detected,
        height_mm: r.height_mm,
        up: r.up,
        forward: r.forward,
        travels: r.travels,
        fps: 1.0 / r.frame_time,
        joints: json!(r.joints),
        h36m_body: r.h36m,
    }
}

/// Frames rendered and seconds spent rendering, over every source.
#[derive(Default)]
struct Tally {
    frames: usize,
    secs: f64,
}

/// Render one clip into `OUT/<name>/`: its scene file, each source's missing
/// frames and skeleton file; returns its manifest entry.
#[allow(clippy::too_many_arguments)]
fn render_clip(
    a: &RenderArgs,
    engine: Engine,
    view: &View,
    clip: &Clip,
    clip_frames: &[Vec<usize>],
    export: Option<&ExportManifest>,
    inputs: &mut Vec<RenderInput>,
    tally: &mut Tally,
) -> Result<RenderedSequence> {
    let scenes = clip_scenes(clip, view, a.size)?;
    let scene = &scenes[0].1;
    if scenes.len() > 1 {
        // Each camera stands at one azimuth from its cycle's heading: the cameras
        // turn as the walk does.
        let turn: f64 = scenes
            .windows(2)
            .map(|w| {
                let (a, b) = (&w[0].1.camera, &w[1].1.camera);
                export::rig::turn_deg(a.view, b.view, a.up)
            })
            .sum();
        eprintln!(
            "{}: the walk turns {turn:+.0}° (left +) over its {} gait cycles; the camera follows its heading cycle by cycle",
            clip.name,
            scenes.len()
        );
    }
    let seq_dir = a.out.join(&clip.name);
    std::fs::create_dir_all(&seq_dir)?;
    motion::atomic::remove_stale_temp_files(&seq_dir);
    let mut hashes = BTreeMap::new();
    for s in &clip.sources {
        let h = sha256_file(&s.file).with_context(|| format!("hashing {}", s.file.display()))?;
        inputs.push(RenderInput {
            path: s.file.clone(),
            sha256: h.clone(),
            sequence: clip.name.clone(),
            kind: s.kind,
        });
        hashes.insert(s.kind, h);
    }
    // Frames on disk are valid only for the very same scene, inputs and engine.
    let scene_doc = SceneFile {
        engine: engine.name(),
        scene,
        turns: (scenes.len() > 1).then(|| scene_spans(&scenes)),
        inputs: hashes,
        keep_root: a.keep_root,
        units: clip.rig.as_ref().map(|r| r.units_name()),
        script_sha256: (engine == Engine::Blender).then(|| sha256_hex(blender::SCRIPT.as_bytes())),
    };
    let scene_text = manifest::to_pretty(&scene_doc)?;
    let scene_path = seq_dir.join("scene.json");
    let legacy = scene_path.is_file();
    // What each frame folder holds of ours, and no file of anyone else's where a
    // frame goes: checked for every source before anything changes.
    let mut ours = Vec::new();
    for (s, frames) in clip.sources.iter().zip(clip_frames) {
        let dir = seq_dir.join(s.kind);
        let mine = rendered_frames(&dir, legacy)?;
        check_no_foreign_frames(&dir, frames, &mine)?;
        ours.push(mine);
    }
    let same = std::fs::read_to_string(&scene_path)
        .map(|t| t == scene_text)
        .unwrap_or(false);
    if !same {
        for (s, mine) in clip.sources.iter().zip(ours.iter_mut()) {
            remove_rendered(&seq_dir.join(s.kind), mine)?;
            mine.clear();
        }
        motion::atomic::write_file(&scene_path, scene_text.as_bytes())?;
    }
    let bones = bones_of(clip);
    let mut kinds = BTreeMap::new();
    for ((s, frames), mine) in clip.sources.iter().zip(clip_frames).zip(ours.iter_mut()) {
        let dir = seq_dir.join(s.kind);
        std::fs::create_dir_all(&dir)?;
        // Half-written frames of a killed run.
        motion::atomic::remove_stale_temp_files(&dir);
        let todo: Vec<usize> = frames
            .iter()
            .copied()
            .filter(|&f| !export::render::is_whole_frame(&frame_file(&dir, f), a.size))
            .collect();
        // Recorded before they are written, so that a killed run's frames are
        // still known as ours when it is rerun.
        let before = mine.len();
        mine.extend(todo.iter().map(|&f| format!("frame_{f:04}.png")));
        if mine.len() != before || !dir.join(FRAMES_RECORD).is_file() {
            write_frames_record(&dir, mine)?;
        }
        let pb = bar(frames.len() as u64, &format!("{} {}", clip.name, s.kind));
        pb.set_position((frames.len() - todo.len()) as u64);
        let t = Instant::now();
        for (span, scene) in &scenes {
            let todo = within(&todo, span);
            if !todo.is_empty() {
                render_frames(
                    a,
                    engine,
                    scene,
                    clip,
                    s,
                    &within(frames, span),
                    &todo,
                    &dir,
                    &pb,
                )?;
            }
        }
        tally.secs += t.elapsed().as_secs_f64();
        tally.frames += todo.len();
        pb.finish_and_clear();
        write_skeleton(&dir, &scenes, s, frames, &bones, a.size)?;
        let contiguous = frames.windows(2).all(|w| w[1] == w[0] + 1);
        let mut entry = RenderedFrames {
            frame_list: Some(frames.clone()),
            total_frames: s.poses.len(),
            rendered_now: todo.len(),
            dir: format!("{}/{}", clip.name, s.kind),
            frames: contiguous.then(|| [frames[0], frames[frames.len() - 1] + 1]),
            copied_frames: None,
        };
        if s.kind == Kind::Prediction {
            // Frames before the first full history are ground truth copied into
            // the prediction; sheets leave them out.
            entry.copied_frames = export.and_then(|e| e.prediction.as_ref()?.copied_frames);
        }
        kinds.insert(s.kind, entry);
    }
    Ok(RenderedSequence {
        name: clip.name.clone(),
        kinds,
        cycle: clip
            .cycle
            .as_ref()
            .map(|(start, period, source)| GaitCycle {
                start: *start,
                period: *period,
                source: Some(source.clone()),
            }),
        rig: clip.rig.as_ref().map(rig_info),
        view: a.artist.view.clone(),
        near: scene.near,
        far: scene.far,
        camera: Some(scene.camera.clone()),
        turns: (scenes.len() > 1).then(|| scene_spans(&scenes)),
    })
}

/// Each span's frames and camera, for the scene file and the manifest.
fn scene_spans(scenes: &[(Range<usize>, Scene)]) -> Vec<manifest::CameraSpan> {
    scenes
        .iter()
        .map(|(r, s)| manifest::CameraSpan {
            frames: [r.start, r.end],
            camera: s.camera.clone(),
        })
        .collect()
}

/// The checks of `neft render`'s flags that need no input but its named files (for
/// `neft all`, before any stage runs).
pub fn check_args(a: &RenderArgs) -> Result<(Engine, FrameSelection, View)> {
    let engine = engine_of(a)?;
    anyhow::ensure!(
        (8..=export::scene::MAX_SIZE).contains(&a.size),
        "--size {}: must be between 8 and {} pixels",
        a.size,
        export::scene::MAX_SIZE
    );
    let selection = FrameSelection::parse(a.frames.as_deref())?;
    let view = View::parse(&a.artist.view)?;
    for f in &a.artist.bvh {
        anyhow::ensure!(
            f.is_file(),
            "--bvh {}: no such file{}",
            f.display(),
            if a.artist.bvh.len() > 1 {
                " (--bvh takes a list split at commas and spaces)"
            } else {
                ""
            }
        );
    }
    Ok((engine, selection, view))
}

pub fn run(a: &RenderArgs) -> Result<()> {
    let t0 = Instant::now();
    let (engine, selection, view) = check_args(a)?;
    // An export folder's manifest says which prediction frames are copied ground
    // truth and the cycle period: read whole and checked, never half-trusted.
    let export: Option<ExportManifest> = match a.input.as_deref() {
        Some(d) if motion::manifest::stage_of(d).as_deref() == Some("export") => {
            let (path, m): (PathBuf, ExportManifest) = manifest::read(d, "unreadable")?;
            if let Some(p) = &m.prediction {
                if let Some(t) = p.period_25hz {
                    anyhow::ensure!(
                        t.is_finite() && t > 0.0 && t <= model::config::MAX_PERIOD_25HZ,
                        "{}: prediction.period_25hz {t} is not a period (above 0, at most {})",
                        path.display(),
                        model::config::MAX_PERIOD_25HZ
                    );
                }
                if let Some(c) = p.copied_frames {
                    anyhow::ensure!(
                        c <= p.horizon.len(),
                        "{}: prediction.copied_frames {c} is more than the {} frames the prediction has",
                        path.display(),
                        p.horizon.len()
                    );
                }
            }
            Some(m)
        }
        _ => None,
    };
    // Scratch space (BVH files of --data input), removed however the run ends.
    // (A killed run's is removed by the next run.)
    let work = motion::atomic::ScratchDir::new("render")?;
    let clips = load_clips(a, work.path())?;
    // Check every input (and choose every frame) before anything is written.
    let chosen = selection.choose(&clips)?;
    let inputs: Vec<&Path> = a
        .input
        .iter()
        .chain(&a.data)
        .map(PathBuf::as_path)
        .collect();
    // Held to the end: one render writes this folder at a time.
    let _claim = motion::atomic::claim_in_place(&a.out, "render", &inputs)?;

    let mut inputs = Vec::new();
    let mut seq_entries = Vec::new();
    let mut tally = Tally::default();
    for (clip, clip_frames) in clips.iter().zip(&chosen) {
        seq_entries.push(render_clip(
            a,
            engine,
            &view,
            clip,
            clip_frames,
            export.as_ref(),
            &mut inputs,
            &mut tally,
        )?);
    }
    drop(work);
    let manifest = RenderManifest {
        stage: "render".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        engine: engine.name().into(),
        params: RenderParams {
            size: a.size,
            frames: a.frames.clone(),
            keep_root: a.keep_root,
            projection: "orthographic".into(),
            depth: "near = bright, 16-bit, background 0".into(),
        },
        model: export
            .as_ref()
            .and_then(|e| e.model())
            .map(Path::to_path_buf),
        inputs,
        sequences: seq_entries,
        timings: RenderTimings {
            total_s: t0.elapsed().as_secs_f64(),
            render_s: tally.secs,
            frames_rendered: tally.frames,
            frames_per_s: if tally.secs > 0.0 {
                tally.frames as f64 / tally.secs
            } else {
                0.0
            },
        },
    };
    manifest::write(&a.out.join(MANIFEST_FILE), &manifest)?;
    eprintln!(
        "rendered {} frames of {} sequence(s) with the {} renderer in {:.1} s into {}",
        tally.frames,
        clips.len(),
        engine.name(),
        t0.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(())
}
