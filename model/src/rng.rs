//! A small deterministic generator (SplitMix64): one u64 of state, so training
//! checkpoints can store and restore it exactly.

use motion::hash::GOLDEN;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rng {
    pub state: u64,
}

/// Mix two words into one (SplitMix64 finaliser); used to derive per-step and
/// per-layer seeds.
pub fn mix(a: u64, b: u64) -> u64 {
    motion::hash::mix64(a ^ b.wrapping_mul(GOLDEN).wrapping_add(0x6A09_E667_F3BC_C909))
}

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng { state: seed }
    }
    pub fn next_u64(&mut self) -> u64 {
        let out = motion::hash::splitmix64(self.state);
        self.state = self.state.wrapping_add(GOLDEN);
        out
    }
    /// Uniform in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Uniform in 0..n.
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_f64() * n as f64) as usize % n.max(1)
    }
    pub fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            let j = self.below(i + 1);
            v.swap(i, j);
        }
    }
}
