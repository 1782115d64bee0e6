//! Rotation conversions: exponential map ↔ unit quaternion ↔ rotation matrix ↔
//! ZXY Euler angles, and slerp.
//!
//! Convention (all conversions): an exponential map `r` is the rotation by angle
//! `|r|` about the axis `r / |r|`, right-handed; its matrix is Rodrigues'
//! `R = I + sin(t) K + (1 − cos t) K²`, `K = skew(r/t) = [[0,−z,y],[z,0,−x],[−y,x,0]]`,
//! which is `glam`'s `DMat3::from_axis_angle` (matrices act on column vectors).
//! The data's forward kinematics multiplies *row* vectors by these matrices
//! (`p · R`), see [`crate::fk`]. Quaternions are `glam::DQuat` (x, y, z, w) with the
//! same rotation as the matrix (`DMat3::from_quat(q) == R`). Euler angles are
//! BVH's `Zrotation Xrotation Yrotation`: `R = Rz(z) · Rx(x) · Ry(y)`, radians,
//! stored `[z, x, y]` (glam's `EulerRot::ZXY`).
//!
//! The conversions are written out rather than taken from glam's
//! `from_scaled_axis` / `to_scaled_axis` / `to_euler` so that their branches
//! (small angles, the sign of `w`, gimbal lock) are the documented ones; the tests
//! check each against glam's and against the others.

use glam::{DMat3, DQuat, DVec3};

/// Below this angle the conversions use series expansions (the axis is undefined).
const SMALL_ANGLE: f64 = 1e-12;

/// Rodrigues' formula: exponential map → rotation matrix.
pub fn expmap_to_matrix(r: DVec3) -> DMat3 {
    let t = r.length();
    if t < SMALL_ANGLE {
        // First order: I + skew(r).
        return DMat3::from_cols(
            DVec3::new(1.0, r.z, -r.y),
            DVec3::new(-r.z, 1.0, r.x),
            DVec3::new(r.y, -r.x, 1.0),
        );
    }
    let k = r / t;
    let kx = skew(k);
    DMat3::IDENTITY + kx * t.sin() + (kx * kx) * (1.0 - t.cos())
}

/// The cross-product matrix: `skew(a) * b == a × b`.
pub fn skew(a: DVec3) -> DMat3 {
    // Columns of [[0,−z,y],[z,0,−x],[−y,x,0]].
    DMat3::from_cols(
        DVec3::new(0.0, a.z, -a.y),
        DVec3::new(-a.z, 0.0, a.x),
        DVec3::new(a.y, -a.x, 0.0),
    )
}

/// Exponential map → unit quaternion with `w ≥ 0`.
pub fn expmap_to_quat(r: DVec3) -> DQuat {
    let t = r.length();
    if t < SMALL_ANGLE {
        return DQuat::from_xyzw(r.x * 0.5, r.y * 0.5, r.z * 0.5, 1.0).normalize();
    }
    let half = 0.5 * t;
    let v = r * (half.sin() / t);
    let q = DQuat::from_xyzw(v.x, v.y, v.z, half.cos());
    if q.w < 0.0 {
        -q
    } else {
        q
    }
}

/// Unit quaternion → exponential map with angle in `[0, π]` (the quaternion's sign is
/// irrelevant: `q` and `−q` give the same map).
pub fn quat_to_expmap(q: DQuat) -> DVec3 {
    let q = if q.w < 0.0 { -q } else { q };
    let v = DVec3::new(q.x, q.y, q.z);
    let s = v.length();
    if s < SMALL_ANGLE {
        return v * 2.0;
    }
    let angle = 2.0 * s.atan2(q.w);
    v * (angle / s)
}

/// Rotation matrix → unit quaternion (`w ≥ 0`).
pub fn matrix_to_quat(m: DMat3) -> DQuat {
    let q = DQuat::from_mat3(&m).normalize();
    if q.w < 0.0 {
        -q
    } else {
        q
    }
}

/// Unit quaternion → rotation matrix.
pub fn quat_to_matrix(q: DQuat) -> DMat3 {
    DMat3::from_quat(q)
}

/// Rotation matrix → exponential map (angle in `[0, π]`).
pub fn matrix_to_expmap(m: DMat3) -> DVec3 {
    quat_to_expmap(matrix_to_quat(m))
}

/// Shortest-arc spherical linear interpolation between unit quaternions:
/// `slerp(a, b, 0) = a`, `slerp(a, b, 1) = ±b`, constant angular speed, and never the
/// long way round (the end is negated when `a · b < 0`).
pub fn slerp(a: DQuat, b: DQuat, u: f64) -> DQuat {
    let mut d = a.dot(b);
    let b = if d < 0.0 {
        d = -d;
        -b
    } else {
        b
    };
    if d > 1.0 - 1e-12 {
        // Nearly identical: linear interpolation is exact to rounding.
        return (a * (1.0 - u) + b * u).normalize();
    }
    let theta = d.min(1.0).acos();
    let s = theta.sin();
    let wa = ((1.0 - u) * theta).sin() / s;
    let wb = (u * theta).sin() / s;
    (a * wa + b * wb).normalize()
}

/// Angle between two rotations (radians, in `[0, π]`).
pub fn angle_between(a: DQuat, b: DQuat) -> f64 {
    // atan2 of the relative rotation stays accurate near zero, unlike acos(a·b).
    let r = a.conjugate() * b;
    2.0 * DVec3::new(r.x, r.y, r.z).length().atan2(r.w.abs())
}

/// ZXY Euler angles `[z, x, y]` (radians) → `Rz(z) · Rx(x) · Ry(y)`.
pub fn zxy_to_matrix(angles: [f64; 3]) -> DMat3 {
    DMat3::from_rotation_z(angles[0])
        * DMat3::from_rotation_x(angles[1])
        * DMat3::from_rotation_y(angles[2])
}

/// `m = Rz(z) · Rx(x) · Ry(y)`: the angles `[z, x, y]` (radians), with `x` in
/// `[−π/2, π/2]`. At gimbal lock (`x = ±π/2`) `y` is set to 0.
pub fn matrix_to_zxy(m: DMat3) -> [f64; 3] {
    // Entries as m[row][col]; glam stores columns.
    let e = |r: usize, c: usize| m.col(c)[r];
    // Rz·Rx·Ry = [[cz·cy − sz·sx·sy, −sz·cx, cz·sy + sz·sx·cy],
    //             [sz·cy + cz·sx·sy,  cz·cx, sz·sy − cz·sx·cy],
    //             [−cx·sy,            sx,    cx·cy]]
    let cx = (e(0, 1) * e(0, 1) + e(1, 1) * e(1, 1)).sqrt();
    let x = e(2, 1).atan2(cx);
    if cx > 1e-12 {
        let z = (-e(0, 1)).atan2(e(1, 1));
        let y = (-e(2, 0)).atan2(e(2, 2));
        [z, x, y]
    } else {
        // cx = 0: only z ± y is defined; with y = 0, m[0][0] = cz and m[1][0] = sz.
        [e(1, 0).atan2(e(0, 0)), x, 0.0]
    }
}

fn wrap_near(a: f64, reference: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    a + ((reference - a) / tau).round() * tau
}

/// ZXY Euler angles of `m` closest to `prev` (the equivalent solution
/// `(z + π, π − x, y + π)` and whole turns are considered), so that curves are
/// continuous from frame to frame.
pub fn matrix_to_zxy_near(m: DMat3, prev: [f64; 3]) -> [f64; 3] {
    let pi = std::f64::consts::PI;
    let a = matrix_to_zxy(m);
    let b = [a[0] + pi, pi - a[1], a[2] + pi];
    let fit = |s: [f64; 3]| {
        let w = [
            wrap_near(s[0], prev[0]),
            wrap_near(s[1], prev[1]),
            wrap_near(s[2], prev[2]),
        ];
        let d = (0..3).map(|k| (w[k] - prev[k]).powi(2)).sum::<f64>();
        (w, d)
    };
    let (wa, da) = fit(a);
    let (wb, db) = fit(b);
    if db < da {
        wb
    } else {
        wa
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_expmaps(n: usize) -> Vec<DVec3> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        (0..n)
            .map(|_| {
                let axis = DVec3::new(
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                )
                .normalize();
                axis * rng.gen_range(0.0..std::f64::consts::PI * 0.999)
            })
            .collect()
    }

    fn mat_close(a: DMat3, b: DMat3, tol: f64) -> bool {
        a.to_cols_array()
            .iter()
            .zip(b.to_cols_array())
            .all(|(x, y)| (x - y).abs() < tol)
    }

    #[test]
    fn rodrigues_matches_explicit_formula_and_glam() {
        for r in random_expmaps(200) {
            let m = expmap_to_matrix(r);
            let t = r.length();
            let g = DMat3::from_axis_angle(r / t, t);
            assert!(mat_close(m, g, 1e-12));
            // Orthonormal with determinant 1.
            assert!(mat_close(m * m.transpose(), DMat3::IDENTITY, 1e-12));
            assert!((m.determinant() - 1.0).abs() < 1e-12);
            // The axis is fixed.
            assert!((m * r - r).length() < 1e-12);
        }
    }

    #[test]
    fn skew_is_cross_product() {
        let a = DVec3::new(0.3, -1.2, 2.0);
        let b = DVec3::new(-0.7, 0.1, 0.5);
        assert!((skew(a) * b - a.cross(b)).length() < 1e-15);
    }

    #[test]
    fn conversions_agree_with_each_other() {
        for r in random_expmaps(500) {
            let q = expmap_to_quat(r);
            assert!((q.length() - 1.0).abs() < 1e-12);
            assert!(
                (quat_to_expmap(q) - r).length() < 1e-10,
                "expmap→quat→expmap"
            );
            assert!(
                mat_close(quat_to_matrix(q), expmap_to_matrix(r), 1e-12),
                "quat vs matrix"
            );
            assert!(
                (matrix_to_expmap(expmap_to_matrix(r)) - r).length() < 1e-9,
                "matrix→expmap"
            );
            let q2 = matrix_to_quat(expmap_to_matrix(r));
            assert!(angle_between(q, q2) < 1e-9);
        }
    }

    #[test]
    fn small_angles_are_continuous() {
        for s in [0.0, 1e-14, 1e-10, 1e-7] {
            let r = DVec3::new(s, -2.0 * s, 0.5 * s);
            let q = expmap_to_quat(r);
            assert!((quat_to_expmap(q) - r).length() <= 1e-15 + s * 1e-6);
            assert!(mat_close(expmap_to_matrix(r), quat_to_matrix(q), 1e-12));
        }
    }

    #[test]
    fn slerp_endpoints_midpoint_and_shortest_arc() {
        let maps = random_expmaps(100);
        for w in maps.windows(2) {
            let a = expmap_to_quat(w[0]);
            let b = expmap_to_quat(w[1]);
            assert!(angle_between(slerp(a, b, 0.0), a) < 1e-7);
            assert!(angle_between(slerp(a, b, 1.0), b) < 1e-7);
            let total = angle_between(a, b);
            for u in [0.1, 0.25, 0.5, 0.9] {
                let m = slerp(a, b, u);
                // Constant angular speed along the shortest arc.
                assert!((angle_between(a, m) - u * total).abs() < 1e-7);
                assert!((angle_between(m, b) - (1.0 - u) * total).abs() < 1e-7);
            }
            // The sign of an endpoint does not change the path.
            let m1 = slerp(a, b, 0.3);
            let m2 = slerp(a, -b, 0.3);
            assert!(angle_between(m1, m2) < 1e-9);
        }
    }

    #[test]
    fn slerp_matches_glam() {
        let maps = random_expmaps(50);
        for w in maps.windows(2) {
            let a = expmap_to_quat(w[0]);
            let b = expmap_to_quat(w[1]);
            let ours = slerp(a, b, 0.37);
            let theirs = a.slerp(b, 0.37);
            assert!(angle_between(ours, theirs) < 1e-6);
        }
    }
    #[test]
    fn expmap_matches_glam_scaled_axis() {
        for r in random_expmaps(200) {
            let q = expmap_to_quat(r);
            assert!(angle_between(q, DQuat::from_scaled_axis(r)) < 1e-12);
            assert!(
                (quat_to_expmap(q) - DQuat::from_scaled_axis(r).to_scaled_axis()).length() < 1e-9
            );
        }
    }

    #[test]
    fn zxy_euler_matches_glam_and_round_trips() {
        use glam::EulerRot;
        let mut prev = [0.0; 3];
        for i in 0..400 {
            let a = [
                (i as f64 * 0.731).sin() * 3.1,
                (i as f64 * 0.377).sin() * 1.55,
                (i as f64 * 0.193).cos() * 3.1,
            ];
            let m = zxy_to_matrix(a);
            let g = DMat3::from_euler(EulerRot::ZXY, a[0], a[1], a[2]);
            assert!(mat_close(m, g, 1e-12), "{a:?}");
            let e = matrix_to_zxy(m);
            let (gz, gx, gy) = m.to_euler(EulerRot::ZXY);
            assert!(mat_close(zxy_to_matrix(e), m, 1e-12), "{a:?}");
            assert!(mat_close(zxy_to_matrix([gz, gx, gy]), m, 1e-9), "{a:?}");
            // The same rotation as the quaternion and exponential-map routes.
            assert!(
                angle_between(
                    matrix_to_quat(m),
                    DQuat::from_euler(EulerRot::ZXY, a[0], a[1], a[2])
                ) < 1e-9
            );
            assert!(mat_close(expmap_to_matrix(matrix_to_expmap(m)), m, 1e-9));
            let n = matrix_to_zxy_near(m, prev);
            assert!(mat_close(zxy_to_matrix(n), m, 1e-12));
            prev = n;
        }
        // Gimbal lock.
        let m = zxy_to_matrix([0.4, std::f64::consts::FRAC_PI_2, -0.3]);
        assert!(mat_close(zxy_to_matrix(matrix_to_zxy(m)), m, 1e-9));
    }

    #[test]
    fn zxy_near_prefers_the_nearby_solution() {
        let m = zxy_to_matrix([3.0, 0.2, -3.0]);
        let n = matrix_to_zxy_near(m, [3.1, 0.1, -3.1]);
        assert!((n[0] - 3.0).abs() < 1e-9 && (n[2] + 3.0).abs() < 1e-9);
        // Across ±π the angle keeps going instead of jumping by 2π.
        let m = zxy_to_matrix([-3.1, 0.0, 0.0]);
        let n = matrix_to_zxy_near(m, [3.1, 0.0, 0.0]);
        assert!((n[0] - (std::f64::consts::TAU - 3.1)).abs() < 1e-9);
    }

    #[test]
    fn zxy_matrix_acts_on_column_vectors_y_first() {
        // Rz(90°) alone turns x̂ into ŷ (right-handed, column vectors).
        let m = zxy_to_matrix([std::f64::consts::FRAC_PI_2, 0.0, 0.0]);
        assert!((m * DVec3::X - DVec3::Y).length() < 1e-12);
        let a = [0.3, -0.5, 0.8];
        let v = DVec3::new(0.2, 0.7, -0.4);
        let direct = DMat3::from_rotation_z(a[0])
            * (DMat3::from_rotation_x(a[1]) * (DMat3::from_rotation_y(a[2]) * v));
        assert!((zxy_to_matrix(a) * v - direct).length() < 1e-12);
    }
}
