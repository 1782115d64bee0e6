//! The training generator (SplitMix64, one u64 of state, so training checkpoints
//! can store and restore it exactly) and the seed mixing derived from it.

use motion::hash::GOLDEN;

/// The training generator: the workspace's one SplitMix64.
pub use motion::hash::SplitMix64 as Rng;

/// Mix two words into one (SplitMix64 finaliser); used to derive per-step and
/// per-layer seeds.
pub fn mix(a: u64, b: u64) -> u64 {
    motion::hash::mix64(a ^ b.wrapping_mul(GOLDEN).wrapping_add(0x6A09_E667_F3BC_C909))
}
