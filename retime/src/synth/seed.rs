//! Seed derivation: independent, release-stable random streams per subject and
//! sequence.

use motion::hash::splitmix64;

/// Tags that keep the random streams of subjects and sequences apart.
pub(super) const SUBJECT_STREAM: u64 = 0x5355_424a;
pub(super) const SEQUENCE_STREAM: u64 = 0x5345_5155;

/// SplitMix64 folded over a list of words: a seed derivation that stays the same
/// across compiler releases (unlike std's hasher).
pub(super) fn mix(words: &[u64]) -> u64 {
    let mut h: u64 = 0x243F_6A88_85A3_08D3;
    for &w in words {
        h = splitmix64(h ^ w);
    }
    h
}

pub(super) fn fnv1a(s: &str) -> u64 {
    motion::hash::fnv1a(s.as_bytes())
}
