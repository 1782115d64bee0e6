//! BVH (Biovision hierarchy) of the H3.6M skeleton: writer, strict parser and the
//! file's own forward kinematics.
//!
//! What we write: the 32-joint hierarchy with the skeleton's names and offsets (mm,
//! Y up, the data's own axes); the leaf joints (`…Site`) become End Sites of their
//! parents. The root has 6 channels `Xposition Yposition Zposition Zrotation
//! Xrotation Yrotation`, every other joint 3 rotation channels `Zrotation Xrotation
//! Yrotation` (degrees). BVH composes channels in the order listed, column vectors:
//! a joint's local rotation is `Rz(z) · Rx(x) · Ry(y)`, its world transform
//! `W = W_parent · T(offset) · R`, the position channels replacing the root's offset
//! (Blender's reading; our root offset is zero, so both readings agree). Frame Time is
//! the data's rate (0.04 s at 25 Hz).
//!
//! The reader ([`crate::bvh_reader`], re-exported here) reads any channel order and
//! any hierarchy; [`Bvh::h36m_joints`] then checks that the hierarchy is the H3.6M one.

use crate::skeletal::SkeletalMotion;
use glam::{DMat3, DQuat, DVec3};
use motion::rotation::matrix_to_zxy_near;
use motion::skeleton::{children, JOINT_NAMES, NUM_JOINTS, OFFSETS_MM};
use std::fmt::Write as _;
use std::path::Path;

/// The rotation order we write (channel order; the matrix is `Rz · Rx · Ry`).
pub const ROTATION_ORDER: [Channel; 3] =
    [Channel::Zrotation, Channel::Xrotation, Channel::Yrotation];

/// One BVH channel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Channel {
    Xposition,
    Yposition,
    Zposition,
    Xrotation,
    Yrotation,
    Zrotation,
}

impl Channel {
    pub(crate) fn parse(s: &str) -> Option<Channel> {
        Some(match s {
            "Xposition" => Channel::Xposition,
            "Yposition" => Channel::Yposition,
            "Zposition" => Channel::Zposition,
            "Xrotation" => Channel::Xrotation,
            "Yrotation" => Channel::Yrotation,
            "Zrotation" => Channel::Zrotation,
            _ => return None,
        })
    }
    pub fn name(self) -> &'static str {
        match self {
            Channel::Xposition => "Xposition",
            Channel::Yposition => "Yposition",
            Channel::Zposition => "Zposition",
            Channel::Xrotation => "Xrotation",
            Channel::Yrotation => "Yrotation",
            Channel::Zrotation => "Zrotation",
        }
    }
}

pub use crate::bvh_reader::{Bvh, BvhError, BvhJoint};

// ---------------------------------------------------------------------------
// Writing

#[cfg(test)]
/// The matrix of Euler angles (radians) applied in channel order, column vectors.
pub(crate) fn euler_matrix(order: &[Channel; 3], angles: [f64; 3]) -> DMat3 {
    let mut m = DMat3::IDENTITY;
    for (c, a) in order.iter().zip(angles) {
        m *= axis_rotation(*c, a);
    }
    m
}

pub(crate) fn axis_rotation(c: Channel, a: f64) -> DMat3 {
    match c {
        Channel::Xrotation => DMat3::from_rotation_x(a),
        Channel::Yrotation => DMat3::from_rotation_y(a),
        Channel::Zrotation => DMat3::from_rotation_z(a),
        _ => DMat3::IDENTITY,
    }
}

/// The joints we write with channels (every joint with a child), in file order.
pub(crate) fn channel_joints() -> Vec<usize> {
    (0..NUM_JOINTS)
        .filter(|&j| !children(j).is_empty())
        .collect()
}

/// Number of channel values per frame in the files we write (6 + 3 per other joint).
pub fn h36m_channel_count() -> usize {
    3 + 3 * channel_joints().len()
}

/// The length unit of a written BVH. Files are in mm by default (the data's unit,
/// and what CI's `neft check-bvh` compares); importers that assume metres or
/// centimetres (Blender at its default scale) want `m` or `cm`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Units {
    #[default]
    Mm,
    Cm,
    M,
}

impl Units {
    /// File units per millimetre.
    pub fn per_mm(self) -> f64 {
        match self {
            Units::Mm => 1.0,
            Units::Cm => 0.1,
            Units::M => 0.001,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Units::Mm => "mm",
            Units::Cm => "cm",
            Units::M => "m",
        }
    }
}

impl std::str::FromStr for Units {
    type Err = String;
    fn from_str(s: &str) -> Result<Units, String> {
        match s.to_ascii_lowercase().as_str() {
            "mm" => Ok(Units::Mm),
            "cm" => Ok(Units::Cm),
            "m" => Ok(Units::M),
            _ => Err(format!("unknown unit {s:?} (expected mm, cm or m)")),
        }
    }
}

impl std::fmt::Display for Units {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The rest pose a BVH's hierarchy describes (its pose with every rotation zero).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Rest {
    /// The H3.6M skeleton's own: arms straight up.
    #[default]
    H36m,
    /// A T-pose: arms straight out to the sides, what retargeting tools expect.
    /// The motion is the same in world space; only offsets and rotations change.
    TPose,
}

impl std::str::FromStr for Rest {
    type Err = String;
    fn from_str(s: &str) -> Result<Rest, String> {
        match s.to_ascii_lowercase().as_str() {
            "h36m" => Ok(Rest::H36m),
            "tpose" => Ok(Rest::TPose),
            _ => Err(format!("unknown rest pose {s:?} (expected h36m or tpose)")),
        }
    }
}

impl std::fmt::Display for Rest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Rest::H36m => "h36m",
            Rest::TPose => "tpose",
        })
    }
}

/// How a BVH is written.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct WriteOptions {
    pub units: Units,
    pub rest: Rest,
}

/// Per joint, the rotation `B[j]` from the written rest frame to the skeleton's:
/// the written offset of a child `c` is `B[j]⁻¹ · offset[c]` and the written local
/// rotation `B[parent]⁻¹ · R · B[j]`, so every world position is unchanged.
pub(crate) fn rest_frames(rest: Rest) -> [DQuat; NUM_JOINTS] {
    let mut b = [DQuat::IDENTITY; NUM_JOINTS];
    if rest == Rest::TPose {
        // The arms hang from the shoulders along +Y (up) in the skeleton's rest;
        // rotated about the forward axis they point along +X (left) and −X (right).
        let arm = |name: &str| JOINT_NAMES.iter().position(|n| *n == name);
        for (root, angle) in [
            ("LeftShoulder", std::f64::consts::FRAC_PI_2),
            ("RightShoulder", -std::f64::consts::FRAC_PI_2),
        ] {
            let Some(r) = arm(root) else { continue };
            let q = DQuat::from_rotation_z(angle);
            let mut stack = vec![r];
            while let Some(j) = stack.pop() {
                b[j] = q;
                stack.extend(children(j));
            }
        }
    }
    b
}

fn parent_of(j: usize) -> Option<usize> {
    motion::skeleton::PARENTS[j]
}

/// The BVH text of `motion` (see the module documentation for the conventions).
pub fn to_bvh_string(motion: &SkeletalMotion) -> String {
    to_bvh_string_with(motion, &WriteOptions::default())
}

/// The BVH text of `motion` with `opts`: lengths (offsets and the root's
/// positions) in `opts.units`; the rotations do not depend on the unit.
pub(crate) fn to_bvh_string_with(motion: &SkeletalMotion, opts: &WriteOptions) -> String {
    let scale = opts.units.per_mm();
    // Six decimals of a metre are a micrometre: keep the file's precision in mm.
    let digits = match opts.units {
        Units::Mm => 6,
        Units::Cm => 7,
        Units::M => 9,
    };
    let b = rest_frames(opts.rest);
    let mut s = String::with_capacity(2000 + motion.len() * 80 * 12);
    s.push_str("HIERARCHY\n");
    write_joint(&mut s, 0, 0, scale, digits, &b);
    s.push_str("MOTION\n");
    let _ = writeln!(s, "Frames: {}", motion.len());
    let _ = writeln!(s, "Frame Time: {:.6}", motion.frame_time);
    let joints = channel_joints();
    let mut prev = vec![[0.0f64; 3]; NUM_JOINTS];
    for f in &motion.frames {
        let t = f.root_translation * scale;
        let _ = write!(s, "{:.digits$} {:.digits$} {:.digits$}", t.x, t.y, t.z);
        for &j in &joints {
            let bp = parent_of(j).map_or(DQuat::IDENTITY, |p| b[p]);
            let r = bp.inverse() * f.rotations[j] * b[j];
            let e = matrix_to_zxy_near(DMat3::from_quat(r), prev[j]);
            prev[j] = e;
            for a in e {
                let _ = write!(s, " {:.6}", a.to_degrees());
            }
        }
        s.push('\n');
    }
    s
}

/// Offset of joint `j` as written: in its parent's written rest frame, in file units.
fn written_offset(j: usize, scale: f64, b: &[DQuat; NUM_JOINTS]) -> DVec3 {
    let bp = parent_of(j).map_or(DQuat::IDENTITY, |p| b[p]);
    bp.inverse() * DVec3::from_array(OFFSETS_MM[j]) * scale
}

fn write_joint(
    s: &mut String,
    j: usize,
    depth: usize,
    scale: f64,
    digits: usize,
    b: &[DQuat; NUM_JOINTS],
) {
    let ind = "  ".repeat(depth);
    // Tiny rounding residue of the rest rotation would print as -0.000000.
    let o = written_offset(j, scale, b)
        .to_array()
        .map(|x| if x.abs() < 1e-9 { 0.0 } else { x });
    if j == 0 {
        let _ = writeln!(s, "ROOT {}", JOINT_NAMES[j]);
    } else {
        let _ = writeln!(s, "{ind}JOINT {}", JOINT_NAMES[j]);
    }
    let _ = writeln!(s, "{ind}{{");
    let _ = writeln!(
        s,
        "{ind}  OFFSET {:.digits$} {:.digits$} {:.digits$}",
        o[0], o[1], o[2]
    );
    let rot = ROTATION_ORDER.map(Channel::name).join(" ");
    if j == 0 {
        let _ = writeln!(s, "{ind}  CHANNELS 6 Xposition Yposition Zposition {rot}");
    } else {
        let _ = writeln!(s, "{ind}  CHANNELS 3 {rot}");
    }
    for c in children(j) {
        if children(c).is_empty() {
            let o =
                written_offset(c, scale, b)
                    .to_array()
                    .map(|x| if x.abs() < 1e-9 { 0.0 } else { x });
            let _ = writeln!(s, "{ind}  End Site");
            let _ = writeln!(s, "{ind}  {{");
            let _ = writeln!(
                s,
                "{ind}    OFFSET {:.digits$} {:.digits$} {:.digits$}",
                o[0], o[1], o[2]
            );
            let _ = writeln!(s, "{ind}  }}");
        } else {
            write_joint(s, c, depth + 1, scale, digits, b);
        }
    }
    let _ = writeln!(s, "{ind}}}");
}

/// Write `motion` to `path` with `opts`, atomically.
pub fn write_bvh_with(
    path: &Path,
    motion: &SkeletalMotion,
    opts: &WriteOptions,
) -> std::io::Result<()> {
    motion::atomic::write_file(path, to_bvh_string_with(motion, opts).as_bytes())
}

/// Write `motion` to `path` atomically (temporary file + rename).
pub fn write_bvh(path: &Path, motion: &SkeletalMotion) -> std::io::Result<()> {
    motion::atomic::write_file(path, to_bvh_string(motion).as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channel_order_matrix_is_the_zxy_convention() {
        let a = [0.3, -0.5, 0.8];
        let m = euler_matrix(&ROTATION_ORDER, a);
        assert!((m - motion::rotation::zxy_to_matrix(a))
            .to_cols_array()
            .iter()
            .all(|d| d.abs() < 1e-15));
    }

    #[test]
    fn parsed_file_converts_back_to_the_same_animation() {
        let mut frames = Vec::new();
        for t in 0..6 {
            let mut f = [0.0; motion::skeleton::COLUMNS];
            for (c, v) in f.iter_mut().enumerate() {
                *v = ((c * 3 + t * 5) as f64 * 0.41).sin() * if c < 3 { 15.0 } else { 1.1 };
            }
            frames.push(f);
        }
        frames[0][..6].fill(0.0);
        let m = crate::skeletal::from_motion(&motion::Motion { frames }, 1, true);
        let b = Bvh::parse(&to_bvh_string(&m), Path::new("t.bvh")).unwrap();
        let back = b.to_skeletal().unwrap();
        let fk = b.h36m_positions().unwrap();
        for ((x, y), z) in back.positions().iter().zip(m.positions()).zip(fk) {
            for j in 0..NUM_JOINTS {
                assert!(
                    (x[j] - y[j]).length() < 1e-4 && (z[j] - y[j]).length() < 1e-4,
                    "joint {j}"
                );
            }
        }
    }

    #[test]
    fn zeroing_the_root_gives_the_protocols_poses() {
        let mut frames = Vec::new();
        for t in 0..5 {
            let mut f = [0.0; motion::skeleton::COLUMNS];
            for (c, v) in f.iter_mut().enumerate() {
                *v = ((c * 7 + t * 3) as f64 * 0.37).cos() * if c < 3 { 20.0 } else { 0.9 };
            }
            frames.push(f);
        }
        let data = motion::Motion { frames };
        let with_root = crate::skeletal::from_motion(&data, 1, true);
        let mut b = Bvh::parse(&to_bvh_string(&with_root), Path::new("t.bvh")).unwrap();
        b.zero_root();
        let zeroed = b.h36m_positions().unwrap();
        let protocol = crate::skeletal::from_motion(&data, 1, false).positions();
        for (a, p) in zeroed.iter().zip(&protocol) {
            for j in 0..NUM_JOINTS {
                assert!((a[j] - p[j]).length() < 1e-4, "joint {j}");
            }
        }
    }
}
