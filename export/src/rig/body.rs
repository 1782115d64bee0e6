//! The depth body of a rig from its hierarchy: one capsule per bone, radii from
//! the Human3.6M body scaled by the figure's height (see [`super`]).

use super::{find, RigJoint, Role, Side};
use crate::body::{BodySpec, JointPoint, PartSpec};
use glam::DVec3;
use motion::skeleton::joint_index;

/// The Human3.6M skeleton's rest height (mm, along Y) and hip-to-neck distance,
/// to which the body's radii belong.
fn h36m_measures() -> (f64, f64) {
    let p = motion::fk::rest_positions();
    let (lo, hi) = p
        .iter()
        .fold((f64::MAX, f64::MIN), |(l, h), v| (l.min(v.y), h.max(v.y)));
    let j = |n: &str| p[joint_index(n).expect("skeleton joint")];
    (hi - lo, (j("Neck") - j("Hips")).length())
}

/// Human3.6M body radius (mm) of a bone starting at a joint of `role`.
fn bone_radius(role: Role) -> Option<f64> {
    Some(match role {
        Role::Pelvis => 80.0,
        Role::Spine => 70.0,
        Role::Neck => 50.0,
        Role::Head => 90.0,
        Role::Clavicle => 50.0,
        Role::UpperArm => 45.0,
        Role::Forearm => 37.0,
        Role::Hand => 33.0,
        Role::Finger => 9.0,
        Role::HipBone => 80.0,
        Role::Thigh => 72.0,
        Role::Shin => 52.0,
        Role::Foot => 42.0,
        Role::Toe => 22.0,
        Role::Other => return None,
    })
}

/// The body of a rig from its hierarchy (see the module documentation); `pose` is
/// one frame's joint positions (mm) for the proportions.
pub(crate) fn build_body(
    joints: &[RigJoint],
    pose: &[DVec3],
    height_mm: f64,
    up: DVec3,
    body_root: usize,
) -> BodySpec {
    let (_, h_torso) = h36m_measures();
    // The Human3.6M body is an adult of average build, about 1.7 m tall.
    let s = height_mm / 1700.0;
    let name = |i: usize| joints[i].name.clone();
    let mut parts = Vec::new();
    let pelvis = find(joints, Role::Pelvis, Side::Centre);
    let neck = find(joints, Role::Neck, Side::Centre);
    let head = find(joints, Role::Head, Side::Centre);
    let arm = |side| find(joints, Role::UpperArm, side);
    let thigh = |side| find(joints, Role::Thigh, side);
    let children = |j: usize| -> Vec<usize> {
        (0..joints.len())
            .filter(|&c| joints[c].parent == Some(j))
            .collect()
    };
    // An End Site is usable only as the single child of its parent: Blender's
    // importer puts a bone's tail at the mean of its children.
    let usable =
        |c: usize| !joints[c].end_site || joints[c].parent.is_some_and(|p| children(p).len() == 1);
    let mut torso = false;
    if let (Some(p), Some(top), Some(l), Some(r)) =
        (pelvis, neck.or(head), arm(Side::Left), arm(Side::Right))
    {
        let len = (pose[top] - pose[p]).length();
        let width = (pose[l] - pose[r]).length();
        if len > 0.05 * height_mm && width > 0.05 * height_mm {
            parts.push(PartSpec::Ellipsoid {
                name: "torso".into(),
                center: JointPoint {
                    a: name(p),
                    b: name(top),
                    t: 0.45,
                },
                up_from: name(p),
                up_to: name(top),
                side_from: name(r),
                side_to: name(l),
                // Half the shoulder joints' spacing, within the usual builds.
                radii: [
                    (0.48 * width).clamp(120.0 * s, 200.0 * s),
                    290.0 * len / h_torso,
                    115.0 * s,
                ],
            });
            parts.push(PartSpec::Capsule {
                name: "shoulders".into(),
                from: name(r),
                to: name(l),
                radius: 58.0 * s,
            });
            torso = true;
        }
    }
    let mut head_done = false;
    if let Some(h) = head {
        let tops: Vec<usize> = children(h).into_iter().filter(|&c| usable(c)).collect();
        if let (Some(&top), Some(l), Some(r)) = (tops.first(), arm(Side::Left), arm(Side::Right)) {
            if (pose[top] - pose[h]).length() > 0.03 * height_mm {
                parts.push(PartSpec::Ellipsoid {
                    name: "head".into(),
                    center: JointPoint {
                        a: name(h),
                        b: name(top),
                        t: 0.35,
                    },
                    up_from: name(h),
                    up_to: name(top),
                    side_from: name(r),
                    side_to: name(l),
                    radii: [78.0 * s, 112.0 * s, 98.0 * s],
                });
                head_done = true;
            }
        }
        // A head with no end beyond it (or one at the head joint itself): the
        // head sits on the neck, centred a head's half-height above the joint.
        if !head_done {
            let below = joints[h]
                .parent
                .filter(|&p| (pose[h] - pose[p]).length() > 0.02 * height_mm);
            if let (Some(n), Some(l), Some(r)) = (below, arm(Side::Left), arm(Side::Right)) {
                let len = (pose[h] - pose[n]).length();
                parts.push(PartSpec::Ellipsoid {
                    name: "head".into(),
                    center: JointPoint {
                        a: name(n),
                        b: name(h),
                        t: 1.0 + 100.0 * s / len,
                    },
                    up_from: name(n),
                    up_to: name(h),
                    side_from: name(r),
                    side_to: name(l),
                    radii: [78.0 * s, 112.0 * s, 98.0 * s],
                });
                head_done = true;
            }
        }
    }
    if let (Some(l), Some(r)) = (thigh(Side::Left), thigh(Side::Right)) {
        parts.push(PartSpec::Capsule {
            name: "pelvis".into(),
            from: name(r),
            to: name(l),
            radius: 95.0 * s,
        });
    }
    for (c, j) in joints.iter().enumerate() {
        let Some(p) = j.parent else { continue };
        // Dummy roots above the body carry no solid (a capsule from the origin).
        if !usable(c) || !super::in_subtree(joints, body_root, p) {
            continue;
        }
        let len = (pose[c] - pose[p]).length();
        if len < 0.005 * height_mm {
            continue; // zero-length bones (CMU's Hips → LHipJoint) add nothing
        }
        let role = joints[p].role;
        if (role == Role::Head && head_done)
            || (role == Role::Spine && torso && j.role == Role::Spine)
        {
            continue;
        }
        let radius = match bone_radius(role) {
            Some(r) => r * s,
            None => (0.15 * len).min(60.0 * s),
        };
        parts.push(PartSpec::Capsule {
            name: format!("{} → {}", joints[p].name, j.name),
            from: name(p),
            to: name(c),
            radius,
        });
    }
    let _ = up;
    BodySpec { parts }
}
