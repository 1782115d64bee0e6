//! The fast path's CPU kernels.
//!
//! - Matrix products: [`matrix`] (f32, gemm's kernels), [`amx`] (f32 split into
//!   bf16 parts on the AMX tile unit), [`bf16`] (bf16 operands on the tile unit
//!   or AVX512-BF16, its operands packed by [`pack`]), and [`unit`], which
//!   picks among them at run time; [`convert`] rounds and splits f32 into bf16
//!   for both.
//! - [`ops`]: batch norm, tanh and dropout fused per row, and im2col.
//! - [`gcn`]: the residual graph network as one op: its evaluation engine and
//!   its training forward and backward.
//!
//! Dependencies point one way: `unit`, `convert`, `matrix`, `ops` use no other
//! kernel; `amx` uses `convert`; `pack` uses `convert` and `matrix`; `bf16`
//! uses `amx`, `pack`, `matrix` and `unit`; `gcn` uses them all.

/// 2 = AVX-512 (F, DQ, BW and VL: every feature the wide versions are compiled
/// with, since a virtual CPU may offer F without the others), 1 = AVX2+FMA,
/// 0 = baseline (detected once).
#[cfg(target_arch = "x86_64")]
#[inline]
pub(crate) fn simd_level() -> u8 {
    static LEVEL: std::sync::OnceLock<u8> = std::sync::OnceLock::new();
    *LEVEL.get_or_init(|| {
        if is_x86_feature_detected!("avx512f")
            && is_x86_feature_detected!("avx512dq")
            && is_x86_feature_detected!("avx512bw")
            && is_x86_feature_detected!("avx512vl")
            && is_x86_feature_detected!("avx2")
            && is_x86_feature_detected!("fma")
        {
            2
        } else if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            1
        } else {
            0
        }
    })
}

/// Compile a kernel three times (baseline, AVX2, AVX-512) and pick at run time,
/// so the binary runs everywhere but uses the wide units where they exist.
macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512dq,avx512bw,avx512vl,avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn v4($($arg: $ty),*) { body($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn v3($($arg: $ty),*) { body($($arg),*) }
                match $crate::kernels::simd_level() {
                    // SAFETY: the CPU has the enabled features (detected above).
                    2 => return unsafe { v4($($arg),*) },
                    1 => return unsafe { v3($($arg),*) },
                    _ => {}
                }
            }
            body($($arg),*)
        }
    };
}

pub(crate) mod amx;
pub(crate) mod bf16;
pub(crate) mod convert;
pub(crate) mod gcn;
pub(crate) mod matrix;
pub(crate) mod ops;
pub(crate) mod pack;
pub(crate) mod peak;
pub(crate) mod unit;
