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

mod bench;
mod clips;
mod frames;

pub use bench::bench;
use clips::{load_clips, Clip};
use frames::FrameSelection;

use crate::manifest::{
    self, ExportManifest, GaitCycle, Kind, RenderInput, RenderManifest, RenderParams,
    RenderTimings, RenderedFrames, RenderedSequence, RigInfo,
};
use anyhow::{Context, Result};
use export::blender;
use export::body::BodySpec;
use export::render::render_pose;
use export::scene::{side_view_axes, Scene, View};
use glam::DVec3;
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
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
    let chosen = selection.choose(&clips)?;
    let inputs: Vec<&Path> = a
        .input
        .iter()
        .chain(&a.data)
        .map(PathBuf::as_path)
        .collect();
    retime::atomic::claim_in_place(&a.out, "render", &inputs)?;
    // The export rendered, if any: its model and its copied frames.
    let export: Option<ExportManifest> = a.input.as_deref().and_then(manifest::read_in);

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
            inputs.push(RenderInput {
                path: s.file.clone(),
                sha256: h.clone(),
                sequence: clip.name.clone(),
                kind: s.kind,
            });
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
        let mut kinds = BTreeMap::new();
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
            let mut entry = RenderedFrames {
                frame_list: Some(frames.clone()),
                total_frames: n,
                rendered_now: todo.len(),
                dir: format!("{}/{}", clip.name, s.kind),
                frames: contiguous.then(|| [frames[0], frames[frames.len() - 1] + 1]),
                copied_frames: None,
            };
            if s.kind == Kind::Prediction {
                // Frames before the first full history are ground truth copied into
                // the prediction; sheets leave them out.
                entry.copied_frames = export
                    .as_ref()
                    .and_then(|e| e.prediction.as_ref()?.copied_frames);
            }
            kinds.insert(s.kind, entry);
        }
        seq_entries.push(RenderedSequence {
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
            rig: clip.rig.as_ref().map(|r| RigInfo {
                units: r.units.name().to_string(),
                units_detected: r.units_detected,
                height_mm: r.height_mm,
                up: r.up,
                forward: r.forward,
                travels: r.travels,
                fps: 1.0 / r.frame_time,
                joints: json!(r.joints),
                h36m_body: r.h36m,
            }),
            view: a.artist.view.clone(),
            near: scene.near,
            far: scene.far,
            camera: Some(scene.camera.clone()),
        });
    }
    drop(work);
    let manifest = RenderManifest {
        stage: "render".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        engine: engine_name.into(),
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
            render_s: render_secs,
            frames_rendered: rendered_total,
            frames_per_s: if render_secs > 0.0 {
                rendered_total as f64 / render_secs
            } else {
                0.0
            },
        },
    };
    manifest::write(&a.out.join(MANIFEST_FILE), &manifest)?;
    eprintln!(
        "rendered {rendered_total} frames of {} sequence(s) with the {engine_name} renderer in {:.1} s into {}",
        clips.len(),
        t0.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(())
}
