//! Seed derivation: independent, release-stable random streams per subject and
//! sequence.

/// Tags that keep the random streams of subjects and sequences apart.
pub(super) const SUBJECT_STREAM: u64 = 0x5355_424a;
pub(super) const SEQUENCE_STREAM: u64 = 0x5345_5155;

/// SplitMix64 folded over a list of words: a seed derivation that stays the same
/// across compiler releases (unlike std's hasher).
pub(super) fn mix(words: &[u64]) -> u64 {
    let mut h: u64 = 0x243F_6A88_85A3_08D3;
    for &w in words {
        h = splitmix(h ^ w);
    }
    h
}

pub(super) fn splitmix(z: u64) -> u64 {
    let mut z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

pub(super) fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xCBF2_9CE4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01B3)
    })
}
