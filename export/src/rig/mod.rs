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
mod heading;
mod naming;
mod topology;

use body::build_body;
pub use heading::{turn_deg, HeadingSpan, FOLLOW_HEADING_DEG};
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

/// Heights (m) a standing adult's figure may have: a unit that puts the figure
/// outside them is not the file's unit.
pub const HUMAN_HEIGHT_M: std::ops::RangeInclusive<f64> = 1.2..=2.2;
/// The height (mm) a figure no unit fits is scaled to.
pub const FITTED_HEIGHT_MM: f64 = 1750.0;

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

    /// [`Units::detect`], where that unit gives a human height ([`HUMAN_HEIGHT_M`]).
    pub fn fitting(height: f64) -> Option<Units> {
        let u = Units::detect(height);
        HUMAN_HEIGHT_M
            .contains(&(height * u.mm() / 1000.0))
            .then_some(u)
    }
}

/// A signed world axis: `x`, `y`, `z`, `-x`, `-y`, `-z` (`+` allowed).
pub fn parse_up(s: &str) -> Result<DVec3> {
    Ok(match s.trim().trim_start_matches('+') {
        "x" | "X" => DVec3::X,
        "y" | "Y" => DVec3::Y,
        "z" | "Z" => DVec3::Z,
        "-x" | "-X" => -DVec3::X,
        "-y" | "-Y" => -DVec3::Y,
        "-z" | "-Z" => -DVec3::Z,
        _ => bail!("--up {s:?}: expected x, y, z, -x, -y or -z (or auto)"),
    })
}

/// The name of a signed world axis (`+y`, `-z` …).
pub fn axis_name(v: DVec3) -> String {
    let a = snap_to_axis(v);
    let (sign, name) = if a.x != 0.0 {
        (a.x, "x")
    } else if a.y != 0.0 {
        (a.y, "y")
    } else {
        (a.z, "z")
    };
    format!("{}{name}", if sign < 0.0 { "-" } else { "+" })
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

/// How a rig is to be read: each `None` is detected.
#[derive(Clone, Copy, Debug, Default)]
pub struct RigOptions {
    pub units: Option<Units>,
    /// The world axis pointing from the feet to the head.
    pub up: Option<DVec3>,
    /// Keep the body root's horizontal travel.
    pub keep_root: bool,
}

/// A BVH file ready to render: joints, poses in mm, and how they were obtained.
#[derive(Clone, Debug)]
pub struct Rig {
    pub joints: Vec<RigJoint>,
    /// The unit the file was read in; where none gives a human height, the nearest
    /// one, and `units_fitted` says the figure was scaled to [`FITTED_HEIGHT_MM`].
    pub units: Units,
    /// Whether the unit was detected (not given).
    pub units_detected: bool,
    /// Whether no unit gave a human height, so the figure was scaled to 1.75 m.
    pub units_fitted: bool,
    /// Millimetres per file unit, as applied.
    pub mm_per_unit: f64,
    /// The figure's height in file units (its upright poses, along up).
    pub height_units: f64,
    /// The figure's height (mm).
    pub height_mm: f64,
    /// The joint that carries the body (the hips), below any dummy roots.
    pub body_root: usize,
    /// The up axis (a signed unit axis).
    pub up: DVec3,
    /// Where the up axis came from.
    pub up_source: &'static str,
    /// Horizontal walking direction over the clip, or the character's facing when it
    /// does not travel (unit vector).
    pub forward: DVec3,
    /// Whether `forward` is the travel direction (else the facing).
    pub travels: bool,
    /// Joint positions per frame (mm), the body root's travel removed unless kept.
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

fn has_position(j: &crate::bvh::BvhJoint) -> bool {
    j.channels.iter().any(|c| {
        matches!(
            c,
            Channel::Xposition | Channel::Yposition | Channel::Zposition
        )
    })
}

/// The joint that carries the body: from the file's root down, a joint with one
/// child joint is a dummy root (not the body) when that child moves on its own
/// (position channels) or is the named pelvis under an unnamed parent — a
/// `joint_Root` at the origin over the `Hips`, an `Armature` over `pelvis`.
fn find_body_root(bvh: &Bvh, joints: &[RigJoint]) -> usize {
    let mut r = 0;
    loop {
        let kids: Vec<usize> = (0..joints.len())
            .filter(|&c| joints[c].parent == Some(r) && !joints[c].end_site)
            .collect();
        let [c] = kids[..] else { return r };
        let named_pelvis_below = joints[c].role == Role::Pelvis && joints[r].role != Role::Pelvis;
        if has_position(&bvh.joints[c]) || named_pelvis_below {
            r = c;
        } else {
            return r;
        }
    }
}

/// Whether joint `j` is `root` or below it.
fn in_subtree(joints: &[RigJoint], root: usize, mut j: usize) -> bool {
    loop {
        if j == root {
            return true;
        }
        match joints[j].parent {
            Some(p) => j = p,
            None => return false,
        }
    }
}

/// The leaves below `root` grouped by the root's child they hang from, each
/// group's leaf farthest from the root (in pose `rest`).
fn limb_ends(joints: &[RigJoint], rest: &[DVec3], root: usize, body: &[usize]) -> Vec<usize> {
    let is_leaf = |j: usize| !joints.iter().any(|c| c.parent == Some(j));
    let branch = |mut j: usize| -> usize {
        while let Some(p) = joints[j].parent {
            if p == root {
                return j;
            }
            j = p;
        }
        j
    };
    let mut best: BTreeMap<usize, usize> = BTreeMap::new();
    for &j in body {
        if j == root || !is_leaf(j) {
            continue;
        }
        let d = (rest[j] - rest[root]).length();
        let e = best.entry(branch(j)).or_insert(j);
        if d > (rest[*e] - rest[root]).length() {
            *e = j;
        }
    }
    best.into_values().collect()
}

/// A pose's up axis: pelvis → head where the names say them; else the opposite
/// of the legs, the two limbs hanging from the body root whose directions agree
/// best; else Y (BVH's convention).
fn pose_up_axis(joints: &[RigJoint], rest: &[DVec3], root: usize, body: &[usize]) -> DVec3 {
    if let Some(h) = find(joints, Role::Head, Side::Centre) {
        let v = rest[h] - rest[root];
        if v.length_squared() > 0.0 {
            return snap_to_axis(v);
        }
    }
    let ends = limb_ends(joints, rest, root, body);
    let dir = |j: usize| (rest[j] - rest[root]).normalize_or_zero();
    let mut legs: Option<(f64, DVec3)> = None;
    for (i, &a) in ends.iter().enumerate() {
        for &b in &ends[i + 1..] {
            let c = dir(a).dot(dir(b));
            if c > 0.5 && legs.is_none_or(|(best, _)| c > best) {
                legs = Some((c, dir(a) + dir(b)));
            }
        }
    }
    match legs {
        Some((_, v)) if v.length_squared() > 0.0 => snap_to_axis(-v),
        _ => DVec3::Y,
    }
}

/// The up axis of the motion: the world axis nearest the mean direction from
/// the feet to the head (or neck) over the clip; None without those roles.
fn motion_up_axis(joints: &[RigJoint], raw: &[Vec<DVec3>], root: usize) -> Option<DVec3> {
    let top = find(joints, Role::Head, Side::Centre).or(find(joints, Role::Neck, Side::Centre))?;
    let feet: Vec<usize> = (0..joints.len())
        .filter(|&j| {
            !joints[j].end_site
                && joints[j].side != Side::Centre
                && matches!(joints[j].role, Role::Foot | Role::Toe)
                && in_subtree(joints, root, j)
        })
        .collect();
    if feet.is_empty() {
        return None;
    }
    let step = (raw.len() / 200).max(1);
    let mut sum = DVec3::ZERO;
    for p in raw.iter().step_by(step) {
        let base = feet.iter().map(|&j| p[j]).sum::<DVec3>() / feet.len() as f64;
        sum += (p[top] - base).normalize_or_zero();
    }
    (sum.length_squared() > 1e-6).then(|| snap_to_axis(sum))
}

impl Rig {
    /// Read a parsed BVH as a rig. `units` None: detected from the figure's height.
    /// `keep_root` false: the body root's horizontal travel is removed (the figure
    /// walks in place), its height and rotation kept.
    pub fn from_bvh(bvh: &Bvh, units: Option<Units>, keep_root: bool) -> Result<Rig> {
        Rig::from_bvh_with(
            bvh,
            &RigOptions {
                units,
                up: None,
                keep_root,
            },
        )
    }

    /// Read a parsed BVH as a rig (see [`RigOptions`]).
    pub fn from_bvh_with(bvh: &Bvh, opts: &RigOptions) -> Result<Rig> {
        let path = bvh.path.display();
        anyhow::ensure!(
            !bvh.frames.is_empty(),
            "{path}: the file has no frames (Frames: 0): nothing to render"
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
        let body_root = find_body_root(bvh, &joints);
        let moving = (0..=body_root)
            .any(|j| in_subtree(&joints, j, body_root) && has_position(&bvh.joints[j]));
        anyhow::ensure!(
            moving,
            "{path}:{}: the root joint {:?} has no position channels (Xposition Yposition Zposition), nor has any joint down to the body's root {:?}: \
             the figure's place in the world is unknown",
            bvh.root().line,
            bvh.root().name,
            bvh.joints[body_root].name
        );
        // Dummy roots are no part of the body.
        for j in 0..joints.len() {
            if !in_subtree(&joints, body_root, j) {
                joints[j].role = Role::Other;
                joints[j].side = Side::Centre;
            }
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
        if joints[body_root].role == Role::Other {
            joints[body_root].role = Role::Pelvis;
        }
        let body: Vec<usize> = (0..joints.len())
            .filter(|&j| in_subtree(&joints, body_root, j))
            .collect();
        let file: Vec<Vec<DVec3>> = (0..bvh.frames.len()).map(|f| bvh.positions(f)).collect();
        for (f, p) in file.iter().enumerate() {
            anyhow::ensure!(
                p.iter()
                    .all(|v| v.is_finite() && v.abs().max_element() < 1e9),
                "{path}: frame {f}: the joint positions overflow (values too large)"
            );
        }
        // The figure's shape is read in its first frame, not the rest pose, which
        // may lie flat or hold every bone on one line (bone-local X rests).
        let shape = &file[0];
        let shape_up = pose_up_axis(&joints, shape, body_root, &body);
        topology::fill_roles(&mut joints, shape, body_root, &body, shape_up);
        let (up, up_source) = match opts.up {
            Some(u) => (u, "--up"),
            None => match motion_up_axis(&joints, &file, body_root) {
                Some(u) => (u, "feet to head over the clip"),
                None => (shape_up, "the first frame's shape"),
            },
        };
        // The figure's height: the body's extent along up over the clip (a rest
        // pose may lie flat or hold its bones on one line).
        let step = (file.len() / 200).max(1);
        let mut extents: Vec<f64> = file
            .iter()
            .step_by(step)
            .map(|p| {
                let (lo, hi) = body.iter().fold((f64::MAX, f64::MIN), |(lo, hi), &j| {
                    (lo.min(p[j].dot(up)), hi.max(p[j].dot(up)))
                });
                hi - lo
            })
            .collect();
        extents.sort_by(f64::total_cmp);
        // The upper tenth: the most upright poses (a run's flight and a walk's
        // bent knees make the body shorter, never taller).
        let height = extents[(0.9 * (extents.len() - 1) as f64) as usize];
        anyhow::ensure!(
            height.is_finite() && height > 0.0,
            "{path}: the figure has no height along its up axis {}: cannot size it",
            axis_name(up)
        );
        let units_detected = opts.units.is_none();
        let fitting = Units::fitting(height);
        let units = opts
            .units
            .or(fitting)
            .unwrap_or_else(|| Units::detect(height));
        let units_fitted = opts.units.is_none() && fitting.is_none();
        let scale = if units_fitted {
            FITTED_HEIGHT_MM / height
        } else {
            units.mm()
        };
        let raw: Vec<Vec<DVec3>> = file
            .into_iter()
            .map(|p| p.into_iter().map(|v| v * scale).collect())
            .collect();
        let flat = |v: DVec3| v - up * v.dot(up);
        let r = body_root;
        let travel = flat(raw[raw.len() - 1][r] - raw[0][r]);
        let travels = travel.length() > 0.25 * height * scale;
        let forward = if travels {
            travel.normalize()
        } else {
            facing(&joints, &raw, up)
        };
        let shifts: Vec<DVec3> = raw
            .iter()
            .map(|p| {
                if opts.keep_root {
                    DVec3::ZERO
                } else {
                    flat(p[r])
                }
            })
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
            units_fitted,
            mm_per_unit: scale,
            height_units: height,
            height_mm: height * scale,
            body_root,
            up,
            up_source,
            forward,
            travels,
            poses,
            shifts,
            frame_time: bvh.frame_time,
            h36m: h36m_map.is_some(),
        })
    }

    /// How the unit was found, for people: `cm (from its height)`, `m (--units)`,
    /// `none fits (figure 25.3 units tall); scaled to 1.75 m`.
    pub fn units_note(&self) -> String {
        if self.units_fitted {
            format!(
                "none fits (figure {:.1} units tall); scaled to {:.2} m",
                self.height_units,
                FITTED_HEIGHT_MM / 1000.0
            )
        } else if self.units_detected {
            format!("{} (from its height)", self.units.name())
        } else {
            format!("{} (--units)", self.units.name())
        }
    }

    /// The unit's name in manifests: `fitted` where the figure was scaled.
    pub fn units_name(&self) -> &'static str {
        if self.units_fitted {
            "fitted"
        } else {
            self.units.name()
        }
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
        build_body(
            &self.joints,
            &self.poses[0],
            self.height_mm,
            self.up,
            self.body_root,
        )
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

    /// Per frame, the height (mm, along up) of one side's foot: the lowest of its
    /// foot and toe joints and their End Sites.
    fn foot_height(&self, side: Side) -> Option<Vec<f64>> {
        let (l, r) = self.feet()?;
        let is_foot = |j: usize| {
            let f = |k: usize| matches!(self.joints[k].role, Role::Foot | Role::Toe);
            self.joints[j].side == side
                && (f(j) || (self.joints[j].end_site && self.joints[j].parent.is_some_and(f)))
        };
        let mut parts: Vec<usize> = (0..self.joints.len()).filter(|&j| is_foot(j)).collect();
        if parts.is_empty() {
            parts.push(if side == Side::Left { l } else { r });
        }
        Some(
            self.poses
                .iter()
                .map(|p| {
                    parts
                        .iter()
                        .map(|&j| p[j].dot(self.up))
                        .fold(f64::INFINITY, f64::min)
                })
                .collect(),
        )
    }

    /// The gait cycle (first right-foot contact, period in frames); see
    /// [`Rig::gait_cycle`].
    pub fn cycle(&self) -> Option<(usize, f64)> {
        self.gait_cycle().map(|c| (c.start, c.period))
    }

    /// The gait cycle of the steadiest walking stretch, from the right foot's
    /// contacts with the local floor (see [`steady_cycle`]).
    pub fn gait_cycle(&self) -> Option<GaitCycle> {
        let fps = 1.0 / self.frame_time;
        let (l, r) = self.feet()?;
        let of_foot = |side: Side, fallback: usize| -> Option<GaitCycle> {
            let height = self.foot_height(side)?;
            // The foot's horizontal speed over the ground (travel included), where
            // the figure travels: a planted foot stands still, whatever the floor.
            let speed = self.travels.then(|| {
                let j = find(&self.joints, Role::Foot, side).unwrap_or(fallback);
                let up = self.up;
                let world = |f: usize| self.poses[f][j] + self.shifts[f];
                let n = self.poses.len();
                (0..n)
                    .map(|f| {
                        let (a, b) = (f.saturating_sub(1), (f + 1).min(n - 1));
                        let d = world(b) - world(a);
                        (d - up * d.dot(up)).length() * fps / (b - a).max(1) as f64
                    })
                    .collect::<Vec<f64>>()
            });
            let mut c = steady_cycle(&height, speed.as_deref(), fps, self.height_mm)?;
            if self.travels {
                // Of a travelling clip, only strides that carry the body forward
                // (by a quarter of its height; a walking stride is ~0.8) are the
                // walk: dance steps and turns on the spot are not.
                let root = |f: usize| {
                    let p = self.poses[f][self.body_root] + self.shifts[f];
                    p - self.up * p.dot(self.up)
                };
                c = steady_cycle_where(&height, speed.as_deref(), fps, self.height_mm, |a, b| {
                    (root(b) - root(a)).length() >= 0.25 * self.height_mm
                })
                .unwrap_or(c);
            }
            Some(c)
        };
        // The right foot's cycle, unless the left one shows more of the walk (a
        // short clip may hold two contacts of one foot only).
        match (of_foot(Side::Right, r), of_foot(Side::Left, l)) {
            (Some(a), Some(b)) if b.cycles > a.cycles => Some(b),
            (None, b) => b,
            (a, _) => a,
        }
    }
}

/// A gait cycle found in a clip: the first contact of one foot (the right, unless
/// the left shows more cycles) in its steadiest walking stretch, the period
/// (frames) and the stretch `[start, end)`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct GaitCycle {
    pub start: usize,
    pub period: f64,
    pub stretch: [usize; 2],
    /// Whole cycles in the stretch.
    pub cycles: usize,
}

/// Human gait cycles last 0.6 to 3 s (a brisk walk ~1 s, a slow old walk ~2 s; a
/// run is shorter, down to ~0.6 s).
const CYCLE_SECONDS: std::ops::RangeInclusive<f64> = 0.5..=3.0;

/// The gait cycle from one foot's height per frame and, where the figure travels,
/// its horizontal speed over the ground. With speeds, the foot is planted below
/// 20 % of its swing speed (the 90th percentile) and in the air above 50 %: the
/// floor's height does not matter at all. Without (a walk in place), heights are
/// taken above the foot's own local floor (its lowest point within a second either
/// side), so a sloping or drifting floor does not matter: planted within 15 % of
/// its swing height, in the air above 35 %. A contact starts where the foot is
/// planted after being in the air. Of the intervals between
/// contacts, the longest run of steady ones (a human cycle length, the longest at
/// most 1.3 times the shortest) is the walking stretch; its median is the period.
pub fn steady_cycle(
    height: &[f64],
    speed: Option<&[f64]>,
    fps: f64,
    height_mm: f64,
) -> Option<GaitCycle> {
    steady_cycle_where(height, speed, fps, height_mm, |_, _| true)
}

/// [`steady_cycle`] over the contact intervals `(a, b)` that `keep` accepts.
pub fn steady_cycle_where(
    height: &[f64],
    speed: Option<&[f64]>,
    fps: f64,
    height_mm: f64,
    keep: impl Fn(usize, usize) -> bool,
) -> Option<GaitCycle> {
    let n = height.len();
    if n < 4 || !fps.is_finite() || fps <= 0.0 || speed.is_some_and(|s| s.len() != n) {
        return None;
    }
    let w = (fps.round() as usize).max(1);
    let floor = running_min(height, w);
    let rel: Vec<f64> = (0..n).map(|i| height[i] - floor[i]).collect();
    if rel
        .iter()
        .chain(speed.unwrap_or(&[]))
        .any(|v| !v.is_finite())
    {
        return None;
    }
    let p90 = |v: &[f64]| {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        s[(0.9 * (s.len() - 1) as f64) as usize]
    };
    let swing = p90(&rel);
    // Feet that never leave the floor by 1.5 % of the figure's height do not walk.
    if swing <= 0.015 * height_mm.max(1.0) {
        return None;
    }
    let swing_speed = speed.map(p90).unwrap_or(0.0);
    let planted = |i: usize| match speed {
        Some(s) => s[i] <= 0.2 * swing_speed,
        None => rel[i] <= 0.15 * swing,
    };
    let in_air = |i: usize| match speed {
        Some(s) => s[i] > 0.5 * swing_speed,
        None => rel[i] > 0.35 * swing,
    };
    let mut onsets = Vec::new();
    let mut airborne = false;
    for i in 0..n {
        if in_air(i) {
            airborne = true;
        } else if airborne && planted(i) {
            onsets.push(i);
            airborne = false;
        }
    }
    let d: Vec<f64> = onsets.windows(2).map(|w| (w[1] - w[0]) as f64).collect();
    let ok = |x: f64| CYCLE_SECONDS.contains(&(x / fps));
    let median = |v: &[f64]| {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        let m = s.len();
        if m % 2 == 1 {
            s[m / 2]
        } else {
            0.5 * (s[m / 2 - 1] + s[m / 2])
        }
    };
    // (first interval, intervals, spread)
    let mut best: Option<(usize, usize, f64)> = None;
    for i in 0..d.len() {
        for j in i..d.len() {
            let run = &d[i..=j];
            if !ok(d[j]) || !keep(onsets[j], onsets[j + 1]) {
                break;
            }
            let (lo, hi) = run
                .iter()
                .fold((f64::MAX, f64::MIN), |(l, h), &x| (l.min(x), h.max(x)));
            let spread = hi / lo;
            if spread > 1.3 {
                break;
            }
            let better = best
                .is_none_or(|(_, len, sp)| run.len() > len || (run.len() == len && spread < sp));
            if better {
                best = Some((i, run.len(), spread));
            }
        }
    }
    let (i, len, _) = best?;
    let period = median(&d[i..i + len]);
    Some(GaitCycle {
        start: onsets[i],
        period,
        stretch: [onsets[i], onsets[i + len]],
        cycles: len,
    })
}

/// The minimum of `v` over `[i − w, i + w]` for every `i`.
fn running_min(v: &[f64], w: usize) -> Vec<f64> {
    // Block-wise prefix/suffix minima: linear in the length whatever `w`.
    let n = v.len();
    let b = 2 * w + 1;
    let mut pre = v.to_vec();
    let mut suf = v.to_vec();
    for i in 1..n {
        if i % b != 0 {
            pre[i] = pre[i].min(pre[i - 1]);
        }
    }
    for i in (0..n.saturating_sub(1)).rev() {
        if (i + 1) % b != 0 {
            suf[i] = suf[i].min(suf[i + 1]);
        }
    }
    (0..n)
        .map(|i| {
            let lo = i.saturating_sub(w);
            let hi = (i + w).min(n - 1);
            suf[lo].min(pre[hi])
        })
        .collect()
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
            // CMU's ASF names
            ("lfemur", Side::Left, Role::Thigh),
            ("rtibia", Side::Right, Role::Shin),
            ("lfoot", Side::Left, Role::Foot),
            ("rtoes", Side::Right, Role::Toe),
            ("lhumerus", Side::Left, Role::UpperArm),
            ("rradius", Side::Right, Role::Forearm),
            ("lwrist", Side::Left, Role::Hand),
            ("lclavicle", Side::Left, Role::Clavicle),
            ("rhipjoint", Side::Right, Role::HipBone),
            ("lowerback", Side::Centre, Role::Spine),
            ("thorax", Side::Centre, Role::Spine),
            ("upperneck", Side::Centre, Role::Neck),
            ("lowerneck", Side::Centre, Role::Neck),
            // The game-studio scheme
            ("UpperLeg_L", Side::Left, Role::Thigh),
            ("LowerLeg_R", Side::Right, Role::Shin),
            ("LowerArm_L", Side::Left, Role::Forearm),
            ("Toes_R", Side::Right, Role::Toe),
            // Poser/DAZ (`Shoulder` is corrected to the upper arm by the collar)
            ("Abdomen", Side::Centre, Role::Spine),
            ("RightHip", Side::Right, Role::Thigh),
            ("RightAnkle", Side::Right, Role::Foot),
            ("RightWrist", Side::Right, Role::Hand),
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
    fn no_unit_fits_a_cmu_figure() {
        assert_eq!(Units::fitting(172.0), Some(Units::Cm));
        assert_eq!(Units::fitting(68.0), Some(Units::Inch));
        // CMU's own units: 25 in would be 0.64 m, 25 cm 0.25 m.
        assert_eq!(Units::fitting(25.0), None);
        assert_eq!(Units::fitting(30.1), None);
    }

    #[test]
    fn up_axis_names() {
        assert_eq!(parse_up("z").unwrap(), DVec3::Z);
        assert_eq!(parse_up("-y").unwrap(), -DVec3::Y);
        assert_eq!(parse_up("+x").unwrap(), DVec3::X);
        assert!(parse_up("up")
            .unwrap_err()
            .to_string()
            .contains("--up \"up\""));
        assert_eq!(axis_name(-DVec3::Z), "-z");
    }

    /// A foot stepping every `period` frames, on a floor rising by `drift` (mm)
    /// over the clip.
    fn stepping(n: usize, period: f64, drift: f64) -> Vec<f64> {
        (0..n)
            .map(|i| {
                let ph = (i as f64 / period).fract();
                let swing = if ph > 0.6 {
                    ((ph - 0.6) / 0.4 * std::f64::consts::PI).sin()
                } else {
                    0.0
                };
                swing * 120.0 + drift * i as f64 / n as f64
            })
            .collect()
    }

    #[test]
    fn cycle_holds_on_a_rising_floor_at_120_fps() {
        // 130 mm of floor rise, 120 fps, a 1.1 s cycle.
        let h = stepping(700, 132.0, 130.0);
        let c = steady_cycle(&h, None, 120.0, 1700.0).unwrap();
        assert!((c.period - 132.0).abs() <= 2.0, "{c:?}");
        assert!(c.cycles >= 3, "{c:?}");
    }

    #[test]
    fn cycle_of_the_steadiest_stretch() {
        // Quick shuffling steps, then a steady walk, then standing still.
        let mut h = stepping(200, 45.0, 0.0);
        h.extend(stepping(600, 140.0, 0.0));
        h.extend(vec![0.0; 500]);
        let c = steady_cycle(&h, None, 120.0, 1700.0).unwrap();
        assert!((c.period - 140.0).abs() <= 2.0, "{c:?}");
        // It starts at the walk's first contact (the last shuffle's, at 180, is
        // one long step before the walk's second) and ends before the stillness.
        assert!(
            (170..=340).contains(&c.start) && c.stretch[1] <= 800,
            "{c:?}"
        );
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
