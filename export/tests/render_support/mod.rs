//! Shared helpers of the render tests: a small deterministic walking-like motion.
#![allow(dead_code)]

use motion::skeleton::{joint_index, COLUMNS};
use motion::Motion;

/// `frames` frames (50 Hz) of legs and arms swinging in opposition, with knee and
/// elbow bends, so that limbs move in depth and cross each other in a side view.
pub fn swing_motion(frames: usize) -> Motion {
    let j = |n: &str| joint_index(n).unwrap();
    let mut out = Vec::with_capacity(frames);
    for t in 0..frames {
        let ph = t as f64 / 50.0 * std::f64::consts::TAU;
        let mut f = [0.0; COLUMNS];
        let mut set = |joint: usize, v: [f64; 3]| {
            let c = 3 + 3 * joint;
            f[c..c + 3].copy_from_slice(&v);
        };
        set(j("RightUpLeg"), [0.5 * ph.sin(), 0.0, 0.0]);
        set(j("LeftUpLeg"), [-0.5 * ph.sin(), 0.0, 0.0]);
        set(j("RightLeg"), [-0.4 * (1.0 + ph.cos()), 0.0, 0.0]);
        set(j("LeftLeg"), [-0.4 * (1.0 - ph.cos()), 0.0, 0.0]);
        set(j("LeftArm"), [0.0, 0.0, -1.2]);
        set(j("RightArm"), [0.0, 0.0, 1.2]);
        set(j("LeftForeArm"), [0.4 * ph.sin(), -0.3, 0.0]);
        set(j("RightForeArm"), [-0.4 * ph.sin(), 0.3, 0.0]);
        set(j("Spine1"), [0.1, 0.05 * ph.sin(), 0.0]);
        out.push(f);
    }
    Motion { frames: out }
}
