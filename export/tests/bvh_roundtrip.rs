//! BVH export on real data: ground truth round trip through the file's own FK,
//! predictions (positions → rotations) through the file, and bad input.

use export::bvh::{Bvh, BvhError};
use export::check::compare;
use export::sequence::{export_ground_truth, export_prediction, Format};
use export::skeletal::from_motion;
use glam::DVec3;
use motion::fk::{positions, FkOptions, Pose};
use motion::skeleton::{NUM_JOINTS, OFFSETS_MM, PARENTS};
use std::path::Path;

/// The largest distance (file units) between the `bvh_anim` crate's reading of
/// `path` and ours, over every joint and End Site of every frame.
fn bvh_anim_disagreement(path: &Path) -> f64 {
    let theirs = testkit::bvh::bvh_anim_positions(path).unwrap();
    let bvh = Bvh::read(path).unwrap();
    assert!((theirs.frame_time - bvh.frame_time).abs() < 1e-6);
    let ours: Vec<Vec<(String, DVec3)>> = (0..bvh.frames.len())
        .map(|f| {
            bvh.joints
                .iter()
                .map(|j| j.name.clone())
                .zip(bvh.positions(f))
                .collect()
        })
        .collect();
    let d = testkit::bvh::max_difference(&theirs, &ours).unwrap();
    eprintln!(
        "bvh_anim vs ours, {}: at most {d:.2e} (file units)",
        path.display()
    );
    d
}

fn s5_walking() -> Option<motion::Motion> {
    let dir = testkit::h36m_dir()?;
    Some(motion::format::read_motion(&dir.join("S5/walking_1.txt")).unwrap())
}

#[test]
fn bvh_ground_truth_round_trip_on_real_data() {
    let Some(m) = s5_walking() else { return };
    let dir = tempfile::tempdir().unwrap();
    for (every, keep_root) in [(2, false), (2, true), (1, true)] {
        let stem = dir.path().join(format!("gt_{every}_{keep_root}"));
        let (_, files) = export_ground_truth(&m, every, keep_root, &stem, &[Format::Bvh]).unwrap();
        let bvh = Bvh::read(&files[0]).unwrap();
        assert!((bvh.frame_time - every as f64 * 0.02).abs() < 1e-9);
        let ours = bvh.h36m_positions().unwrap();
        let fk = positions(&m, FkOptions { every, keep_root });
        assert_eq!(ours.len(), fk.len());
        let c = compare(&ours, &fk);
        eprintln!(
            "GT BVH vs FK (every {every}, keep_root {keep_root}, {} frames): mean {:.2e} mm, max {:.2e} mm",
            fk.len(),
            c.mean,
            c.max
        );
        assert!(c.mean <= 0.01, "mean {} mm", c.mean);
        assert!(c.max <= 0.05, "max {} mm", c.max);
        let d = bvh_anim_disagreement(&files[0]);
        assert!(d < 0.05, "bvh_anim and our reader differ by {d} mm");
    }
}

#[test]
fn bvh_prediction_from_fk_positions_on_real_data() {
    let Some(m) = s5_walking() else { return };
    let dir = tempfile::tempdir().unwrap();
    for keep_root in [false, true] {
        let poses = positions(
            &m,
            FkOptions {
                every: 2,
                keep_root,
            },
        );
        let stem = dir.path().join(format!("pred_{keep_root}"));
        let (solved, files) = export_prediction(&poses, 0.04, &stem, &[Format::Bvh]).unwrap();
        let back = Bvh::read(&files[0]).unwrap().h36m_positions().unwrap();
        let c = compare(&back, &poses);
        eprintln!(
            "prediction BVH vs FK positions (keep_root {keep_root}): mean {:.2e} mm, max {:.2e} mm (IK alone: mean {:.2e})",
            c.mean, c.max, solved.fit.mean
        );
        assert!(c.mean < 1.0 && c.max < 1.0, "mean {} max {}", c.mean, c.max);
        let d = bvh_anim_disagreement(&files[0]);
        assert!(d < 0.05, "bvh_anim and our reader differ by {d} mm");
    }
}

/// Positions whose bone lengths are not the skeleton's (as any model's are): the
/// miss at a joint is bounded by the length mismatches summed down its chain.
#[test]
fn bvh_prediction_error_is_bounded_by_bone_length_mismatch() {
    let Some(m) = s5_walking() else { return };
    let mut poses = positions(
        &m,
        FkOptions {
            every: 2,
            keep_root: false,
        },
    );
    poses.truncate(300);
    // Deterministic jitter of a few mm on every predicted joint.
    for (f, pose) in poses.iter_mut().enumerate() {
        for (j, p) in pose.iter_mut().enumerate().skip(1) {
            let s = (f * 31 + j * 17) as f64;
            *p += DVec3::new((s * 0.71).sin(), (s * 1.37).cos(), (s * 0.29).sin()) * 4.0;
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let (solved, files) =
        export_prediction(&poses, 0.04, &dir.path().join("p"), &[Format::Bvh]).unwrap();
    let back = Bvh::read(&files[0]).unwrap().h36m_positions().unwrap();
    let d = bvh_anim_disagreement(&files[0]);
    assert!(d < 0.05, "bvh_anim and our reader differ by {d} mm");
    for (a, b) in back.iter().zip(&poses) {
        // The hips are solved from the hip line, not by aiming from the root: the
        // chains below start from where the hips put joints 1, 6 and 11.
        let mut bound = [0.0f64; NUM_JOINTS];
        for c in [1, 6, 11] {
            bound[c] = (a[c] - b[c]).length();
        }
        for c in 1..NUM_JOINTS {
            let j = PARENTS[c].unwrap();
            if j == 0 {
                continue;
            }
            let mismatch = ((b[c] - b[j]).length() - DVec3::from(OFFSETS_MM[c]).length()).abs();
            bound[c] = bound[j] + mismatch + 1e-4;
            assert!((a[c] - b[c]).length() <= bound[c], "joint {c}");
        }
    }
    eprintln!(
        "prediction BVH vs jittered positions (±4 mm): mean {:.3} mm, max {:.3} mm",
        solved.fit.mean, solved.fit.max
    );
}

fn small_bvh() -> String {
    let m = motion::Motion {
        frames: (0..4)
            .map(|t| {
                let mut f = [0.0; 99];
                for (c, v) in f.iter_mut().enumerate().skip(6) {
                    *v = ((c + t) as f64 * 0.3).sin() * 0.5;
                }
                f
            })
            .collect(),
    };
    export::bvh::to_bvh_string(&from_motion(&m, 1, false))
}

fn parse(text: &str) -> Result<Bvh, BvhError> {
    Bvh::parse(text, Path::new("bad.bvh"))
}

#[test]
fn bvh_parser_reads_what_we_write() {
    let text = small_bvh();
    let b = parse(&text).unwrap();
    assert_eq!(b.frames.len(), 4);
    assert_eq!(b.num_channels(), export::bvh::h36m_channel_count());
    assert_eq!(b.joints.iter().filter(|j| j.end_site).count(), 7);
    b.h36m_joints().unwrap();
}

#[test]
fn bvh_truncated_file_names_line() {
    let text = small_bvh();
    // Cut in the middle of the last frame line.
    let cut = &text[..text.len() - 200];
    let e = parse(cut).unwrap_err().to_string();
    let last_line = cut.lines().count();
    assert!(e.contains(&format!("bad.bvh:{last_line}:")), "{e}");
    assert!(e.contains("expected 78 channel values"), "{e}");
    // Cut inside the hierarchy.
    let cut = &text[..text.find("LeftArm").unwrap()];
    let e = parse(cut).unwrap_err().to_string();
    assert!(e.contains("file ends early"), "{e}");
    // Whole frame lines missing.
    let lines: Vec<&str> = text.lines().collect();
    let short = lines[..lines.len() - 1].join("\n");
    let e = parse(&short).unwrap_err();
    assert!(
        matches!(
            e,
            BvhError::FrameCount {
                declared: 4,
                found: 3,
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn bvh_malformed_number_names_line_and_token() {
    let text = small_bvh();
    let bad = text.replacen(
        "OFFSET 0.000000 -442.894612",
        "OFFSET 0.000000 -44x2.894612",
        1,
    );
    let line = bad.lines().position(|l| l.contains("-44x2")).unwrap() + 1;
    let e = parse(&bad).unwrap_err().to_string();
    assert!(
        e.contains(&format!(":{line}:")) && e.contains("\"-44x2.894612\""),
        "{e}"
    );
    // In a frame.
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let n = lines.len();
    let mut vals: Vec<&str> = lines[n - 2].split(' ').collect();
    vals[10] = "1.2.3";
    lines[n - 2] = vals.join(" ");
    let e = parse(&lines.join("\n")).unwrap_err().to_string();
    assert!(
        e.contains(&format!("bad.bvh:{}:", n - 1)) && e.contains("\"1.2.3\""),
        "{e}"
    );
    assert!(e.contains("value 11"), "{e}");
    let e = parse(&text.replacen("Frame Time: 0.020000", "Frame Time: nan", 1)).unwrap_err();
    assert!(e.to_string().contains("Frame Time"), "{e}");
}

#[test]
fn bvh_channel_count_mismatch() {
    let text = small_bvh();
    let bad = text.replacen(
        "CHANNELS 3 Zrotation Xrotation Yrotation",
        "CHANNELS 2 Zrotation Xrotation",
        1,
    );
    let e = parse(&bad).unwrap_err().to_string();
    assert!(e.contains("expected 77 channel values, found 78"), "{e}");
    let bad = text.replacen(
        "CHANNELS 3 Zrotation Xrotation Yrotation",
        "CHANNELS 3 Zrotation Xrotation",
        1,
    );
    let e = parse(&bad).unwrap_err().to_string();
    assert!(
        e.contains("channel of joint \"RightUpLeg\"") && e.contains("\"JOINT\""),
        "{e}"
    );
}

#[test]
fn bvh_hierarchy_mismatch_is_reported() {
    let text = small_bvh();
    let renamed = text.replacen("JOINT LeftForeArm", "JOINT LeftElbow", 1);
    let line = renamed
        .lines()
        .position(|l| l.contains("LeftElbow"))
        .unwrap()
        + 1;
    let b = parse(&renamed).unwrap();
    let e = b.h36m_joints().unwrap_err().to_string();
    assert!(
        e.contains("\"LeftForeArm\"") && e.contains("missing"),
        "{e}"
    );
    assert!(
        e.contains(&format!(":{}:", line - 5)) || e.contains("bad.bvh:"),
        "{e}"
    );
    // A joint moved to another parent.
    let b = parse(&text).unwrap();
    let mut moved = b.clone();
    let i = moved.joints.iter().position(|j| j.name == "Head").unwrap();
    moved.joints[i].parent = Some(0);
    let e = moved.h36m_joints().unwrap_err().to_string();
    assert!(
        e.contains("\"Head\" has parent \"Hips\"") && e.contains("\"Neck\""),
        "{e}"
    );
}

#[test]
fn bvh_nan_prediction_writes_nothing() {
    let mut poses: Vec<Pose> = vec![[DVec3::ZERO; NUM_JOINTS]; 3];
    poses[1][8].z = f64::NAN;
    let dir = tempfile::tempdir().unwrap();
    let stem = dir.path().join("pred");
    let e = export_prediction(&poses, 0.04, &stem, &[Format::Bvh, Format::Glb]).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("frame 1") && msg.contains("LeftFoot") && msg.contains("NaN"),
        "{msg}"
    );
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        0,
        "no partial files"
    );
}
