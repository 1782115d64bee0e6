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

fn ci() -> bool {
    std::env::var("CI")
        .map(|v| v == "true" || v == "1")
        .unwrap_or(false)
}

#[test]
fn builtin_matches_blender() {
    if !blender::available() {
        if ci() {
            panic!(
                "CI=true but Blender's bpy is not available: {:#}",
                blender::find_python().unwrap_err()
            );
        }
        eprintln!("skipping: bpy not available");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let motion = render_support::swing_motion(60);
    let bvh_path = dir.path().join("clip.bvh");
    write_bvh(&bvh_path, &from_motion(&motion, 2, false)).unwrap();
    let poses = Bvh::read(&bvh_path).unwrap().h36m_positions().unwrap();
    let scene = Scene::frame(&BodySpec::h36m_default(), &[&poses], 160).unwrap();
    let frames = [0usize, 7, 18];
    let out = dir.path().join("blender");
    let mut events = Vec::new();
    let job = Job {
        scene: &scene,
        bvh: &bvh_path,
        frames: &frames,
        out_dir: &out,
        zero_root: false,
        check: BTreeMap::from([(0, poses[0]), (18, poses[18]), (29, poses[29])]),
        check_tolerance: 0.5,
        threads: 2,
    };
    blender::render(&job, |e| events.push(e.clone())).unwrap();
    assert!(events
        .iter()
        .any(|e| matches!(e, blender::Event::Done { .. })));
    for &f in &frames {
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
    assert!(
        again.contains(&blender::Event::Start { total: 3, todo: 0 }),
        "{again:?}"
    );
}
