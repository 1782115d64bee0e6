//! Joint rotations from joint positions on the fixed H3.6M skeleton.
//!
//! Predictions are joint positions (32 joints, mm). For each joint with a child we
//! solve its world rotation `G[j]` from two directions: a *primary* one matched
//! exactly (the bone to its child: `G[j] · offset[child] ∥ p[child] − q[j]`, `q[j]`
//! being where the solved skeleton has put joint `j`) and a
//! *secondary* one that fixes the twist about that bone:
//! - hips: primary the left–right hip line (`RightUpLeg → LeftUpLeg`, local +x),
//!   secondary up (local +y) towards `Spine` when it sits at the skeleton's 0.1 mm
//!   offset (positions from FK, or copied as the protocol does), else towards `Spine1`;
//! - chest (`Spine1`): primary the neck, secondary the shoulder line
//!   (`RightArm → LeftArm`); `Spine` takes the mean of the hip and shoulder lines;
//! - thigh and upper arm: the limb plane — the normal of the knee / elbow plane is
//!   the bone's local +x; shin and forearm take the same axis, so a bent knee or
//!   elbow rotates about a single axis. When the limb is nearly straight the plane
//!   is undefined, so the parent's +x is blended in (weight 0.05 against the sine
//!   of the bend): the twist then follows the body instead of flipping;
//! - hands: the thumb; feet, toes, neck, head, shoulders, thumbs: no twist
//!   relative to the parent (the parent's axis is the secondary direction).
//!
//! Aiming from `q[j]` rather than `p[j]` means a bone-length mismatch moves the
//! joints below only along the bone instead of pushing the chain sideways.
//!
//! Joints whose child coincides with them (`LeftWristEnd → LeftWristSite`) and
//! leaves keep their parent's frame. If a primary direction degenerates (two joints
//! at the same place) the joint keeps its parent's frame; if only the secondary
//! does, the joint takes the smallest rotation from its parent's frame that aligns
//! the bone.
//!
//! Error left: the skeleton's bone lengths are fixed, so positions whose bone
//! lengths differ from the skeleton (any model's prediction) cannot be reproduced
//! exactly: the miss at a joint is at most the length mismatches summed down its
//! chain from the hips (tested on real data with jittered positions). Positions
//! from the skeleton's own FK are reproduced to rounding (tested below and on real
//! data).

use crate::skeletal::{SkeletalFrame, SkeletalMotion};
use glam::{DMat3, DQuat, DVec3};
use motion::fk::Pose;
use motion::skeleton::{children, JOINT_NAMES, NUM_JOINTS, OFFSETS_MM, PARENTS};

/// Joint positions that cannot be turned into rotations.
#[derive(Debug, thiserror::Error)]
pub enum IkError {
    #[error("{source_name}: frame {frame}: joint {joint} ({name}): coordinate {axis} is {value} (positions must be finite)")]
    NotFinite {
        source_name: String,
        frame: usize,
        joint: usize,
        name: &'static str,
        axis: char,
        value: f64,
    },
    #[error("{source_name}: no frames")]
    Empty { source_name: String },
}

fn unit(v: DVec3) -> DVec3 {
    let l = v.length();
    if l > 1e-12 {
        v / l
    } else {
        DVec3::ZERO
    }
}

/// The world rotation mapping local `a` exactly onto the direction of `b` and local
/// `s` into the half-plane of `t` (both perpendicular to the bone).
fn two_axis(a: DVec3, b: DVec3, s: DVec3, t: DVec3, parent: DMat3) -> DMat3 {
    let bl = b.length();
    if bl < 1e-9 {
        return parent;
    }
    let bh = b / bl;
    let ah = unit(a);
    let t_perp = t - bh * t.dot(bh);
    if t_perp.length() < 1e-9 * t.length().max(1.0) || t_perp.length() < 1e-12 {
        // No twist reference: the smallest rotation from the parent's frame.
        let from = parent * ah;
        return DMat3::from_quat(DQuat::from_rotation_arc(from, bh)) * parent;
    }
    let th = t_perp.normalize();
    let sh = (s - ah * s.dot(ah)).normalize();
    let local = DMat3::from_cols(ah, sh, ah.cross(sh));
    let world = DMat3::from_cols(bh, th, bh.cross(th));
    world * local.transpose()
}

fn offset_dir(child: usize) -> DVec3 {
    unit(DVec3::from(OFFSETS_MM[child]))
}

/// Solve one frame. `frame` and `source_name` only name the input in errors.
pub fn solve_frame(pose: &Pose, source_name: &str, frame: usize) -> Result<SkeletalFrame, IkError> {
    for (j, p) in pose.iter().enumerate() {
        for (k, axis) in ['x', 'y', 'z'].into_iter().enumerate() {
            if !p[k].is_finite() {
                return Err(IkError::NotFinite {
                    source_name: source_name.into(),
                    frame,
                    joint: j,
                    name: JOINT_NAMES[j],
                    axis,
                    value: p[k],
                });
            }
        }
    }
    let p = pose;
    let d = |a: usize, b: usize| p[b] - p[a];
    let mut g = [DMat3::IDENTITY; NUM_JOINTS];
    // Where the solved skeleton puts each joint: bones aim from there at the target,
    // so a length mismatch does not push the rest of the chain sideways.
    let mut q = [DVec3::ZERO; NUM_JOINTS];
    q[0] = p[0] + DVec3::from(OFFSETS_MM[0]);
    let (x, y, z) = (DVec3::X, DVec3::Y, DVec3::Z);
    // A limb plane normal (sine of the bend) with the parent's axis blended in.
    let plane =
        |upper: DVec3, lower: DVec3, reference: DVec3| upper.cross(lower) + reference * 0.05;
    // The hips' twist: towards `Spine` when it sits where the skeleton says (its
    // 0.1 mm offset: positions from FK, or copied as the protocol does), else
    // towards `Spine1`.
    let spine_len = DVec3::from(OFFSETS_MM[11]).length();
    let hips_up = if (d(0, 11).length() - spine_len).abs() < 0.1 * spine_len {
        d(0, 11)
    } else {
        d(0, 12)
    };
    for j in 0..NUM_JOINTS {
        let parent = PARENTS[j].map(|k| g[k]).unwrap_or(DMat3::IDENTITY);
        let aim = |c: usize| p[c] - q[j];
        g[j] = match j {
            0 => two_axis(x, d(1, 6), y, hips_up, parent),
            1 | 6 => {
                let (k, a) = (j + 1, j + 2);
                let t = plane(unit(d(j, k)), unit(d(k, a)), g[0] * x);
                two_axis(offset_dir(k), aim(k), x, t, parent)
            }
            // Shin and forearm: the knee / elbow axis of the bone above.
            2 | 7 | 18 | 26 => two_axis(offset_dir(j + 1), aim(j + 1), x, parent * x, parent),
            3 | 4 | 8 | 9 => two_axis(offset_dir(j + 1), aim(j + 1), x, parent * x, parent),
            11 => two_axis(y, aim(12), x, unit(d(1, 6)) + unit(d(25, 17)), parent),
            12 => two_axis(y, aim(13), x, d(25, 17), parent),
            13 | 14 => two_axis(y, aim(j + 1), x, parent * x, parent),
            16 | 24 => two_axis(y, aim(j + 1), z, g[12] * z, parent),
            17 | 25 => {
                // Elbow plane normal, oriented so that a flexed elbow gives the body's +x.
                let t = plane(unit(d(j + 1, j + 2)), unit(d(j, j + 1)), g[12] * x);
                two_axis(offset_dir(j + 1), aim(j + 1), x, t, parent)
            }
            // Hand: towards the wrist end, twist from the thumb.
            19 => two_axis(
                offset_dir(22),
                aim(22),
                z,
                unit(d(20, 21)) + parent * z * 0.05,
                parent,
            ),
            27 => two_axis(
                offset_dir(30),
                aim(30),
                z,
                unit(d(28, 29)) + parent * z * 0.05,
                parent,
            ),
            20 | 28 => two_axis(offset_dir(j + 1), aim(j + 1), y, parent * y, parent),
            _ => parent,
        };
        for c in children(j) {
            q[c] = q[j] + g[j] * DVec3::from(OFFSETS_MM[c]);
        }
    }
    let mut rotations = [DQuat::IDENTITY; NUM_JOINTS];
    rotations[0] = DQuat::from_mat3(&g[0]).normalize();
    for j in 1..NUM_JOINTS {
        let q = PARENTS[j].expect("non-root joint");
        rotations[j] = DQuat::from_mat3(&(g[q].transpose() * g[j])).normalize();
    }
    Ok(SkeletalFrame {
        root_translation: p[0] - DVec3::from(OFFSETS_MM[0]),
        rotations,
    })
}

/// Solve every frame of a sequence of joint positions.
pub fn solve(
    poses: &[Pose],
    frame_time: f64,
    source_name: &str,
) -> Result<SkeletalMotion, IkError> {
    if poses.is_empty() {
        return Err(IkError::Empty {
            source_name: source_name.into(),
        });
    }
    let frames = poses
        .iter()
        .enumerate()
        .map(|(i, p)| solve_frame(p, source_name, i))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(SkeletalMotion { frame_time, frames })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::skeletal::from_motion;
    use motion::skeleton::COLUMNS;
    use motion::Motion;

    fn random_motion(n: usize, scale: f64) -> Motion {
        let mut frames = Vec::new();
        for t in 0..n {
            let mut f = [0.0; COLUMNS];
            for (c, v) in f.iter_mut().enumerate() {
                *v = ((c * 11 + t * 7) as f64 * 0.913).sin() * if c < 3 { 30.0 } else { scale };
            }
            frames.push(f);
        }
        frames[0][..6].fill(0.0);
        Motion { frames }
    }

    #[test]
    fn positions_from_fk_are_reproduced() {
        for keep_root in [false, true] {
            let gt = from_motion(&random_motion(40, 1.2), 1, keep_root);
            let poses = gt.positions();
            let solved = solve(&poses, gt.frame_time, "test").unwrap();
            for (a, b) in solved.positions().iter().zip(&poses) {
                for j in 0..NUM_JOINTS {
                    assert!(
                        (a[j] - b[j]).length() < 1e-6,
                        "joint {j}: {:?} vs {:?}",
                        a[j],
                        b[j]
                    );
                }
            }
        }
    }

    #[test]
    fn knee_rotates_about_one_axis() {
        let gt = from_motion(&random_motion(20, 0.6), 1, false);
        let solved = solve(&gt.positions(), gt.frame_time, "test").unwrap();
        for f in &solved.frames {
            for knee in [2, 7, 18, 26] {
                let (axis, angle) = f.rotations[knee].to_axis_angle();
                // Well bent, the plane dominates the blended reference (≤ 6° off).
                let bend = angle.min(std::f64::consts::TAU - angle);
                if bend > 0.5 {
                    assert!(axis.x.abs() > 0.99, "joint {knee}: axis {axis:?}");
                }
            }
        }
    }

    #[test]
    fn stretched_bones_keep_their_directions() {
        let gt = from_motion(&random_motion(5, 0.8), 1, false);
        let mut poses = gt.positions();
        // Lengthen every bone by 5 %.
        for pose in poses.iter_mut() {
            let orig = *pose;
            for j in 1..NUM_JOINTS {
                let p = PARENTS[j].unwrap();
                pose[j] = pose[p] + (orig[j] - orig[p]) * 1.05;
            }
        }
        let solved = solve(&poses, 0.04, "test").unwrap();
        for (a, b) in solved.positions().iter().zip(&poses) {
            for c in [2, 3, 4, 13, 14, 18, 19, 26, 27] {
                let j = PARENTS[c].unwrap();
                // The bone has the skeleton's length and points at the target, so the
                // miss lies along the bone.
                let bone = a[c] - a[j];
                assert!((bone.length() - DVec3::from(OFFSETS_MM[c]).length()).abs() < 1e-6);
                let to_target = b[c] - a[j];
                assert!(
                    bone.normalize().dot(to_target.normalize()) > 1.0 - 1e-9,
                    "joint {c}"
                );
            }
        }
    }

    #[test]
    fn non_finite_positions_are_refused_with_joint_and_frame() {
        let gt = from_motion(&random_motion(3, 0.5), 1, false);
        let mut poses = gt.positions();
        poses[2][14].y = f64::NAN;
        let e = solve(&poses, 0.04, "pred").unwrap_err().to_string();
        assert!(
            e.contains("frame 2") && e.contains("Head") && e.contains("NaN"),
            "{e}"
        );
    }

    #[test]
    fn degenerate_positions_do_not_produce_nan() {
        let poses = vec![[DVec3::ZERO; NUM_JOINTS]];
        let s = solve(&poses, 0.04, "zeros").unwrap();
        assert!(s.frames[0].rotations.iter().all(|q| q.is_finite()));
    }
}
