//! Joint-position errors between two sequences of poses (mm): per joint and per
//! frame, mean and max. Used by `neft check-bvh` and by the export's own checks.

use motion::fk::Pose;
use motion::skeleton::{JOINT_NAMES, NUM_JOINTS};
use std::fmt::Write as _;

/// Errors of `ours` against `reference`, frame by frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Comparison {
    /// Mean and max over frames, per joint (mm).
    pub joint_mean: [f64; NUM_JOINTS],
    pub joint_max: [f64; NUM_JOINTS],
    /// Mean and max over joints, per frame (mm).
    pub frame_mean: Vec<f64>,
    pub frame_max: Vec<f64>,
    /// Mean over all joints and frames, and the largest single error (mm).
    pub mean: f64,
    pub max: f64,
    /// Where the largest error is: (frame, joint).
    pub worst: (usize, usize),
}

/// Compare two equally long pose sequences. Panics if the lengths differ or are
/// zero (callers check and report that with file names).
pub fn compare(ours: &[Pose], reference: &[Pose]) -> Comparison {
    assert_eq!(
        ours.len(),
        reference.len(),
        "sequences of different lengths"
    );
    assert!(!ours.is_empty(), "no frames to compare");
    let n = ours.len() as f64;
    let mut c = Comparison {
        joint_mean: [0.0; NUM_JOINTS],
        joint_max: [0.0; NUM_JOINTS],
        frame_mean: Vec::with_capacity(ours.len()),
        frame_max: Vec::with_capacity(ours.len()),
        mean: 0.0,
        max: 0.0,
        worst: (0, 0),
    };
    for (f, (a, b)) in ours.iter().zip(reference).enumerate() {
        let mut sum = 0.0;
        let mut mx: f64 = 0.0;
        for j in 0..NUM_JOINTS {
            let e = (a[j] - b[j]).length();
            sum += e;
            mx = mx.max(e);
            c.joint_mean[j] += e / n;
            c.joint_max[j] = c.joint_max[j].max(e);
            if e > c.max || (f == 0 && j == 0) {
                c.max = e;
                c.worst = (f, j);
            }
        }
        c.frame_mean.push(sum / NUM_JOINTS as f64);
        c.frame_max.push(mx);
    }
    c.mean = c.frame_mean.iter().sum::<f64>() / n;
    c
}

impl Comparison {
    /// A table for people: every joint, then the `worst_frames` frames with the
    /// largest error (all frames if `all_frames`).
    pub fn report(&self, worst_frames: usize, all_frames: bool) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "{:<16} {:>12} {:>12}", "joint", "mean mm", "max mm");
        for (j, name) in JOINT_NAMES.iter().enumerate() {
            let _ = writeln!(
                s,
                "{:<16} {:>12.6} {:>12.6}",
                name, self.joint_mean[j], self.joint_max[j]
            );
        }
        let mut order: Vec<usize> = (0..self.frame_max.len()).collect();
        if !all_frames {
            order.sort_by(|&a, &b| self.frame_max[b].total_cmp(&self.frame_max[a]));
            order.truncate(worst_frames);
            let _ = writeln!(s, "\nworst {} frames:", order.len());
        } else {
            let _ = writeln!(s, "\nper frame:");
        }
        let _ = writeln!(s, "{:<8} {:>12} {:>12}", "frame", "mean mm", "max mm");
        for f in order {
            let _ = writeln!(
                s,
                "{:<8} {:>12.6} {:>12.6}",
                f, self.frame_mean[f], self.frame_max[f]
            );
        }
        let _ = writeln!(
            s,
            "\nall {} frames: mean {:.6} mm, max {:.6} mm (frame {}, joint {})",
            self.frame_mean.len(),
            self.mean,
            self.max,
            self.worst.0,
            JOINT_NAMES[self.worst.1]
        );
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    #[test]
    fn means_and_maxima() {
        let a = vec![[DVec3::ZERO; NUM_JOINTS]; 3];
        let mut b = a.clone();
        b[1][5] = DVec3::new(3.0, 4.0, 0.0);
        let c = compare(&a, &b);
        assert!((c.max - 5.0).abs() < 1e-12);
        assert_eq!(c.worst, (1, 5));
        assert!((c.joint_mean[5] - 5.0 / 3.0).abs() < 1e-12);
        assert!((c.frame_mean[1] - 5.0 / 32.0).abs() < 1e-12);
        assert!((c.mean - 5.0 / 96.0).abs() < 1e-12);
        assert!(c.report(2, false).contains("RightToeSite"));
    }
}
