//! Motion an artist brings: BVH files in the conventions of Mixamo, CMU/cgspeed and
//! MotionBuilder (written by `rigs/`), read as rigs, given a body from their own
//! hierarchy, framed and rendered by both engines, and imported by Blender's own
//! BVH importer. Blender parts are skipped without bpy unless CI=true.

mod rigs;

use export::blender::{self, Job, RigJob};
use export::bvh::Bvh;
use export::render::{median_depth_difference, render_pose, silhouette_iou, DepthImage};
use export::rig::{Rig, Role, Side, Units};
use export::scene::{Scene, View};
use glam::DVec3;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn all_rigs() -> Vec<(&'static str, rigs::Walk, Units)> {
    vec![
        ("mixamo", rigs::mixamo(2.2), Units::Cm),
        ("cmu", rigs::cmu(2.2), Units::Cm),
        ("motionbuilder", rigs::motionbuilder(2.2), Units::Mm),
    ]
}

fn parse(name: &str, text: &str) -> Bvh {
    Bvh::parse(text, Path::new(&format!("{name}.bvh"))).unwrap()
}

fn ci() -> bool {
    std::env::var("CI")
        .map(|v| v == "true" || v == "1")
        .unwrap_or(false)
}

fn have_blender() -> bool {
    if blender::available() {
        return true;
    }
    if ci() {
        panic!(
            "CI=true but Blender's bpy is not available: {:#}",
            blender::find_python().unwrap_err()
        );
    }
    eprintln!("skipping: bpy not available");
    false
}

#[test]
fn three_rigs_read_with_units_roles_and_bodies() {
    for (name, walk, units) in all_rigs() {
        let bvh = parse(name, &walk.text);
        assert!((bvh.rate_hz() - walk.fps).abs() < 1e-3, "{name}");
        let rig = Rig::from_bvh(&bvh, None, false).unwrap();
        assert_eq!(rig.units, units, "{name}: units");
        assert!(rig.units_detected);
        assert!(
            (1600.0..1850.0).contains(&rig.height_mm),
            "{name}: height {} mm",
            rig.height_mm
        );
        assert_eq!(rig.up, DVec3::Y, "{name}");
        assert!(rig.travels, "{name}: the walk travels");
        assert!(
            rig.forward.dot(DVec3::Z) > 0.99,
            "{name}: {:?}",
            rig.forward
        );
        // The travel is removed: the root stays above the origin.
        for p in &rig.poses {
            assert!(p[0].x.abs() < 1e-6 && p[0].z.abs() < 1e-6, "{name}");
        }
        let body = rig.body();
        body.validate_names(&rig.names()).unwrap();
        let names: Vec<&str> = body.parts.iter().map(|p| p.name()).collect();
        for want in ["torso", "head", "pelvis", "shoulders"] {
            assert!(names.contains(&want), "{name}: no {want} in {names:?}");
        }
        // Every limb of both sides is there.
        for role in [
            Role::Thigh,
            Role::Shin,
            Role::Foot,
            Role::UpperArm,
            Role::Forearm,
            Role::Hand,
        ] {
            for side in [Side::Left, Side::Right] {
                let j = rig
                    .joints
                    .iter()
                    .position(|j| j.role == role && j.side == side && !j.end_site)
                    .unwrap_or_else(|| panic!("{name}: no {role:?} {side:?}"));
                let jn = &rig.joints[j].name;
                assert!(
                    body.parts
                        .iter()
                        .any(|p| p.joint_names().first() == Some(&jn.as_str())),
                    "{name}: no bone from {jn}"
                );
            }
        }
        // Zero-length bones add nothing (CMU's Hips → LHipJoint).
        for p in &body.parts {
            if let export::body::PartSpec::Capsule { from, to, .. } = p {
                let (a, b) = (
                    rig.names().iter().position(|n| n == from).unwrap(),
                    rig.names().iter().position(|n| n == to).unwrap(),
                );
                assert!(
                    (rig.poses[0][a] - rig.poses[0][b]).length() > 1.0,
                    "{name}: zero-length part {}",
                    p.name()
                );
            }
        }
        if name == "motionbuilder" {
            let s = rig
                .joints
                .iter()
                .find(|j| j.name == "LeftShoulder")
                .unwrap();
            assert_eq!(
                s.role,
                Role::UpperArm,
                "with a LeftCollar, LeftShoulder is the upper arm"
            );
        }
        if name == "mixamo" {
            assert!(rig.joints[0].name.starts_with("mixamorig:"));
            assert_eq!(rig.joints[0].role, Role::Pelvis);
        }
    }
}

#[test]
fn units_are_detected_from_height_or_given() {
    let cm = Rig::from_bvh(&parse("cm", &rigs::mixamo(1.0).text), None, false).unwrap();
    for (per_mm, fps, units) in [
        (0.001, 24.0, Units::M),
        (1.0 / 25.4, 24.0, Units::Inch),
        (1.0, 60.0, Units::Mm),
        (0.1, 120.0, Units::Cm),
    ] {
        let w = rigs::mixamo_in(1.0, per_mm, fps);
        let rig = Rig::from_bvh(&parse("u", &w.text), None, false).unwrap();
        assert_eq!(rig.units, units);
        // The height is measured over the motion: within the values' rounding
        // in each unit (0.2 %).
        assert!(
            (rig.height_mm - cm.height_mm).abs() < 0.002 * cm.height_mm,
            "{units:?}: {} mm, in cm {} mm",
            rig.height_mm,
            cm.height_mm
        );
        assert!((rig.frame_time - 1.0 / fps).abs() < 1e-6);
    }
    // An override wins over the detection.
    let rig = Rig::from_bvh(
        &parse("cm", &rigs::mixamo(1.0).text),
        Some(Units::Mm),
        false,
    )
    .unwrap();
    assert_eq!(rig.units, Units::Mm);
    assert!(!rig.units_detected);
    assert!((rig.height_mm - cm.height_mm / 10.0).abs() < 1.0);
}

#[test]
fn gait_cycle_comes_from_foot_contacts() {
    for (name, walk, _) in all_rigs() {
        let rig = Rig::from_bvh(&parse(name, &walk.text), None, false).unwrap();
        let (start, period) = rig.cycle().unwrap_or_else(|| panic!("{name}: no cycle"));
        eprintln!(
            "{name}: cycle from frame {start}, {period} frames (true {})",
            walk.period_frames
        );
        assert!(
            (period - walk.period_frames).abs() <= 0.03 * walk.period_frames + 1.0,
            "{name}: period {period}, true {}",
            walk.period_frames
        );
        assert!(
            (start as f64) < walk.period_frames + 1.0,
            "{name}: start {start}"
        );
    }
}

/// The body's pixel box (columns, rows) over a set of frames.
fn pixel_box(imgs: &[DepthImage]) -> (u32, u32, u32, u32) {
    let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0, 0);
    for img in imgs {
        for j in 0..img.height {
            for i in 0..img.width {
                if img.get(i, j) > 0 {
                    x0 = x0.min(i);
                    x1 = x1.max(i);
                    y0 = y0.min(j);
                    y1 = y1.max(j);
                }
            }
        }
    }
    (x0, y0, x1, y1)
}

#[test]
fn every_view_frames_the_whole_clip() {
    let size = 96;
    for (name, walk, _) in all_rigs() {
        let rig = Rig::from_bvh(&parse(name, &walk.text), None, false).unwrap();
        let body = rig.body();
        let n = rig.poses.len();
        let frames: Vec<usize> = (0..8).map(|k| k * (n - 1) / 7).collect();
        for view in ["side", "front", "back", "three-quarter", "azimuth=130"] {
            let v = View::parse(view).unwrap();
            let scene = Scene::frame_axes(
                &body,
                Some(rig.names()),
                &[rig.poses.as_slice()],
                size,
                v.axes(rig.up, rig.forward),
            )
            .unwrap();
            let imgs: Vec<DepthImage> = frames
                .iter()
                .map(|&f| render_pose(&scene, &rig.poses[f]))
                .collect();
            for (img, f) in imgs.iter().zip(&frames) {
                assert!(
                    img.coverage() > 200,
                    "{name} {view} frame {f}: empty ({} px; scene {:?})",
                    img.coverage(),
                    scene.camera
                );
                let (x0, y0, x1, y1) = pixel_box(std::slice::from_ref(img));
                assert!(
                    x0 > 0 && y0 > 0 && x1 < size - 1 && y1 < size - 1,
                    "{name} {view} frame {f}: the body touches the border ({x0},{y0})–({x1},{y1})"
                );
            }
            let (_, y0, _, y1) = pixel_box(&imgs);
            let fill = (y1 - y0 + 1) as f64 / size as f64;
            eprintln!(
                "{name} {view}: subject fills {:.1} % of the height",
                fill * 100.0
            );
            assert!(
                (0.70..=0.95).contains(&fill),
                "{name} {view}: fills {fill:.3} of the height"
            );
            // Centred: equal margins above and below within two pixels.
            assert!(
                (y0 as i64 - (size - 1 - y1) as i64).abs() <= 2,
                "{name} {view}: rows {y0}..{y1}"
            );
        }
        // The side view sees the figure side-on: its left-right extent (hip to hip)
        // is along the view axis, so the hips nearly coincide in the image.
        let scene = Scene::frame_axes(
            &body,
            Some(rig.names()),
            &[rig.poses.as_slice()],
            size,
            View::Side.axes(rig.up, rig.forward),
        )
        .unwrap();
        let j = |role, side| {
            rig.joints
                .iter()
                .position(|j| j.role == role && j.side == side)
                .unwrap()
        };
        let (l, r) = (j(Role::Thigh, Side::Left), j(Role::Thigh, Side::Right));
        let (il, _) = scene.project(rig.poses[0][l]);
        let (ir, _) = scene.project(rig.poses[0][r]);
        assert!(
            (il - ir).abs() < 1.0,
            "{name}: hips {il} vs {ir} px apart in the side view"
        );
        assert!(
            scene.depth_of(rig.poses[0][l]) > scene.depth_of(rig.poses[0][r]),
            "{name}: the camera stands on the figure's right"
        );
    }
}

#[test]
fn bad_artist_files_are_clear_errors() {
    let w = rigs::mixamo(1.0);
    // No frames.
    let head = &w.text[..w.text.find("Frames:").unwrap()];
    let empty = format!("{head}Frames: 0\nFrame Time: 0.033333\n");
    let e = Rig::from_bvh(&parse("empty", &empty), None, false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("empty.bvh") && e.contains("no frames"), "{e}");
    // No root position channels.
    let text = w
        .text
        .replacen(
            "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation",
            "CHANNELS 3 Zrotation Xrotation Yrotation",
            1,
        )
        .lines()
        .enumerate()
        .map(|(i, l)| {
            // Drop the root's three position values from every frame line.
            if i > w
                .text
                .lines()
                .position(|l| l.starts_with("Frame Time"))
                .unwrap()
            {
                l.split(' ').skip(3).collect::<Vec<_>>().join(" ")
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    let e = Rig::from_bvh(&parse("nopos", &text), None, false)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("nopos.bvh:2:") && e.contains("no position channels"),
        "{e}"
    );
    // Two roots.
    let hier = &w.text[..w.text.find("MOTION").unwrap()];
    let two = format!("{hier}{}", &w.text[w.text.find("ROOT").unwrap()..]);
    let e = Bvh::parse(&two, Path::new("two.bvh"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("two.bvh:") && e.contains("several roots"), "{e}");
    // Duplicate joint names.
    let dup = w
        .text
        .replacen("JOINT mixamorig:RightUpLeg", "JOINT mixamorig:LeftUpLeg", 1);
    let e = Rig::from_bvh(&parse("dup", &dup), None, false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("dup.bvh:") && e.contains("used twice"), "{e}");
}

#[test]
fn blender_and_builtin_agree_on_foreign_rigs() {
    if !have_blender() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    for (name, walk, _) in all_rigs() {
        let path = dir.path().join(format!("{name}.bvh"));
        std::fs::write(&path, &walk.text).unwrap();
        let rig = Rig::from_bvh(&Bvh::read(&path).unwrap(), None, false).unwrap();
        let body = rig.body();
        let n = rig.poses.len();
        let frames = [n / 5, n / 2];
        let scene = Scene::frame_axes(
            &body,
            Some(rig.names()),
            &[rig.poses.as_slice()],
            96,
            View::ThreeQuarter.axes(rig.up, rig.forward),
        )
        .unwrap();
        let out = dir.path().join(format!("{name}_blender"));
        let mut events = Vec::new();
        let job = Job {
            scene: &scene,
            bvh: &path,
            frames: &frames,
            out_dir: &out,
            zero_root: false,
            check: BTreeMap::new(),
            check_tolerance: 0.5,
            threads: 2,
            rig: Some(RigJob::from_rig(&rig, &frames)),
        };
        blender::render(&job, |e| events.push(e.clone())).unwrap();
        let err = events
            .iter()
            .find_map(|e| match e {
                blender::Event::Check { max_error, .. } => Some(*max_error),
                _ => None,
            })
            .unwrap();
        eprintln!("{name}: Blender's import vs our joints: max {err:.4} mm");
        assert!(err <= 0.5, "{name}: {err} mm");
        for &f in &frames {
            let ours = render_pose(&scene, &rig.poses[f]);
            let theirs = DepthImage::read_png(&out.join(format!("frame_{f:04}.png"))).unwrap();
            let iou = silhouette_iou(&ours, &theirs);
            let med = median_depth_difference(&ours, &theirs).unwrap();
            eprintln!(
                "{name} frame {f}: IoU {iou:.4}, median depth difference {:.3} %",
                med * 100.0
            );
            assert!(ours.coverage() > 300, "{name} frame {f}");
            assert!(iou >= 0.95, "{name} frame {f}: IoU {iou:.4}");
            assert!(med <= 0.02, "{name} frame {f}: {med}");
        }
    }
}

fn blender_python() -> Option<PathBuf> {
    if !have_blender() {
        return None;
    }
    blender::find_python().ok()
}

/// Blender's own BVH importer (`import_anim.bvh`, through
/// `blender_scripts/import_check.py`) puts every bone head where our reader's
/// forward kinematics puts the joint, for every rig, in every channel order.
#[test]
fn blender_importer_agrees_with_our_joints() {
    let Some(python) = blender_python() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../blender_scripts/import_check.py");
    for (name, walk, units) in all_rigs() {
        let path = dir.path().join(format!("{name}.bvh"));
        std::fs::write(&path, &walk.text).unwrap();
        let bvh = Bvh::read(&path).unwrap();
        let n = bvh.frames.len();
        let frames = [0, n / 3, n - 1];
        let out = dir.path().join(format!("{name}.json"));
        let res = Command::new(&python)
            .arg(&script)
            .arg("--bvh")
            .arg(&path)
            .arg("--frames")
            .arg(frames.map(|f| f.to_string()).join(","))
            .arg("--bvh-scale")
            .arg(format!("{}", units.mm() / 1000.0))
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            res.status.success(),
            "{}",
            String::from_utf8_lossy(&res.stderr)
        );
        let v: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        let mut worst = 0.0f64;
        let mut count = 0;
        for f in frames {
            let ours = bvh.positions(f);
            let theirs = &v["bvh"]["frames"][f.to_string()];
            for (j, joint) in bvh.joints.iter().enumerate() {
                if joint.end_site {
                    continue;
                }
                let b = theirs[&joint.name]
                    .as_array()
                    .unwrap_or_else(|| panic!("{name}: Blender has no bone {}", joint.name));
                let b: Vec<f64> = b.iter().map(|x| x.as_f64().unwrap()).collect();
                // Blender (x, y, z) metres, Z up = ours (x, −z, y) · mm/1000.
                let theirs_mm = DVec3::new(b[0], b[2], -b[1]) * 1000.0;
                let d = (theirs_mm - ours[j] * units.mm()).length();
                worst = worst.max(d);
                count += 1;
            }
        }
        eprintln!("{name}: {count} bone heads, Blender's importer vs ours: max {worst:.4} mm");
        assert!(worst < 0.5, "{name}: {worst} mm");
    }
}

/// `docs/examples/walk_mixamo.bvh` (the README's example) is this generator's
/// Mixamo walk; `NEFT_WRITE_EXAMPLES=1` rewrites it.
#[test]
fn example_walk_in_docs_is_the_generated_one() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/examples/walk_mixamo.bvh");
    let text = rigs::mixamo(2.2).text;
    if std::env::var("NEFT_WRITE_EXAMPLES").as_deref() == Ok("1") {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, &text).unwrap();
    }
    let on_disk = std::fs::read_to_string(&path).unwrap();
    assert_eq!(
        on_disk,
        text,
        "{} is stale: rerun with NEFT_WRITE_EXAMPLES=1",
        path.display()
    );
    let rig = Rig::from_bvh(&Bvh::read(&path).unwrap(), None, false).unwrap();
    assert_eq!(rig.units, Units::Cm);
}

/// Blender's own BVH importer and our reader agree on every real file of the
/// corpus (`tests/fixtures/rigs/`): every bone head within 1 % of the figure's
/// height of our joint, at the first, a middle and the last frame.
#[test]
fn blender_importer_agrees_on_the_real_corpus() {
    let Some(python) = blender_python() else {
        return;
    };
    let corpus = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/rigs");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&corpus)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "bvh"))
        .collect();
    files.sort();
    assert!(files.len() >= 20, "{} corpus files", files.len());
    let dir = tempfile::tempdir().unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../blender_scripts/import_check.py");
    let mut failures = Vec::new();
    for path in &files {
        let bvh = Bvh::read(path).unwrap();
        let rig = Rig::from_bvh(&bvh, None, true).unwrap();
        let n = bvh.frames.len();
        let frames = [0, n / 2, n - 1];
        let out = dir.path().join("blender.json");
        // Scale 1: Blender's metres are the file's units.
        let res = Command::new(&python)
            .arg(&script)
            .arg("--bvh")
            .arg(path)
            .arg("--frames")
            .arg(frames.map(|f| f.to_string()).join(","))
            .arg("--bvh-scale")
            .arg("1")
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            res.status.success(),
            "{}: {}",
            path.display(),
            String::from_utf8_lossy(&res.stderr)
        );
        let v: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        let mut worst = 0.0f64;
        for f in frames {
            let ours = bvh.positions(f);
            let theirs = &v["bvh"]["frames"][f.to_string()];
            for (j, joint) in bvh.joints.iter().enumerate() {
                if joint.end_site {
                    continue;
                }
                let Some(b) = theirs[&joint.name].as_array() else {
                    failures.push(format!(
                        "{}: Blender has no bone {}",
                        path.display(),
                        joint.name
                    ));
                    continue;
                };
                let b: Vec<f64> = b.iter().map(|x| x.as_f64().unwrap()).collect();
                // Blender (x, y, z), Z up = ours (x, −z, y).
                let d = (DVec3::new(b[0], b[2], -b[1]) - ours[j]).length();
                worst = worst.max(d);
            }
        }
        let rel = worst / rig.height_units;
        eprintln!(
            "{}: Blender's importer vs ours: max {worst:.4} units = {rel:.5} of the figure's height",
            path.file_name().unwrap().to_string_lossy()
        );
        if rel > 0.01 {
            failures.push(format!("{}: {rel:.4} of the height", path.display()));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// A rig whose names say nothing (every joint renamed `j0`, `j1` …) still gets a
/// torso and a head from its shape, and its gait cycle: the real Bandai Namco walk.
#[test]
fn unknown_names_get_roles_from_the_topology() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/fixtures/rigs/bandai1_walk_normal.bvh");
    let text = std::fs::read_to_string(&path).unwrap();
    let mut k = 0;
    let renamed: String = text
        .lines()
        .map(|l| {
            let t = l.trim_start();
            if t.starts_with("ROOT ") || t.starts_with("JOINT ") {
                let kw = t.split(' ').next().unwrap();
                k += 1;
                format!("{}{kw} j{k}", &l[..l.len() - t.len()])
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    let named = Rig::from_bvh(&Bvh::read(&path).unwrap(), None, false).unwrap();
    let rig = Rig::from_bvh(&parse("anon", &renamed), None, false).unwrap();
    let parts: Vec<String> = rig
        .body()
        .parts
        .iter()
        .map(|p| p.name().to_string())
        .collect();
    assert!(
        parts.iter().any(|p| p == "torso") && parts.iter().any(|p| p == "head"),
        "{parts:?}"
    );
    assert_eq!(rig.joints[rig.body_root].name, "j2");
    assert_eq!(rig.up, DVec3::Y);
    let (p, q) = (rig.cycle().unwrap().1, named.cycle().unwrap().1);
    assert!((p - q).abs() <= 1.0, "{p} vs {q}");
}
