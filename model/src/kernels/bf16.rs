//! Mixed precision: matrix products of bf16 operands with f32 accumulation,
//! on the AMX tile unit where there is one, on AVX512-BF16's `vdpbf16ps`
//! where there is not, and in f32 (gemm) where neither exists.
//!
//! Why: training time here is mostly the graph network's matrix products, and
//! both bf16 units multiply far faster than f32 FMAs. What stays f32 is what
//! PyTorch's CPU autocast keeps f32: master weights, Adam's moments, batch
//! norm and its statistics, the attention's normalisation, the loss, and every
//! accumulation (products are rounded to bf16 only as operands).
//!
//! A product C (+)= A·B packs A `[m, k]` into bf16 rows and B `[k, n]` into the
//! pair layout of `amx.rs` (a `u32` at `(k / 2, col)` holding rows 2·(k/2) and
//! 2·(k/2)+1) stored as panels of 32 columns, both zero-padded to multiples of
//! 32 (see `pack.rs`), then computes 32 × 32
//! output blocks: interior blocks straight into C, edge blocks through a small
//! scratch block. Operands may be strided views (transposes cost a slower
//! packing loop, see `pack.rs`).

use super::amx::{self, Line, BLOCK};
use super::matrix::{self, RawMat};
use super::pack::{pack_left, pack_right, PackedLeft, PackedRight};
use super::unit::Unit;
use std::cell::RefCell;

/// Packed operands, recycled per thread (fresh ones would be page faults on
/// every product).
#[derive(Default)]
struct Packs {
    left: Vec<Line>,
    right: Vec<Line>,
}

thread_local! {
    static PACKS: RefCell<Packs> = RefCell::default();
}

fn room(v: &mut Vec<Line>, bytes: usize) {
    let lines = bytes.div_ceil(64);
    if v.len() < lines {
        *v = vec![Line([0; 16]); lines];
    }
}

/// dst (m × n, row stride `dst_rs`) = [dst +] a·b with bf16 operands on `unit`
/// (`Unit::F32`: f32 operands, gemm), single-threaded.
///
/// # Safety
/// As `matrix::gemm_raw`.
pub(crate) unsafe fn gemm_raw(
    unit: Unit,
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    a: RawMat,
    b: RawMat,
) {
    assert_eq!(a.cols(), b.rows(), "matmul inner dimensions");
    if a.rows() == 0 || b.cols() == 0 {
        return;
    }
    if unit == Unit::F32 || a.cols() == 0 || !unit.usable() {
        assert!(dst_rs >= b.cols());
        return matrix::gemm_raw(dst, dst_rs, accumulate, a, b);
    }
    gemm_ops_raw(unit, dst, dst_rs, accumulate, Lhs::Mat(a), Rhs::Mat(b))
}

/// A product's left operand: an f32 view (packed by the product) or one
/// packed before.
#[derive(Clone, Copy)]
pub(crate) enum Lhs<'a> {
    Mat(RawMat<'a>),
    Packed(&'a PackedLeft),
}

/// A product's right operand, as [`Lhs`].
#[derive(Clone, Copy)]
pub(crate) enum Rhs<'a> {
    Mat(RawMat<'a>),
    Packed(&'a PackedRight),
}

impl Lhs<'_> {
    fn dims(&self) -> (usize, usize) {
        match self {
            Lhs::Mat(a) => (a.rows(), a.cols()),
            Lhs::Packed(p) => p.dims(),
        }
    }
}

impl Rhs<'_> {
    fn dims(&self) -> (usize, usize) {
        match self {
            Rhs::Mat(b) => (b.rows(), b.cols()),
            Rhs::Packed(p) => p.dims(),
        }
    }
}

/// [`gemm_into`] with operands that may be packed already; `unit` must be a
/// bf16 unit this CPU has (packed operands are bf16).
pub(crate) fn gemm_ops(
    unit: Unit,
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    a: Lhs,
    b: Rhs,
) {
    assert!(
        unit != Unit::F32 && unit.usable(),
        "packed bf16 operands need a bf16 unit"
    );
    let ((m, k), (k2, n)) = (a.dims(), b.dims());
    assert_eq!(k, k2, "matmul inner dimensions");
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        dst_rs >= n && (m - 1) * dst_rs + n <= dst.len(),
        "matmul output out of bounds"
    );
    // SAFETY: views are bounds-checked from live slices, packed operands own
    // their padded sizes; dst is exclusive and checked above.
    unsafe { gemm_ops_raw(unit, dst.as_mut_ptr(), dst_rs, accumulate, a, b) }
}

/// The bf16 product of [`gemm_ops`] on raw memory (m, n > 0).
///
/// # Safety
/// As `matrix::gemm_raw`; `unit` usable and not `Unit::F32`.
unsafe fn gemm_ops_raw(unit: Unit, dst: *mut f32, dst_rs: usize, accumulate: bool, a: Lhs, b: Rhs) {
    let ((m, k), (_, n)) = (a.dims(), b.dims());
    assert!(dst_rs >= n);
    if k == 0 {
        // An empty sum: nothing packed to multiply.
        if !accumulate {
            for r in 0..m {
                std::slice::from_raw_parts_mut(dst.add(r * dst_rs), n).fill(0.0);
            }
        }
        return;
    }
    let (mp, kp, np) = (amx::pad(m), amx::pad(k), amx::pad(n));
    PACKS.with(|packs| {
        let mut packs = packs.borrow_mut();
        let Packs { left, right } = &mut *packs;
        let la = match a {
            Lhs::Mat(a) => {
                room(left, mp * kp * 2);
                let la = left.as_mut_ptr().cast::<u16>();
                pack_left(a, la, mp, kp);
                la.cast_const()
            }
            Lhs::Packed(p) => p.as_ptr(),
        };
        let rb = match b {
            Rhs::Mat(b) => {
                room(right, kp / 2 * np * 4);
                let rb = right.as_mut_ptr().cast::<u32>();
                pack_right(b, rb, kp, np);
                rb.cast_const()
            }
            Rhs::Packed(p) => p.as_ptr(),
        };
        let packed = Packed {
            a: la,
            b: rb,
            kp,
            panel: kp / 2 * BLOCK,
        };
        run_blocks(unit, dst, dst_rs, accumulate, m, n, &packed);
    });
}

/// Every 32 × 32 output block of a packed product: interior blocks straight
/// into dst, edge blocks through scratch.
///
/// # Safety
/// As `matrix::gemm_raw` for the m × n destination; `p` covers pad(m) rows
/// and pad(n) columns.
unsafe fn run_blocks(
    unit: Unit,
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    m: usize,
    n: usize,
    packed: &Packed,
) {
    let (mp, np) = (amx::pad(m), amx::pad(n));
    let mut edge = [0f32; BLOCK * BLOCK];
    #[cfg(target_arch = "x86_64")]
    if unit == Unit::Amx {
        super::amx::load_tile_config();
    }
    for bj in 0..np / BLOCK {
        let c0 = bj * BLOCK;
        let cw = (n - c0).min(BLOCK);
        for bi in 0..mp / BLOCK {
            let r0 = bi * BLOCK;
            let rh = (m - r0).min(BLOCK);
            if rh == BLOCK && cw == BLOCK {
                block(
                    unit,
                    packed,
                    bi,
                    bj,
                    dst.add(r0 * dst_rs + c0),
                    dst_rs,
                    accumulate,
                );
            } else {
                // An edge block: through scratch, only its valid part
                // copied (the kernel writes all of the scratch block; what
                // lies outside the valid part never reaches dst).
                if accumulate {
                    for r in 0..rh {
                        let s = dst.add((r0 + r) * dst_rs + c0);
                        edge[r * BLOCK..r * BLOCK + cw]
                            .copy_from_slice(std::slice::from_raw_parts(s, cw));
                    }
                }
                block(unit, packed, bi, bj, edge.as_mut_ptr(), BLOCK, accumulate);
                for r in 0..rh {
                    let d = dst.add((r0 + r) * dst_rs + c0);
                    std::slice::from_raw_parts_mut(d, cw)
                        .copy_from_slice(&edge[r * BLOCK..r * BLOCK + cw]);
                }
            }
        }
    }
    #[cfg(target_arch = "x86_64")]
    if unit == Unit::Amx {
        std::arch::asm!("tilerelease", options(nomem, nostack));
    }
}

/// Safe form of [`gemm_raw`] for a whole destination slice.
pub(crate) fn gemm_into(
    unit: Unit,
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    a: RawMat,
    b: RawMat,
) {
    if a.rows() > 0 && b.cols() > 0 {
        assert!(
            (a.rows() - 1) * dst_rs + b.cols() <= dst.len(),
            "matmul output out of bounds"
        );
    }
    // SAFETY: views are bounds-checked from live slices (`RawMat::of`); dst is exclusive.
    unsafe { gemm_raw(unit, dst.as_mut_ptr(), dst_rs, accumulate, a, b) }
}

/// Packed operands of one product: A rows of `kp` bf16; B panels of `kp / 2`
/// pair rows × 32 u32, `panel` u32 apart.
struct Packed {
    a: *const u16,
    b: *const u32,
    kp: usize,
    panel: usize,
}

/// One 32 × 32 output block (bi, bj): c (+)= A rows · B columns over all of k.
///
/// # Safety
/// `c` writable over 32 rows of stride `c_rs`; for AMX, [`tile_config`] loaded.
#[inline]
unsafe fn block(
    unit: Unit,
    p: &Packed,
    bi: usize,
    bj: usize,
    c: *mut f32,
    c_rs: usize,
    load: bool,
) {
    #[cfg(target_arch = "x86_64")]
    match unit {
        Unit::Amx => tile_block(p, bi, bj, c, c_rs, load),
        _ => {
            for r in (0..BLOCK).step_by(MR) {
                vector_block(p, bi * BLOCK + r, bj, c.add(r * c_rs), c_rs, load);
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (unit, p, bi, bj, c, c_rs, load);
        unreachable!("bf16 units exist only on x86_64")
    }
}

/// Rows per vector micro-kernel (8 rows × 32 columns: 16 accumulators).
const MR: usize = 8;

/// Rows r0..r0 + 8, columns of block bj: c (+)= A·B with `vdpbf16ps`.
///
/// # Safety
/// As [`block`]; the CPU has AVX512-BF16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn vector_block(p: &Packed, r0: usize, bj: usize, c: *mut f32, c_rs: usize, load: bool) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm512_setzero_ps(); 2]; MR];
    if load {
        for (r, a) in acc.iter_mut().enumerate() {
            a[0] = _mm512_loadu_ps(c.add(r * c_rs));
            a[1] = _mm512_loadu_ps(c.add(r * c_rs + 16));
        }
    }
    let a = p.a.add(r0 * p.kp);
    let b = p.b.add(bj * p.panel);
    for q in 0..p.kp / 2 {
        let bq = b.add(q * BLOCK);
        let b0: __m512bh = std::mem::transmute(_mm512_loadu_si512(bq.cast()));
        let b1: __m512bh = std::mem::transmute(_mm512_loadu_si512(bq.add(16).cast()));
        for (r, acc) in acc.iter_mut().enumerate() {
            let pair = a.add(r * p.kp + 2 * q).cast::<i32>().read_unaligned();
            let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair));
            acc[0] = _mm512_dpbf16_ps(acc[0], av, b0);
            acc[1] = _mm512_dpbf16_ps(acc[1], av, b1);
        }
    }
    for (r, a) in acc.iter().enumerate() {
        _mm512_storeu_ps(c.add(r * c_rs), a[0]);
        _mm512_storeu_ps(c.add(r * c_rs + 16), a[1]);
    }
}

/// Block (bi, bj) on the tile unit: 2 × 2 accumulator tiles (tmm0..3), A's two
/// row tiles in tmm4/5, B's two column tiles in tmm6/7.
///
/// # Safety
/// As [`block`].
#[cfg(target_arch = "x86_64")]
unsafe fn tile_block(p: &Packed, bi: usize, bj: usize, c: *mut f32, c_rs: usize, load: bool) {
    use std::arch::asm;
    let sc = c_rs * 4;
    let c1 = c.add(16 * c_rs);
    if load {
        asm!(
            "tileloadd tmm0, [{c0} + {sc}*1]",
            "tileloadd tmm1, [{c0} + {sc}*1 + 64]",
            "tileloadd tmm2, [{c1} + {sc}*1]",
            "tileloadd tmm3, [{c1} + {sc}*1 + 64]",
            c0 = in(reg) c,
            c1 = in(reg) c1,
            sc = in(reg) sc,
            options(nostack, readonly)
        );
    } else {
        asm!(
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            options(nomem, nostack)
        );
    }
    let sa = p.kp * 2; // bytes per A row
    let sb = BLOCK * 4; // bytes per B pair row within a panel
    let a0 = p.a.add(bi * BLOCK * p.kp);
    let a1 = a0.add(16 * p.kp);
    for kt in 0..p.kp / BLOCK {
        let b = p.b.add(bj * p.panel + kt * (BLOCK / 2) * BLOCK);
        asm!(
            "tileloadd tmm4, [{a0} + {sa}*1]",
            "tileloadd tmm6, [{b} + {sb}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tileloadd tmm7, [{b} + {sb}*1 + 64]",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tileloadd tmm5, [{a1} + {sa}*1]",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            a0 = in(reg) a0.add(kt * BLOCK),
            a1 = in(reg) a1.add(kt * BLOCK),
            b = in(reg) b,
            sa = in(reg) sa,
            sb = in(reg) sb,
            options(nostack, readonly)
        );
    }
    asm!(
        "tilestored [{c0} + {sc}*1], tmm0",
        "tilestored [{c0} + {sc}*1 + 64], tmm1",
        "tilestored [{c1} + {sc}*1], tmm2",
        "tilestored [{c1} + {sc}*1 + 64], tmm3",
        c0 = in(reg) c,
        c1 = in(reg) c1,
        sc = in(reg) sc,
        options(nostack)
    );
}

/// x [m, k] · w [k, n] with bf16 operands on `unit` as a candle op with its
/// backward (dx = g·wᵀ, dw = xᵀ·g, both on the same unit): the key/query
/// convolutions' products in training.
pub(crate) struct Matmul {
    pub(crate) unit: Unit,
}

fn contiguous<'a>(
    s: &'a candle_core::CpuStorage,
    l: &candle_core::Layout,
) -> candle_core::Result<&'a [f32]> {
    let v = match s {
        candle_core::CpuStorage::F32(v) => v,
        _ => candle_core::bail!("bf16 matmul: expected f32"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("bf16 matmul: expected a contiguous input"),
    }
}

/// `f` on a tensor's f32 values in row-major order: read in place when it is
/// a contiguous CPU tensor (the common case here), else from a copy.
fn with_values<R>(t: &candle_core::Tensor, f: impl FnOnce(&[f32]) -> R) -> candle_core::Result<R> {
    {
        let (storage, layout) = t.storage_and_layout();
        if let candle_core::Storage::Cpu(cpu) = &*storage {
            if let Ok(v) = contiguous(cpu, layout) {
                return Ok(f(v));
            }
        }
    }
    let v = t.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
    Ok(f(&v))
}

impl candle_core::CustomOp2 for Matmul {
    fn name(&self) -> &'static str {
        "bf16-matmul"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let (m, k) = l1.shape().dims2()?;
        let (k2, n) = l2.shape().dims2()?;
        if k != k2 {
            candle_core::bail!("bf16 matmul: [{m}, {k}] · [{k2}, {n}]");
        }
        let (x, w) = (contiguous(s1, l1)?, contiguous(s2, l2)?);
        let mut out = vec![0f32; m * n];
        gemm_into(
            self.unit,
            &mut out,
            n,
            false,
            RawMat::of(x, 0, m, k, k),
            RawMat::of(w, 0, k, n, n),
        );
        Ok((candle_core::CpuStorage::F32(out), (m, n).into()))
    }

    fn bwd(
        &self,
        x: &candle_core::Tensor,
        w: &candle_core::Tensor,
        _res: &candle_core::Tensor,
        grad: &candle_core::Tensor,
    ) -> candle_core::Result<(Option<candle_core::Tensor>, Option<candle_core::Tensor>)> {
        let (m, k) = x.dims2()?;
        let n = w.dim(1)?;
        let mut gx = vec![0f32; m * k];
        let mut gw = vec![0f32; k * n];
        with_values(x, |xv| {
            with_values(w, |wv| {
                with_values(grad, |g| {
                    gemm_into(
                        self.unit,
                        &mut gx,
                        k,
                        false,
                        RawMat::of(g, 0, m, n, n),
                        RawMat::of(wv, 0, k, n, n).t(),
                    );
                    gemm_into(
                        self.unit,
                        &mut gw,
                        n,
                        false,
                        RawMat::of(xv, 0, m, k, k).t(),
                        RawMat::of(g, 0, m, n, n),
                    );
                })
            })
        })???; // one `?` per nested `with_values`
        Ok((
            Some(candle_core::Tensor::from_vec(gx, (m, k), x.device())?),
            Some(candle_core::Tensor::from_vec(gw, (k, n), w.device())?),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::convert::round;

    fn lcg(seed: &mut u64) -> f32 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    const UNITS: [Unit; 3] = [Unit::Amx, Unit::Avx512Bf16, Unit::F32];

    /// Odd shapes (every padding case, k = 1, transposed views, accumulation)
    /// against an f64 product, on every unit this CPU has. bf16 operands keep 8
    /// significant bits: a product's error is up to ~2⁻⁸ of Σ|a·b|, f32's ~2⁻²³.
    #[test]
    fn products_match_f64_on_every_unit() {
        let shapes = [
            (1, 1, 1),
            (37, 70, 45),
            (5, 1, 3),
            (66, 66, 33),
            (33, 17, 64),
            (64, 64, 64),
            (3, 200, 1),
            (100, 31, 97),
        ];
        let mut ran = Vec::new();
        for unit in UNITS {
            if !unit.usable() {
                eprintln!("{}: not on this CPU, not exercised", unit.name());
                continue;
            }
            ran.push(unit);
            for &(m, k, n) in &shapes {
                for (ta, tb, acc) in [
                    (false, false, false),
                    (true, true, true),
                    (true, false, false),
                    (false, true, true),
                ] {
                    let mut s = (m * 1000 + k * 10 + n) as u64 + ta as u64;
                    let a: Vec<f32> = (0..m * k).map(|_| lcg(&mut s)).collect();
                    let b: Vec<f32> = (0..k * n).map(|_| lcg(&mut s)).collect();
                    // ta: a stored as [k, m] and viewed transposed (likewise b).
                    let at = |i: usize, t: usize| if ta { a[t * m + i] } else { a[i * k + t] };
                    let bt = |t: usize, j: usize| if tb { b[j * k + t] } else { b[t * n + j] };
                    let av = if ta {
                        RawMat::of(&a, 0, k, m, m).t()
                    } else {
                        RawMat::of(&a, 0, m, k, k)
                    };
                    let bv = if tb {
                        RawMat::of(&b, 0, n, k, k).t()
                    } else {
                        RawMat::of(&b, 0, k, n, n)
                    };
                    // A destination wider than n: the extra column must stay untouched.
                    let rs = n + 1;
                    let init: Vec<f32> = (0..m * rs).map(|_| lcg(&mut s)).collect();
                    let mut c = init.clone();
                    gemm_into(unit, &mut c, rs, acc, av, bv);
                    let mut worst = 0f64;
                    for i in 0..m {
                        for j in 0..n {
                            let (mut exact, mut size) = (0f64, 0f64);
                            for t in 0..k {
                                let p = at(i, t) as f64 * bt(t, j) as f64;
                                exact += p;
                                size += p.abs();
                            }
                            if acc {
                                exact += init[i * rs + j] as f64;
                                size += (init[i * rs + j] as f64).abs();
                            }
                            worst = worst.max((c[i * rs + j] as f64 - exact).abs() / size);
                        }
                        assert_eq!(c[i * rs + n], init[i * rs + n], "column beyond n written");
                    }
                    let bound = if unit == Unit::F32 { 1e-6 } else { 8e-3 };
                    assert!(
                        worst < bound,
                        "{} {m}×{k}×{n} ta {ta} tb {tb} acc {acc}: error {worst:.2e} of Σ|ab|",
                        unit.name()
                    );
                }
            }
        }
        // Every unit the CPU itself reports was exercised (detection must not
        // leave one out); the vector-unit instructions are read straight from
        // CPUID here, apart from the detection under test.
        #[cfg(target_arch = "x86_64")]
        {
            // (Safe in newer Rust; unsafe before it.)
            #[allow(unused_unsafe)]
            // SAFETY: CPUID exists on every x86_64 CPU.
            let (leaf7, leaf7_1) = unsafe {
                (
                    std::arch::x86_64::__cpuid_count(7, 0),
                    std::arch::x86_64::__cpuid_count(7, 1),
                )
            };
            let (f, bw) = (leaf7.ebx >> 16 & 1 == 1, leaf7.ebx >> 30 & 1 == 1);
            let bf16 = leaf7_1.eax >> 5 & 1 == 1;
            // The OS must also save the 512-bit state (XCR0 bits 5–7), which
            // is_x86_feature_detected checks; a CPU that has it but an OS that
            // does not is not expected to run it.
            let os_saves = std::arch::is_x86_feature_detected!("avx512f");
            if f && bw && bf16 && os_saves {
                assert!(
                    ran.contains(&Unit::Avx512Bf16),
                    "AVX512-BF16 not exercised: {ran:?}"
                );
            }
        }
    }

    /// bf16 products are exact on bf16-representable operands whose products
    /// sum exactly in f32: the units agree bit for bit there, and with the f32 path.
    #[test]
    fn units_agree_exactly_on_representable_values() {
        let (m, k, n) = (45, 38, 70);
        let mut s = 11;
        // Small integers times powers of two: exact in bf16 and in f32 sums.
        let mut v = |len: usize| -> Vec<f32> {
            (0..len)
                .map(|_| ((lcg(&mut s) * 8.0).round()) * 0.25)
                .collect()
        };
        let (a, b) = (v(m * k), v(k * n));
        let run = |unit: Unit| {
            let mut c = vec![0f32; m * n];
            gemm_into(
                unit,
                &mut c,
                n,
                false,
                RawMat::of(&a, 0, m, k, k),
                RawMat::of(&b, 0, k, n, n),
            );
            c
        };
        let reference = run(Unit::F32);
        for unit in [Unit::Amx, Unit::Avx512Bf16] {
            if unit.usable() {
                assert_eq!(run(unit), reference, "{}", unit.name());
            }
        }
    }

    /// Operands packed before the product (once, by `pack_both`, or written
    /// row by row by a producer) give the bits of operands packed inside it.
    #[test]
    fn packed_operands_give_the_same_products() {
        use crate::kernels::amx::AlignedF32;
        use crate::kernels::pack::pack_both;
        for unit in [Unit::Amx, Unit::Avx512Bf16] {
            if !unit.usable() {
                eprintln!("{}: not on this CPU, not exercised", unit.name());
                continue;
            }
            for &(m, k, n) in &[
                (1, 1, 1),
                (37, 70, 45),
                (66, 33, 96),
                (5, 1, 3),
                (64, 64, 64),
            ] {
                let mut s = (m * 7 + k * 3 + n) as u64;
                let a: Vec<f32> = (0..m * k).map(|_| lcg(&mut s)).collect();
                let b: Vec<f32> = (0..k * n).map(|_| lcg(&mut s)).collect();
                let (av, bv) = (RawMat::of(&a, 0, m, k, k), RawMat::of(&b, 0, k, n, n));
                let mut want = vec![0f32; m * n];
                gemm_into(unit, &mut want, n, false, av, bv);
                // Buffers of arbitrary contents, as the pool hands them out.
                let dirty = |len: usize| {
                    let mut v = AlignedF32::zeros(len);
                    v.iter_mut().for_each(|x| *x = f32::from_bits(0x7f7f_7f7f));
                    v
                };
                let pl = PackedLeft::pack(av, dirty(PackedLeft::words(m, k)));
                let pr = PackedRight::pack(bv, dirty(PackedRight::words(k, n)));
                let run = |a: Lhs, b: Rhs| {
                    let mut c = vec![f32::NAN; m * n];
                    gemm_ops(unit, &mut c, n, false, a, b);
                    c
                };
                assert_eq!(
                    run(Lhs::Packed(&pl), Rhs::Mat(bv)),
                    want,
                    "{m}×{k}×{n} left"
                );
                assert_eq!(
                    run(Lhs::Mat(av), Rhs::Packed(&pr)),
                    want,
                    "{m}×{k}×{n} right"
                );
                assert_eq!(run(Lhs::Packed(&pl), Rhs::Packed(&pr)), want, "{m}×{k}×{n}");
                // One pass packing both ways: the same bits as each packing.
                let words = (PackedLeft::words(m, k), PackedRight::words(m, k));
                let (bl, br) = pack_both(av, dirty(words.0), dirty(words.1));
                let pr_a = PackedRight::pack(av, dirty(words.1));
                let bits = |v: AlignedF32| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(
                    bits(bl.into_buffer()),
                    bits(pl.into_buffer()),
                    "pack_both left"
                );
                assert_eq!(
                    bits(br.into_buffer()),
                    bits(pr_a.into_buffer()),
                    "pack_both right"
                );
                // A producer writing rows, then the padding.
                let mut w = PackedRight::room(k, n, dirty(PackedRight::words(k, n)));
                let zeros = vec![0f32; n];
                for p in 0..k.div_ceil(2) {
                    let odd = if 2 * p + 1 < k {
                        &b[(2 * p + 1) * n..(2 * p + 2) * n]
                    } else {
                        &zeros[..]
                    };
                    w.write_pair_row(p, &b[2 * p * n..(2 * p + 1) * n], odd);
                }
                w.zero_padding();
                assert_eq!(
                    bits(w.into_buffer()),
                    bits(pr.into_buffer()),
                    "rows written"
                );
            }
        }
    }

    #[test]
    fn rounding_is_nearest_even() {
        assert_eq!(round(1.0), 1f32.to_bits());
        // 1 + 2⁻⁸ is halfway between 1 and 1 + 2⁻⁷: ties to even (1).
        assert_eq!(f32::from_bits(round(1.0 + 2f32.powi(-8))), 1.0);
        assert_eq!(
            f32::from_bits(round(1.0 + 3.0 * 2f32.powi(-8))),
            1.0 + 2f32.powi(-6)
        );
        assert_eq!(f32::from_bits(round(-2.5)), -2.5);
    }

    #[test]
    fn unit_names_parse() {
        for u in UNITS {
            assert_eq!(Unit::parse(u.name()).unwrap(), u);
        }
        assert!(Unit::parse("avx2").is_err());
        assert_eq!(
            "bf16".parse::<crate::config::Precision>().unwrap(),
            crate::config::Precision::Bf16
        );
        assert!("fp16".parse::<crate::config::Precision>().is_err());
    }
}
