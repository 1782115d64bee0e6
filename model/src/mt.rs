//! numpy's legacy `RandomState`: MT19937 seeded by `init_genrand`, and the legacy
//! bounded `randint(low, high)` (masked rejection sampling on 32-bit outputs when
//! the range fits in 32 bits), reproducing the SRNN test-point draws bit-exactly.

pub(crate) struct RandomState {
    mt: [u32; 624],
    index: usize,
}

impl RandomState {
    pub(crate) fn new(seed: u32) -> RandomState {
        let mut mt = [0u32; 624];
        mt[0] = seed;
        for i in 1..624 {
            mt[i] = 1812433253u32
                .wrapping_mul(mt[i - 1] ^ (mt[i - 1] >> 30))
                .wrapping_add(i as u32);
        }
        RandomState { mt, index: 624 }
    }

    fn twist(&mut self) {
        for i in 0..624 {
            let y = (self.mt[i] & 0x8000_0000) | (self.mt[(i + 1) % 624] & 0x7fff_ffff);
            let mut v = self.mt[(i + 397) % 624] ^ (y >> 1);
            if y & 1 != 0 {
                v ^= 0x9908_b0df;
            }
            self.mt[i] = v;
        }
        self.index = 0;
    }

    /// genrand_int32.
    pub(crate) fn next_u32(&mut self) -> u32 {
        if self.index >= 624 {
            self.twist();
        }
        let mut y = self.mt[self.index];
        self.index += 1;
        y ^= y >> 11;
        y ^= (y << 7) & 0x9d2c_5680;
        y ^= (y << 15) & 0xefc6_0000;
        y ^= y >> 18;
        y
    }

    /// `randint(low, high)`: uniform in low..high (high exclusive), legacy algorithm.
    pub(crate) fn randint(&mut self, low: i64, high: i64) -> i64 {
        assert!(high > low, "randint: low >= high");
        let rng = (high - 1 - low) as u64;
        if rng == 0 {
            return low;
        }
        assert!(
            rng <= u32::MAX as u64,
            "randint: ranges over 2^32 not supported"
        );
        if rng == u32::MAX as u64 {
            return low + self.next_u32() as i64;
        }
        // Smallest all-ones mask covering rng.
        let mut mask = rng as u32;
        mask |= mask >> 1;
        mask |= mask >> 2;
        mask |= mask >> 4;
        mask |= mask >> 8;
        mask |= mask >> 16;
        loop {
            let v = self.next_u32() & mask;
            if v as u64 <= rng {
                return low + v as i64;
            }
        }
    }
}

/// The seed of the SRNN / History Repeats Itself test-point draws.
pub(crate) const PROTOCOL_SEED: u32 = 1234567890;

/// The 256 start frames of one action: a fresh RandomState(1234567890), 128
/// rounds of `randint(16, T1)` then `randint(16, T2)`, T = frames at 25 Hz − 150.
/// Returns (starts in subaction 1, starts in subaction 2).
pub(crate) fn protocol_starts(
    frames1: usize,
    frames2: usize,
) -> anyhow::Result<(Vec<usize>, Vec<usize>)> {
    let t1 = frames1 as i64 - 150;
    let t2 = frames2 as i64 - 150;
    anyhow::ensure!(
        t1 > 16 && t2 > 16,
        "sequences too short for the test protocol: {frames1} and {frames2} frames at 25 Hz (need more than 166)"
    );
    let mut rs = RandomState::new(PROTOCOL_SEED);
    let (mut a, mut b) = (Vec::with_capacity(128), Vec::with_capacity(128));
    for _ in 0..128 {
        a.push(rs.randint(16, t1) as usize);
        b.push(rs.randint(16, t2) as usize);
    }
    Ok((a, b))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mt19937_reference_output() {
        // First outputs of the reference mt19937 with init_genrand(5489).
        let mut r = RandomState::new(5489);
        assert_eq!(r.next_u32(), 3499211612);
        assert_eq!(r.next_u32(), 581869302);
        assert_eq!(r.next_u32(), 3890346734);
    }

    /// The SRNN draws equal numpy's legacy RandomState(1234567890) (fixture made by
    /// tests/fixtures/make_numpy_draws.py).
    #[test]
    fn protocol_draws_match_numpy() {
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/numpy_draws.json"
        ))
        .unwrap();
        let fx: serde_json::Value = serde_json::from_str(&text).unwrap();
        let mut rs = RandomState::new(1234567890);
        for v in fx["raw_u32"].as_array().unwrap() {
            assert_eq!(rs.next_u32() as u64, v.as_u64().unwrap());
        }
        let cases = fx["cases"].as_array().unwrap();
        assert!(cases.len() >= 3);
        for c in cases {
            let (a, b) = protocol_starts(
                c["frames1"].as_u64().unwrap() as usize,
                c["frames2"].as_u64().unwrap() as usize,
            )
            .unwrap();
            let want = |k: &str| -> Vec<usize> {
                c[k].as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_u64().unwrap() as usize)
                    .collect()
            };
            assert_eq!(a, want("starts1"));
            assert_eq!(b, want("starts2"));
        }
        assert!(protocol_starts(160, 500).is_err());
    }
}
