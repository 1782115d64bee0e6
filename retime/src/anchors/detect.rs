//! Automatic detection of right-foot placements from forward kinematics.

use super::repair::{median, median_cycle};
use motion::fk::{positions, FkOptions};
use motion::format::Motion;
use motion::skeleton::{FRAME_RATE_HZ, RIGHT_FOOT};

/// Options of the right-foot placement detector.
///
/// The defaults were chosen on all 28 real sequences against the authors'
/// annotations (one setting for every subject; the annotations are not used by
/// the detector itself).
#[derive(Clone, Copy, Debug)]
pub struct DetectOptions {
    /// Smoothing window of the foot speed (frames, odd).
    pub smooth: usize,
    /// The foot is flat when its speed falls below this fraction of its swing peak.
    pub speed_fraction: f64,
    /// Where between foot-flat (0) and the foot's farthest forward reach in front
    /// of the pelvis (1, about heel strike) the placement lies. The annotated
    /// placements fall between the two events.
    pub reach_weight: f64,
    /// The farthest reach is looked for within this many frames after the swing
    /// peak.
    pub reach_window: usize,
    /// A cycle longer than this many median cycles has no swing: the walker
    /// stands. The rhythm is carried through the stop with placements every median
    /// cycle after the last one, as the annotators did (0 disables).
    pub stop_fill: f64,
    /// Shift applied to the detected placement (frames).
    pub shift: i64,
}

impl Default for DetectOptions {
    fn default() -> Self {
        DetectOptions {
            smooth: 3,
            speed_fraction: 0.2,
            reach_weight: 0.4,
            reach_window: 40,
            stop_fill: 1.5,
            shift: 0,
        }
    }
}

/// Signals the detector works on, per 50 Hz frame: right-foot speed in the ground
/// plane (mm/frame, global), right-foot height above the root (mm) and the
/// right foot's forward reach: its position relative to the root along the
/// walking direction (mm).
pub struct FootSignals {
    pub speed: Vec<f64>,
    pub height: Vec<f64>,
    pub reach: Vec<f64>,
}

fn moving_average(x: &[f64], w: usize) -> Vec<f64> {
    let h = (w / 2) as isize;
    let n = x.len() as isize;
    (0..n)
        .map(|i| {
            let lo = (i - h).max(0);
            let hi = (i + h).min(n - 1);
            x[lo as usize..=hi as usize].iter().sum::<f64>() / (hi - lo + 1) as f64
        })
        .collect()
}

/// Central difference (one-sided at the ends).
fn gradient(x: &[f64]) -> Vec<f64> {
    let n = x.len();
    (0..n)
        .map(|t| match (t, n) {
            (_, 0 | 1) => 0.0,
            (0, _) => x[1] - x[0],
            (t, n) if t == n - 1 => x[t] - x[t - 1],
            (t, _) => 0.5 * (x[t + 1] - x[t - 1]),
        })
        .collect()
}

/// Smoothing window of the root velocity that gives the walking direction: about
/// one second, so that a step's sway does not turn it.
const HEADING_WINDOW: usize = 51;

/// Foot signals from forward kinematics with the root trajectory kept.
pub fn foot_signals(motion: &Motion) -> FootSignals {
    let pos = positions(
        motion,
        FkOptions {
            every: 1,
            keep_root: true,
        },
    );
    let n = pos.len();
    let mut speed = vec![0.0; n];
    for t in 0..n {
        let a = pos[t.saturating_sub(1)][RIGHT_FOOT];
        let b = pos[(t + 1).min(n - 1)][RIGHT_FOOT];
        let d = b - a;
        let steps = ((t + 1).min(n - 1) - t.saturating_sub(1)).max(1) as f64;
        speed[t] = (d.x * d.x + d.z * d.z).sqrt() / steps;
    }
    let height = pos.iter().map(|p| p[RIGHT_FOOT].y - p[0].y).collect();
    let rx: Vec<f64> = pos.iter().map(|p| p[0].x).collect();
    let rz: Vec<f64> = pos.iter().map(|p| p[0].z).collect();
    let vx = moving_average(&gradient(&rx), HEADING_WINDOW);
    let vz = moving_average(&gradient(&rz), HEADING_WINDOW);
    let reach = (0..n)
        .map(|t| {
            let norm = (vx[t] * vx[t] + vz[t] * vz[t]).sqrt() + 1e-9;
            let d = pos[t][RIGHT_FOOT] - pos[t][0];
            (d.x * vx[t] + d.z * vz[t]) / norm
        })
        .collect();
    FootSignals {
        speed,
        height,
        reach,
    }
}

/// Detect right-foot placements. Each swing is a peak of foot speed; after it the
/// heel strikes about where the foot reaches farthest in front of the pelvis, and
/// the foot is flat where its speed first falls below a fraction of the peak. The
/// placement is taken between the two ([`DetectOptions::reach_weight`]). Where the
/// walker stands, placements continue every median cycle
/// ([`DetectOptions::stop_fill`]).
pub fn detect(motion: &Motion, opts: DetectOptions) -> Vec<usize> {
    let sig = foot_signals(motion);
    detect_from_signals(&sig, opts)
}

/// [`detect`] on precomputed signals.
pub fn detect_from_signals(sig: &FootSignals, opts: DetectOptions) -> Vec<usize> {
    let n = sig.speed.len();
    if n < 10 {
        return Vec::new();
    }
    let v = moving_average(&sig.speed, opts.smooth.max(1));
    // Swing peaks: local maxima above the median speed, at least ~0.5 s apart
    // (a walking cycle at 50 Hz is 55–90 frames; half a second is 25 frames).
    let mut sorted = v.clone();
    let med = median(&mut sorted);
    let min_sep = (0.5 * FRAME_RATE_HZ) as usize;
    let mut peaks: Vec<usize> = Vec::new();
    let radius = 12usize;
    for t in 1..n - 1 {
        let lo = t.saturating_sub(radius);
        let hi = (t + radius).min(n - 1);
        let is_max = v[lo..=hi].iter().all(|&x| x <= v[t]) && v[t] > 2.0 * med.max(1e-9);
        if is_max {
            if let Some(&last) = peaks.last() {
                if t - last < min_sep {
                    if v[t] > v[last] {
                        peaks.pop();
                    } else {
                        continue;
                    }
                }
            }
            peaks.push(t);
        }
    }
    let mut out: Vec<usize> = Vec::new();
    for (k, &p) in peaks.iter().enumerate() {
        let limit = peaks.get(k + 1).copied().unwrap_or(n);
        let thr = opts.speed_fraction * v[p];
        // Where the foot pivots or slides (turns), the speed may never drop that far:
        // then the slowest frame before the next swing is the foot-flat frame.
        let flat = (p..limit)
            .find(|&t| v[t] < thr)
            .or_else(|| (p + 1..limit).min_by(|&x, &y| v[x].partial_cmp(&v[y]).unwrap()));
        let Some(flat) = flat else { continue };
        let reach = if sig.reach.len() == n {
            // First frame of the farthest reach within the window.
            (p..limit.min(p + opts.reach_window.max(1)))
                .fold(None, |best: Option<usize>, t| match best {
                    Some(b) if sig.reach[b] >= sig.reach[t] => Some(b),
                    _ => Some(t),
                })
                .unwrap_or(flat)
        } else {
            flat
        };
        let at = flat as f64 + opts.reach_weight * (reach as f64 - flat as f64);
        let t = (at.round() as i64 + opts.shift).clamp(0, n as i64 - 1) as usize;
        if out.last().is_none_or(|&l| t > l) {
            out.push(t);
        }
    }
    if opts.stop_fill > 0.0 {
        out = carry_through_stops(&out, opts.stop_fill);
    }
    out
}

/// A cycle longer than `long` median cycles holds no swing of the right foot: the
/// walker stopped. Keep the rhythm through the stop with a placement every median
/// cycle after the last real one (round(L/m) − 1 of them), so every cycle stays
/// about one period long.
fn carry_through_stops(placements: &[usize], long: f64) -> Vec<usize> {
    if placements.len() < 3 {
        return placements.to_vec();
    }
    let m = median_cycle(placements);
    let mut out = vec![placements[0]];
    for w in placements.windows(2) {
        let (x, y) = (w[0], w[1]);
        let len = (y - x) as f64;
        if len > long * m {
            let parts = ((len / m).round() as usize).max(2);
            for k in 1..parts {
                out.push((x as f64 + m * k as f64).round() as usize);
            }
        }
        out.push(y);
    }
    out
}

/// How many of `annotated` have a detected anchor within `tolerance` frames.
pub fn matched(annotated: &[usize], detected: &[usize], tolerance: usize) -> usize {
    annotated
        .iter()
        .filter(|&&a| detected.iter().any(|&d| d.abs_diff(a) <= tolerance))
        .count()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stops_keep_the_rhythm() {
        // A 210-frame cycle among 70-frame ones: the walker stood for two cycles.
        let p = vec![0, 70, 140, 350, 420, 490];
        assert_eq!(
            carry_through_stops(&p, 1.5),
            vec![0, 70, 140, 210, 280, 350, 420, 490]
        );
        let regular: Vec<usize> = (0..6).map(|i| 70 * i).collect();
        assert_eq!(carry_through_stops(&regular, 1.5), regular);
    }
}
