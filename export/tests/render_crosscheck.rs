//! The built-in renderer against Blender on the same frames: silhouette IoU and
//! median depth difference. Needs Blender's `bpy`; skipped without it unless CI=true.

mod render_support;

use export::blender::{self, Job};
use export::body::BodySpec;
use export::bvh::{write_bvh, Bvh};
use export::render::{median_depth_difference, render_pose, silhouette_iou, DepthImage};
use export::scene::Scene;
use export::skeletal::from_motion;
use std::collections::BTreeMap;

fn have_blender() -> bool {
    if blender::available() {
        return true;
    }
    let ci = std::env::var("CI")
        .map(|v| v == "true" || v == "1")
        .unwrap_or(false);
    if ci {
        panic!(
            "CI=true but Blender's bpy is not available: {:#}",
            blender::find_python().unwrap_err()
        );
    }
    eprintln!("skipping: bpy not available");
    false
}

/// Render `frames` (25 Hz indices) of a 50 Hz `motion` with both engines and compare.
fn cross_check(motion: &motion::Motion, frames: &[usize], size: u32) {
    let dir = tempfile::tempdir().unwrap();
    let bvh_path = dir.path().join("clip.bvh");
    write_bvh(&bvh_path, &from_motion(motion, 2, false)).unwrap();
    let poses = Bvh::read(&bvh_path).unwrap().h36m_positions().unwrap();
    let scene = Scene::frame(&BodySpec::h36m_default(), &[&poses], size).unwrap();
    let out = dir.path().join("blender");
    let mut events = Vec::new();
    let job = Job {
        scene: &scene,
        bvh: &bvh_path,
        frames,
        out_dir: &out,
        zero_root: false,
        check: frames
            .iter()
            .map(|&f| (f, poses[f]))
            .collect::<BTreeMap<_, _>>(),
        check_tolerance: 0.5,
        threads: 2,
        rig: None,
    };
    blender::render(&job, |e| events.push(e.clone())).unwrap();
    assert!(events
        .iter()
        .any(|e| matches!(e, blender::Event::Done { .. })));
    for &f in frames {
        let ours = render_pose(&scene, &poses[f]);
        let theirs = DepthImage::read_png(&out.join(format!("frame_{f:04}.png"))).unwrap();
        let iou = silhouette_iou(&ours, &theirs);
        let med = median_depth_difference(&ours, &theirs).unwrap();
        eprintln!(
            "frame {f}: IoU {iou:.4}, median depth difference {:.4} % of the range",
            med * 100.0
        );
        assert!(
            ours.coverage() > 500,
            "frame {f}: the body covers too few pixels"
        );
        assert!(iou >= 0.95, "frame {f}: silhouette IoU {iou:.4} < 0.95");
        assert!(
            med <= 0.02,
            "frame {f}: median depth difference {med:.4} > 2 % of the range"
        );
    }
    // A rerun renders nothing new.
    let mut again = Vec::new();
    blender::render(&job, |e| again.push(e.clone())).unwrap();
    let n = frames.len();
    assert!(
        again.contains(&blender::Event::Start { total: n, todo: 0 }),
        "{again:?}"
    );
}

#[test]
fn builtin_matches_blender() {
    if have_blender() {
        cross_check(&render_support::swing_motion(60), &[0, 7, 18], 160);
    }
}

#[test]
fn builtin_matches_blender_on_real_walking() {
    let Some(data) = testkit::h36m_dir() else {
        return;
    };
    if have_blender() {
        let motion = motion::format::read_motion(&data.join("S5").join("walking_1.txt")).unwrap();
        cross_check(&motion, &[300, 333], 256);
    }
}

#[test]
fn blender_failure_is_reported() {
    if !have_blender() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let poses = from_motion(&render_support::swing_motion(4), 2, false).positions();
    let scene = Scene::frame(&BodySpec::h36m_default(), &[&poses], 32).unwrap();
    let bvh = dir.path().join("broken.bvh");
    std::fs::write(&bvh, "HIERARCHY\nROOT Hips\n{\n OFFSET 0 0\n").unwrap();
    let out = dir.path().join("out");
    let job = Job {
        scene: &scene,
        bvh: &bvh,
        frames: &[0],
        out_dir: &out,
        zero_root: false,
        check: BTreeMap::new(),
        check_tolerance: 1.0,
        threads: 1,
        rig: None,
    };
    let e = format!("{:#}", blender::render(&job, |_| {}).unwrap_err());
    assert!(e.contains("broken.bvh") && e.contains("Blender"), "{e}");
    assert!(!out.join("frame_0000.png").exists());
}
