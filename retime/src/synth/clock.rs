//! Tempo variation: the clock that maps time to gait phase.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Gait phase as a function of time: a monotone cubic through the right heel
/// strikes (knot k at time `knots[k]` has phase `k - BEFORE`).
pub(super) struct Clock {
    pub(super) knots: Vec<f64>,
    pub(super) slopes: Vec<f64>,
}

/// Heel strikes generated before the first one after frame 0, so that frame 0 lies
/// inside the knots.
pub(super) const BEFORE: usize = 2;

impl Clock {
    pub(super) fn new(rng: &mut ChaCha8Rng, period: f64, variation: f64, frames: usize) -> Clock {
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
    pub(super) fn phase(&self, t: f64) -> f64 {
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
    pub(super) fn strikes(&self) -> &[f64] {
        &self.knots
    }
}
