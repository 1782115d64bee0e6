//! Pose-building helpers: body-frame rotations, stored exponential maps, smooth
//! noise and easing curves.

use glam::{DMat3, DVec3};
use motion::format::Frame;
use motion::rotation::matrix_to_expmap;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::TAU;

/// Smooth low-amplitude noise: a few slow sinusoids per axis.
pub(super) struct Wobble {
    pub(super) terms: Vec<(f64, DVec3, DVec3)>,
}

impl Wobble {
    pub(super) fn new(rng: &mut ChaCha8Rng, amp: f64) -> Wobble {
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

    pub(super) fn at(&self, t: f64) -> DVec3 {
        let mut v = DVec3::ZERO;
        for (f, a, ph) in &self.terms {
            let w = TAU * f * t;
            v += *a * DVec3::new((w + ph.x).sin(), (w + ph.y).sin(), (w + ph.z).sin());
        }
        v
    }
}

pub(super) fn yaw(a: f64) -> DMat3 {
    DMat3::from_rotation_y(a)
}
/// Positive pitch tips +y forward (towards +z) and +z down.
pub(super) fn pitch(a: f64) -> DMat3 {
    DMat3::from_rotation_x(a)
}
/// Positive roll tips +y towards −x (the body's right).
pub(super) fn roll(a: f64) -> DMat3 {
    DMat3::from_rotation_z(a)
}
pub(super) fn small_rotation(v: DVec3) -> DMat3 {
    motion::rotation::expmap_to_matrix(v)
}

/// A frame whose +y is `y` and whose +z is as close to `forward` as possible.
pub(super) fn frame_y(y: DVec3, forward: DVec3) -> DMat3 {
    let y = y.normalize();
    let z = (forward - y * forward.dot(y)).normalize();
    DMat3::from_cols(y.cross(z), y, z)
}

/// The stored exponential map of a joint whose parent frame is `parent` and own
/// frame `child` (column convention): the row-vector local rotation is
/// `(parentᵀ child)ᵀ`.
pub(super) fn stored(parent: &DMat3, child: &DMat3) -> DVec3 {
    matrix_to_expmap(child.transpose() * *parent)
}

pub(super) fn set(frame: &mut Frame, joint: usize, v: DVec3) {
    frame[3 + 3 * joint] = v.x;
    frame[4 + 3 * joint] = v.y;
    frame[5 + 3 * joint] = v.z;
}

pub(super) fn get(frame: &Frame, joint: usize) -> DVec3 {
    DVec3::new(
        frame[3 + 3 * joint],
        frame[4 + 3 * joint],
        frame[5 + 3 * joint],
    )
}

/// Minimum-jerk ease: 0 → 1 with zero velocity and acceleration at both ends.
pub(super) fn min_jerk(u: f64) -> f64 {
    let u = u.clamp(0.0, 1.0);
    u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
}

/// Cubic Hermite between `a` (slope `ma`) and `b` (slope `mb`) on `u ∈ [0, 1]`.
pub(super) fn hermite<T>(a: T, ma: T, b: T, mb: T, u: f64) -> T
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

/// Gaussian smoothing (σ in samples), edges handled by renormalising.
pub(super) fn smooth(x: &[f64], sigma: f64) -> Vec<f64> {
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
