//! What the tests share: where they find the real Human3.6M files, seeded input
//! mutations, and a second BVH reader ([`bvh`]).
//!
//! Where the data is:
//!
//! One setting: the environment variable `NEFT_H36M` names the folder holding
//! `S1/ … S11/` (CI points it at `../shared/data/h36m`). The skeleton sheet and the
//! authors' anchor CSV are looked up beside it (`../h36m_skeleton.json`,
//! `../annotations/human3.6_retimed_interpolation_NeFT_net.csv`). Without the
//! setting, tests that need the data are skipped with a message — except under
//! `CI=true`, where missing data is a failure.

use std::path::PathBuf;

pub mod bvh;

/// The environment variable naming the Human3.6M folder.
pub const DATA_ENV: &str = "NEFT_H36M";

fn require(what: &str) -> Option<PathBuf> {
    let ci = std::env::var("CI")
        .map(|v| v == "true" || v == "1")
        .unwrap_or(false);
    if ci {
        panic!("CI=true but {what} is not available: set {DATA_ENV} to the Human3.6M folder (e.g. ../shared/data/h36m)");
    }
    eprintln!("skipping: {what} not available (set {DATA_ENV} to the Human3.6M folder)");
    None
}

/// The Human3.6M folder, if configured and present.
pub fn h36m_dir() -> Option<PathBuf> {
    match std::env::var_os(DATA_ENV) {
        Some(p) => {
            let p = PathBuf::from(p);
            if p.join("S5").join("walking_1.txt").is_file() {
                Some(p)
            } else {
                require(&format!("{} (no S5/walking_1.txt inside)", p.display()))
            }
        }
        None => require("the Human3.6M data"),
    }
}

/// The skeleton fact sheet beside the data folder.
pub fn skeleton_json() -> Option<PathBuf> {
    let p = h36m_dir()?.join("..").join("h36m_skeleton.json");
    if p.is_file() {
        Some(p)
    } else {
        require(&p.display().to_string())
    }
}

/// The authors' anchor CSV beside the data folder.
pub fn anchors_csv() -> Option<PathBuf> {
    let p = h36m_dir()?
        .join("..")
        .join("annotations")
        .join("human3.6_retimed_interpolation_NeFT_net.csv");
    if p.is_file() {
        Some(p)
    } else {
        require(&p.display().to_string())
    }
}

/// Numbers that break readers which take them as given.
const HOSTILE_NUMBERS: &[&str] = &[
    "1e308",
    "-1e308",
    "2e154",
    "1e300",
    "1e17",
    "1e20",
    "1e30",
    "NaN",
    "nan",
    "inf",
    "-inf",
    "1e999",
    "18446744073709551615",
    "99999999999999999999999",
    "-1",
    "0",
    "-0",
    "1e-320",
    "",
    "0x10",
];

/// `count` seeded mutations of `base` for readers' robustness tests: bytes flipped,
/// inserted or deleted, the text truncated, lines duplicated or dropped, and
/// numbers replaced by huge, tiny, negative or non-finite ones.
pub fn mutations(base: &[u8], count: usize, seed: u64) -> Vec<Vec<u8>> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(count);
    for _ in 0..count {
        let mut m = base.to_vec();
        for _ in 0..rng.gen_range(1..=3) {
            let len = m.len();
            match rng.gen_range(0..7) {
                0 if len > 0 => {
                    let i = rng.gen_range(0..len);
                    m[i] ^= 1 << rng.gen_range(0..8);
                }
                1 => {
                    let i = rng.gen_range(0..=len);
                    let b = *[
                        b',', b'\n', b'.', b'-', b'e', b'9', b'"', b'[', b'=', b' ', 0xff,
                    ]
                    .get(rng.gen_range(0..11))
                    .unwrap();
                    m.insert(i, b);
                }
                2 if len > 0 => {
                    let i = rng.gen_range(0..len);
                    let n = rng.gen_range(1..=8.min(len - i));
                    m.drain(i..i + n);
                }
                3 => m.truncate(rng.gen_range(0..=len)),
                4 => {
                    // A line dropped or doubled.
                    let lines: Vec<&[u8]> = m.split(|&b| b == b'\n').collect();
                    if lines.len() > 1 {
                        let k = rng.gen_range(0..lines.len());
                        let mut v: Vec<&[u8]> = lines.clone();
                        if rng.gen_bool(0.5) {
                            v.remove(k);
                        } else {
                            v.insert(k, lines[k]);
                        }
                        m = v.join(&b'\n');
                    }
                }
                _ => {
                    // A number replaced by a hostile one.
                    let starts: Vec<usize> = (0..len)
                        .filter(|&i| m[i].is_ascii_digit() && (i == 0 || !is_number_byte(m[i - 1])))
                        .collect();
                    if starts.is_empty() {
                        continue;
                    }
                    let s = starts[rng.gen_range(0..starts.len())];
                    let mut e = s;
                    while e < len && is_number_byte(m[e]) {
                        e += 1;
                    }
                    let rep = HOSTILE_NUMBERS[rng.gen_range(0..HOSTILE_NUMBERS.len())];
                    m.splice(s..e, rep.bytes());
                }
            }
        }
        out.push(m);
    }
    out
}

fn is_number_byte(b: u8) -> bool {
    b.is_ascii_digit() || matches!(b, b'.' | b'e' | b'E' | b'+' | b'-')
}

/// What a reader made of seeded mutations of one input: how many it accepted and
/// how many it refused.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Tally {
    pub accepted: usize,
    pub rejected: usize,
}

impl Tally {
    /// Fails unless more than `accepted` were accepted and more than `rejected`
    /// refused: the mutations must reach both sides of the reader for the test to
    /// say anything about either.
    pub fn assert_more_than(self, accepted: usize, rejected: usize) {
        assert!(
            self.accepted > accepted && self.rejected > rejected,
            "{} accepted, {} rejected (wanted more than {accepted} and {rejected})",
            self.accepted,
            self.rejected
        );
    }
}

impl std::ops::Add for Tally {
    type Output = Tally;
    fn add(self, o: Tally) -> Tally {
        Tally {
            accepted: self.accepted + o.accepted,
            rejected: self.rejected + o.rejected,
        }
    }
}

/// Runs `check` on `count` seeded [`mutations`] of `base`, with each case's number,
/// and counts the cases it accepted (`true`) and refused (`false`). A panic in
/// `check`, the reader's or one of its assertions, fails the test with the case's
/// number, seed and input, so the failure can be reproduced.
pub fn tally_mutations(
    base: &[u8],
    count: usize,
    seed: u64,
    mut check: impl FnMut(usize, &[u8]) -> bool,
) -> Tally {
    let mut tally = Tally::default();
    for (k, m) in mutations(base, count, seed).into_iter().enumerate() {
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| check(k, &m))) {
            Ok(true) => tally.accepted += 1,
            Ok(false) => tally.rejected += 1,
            Err(_) => panic!(
                "case {k} of seed {seed} panicked on {:?}",
                String::from_utf8_lossy(&m)
            ),
        }
    }
    tally
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tally_counts_both_sides_and_names_a_panicking_case() {
        let base = b"1,2,3\n4,5,6\n";
        let t = tally_mutations(base, 200, 5, |_, m| m == base);
        assert_eq!(t.accepted + t.rejected, 200);
        // Every mutation changes at least one byte or line, or truncates; a few may
        // come back unchanged (a flip undone, a number replaced by itself).
        assert!(t.rejected > 150, "{t:?}");
        let r = std::panic::catch_unwind(|| {
            tally_mutations(base, 50, 5, |k, _| {
                assert!(k != 7);
                true
            })
        });
        let msg = r.unwrap_err();
        let msg = msg.downcast_ref::<String>().unwrap();
        assert!(msg.starts_with("case 7 of seed 5 panicked on "), "{msg}");
        let both = t + Tally {
            accepted: 1,
            rejected: 2,
        };
        assert_eq!(
            (both.accepted, both.rejected),
            (t.accepted + 1, t.rejected + 2)
        );
    }
}
