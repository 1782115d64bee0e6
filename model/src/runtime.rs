//! How the fast path runs on this machine: the threads of candle's kernels, the
//! allocator, and the units its matrix products run on.

use crate::config::Precision;
pub use crate::kernels::peak::{measure as fma_peak, FmaPeak};
pub use crate::kernels::unit::{Unit, UNIT_VAR};

/// Whether f32 products can run on the AMX tile unit here (the CPU has it, the
/// kernel granted this process its use, and `NEFT_AMX` is not 0).
pub fn amx_available() -> bool {
    crate::kernels::unit::amx_available()
}

/// The unit that products of `precision` run on here.
pub fn product_unit(precision: Precision) -> Unit {
    crate::kernels::unit::unit_for(precision)
}

/// The settings training, evaluation and benchmarks run under: one thread per
/// worker for candle's matmul and elementwise pools unless `RAYON_NUM_THREADS`
/// says otherwise (the pools fight on two cores), and [`tune_allocator`].
/// Call before any other thread starts.
pub fn configure_threads() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    tune_allocator();
}

/// Keep freed activation buffers (up to 32 MiB each) in the heap instead of
/// unmapping them: otherwise every training step pays for fresh zeroed pages
/// (~12 % of a step in a profile). glibc only; elsewhere a no-op.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        extern "C" {
            fn mallopt(param: i32, value: i32) -> i32;
        }
        const M_TRIM_THRESHOLD: i32 = -1;
        const M_MMAP_THRESHOLD: i32 = -3;
        const M_ARENA_MAX: i32 = -8;
        // SAFETY: mallopt only changes allocator tuning parameters.
        unsafe {
            // One arena: worker threads' arenas are separate mmap'd heaps that
            // are unmapped when empty, which the trim threshold does not prevent.
            mallopt(M_ARENA_MAX, 1);
            mallopt(M_MMAP_THRESHOLD, 32 << 20);
            mallopt(M_TRIM_THRESHOLD, 1 << 30);
        }
    }
}
