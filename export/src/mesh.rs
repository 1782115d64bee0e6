//! The depth renderer's body ([`BodySpec::h36m_default`]) as a triangle mesh for
//! glTF skinning: one rigid piece per part, each vertex following one joint.

use crate::body::{BodySpec, PartSpec, Primitive};
use crate::gltf::METRES_PER_MM;
use crate::skeletal::{has_children, rest_positions};
use glam::{DMat3, DVec3};
use motion::fk::Pose;
use motion::skeleton::{joint_index, PARENTS};

/// A triangle mesh (metres) whose vertices each follow one joint.
#[derive(Clone, Debug, Default)]
pub struct BodyMesh {
    pub positions: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    pub joints: Vec<u8>,
    pub indices: Vec<u32>,
}

fn push_capsule(mesh: &mut BodyMesh, a: DVec3, b: DVec3, r: f64, joint: u8) {
    const SEGMENTS: usize = 12;
    const RINGS: usize = 3;
    let axis = b - a;
    let u = if axis.length() > 1e-12 {
        axis.normalize()
    } else {
        DVec3::Y
    };
    let v = u.any_orthonormal_vector();
    let w = u.cross(v);
    let base = mesh.positions.len() as u32;
    let mut push = |p: DVec3, n: DVec3| {
        mesh.positions.push(p.as_vec3().to_array());
        mesh.normals.push(n.normalize().as_vec3().to_array());
        mesh.joints.push(joint);
    };
    push(a - u * r, -u);
    let half = std::f64::consts::FRAC_PI_2;
    // Rings from the bottom pole up: RINGS on the lower cap (the last one at `a`),
    // RINGS on the upper cap (the first one at `b`).
    let mut rings: Vec<(DVec3, f64, f64)> = Vec::new(); // (centre, radius factor, axial normal)
    for k in 1..=RINGS {
        let th = k as f64 * half / RINGS as f64;
        rings.push((a - u * (r * th.cos()), th.sin(), -th.cos()));
    }
    for k in 0..RINGS {
        let ph = k as f64 * half / RINGS as f64;
        rings.push((b + u * (r * ph.sin()), ph.cos(), ph.sin()));
    }
    for &(c, rad, ax) in &rings {
        for s in 0..SEGMENTS {
            let ang = s as f64 * std::f64::consts::TAU / SEGMENTS as f64;
            let radial = v * ang.cos() + w * ang.sin();
            push(c + radial * (r * rad), radial * rad + u * ax);
        }
    }
    push(b + u * r, u);
    let ring = |i: usize, s: usize| base + 1 + (i * SEGMENTS + s % SEGMENTS) as u32;
    let top = base + 1 + (rings.len() * SEGMENTS) as u32;
    for s in 0..SEGMENTS {
        mesh.indices.extend([base, ring(0, s + 1), ring(0, s)]);
    }
    for i in 0..rings.len() - 1 {
        for s in 0..SEGMENTS {
            mesh.indices
                .extend([ring(i, s), ring(i, s + 1), ring(i + 1, s + 1)]);
            mesh.indices
                .extend([ring(i, s), ring(i + 1, s + 1), ring(i + 1, s)]);
        }
    }
    let last = rings.len() - 1;
    for s in 0..SEGMENTS {
        mesh.indices.extend([top, ring(last, s), ring(last, s + 1)]);
    }
}

/// A UV sphere mapped through `axes` (columns: the semi-axes) around `center`;
/// normals through the inverse transpose, so they stay perpendicular.
fn push_ellipsoid(mesh: &mut BodyMesh, center: DVec3, axes: DMat3, joint: u8) {
    const SEGMENTS: usize = 16;
    const RINGS: usize = 8;
    let normal_map = axes.inverse().transpose();
    let base = mesh.positions.len() as u32;
    let mut push = |u: DVec3| {
        mesh.positions
            .push((center + axes * u).as_vec3().to_array());
        mesh.normals
            .push((normal_map * u).normalize().as_vec3().to_array());
        mesh.joints.push(joint);
    };
    // The poles on the up axis (the second column), rings in between.
    push(-DVec3::Y);
    for k in 1..RINGS {
        let th = std::f64::consts::PI * k as f64 / RINGS as f64;
        for s in 0..SEGMENTS {
            let ang = s as f64 * std::f64::consts::TAU / SEGMENTS as f64;
            push(DVec3::new(
                th.sin() * ang.cos(),
                -th.cos(),
                -th.sin() * ang.sin(),
            ));
        }
    }
    push(DVec3::Y);
    let ring = |i: usize, s: usize| base + 1 + (i * SEGMENTS + s % SEGMENTS) as u32;
    let top = base + 1 + ((RINGS - 1) * SEGMENTS) as u32;
    for s in 0..SEGMENTS {
        mesh.indices.extend([base, ring(0, s + 1), ring(0, s)]);
    }
    for i in 0..RINGS - 2 {
        for s in 0..SEGMENTS {
            mesh.indices
                .extend([ring(i, s), ring(i, s + 1), ring(i + 1, s + 1)]);
            mesh.indices
                .extend([ring(i, s), ring(i + 1, s + 1), ring(i + 1, s)]);
        }
    }
    for s in 0..SEGMENTS {
        mesh.indices
            .extend([top, ring(RINGS - 2, s), ring(RINGS - 2, s + 1)]);
    }
}

/// `j` and its ancestors, nearest first.
fn ancestry(mut j: usize) -> Vec<usize> {
    let mut v = vec![j];
    while let Some(p) = PARENTS[j] {
        v.push(p);
        j = p;
    }
    v
}

/// The joint a part's vertices follow. A bone's capsule follows the joint that
/// moves the bone; a part along a chain (one defining joint above the other, as
/// torso and neck) the chain's joint nearest its centre (ties within 1 mm: the
/// higher one); a part across two branches (pelvis, shoulders) the joint where
/// they meet.
fn part_joint(part: &PartSpec, rest: &Pose) -> usize {
    let index = |n: &str| joint_index(n).expect("validated joint name");
    let (a, b, centre) = match part {
        PartSpec::Capsule { from, to, .. } => {
            let (a, b) = (index(from), index(to));
            (a, b, (rest[a] + rest[b]) * 0.5)
        }
        PartSpec::Ellipsoid {
            center,
            up_from,
            up_to,
            ..
        } => (
            index(up_from),
            index(up_to),
            rest[index(&center.a)].lerp(rest[index(&center.b)], center.t),
        ),
    };
    let (ua, ub) = (ancestry(a), ancestry(b));
    let (top, below) = if ub.contains(&a) {
        (a, ub)
    } else if ua.contains(&b) {
        (b, ua)
    } else {
        return *ua.iter().find(|j| ub.contains(j)).expect("one tree");
    };
    // The chain from `top` down, joints with a child only (leaves carry no rotation).
    let mut chain: Vec<usize> = below
        .into_iter()
        .take_while(|&j| j != top)
        .chain([top])
        .filter(|&j| has_children(j))
        .collect();
    chain.reverse();
    let mut best = chain[0];
    for &j in &chain[1..] {
        if rest[j].distance(centre) < rest[best].distance(centre) - 1.0 {
            best = j;
        }
    }
    best
}

/// The depth renderer's body ([`BodySpec::h36m_default`]) in the rest pose
/// (metres), one rigid piece per part.
pub(crate) fn body_mesh() -> BodyMesh {
    let rest = rest_positions();
    let body = BodySpec::h36m_default();
    let mut mesh = BodyMesh::default();
    for (part, solid) in body.parts.iter().zip(body.primitives(&rest)) {
        let joint = part_joint(part, &rest) as u8;
        match solid {
            Primitive::Capsule { a, b, radius } => push_capsule(
                &mut mesh,
                a * METRES_PER_MM,
                b * METRES_PER_MM,
                radius * METRES_PER_MM,
                joint,
            ),
            Primitive::Ellipsoid { center, axes } => push_ellipsoid(
                &mut mesh,
                center * METRES_PER_MM,
                axes * METRES_PER_MM,
                joint,
            ),
        }
    }
    mesh
}

#[cfg(test)]
mod tests {
    use super::*;
    use motion::skeleton::JOINT_NAMES;

    #[test]
    fn mesh_is_the_depth_body_in_the_rest_pose() {
        let rest = rest_positions();
        let solids = BodySpec::h36m_default().primitives(&rest);
        let mesh = body_mesh();
        for (i, v) in mesh.positions.iter().enumerate() {
            let v = DVec3::from(v.map(|x| x as f64)) / METRES_PER_MM;
            // On the surface of one of the body's solids (f32 metres: ~1e-4 mm).
            let on = solids.iter().any(|s| match *s {
                Primitive::Capsule { a, b, radius } => {
                    let t =
                        ((v - a).dot(b - a) / (b - a).length_squared().max(1e-12)).clamp(0.0, 1.0);
                    ((v - (a + (b - a) * t)).length() - radius).abs() < 1e-3
                }
                Primitive::Ellipsoid { center, axes } => {
                    ((axes.inverse() * (v - center)).length() - 1.0).abs() < 1e-5
                }
            });
            assert!(on, "vertex {i} at {v} is on none of the body's solids");
        }
        assert!(mesh.positions.len() > solids.len() * 30);
        assert!(mesh.joints.iter().all(|&j| has_children(j as usize)));
        // Bones follow the joint that moves them; parts across branches the joint
        // where the branches meet; parts along a chain a joint of that chain.
        let joint_of = |name: &str| {
            let body = BodySpec::h36m_default();
            let part = body.parts.iter().find(|p| match p {
                PartSpec::Capsule { name: n, .. } | PartSpec::Ellipsoid { name: n, .. } => {
                    n == name
                }
            });
            JOINT_NAMES[part_joint(part.unwrap(), &rest)]
        };
        assert_eq!(joint_of("left_thigh"), "LeftUpLeg");
        assert_eq!(joint_of("right_forearm"), "RightForeArm");
        assert_eq!(joint_of("head"), "Head");
        assert_eq!(joint_of("pelvis"), "Hips");
        assert!(["Spine", "Spine1"].contains(&joint_of("torso")));
        assert!(["Spine1", "Neck"].contains(&joint_of("neck")));
    }

    #[test]
    fn capsule_normals_point_outwards_and_winding_agrees() {
        let mesh = body_mesh();
        assert_eq!(mesh.positions.len(), mesh.normals.len());
        let p = |i: u32| DVec3::from(mesh.positions[i as usize].map(|x| x as f64));
        let n = |i: u32| DVec3::from(mesh.normals[i as usize].map(|x| x as f64));
        for t in mesh.indices.chunks(3) {
            let face = (p(t[1]) - p(t[0])).cross(p(t[2]) - p(t[0]));
            let avg = n(t[0]) + n(t[1]) + n(t[2]);
            assert!(face.dot(avg) > 0.0, "triangle {t:?} faces inwards");
        }
        for v in &mesh.normals {
            let l = DVec3::from(v.map(|x| x as f64)).length();
            assert!((l - 1.0).abs() < 1e-6);
        }
    }
}
