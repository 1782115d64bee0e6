//! The body built around the skeleton for depth rendering: capsules around the
//! bones, an ellipsoid for the head and one for the torso, so that the depth maps
//! read as a person rather than a stick figure.
//!
//! The body is described in terms of joints ([`BodySpec`]), so that both
//! renderers (the built-in ray caster and Blender) build exactly the same solids
//! from their own joint positions; [`BodySpec::primitives`] turns one pose into
//! world-space solids, which the built-in renderer intersects analytically.

use glam::{DMat3, DVec3};
use motion::skeleton::{joint_index, JOINT_NAMES, NUM_JOINTS};
use serde::{Deserialize, Serialize};

/// A point given by two joints: `a + t·(b − a)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JointPoint {
    pub a: String,
    pub b: String,
    pub t: f64,
}

/// One solid of the body, in terms of joints (names as in the skeleton sheet).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum PartSpec {
    /// The set of points within `radius` of the segment `from`–`to`.
    Capsule {
        name: String,
        from: String,
        to: String,
        radius: f64,
    },
    /// An ellipsoid centred at `center`; its `up` axis follows `up_from → up_to`,
    /// its lateral axis follows `side_from → side_to` made orthogonal to `up`,
    /// the third axis completes a right-handed frame. `radii` = [lateral, up, third].
    Ellipsoid {
        name: String,
        center: JointPoint,
        up_from: String,
        up_to: String,
        side_from: String,
        side_to: String,
        radii: [f64; 3],
    },
}

/// The whole body: the solids, in millimetres.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BodySpec {
    pub parts: Vec<PartSpec>,
}

/// A world-space solid of one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Primitive {
    Capsule {
        a: DVec3,
        b: DVec3,
        radius: f64,
    },
    /// `axes` columns are the three semi-axis vectors (orthogonal, lengths = radii).
    Ellipsoid {
        center: DVec3,
        axes: DMat3,
    },
}

fn capsule(name: &str, from: &str, to: &str, radius: f64) -> PartSpec {
    PartSpec::Capsule {
        name: name.into(),
        from: from.into(),
        to: to.into(),
        radius,
    }
}

impl BodySpec {
    /// An adult of average build on the Human3.6M skeleton (radii in mm).
    pub fn h36m_default() -> Self {
        let mut parts = vec![
            PartSpec::Ellipsoid {
                name: "torso".into(),
                center: JointPoint {
                    a: "Hips".into(),
                    b: "Neck".into(),
                    t: 0.45,
                },
                up_from: "Hips".into(),
                up_to: "Neck".into(),
                side_from: "RightArm".into(),
                side_to: "LeftArm".into(),
                radii: [165.0, 290.0, 115.0],
            },
            PartSpec::Ellipsoid {
                name: "head".into(),
                center: JointPoint {
                    a: "Head".into(),
                    b: "HeadSite".into(),
                    t: 0.35,
                },
                up_from: "Head".into(),
                up_to: "HeadSite".into(),
                side_from: "RightArm".into(),
                side_to: "LeftArm".into(),
                radii: [78.0, 112.0, 98.0],
            },
            capsule("pelvis", "RightUpLeg", "LeftUpLeg", 95.0),
            capsule("shoulders", "RightArm", "LeftArm", 58.0),
            capsule("neck", "Spine1", "Head", 50.0),
        ];
        for side in ["Left", "Right"] {
            let j = |n: &str| format!("{side}{n}");
            let n = |p: &str| format!("{}_{}", side.to_lowercase(), p);
            parts.push(capsule(&n("thigh"), &j("UpLeg"), &j("Leg"), 72.0));
            parts.push(capsule(&n("shin"), &j("Leg"), &j("Foot"), 52.0));
            parts.push(capsule(&n("foot"), &j("Foot"), &j("ToeBase"), 42.0));
            parts.push(capsule(&n("toes"), &j("ToeBase"), &j("ToeSite"), 30.0));
            parts.push(capsule(&n("upper_arm"), &j("Arm"), &j("ForeArm"), 45.0));
            parts.push(capsule(&n("forearm"), &j("ForeArm"), &j("Hand"), 37.0));
            parts.push(capsule(&n("hand"), &j("Hand"), &j("WristEnd"), 33.0));
        }
        BodySpec { parts }
    }

    /// Every joint name the body refers to must exist in the skeleton.
    pub fn validate(&self) -> anyhow::Result<()> {
        let names: Vec<String> = JOINT_NAMES.iter().map(|n| n.to_string()).collect();
        self.validate_names(&names)
    }

    /// Every joint name the body refers to must be one of `names`.
    pub fn validate_names(&self, names: &[String]) -> anyhow::Result<()> {
        for part in &self.parts {
            for name in part.joint_names() {
                if !names.iter().any(|n| n == name) {
                    let shown: Vec<&str> = names.iter().take(40).map(String::as_str).collect();
                    anyhow::bail!(
                        "body part {:?}: unknown joint {name:?} (known: {}{})",
                        part.name(),
                        shown.join(", "),
                        if names.len() > 40 { ", …" } else { "" }
                    );
                }
            }
        }
        Ok(())
    }

    /// The solids of one pose (joint positions in mm, skeleton order).
    pub fn primitives(&self, pose: &[DVec3; NUM_JOINTS]) -> Vec<Primitive> {
        self.primitives_by(|name| pose[joint_index(name).expect("validated joint name")])
    }

    /// The solids of one pose of a rig whose joints are `names` (validated).
    pub(crate) fn primitives_named(&self, names: &[String], pose: &[DVec3]) -> Vec<Primitive> {
        let index: std::collections::HashMap<&str, usize> = names
            .iter()
            .enumerate()
            .map(|(i, n)| (n.as_str(), i))
            .collect();
        self.primitives_by(|name| pose[index[name]])
    }

    fn primitives_by(&self, p: impl Fn(&str) -> DVec3) -> Vec<Primitive> {
        self.parts
            .iter()
            .map(|part| match part {
                PartSpec::Capsule {
                    from, to, radius, ..
                } => Primitive::Capsule {
                    a: p(from),
                    b: p(to),
                    radius: *radius,
                },
                PartSpec::Ellipsoid {
                    center,
                    up_from,
                    up_to,
                    side_from,
                    side_to,
                    radii,
                    ..
                } => {
                    let c = p(&center.a).lerp(p(&center.b), center.t);
                    let (side, up, third) =
                        orthonormal_frame(p(up_to) - p(up_from), p(side_to) - p(side_from));
                    Primitive::Ellipsoid {
                        center: c,
                        axes: DMat3::from_cols(side * radii[0], up * radii[1], third * radii[2]),
                    }
                }
            })
            .collect()
    }
}

/// A right-handed orthonormal frame (side, up, third) with `up` along `up_dir` and
/// `side` the part of `side_dir` orthogonal to it. Degenerate inputs fall back to
/// a fixed axis, so a bad pose still renders instead of producing NaNs.
pub(crate) fn orthonormal_frame(up_dir: DVec3, side_dir: DVec3) -> (DVec3, DVec3, DVec3) {
    let up = up_dir.try_normalize().unwrap_or(DVec3::Y);
    let mut side = side_dir - up * side_dir.dot(up);
    if side.length_squared() < 1e-12 {
        side = up.any_orthonormal_vector();
    }
    let side = side.normalize();
    let third = side.cross(up);
    (side, up, third)
}

impl PartSpec {
    pub fn name(&self) -> &str {
        match self {
            PartSpec::Capsule { name, .. } | PartSpec::Ellipsoid { name, .. } => name,
        }
    }

    pub fn joint_names(&self) -> Vec<&str> {
        match self {
            PartSpec::Capsule { from, to, .. } => vec![from, to],
            PartSpec::Ellipsoid {
                center,
                up_from,
                up_to,
                side_from,
                side_to,
                ..
            } => vec![&center.a, &center.b, up_from, up_to, side_from, side_to],
        }
    }
}

impl Primitive {
    /// Axis-aligned bounds (min, max) of the solid.
    pub fn bounds(&self) -> (DVec3, DVec3) {
        match *self {
            Primitive::Capsule { a, b, radius } => {
                let r = DVec3::splat(radius);
                (a.min(b) - r, a.max(b) + r)
            }
            Primitive::Ellipsoid { center, axes } => {
                // Half-extent along world axis i: the length of row i of `axes`.
                let e = DVec3::new(
                    axes.row(0).length(),
                    axes.row(1).length(),
                    axes.row(2).length(),
                );
                (center - e, center + e)
            }
        }
    }

    /// Bounds of the solid projected on `axis` (a unit vector): (min, max) of `x·axis`.
    pub(crate) fn extent_along(&self, axis: DVec3) -> (f64, f64) {
        match *self {
            Primitive::Capsule { a, b, radius } => {
                let (da, db) = (a.dot(axis), b.dot(axis));
                (da.min(db) - radius, da.max(db) + radius)
            }
            Primitive::Ellipsoid { center, axes } => {
                let c = center.dot(axis);
                let h = (axes.transpose() * axis).length();
                (c - h, c + h)
            }
        }
    }

    /// The first intersection `t ≥ 0` of the ray `o + t·d` (`d` a unit vector).
    pub fn intersect(&self, o: DVec3, d: DVec3) -> Option<f64> {
        match *self {
            Primitive::Capsule { a, b, radius } => ray_capsule(o, d, a, b, radius),
            Primitive::Ellipsoid { center, axes } => ray_ellipsoid(o, d, center, axes),
        }
    }
}

/// Smallest root ≥ 0 of `t² + 2·h·t + c = 0`.
fn first_root(h: f64, c: f64) -> Option<f64> {
    let disc = h * h - c;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    [-h - s, -h + s].into_iter().find(|&t| t >= 0.0)
}

fn ray_sphere(o: DVec3, d: DVec3, c: DVec3, r: f64) -> Option<f64> {
    let oc = o - c;
    first_root(oc.dot(d), oc.length_squared() - r * r)
}

/// A capsule is the union of two end spheres and a finite cylinder, so its first
/// hit is the nearest of their first hits.
pub(crate) fn ray_capsule(o: DVec3, d: DVec3, a: DVec3, b: DVec3, r: f64) -> Option<f64> {
    let mut best = ray_sphere(o, d, a, r);
    let mut take = |t: Option<f64>| {
        if let Some(t) = t {
            if best.is_none_or(|b| t < b) {
                best = Some(t);
            }
        }
    };
    take(ray_sphere(o, d, b, r));
    let axis = b - a;
    let len = axis.length();
    if len > 1e-9 {
        let u = axis / len;
        // Components orthogonal to the axis: |oc⊥ + t·d⊥|² = r².
        let oc = o - a;
        let oc_p = oc - u * oc.dot(u);
        let d_p = d - u * d.dot(u);
        let qa = d_p.length_squared();
        if qa > 1e-12 {
            let h = oc_p.dot(d_p) / qa;
            let c = (oc_p.length_squared() - r * r) / qa;
            let disc = h * h - c;
            if disc >= 0.0 {
                let s = disc.sqrt();
                for t in [-h - s, -h + s] {
                    let along = (oc + d * t).dot(u);
                    if t >= 0.0 && (0.0..=len).contains(&along) {
                        take(Some(t));
                        break;
                    }
                }
            }
        }
    }
    best
}

/// In the ellipsoid's own frame it is the unit sphere; `t` is the same in both.
pub(crate) fn ray_ellipsoid(o: DVec3, d: DVec3, center: DVec3, axes: DMat3) -> Option<f64> {
    let inv = axes.inverse();
    let o2 = inv * (o - center);
    let d2 = inv * d;
    let qa = d2.length_squared();
    if qa < 1e-18 || !qa.is_finite() {
        return None;
    }
    first_root(o2.dot(d2) / qa, (o2.length_squared() - 1.0) / qa)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn capsule_hits_side_and_caps() {
        let a = DVec3::ZERO;
        let b = DVec3::new(0.0, 0.0, 10.0);
        // Side: ray along -x from x=10 at z=5 hits the cylinder at x=2.
        let t = ray_capsule(DVec3::new(10.0, 0.0, 5.0), -DVec3::X, a, b, 2.0).unwrap();
        assert!((t - 8.0).abs() < 1e-9);
        // Beyond the end, within the cap: hits the sphere around b.
        let t = ray_capsule(DVec3::new(10.0, 0.0, 11.0), -DVec3::X, a, b, 2.0).unwrap();
        assert!((t - (10.0 - 3f64.sqrt())).abs() < 1e-9);
        // Along the axis: hits the cap at z = 12.
        let t = ray_capsule(DVec3::new(0.0, 0.0, 20.0), -DVec3::Z, a, b, 2.0).unwrap();
        assert!((t - 8.0).abs() < 1e-9);
        assert!(ray_capsule(DVec3::new(10.0, 3.0, 5.0), -DVec3::X, a, b, 2.0).is_none());
    }

    #[test]
    fn ellipsoid_hit_uses_the_right_radius() {
        let axes = DMat3::from_cols(DVec3::X * 1.0, DVec3::Y * 2.0, DVec3::Z * 3.0);
        let t = ray_ellipsoid(DVec3::new(0.0, 0.0, 10.0), -DVec3::Z, DVec3::ZERO, axes).unwrap();
        assert!((t - 7.0).abs() < 1e-9);
        let t = ray_ellipsoid(DVec3::new(0.0, 10.0, 0.0), -DVec3::Y, DVec3::ZERO, axes).unwrap();
        assert!((t - 8.0).abs() < 1e-9);
        let p = Primitive::Ellipsoid {
            center: DVec3::ZERO,
            axes,
        };
        assert_eq!(p.extent_along(DVec3::Z), (-3.0, 3.0));
    }

    #[test]
    fn default_body_is_valid() {
        BodySpec::h36m_default().validate().unwrap();
        let bad = BodySpec {
            parts: vec![capsule("x", "Hips", "Nose", 1.0)],
        };
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("Nose"), "{e}");
    }
}
