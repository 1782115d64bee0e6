//! The root trajectory: the walking path on the ground.

use glam::DVec3;
use std::f64::consts::TAU;

/// The walking path on the ground: heading as a function of arc length (mm), and
/// the integrated positions on a fine grid.
pub(super) struct WalkPath {
    pub(super) s0: f64,
    pub(super) ds: f64,
    pub(super) points: Vec<DVec3>,
    pub(super) heading0: f64,
    pub(super) curvature: f64,
    pub(super) meander: f64,
    pub(super) wavelength: f64,
    pub(super) meander_phase: f64,
}

impl WalkPath {
    pub(super) fn heading(&self, s: f64) -> f64 {
        self.heading0
            + self.curvature * s
            + self.meander * (TAU * s / self.wavelength + self.meander_phase).sin()
    }

    pub(super) fn build(mut self, s_lo: f64, s_hi: f64) -> Self {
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

    pub(super) fn point(&self, s: f64) -> DVec3 {
        let x = ((s - self.s0) / self.ds).max(0.0);
        let i = (x.floor() as usize).min(self.points.len() - 2);
        let f = x - i as f64;
        self.points[i].lerp(self.points[i + 1], f)
    }
}

/// The left of a body facing `heading` (the skeleton's +x).
pub(super) fn left_of(heading: f64) -> DVec3 {
    DVec3::new(heading.cos(), 0.0, -heading.sin())
}
