//! Any BVH rig as a depth-rendering subject: units, up axis, walking direction, a
//! body built from the file's own hierarchy, and the gait cycle from foot contacts.
//!
//! Joint roles come from the names real exporters write (Mixamo `mixamorig:LeftUpLeg`,
//! CMU/cgspeed `LHipJoint LeftUpLeg`, CMU/Daz `lThigh lShldr`, MocapBank/MotionBuilder
//! `LeftHip LeftKnee LeftCollar LeftShoulder LeftElbow`, Rokoko `LeftThigh LeftShin`,
//! Blender/Rigify `thigh.L DEF-upper_arm.L`, Human3.6M): a prefix up to `:` or `|` is
//! dropped, the side is read from `Left…`/`…_L`/`l…`-style markers, the rest matched
//! against keywords. A bone (joint → child) takes the role of the joint it starts
//! at; its radius is the Human3.6M body's radius for that part scaled by the figure's
//! height. An unrecognised bone is a capsule of radius proportional to its length;
//! bones shorter than 0.5 % of the figure's height are skipped.
//!
//! A file whose hierarchy is the Human3.6M one keeps the Human3.6M body as it is.

use crate::body::BodySpec;
use crate::bvh::{Bvh, Channel};
use crate::scene::snap_to_axis;
use anyhow::{bail, Result};
use glam::DVec3;
use motion::skeleton::JOINT_NAMES;
use std::collections::BTreeMap;

mod body;
mod naming;

use body::build_body;
use naming::role_of_name;
pub(crate) use naming::split_side;
pub use naming::{Role, Side};

/// Length units of a BVH file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Units {
    Mm,
    Cm,
    M,
    Inch,
}

impl Units {
    /// Millimetres per file unit.
    pub fn mm(self) -> f64 {
        match self {
            Units::Mm => 1.0,
            Units::Cm => 10.0,
            Units::M => 1000.0,
            Units::Inch => 25.4,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Units::Mm => "mm",
            Units::Cm => "cm",
            Units::M => "m",
            Units::Inch => "in",
        }
    }

    /// `auto` (None), `mm`, `cm`, `m` or `in`.
    pub fn parse(s: &str) -> Result<Option<Units>> {
        Ok(Some(match s {
            "auto" => return Ok(None),
            "mm" => Units::Mm,
            "cm" => Units::Cm,
            "m" => Units::M,
            "in" | "inch" | "inches" => Units::Inch,
            _ => bail!("--units {s:?}: expected auto, mm, cm, m or in"),
        }))
    }

    /// The unit in which a figure `height` units tall is closest (in ratio) to an
    /// adult's 1.7 m.
    pub fn detect(height: f64) -> Units {
        [Units::Mm, Units::Cm, Units::M, Units::Inch]
            .into_iter()
            .min_by(|a, b| {
                let d = |u: Units| (height * u.mm() / 1700.0).ln().abs();
                d(*a).total_cmp(&d(*b))
            })
            .unwrap_or(Units::Mm)
    }
}

/// One joint (or End Site) of a rig.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct RigJoint {
    /// The file's name; End Sites `"<parent> End Site"` (Human3.6M files: the skeleton's names).
    pub name: String,
    pub parent: Option<usize>,
    pub role: Role,
    pub side: Side,
    pub end_site: bool,
}

/// A BVH file ready to render: joints, poses in mm, and how they were obtained.
#[derive(Clone, Debug)]
pub struct Rig {
    pub joints: Vec<RigJoint>,
    pub units: Units,
    /// Whether the unit was detected (not given).
    pub units_detected: bool,
    /// Figure height in the rest pose (mm).
    pub height_mm: f64,
    /// The file's up axis (a unit axis).
    pub up: DVec3,
    /// Horizontal walking direction over the clip, or the character's facing when it
    /// does not travel (unit vector).
    pub forward: DVec3,
    /// Whether `forward` is the travel direction (else the facing).
    pub travels: bool,
    /// Joint positions per frame (mm), root travel removed unless kept.
    pub poses: Vec<Vec<DVec3>>,
    /// Per frame, the shift (mm) subtracted after scaling the file's positions.
    pub shifts: Vec<DVec3>,
    pub frame_time: f64,
    /// Whether the file has the Human3.6M hierarchy (its body is the Human3.6M one).
    pub h36m: bool,
}

/// The first joint with a role (and side).
pub(super) fn find(joints: &[RigJoint], role: Role, side: Side) -> Option<usize> {
    joints
        .iter()
        .position(|j| j.role == role && j.side == side && !j.end_site)
}

impl Rig {
    /// Read a parsed BVH as a rig. `units` None: detected from the figure's height.
    /// `keep_root` false: the root's horizontal travel is removed (the figure walks
    /// in place), its height and rotation kept.
    pub fn from_bvh(bvh: &Bvh, units: Option<Units>, keep_root: bool) -> Result<Rig> {
        let path = bvh.path.display();
        anyhow::ensure!(
            !bvh.frames.is_empty(),
            "{path}: the file has no frames (Frames: 0): nothing to render"
        );
        let root = bvh.root();
        let has_pos = root.channels.iter().any(|c| {
            matches!(
                c,
                Channel::Xposition | Channel::Yposition | Channel::Zposition
            )
        });
        anyhow::ensure!(
            has_pos,
            "{path}:{}: the root joint {:?} has no position channels (Xposition Yposition Zposition): \
             the figure's place in the world is unknown",
            root.line,
            root.name
        );
        let h36m_map = bvh.h36m_joints().ok();
        let mut joints: Vec<RigJoint> = bvh
            .joints
            .iter()
            .map(|j| {
                let (side, rest) = split_side(&j.name);
                let role = if j.end_site {
                    Role::Other
                } else {
                    role_of_name(&rest, side)
                };
                RigJoint {
                    name: j.name.clone(),
                    parent: j.parent,
                    role,
                    side,
                    end_site: j.end_site,
                }
            })
            .collect();
        if let Some(map) = &h36m_map {
            // The skeleton's own names (the Human3.6M body refers to them).
            for (k, &i) in map.iter().enumerate() {
                joints[i].name = JOINT_NAMES[k].to_string();
            }
        }
        let mut seen: BTreeMap<&str, usize> = BTreeMap::new();
        for (i, j) in bvh.joints.iter().enumerate() {
            if let Some(&first) = seen.get(j.name.as_str()) {
                bail!(
                    "{path}:{}: joint name {:?} is used twice (first at line {}): joints must have distinct names",
                    j.line,
                    j.name,
                    bvh.joints[first].line
                );
            }
            seen.insert(&j.name, i);
        }
        // Structural corrections of roles.
        for side in [Side::Left, Side::Right] {
            let has_collar = bvh.joints.iter().zip(&joints).any(|(b, j)| {
                j.side == side && {
                    let (_, rest) = split_side(&b.name);
                    rest.contains("collar") || rest.contains("clavicle")
                }
            });
            for (b, j) in bvh.joints.iter().zip(joints.iter_mut()) {
                let (_, rest) = split_side(&b.name);
                if j.side == side && has_collar && rest.contains("shoulder") {
                    j.role = Role::UpperArm;
                }
            }
        }
        if joints[0].role == Role::Other {
            joints[0].role = Role::Pelvis;
        }

        let rest = bvh.rest_positions();
        let pelvis = find(&joints, Role::Pelvis, Side::Centre).unwrap_or(0);
        let head = find(&joints, Role::Head, Side::Centre);
        // Up: the world axis closest to pelvis → head in the rest pose; else BVH's Y.
        let up = head
            .map(|h| snap_to_axis(rest[h] - rest[pelvis]))
            .filter(|v| v.length_squared() > 0.5)
            .unwrap_or(DVec3::Y);
        let (lo, hi) = rest.iter().fold((f64::MAX, f64::MIN), |(lo, hi), p| {
            (lo.min(p.dot(up)), hi.max(p.dot(up)))
        });
        let height = hi - lo;
        anyhow::ensure!(
            height.is_finite() && height > 0.0,
            "{path}: the rest pose has no height along the up axis: cannot size the figure"
        );
        let units_detected = units.is_none();
        let units = units.unwrap_or_else(|| Units::detect(height));
        let scale = units.mm();

        let raw: Vec<Vec<DVec3>> = (0..bvh.frames.len())
            .map(|f| bvh.positions(f).into_iter().map(|p| p * scale).collect())
            .collect();
        for (f, p) in raw.iter().enumerate() {
            anyhow::ensure!(
                p.iter()
                    .all(|v| v.is_finite() && v.abs().max_element() < 1e12),
                "{path}: frame {f}: the joint positions overflow (values too large)"
            );
        }
        let flat = |v: DVec3| v - up * v.dot(up);
        let travel = flat(raw[raw.len() - 1][0] - raw[0][0]);
        let travels = travel.length() > 0.25 * height * scale;
        let forward = if travels {
            travel.normalize()
        } else {
            facing(&joints, &raw, up)
        };
        let shifts: Vec<DVec3> = raw
            .iter()
            .map(|p| if keep_root { DVec3::ZERO } else { flat(p[0]) })
            .collect();
        let poses = raw
            .iter()
            .zip(&shifts)
            .map(|(p, s)| p.iter().map(|v| *v - *s).collect())
            .collect();
        Ok(Rig {
            joints,
            units,
            units_detected,
            height_mm: height * scale,
            up,
            forward,
            travels,
            poses,
            shifts,
            frame_time: bvh.frame_time,
            h36m: h36m_map.is_some(),
        })
    }

    pub fn names(&self) -> Vec<String> {
        self.joints.iter().map(|j| j.name.clone()).collect()
    }

    /// The depth body: the Human3.6M one for a Human3.6M hierarchy, else built from
    /// the hierarchy.
    pub fn body(&self) -> BodySpec {
        if self.h36m {
            return BodySpec::h36m_default();
        }
        build_body(&self.joints, &self.poses[0], self.height_mm, self.up)
    }

    /// The two lowest foot joints (left, right) whose contacts give the gait cycle:
    /// recognised toes or feet, else the lowest joints on each side.
    pub fn feet(&self) -> Option<(usize, usize)> {
        let mean_h = |j: usize| {
            self.poses.iter().map(|p| p[j].dot(self.up)).sum::<f64>() / self.poses.len() as f64
        };
        let pick = |side: Side| -> Option<usize> {
            let cands: Vec<usize> = (0..self.joints.len())
                .filter(|&j| {
                    self.joints[j].side == side
                        && matches!(self.joints[j].role, Role::Foot | Role::Toe)
                })
                .collect();
            let cands = if cands.is_empty() {
                (0..self.joints.len())
                    .filter(|&j| self.joints[j].side == side)
                    .collect()
            } else {
                cands
            };
            cands
                .into_iter()
                .min_by(|&a, &b| mean_h(a).total_cmp(&mean_h(b)))
        };
        Some((pick(Side::Left)?, pick(Side::Right)?))
    }

    /// The gait cycle (first right-foot contact, period in frames) from foot
    /// contacts: the right foot's height is the lowest of its foot and toe joints
    /// (and their End Sites), so heel strike to toe-off is one contact.
    pub fn cycle(&self) -> Option<(usize, f64)> {
        let (_, right) = self.feet()?;
        let is_foot = |j: usize| {
            let r = |k: usize| matches!(self.joints[k].role, Role::Foot | Role::Toe);
            self.joints[j].side == Side::Right
                && (r(j) || (self.joints[j].end_site && self.joints[j].parent.is_some_and(r)))
        };
        let mut parts: Vec<usize> = (0..self.joints.len()).filter(|&j| is_foot(j)).collect();
        if parts.is_empty() {
            parts.push(right);
        }
        let h: Vec<f64> = self
            .poses
            .iter()
            .map(|p| {
                parts
                    .iter()
                    .map(|&j| p[j].dot(self.up))
                    .fold(f64::INFINITY, f64::min)
            })
            .collect();
        contact_cycle(&h)
    }
}

/// The first contact onset and the median onset interval of a foot-height signal:
/// contact = within 15 % of the height range above its minimum.
pub fn contact_cycle(height: &[f64]) -> Option<(usize, f64)> {
    let (lo, hi) = height
        .iter()
        .fold((f64::MAX, f64::MIN), |(l, h), v| (l.min(*v), h.max(*v)));
    let range = hi - lo;
    if range.is_nan() || range <= 1.0 {
        return None;
    }
    let thr = lo + 0.15 * range;
    // Onsets: a contact frame after a frame well off the ground (hysteresis at 30 %).
    let lift = lo + 0.3 * range;
    let mut onsets = Vec::new();
    let mut airborne = false;
    for (i, &v) in height.iter().enumerate() {
        if v > lift {
            airborne = true;
        } else if v <= thr && airborne {
            onsets.push(i);
            airborne = false;
        }
    }
    if onsets.len() < 2 {
        return None;
    }
    let mut d: Vec<usize> = onsets.windows(2).map(|w| w[1] - w[0]).collect();
    d.sort_unstable();
    let period = d[d.len() / 2] as f64;
    Some((onsets[0], period))
}

/// The character's facing (horizontal): forward = left × up, left from the hips,
/// else the shoulders.
fn facing(joints: &[RigJoint], poses: &[Vec<DVec3>], up: DVec3) -> DVec3 {
    let pair = [Role::Thigh, Role::UpperArm, Role::Clavicle, Role::HipBone]
        .into_iter()
        .find_map(|r| Some((find(joints, r, Side::Left)?, find(joints, r, Side::Right)?)));
    let mut left = DVec3::ZERO;
    if let Some((l, r)) = pair {
        for p in poses {
            left += (p[l] - p[r]).normalize_or_zero();
        }
    }
    let left = left - up * left.dot(up);
    let left = left
        .try_normalize()
        .unwrap_or_else(|| up.any_orthonormal_vector());
    left.cross(up).normalize()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sides_and_roles_of_common_schemes() {
        let cases = [
            ("mixamorig:LeftUpLeg", Side::Left, Role::Thigh),
            ("mixamorig:RightForeArm", Side::Right, Role::Forearm),
            ("mixamorig:LeftHandIndex1", Side::Left, Role::Finger),
            ("mixamorig:Spine2", Side::Centre, Role::Spine),
            ("LHipJoint", Side::Left, Role::HipBone),
            ("lShldr", Side::Left, Role::UpperArm),
            ("rThigh", Side::Right, Role::Thigh),
            ("rShin", Side::Right, Role::Shin),
            ("LeftKnee", Side::Left, Role::Shin),
            ("LeftElbow", Side::Left, Role::Forearm),
            ("LeftAnkle", Side::Left, Role::Foot),
            ("LeftCollar", Side::Left, Role::Clavicle),
            ("thigh.L", Side::Left, Role::Thigh),
            ("DEF-upper_arm.R", Side::Right, Role::UpperArm),
            ("LowerBack", Side::Centre, Role::Spine),
            ("LeftToeBase", Side::Left, Role::Toe),
            ("HeadTop_End", Side::Centre, Role::Other),
            ("Head", Side::Centre, Role::Head),
            // Rokoko
            ("LeftThigh", Side::Left, Role::Thigh),
            ("RightShin", Side::Right, Role::Shin),
            ("LeftToe", Side::Left, Role::Toe),
            ("Spine4", Side::Centre, Role::Spine),
            // Blender / Rigify
            ("shin.R", Side::Right, Role::Shin),
            ("forearm.L", Side::Left, Role::Forearm),
            ("hand.L", Side::Left, Role::Hand),
            ("shoulder.L", Side::Left, Role::Clavicle),
            ("Armature|pelvis", Side::Centre, Role::Pelvis),
            ("f_index.01.L", Side::Left, Role::Finger),
            // CMU (Daz) and 3ds Max Biped
            ("rButtock", Side::Right, Role::HipBone),
            ("abdomen", Side::Centre, Role::Spine),
            ("Bip01 L Calf", Side::Left, Role::Shin),
            ("Bip01 R UpperArm", Side::Right, Role::UpperArm),
        ];
        for (n, side, role) in cases {
            let (s, rest) = split_side(n);
            assert_eq!((s, role_of_name(&rest, s)), (side, role), "{n}");
        }
    }

    #[test]
    fn units_from_height() {
        assert_eq!(Units::detect(1.75), Units::M);
        assert_eq!(Units::detect(68.0), Units::Inch);
        assert_eq!(Units::detect(172.0), Units::Cm);
        assert_eq!(Units::detect(1650.0), Units::Mm);
    }

    #[test]
    fn cycle_from_contacts() {
        let h: Vec<f64> = (0..200)
            .map(|i| (i as f64 / 37.0 * std::f64::consts::TAU).sin().max(0.0) * 100.0)
            .collect();
        let (start, p) = contact_cycle(&h).unwrap();
        assert!((p - 37.0).abs() <= 1.0, "{p}");
        assert!(start > 15 && start < 25, "{start}");
        assert!(contact_cycle(&[5.0; 50]).is_none());
    }
}
