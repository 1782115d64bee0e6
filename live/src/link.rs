//! An emulated one-way network link: each packet is delayed (fixed delay plus
//! uniform jitter), lost, or held back to arrive after later ones (reordering),
//! all drawn from one seed so that a run repeats exactly.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The link's settings (seconds and probabilities).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LinkConfig {
    pub delay_s: f64,
    /// Each packet's delay is `delay ± jitter` (uniform), never below zero.
    pub jitter_s: f64,
    pub loss: f64,
    /// Probability that a packet is held back by one to three frame intervals
    /// more, so that later packets overtake it.
    pub reorder: f64,
    pub seed: u64,
}

impl LinkConfig {
    pub const PERFECT: LinkConfig = LinkConfig {
        delay_s: 0.0,
        jitter_s: 0.0,
        loss: 0.0,
        reorder: 0.0,
        seed: 0,
    };
}

/// The link's draws, packet by packet.
pub struct Link {
    cfg: LinkConfig,
    rng: ChaCha8Rng,
}

impl Link {
    pub fn new(cfg: LinkConfig) -> Link {
        Link {
            cfg,
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
        }
    }

    /// The arrival time of a packet sent at `sent_s` (`None`: lost).
    /// `interval_s`: the sender's frame interval, the unit of reordering.
    pub fn arrival(&mut self, sent_s: f64, interval_s: f64) -> Option<f64> {
        // Every draw is made for every packet, so one setting changing does not
        // shift the others' draws.
        let lost = self.rng.gen::<f64>() < self.cfg.loss;
        let jitter = (self.rng.gen::<f64>() * 2.0 - 1.0) * self.cfg.jitter_s;
        let held = self.rng.gen::<f64>() < self.cfg.reorder;
        let hold = self.rng.gen_range(1..=3) as f64 * interval_s;
        if lost {
            return None;
        }
        let mut d = (self.cfg.delay_s + jitter).max(0.0);
        if held {
            d += hold;
        }
        Some(sent_s + d)
    }
}

/// Packets in the order they arrive: `(arrival, index)` for each packet not lost,
/// sorted by arrival (ties in sending order).
pub fn schedule(link: &mut Link, sent: &[f64], interval_s: f64) -> Vec<(f64, usize)> {
    let mut out: Vec<(f64, usize)> = sent
        .iter()
        .enumerate()
        .filter_map(|(i, &t)| link.arrival(t, interval_s).map(|a| (a, i)))
        .collect();
    out.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeded_draws_repeat_and_rates_hold() {
        let cfg = LinkConfig {
            delay_s: 0.1,
            jitter_s: 0.02,
            loss: 0.1,
            reorder: 0.05,
            seed: 7,
        };
        let sent: Vec<f64> = (0..20_000).map(|i| i as f64 * 0.02).collect();
        let a = schedule(&mut Link::new(cfg), &sent, 0.02);
        let b = schedule(&mut Link::new(cfg), &sent, 0.02);
        assert_eq!(a, b);
        let lost = 1.0 - a.len() as f64 / sent.len() as f64;
        assert!((lost - 0.1).abs() < 0.01, "lost {lost}");
        let overtaken = a.windows(2).filter(|w| w[1].1 < w[0].1).count();
        assert!(overtaken > 500, "{overtaken} reordered");
        for &(arr, i) in &a {
            let d = arr - sent[i];
            assert!((0.08 - 1e-9..=0.12 + 0.06 + 1e-9).contains(&d), "{d}");
        }
        let perfect = schedule(&mut Link::new(LinkConfig::PERFECT), &sent, 0.02);
        assert!(perfect
            .iter()
            .enumerate()
            .all(|(k, &(t, i))| k == i && t == sent[i]));
    }
}
