//! The gait model: timing of a foot's cycle, jitter, and each subject's style.

use super::seed::{mix, SUBJECT_STREAM};
use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

// Gait timing as fractions of a foot's cycle (0 = that foot's heel strike).
/// End of the roll over the heel (foot flat from here).
pub(super) const HEEL_ROCKER_END: f64 = 0.09;
/// Heel leaves the ground; the foot rolls over the ball.
pub(super) const HEEL_OFF: f64 = 0.36;
/// Toe-off: swing starts (stance is 62 % of the cycle, as in slow walking).
pub(super) const TOE_OFF: f64 = 0.62;
/// Largest leg extension (hip–ankle distance over thigh + shank) the pelvis height allows.
pub(super) const REACH: f64 = 0.999;
/// Per-frame rotation jitter (radians, uniform half-width).
pub(super) const JITTER_ROT: f64 = 0.0006;
/// Per-frame root position jitter (mm, uniform half-width).
pub(super) const JITTER_POS: f64 = 0.25;

/// Per-subject style: the same for all of a subject's sequences (angles in radians,
/// lengths in mm, phases as fractions of the cycle).
#[derive(Clone, Debug)]
pub(super) struct Style {
    pub(super) period: f64,
    pub(super) stride: f64,
    pub(super) half_width: f64,
    pub(super) toe_out: f64,
    pub(super) knee_strike: f64,
    pub(super) knee_loading: f64,
    pub(super) knee_mid: f64,
    pub(super) sway: f64,
    pub(super) surge: f64,
    pub(super) pelvis_twist: f64,
    pub(super) pelvis_roll: f64,
    pub(super) pelvis_tilt: f64,
    pub(super) chest_twist: f64,
    pub(super) trunk_roll: f64,
    pub(super) lean: f64,
    pub(super) chest_lean: f64,
    pub(super) neck_pitch: f64,
    pub(super) head_pitch: f64,
    pub(super) arm_swing: f64,
    pub(super) arm_forward: f64,
    pub(super) arm_abduction: f64,
    pub(super) arm_lag: f64,
    pub(super) elbow_flex: f64,
    pub(super) elbow_swing: f64,
    pub(super) clavicle_drop: f64,
    pub(super) foot_pitch: f64,
    pub(super) heel_strike_pitch: f64,
    pub(super) toe_off_pitch: f64,
    pub(super) lift: f64,
    pub(super) stance_mid: f64,
    pub(super) landing_speed: f64,
    pub(super) hand: DVec3,
}

pub(super) fn subject_style(seed: u64, subject: u32) -> Style {
    let mut r = ChaCha8Rng::seed_from_u64(mix(&[seed, SUBJECT_STREAM, subject as u64]));
    let period = r.gen_range(58.0..80.0);
    // Unhurried walking like the release's (0.55–0.75 m/s).
    let speed = r.gen_range(11.5..15.0);
    Style {
        period,
        stride: speed * period,
        half_width: r.gen_range(85.0..115.0),
        toe_out: r.gen_range(0.04..0.14),
        knee_strike: r.gen_range(0.06..0.12),
        knee_loading: r.gen_range(0.28..0.36),
        knee_mid: r.gen_range(0.10..0.17),
        sway: r.gen_range(15.0..28.0),
        surge: r.gen_range(0.04..0.10),
        pelvis_twist: r.gen_range(0.05..0.10),
        pelvis_roll: r.gen_range(0.04..0.07),
        pelvis_tilt: r.gen_range(0.01..0.03),
        chest_twist: r.gen_range(0.04..0.08),
        trunk_roll: r.gen_range(0.01..0.03),
        lean: r.gen_range(0.03..0.08),
        chest_lean: r.gen_range(0.0..0.06),
        neck_pitch: r.gen_range(0.12..0.28),
        head_pitch: r.gen_range(-0.22..-0.06),
        arm_swing: r.gen_range(0.20..0.34),
        arm_forward: r.gen_range(0.0..0.08),
        arm_abduction: r.gen_range(0.08..0.16),
        arm_lag: r.gen_range(0.02..0.07),
        elbow_flex: r.gen_range(0.25..0.50),
        elbow_swing: r.gen_range(0.10..0.22),
        clavicle_drop: r.gen_range(0.22..0.38),
        foot_pitch: r.gen_range(0.46..0.58),
        heel_strike_pitch: r.gen_range(0.08..0.14),
        toe_off_pitch: r.gen_range(0.45..0.60),
        lift: r.gen_range(75.0..110.0),
        stance_mid: r.gen_range(0.24..0.28),
        landing_speed: r.gen_range(2.5..4.0),
        hand: DVec3::new(
            r.gen_range(-0.2..0.1),
            r.gen_range(-0.2..0.2),
            r.gen_range(-0.15..0.15),
        ),
    }
}
