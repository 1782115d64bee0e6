//! Every kind of BVH `neft export` writes — ground truth in mm, cm and m, with the
//! skeleton's rest pose and with a T-pose rest, with and without the root
//! trajectory, and a model's prediction — read by the `bvh_anim` crate as well as
//! by our reader: both give the same joint positions.

use export::bvh::Bvh;
use glam::DVec3;
use std::path::Path;

mod support;
use support::neft_ok;

/// Our reader's positions and `bvh_anim`'s, compared: the largest distance in
/// the file's units.
fn disagreement(path: &Path) -> f64 {
    let bvh = Bvh::read(path).unwrap();
    let theirs = testkit::bvh::bvh_anim_positions(path).unwrap();
    assert!((theirs.frame_time - bvh.frame_time).abs() < 1e-6);
    let ours: Vec<Vec<(String, DVec3)>> = (0..bvh.frames.len())
        .map(|f| {
            let names = bvh.joints.iter().map(|j| j.name.clone());
            names.zip(bvh.positions(f)).collect()
        })
        .collect();
    testkit::bvh::max_difference(&theirs, &ours).unwrap()
}

#[test]
fn bvh_anim_reads_every_kind_of_export_as_we_do() {
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("runs");
    // Synthetic data and a small trained model, through the pipeline.
    support::train_small(&runs, "m");
    let data = runs.join("m/retime");
    let checkpoint = runs.join("m/train");
    let mut files = Vec::new();
    for (units, rest, keep_root) in [
        ("mm", "h36m", false),
        ("cm", "h36m", true),
        ("m", "tpose", true),
        ("mm", "tpose", false),
    ] {
        let out = tmp
            .path()
            .join(format!("export-{units}-{rest}-{keep_root}"));
        let mut args = vec![
            "export",
            "--data",
            data.to_str().unwrap(),
            "--sequence",
            "S5/walking_1",
            "--checkpoint",
            checkpoint.to_str().unwrap(),
            "--format",
            "bvh",
            "--units",
            units,
            "--rest",
            rest,
            "--out",
            out.to_str().unwrap(),
        ];
        if keep_root {
            args.push("--keep-root");
        }
        neft_ok(&args);
        for kind in ["gt", "pred"] {
            let per_mm = match units {
                "cm" => 0.1,
                "m" => 0.001,
                _ => 1.0,
            };
            files.push((out.join(format!("S5/walking_1/{kind}.bvh")), per_mm));
        }
    }
    for (f, per_mm) in &files {
        let d = disagreement(f) / per_mm;
        eprintln!(
            "{}: bvh_anim and ours differ by at most {d:.2e} mm",
            f.display()
        );
        // bvh_anim reads through f32: about 1e-4 mm on a 1.7 m figure in mm, more
        // in coarser units.
        assert!(d < 0.05, "{}: {d} mm", f.display());
    }
}
