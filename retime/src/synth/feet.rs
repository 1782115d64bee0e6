//! Feet and legs: stance placements along the path, swing arcs, and two-bone
//! leg inverse kinematics.

use super::gait::{Style, HEEL_OFF, HEEL_ROCKER_END, TOE_OFF};
use super::path::{left_of, WalkPath};
use super::pose::{hermite, min_jerk, pitch, yaw};
use glam::{DMat3, DVec3};
use motion::skeleton::OFFSETS_MM;

#[derive(Clone, Copy, PartialEq)]
pub(super) enum Side {
    Right,
    Left,
}

impl Side {
    /// +1 on the left (+x), −1 on the right.
    pub(super) fn sign(self) -> f64 {
        match self {
            Side::Right => -1.0,
            Side::Left => 1.0,
        }
    }
    /// Hip, knee, ankle, toe joints.
    pub(super) fn joints(self) -> [usize; 4] {
        match self {
            Side::Right => [1, 2, 3, 4],
            Side::Left => [6, 7, 8, 9],
        }
    }
    /// Phase offset of this foot's cycle within the right-foot cycle.
    pub(super) fn offset(self) -> f64 {
        match self {
            Side::Right => 0.0,
            Side::Left => 0.5,
        }
    }
}

/// Where and how a foot is, in world coordinates.
#[derive(Clone, Copy)]
pub(super) struct FootState {
    pub(super) ankle: DVec3,
    pub(super) yaw: f64,
    /// Pitch relative to the flat foot, toe up positive.
    pub(super) pitch: f64,
}

/// The foot's geometry and stance placements along the path.
pub(super) struct FootPlanner<'a> {
    pub(super) path: &'a WalkPath,
    pub(super) style: &'a Style,
    pub(super) stride: f64,
    /// Nominal cycle length (frames), to express speeds per frame.
    pub(super) period: f64,
    pub(super) side: Side,
    /// Ankle height above the ground with the foot flat.
    pub(super) ankle_height: f64,
    /// Ball of the foot ahead of the ankle (flat foot).
    pub(super) ball_ahead: f64,
    /// Heel contact behind the ankle.
    pub(super) heel_behind: f64,
}

impl<'a> FootPlanner<'a> {
    pub(super) fn new(
        path: &'a WalkPath,
        style: &'a Style,
        stride: f64,
        period: f64,
        side: Side,
    ) -> Self {
        let toe = OFFSETS_MM[side.joints()[3]][2];
        FootPlanner {
            path,
            style,
            stride,
            period,
            side,
            ankle_height: toe * style.foot_pitch.sin(),
            ball_ahead: toe * style.foot_pitch.cos(),
            heel_behind: 55.0,
        }
    }

    /// The flat-stance ankle and heading of this foot's stance in cycle `c`.
    pub(super) fn placement(&self, c: i64) -> (DVec3, f64) {
        let s = self.stride * (c as f64 + self.side.offset() + self.style.stance_mid);
        let h = self.path.heading(s);
        let ankle = self.path.point(s)
            + left_of(h) * (self.side.sign() * self.style.half_width)
            + DVec3::Y * self.ankle_height;
        (ankle, h + self.side.sign() * self.style.toe_out)
    }

    /// Rotate `v` about the foot's lateral axis by a toe-up pitch.
    pub(super) fn pitched(yaw_: f64, pitch_: f64, v: DVec3) -> DVec3 {
        yaw(yaw_) * pitch(-pitch_) * yaw(-yaw_) * v
    }

    pub(super) fn stance(&self, (a, y): (DVec3, f64), phi: f64) -> FootState {
        let fwd = DVec3::new(y.sin(), 0.0, y.cos());
        let down = DVec3::Y * -self.ankle_height;
        if phi < HEEL_ROCKER_END {
            let th = self.style.heel_strike_pitch * (1.0 - min_jerk(phi / HEEL_ROCKER_END));
            let heel = a + down - fwd * self.heel_behind;
            FootState {
                ankle: heel + Self::pitched(y, th, a - heel),
                yaw: y,
                pitch: th,
            }
        } else if phi < HEEL_OFF {
            FootState {
                ankle: a,
                yaw: y,
                pitch: 0.0,
            }
        } else {
            let u = (phi - HEEL_OFF) / (TOE_OFF - HEEL_OFF);
            let th = -self.style.toe_off_pitch * u.powf(1.5);
            let ball = a + down + fwd * self.ball_ahead;
            FootState {
                ankle: ball + Self::pitched(y, th, a - ball),
                yaw: y,
                pitch: th,
            }
        }
    }

    /// The foot at its own phase `phase` (integer = its heel strikes).
    pub(super) fn state(&self, phase: f64) -> FootState {
        let c = phase.floor();
        let phi = phase - c;
        let c = c as i64;
        if phi < TOE_OFF {
            return self.stance(self.placement(c), phi);
        }
        // Swing: leave toe-off with the stance's velocity, land with none.
        let span = 1.0 - TOE_OFF;
        let u = (phi - TOE_OFF) / span;
        let eps = 1e-4;
        let here = self.placement(c);
        let off = self.stance(here, TOE_OFF - eps);
        let off0 = self.stance(here, TOE_OFF - 2.0 * eps);
        let start = self.stance(here, TOE_OFF - 1e-12);
        let land = self.stance(self.placement(c + 1), 0.0);
        let v0 = (off.ankle - off0.ankle) / eps * span;
        let w0 = (off.pitch - off0.pitch) / eps * span;
        // The foot rises early in swing (peak a third of the way) and lands gently.
        let lift = 729.0 / 16.0 * u * u * (1.0 - u).powi(4) * self.style.lift;
        // The heel comes down onto the ground with a little speed (mm/frame → per unit u).
        let descent = DVec3::Y * (-self.style.landing_speed * span * self.period);
        let ankle = hermite(start.ankle, v0, land.ankle, descent, u) + DVec3::Y * lift;
        let pitch_ = hermite(start.pitch, w0, land.pitch, 0.0, u);
        let yaw_ = start.yaw + (land.yaw - start.yaw) * min_jerk(u);
        FootState {
            ankle,
            yaw: yaw_,
            pitch: pitch_,
        }
    }
}

/// Two-bone inverse kinematics of a leg: the thigh's world frame (its −y along the
/// thigh, its x the knee axis) and the knee flexion (about the thigh's x), for the
/// hip at `hip`, the ankle at `ankle` and the knee bending towards `forward`.
pub(super) fn leg_ik(
    hip: DVec3,
    ankle: DVec3,
    forward: DVec3,
    thigh: f64,
    shank: f64,
) -> (DMat3, f64) {
    let d = ankle - hip;
    let dist = d
        .length()
        .clamp((thigh - shank).abs() + 1e-6, (thigh + shank) * 0.99999);
    let dn = d.normalize();
    let cos_knee = (dist * dist - thigh * thigh - shank * shank) / (2.0 * thigh * shank);
    let knee = cos_knee.clamp(-1.0, 1.0).acos();
    let cos_hip = (thigh * thigh + dist * dist - shank * shank) / (2.0 * thigh * dist);
    let hip_angle = cos_hip.clamp(-1.0, 1.0).acos();
    let w = (forward - dn * forward.dot(dn)).normalize();
    let u = dn * hip_angle.cos() + w * hip_angle.sin();
    let z = w * hip_angle.cos() - dn * hip_angle.sin();
    let y = -u;
    (DMat3::from_cols(y.cross(z), y, z), knee)
}
