//! Skeletal animation on the H3.6M skeleton: per frame the root translation and
//! every joint's local rotation, in the column-vector convention that BVH and glTF
//! use.
//!
//! The data's forward kinematics multiplies row vectors
//! (`p[j] = offset[j] · R_global[parent] + p[parent]`, `R_global[j] = R_local[j] · R_global[parent]`).
//! Transposing both: with `G[j] = R_global[j]ᵀ` (joint frame → world, acting on
//! column vectors) and `L[j] = R_local[j]ᵀ`,
//! `G[j] = G[parent] · L[j]` and `p[j] = G[parent] · offset[j] + p[parent]`,
//! which is exactly a BVH / glTF joint hierarchy whose local rotation is `L[j]`.
//! The root's `G[0]` is the transposed row-vector root rotation.

use glam::{DMat3, DQuat, DVec3};
use motion::fk::{chain, root_trajectory, Pose};
use motion::rotation::{expmap_to_quat, matrix_to_quat};
use motion::skeleton::{children, FRAME_RATE_HZ, NUM_JOINTS, OFFSETS_MM};
use motion::Motion;

/// One frame of skeletal animation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SkeletalFrame {
    /// World position of the root joint (mm, Y up).
    pub root_translation: DVec3,
    /// Local rotation of each joint (column vectors: child frame → parent frame);
    /// `rotations[0]` is the root's world rotation.
    pub rotations: [DQuat; NUM_JOINTS],
}

impl SkeletalFrame {
    /// The rest pose at the origin (every rotation the identity).
    pub const REST: SkeletalFrame = SkeletalFrame {
        root_translation: DVec3::ZERO,
        rotations: [DQuat::IDENTITY; NUM_JOINTS],
    };

    /// World rotations (column vectors) and positions (mm) of every joint.
    pub fn world(&self) -> ([DMat3; NUM_JOINTS], Pose) {
        chain(
            DMat3::from_quat(self.rotations[0]),
            self.root_translation + DVec3::from(OFFSETS_MM[0]),
            |j| DMat3::from_quat(self.rotations[j]),
        )
    }

    /// World positions of every joint (mm).
    pub fn positions(&self) -> Pose {
        self.world().1
    }
}

/// A whole animation at a fixed rate.
#[derive(Clone, Debug, PartialEq)]
pub struct SkeletalMotion {
    /// Seconds between frames (0.04 at 25 Hz, 0.02 at 50 Hz).
    pub frame_time: f64,
    pub frames: Vec<SkeletalFrame>,
}

impl SkeletalMotion {
    pub fn len(&self) -> usize {
        self.frames.len()
    }
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }
    /// Joint positions of every frame (mm).
    pub fn positions(&self) -> Vec<Pose> {
        self.frames.iter().map(SkeletalFrame::positions).collect()
    }
}

pub use motion::skeleton::has_children;

/// The leaf joints of the skeleton (BVH End Sites).
pub fn leaves() -> Vec<usize> {
    (0..NUM_JOINTS)
        .filter(|&j| children(j).is_empty())
        .collect()
}

/// Ground truth straight from the exponential maps: every `every`-th frame of the
/// 50 Hz `motion`, starting at frame 0 (the protocol's 25 Hz is `every = 2`).
/// With `keep_root` the root follows the integrated trajectory
/// ([`motion::fk::root_trajectory`]); without it the root is zeroed (translation 0,
/// rotation identity), as in the benchmark protocol.
pub fn from_motion(motion: &Motion, every: usize, keep_root: bool) -> SkeletalMotion {
    let every = every.max(1);
    let traj = keep_root.then(|| root_trajectory(motion));
    let frames = (0..motion.len())
        .step_by(every)
        .map(|t| {
            let f = &motion.frames[t];
            let mut rotations = [DQuat::IDENTITY; NUM_JOINTS];
            let mut root_translation = DVec3::ZERO;
            if let Some(traj) = &traj {
                rotations[0] = matrix_to_quat(traj[t].rotation.transpose());
                root_translation = traj[t].translation;
            }
            for (j, r) in rotations.iter_mut().enumerate().skip(1) {
                let c = 3 + 3 * j;
                // L = R_localᵀ: the inverse rotation, i.e. the conjugate quaternion.
                *r = expmap_to_quat(DVec3::new(f[c], f[c + 1], f[c + 2])).conjugate();
            }
            SkeletalFrame {
                root_translation,
                rotations,
            }
        })
        .collect();
    SkeletalMotion {
        frame_time: every as f64 / FRAME_RATE_HZ,
        frames,
    }
}

pub use motion::fk::rest_positions;

/// How far a motion must be raised (mm, along +Y) for its lowest point over the
/// whole clip to touch y = 0: a root-zeroed motion has its hips at the origin and
/// its feet about 0.9 m below it. 0 for a motion that never goes below y = 0.
pub fn floor_lift_mm(motion: &SkeletalMotion) -> f64 {
    let lowest = motion
        .positions()
        .iter()
        .flat_map(|p| p.iter().map(|v| v.y))
        .filter(|y| y.is_finite())
        .fold(f64::INFINITY, f64::min);
    if lowest.is_finite() {
        (-lowest).max(0.0)
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use motion::fk::{frame_positions, positions, FkOptions};
    use motion::skeleton::COLUMNS;

    fn test_motion() -> Motion {
        let mut frames = Vec::new();
        for t in 0..12 {
            let mut f = [0.0; COLUMNS];
            for (c, v) in f.iter_mut().enumerate() {
                *v = ((c * 7 + t * 13) as f64 * 0.37).sin() * if c < 3 { 20.0 } else { 0.9 };
            }
            frames.push(f);
        }
        frames[0][..6].fill(0.0);
        Motion { frames }
    }

    #[test]
    fn matches_the_data_fk_with_and_without_root() {
        let m = test_motion();
        for keep_root in [false, true] {
            let ours = from_motion(&m, 1, keep_root).positions();
            let theirs = positions(
                &m,
                FkOptions {
                    every: 1,
                    keep_root,
                },
            );
            for (a, b) in ours.iter().zip(&theirs) {
                for j in 0..NUM_JOINTS {
                    assert!(
                        (a[j] - b[j]).length() < 1e-9,
                        "joint {j}, keep_root {keep_root}"
                    );
                }
            }
        }
    }

    #[test]
    fn every_second_frame_is_25_hz() {
        let m = test_motion();
        let s = from_motion(&m, 2, false);
        assert_eq!(s.len(), 6);
        assert!((s.frame_time - 0.04).abs() < 1e-15);
        let p = s.frames[3].positions();
        let q = frame_positions(&m.frames[6], None);
        assert!((p[19] - q[19]).length() < 1e-9);
    }

    #[test]
    fn leaves_are_the_sites() {
        assert_eq!(leaves(), vec![5, 10, 15, 21, 23, 29, 31]);
        assert!(has_children(22) && !has_children(23));
    }
}
