//! A Human3.6M pose → VMC bones (OSC bytes) → joint positions on the receiving
//! side, within 1 mm, on real data.

use export::skeletal::from_motion;
use live::vmc::{self, BoneState, Bones, Transform};
use motion::fk::Pose;

fn worst(a: &Pose, b: &Pose) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x - *y).length())
        .fold(0.0, f64::max)
}

fn received(bytes: &[u8]) -> Pose {
    let d = vmc::decode(bytes).unwrap();
    assert!(d.refused.is_empty(), "{:?}", d.refused);
    let mut state = BoneState::default();
    state.merge(&d);
    state.world_frame().positions()
}

#[test]
fn h36m_poses_survive_the_vmc_encoding_within_a_millimetre() {
    let Some(dir) = testkit::h36m_dir() else {
        eprintln!("no Human3.6M data: skipped");
        return;
    };
    let m = motion::format::read_motion(&dir.join("S5/walking_1.txt")).unwrap();
    // The world trajectory kept: the hips travel metres and turn.
    let truth = from_motion(&m, 2, true);
    let poses = truth.positions();
    let mut max_direct = 0.0f64;
    let mut max_ik = 0.0f64;
    for (i, (frame, pose)) in truth.frames.iter().zip(&poses).enumerate() {
        // The sender's own rotations…
        let bytes = vmc::encode_frame(
            "root",
            &Transform::IDENTITY,
            &Bones::from_skeletal(frame),
            i as f64 * 0.04,
            None,
        );
        max_direct = max_direct.max(worst(&received(&bytes), pose));
        // …and rotations solved from the joint positions alone (the exporter's IK).
        let solved = export::ik::solve_frame(pose, "S5/walking_1", i).unwrap();
        let bytes = vmc::encode_frame(
            "root",
            &Transform::IDENTITY,
            &Bones::from_skeletal(&solved),
            i as f64 * 0.04,
            None,
        );
        max_ik = max_ik.max(worst(&received(&bytes), pose));
    }
    assert!(max_direct < 1.0, "worst joint {max_direct} mm");
    assert!(max_ik < 1.0, "worst joint {max_ik} mm through the IK");
    // The travel is real: a position error of 1 mm is small against it.
    let travel = (poses.last().unwrap()[0] - poses[0][0]).length();
    assert!(travel > 1000.0, "{travel}");
    eprintln!(
        "worst joint error: {max_direct:.4} mm (rotations), {max_ik:.4} mm (IK), over {} frames",
        poses.len()
    );
}

#[test]
fn the_root_message_moves_the_whole_body() {
    let Some(dir) = testkit::h36m_dir() else {
        return;
    };
    let m = motion::format::read_motion(&dir.join("S5/walking_1.txt")).unwrap();
    let truth = from_motion(&m, 2, true);
    let frame = truth.frames[100];
    let pose = frame.positions();
    // The same pose sent as a root transform over root-relative bones.
    let hips = Transform {
        rotation: frame.rotations[0],
        translation: frame.root_translation,
    };
    let mut rel = frame;
    rel.rotations[0] = glam::DQuat::IDENTITY;
    rel.root_translation = glam::DVec3::ZERO;
    let bytes = vmc::encode_frame("root", &hips, &Bones::from_skeletal(&rel), 4.0, None);
    assert!(worst(&received(&bytes), &pose) < 1.0);
}
