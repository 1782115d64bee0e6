//! Depth rendering with Blender: `blender_scripts/render_depth.py` run by Blender's
//! Python module `bpy` (PyPI) in a subprocess, driven by a JSON job file.
//!
//! The script (embedded in the binary, so the two always match) imports the BVH
//! with Blender's own importer, checks the imported joints against our forward
//! kinematics, builds the same body as [`crate::body`] and renders each missing
//! frame with the [`Scene`]'s camera and depth range, writing frames atomically.

use crate::scene::Scene;
use anyhow::{bail, Context};
use glam::DVec3;
use motion::fk::Pose;
use motion::skeleton::{JOINT_NAMES, NUM_JOINTS, PARENTS};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// The Blender script, as shipped with this build.
pub const SCRIPT: &str = include_str!("../../blender_scripts/render_depth.py");

/// Environment variable naming the Python interpreter that has `bpy`.
pub const PYTHON_ENV: &str = "NEFT_BLENDER_PYTHON";

/// Candidate interpreters: `$NEFT_BLENDER_PYTHON`, then `.venv/bin/python` in the
/// current folder or any folder above it, then the workspace's own `.venv`.
fn python_candidates() -> Vec<PathBuf> {
    if let Some(p) = std::env::var_os(PYTHON_ENV) {
        return vec![PathBuf::from(p)];
    }
    let mut out = Vec::new();
    if let Ok(cwd) = std::env::current_dir() {
        for dir in cwd.ancestors() {
            out.push(dir.join(".venv/bin/python"));
        }
    }
    out.push(Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python"));
    out
}

/// The Python interpreter with a working `bpy`, or a clear error.
pub fn find_python() -> anyhow::Result<PathBuf> {
    find_bpy().map(|(python, _)| python)
}

/// The Python interpreter with a working `bpy` and the version `bpy` reports.
pub fn find_bpy() -> anyhow::Result<(PathBuf, String)> {
    let candidates = python_candidates();
    let mut tried = Vec::new();
    for p in &candidates {
        if !p.exists() {
            tried.push(format!("{} (not found)", p.display()));
            continue;
        }
        match Command::new(p)
            .args(["-c", "import bpy; print(bpy.app.version_string)"])
            .stdin(Stdio::null())
            .output()
        {
            Ok(o) if o.status.success() => {
                let version = String::from_utf8_lossy(&o.stdout).trim().to_string();
                return Ok((p.clone(), version));
            }
            Ok(o) => tried.push(format!(
                "{} (import bpy failed: {})",
                p.display(),
                String::from_utf8_lossy(&o.stderr)
                    .lines()
                    .last()
                    .unwrap_or("")
                    .trim()
            )),
            Err(e) => tried.push(format!("{} ({e})", p.display())),
        }
    }
    bail!(
        "Blender's Python module bpy is not available; tried {}. Install it into a \
         Python 3.11 virtual environment (`pip install bpy==4.5.15`) and point {PYTHON_ENV} \
         at its python, or use --engine builtin",
        tried.join("; ")
    )
}

/// Whether Blender rendering is possible here.
pub fn available() -> bool {
    find_python().is_ok()
}

/// What the script reports.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event {
    Start {
        total: usize,
        todo: usize,
    },
    Check {
        max_error: f64,
        joint: Option<String>,
        frame: Option<String>,
    },
    Frame {
        frame: usize,
        done: usize,
        total: usize,
        seconds: f64,
    },
    Done {
        total: usize,
    },
    Error {
        message: String,
    },
}

/// One Blender run: render `frames` of `bvh` into `out_dir`.
pub struct Job<'a> {
    pub scene: &'a Scene,
    pub bvh: &'a Path,
    /// BVH frame indices (0-based).
    pub frames: &'a [usize],
    pub out_dir: &'a Path,
    pub zero_root: bool,
    /// Our joint positions for some frames, which the import must reproduce
    /// (same units as the BVH file).
    pub check: BTreeMap<usize, Pose>,
    pub check_tolerance: f64,
    pub threads: usize,
    /// A rig other than Human3.6M (a BVH an artist brought): its joints, units and
    /// root handling. `check` is then ignored for `rig.check`.
    pub rig: Option<RigJob>,
}

/// How Blender places a foreign rig: world = Translation(−shift[f]) · Scale(scale) ·
/// (the file's own positions), the same map that gives [`crate::rig::Rig::poses`].
#[derive(Clone, Debug, Default)]
pub struct RigJob {
    /// Every joint and End Site (names as in the scene's body) with its parent.
    pub joints: Vec<(String, Option<String>)>,
    /// Millimetres per file unit.
    pub scale: f64,
    /// Per BVH frame, the shift (mm) subtracted after scaling.
    pub shifts: Vec<DVec3>,
    /// Our joint positions (mm, after the map) at some frames, in `joints` order.
    pub check: BTreeMap<usize, Vec<DVec3>>,
}

impl RigJob {
    pub fn from_rig(rig: &crate::rig::Rig, check_frames: &[usize]) -> RigJob {
        let names = rig.names();
        RigJob {
            joints: rig
                .joints
                .iter()
                .map(|j| (j.name.clone(), j.parent.map(|p| names[p].clone())))
                .collect(),
            scale: rig.mm_per_unit,
            shifts: rig.shifts.clone(),
            check: check_frames
                .iter()
                .filter(|&&f| f < rig.poses.len())
                .map(|&f| (f, rig.poses[f].clone()))
                .collect(),
        }
    }
}

fn vec3(v: DVec3) -> [f64; 3] {
    [v.x, v.y, v.z]
}

/// Run the job; `on_event` sees every progress event. Errors carry the script's
/// message or the tail of its output.
pub fn render(job: &Job, mut on_event: impl FnMut(&Event)) -> anyhow::Result<()> {
    let python = find_python()?;
    std::fs::create_dir_all(job.out_dir)
        .with_context(|| format!("creating {}", job.out_dir.display()))?;
    // Only the joints the body uses are checked: end sites the file does not
    // name (and Blender cannot see) are irrelevant to the picture.
    let used: std::collections::BTreeSet<&str> = job
        .scene
        .body
        .parts
        .iter()
        .flat_map(|p| p.joint_names())
        .collect();
    let (joints, check): (serde_json::Map<_, _>, serde_json::Map<_, _>) = match &job.rig {
        None => (
            (0..NUM_JOINTS)
                .map(|j| {
                    let parent = PARENTS[j].map(|p| JOINT_NAMES[p].into());
                    (
                        JOINT_NAMES[j].to_string(),
                        parent.unwrap_or(serde_json::Value::Null),
                    )
                })
                .collect(),
            job.check
                .iter()
                .map(|(f, pose)| {
                    let m: serde_json::Map<String, serde_json::Value> = used
                        .iter()
                        .map(|&n| {
                            let j = motion::skeleton::joint_index(n).expect("validated body");
                            (n.to_string(), serde_json::json!(vec3(pose[j])))
                        })
                        .collect();
                    (f.to_string(), serde_json::Value::Object(m))
                })
                .collect(),
        ),
        Some(rig) => (
            rig.joints
                .iter()
                .map(|(n, p)| (n.clone(), serde_json::json!(p)))
                .collect(),
            rig.check
                .iter()
                .map(|(f, pose)| {
                    let m: serde_json::Map<String, serde_json::Value> = rig
                        .joints
                        .iter()
                        .zip(pose)
                        // Every joint (Blender's bone heads) and the End Sites the body uses.
                        .filter(|((n, _), _)| {
                            used.contains(n.as_str()) || !n.ends_with(" End Site")
                        })
                        .map(|((n, _), p)| (n.clone(), serde_json::json!(vec3(*p))))
                        .collect();
                    (f.to_string(), serde_json::Value::Object(m))
                })
                .collect(),
        ),
    };
    let placement = job.rig.as_ref().map(|r| {
        serde_json::json!({
            "scale": r.scale,
            "shifts": r.shifts.iter().map(|v| vec3(*v)).collect::<Vec<_>>(),
        })
    });
    let spec = serde_json::json!({
        "scene": job.scene,
        "bvh": job.bvh,
        "frames": job.frames,
        "out_dir": job.out_dir,
        "zero_root": job.zero_root,
        "joints": joints,
        "check": check,
        "check_tolerance": job.check_tolerance,
        "threads": job.threads,
        "placement": placement,
    });
    // The job, the script and Blender's own temporary files go in a scratch folder
    // rather than the user's output folder: removed when this returns, and by the
    // next run if this one is killed.
    let scratch = motion::atomic::ScratchDir::new("blender")?;
    let job_path = scratch.path().join("job.json");
    let script_path = scratch.path().join("render_depth.py");
    let tmp = scratch.path().join("tmp");
    std::fs::create_dir_all(&tmp).map_err(|e| motion::atomic::named(&tmp, e))?;
    motion::atomic::write_file(&job_path, serde_json::to_string_pretty(&spec)?.as_bytes())?;
    motion::atomic::write_file(&script_path, SCRIPT.as_bytes())?;
    let result = run_script(&python, &script_path, &job_path, &tmp, &mut on_event);
    drop(scratch);
    result.with_context(|| format!("Blender rendering of {}", job.bvh.display()))
}

fn run_script(
    python: &Path,
    script: &Path,
    job: &Path,
    tmp: &Path,
    on_event: &mut impl FnMut(&Event),
) -> anyhow::Result<()> {
    let mut cmd = Command::new(python);
    // A run killed on its own takes its Blender with it.
    motion::child::end_with_parent(&mut cmd);
    let mut child = cmd
        .arg(script)
        .arg(job)
        .env("TMPDIR", tmp)
        .env("TEMP", tmp)
        .env("TMP", tmp)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("starting {}", python.display()))?;
    let mut stderr = child.stderr.take().expect("piped stderr");
    let err_thread = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stderr.read_to_string(&mut s);
        s
    });
    let stdout = child.stdout.take().expect("piped stdout");
    let mut error: Option<String> = None;
    let mut tail: Vec<String> = Vec::new();
    let mut finished = false;
    for line in BufReader::new(stdout).lines() {
        let line = line?;
        // Blender prints its own status lines on stdout too; only ours are JSON events.
        match serde_json::from_str::<Event>(&line) {
            Ok(ev) => {
                match &ev {
                    Event::Error { message } => error = Some(message.clone()),
                    Event::Done { .. } => finished = true,
                    _ => {}
                }
                on_event(&ev);
            }
            Err(_) => {
                tail.push(line);
                if tail.len() > 20 {
                    tail.remove(0);
                }
            }
        }
    }
    let status = child.wait()?;
    let stderr = err_thread.join().unwrap_or_default();
    if let Some(msg) = error {
        let err_tail: Vec<&str> = stderr.lines().rev().take(40).collect();
        bail!(
            "the Blender script failed: {msg}\n{}",
            err_tail.into_iter().rev().collect::<Vec<_>>().join("\n")
        );
    }
    if !status.success() || !finished {
        let err_tail: Vec<&str> = stderr.lines().rev().take(20).collect();
        bail!(
            "the Blender script exited with {status} before finishing; last output:\n{}\n{}",
            tail.join("\n"),
            err_tail.into_iter().rev().collect::<Vec<_>>().join("\n")
        );
    }
    Ok(())
}
