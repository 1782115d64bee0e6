//! The f32 FMA throughput this CPU reaches right now: a loop of independent
//! fused multiply-adds on the widest vectors it has, on several threads at once.
//! `neft bench model` sets its figures against it, so that "how fast" comes with
//! "how close to what the arithmetic units can do" from the same run.

use std::time::{Duration, Instant};

/// What the probe measured.
#[derive(Clone, Copy, Debug)]
pub struct FmaPeak {
    /// The instructions of the loop: `avx512f` (16 lanes) or `avx2+fma` (8).
    pub isa: &'static str,
    /// GFLOP/s of one thread alone.
    pub one: f64,
    /// GFLOP/s summed over `threads` threads running at once.
    pub all: f64,
    pub threads: usize,
}

/// Independent accumulators: more than FMA latency × FMA units on the cores
/// in use (4–5 cycles × 2), so the loop is bound by throughput, not latency.
const ACC: usize = 12;

/// Measures for about `time` on one thread, then on `threads` at once; `None`
/// where the CPU has no vector FMA (or is not x86_64).
pub fn measure(threads: usize, time: Duration) -> Option<FmaPeak> {
    let (isa, lanes) = isa()?;
    let rate = |n: usize| -> f64 {
        std::thread::scope(|s| {
            let runs: Vec<_> = (0..n.max(1))
                .map(|_| s.spawn(move || one_thread(lanes, time)))
                .collect();
            runs.into_iter().map(|r| r.join().unwrap_or(0.0)).sum()
        })
    };
    let one = rate(1);
    let all = rate(threads);
    Some(FmaPeak {
        isa,
        one,
        all,
        threads: threads.max(1),
    })
}

fn isa() -> Option<(&'static str, usize)> {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return Some(("avx512f", 16));
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            return Some(("avx2+fma", 8));
        }
    }
    None
}

/// GFLOP/s of rounds of the FMA loop run for about `time`.
fn one_thread(lanes: usize, time: Duration) -> f64 {
    const ROUND: u64 = 1 << 20;
    let start = Instant::now();
    let mut rounds = 0u64;
    let mut sink = 0f32;
    while rounds == 0 || start.elapsed() < time {
        sink += fma_loop(lanes, ROUND);
        rounds += 1;
    }
    std::hint::black_box(sink);
    let flop = (rounds * ROUND * ACC as u64 * lanes as u64 * 2) as f64;
    flop / start.elapsed().as_secs_f64() / 1e9
}

/// `iters` × [`ACC`] vector FMAs; returns a value that depends on all of them.
fn fma_loop(lanes: usize, iters: u64) -> f32 {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: `lanes` comes from `isa()`, which detected the instructions.
    unsafe {
        match lanes {
            16 => return fma512(iters),
            8 => return fma256(iters),
            _ => {}
        }
    }
    let _ = iters;
    unreachable!("no vector FMA loop for {lanes} lanes")
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma256(iters: u64) -> f32 {
    use std::arch::x86_64::*;
    let (b, c) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
    let mut acc = [_mm256_set1_ps(1.0); ACC];
    for _ in 0..iters {
        for a in acc.iter_mut() {
            *a = _mm256_fmadd_ps(*a, b, c);
        }
    }
    let mut out = [0f32; 8];
    let sum = acc
        .iter()
        .fold(_mm256_setzero_ps(), |s, a| _mm256_add_ps(s, *a));
    _mm256_storeu_ps(out.as_mut_ptr(), sum);
    out.iter().sum()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma512(iters: u64) -> f32 {
    use std::arch::x86_64::*;
    let (b, c) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
    let mut acc = [_mm512_set1_ps(1.0); ACC];
    for _ in 0..iters {
        for a in acc.iter_mut() {
            *a = _mm512_fmadd_ps(*a, b, c);
        }
    }
    let sum = acc
        .iter()
        .fold(_mm512_setzero_ps(), |s, a| _mm512_add_ps(s, *a));
    _mm512_reduce_add_ps(sum)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The loop computes what it claims (a = a·b + c, ACC times per round), so
    /// the compiler cannot drop it; its rate is positive and finite.
    #[test]
    fn probe_runs_the_fma_it_counts() {
        let Some((isa, lanes)) = isa() else {
            eprintln!("no vector FMA here: nothing to measure");
            return;
        };
        let mut a = 1f32;
        for _ in 0..1000 {
            a = a.mul_add(0.999_999, 1e-7);
        }
        let got = fma_loop(lanes, 1000);
        let want = a * (ACC * lanes) as f32;
        assert!(
            (got - want).abs() <= want * 1e-5,
            "{isa}: {got} against {want}"
        );
        let p = measure(2, Duration::from_millis(20)).unwrap();
        assert!(p.one.is_finite() && p.one > 0.0 && p.all > 0.0, "{p:?}");
        assert_eq!(p.threads, 2);
    }
}
