//! Where the walker heads, cycle by cycle: a side view of a walk that turns (a
//! curve, a figure of eight) must turn with it, or the camera that was beside the
//! walker at the start looks at their front a quarter-turn later.

use super::{facing, Rig};
use glam::DVec3;
use std::ops::Range;

/// How far (degrees) one gait cycle's heading may stray from the whole clip's
/// before the camera follows the walk cycle by cycle. A straight walk's cycles
/// stay within a few degrees of each other (the pelvis swings, the path wavers):
/// they keep one camera.
pub const FOLLOW_HEADING_DEG: f64 = 20.0;

/// A stretch of frames seen with one heading.
#[derive(Clone, Debug, PartialEq)]
pub struct HeadingSpan {
    pub frames: Range<usize>,
    /// Horizontal unit vector the walker heads along over `frames`.
    pub forward: DVec3,
}

impl Rig {
    /// The heading over `frames`: the body root's horizontal travel where it covers
    /// a quarter of the figure's height (a walking cycle covers about 1.5 heights),
    /// else the facing from the hips (or shoulders), as for the whole clip.
    pub fn heading(&self, frames: Range<usize>) -> DVec3 {
        let n = self.poses.len();
        let frames = frames.start.min(n)..frames.end.min(n);
        if frames.is_empty() {
            return self.forward;
        }
        let up = self.up;
        let flat = |v: DVec3| v - up * v.dot(up);
        let world = |f: usize| self.poses[f][self.body_root] + self.shifts[f];
        let travel = flat(world(frames.end - 1) - world(frames.start));
        if travel.length() > 0.25 * self.height_mm {
            return travel.normalize();
        }
        facing(&self.joints, &self.poses[frames], up)
    }

    /// The spans the side view keeps one heading over: one per gait cycle (from
    /// the cycle's start, tiled both ways over the clip, the partial ends joined to
    /// their neighbours) where some cycle's heading is more than
    /// [`FOLLOW_HEADING_DEG`] from the clip's; else one span, the whole clip, with
    /// the clip's heading. Without a gait cycle (first frame, period), one span.
    pub fn heading_spans(&self, cycle: Option<(usize, f64)>) -> Vec<HeadingSpan> {
        let n = self.poses.len();
        let whole = vec![HeadingSpan {
            frames: 0..n,
            forward: self.forward,
        }];
        let Some((start, period)) = cycle else {
            return whole;
        };
        if !(period.is_finite() && period >= 2.0) || 2.0 * period > n as f64 {
            return whole;
        }
        // Cycle boundaries start + k·period inside the clip, for every whole k.
        let first = -((start as f64 / period).floor() as i64);
        let mut cuts: Vec<usize> = (first..)
            .map(|k| (start as f64 + k as f64 * period).round())
            .take_while(|&b| b < n as f64)
            .filter(|&b| b > 0.0)
            .map(|b| b as usize)
            .collect();
        // A partial cycle at either end of under half a period joins its neighbour.
        let half = (0.5 * period).ceil() as usize;
        if cuts.first().is_some_and(|&b| b < half) {
            cuts.remove(0);
        }
        if cuts.last().is_some_and(|&b| n - b < half) {
            cuts.pop();
        }
        let mut edges = vec![0];
        edges.extend(cuts);
        edges.push(n);
        let spans: Vec<HeadingSpan> = edges
            .windows(2)
            .map(|w| HeadingSpan {
                frames: w[0]..w[1],
                forward: self.heading(w[0]..w[1]),
            })
            .collect();
        let limit = FOLLOW_HEADING_DEG.to_radians().cos();
        if spans.len() < 2 || spans.iter().all(|s| s.forward.dot(self.forward) >= limit) {
            return whole;
        }
        spans
    }
}

/// The turn (degrees) from heading `a` to heading `b` about `up`, positive
/// counter-clockwise seen from above (a left turn), for reports.
pub fn turn_deg(a: DVec3, b: DVec3, up: DVec3) -> f64 {
    a.cross(b).dot(up).atan2(a.dot(b)).to_degrees()
}
