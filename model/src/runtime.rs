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

/// The process's one allocator setting: freed memory stays with the process
/// for reuse. A training step frees and allocates the same tens of megabytes
/// every time; with glibc's defaults, blocks above its mmap threshold go back to
/// the kernel on free, worker threads' arenas are unmapped when empty and the top
/// of the heap is trimmed, so each step faulted its pages in again (about a
/// tenth of a step in a profile on an Intel Xeon with AMX).
/// glibc only; elsewhere a no-op.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator tuning parameters.
    unsafe {
        // One arena: the trim threshold does not stop empty thread arenas from
        // being unmapped.
        libc::mallopt(libc::M_ARENA_MAX, 1);
        // 32 MiB is glibc's largest mmap threshold; setting it also stops the
        // threshold from moving.
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}
