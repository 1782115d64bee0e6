//! A deterministic synthetic walking generator in exactly the release's format.
//!
//! It is the project's embedded default dataset: the same folder layout
//! (`S<subject>/<action>_<subaction>.txt`, 99 columns, 50 Hz) and an anchor CSV in
//! the authors' format, so every stage runs without external data.
//!
//! How a sequence is made:
//! - A *clock* maps time to gait phase Φ (one unit = one right-foot cycle, integer
//!   Φ = right heel strike). Cycle lengths vary from cycle to cycle (a clamped
//!   AR(1) draw within ±`tempo_variation` of the nominal period) and Φ(t) is a
//!   monotone cubic through the heel strikes, so the phase rate changes smoothly.
//!   Everything else is a function of Φ: the motion is a time-warped periodic
//!   walk (plus turning and noise), which is what retiming has to undo.
//! - The pelvis follows a path (straight with a slow meander for `walking`, a gentle
//!   continuous turn for `walkingtogether`) at one stride per cycle, with lateral
//!   sway, a surge within the step, pelvic twist, obliquity and tilt. Its height
//!   passes through values set by the supporting leg's planned knee flexion (nearly
//!   straight at heel strike, flexed under load, straighter at mid-stance) within
//!   what the legs can reach, which gives the vertical bob.
//! - Feet are placed on the ground along the path; each stance rolls over the heel,
//!   stays flat, then rolls over the ball of the foot, and each swing is a smooth arc
//!   to the next placement. The legs reach the planned ankles by two-bone inverse
//!   kinematics, so a stance foot does not slide and the right heel strikes happen
//!   exactly at the anchors.
//! - The trunk counter-rotates against the pelvis, the arms swing against the
//!   legs, and smooth low-amplitude noise plus a little per-frame jitter keeps the
//!   cycles from being identical.
//!
//! World coordinates while designing: y up, ground at y = 0, a body faces +z and its
//! left is +x (the skeleton's rest pose). Frame 0's root frame (the origin of the
//! integrated trajectory) is kept level, so in forward kinematics with the root
//! kept the ground stays at one height. Frames are built as column-vector
//! rotations `G` (body → world); the release stores, per joint, the exponential
//! map of the row-vector local rotation, i.e. of `(G_parentᵀ G)ᵀ` (see [`crate::fk`]).

use crate::dataset::SequenceId;
use crate::error::DataError;
use crate::fk::{root_delta, RootPose};
use crate::format::{Frame, Motion};
use crate::rotation::matrix_to_expmap;
use crate::skeleton::{COLUMNS, OFFSETS_MM};
use glam::{DMat3, DVec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::f64::consts::{PI, TAU};
use std::path::Path;

/// The anchor file written beside the sequences.
pub const ANCHORS_FILE: &str = "anchors.csv";

/// What to generate.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthOptions {
    /// Master seed: the same seed gives byte-identical data.
    pub seed: u64,
    pub subjects: Vec<u32>,
    pub actions: Vec<String>,
    pub subactions: Vec<u32>,
    /// Frames per sequence (50 Hz), drawn per sequence in `min_frames..=max_frames`.
    pub min_frames: usize,
    pub max_frames: usize,
    /// Cycle-to-cycle tempo variation: each cycle lasts the nominal period times a
    /// factor in `1 ± tempo_variation`.
    pub tempo_variation: f64,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            seed: 0,
            subjects: crate::skeleton::ALL_SUBJECTS.to_vec(),
            actions: crate::skeleton::ACTIONS
                .iter()
                .map(|a| a.to_string())
                .collect(),
            subactions: vec![1, 2],
            min_frames: 1500,
            max_frames: 3500,
            tempo_variation: 0.10,
        }
    }
}

impl SynthOptions {
    /// Shortest sequence accepted: a few cycles of the slowest gait.
    pub const MIN_FRAMES: usize = 400;

    /// Check the options; the message names the offending field.
    pub fn validate(&self) -> Result<(), String> {
        if self.subjects.is_empty() || self.actions.is_empty() || self.subactions.is_empty() {
            return Err(
                "subjects, actions and subactions must each name at least one value".into(),
            );
        }
        if self.min_frames < Self::MIN_FRAMES {
            return Err(format!(
                "min_frames: {} is below {}",
                self.min_frames,
                Self::MIN_FRAMES
            ));
        }
        if self.max_frames < self.min_frames {
            return Err(format!(
                "max_frames: {} is below min_frames {}",
                self.max_frames, self.min_frames
            ));
        }
        if !(0.0..=0.3).contains(&self.tempo_variation) {
            return Err(format!(
                "tempo_variation: {} is outside 0..=0.3",
                self.tempo_variation
            ));
        }
        for a in &self.actions {
            let ok = !a.is_empty()
                && a.chars().all(|c| c.is_ascii_lowercase())
                && !a.ends_with(|c: char| c.is_ascii_digit());
            if !ok {
                return Err(format!(
                    "actions: {a:?} must be lowercase letters (like \"walking\")"
                ));
            }
        }
        let dup = |v: &[String]| {
            let mut s = v.to_vec();
            s.sort();
            s.windows(2).any(|w| w[0] == w[1])
        };
        let subj: Vec<String> = self.subjects.iter().map(|s| s.to_string()).collect();
        let subs: Vec<String> = self.subactions.iter().map(|s| s.to_string()).collect();
        if dup(&subj) || dup(&self.actions) || dup(&subs) {
            return Err("subjects, actions and subactions must not repeat a value".into());
        }
        Ok(())
    }

    /// The sequences these options describe, in subject, action, subaction order.
    pub fn ids(&self) -> Vec<SequenceId> {
        let mut out = Vec::new();
        for &s in &self.subjects {
            for a in &self.actions {
                for &sub in &self.subactions {
                    out.push(SequenceId::new(s, a, sub));
                }
            }
        }
        out
    }
}

/// One generated sequence and its ground truth.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthSequence {
    pub id: SequenceId,
    pub motion: Motion,
    /// Nominal cycle period in 50 Hz frames (a multiple of 0.5, like the authors').
    pub period: f64,
    /// True right-foot placements (heel strikes), 50 Hz frame indices, increasing,
    /// all in `1..len`.
    pub anchors: Vec<usize>,
}

// Gait timing as fractions of a foot's cycle (0 = that foot's heel strike).
/// End of the roll over the heel (foot flat from here).
const HEEL_ROCKER_END: f64 = 0.09;
/// Heel leaves the ground; the foot rolls over the ball.
const HEEL_OFF: f64 = 0.36;
/// Toe-off: swing starts (stance is 62 % of the cycle, as in slow walking).
const TOE_OFF: f64 = 0.62;
/// Largest leg extension (hip–ankle distance over thigh + shank) the pelvis height allows.
const REACH: f64 = 0.999;
/// Per-frame rotation jitter (radians, uniform half-width).
const JITTER_ROT: f64 = 0.0006;
/// Per-frame root position jitter (mm, uniform half-width).
const JITTER_POS: f64 = 0.25;

/// Per-subject style: the same for all of a subject's sequences (angles in radians,
/// lengths in mm, phases as fractions of the cycle).
#[derive(Clone, Debug)]
struct Style {
    period: f64,
    stride: f64,
    half_width: f64,
    toe_out: f64,
    knee_strike: f64,
    knee_loading: f64,
    knee_mid: f64,
    sway: f64,
    surge: f64,
    pelvis_twist: f64,
    pelvis_roll: f64,
    pelvis_tilt: f64,
    chest_twist: f64,
    trunk_roll: f64,
    lean: f64,
    chest_lean: f64,
    neck_pitch: f64,
    head_pitch: f64,
    arm_swing: f64,
    arm_forward: f64,
    arm_abduction: f64,
    arm_lag: f64,
    elbow_flex: f64,
    elbow_swing: f64,
    clavicle_drop: f64,
    foot_pitch: f64,
    heel_strike_pitch: f64,
    toe_off_pitch: f64,
    lift: f64,
    stance_mid: f64,
    landing_speed: f64,
    hand: DVec3,
}

fn subject_style(seed: u64, subject: u32) -> Style {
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

/// Tags that keep the random streams of subjects and sequences apart.
const SUBJECT_STREAM: u64 = 0x5355_424a;
const SEQUENCE_STREAM: u64 = 0x5345_5155;

/// SplitMix64 folded over a list of words: a seed derivation that stays the same
/// across compiler releases (unlike std's hasher).
fn mix(words: &[u64]) -> u64 {
    let mut h: u64 = 0x243F_6A88_85A3_08D3;
    for &w in words {
        h = splitmix(h ^ w);
    }
    h
}

fn splitmix(z: u64) -> u64 {
    let mut z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xCBF2_9CE4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01B3)
    })
}

/// Gait phase as a function of time: a monotone cubic through the right heel
/// strikes (knot k at time `knots[k]` has phase `k - BEFORE`).
struct Clock {
    knots: Vec<f64>,
    slopes: Vec<f64>,
}

/// Heel strikes generated before the first one after frame 0, so that frame 0 lies
/// inside the knots.
const BEFORE: usize = 2;

impl Clock {
    fn new(rng: &mut ChaCha8Rng, period: f64, variation: f64, frames: usize) -> Clock {
        let shortest = period * (1.0 - variation);
        let first = rng.gen_range(0.35..1.0) * shortest;
        // Cycle lengths: a clamped AR(1) process, so tempo drifts a little and jitters.
        let mut x: f64 = rng.gen_range(-1.0..1.0);
        let mut next_len = |rng: &mut ChaCha8Rng| {
            x = (0.5 * x + 0.87 * rng.gen_range(-1.0..1.0)).clamp(-1.0, 1.0);
            period * (1.0 + variation * x)
        };
        let mut before = [0.0; BEFORE];
        for b in before.iter_mut() {
            *b = next_len(rng);
        }
        let mut knots = Vec::new();
        let mut t = first - before.iter().sum::<f64>();
        knots.push(t);
        for b in before.iter().rev() {
            t += b;
            knots.push(t);
        }
        while t < frames as f64 + period {
            t += next_len(rng);
            knots.push(t);
        }
        let k = knots.len();
        let mut slopes = vec![0.0; k];
        for i in 0..k {
            slopes[i] = if i == 0 {
                1.0 / (knots[1] - knots[0])
            } else if i == k - 1 {
                1.0 / (knots[k - 1] - knots[k - 2])
            } else {
                2.0 / (knots[i + 1] - knots[i - 1])
            };
        }
        Clock { knots, slopes }
    }

    /// Phase at time `t` (frames): integer at right heel strikes, 0 at the first one
    /// after frame 0.
    fn phase(&self, t: f64) -> f64 {
        let k = self
            .knots
            .partition_point(|&x| x <= t)
            .clamp(1, self.knots.len() - 1)
            - 1;
        let h = self.knots[k + 1] - self.knots[k];
        let x = (t - self.knots[k]) / h;
        let (m0, m1) = (self.slopes[k] * h, self.slopes[k + 1] * h);
        let x2 = x * x;
        let x3 = x2 * x;
        let p = (x3 - 2.0 * x2 + x) * m0 + (-2.0 * x3 + 3.0 * x2) + (x3 - x2) * m1;
        k as f64 - BEFORE as f64 + p
    }

    /// Times of the right heel strikes.
    fn strikes(&self) -> &[f64] {
        &self.knots
    }
}

/// The walking path on the ground: heading as a function of arc length (mm), and
/// the integrated positions on a fine grid.
struct WalkPath {
    s0: f64,
    ds: f64,
    points: Vec<DVec3>,
    heading0: f64,
    curvature: f64,
    meander: f64,
    wavelength: f64,
    meander_phase: f64,
}

impl WalkPath {
    fn heading(&self, s: f64) -> f64 {
        self.heading0
            + self.curvature * s
            + self.meander * (TAU * s / self.wavelength + self.meander_phase).sin()
    }

    fn build(mut self, s_lo: f64, s_hi: f64) -> Self {
        self.s0 = s_lo;
        self.ds = 10.0;
        let n = ((s_hi - s_lo) / self.ds).ceil() as usize + 2;
        self.points = Vec::with_capacity(n);
        let mut p = DVec3::ZERO;
        self.points.push(p);
        for i in 0..n {
            let h = self.heading(self.s0 + (i as f64 + 0.5) * self.ds);
            p += DVec3::new(h.sin(), 0.0, h.cos()) * self.ds;
            self.points.push(p);
        }
        self
    }

    fn point(&self, s: f64) -> DVec3 {
        let x = ((s - self.s0) / self.ds).max(0.0);
        let i = (x.floor() as usize).min(self.points.len() - 2);
        let f = x - i as f64;
        self.points[i].lerp(self.points[i + 1], f)
    }
}

/// The left of a body facing `heading` (the skeleton's +x).
fn left_of(heading: f64) -> DVec3 {
    DVec3::new(heading.cos(), 0.0, -heading.sin())
}

/// Smooth low-amplitude noise: a few slow sinusoids per axis.
struct Wobble {
    terms: Vec<(f64, DVec3, DVec3)>,
}

impl Wobble {
    fn new(rng: &mut ChaCha8Rng, amp: f64) -> Wobble {
        let terms = (0..3)
            .map(|_| {
                let freq = rng.gen_range(1.0 / 250.0..1.0 / 30.0);
                let a = DVec3::new(
                    rng.gen_range(0.3..1.0),
                    rng.gen_range(0.3..1.0),
                    rng.gen_range(0.3..1.0),
                ) * (amp / 3f64.sqrt());
                let ph = DVec3::new(
                    rng.gen_range(0.0..TAU),
                    rng.gen_range(0.0..TAU),
                    rng.gen_range(0.0..TAU),
                );
                (freq, a, ph)
            })
            .collect();
        Wobble { terms }
    }

    fn at(&self, t: f64) -> DVec3 {
        let mut v = DVec3::ZERO;
        for (f, a, ph) in &self.terms {
            let w = TAU * f * t;
            v += *a * DVec3::new((w + ph.x).sin(), (w + ph.y).sin(), (w + ph.z).sin());
        }
        v
    }
}

fn yaw(a: f64) -> DMat3 {
    DMat3::from_rotation_y(a)
}
/// Positive pitch tips +y forward (towards +z) and +z down.
fn pitch(a: f64) -> DMat3 {
    DMat3::from_rotation_x(a)
}
/// Positive roll tips +y towards −x (the body's right).
fn roll(a: f64) -> DMat3 {
    DMat3::from_rotation_z(a)
}
fn small_rotation(v: DVec3) -> DMat3 {
    crate::rotation::expmap_to_matrix(v)
}

/// A frame whose +y is `y` and whose +z is as close to `forward` as possible.
fn frame_y(y: DVec3, forward: DVec3) -> DMat3 {
    let y = y.normalize();
    let z = (forward - y * forward.dot(y)).normalize();
    DMat3::from_cols(y.cross(z), y, z)
}

/// The stored exponential map of a joint whose parent frame is `parent` and own
/// frame `child` (column convention): the row-vector local rotation is
/// `(parentᵀ child)ᵀ`.
fn stored(parent: &DMat3, child: &DMat3) -> DVec3 {
    matrix_to_expmap(child.transpose() * *parent)
}

fn set(frame: &mut Frame, joint: usize, v: DVec3) {
    frame[3 + 3 * joint] = v.x;
    frame[4 + 3 * joint] = v.y;
    frame[5 + 3 * joint] = v.z;
}

fn get(frame: &Frame, joint: usize) -> DVec3 {
    DVec3::new(
        frame[3 + 3 * joint],
        frame[4 + 3 * joint],
        frame[5 + 3 * joint],
    )
}

/// Minimum-jerk ease: 0 → 1 with zero velocity and acceleration at both ends.
fn min_jerk(u: f64) -> f64 {
    let u = u.clamp(0.0, 1.0);
    u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
}

/// Cubic Hermite between `a` (slope `ma`) and `b` (slope `mb`) on `u ∈ [0, 1]`.
fn hermite<T>(a: T, ma: T, b: T, mb: T, u: f64) -> T
where
    T: std::ops::Mul<f64, Output = T> + std::ops::Add<Output = T>,
{
    let u2 = u * u;
    let u3 = u2 * u;
    a * (2.0 * u3 - 3.0 * u2 + 1.0)
        + ma * (u3 - 2.0 * u2 + u)
        + b * (-2.0 * u3 + 3.0 * u2)
        + mb * (u3 - u2)
}

#[derive(Clone, Copy, PartialEq)]
enum Side {
    Right,
    Left,
}

impl Side {
    /// +1 on the left (+x), −1 on the right.
    fn sign(self) -> f64 {
        match self {
            Side::Right => -1.0,
            Side::Left => 1.0,
        }
    }
    /// Hip, knee, ankle, toe joints.
    fn joints(self) -> [usize; 4] {
        match self {
            Side::Right => [1, 2, 3, 4],
            Side::Left => [6, 7, 8, 9],
        }
    }
    /// Phase offset of this foot's cycle within the right-foot cycle.
    fn offset(self) -> f64 {
        match self {
            Side::Right => 0.0,
            Side::Left => 0.5,
        }
    }
}

/// Where and how a foot is, in world coordinates.
#[derive(Clone, Copy)]
struct FootState {
    ankle: DVec3,
    yaw: f64,
    /// Pitch relative to the flat foot, toe up positive.
    pitch: f64,
}

/// The foot's geometry and stance placements along the path.
struct FootPlanner<'a> {
    path: &'a WalkPath,
    style: &'a Style,
    stride: f64,
    /// Nominal cycle length (frames), to express speeds per frame.
    period: f64,
    side: Side,
    /// Ankle height above the ground with the foot flat.
    ankle_height: f64,
    /// Ball of the foot ahead of the ankle (flat foot).
    ball_ahead: f64,
    /// Heel contact behind the ankle.
    heel_behind: f64,
}

impl<'a> FootPlanner<'a> {
    fn new(path: &'a WalkPath, style: &'a Style, stride: f64, period: f64, side: Side) -> Self {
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
    fn placement(&self, c: i64) -> (DVec3, f64) {
        let s = self.stride * (c as f64 + self.side.offset() + self.style.stance_mid);
        let h = self.path.heading(s);
        let ankle = self.path.point(s)
            + left_of(h) * (self.side.sign() * self.style.half_width)
            + DVec3::Y * self.ankle_height;
        (ankle, h + self.side.sign() * self.style.toe_out)
    }

    /// Rotate `v` about the foot's lateral axis by a toe-up pitch.
    fn pitched(yaw_: f64, pitch_: f64, v: DVec3) -> DVec3 {
        yaw(yaw_) * pitch(-pitch_) * yaw(-yaw_) * v
    }

    fn stance(&self, (a, y): (DVec3, f64), phi: f64) -> FootState {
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
    fn state(&self, phase: f64) -> FootState {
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

/// Gaussian smoothing (σ in samples), edges handled by renormalising.
fn smooth(x: &[f64], sigma: f64) -> Vec<f64> {
    let r = (3.0 * sigma).ceil() as isize;
    let w: Vec<f64> = (-r..=r)
        .map(|k| (-(k * k) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let n = x.len() as isize;
    (0..n)
        .map(|i| {
            let (mut s, mut ws) = (0.0, 0.0);
            for (k, wk) in (-r..=r).zip(&w) {
                let j = i + k;
                if (0..n).contains(&j) {
                    s += wk * x[j as usize];
                    ws += wk;
                }
            }
            s / ws
        })
        .collect()
}

/// Two-bone inverse kinematics of a leg: the thigh's world frame (its −y along the
/// thigh, its x the knee axis) and the knee flexion (about the thigh's x), for the
/// hip at `hip`, the ankle at `ankle` and the knee bending towards `forward`.
fn leg_ik(hip: DVec3, ankle: DVec3, forward: DVec3, thigh: f64, shank: f64) -> (DMat3, f64) {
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

/// Everything drawn for one sequence besides the subject's style.
struct SequencePlan {
    frames: usize,
    period: f64,
    stride: f64,
    arm_scale: f64,
    head_yaw: f64,
    heading: (f64, f64, f64, f64, f64),
    clock: Clock,
}

fn plan(id: &SequenceId, opts: &SynthOptions, style: &Style, rng: &mut ChaCha8Rng) -> SequencePlan {
    let together = id.action.contains("together");
    let frames = rng.gen_range(opts.min_frames..=opts.max_frames);
    let slow = if together { 1.04 } else { 1.0 };
    // The authors' periods are whole or half frames; keep ours so too.
    let period = (2.0 * style.period * slow * rng.gen_range(0.97..1.03)).round() / 2.0;
    let stride = style.stride * rng.gen_range(0.97..1.03) * if together { 0.95 } else { 1.0 };
    let heading0 = rng.gen_range(-PI..PI);
    let (curvature, meander) = if together {
        let radius = rng.gen_range(8000.0..20000.0);
        let sign = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
        (sign / radius, rng.gen_range(0.03..0.08))
    } else {
        (0.0, rng.gen_range(0.04..0.12))
    };
    let wavelength = rng.gen_range(6000.0..15000.0);
    let meander_phase = rng.gen_range(0.0..TAU);
    let arm_scale = if together { 0.85 } else { 1.0 } * rng.gen_range(0.92..1.08);
    let head_yaw = if together {
        let sign = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
        sign * rng.gen_range(0.08..0.2)
    } else {
        rng.gen_range(-0.04..0.04)
    };
    let clock = Clock::new(rng, period, opts.tempo_variation, frames);
    SequencePlan {
        frames,
        period,
        stride,
        arm_scale,
        head_yaw,
        heading: (heading0, curvature, meander, wavelength, meander_phase),
        clock,
    }
}

/// Generate one sequence. Deterministic in (`opts.seed`, `id`); the subject's style
/// depends on (`opts.seed`, `id.subject`) only.
///
/// Panics if `opts` are invalid (see [`SynthOptions::validate`]).
pub fn generate_sequence(id: &SequenceId, opts: &SynthOptions) -> SynthSequence {
    if let Err(e) = opts.validate() {
        panic!("invalid synthetic-data options: {e}");
    }
    let style = subject_style(opts.seed, id.subject);
    let mut rng = ChaCha8Rng::seed_from_u64(mix(&[
        opts.seed,
        SEQUENCE_STREAM,
        id.subject as u64,
        fnv1a(&id.action),
        id.subaction as u64,
    ]));
    let plan = plan(id, opts, &style, &mut rng);
    let n = plan.frames;
    let phases: Vec<f64> = (0..n).map(|t| plan.clock.phase(t as f64)).collect();

    let (heading0, curvature, meander, wavelength, meander_phase) = plan.heading;
    let path = WalkPath {
        s0: 0.0,
        ds: 1.0,
        points: Vec::new(),
        heading0,
        curvature,
        meander,
        wavelength,
        meander_phase,
    }
    .build(
        plan.stride * (phases[0] - 3.0),
        plan.stride * (phases[n - 1] + 3.0),
    );
    let feet = [
        FootPlanner::new(&path, &style, plan.stride, plan.period, Side::Right),
        FootPlanner::new(&path, &style, plan.stride, plan.period, Side::Left),
    ];

    // Noise sources (drawn in a fixed order).
    let wob_lumbar = Wobble::new(&mut rng, 0.015);
    let wob_chest = Wobble::new(&mut rng, 0.015);
    let wob_neck = Wobble::new(&mut rng, 0.02);
    let wob_head = Wobble::new(&mut rng, 0.05);
    let wob_clav = [Wobble::new(&mut rng, 0.02), Wobble::new(&mut rng, 0.02)];
    let wob_arm = [Wobble::new(&mut rng, 0.03), Wobble::new(&mut rng, 0.03)];
    let wob_hand = [Wobble::new(&mut rng, 0.06), Wobble::new(&mut rng, 0.06)];
    let wob_amp = Wobble::new(&mut rng, 0.08);

    // Pass 1: pelvis in the ground plane, feet, and the pelvis height. The height
    // passes through key values set by the supporting leg's planned knee flexion
    // (nearly straight at its heel strike, flexed under the load, straighter at
    // mid-stance), is interpolated smoothly between them and limited by what every
    // leg can reach; the vertical bob emerges from that.
    struct Pose1 {
        g0: DMat3,
        heading: f64,
        root_xz: DVec3,
        feet: [FootState; 2],
    }
    let legs = |side: Side| {
        let [_, k, a, _] = side.joints();
        (OFFSETS_MM[k][1].abs(), OFFSETS_MM[a][1].abs())
    };
    let mut pass1 = Vec::with_capacity(n);
    let mut limit = Vec::with_capacity(n);
    let mut keys: Vec<(f64, f64)> = Vec::new();
    // Pelvic obliquity (the swing side drops) and tilt, plus a little noise. They are
    // taken relative to frame 0, whose root frame is the integrated trajectory's
    // frame: so that frame stays level and the ground stays at one height in it.
    let wob_pelvis = Wobble::new(&mut rng, 0.01);
    let pelvis = |ph: f64, t: f64| {
        roll(-style.pelvis_roll * (TAU * (ph - 0.05)).sin())
            * pitch(style.pelvis_tilt * (2.0 * TAU * (ph - 0.1)).cos())
            * small_rotation(wob_pelvis.at(t))
    };
    let pelvis0_inv = pelvis(phases[0], 0.0).transpose();
    for (t, &ph) in phases.iter().enumerate() {
        let tf = t as f64;
        let s = plan.stride * (ph + style.surge * (2.0 * TAU * (ph - 0.06)).sin() / (2.0 * TAU));
        let h = path.heading(s);
        let lateral = -style.sway * (TAU * (ph - 0.05)).sin();
        let root_xz = path.point(s) + left_of(h) * lateral;
        let g0 = yaw(h + style.pelvis_twist * (TAU * ph).cos()) * pelvis(ph, tf) * pelvis0_inv;
        let fs = [feet[0].state(ph), feet[1].state(ph - 0.5)];
        let mut lim = f64::INFINITY;
        for (side, f) in [Side::Right, Side::Left].into_iter().zip(fs.iter()) {
            let hip = g0 * DVec3::from(OFFSETS_MM[side.joints()[0]]);
            let horiz2 = (f.ankle - root_xz - hip).with_y(0.0).length_squared();
            let (l1, l2) = legs(side);
            let r = REACH * (l1 + l2);
            lim = lim.min(f.ankle.y - hip.y + (r * r - horiz2).max(0.0).sqrt());
            // A key where this foot's phase crosses a key phase.
            if t > 0 {
                let (fp, prev) = (ph - side.offset(), phases[t - 1] - side.offset());
                for (key_phase, knee) in [
                    (0.0, style.knee_strike),
                    (0.12, style.knee_loading),
                    (0.30, style.knee_mid),
                ] {
                    if (prev - key_phase).floor() < (fp - key_phase).floor() {
                        let d2 = l1 * l1 + l2 * l2 + 2.0 * l1 * l2 * knee.cos();
                        keys.push((tf, f.ankle.y - hip.y + (d2 - horiz2).max(0.0).sqrt()));
                    }
                }
            }
        }
        limit.push(lim);
        pass1.push(Pose1 {
            g0,
            heading: h,
            root_xz,
            feet: fs,
        });
    }
    keys.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut height: Vec<f64> = (0..n)
        .map(|t| {
            let t = t as f64;
            let k = keys.partition_point(|k| k.0 <= t);
            if k == 0 {
                keys[0].1
            } else if k == keys.len() {
                keys[k - 1].1
            } else {
                let (a, b) = (keys[k - 1], keys[k]);
                let u = (t - a.0) / (b.0 - a.0);
                a.1 + (b.1 - a.1) * (0.5 - 0.5 * (PI * u).cos())
            }
        })
        .zip(&limit)
        .map(|(y, l)| y.min(*l))
        .collect();
    // Smooth the reach limit's kinks, staying within reach.
    for _ in 0..2 {
        height = smooth(&height, 2.0);
        for (y, l) in height.iter_mut().zip(&limit) {
            *y = y.min(*l);
        }
    }

    // Pass 2: joint rotations.
    let mut frames = Vec::with_capacity(n);
    let mut roots = Vec::with_capacity(n);
    for (t, (p, &ph)) in pass1.iter().zip(&phases).enumerate() {
        let tf = t as f64;
        let cyc = TAU * ph;
        let mut f: Frame = [0.0; COLUMNS];
        let jitter = DVec3::new(
            rng.gen_range(-JITTER_POS..JITTER_POS),
            rng.gen_range(-JITTER_POS..JITTER_POS),
            rng.gen_range(-JITTER_POS..JITTER_POS),
        );
        let root = p.root_xz + DVec3::Y * height[t];
        let g0 = p.g0;
        roots.push(RootPose {
            rotation: g0.transpose(),
            translation: root + jitter,
        });

        // Legs.
        for (side, foot) in [Side::Right, Side::Left].into_iter().zip(p.feet.iter()) {
            let [hj, kj, aj, tj] = side.joints();
            let hip = root + g0 * DVec3::from(OFFSETS_MM[hj]);
            let fwd = DVec3::new(foot.yaw.sin(), 0.0, foot.yaw.cos());
            let (g_thigh, knee) = leg_ik(
                hip,
                foot.ankle,
                fwd,
                OFFSETS_MM[kj][1].abs(),
                OFFSETS_MM[aj][1].abs(),
            );
            let g_shank = g_thigh * pitch(knee);
            let g_foot = yaw(foot.yaw) * pitch(style.foot_pitch - foot.pitch);
            set(&mut f, hj, stored(&g0, &g_thigh));
            set(&mut f, kj, DVec3::new(-knee, 0.0, 0.0));
            set(&mut f, aj, stored(&g_shank, &g_foot));
            // The toes stay level: they bend back as much as the foot pitches down.
            set(
                &mut f,
                tj,
                DVec3::new(style.foot_pitch - foot.pitch, 0.0, 0.0),
            );
        }

        // Trunk: the chest counter-rotates against the pelvis.
        let h = p.heading;
        let twist = cyc.cos();
        let g_lumbar = yaw(h + 0.3 * (style.pelvis_twist - style.chest_twist) * twist)
            * pitch(style.lean + 0.01 * (2.0 * cyc).cos())
            * roll(0.5 * style.trunk_roll * cyc.sin())
            * small_rotation(wob_lumbar.at(tf));
        let g_chest = yaw(h - style.chest_twist * twist)
            * pitch(style.lean + style.chest_lean)
            * roll(style.trunk_roll * cyc.sin())
            * small_rotation(wob_chest.at(tf));
        let g_neck = yaw(h + 0.5 * plan.head_yaw - 0.5 * style.chest_twist * twist)
            * pitch(style.neck_pitch)
            * small_rotation(wob_neck.at(tf));
        let g_head = yaw(h + plan.head_yaw)
            * pitch(style.head_pitch + 0.01 * (2.0 * cyc).cos())
            * small_rotation(wob_head.at(tf));
        set(&mut f, 11, stored(&g0, &g_lumbar));
        set(&mut f, 12, stored(&g_lumbar, &g_chest));
        set(&mut f, 13, stored(&g_chest, &g_neck));
        set(&mut f, 14, stored(&g_neck, &g_head));

        // Arms swing against the legs: the right arm is back when the right foot is
        // forward (at its heel strike).
        let chest_fwd = g_chest * DVec3::Z;
        let amp = style.arm_swing * plan.arm_scale * (1.0 + wob_amp.at(tf).x);
        for (i, (side, [sj, aj, ej, hj])) in [
            (Side::Left, [16, 17, 18, 19]),
            (Side::Right, [24, 25, 26, 27]),
        ]
        .into_iter()
        .enumerate()
        {
            let sgn = side.sign();
            let swing_unit = sgn * (cyc - TAU * style.arm_lag).cos();
            let swing = style.arm_forward + amp * swing_unit;
            let clav_local =
                DVec3::new(sgn, -style.clavicle_drop, -0.08 + 0.05 * swing_unit).normalize();
            let g_clav =
                frame_y(g_chest * clav_local, chest_fwd) * small_rotation(wob_clav[i].at(tf));
            let arm_dir =
                g_chest * (roll(sgn * style.arm_abduction) * pitch(-swing) * DVec3::NEG_Y);
            let g_arm = frame_y(arm_dir, chest_fwd) * small_rotation(wob_arm[i].at(tf));
            let elbow = style.elbow_flex + style.elbow_swing * swing_unit;
            set(&mut f, sj, stored(&g_chest, &g_clav));
            set(&mut f, aj, stored(&g_clav, &g_arm));
            set(&mut f, ej, DVec3::new(-elbow, 0.0, 0.0));
            let hand = DVec3::new(style.hand.x, sgn * style.hand.y, sgn * style.hand.z)
                + wob_hand[i].at(tf);
            set(&mut f, hj, hand);
        }

        // A little measurement jitter on every rotating joint (hinges stay hinges).
        for j in [1, 3, 6, 8, 11, 12, 13, 14, 16, 17, 19, 24, 25, 27] {
            let v = get(&f, j)
                + DVec3::new(
                    rng.gen_range(-JITTER_ROT..JITTER_ROT),
                    rng.gen_range(-JITTER_ROT..JITTER_ROT),
                    rng.gen_range(-JITTER_ROT..JITTER_ROT),
                );
            set(&mut f, j, v);
        }
        for j in [2, 4, 7, 9, 18, 26] {
            f[3 + 3 * j] += rng.gen_range(-JITTER_ROT..JITTER_ROT);
        }
        frames.push(f);
    }

    // Root columns: per-frame changes in the previous root frame; frame 0 is zero.
    for t in 1..n {
        let (d, r) = root_delta(&roots[t - 1], &roots[t]);
        frames[t][..3].copy_from_slice(&d.to_array());
        frames[t][3..6].copy_from_slice(&r.to_array());
    }

    let anchors: Vec<usize> = plan
        .clock
        .strikes()
        .iter()
        .map(|&s| s.round())
        // Not the last frame: in the anchor CSV a last entry equal to the last
        // frame is the sequence's end marker, so such a placement would be lost.
        .filter(|&s| s >= 1.0 && s < (n - 1) as f64)
        .map(|s| s as usize)
        .collect();
    SynthSequence {
        id: id.clone(),
        motion: Motion { frames },
        period: plan.period,
        anchors,
    }
}

/// Generate every sequence the options name (in [`SynthOptions::ids`] order), in
/// parallel; the result does not depend on the number of threads.
///
/// Panics if `opts` are invalid (see [`SynthOptions::validate`]).
pub fn generate(opts: &SynthOptions) -> Vec<SynthSequence> {
    if let Err(e) = opts.validate() {
        panic!("invalid synthetic-data options: {e}");
    }
    opts.ids()
        .par_iter()
        .map(|id| generate_sequence(id, opts))
        .collect()
}

/// The anchors in the authors' CSV format: a header, then per sequence its name, the
/// target period, two placeholder columns and the anchors, the first being 0 (the
/// sequence start).
pub fn anchors_csv(seqs: &[SynthSequence]) -> String {
    use std::fmt::Write as _;
    let mut s = String::from("Dataset,Period,OurDualWindowDCT,HisRepFixedDCT,Start Frame\n");
    for q in seqs {
        write!(s, "{},{},mp4,mp4,0", q.id.csv_name(), q.period).unwrap();
        for a in &q.anchors {
            write!(s, ",{a}").unwrap();
        }
        s.push('\n');
    }
    s
}

/// Write the dataset: `DIR/S<subject>/<action>_<subaction>.txt` and `DIR/anchors.csv`.
/// The folder appears whole (built beside it and renamed over it) or not at all.
pub fn write_dataset(dir: &Path, opts: &SynthOptions) -> Result<Vec<SynthSequence>, DataError> {
    opts.validate()
        .map_err(|e| DataError::invalid(dir, format!("synthetic-data options: {e}")))?;
    let seqs = generate(opts);
    let staging = crate::atomic::StagingDir::for_stage(dir, "synth", &[])
        .map_err(|e| DataError::write(dir, e))?;
    let hashes: Vec<String> = seqs
        .par_iter()
        .map(|q| {
            let text = crate::format::format_motion(&q.motion);
            crate::atomic::write_file(&q.id.path_in(staging.path()), text.as_bytes())
                .map_err(|e| DataError::write(q.id.path_in(dir), e))?;
            Ok(crate::manifest::sha256_hex(text.as_bytes()))
        })
        .collect::<Result<_, DataError>>()?;
    let csv = anchors_csv(&seqs);
    crate::atomic::write_file(&staging.path().join(ANCHORS_FILE), csv.as_bytes())
        .map_err(|e| DataError::write(dir.join(ANCHORS_FILE), e))?;
    // The stage manifest: parameters and what was written (no timings, so that the
    // same seed gives a byte-identical folder).
    let manifest = serde_json::json!({
        "stage": "synth",
        "version": env!("CARGO_PKG_VERSION"),
        "seed": opts.seed,
        "subjects": opts.subjects,
        "actions": opts.actions,
        "subactions": opts.subactions,
        "frames": [opts.min_frames, opts.max_frames],
        "tempo_variation": opts.tempo_variation,
        "anchors_csv_sha256": crate::manifest::sha256_hex(csv.as_bytes()),
        "sequences": seqs.iter().zip(&hashes).map(|(q, h)| serde_json::json!({
            "id": q.id.to_string(),
            "frames": q.motion.len(),
            "period": q.period,
            "anchors": q.anchors.len(),
            "sha256": h,
        })).collect::<Vec<_>>(),
    });
    let mpath = staging.path().join(crate::manifest::MANIFEST_FILE);
    crate::atomic::write_file(
        &mpath,
        serde_json::to_string_pretty(&manifest).unwrap().as_bytes(),
    )
    .map_err(|e| DataError::write(dir.join(crate::manifest::MANIFEST_FILE), e))?;
    staging.commit().map_err(|e| DataError::write(dir, e))?;
    Ok(seqs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fk::{positions, FkOptions, Pose};
    use crate::format::{format_motion, parse_motion};
    use crate::skeleton::{LEFT_FOOT, RIGHT_FOOT};

    fn short_opts(seed: u64) -> SynthOptions {
        SynthOptions {
            seed,
            subjects: vec![5, 9],
            min_frames: 1500,
            max_frames: 1700,
            ..SynthOptions::default()
        }
    }

    fn global(m: &Motion) -> Vec<Pose> {
        positions(
            m,
            FkOptions {
                every: 1,
                keep_root: true,
            },
        )
    }

    /// Right-foot height above the root and global speed (mm/frame, central difference).
    fn foot_signals(pos: &[Pose]) -> (Vec<f64>, Vec<f64>) {
        let n = pos.len();
        let h: Vec<f64> = pos.iter().map(|p| p[RIGHT_FOOT].y - p[0].y).collect();
        let v: Vec<f64> = (0..n)
            .map(|t| {
                let (a, b) = (t.saturating_sub(1), (t + 1).min(n - 1));
                (pos[b][RIGHT_FOOT] - pos[a][RIGHT_FOOT]).length() / (b - a) as f64
            })
            .collect();
        (h, v)
    }

    /// A plain right-foot contact detector: the foot is in contact while it is in the
    /// lowest fifth of its height range above the root and moves slower than 6 mm per
    /// frame; a placement is the first frame of a contact lasting at least 5 frames.
    fn detect(pos: &[Pose]) -> Vec<usize> {
        let (h, v) = foot_signals(pos);
        let mut sorted = h.clone();
        sorted.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let lo = sorted[sorted.len() / 50];
        let hi = sorted[sorted.len() - 1 - sorted.len() / 50];
        let thr = lo + 0.2 * (hi - lo);
        let contact: Vec<bool> = (0..h.len()).map(|t| h[t] < thr && v[t] < 6.0).collect();
        let mut out = Vec::new();
        let mut t = 1;
        while t < contact.len() {
            if contact[t] && !contact[t - 1] {
                let len = contact[t..].iter().take_while(|&&c| c).count();
                if len >= 5 {
                    out.push(t);
                }
                t += len;
            } else {
                t += 1;
            }
        }
        out
    }

    fn one(subject: u32, action: &str, sub: u32, seed: u64) -> SynthSequence {
        generate_sequence(&SequenceId::new(subject, action, sub), &short_opts(seed))
    }

    #[test]
    fn same_seed_is_identical_and_other_seeds_differ() {
        let id = SequenceId::new(7, "walkingtogether", 2);
        let a = generate_sequence(&id, &short_opts(3));
        let b = generate_sequence(&id, &short_opts(3));
        assert_eq!(format_motion(&a.motion), format_motion(&b.motion));
        assert_eq!(a, b);
        let c = generate_sequence(&id, &short_opts(4));
        assert_ne!(format_motion(&a.motion), format_motion(&c.motion));
        // Other sequences of the same seed differ too.
        let d = generate_sequence(&SequenceId::new(7, "walkingtogether", 1), &short_opts(3));
        assert_ne!(format_motion(&a.motion), format_motion(&d.motion));
        // A sequence does not depend on which others are generated alongside it.
        let mut wide = short_opts(3);
        wide.subjects = vec![1, 7, 11];
        let all = generate(&wide);
        assert_eq!(all.iter().find(|q| q.id == id).unwrap(), &a);
    }

    #[test]
    fn layout_frame_counts_and_columns_like_the_release() {
        let opts = SynthOptions::default();
        let all = generate(&opts);
        assert_eq!(all.len(), 28);
        let ids: Vec<String> = all.iter().map(|q| q.id.to_string()).collect();
        assert_eq!(ids[0], "S1/walking_1");
        assert_eq!(ids[3], "S1/walkingtogether_2");
        assert_eq!(ids[27], "S11/walkingtogether_2");
        let mut lengths = Vec::new();
        for q in &all {
            let n = q.motion.len();
            assert!((1500..=3500).contains(&n), "{}: {n} frames", q.id);
            lengths.push(n);
            assert!(
                (55.0..=86.0).contains(&q.period),
                "{}: period {}",
                q.id,
                q.period
            );
            assert_eq!(q.motion.frames[0][..6], [0.0; 6], "{}: frame 0 root", q.id);
            for f in &q.motion.frames {
                assert!(f.iter().all(|v| v.is_finite()));
                // Hinges (knees, toes, elbows) rotate about x only, end sites not at all.
                for j in [2, 4, 7, 9, 18, 26] {
                    assert_eq!(
                        (f[4 + 3 * j], f[5 + 3 * j]),
                        (0.0, 0.0),
                        "{}: joint {j}",
                        q.id
                    );
                }
                for j in [5, 10, 15, 20, 21, 22, 23, 28, 29, 30, 31] {
                    assert_eq!(get(f, j), DVec3::ZERO, "{}: joint {j}", q.id);
                }
            }
        }
        lengths.sort();
        assert!(lengths[27] - lengths[0] > 300, "lengths vary: {lengths:?}");
    }

    #[test]
    fn text_format_round_trips() {
        let q = one(5, "walking", 1, 0);
        let text = format_motion(&q.motion);
        let back = parse_motion(text.as_bytes(), Path::new("synth.txt")).unwrap();
        assert_eq!(back.len(), q.motion.len());
        for (a, b) in back.frames.iter().zip(&q.motion.frames) {
            for (x, y) in a.iter().zip(b) {
                assert!((x - y).abs() <= 5.1e-8);
            }
        }
        assert_eq!(format_motion(&back), text);
        let first = text.lines().next().unwrap();
        assert_eq!(first.split(',').count(), COLUMNS);
        assert!(first.starts_with("0.0000000,0.0000000,0.0000000,0.0000000,0.0000000,0.0000000,"));
    }

    /// Every true placement survives the trip through the anchor CSV, whose
    /// last entry is dropped as an end marker when it equals the last frame.
    #[test]
    fn anchors_survive_the_csv_and_its_end_marker_rule() {
        for seed in 0..6 {
            let seqs = generate(&SynthOptions {
                seed,
                ..SynthOptions::default()
            });
            let csv = anchors_csv(&seqs);
            let table =
                crate::anchors::parse_csv(&csv, std::path::Path::new("anchors.csv")).unwrap();
            for q in &seqs {
                let row = table.get(&q.id).unwrap();
                let (kept, _) = crate::anchors::strip_end_marker(row, q.motion.frames.len());
                let placements: Vec<usize> =
                    kept.anchors.iter().copied().filter(|&a| a > 0).collect();
                assert_eq!(placements, q.anchors, "seed {seed}, {}", q.id);
            }
        }
    }

    #[test]
    fn cycle_lengths_vary_around_the_period() {
        for (s, a, sub) in [
            (1, "walking", 1),
            (6, "walkingtogether", 2),
            (11, "walking", 2),
        ] {
            let q = one(s, a, sub, 1);
            let n = q.motion.len();
            assert!(q.anchors.windows(2).all(|w| w[0] < w[1]), "{}", q.id);
            assert!(q.anchors[0] >= 1 && *q.anchors.last().unwrap() < n);
            // The anchors cover the sequence: no gap at either end longer than a cycle.
            assert!((q.anchors[0] as f64) < 1.2 * q.period);
            assert!(((n - q.anchors.last().unwrap()) as f64) < 1.2 * q.period);
            let cycles: Vec<f64> = q.anchors.windows(2).map(|w| (w[1] - w[0]) as f64).collect();
            let mean = cycles.iter().sum::<f64>() / cycles.len() as f64;
            let sd = (cycles.iter().map(|c| (c - mean).powi(2)).sum::<f64>() / cycles.len() as f64)
                .sqrt();
            assert!(
                (mean - q.period).abs() < 0.05 * q.period,
                "{}: mean {mean} vs {}",
                q.id,
                q.period
            );
            assert!(
                sd > 0.025 * q.period,
                "{}: cycles barely vary (sd {sd})",
                q.id
            );
            for c in &cycles {
                assert!(
                    (c - q.period).abs() <= 0.1 * q.period + 1.0,
                    "{}: cycle {c} vs {}",
                    q.id,
                    q.period
                );
            }
        }
        // The largest allowed variation, on a subject outside the release's list.
        let mut wild = short_opts(1);
        wild.subjects = vec![3];
        wild.tempo_variation = 0.3;
        let q = generate_sequence(&SequenceId::new(3, "walking", 1), &wild);
        for w in q.anchors.windows(2) {
            assert!(((w[1] - w[0]) as f64 - q.period).abs() <= 0.3 * q.period + 1.0);
        }
        let (h, v) = foot_signals(&global(&q.motion));
        for &a in &q.anchors[1..q.anchors.len() - 1] {
            assert!(v[a - 1..=a + 1].iter().cloned().fold(f64::MAX, f64::min) < 3.0);
            assert!(h[a] < h[a - (0.2 * q.period) as usize]);
        }
        // Without tempo variation every cycle lasts the period (to rounding).
        let mut steady = short_opts(1);
        steady.tempo_variation = 0.0;
        let q = generate_sequence(&SequenceId::new(8, "walking", 1), &steady);
        for w in q.anchors.windows(2) {
            assert!(((w[1] - w[0]) as f64 - q.period).abs() <= 1.0);
        }
    }

    #[test]
    fn right_foot_lands_at_the_anchors() {
        for (s, a, sub) in [
            (5, "walking", 1),
            (8, "walkingtogether", 1),
            (9, "walking", 2),
        ] {
            let q = one(s, a, sub, 2);
            let pos = global(&q.motion);
            let (h, v) = foot_signals(&pos);
            for w in q.anchors.windows(2) {
                let (a0, a1) = (w[0], w[1]);
                let len = (a1 - a0) as f64;
                let cycle = &h[a0..a1];
                let lo = cycle.iter().cloned().fold(f64::MAX, f64::min);
                let hi = cycle.iter().cloned().fold(f64::MIN, f64::max);
                assert!(
                    hi - lo > 100.0,
                    "{}: swing lifts the foot ({lo}..{hi})",
                    q.id
                );
                // At the placement the foot is near its lowest and (nearly) stopped.
                assert!(
                    h[a0] - lo < 0.2 * (hi - lo),
                    "{} at {a0}: {} above lowest {lo}",
                    q.id,
                    h[a0]
                );
                let peak = v[a0..a1].iter().cloned().fold(0.0, f64::max);
                assert!(
                    v[a0] < 0.15 * peak,
                    "{} at {a0}: foot speed {} (swing peak {peak})",
                    q.id,
                    v[a0]
                );
                let settled = v[a0 - 1..=a0 + 1].iter().cloned().fold(f64::MAX, f64::min);
                assert!(settled < 3.0, "{} at {a0}: foot speed {settled}", q.id);
                // Mid-swing it is well up.
                let mid = a0 + (0.8 * len) as usize;
                assert!(h[mid] - lo > 0.5 * (hi - lo), "{} at {mid}", q.id);
                // Flat stance: the foot stays put on the ground.
                let (s0, s1) = (a0 + (0.1 * len) as usize, a0 + (0.38 * len) as usize);
                let drift = (pos[s1][RIGHT_FOOT] - pos[s0][RIGHT_FOOT]).length();
                assert!(drift < 4.0, "{}: stance foot slid {drift} mm", q.id);
                assert!(v[s0..s1].iter().all(|&x| x < 2.0), "{}", q.id);
            }
            // The ground stays level: stance heights agree across the sequence.
            let stance_y: Vec<f64> = q
                .anchors
                .iter()
                .map(|&a| pos[a + 10][RIGHT_FOOT].y)
                .collect();
            let spread = stance_y.iter().cloned().fold(f64::MIN, f64::max)
                - stance_y.iter().cloned().fold(f64::MAX, f64::min);
            assert!(
                spread < 5.0,
                "{}: ground height varies by {spread} mm",
                q.id
            );
        }
    }

    #[test]
    fn a_contact_detector_finds_the_anchors() {
        for (s, a, sub) in [
            (1, "walking", 2),
            (7, "walkingtogether", 1),
            (11, "walkingtogether", 2),
        ] {
            let q = one(s, a, sub, 5);
            let found = detect(&global(&q.motion));
            // Every true placement is found within ±2 frames, nothing else is.
            let inner: Vec<usize> = q
                .anchors
                .iter()
                .cloned()
                .filter(|&a| a > 3 && a + 8 < q.motion.len())
                .collect();
            for a in &inner {
                assert!(
                    found.iter().any(|f| f.abs_diff(*a) <= 2),
                    "{}: anchor {a} not found in {found:?}",
                    q.id
                );
            }
            for f in &found {
                assert!(
                    q.anchors.iter().any(|a| a.abs_diff(*f) <= 2),
                    "{}: spurious {f}",
                    q.id
                );
            }
        }
    }

    #[test]
    fn walks_forward_along_its_facing() {
        for (s, a, sub) in [(6, "walking", 1), (9, "walkingtogether", 2)] {
            let q = one(s, a, sub, 0);
            let n = q.motion.len();
            let traj = crate::fk::root_trajectory(&q.motion);
            let path: f64 = traj
                .windows(2)
                .map(|w| (w[1].translation - w[0].translation).length())
                .sum();
            let net = (traj[n - 1].translation - traj[0].translation).length();
            let cycles = n as f64 / q.period;
            // About one of the subject's strides per cycle (0.7–1.3 m).
            let stride = subject_style(0, s).stride;
            assert!((680.0..1300.0).contains(&stride));
            let per_cycle = path / cycles;
            assert!(
                per_cycle > 0.85 * stride && per_cycle < 1.15 * stride,
                "{}: {per_cycle} mm per cycle",
                q.id
            );
            assert!(net > 0.3 * path, "{}: net {net} of {path}", q.id);
            // Forward is the body's +z: the per-frame change is mostly along it.
            let fwd: f64 = q.motion.frames[1..].iter().map(|f| f[2]).sum::<f64>() / (n - 1) as f64;
            let side: f64 = q.motion.frames[1..].iter().map(|f| f[0]).sum::<f64>() / (n - 1) as f64;
            let up: f64 = q.motion.frames[1..].iter().map(|f| f[1]).sum::<f64>() / (n - 1) as f64;
            assert!(fwd > 10.0, "{}: forward {fwd} mm/frame", q.id);
            assert!(
                side.abs() < 0.1 * fwd && up.abs() < 0.05 * fwd,
                "{}: {side} {up}",
                q.id
            );
            // The root stays at walking height above the feet.
            let pos = global(&q.motion);
            let bob: Vec<f64> = pos
                .iter()
                .map(|p| p[0].y - p[RIGHT_FOOT].y.min(p[LEFT_FOOT].y))
                .collect();
            let lo = bob.iter().cloned().fold(f64::MAX, f64::min);
            let hi = bob.iter().cloned().fold(f64::MIN, f64::max);
            assert!(
                lo > 780.0 && hi < 900.0 && hi - lo > 10.0,
                "{}: root height {lo}..{hi}",
                q.id
            );
        }
    }

    #[test]
    fn walkingtogether_turns_and_walking_goes_straighter() {
        let heading_change = |q: &SynthSequence| {
            let traj = crate::fk::root_trajectory(&q.motion);
            let fwd = |r: &RootPose| {
                let z = r.rotation.transpose() * DVec3::Z;
                z.x.atan2(z.z)
            };
            let mut total = 0.0;
            for w in traj.windows(2) {
                let d = fwd(&w[1]) - fwd(&w[0]);
                total += (d + PI).rem_euclid(TAU) - PI;
            }
            total.abs()
        };
        for sub in [1, 2] {
            let w = one(5, "walking", sub, 0);
            let t = one(5, "walkingtogether", sub, 0);
            let (hw, ht) = (heading_change(&w), heading_change(&t));
            let per_m = |q: &SynthSequence, h: f64| h / (q.motion.len() as f64 / q.period);
            assert!(per_m(&t, ht) > 0.04, "walkingtogether turns: {ht} rad");
            assert!(
                per_m(&w, hw) < per_m(&t, ht),
                "walking {hw} vs together {ht}"
            );
        }
    }

    #[test]
    fn arms_swing_against_the_legs() {
        let q = one(8, "walking", 2, 0);
        let pos = positions(
            &q.motion,
            FkOptions {
                every: 1,
                keep_root: false,
            },
        );
        // In the root frame +z is forward.
        let legs: Vec<f64> = pos
            .iter()
            .map(|p| p[RIGHT_FOOT].z - p[LEFT_FOOT].z)
            .collect();
        let arms: Vec<f64> = pos.iter().map(|p| p[19].z - p[27].z).collect();
        let corr = correlation(&legs, &arms);
        assert!(
            corr > 0.6,
            "left wrist forward when the right foot is: r = {corr}"
        );
        let swing = arms.iter().cloned().fold(f64::MIN, f64::max)
            - arms.iter().cloned().fold(f64::MAX, f64::min);
        assert!(swing > 150.0, "wrists swing {swing} mm");
        // Upright: head above the root, feet below, hands beside the hips.
        for p in pos.iter().step_by(97) {
            assert!(p[15].y > 600.0 && p[RIGHT_FOOT].y < -700.0 && p[LEFT_FOOT].y < -700.0);
            assert!(p[19].x > 100.0 && p[27].x < -100.0 && p[19].y < 200.0 && p[19].y > -250.0);
        }
    }

    fn correlation(a: &[f64], b: &[f64]) -> f64 {
        let n = a.len() as f64;
        let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
        let cov: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
        let va: f64 = a.iter().map(|x| (x - ma).powi(2)).sum();
        let vb: f64 = b.iter().map(|y| (y - mb).powi(2)).sum();
        cov / (va * vb).sqrt()
    }

    #[test]
    fn subjects_have_their_own_style() {
        let a = one(1, "walking", 1, 0);
        let b = one(1, "walking", 2, 0);
        let c = one(9, "walking", 1, 0);
        // A subject's sequences share a nominal period (within a few percent).
        assert!((a.period - b.period).abs() <= 0.04 * a.period + 0.5);
        assert_ne!(subject_style(0, 1).stride, subject_style(0, 9).stride);
        assert_ne!(format_motion(&a.motion), format_motion(&c.motion));
    }

    #[test]
    fn anchors_csv_has_the_authors_columns() {
        let seqs = generate(&short_opts(2));
        let csv = anchors_csv(&seqs);
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(
            lines[0],
            "Dataset,Period,OurDualWindowDCT,HisRepFixedDCT,Start Frame"
        );
        assert_eq!(lines.len(), seqs.len() + 1);
        assert!(csv.ends_with('\n'));
        for (line, q) in lines[1..].iter().zip(&seqs) {
            let cols: Vec<&str> = line.split(',').collect();
            assert_eq!(SequenceId::from_csv_name(cols[0]).as_ref(), Some(&q.id));
            assert_eq!(cols[1].parse::<f64>().unwrap(), q.period);
            assert_eq!(&cols[2..5], &["mp4", "mp4", "0"]);
            let anchors: Vec<usize> = cols[5..].iter().map(|c| c.parse().unwrap()).collect();
            assert_eq!(anchors, q.anchors);
        }
        assert!(lines[1].starts_with("walking1_s5.txt,"));
    }

    #[test]
    fn dataset_is_written_whole_and_reproducibly() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("synth");
        let mut opts = short_opts(6);
        opts.subjects = vec![5];
        opts.actions = vec!["walking".into()];
        let seqs = write_dataset(&out, &opts).unwrap();
        assert_eq!(seqs.len(), 2);
        let found = crate::dataset::discover(&out).unwrap();
        assert_eq!(found.len(), 2);
        for (q, (id, path)) in seqs.iter().zip(&found) {
            assert_eq!(&q.id, id);
            assert_eq!(
                std::fs::read_to_string(path).unwrap(),
                format_motion(&q.motion)
            );
        }
        assert_eq!(
            std::fs::read_to_string(out.join(ANCHORS_FILE)).unwrap(),
            anchors_csv(&seqs)
        );
        let first = std::fs::read(out.join("S5/walking_1.txt")).unwrap();
        // Rewriting replaces the folder with identical bytes and leaves nothing beside it.
        write_dataset(&out, &opts).unwrap();
        assert_eq!(std::fs::read(out.join("S5/walking_1.txt")).unwrap(), first);
        let names: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, vec!["synth".to_string()]);
        // Bad options: an error naming the field, and the old output is untouched.
        opts.max_frames = 10;
        let e = write_dataset(&out, &opts).unwrap_err().to_string();
        assert!(e.contains("max_frames"), "{e}");
        assert_eq!(std::fs::read(out.join("S5/walking_1.txt")).unwrap(), first);
    }

    #[test]
    fn options_are_validated() {
        assert!(SynthOptions::default().validate().is_ok());
        let bad = [
            SynthOptions {
                subjects: vec![],
                ..SynthOptions::default()
            },
            SynthOptions {
                subjects: vec![5, 5],
                ..SynthOptions::default()
            },
            SynthOptions {
                actions: vec!["walking1".into()],
                ..SynthOptions::default()
            },
            SynthOptions {
                actions: vec!["Walk ing".into()],
                ..SynthOptions::default()
            },
            SynthOptions {
                min_frames: 100,
                ..SynthOptions::default()
            },
            SynthOptions {
                tempo_variation: 0.5,
                ..SynthOptions::default()
            },
            SynthOptions {
                tempo_variation: f64::NAN,
                ..SynthOptions::default()
            },
        ];
        for o in bad {
            assert!(o.validate().is_err(), "{o:?}");
        }
    }

    #[test]
    fn forward_kinematics_keeps_bones_and_clock_is_monotone() {
        let q = one(6, "walkingtogether", 1, 9);
        let pos = global(&q.motion);
        for p in pos.iter().step_by(211) {
            for j in 1..32 {
                let parent = crate::skeleton::PARENTS[j].unwrap();
                let len = DVec3::from(OFFSETS_MM[j]).length();
                assert!(((p[j] - p[parent]).length() - len).abs() < 1e-6);
            }
        }
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let clock = Clock::new(&mut rng, 70.0, 0.1, 2000);
        let mut last = clock.phase(0.0);
        for t in 1..20000 {
            let p = clock.phase(t as f64 * 0.1);
            assert!(p > last);
            let rate = (p - last) / 0.1;
            assert!(
                rate > 1.0 / 70.0 / 1.25 && rate < 1.0 / 70.0 / 0.75,
                "rate {rate}"
            );
            last = p;
        }
        for (k, &s) in clock.strikes().iter().enumerate() {
            assert!((clock.phase(s) - (k as f64 - BEFORE as f64)).abs() < 1e-9);
        }
    }

    #[test]
    fn contacts_and_clearance_hold_across_seeds() {
        let ids = [
            (1, "walking", 1),
            (6, "walkingtogether", 2),
            (8, "walking", 2),
            (11, "walkingtogether", 1),
        ];
        for seed in [11, 12] {
            for (i, (s, a, sub)) in ids.iter().enumerate() {
                if (i + seed as usize) % 2 == 1 {
                    continue;
                }
                let q = one(*s, a, *sub, seed);
                let pos = global(&q.motion);
                let found = detect(&pos);
                for &a in q
                    .anchors
                    .iter()
                    .filter(|&&a| a > 3 && a + 8 < q.motion.len())
                {
                    assert!(
                        found.iter().any(|f| f.abs_diff(a) <= 2),
                        "seed {seed} {}: anchor {a}",
                        q.id
                    );
                }
                // The ground is where the ball of the foot rests in flat stance; no
                // foot point goes below it.
                let ground: Vec<f64> = q
                    .anchors
                    .windows(2)
                    .map(|w| pos[w[0] + (w[1] - w[0]) / 4][crate::skeleton::RIGHT_TOE].y)
                    .collect();
                let g = ground.iter().sum::<f64>() / ground.len() as f64;
                for p in &pos {
                    for j in [3, 4, 5, 8, 9, 10] {
                        assert!(
                            p[j].y > g - 3.0,
                            "seed {seed} {}: joint {j} {} below ground {g}",
                            q.id,
                            p[j].y
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn zero_columns_match_the_release() {
        let Some(dir) = crate::testdata::h36m_dir() else {
            return;
        };
        let real = crate::format::read_motion(&dir.join("S5/walking_1.txt")).unwrap();
        let synth = one(5, "walking", 1, 0);
        let zero = |m: &Motion, c: usize| m.frames[1..].iter().all(|f| f[c].abs() < 5e-8);
        for c in 0..COLUMNS {
            assert_eq!(zero(&real, c), zero(&synth.motion, c), "column {c}");
        }
        // Similar ranges of the main angles (hip flexion, knee flexion, toe bend).
        let range = |m: &Motion, c: usize| {
            let v: Vec<f64> = m.frames.iter().map(|f| f[c]).collect();
            (
                v.iter().cloned().fold(f64::MAX, f64::min),
                v.iter().cloned().fold(f64::MIN, f64::max),
            )
        };
        for c in [6, 9, 15, 21, 24, 30] {
            let (rl, rh) = range(&real, c);
            let (sl, sh) = range(&synth.motion, c);
            assert!(
                (sh - sl) > 0.5 * (rh - rl) && (sh - sl) < 2.0 * (rh - rl),
                "column {c}: {sl}..{sh} vs {rl}..{rh}"
            );
        }
    }

    #[test]
    fn the_projects_csv_reader_and_detector_agree() {
        let seqs = generate(&short_opts(8));
        let table =
            crate::anchors::parse_csv(&anchors_csv(&seqs), Path::new(ANCHORS_FILE)).unwrap();
        assert_eq!(table.entries.len(), seqs.len());
        for q in &seqs {
            let e = table.get(&q.id).unwrap();
            assert_eq!((e.period, e.start, &e.anchors), (q.period, 0, &q.anchors));
            crate::anchors::validate(e, q.motion.len(), Path::new(ANCHORS_FILE), true).unwrap();
        }
        for q in seqs.iter().step_by(3) {
            let found = crate::anchors::detect(&q.motion, crate::anchors::DetectOptions::default());
            let inner: Vec<usize> = q
                .anchors
                .iter()
                .cloned()
                .filter(|&a| a > 3 && a + 8 < q.motion.len())
                .collect();
            assert_eq!(
                crate::anchors::matched(&inner, &found, 2),
                inner.len(),
                "{}: {found:?} vs {inner:?}",
                q.id
            );
        }
    }

    #[test]
    #[ignore]
    fn timing() {
        let t0 = std::time::Instant::now();
        let all = generate(&SynthOptions::default());
        println!(
            "generate default ({} seqs, {} frames): {:?}",
            all.len(),
            all.iter().map(|q| q.motion.len()).sum::<usize>(),
            t0.elapsed()
        );
        let dir = tempfile::tempdir().unwrap();
        let t0 = std::time::Instant::now();
        write_dataset(&dir.path().join("d"), &SynthOptions::default()).unwrap();
        println!("write_dataset default: {:?}", t0.elapsed());
    }
}
