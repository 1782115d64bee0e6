//! Forward kinematics of the release, exactly as its fact sheet states it, and the
//! one chain walk that every producer of joint positions uses ([`chain`]).
//!
//! Row vectors: `R_global[j] = R_local[j] · R_global[parent]`,
//! `p[j] = offset[j] · R_global[parent] + p[parent]`. In `glam`'s column-vector
//! terms `v · R = Rᵀ v`: the walk runs on the transposed (column-vector) matrices,
//! which gives the row-vector products bit for bit (a transpose only reorders the
//! same products and sums).
//!
//! The BVH and glTF readers walk their files' own hierarchies instead: they are
//! independent checks of what we write, so they do not share this code.
//!
//! The root's columns 0..6 are per-frame *changes*: the global root trajectory
//! integrates them, `R[t] = Rδ[t] · R[t−1]`, `T[t] = T[t−1] + R[t−1]ᵀ d[t]`, from
//! `R = I, T = 0`. The benchmark protocol zeroes them instead (every pose in its
//! own root frame).

use crate::format::{Frame, Motion};
use crate::rotation::{expmap_to_matrix, matrix_to_expmap};
use crate::skeleton::{NUM_JOINTS, OFFSETS_MM, PARENTS};
use glam::{DMat3, DVec3};

/// Joint positions of one frame (mm).
pub type Pose = [DVec3; NUM_JOINTS];

/// The global pose of the root at one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RootPose {
    /// Row-vector rotation (`x_global = x_local · rotation + translation`).
    pub rotation: DMat3,
    pub translation: DVec3,
}

impl RootPose {
    pub const IDENTITY: RootPose = RootPose {
        rotation: DMat3::IDENTITY,
        translation: DVec3::ZERO,
    };
}

fn col3(frame: &Frame, c: usize) -> DVec3 {
    DVec3::new(frame[c], frame[c + 1], frame[c + 2])
}

/// Integrate the root changes into the global trajectory (one pose per frame).
pub fn root_trajectory(motion: &Motion) -> Vec<RootPose> {
    let mut out = Vec::with_capacity(motion.len());
    let mut prev = RootPose::IDENTITY;
    for frame in &motion.frames {
        let d = col3(frame, 0);
        let r_delta = expmap_to_matrix(col3(frame, 3));
        let cur = RootPose {
            rotation: r_delta * prev.rotation,
            translation: prev.translation + prev.rotation.transpose() * d,
        };
        out.push(cur);
        prev = cur;
    }
    out
}

/// The root columns (translation change, rotation change) that move the root from
/// `prev` to `cur`: the inverse of one step of [`root_trajectory`].
pub fn root_delta(prev: &RootPose, cur: &RootPose) -> (DVec3, DVec3) {
    let d = prev.rotation * (cur.translation - prev.translation);
    let r_delta = cur.rotation * prev.rotation.transpose();
    (d, matrix_to_expmap(r_delta))
}

/// The hierarchy walk: world rotations (column vectors, child frame → world) and
/// positions (mm) of every joint, from the root's world rotation and position and
/// each other joint's local rotation (child frame → parent frame).
/// `p[j] = R_world[parent] · offset[j] + p[parent]`.
pub fn chain(
    root_rotation: DMat3,
    root_position: DVec3,
    local: impl Fn(usize) -> DMat3,
) -> ([DMat3; NUM_JOINTS], Pose) {
    let mut rot = [DMat3::IDENTITY; NUM_JOINTS];
    let mut pos = [DVec3::ZERO; NUM_JOINTS];
    rot[0] = root_rotation;
    pos[0] = root_position;
    for j in 1..NUM_JOINTS {
        let p = PARENTS[j].expect("only the root has no parent");
        rot[j] = rot[p] * local(j);
        pos[j] = rot[p] * DVec3::from(OFFSETS_MM[j]) + pos[p];
    }
    (rot, pos)
}

/// World positions of the rest pose (mm): every rotation the identity, the
/// offsets summed down the hierarchy.
pub fn rest_positions() -> Pose {
    chain(DMat3::IDENTITY, DVec3::from(OFFSETS_MM[0]), |_| {
        DMat3::IDENTITY
    })
    .1
}

/// Joint positions of one frame. `root = None` zeroes the root (protocol);
/// otherwise the given global root pose is used.
pub fn frame_positions(frame: &Frame, root: Option<&RootPose>) -> Pose {
    let root = root.copied().unwrap_or(RootPose::IDENTITY);
    chain(
        root.rotation.transpose(),
        root.translation + DVec3::from(OFFSETS_MM[0]),
        |j| expmap_to_matrix(col3(frame, 3 + 3 * j)).transpose(),
    )
    .1
}

/// Options of [`positions`].
#[derive(Clone, Copy, Debug)]
pub struct FkOptions {
    /// Keep every n-th frame (the protocol: 2, i.e. 25 Hz).
    pub every: usize,
    /// Keep the global root trajectory instead of zeroing it.
    pub keep_root: bool,
}

impl Default for FkOptions {
    fn default() -> Self {
        FkOptions {
            every: 2,
            keep_root: false,
        }
    }
}

/// Joint positions of every `opts.every`-th frame, starting at frame 0.
pub fn positions(motion: &Motion, opts: FkOptions) -> Vec<Pose> {
    let every = opts.every.max(1);
    let traj = if opts.keep_root {
        Some(root_trajectory(motion))
    } else {
        None
    };
    (0..motion.len())
        .step_by(every)
        .map(|t| frame_positions(&motion.frames[t], traj.as_ref().map(|tr| &tr[t])))
        .collect()
}

/// A pose flattened to 96 values (joint-major xyz).
pub fn flatten(pose: &Pose) -> [f64; NUM_JOINTS * 3] {
    let mut out = [0.0; NUM_JOINTS * 3];
    for (j, p) in pose.iter().enumerate() {
        out[3 * j] = p.x;
        out[3 * j + 1] = p.y;
        out[3 * j + 2] = p.z;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::skeleton::COLUMNS;

    /// An independent implementation of the fact sheet, with plain arrays and the
    /// row-vector products written out, to check the glam version against.
    fn reference_fk(frame: &Frame, root: Option<([[f64; 3]; 3], [f64; 3])>) -> Vec<[f64; 3]> {
        type M = [[f64; 3]; 3];
        fn rodrigues(r: [f64; 3]) -> M {
            let t = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
            if t < 1e-20 {
                return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
            }
            let (x, y, z) = (r[0] / t, r[1] / t, r[2] / t);
            let k: M = [[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]];
            let kk = mm(&k, &k);
            let mut out = [[0.0; 3]; 3];
            for i in 0..3 {
                for j in 0..3 {
                    out[i][j] = if i == j { 1.0 } else { 0.0 }
                        + t.sin() * k[i][j]
                        + (1.0 - t.cos()) * kk[i][j];
                }
            }
            out
        }
        fn mm(a: &M, b: &M) -> M {
            let mut o = [[0.0; 3]; 3];
            for i in 0..3 {
                for j in 0..3 {
                    for k in 0..3 {
                        o[i][j] += a[i][k] * b[k][j];
                    }
                }
            }
            o
        }
        fn vm(v: &[f64; 3], m: &M) -> [f64; 3] {
            let mut o = [0.0; 3];
            for j in 0..3 {
                for k in 0..3 {
                    o[j] += v[k] * m[k][j];
                }
            }
            o
        }
        let mut rots: Vec<M> = vec![[[0.0; 3]; 3]; 32];
        let mut pos: Vec<[f64; 3]> = vec![[0.0; 3]; 32];
        let (r0, t0) = root.unwrap_or((
            [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            [0.0; 3],
        ));
        rots[0] = r0;
        pos[0] = t0;
        for j in 1..32 {
            let p = PARENTS[j].unwrap();
            let local = rodrigues([frame[3 + 3 * j], frame[4 + 3 * j], frame[5 + 3 * j]]);
            rots[j] = mm(&local, &rots[p]);
            let o = vm(&OFFSETS_MM[j], &rots[p]);
            pos[j] = [o[0] + pos[p][0], o[1] + pos[p][1], o[2] + pos[p][2]];
        }
        pos
    }

    fn test_frame(seed: u64) -> Frame {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut f = [0.0; COLUMNS];
        for v in f.iter_mut() {
            *v = rng.gen_range(-1.2..1.2);
        }
        f
    }

    /// The row-vector walk as the fact sheet writes it, on glam's matrices.
    fn row_vector_walk(frame: &Frame, root: &RootPose) -> Pose {
        let mut rot = [DMat3::IDENTITY; NUM_JOINTS];
        let mut pos = [DVec3::ZERO; NUM_JOINTS];
        rot[0] = root.rotation;
        pos[0] = root.translation + DVec3::from(OFFSETS_MM[0]);
        for j in 1..NUM_JOINTS {
            let p = PARENTS[j].unwrap();
            rot[j] = expmap_to_matrix(col3(frame, 3 + 3 * j)) * rot[p];
            pos[j] = rot[p].transpose() * DVec3::from(OFFSETS_MM[j]) + pos[p];
        }
        pos
    }

    #[test]
    fn column_vector_chain_is_the_row_vector_walk_bit_for_bit() {
        for s in 0..50 {
            let f = test_frame(s);
            let root = RootPose {
                rotation: expmap_to_matrix(col3(&test_frame(s + 100), 3)),
                translation: DVec3::new(s as f64, -2.0 * s as f64, 0.5),
            };
            assert_eq!(frame_positions(&f, Some(&root)), row_vector_walk(&f, &root));
            assert_eq!(
                frame_positions(&f, None),
                row_vector_walk(&f, &RootPose::IDENTITY)
            );
        }
    }

    #[test]
    fn matches_independent_implementation() {
        for s in 0..50 {
            let f = test_frame(s);
            let ours = frame_positions(&f, None);
            let theirs = reference_fk(&f, None);
            for j in 0..32 {
                for k in 0..3 {
                    assert!((ours[j][k] - theirs[j][k]).abs() < 1e-6, "joint {j}");
                }
            }
        }
    }

    #[test]
    fn rest_pose_is_offsets_summed_and_bone_lengths_are_kept() {
        let f = [0.0; COLUMNS];
        let pose = frame_positions(&f, None);
        assert!((pose[3] - DVec3::new(-132.948591, -442.894612 - 454.206447, 0.0)).length() < 1e-9);
        let g = frame_positions(&test_frame(3), None);
        for j in 1..32 {
            let p = PARENTS[j].unwrap();
            let len = DVec3::from(OFFSETS_MM[j]).length();
            assert!(((g[j] - g[p]).length() - len).abs() < 1e-9);
        }
    }

    #[test]
    fn trajectory_integration_and_delta_inverse() {
        let mut m = Motion { frames: vec![] };
        for s in 0..20 {
            let mut f = test_frame(100 + s);
            for v in f[..3].iter_mut() {
                *v *= 50.0;
            }
            for v in f[3..6].iter_mut() {
                *v *= 0.05;
            }
            m.frames.push(f);
        }
        m.frames[0][..6].fill(0.0);
        let traj = root_trajectory(&m);
        assert_eq!(traj[0], RootPose::IDENTITY);
        for t in 1..m.len() {
            let (d, r) = root_delta(&traj[t - 1], &traj[t]);
            for k in 0..3 {
                assert!((d[k] - m.frames[t][k]).abs() < 1e-9);
                assert!((r[k] - m.frames[t][3 + k]).abs() < 1e-9);
            }
        }
        // With the root kept, the reference agrees when fed the integrated pose.
        let t = 7;
        let rp = traj[t];
        let r = rp.rotation.to_cols_array_2d();
        // glam is column-major: element [row][col] = r[col][row].
        let rows = [
            [r[0][0], r[1][0], r[2][0]],
            [r[0][1], r[1][1], r[2][1]],
            [r[0][2], r[1][2], r[2][2]],
        ];
        let ours = frame_positions(&m.frames[t], Some(&rp));
        let theirs = reference_fk(&m.frames[t], Some((rows, rp.translation.to_array())));
        for j in 0..32 {
            for k in 0..3 {
                assert!((ours[j][k] - theirs[j][k]).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn real_data_agrees_with_reference_to_a_hundredth_mm() {
        let Some(dir) = testkit::h36m_dir() else {
            return;
        };
        let m = crate::format::read_motion(&dir.join("S5/walking_1.txt")).unwrap();
        let ours = positions(&m, FkOptions::default());
        assert_eq!(ours.len(), m.len().div_ceil(2));
        for (i, t) in (0..m.len()).step_by(2).enumerate().step_by(37) {
            let mut f = m.frames[t];
            f[..6].fill(0.0);
            let theirs = reference_fk(&f, None);
            for j in 0..32 {
                for k in 0..3 {
                    assert!((ours[i][j][k] - theirs[j][k]).abs() < 0.01);
                }
            }
        }
    }
}
