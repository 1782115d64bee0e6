//! Which units the matrix products run on, chosen at run time: the AMX tile
//! unit, AVX512-BF16, or f32 on the vector units.

use crate::config::Precision;
use std::sync::OnceLock;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Unit {
    /// No bf16 unit: products in f32 on the vector units.
    F32,
    /// AVX512-BF16 (`vdpbf16ps`: 16 lanes of 2-term bf16 dot products).
    Avx512Bf16,
    /// The AMX tile unit (`tdpbf16ps`).
    Amx,
}

/// The environment variable that forces a lower unit (for tests and
/// comparisons): `amx`, `avx512bf16` or `f32`.
pub const UNIT_VAR: &str = "NEFT_BF16_UNIT";

impl Unit {
    pub fn name(self) -> &'static str {
        match self {
            Unit::F32 => "f32",
            Unit::Avx512Bf16 => "avx512bf16",
            Unit::Amx => "amx",
        }
    }

    /// Parse a [`UNIT_VAR`] value.
    pub fn parse(s: &str) -> anyhow::Result<Unit> {
        match s {
            "amx" => Ok(Unit::Amx),
            "avx512bf16" => Ok(Unit::Avx512Bf16),
            "f32" => Ok(Unit::F32),
            _ => anyhow::bail!("{UNIT_VAR}=`{s}`: expected amx, avx512bf16 or f32"),
        }
    }

    /// Whether this CPU (and, for AMX, the kernel and `NEFT_AMX`) allows the unit.
    pub fn usable(self) -> bool {
        match self {
            Unit::F32 => true,
            Unit::Avx512Bf16 => avx512bf16(),
            // The tile path also converts with AVX512-BF16-era instructions.
            Unit::Amx => amx_available() && avx512bf16(),
        }
    }

    /// The fastest unit here, or the one [`UNIT_VAR`] asks for when that is
    /// lower (a higher one than the CPU has falls back to the best it has; `neft`
    /// rejects that up front).
    pub fn selected() -> Unit {
        static UNIT: OnceLock<Unit> = OnceLock::new();
        *UNIT.get_or_init(|| {
            let best = [Unit::Amx, Unit::Avx512Bf16, Unit::F32]
                .into_iter()
                .find(|u| u.usable())
                .unwrap_or(Unit::F32);
            match std::env::var(UNIT_VAR)
                .ok()
                .and_then(|v| Unit::parse(&v).ok())
            {
                Some(u) => u.min(best),
                None => best,
            }
        })
    }
}

/// The unit products of `precision` run on here.
pub(crate) fn unit_for(precision: Precision) -> Unit {
    match precision {
        Precision::F32 => Unit::F32,
        Precision::Bf16 => Unit::selected(),
    }
}

#[cfg(target_arch = "x86_64")]
fn avx512bf16() -> bool {
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| {
        is_x86_feature_detected!("avx512f")
            && is_x86_feature_detected!("avx512bw")
            && is_x86_feature_detected!("avx512bf16")
    })
}

#[cfg(not(target_arch = "x86_64"))]
fn avx512bf16() -> bool {
    false
}

/// Whether AMX products can run here: the CPU has AMX-TILE and AMX-BF16, the
/// kernel enables tile state, and granted this process its use. Setting
/// `NEFT_AMX=0` turns them off (for comparisons and for the vector-unit path);
/// `neft` accepts only 0 or 1 there.
pub(crate) fn amx_available() -> bool {
    static AVAILABLE: OnceLock<bool> = OnceLock::new();
    *AVAILABLE.get_or_init(|| {
        if std::env::var("NEFT_AMX").is_ok_and(|v| v == "0") {
            return false;
        }
        detect()
    })
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect() -> bool {
    use std::arch::x86_64::__cpuid_count;
    let leaf1 = __cpuid_count(1, 0);
    let leaf7 = __cpuid_count(7, 0);
    let osxsave = leaf1.ecx & (1 << 27) != 0;
    let amx_bf16 = leaf7.edx & (1 << 22) != 0;
    let amx_tile = leaf7.edx & (1 << 24) != 0;
    if !(osxsave && amx_bf16 && amx_tile) {
        return false;
    }
    let xcr0_lo: u32;
    // SAFETY: xgetbv is available when OSXSAVE is set (checked above).
    unsafe {
        std::arch::asm!("xgetbv", in("ecx") 0u32, out("eax") xcr0_lo, out("edx") _,
            options(nomem, nostack, preserves_flags));
    }
    // XTILECFG (bit 17) and XTILEDATA (bit 18) enabled by the kernel.
    if xcr0_lo & (3 << 17) != 3 << 17 {
        return false;
    }
    // Linux hands tile state out per process on request.
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: a plain system call with integer arguments.
    unsafe {
        libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_REQ_XCOMP_PERM,
            XFEATURE_XTILEDATA,
        ) == 0
    }
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect() -> bool {
    false
}
