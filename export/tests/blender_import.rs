//! Blender reads our files: `blender_scripts/import_check.py` imports the BVH and
//! the glb with Blender's own importers (Python module `bpy`) and reports every
//! bone's world head at several frames; they must match our FK within 1 mm after
//! the importers' documented conversion — Blender (x, y, z) in metres, Z up, is our
//! (x, z, −y) / 1000 (Y up, mm) for both files (BVH: axis_forward −Z, axis_up Y,
//! global_scale 0.001; glTF: +Y up metres).
//!
//! The Python is `NEFT_BLENDER_PYTHON`, else `<repo>/.venv/bin/python`; without it
//! the test is skipped with a message, except under `CI=true` (a failure).

use export::sequence::{export_ground_truth, export_prediction, Format};
use glam::DVec3;
use motion::fk::Pose;
use motion::skeleton::joint_index;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

fn blender_python() -> Option<PathBuf> {
    let ci = std::env::var("CI")
        .map(|v| v == "true" || v == "1")
        .unwrap_or(false);
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let p = std::env::var_os("NEFT_BLENDER_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join(".venv/bin/python"));
    if p.is_file() {
        return Some(p);
    }
    let why = format!(
        "no Python with bpy at {} (set NEFT_BLENDER_PYTHON, or: python3 -m venv .venv && .venv/bin/pip install -r blender_scripts/requirements.txt)",
        p.display()
    );
    if ci {
        panic!("CI=true but {why}");
    }
    eprintln!("skipping: {why}");
    None
}

fn motion() -> motion::Motion {
    if let Some(dir) = testkit::h36m_dir() {
        let mut m = motion::format::read_motion(&dir.join("S5/walking_1.txt")).unwrap();
        m.frames.truncate(240);
        return m;
    }
    motion::Motion {
        frames: (0..240)
            .map(|t| {
                let mut f = [0.0; 99];
                f[2] = 6.0;
                f[4] = 0.004;
                for (c, v) in f.iter_mut().enumerate().skip(6) {
                    *v = ((c * 3 + t) as f64 * 0.13).sin() * 0.6;
                }
                f
            })
            .collect(),
    }
}

/// Blender's world (metres, Z up) → ours (mm, Y up).
fn from_blender(v: &Value) -> DVec3 {
    let a: Vec<f64> = v
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    DVec3::new(a[0], a[2], -a[1]) * 1000.0
}

#[test]
fn blender_import_matches_our_fk() {
    let Some(python) = blender_python() else {
        return;
    };
    let m = motion();
    let dir = tempfile::tempdir().unwrap();
    // Ground truth with the root trajectory, straight from the rotations.
    let (s, files) = export_ground_truth(
        &m,
        2,
        true,
        &dir.path().join("gt"),
        &[Format::Bvh, Format::Glb],
    )
    .unwrap();
    check_in_blender(&python, &files, &s.positions(), dir.path(), "ground truth");
    // A prediction: rotations solved from joint positions (root zeroed).
    let poses = motion::fk::positions(&m, motion::fk::FkOptions::default());
    let (solved, files) = export_prediction(
        &poses,
        0.04,
        &dir.path().join("pred"),
        &[Format::Bvh, Format::Glb],
    )
    .unwrap();
    check_in_blender(
        &python,
        &files,
        &solved.motion.positions(),
        dir.path(),
        "prediction",
    );
    // What `neft export` writes for animators: a T-pose bind and, root zeroed,
    // lifted to stand on the floor. Blender's importers see the same motion,
    // the glb raised by the lift.
    let (s, files) = export_ground_truth(
        &m,
        2,
        false,
        &dir.path().join("tpose"),
        &[Format::Bvh, Format::Glb],
    )
    .unwrap();
    let lift_mm = export::skeletal::floor_lift_mm(&s);
    assert!(lift_mm > 500.0, "lift {lift_mm}");
    export::bvh::write_bvh_with(
        &files[0],
        &s,
        &export::bvh::WriteOptions {
            rest: export::bvh::Rest::TPose,
            ..Default::default()
        },
    )
    .unwrap();
    export::gltf::write_glb_with(
        &files[1],
        &s,
        &export::gltf::GlbOptions {
            rest: export::bvh::Rest::TPose,
            lift_mm,
        },
    )
    .unwrap();
    let lifted: Vec<Pose> = s
        .positions()
        .iter()
        .map(|p| p.map(|v| v + DVec3::new(0.0, lift_mm, 0.0)))
        .collect();
    check_in_blender_each(
        &python,
        &files,
        &[&s.positions(), &lifted],
        dir.path(),
        "T-pose, lifted",
    );
}

/// Import `files` (bvh, glb) in Blender and compare its bone heads with `ours`.
fn check_in_blender(python: &Path, files: &[PathBuf], ours: &[Pose], dir: &Path, what: &str) {
    check_in_blender_each(python, files, &[ours, ours], dir, what);
}

/// [`check_in_blender`] with the expected positions of the BVH and of the glb.
fn check_in_blender_each(
    python: &Path,
    files: &[PathBuf],
    expected: &[&[Pose]; 2],
    dir: &Path,
    what: &str,
) {
    let n = expected[0].len();
    let frames = [0, 1, n / 3, n / 2, n - 1];
    let out = dir.join("blender.json");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../blender_scripts/import_check.py");
    let res = Command::new(python)
        .arg(&script)
        .arg("--bvh")
        .arg(&files[0])
        .arg("--glb")
        .arg(&files[1])
        .arg("--frames")
        .arg(frames.map(|f| f.to_string()).join(","))
        .arg("--glb-fps")
        .arg("25")
        .arg("--out")
        .arg(&out)
        .output()
        .expect("run the Blender Python");
    assert!(
        res.status.success(),
        "import_check.py failed:\n{}\n{}",
        String::from_utf8_lossy(&res.stdout),
        String::from_utf8_lossy(&res.stderr)
    );
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    for (kind, ours) in ["bvh", "glb"].into_iter().zip(expected) {
        let r = &v[kind];
        assert!(
            (r["fps"].as_f64().unwrap() - 25.0).abs() < 1e-6,
            "{kind}: scene fps {}",
            r["fps"]
        );
        let (mut sum, mut count, mut max) = (0.0, 0usize, 0.0f64);
        let mut joints_seen = 0;
        for f in frames {
            let bones = r["frames"][f.to_string()].as_object().unwrap();
            let mut seen = 0;
            for (name, head) in bones {
                let Some(j) = joint_index(name) else { continue };
                seen += 1;
                let e = (from_blender(head) - ours[f][j]).length();
                sum += e;
                count += 1;
                max = max.max(e);
            }
            joints_seen = seen;
        }
        // BVH: the 25 joints with channels are bones (End Sites are tails); glTF: all 32.
        let expected = if kind == "bvh" { 25 } else { 32 };
        assert_eq!(joints_seen, expected, "{kind}: bones found");
        let mean = sum / count as f64;
        eprintln!(
            "Blender {} {what} {kind} import vs our FK ({} frames × {joints_seen} joints): mean {mean:.2e} mm, max {max:.2e} mm",
            v["blender_version"], frames.len()
        );
        assert!(
            mean < 1.0 && max < 1.0,
            "{what} {kind}: mean {mean} mm, max {max} mm"
        );
    }
}
