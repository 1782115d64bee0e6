//! Matrix products on the AMX tile unit, f32 in and f32 out.
//!
//! Why: the tile unit multiplies bf16 far faster than AVX-512 FMAs multiply
//! f32 (measured here: 2.9 TFLOP/s of bf16 products per core; two 16-lane f32
//! FMA units at 2.6 GHz come to 0.17 TFLOP/s), and batch-1 prediction is
//! nothing but small matrix products. bf16 alone keeps 8 significant bits, too
//! few to keep the predictions, so every f32 operand is split into two bf16
//! parts, x ≈ hi + lo (hi = x rounded to bf16, lo = the rest rounded to bf16:
//! about 16 significant bits), and a product is hi·hi + hi·lo + lo·hi,
//! accumulated in f32 by the tile unit. The dropped lo·lo term and the split's
//! remainder are each about 2⁻¹⁷ of a product: the tests find errors of
//! 1.5–2.3·10⁻⁶ of Σ|a·b|, f32's own order. Measured here, the 3-window stack's
//! batch-1 graph network takes 3.9–4.1 ms on one core this way against
//! 7.7–8.1 ms with gemm's AVX-512 kernels. Tile loads, not the products, bound
//! the speed: a tile row that straddles two cache lines costs two loads, so
//! every operand starts on a cache line (2.0–2.5× faster than unaligned on
//! the products measured with k of 128 or more).
//!
//! Layouts (both zero-padded, so padding adds nothing to a product):
//! - [`Left`] operand `[rows, k]`: bf16 row-major, rows padded to 32, k to 32.
//! - [`Right`] operand `[k, cols]`: the tile unit's pair layout, a `u32` at
//!   `(k / 2, col)` holding `bf16(row 2·(k/2)) | bf16(row 2·(k/2)+1) << 16`;
//!   k padded to 32, cols to 32.
//!
//! A product works on 32 × 32 output blocks (2 × 2 tiles of 16 × 16).

use super::convert;

/// Rows and columns are padded to multiples of this (one 2 × 2 tile block).
pub(crate) const BLOCK: usize = 32;

/// Round up to a multiple of [`BLOCK`].
pub(crate) fn pad(n: usize) -> usize {
    n.div_ceil(BLOCK) * BLOCK
}

/// straddles two lines costs two loads.
#[repr(C, align(64))]
#[derive(Clone, Copy)]
pub(crate) struct Line(pub(crate) [u32; 16]);

/// Zeroed f32 values starting on a cache line. Two threads that write
/// neighbouring column ranges of a row-major buffer must not share a line at
/// the boundary (each write would pull the line away from the other core), so
/// buffers that threads split by columns start on a line.
pub(crate) struct AlignedF32 {
    lines: Vec<Line>,
    len: usize,
}

impl AlignedF32 {
    pub(crate) fn zeros(len: usize) -> AlignedF32 {
        AlignedF32 {
            lines: vec![Line([0; 16]); len.div_ceil(16)],
            len,
        }
    }

    pub(crate) fn as_mut_ptr(&mut self) -> *mut f32 {
        self.lines.as_mut_ptr().cast()
    }

    pub(crate) fn as_slice(&self) -> &[f32] {
        // SAFETY: the lines hold at least len initialised f32s (any bit pattern is valid).
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr().cast(), self.len) }
    }
}

impl std::ops::Deref for AlignedF32 {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        self.as_slice()
    }
}

impl std::ops::DerefMut for AlignedF32 {
    fn deref_mut(&mut self) -> &mut [f32] {
        // SAFETY: as `as_slice`, and the borrow is exclusive.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr().cast(), self.len) }
    }
}

/// Zeroed, cache-line aligned room for `bytes` bytes (a multiple of 64).
fn lines(bytes: usize) -> Vec<Line> {
    debug_assert_eq!(bytes % 64, 0);
    vec![Line([0; 16]); bytes / 64]
}

/// At most this many column segments in a [`Left`] (one per thread).
const MAX_SEGMENTS: usize = 2;

/// A left operand `[rows, k]` as bf16 parts, its columns cut into segments
/// stored one after the other (each row-major): threads that each write one
/// segment then never write into the same memory region, which keeps the
/// cores' prefetchers from pulling each other's lines back and forth.
pub(crate) struct Left {
    shape: Segments,
    hi: Vec<Line>,
    lo: Vec<Line>,
}

/// Padded rows, and the column segments: (first column, width, offset of the
/// segment's first element), all multiples of [`BLOCK`].
#[derive(Clone, Copy)]
struct Segments {
    rows: usize,
    k: usize,
    count: usize,
    seg: [(usize, usize, usize); MAX_SEGMENTS],
}

impl Segments {
    /// The segment holding column c: (first column, width, offset).
    #[inline(always)]
    fn of(&self, c: usize) -> (usize, usize, usize) {
        if self.count > 1 && c >= self.seg[1].0 {
            self.seg[1]
        } else {
            self.seg[0]
        }
    }
}

impl Left {
    /// Zeros, room for `rows × k` before padding, in one segment.
    pub(crate) fn zeros(rows: usize, k: usize) -> Left {
        Left::segmented(rows, k, &[0])
    }

    /// Zeros in segments starting at the columns `starts` (the first 0, each
    /// a multiple of [`BLOCK`]).
    pub(crate) fn segmented(rows: usize, k: usize, starts: &[usize]) -> Left {
        let (rows, k) = (pad(rows), pad(k));
        assert!(!starts.is_empty() && starts.len() <= MAX_SEGMENTS && starts[0] == 0);
        let mut seg = [(0, 0, 0); MAX_SEGMENTS];
        for (i, &c) in starts.iter().enumerate() {
            let end = starts.get(i + 1).copied().unwrap_or(k);
            assert!(c % BLOCK == 0 && c < end && end <= k, "segment bounds");
            seg[i] = (c, end - c, rows * c);
        }
        Left {
            shape: Segments {
                rows,
                k,
                count: starts.len(),
                seg,
            },
            hi: lines(rows * k * 2),
            lo: lines(rows * k * 2),
        }
    }

    /// A row-major `[rows, k]` matrix.
    pub(crate) fn of(m: &[f32], rows: usize, k: usize) -> Left {
        assert_eq!(m.len(), rows * k, "left operand size");
        let mut l = Left::zeros(rows, k);
        // SAFETY: m covers rows × k; l is exclusively ours and sized for them.
        unsafe { l.writer().fill(m.as_ptr(), k, rows, 0, k) };
        l
    }

    /// Read-only view for products.
    pub(crate) fn view(&self) -> LeftRef {
        LeftRef {
            hi: self.hi.as_ptr().cast(),
            lo: self.lo.as_ptr().cast(),
            shape: self.shape,
        }
    }

    /// Raw access for threads that fill disjoint segments.
    pub(crate) fn writer(&mut self) -> LeftWriter {
        LeftWriter {
            hi: self.hi.as_mut_ptr().cast(),
            lo: self.lo.as_mut_ptr().cast(),
            shape: self.shape,
        }
    }
}

/// Read-only raw pointers into a [`Left`]'s parts.
#[derive(Clone, Copy)]
pub(crate) struct LeftRef {
    hi: *const u16,
    lo: *const u16,
    shape: Segments,
}

/// Raw pointers into a [`Left`]'s parts.
#[derive(Clone, Copy)]
pub(crate) struct LeftWriter {
    hi: *mut u16,
    lo: *mut u16,
    shape: Segments,
}

impl LeftWriter {
    pub(crate) fn view(self) -> LeftRef {
        LeftRef {
            hi: self.hi,
            lo: self.lo,
            shape: self.shape,
        }
    }

    /// Write entries (r, c), r < rows, c0 ≤ c < c1, from `src[r·src_rs + c − c0]`
    /// (src points at column c0 of row 0). c0..c1 must lie in one segment.
    ///
    /// # Safety
    /// `src` readable over that span; rows ≤ the operand's rows; no other
    /// thread touches these entries during the call.
    pub(crate) unsafe fn fill(
        self,
        src: *const f32,
        src_rs: usize,
        rows: usize,
        c0: usize,
        c1: usize,
    ) {
        if c0 == c1 {
            return;
        }
        let (start, width, offset) = self.shape.of(c0);
        assert!(
            rows <= self.shape.rows && c0 < c1 && c1 <= start + width,
            "fill within one segment"
        );
        for r in 0..rows {
            let s = std::slice::from_raw_parts(src.add(r * src_rs), c1 - c0);
            let at = offset + r * width + (c0 - start);
            let hi = std::slice::from_raw_parts_mut(self.hi.add(at), c1 - c0);
            let lo = std::slice::from_raw_parts_mut(self.lo.add(at), c1 - c0);
            convert::split_row(s, hi, lo);
        }
    }
}

// SAFETY: a writer is only used on disjoint entries by each thread (see `fill`),
// and a view only while nothing writes what it reads (see `matmul`).
unsafe impl Send for LeftWriter {}
unsafe impl Sync for LeftWriter {}
unsafe impl Send for LeftRef {}
unsafe impl Sync for LeftRef {}

/// A right operand `[k, cols]` as bf16 parts in pair layout.
pub(crate) struct Right {
    /// Padded k and cols.
    k: usize,
    cols: usize,
    hi: Vec<Line>,
    lo: Vec<Line>,
}

impl Right {
    /// Zeros, room for `k × cols` before padding.
    pub(crate) fn zeros(k: usize, cols: usize) -> Right {
        let (k, cols) = (pad(k), pad(cols));
        Right {
            k,
            cols,
            hi: lines(k / 2 * cols * 4),
            lo: lines(k / 2 * cols * 4),
        }
    }

    /// A row-major `[k, cols]` matrix.
    pub(crate) fn of(m: &[f32], k: usize, cols: usize) -> Right {
        assert_eq!(m.len(), k * cols, "right operand size");
        let mut r = Right::zeros(k, cols);
        // SAFETY: m covers k × cols; r is exclusively ours and sized for them.
        unsafe { r.writer().fill(m.as_ptr(), cols, k, 0, cols) };
        r
    }

    pub(crate) fn view(&self) -> RightRef {
        RightRef {
            hi: self.hi.as_ptr().cast(),
            lo: self.lo.as_ptr().cast(),
            stride: self.cols,
            k: self.k,
        }
    }

    pub(crate) fn writer(&mut self) -> RightWriter {
        RightWriter {
            hi: self.hi.as_mut_ptr().cast(),
            lo: self.lo.as_mut_ptr().cast(),
            stride: self.cols,
            k: self.k,
        }
    }
}

/// Read-only raw pointers into a [`Right`]'s parts (pair-row stride `stride`).
#[derive(Clone, Copy)]
pub(crate) struct RightRef {
    hi: *const u32,
    lo: *const u32,
    stride: usize,
    k: usize,
}

/// Raw pointers into a [`Right`]'s parts (pair-row stride `stride`).
#[derive(Clone, Copy)]
pub(crate) struct RightWriter {
    hi: *mut u32,
    lo: *mut u32,
    stride: usize,
    k: usize,
}

impl RightWriter {
    pub(crate) fn view(self) -> RightRef {
        RightRef {
            hi: self.hi,
            lo: self.lo,
            stride: self.stride,
            k: self.k,
        }
    }

    /// Write entries (k, c), k < rows, c0 ≤ c < c1, from `src[k·src_rs + c − c0]`
    /// (src points at column c0 of row 0). Entries of row `rows` (when odd)
    /// are written as zeros.
    ///
    /// # Safety
    /// As [`LeftWriter::fill`], with rows ≤ the operand's k and c1 ≤ its cols.
    pub(crate) unsafe fn fill(
        self,
        src: *const f32,
        src_rs: usize,
        rows: usize,
        c0: usize,
        c1: usize,
    ) {
        assert!(rows <= self.k && c1 <= self.stride && c0 <= c1);
        let zeros = vec![0f32; c1 - c0];
        for p in 0..rows.div_ceil(2) {
            let even = std::slice::from_raw_parts(src.add(2 * p * src_rs), c1 - c0);
            let odd = if 2 * p + 1 < rows {
                std::slice::from_raw_parts(src.add((2 * p + 1) * src_rs), c1 - c0)
            } else {
                &zeros[..]
            };
            let hi = std::slice::from_raw_parts_mut(self.hi.add(p * self.stride + c0), c1 - c0);
            let lo = std::slice::from_raw_parts_mut(self.lo.add(p * self.stride + c0), c1 - c0);
            convert::split_pair_row(even, odd, hi, lo);
        }
    }
}

// SAFETY: as for LeftWriter and LeftRef.
unsafe impl Send for RightWriter {}
unsafe impl Sync for RightWriter {}
unsafe impl Send for RightRef {}
unsafe impl Sync for RightRef {}

/// Tile configuration: palette 1, all eight tiles 16 rows × 64 bytes.
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

const CONFIG: TileConfig = TileConfig {
    palette: 1,
    start_row: 0,
    reserved: [0; 14],
    colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
    rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
};

/// Load the tile configuration on this thread (every tile product of this crate
/// uses this one).
///
/// # Safety
/// [`super::unit::amx_available`] must be true.
#[cfg(target_arch = "x86_64")]
#[inline]
pub(crate) unsafe fn load_tile_config() {
    std::arch::asm!("ldtilecfg [{}]", in(reg) &CONFIG, options(nostack, readonly));
}

/// C blocks = A · B over output row blocks `row_blocks` and column blocks
/// `col_blocks` (in units of [`BLOCK`]), written to `c`: row-major, row stride
/// `c_rs` floats, block (i, j) at rows 32·i.. and columns 32·(j − first
/// column block). The product runs over b's k, which may be less than a's:
/// a's further columns are unused. With `hi_only`, only the hi·hi term: a
/// product of bf16-rounded operands (mixed precision, see `bf16.rs`).
///
/// # Safety
/// [`available`] must be true; `c` must be writable over every block written
/// and not touched by other threads there meanwhile; nothing may write what
/// `a` and `b` view during the call.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn matmul(
    c: *mut f32,
    c_rs: usize,
    a: LeftRef,
    b: RightRef,
    row_blocks: std::ops::Range<usize>,
    col_blocks: std::ops::Range<usize>,
    hi_only: bool,
) {
    use std::arch::asm;
    let shape = a.shape;
    assert!(b.k <= shape.k, "inner dimensions of a tile product");
    assert!(row_blocks.end * BLOCK <= shape.rows && col_blocks.end * BLOCK <= b.stride);
    assert!(c_rs >= col_blocks.len() * BLOCK);
    let sb = b.stride * 4; // bytes per right pair row
    let sc = c_rs * 4;
    let (ah, al, bh, bl) = (a.hi, a.lo, b.hi, b.lo);
    load_tile_config();
    for i in row_blocks {
        for j in col_blocks.clone() {
            asm!(
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                options(nomem, nostack)
            );
            for kt in 0..b.k / BLOCK {
                let (start, width, offset) = shape.of(kt * BLOCK);
                let ao = offset + i * BLOCK * width + (kt * BLOCK - start);
                let sa = width * 2; // bytes per left row in this segment
                let bo = kt * (BLOCK / 2) * b.stride + j * BLOCK;
                // Tiles 0..3 accumulate the 2 × 2 output tiles; 4, 5 hold the
                // two row tiles of A, 6, 7 the two column tiles of B.
                if hi_only {
                    asm!(
                        "tileloadd tmm4, [{ah0} + {sa}*1]",
                        "tileloadd tmm6, [{bh} + {sb}*1]",
                        "tdpbf16ps tmm0, tmm4, tmm6",
                        "tileloadd tmm7, [{bh} + {sb}*1 + 64]",
                        "tdpbf16ps tmm1, tmm4, tmm7",
                        "tileloadd tmm5, [{ah1} + {sa}*1]",
                        "tdpbf16ps tmm2, tmm5, tmm6",
                        "tdpbf16ps tmm3, tmm5, tmm7",
                        ah0 = in(reg) ah.add(ao),
                        ah1 = in(reg) ah.add(ao + 16 * width),
                        bh = in(reg) bh.add(bo),
                        sa = in(reg) sa,
                        sb = in(reg) sb,
                        options(nostack, readonly)
                    );
                    continue;
                }
                asm!(
                    "tileloadd tmm4, [{ah0} + {sa}*1]",
                    "tileloadd tmm6, [{bh} + {sb}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tileloadd tmm7, [{bh} + {sb}*1 + 64]",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tileloadd tmm5, [{ah1} + {sa}*1]",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    "tileloadd tmm4, [{al0} + {sa}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tileloadd tmm5, [{al1} + {sa}*1]",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    "tileloadd tmm4, [{ah0} + {sa}*1]",
                    "tileloadd tmm6, [{bl} + {sb}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tileloadd tmm7, [{bl} + {sb}*1 + 64]",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tileloadd tmm5, [{ah1} + {sa}*1]",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    ah0 = in(reg) ah.add(ao),
                    ah1 = in(reg) ah.add(ao + 16 * width),
                    al0 = in(reg) al.add(ao),
                    al1 = in(reg) al.add(ao + 16 * width),
                    bh = in(reg) bh.add(bo),
                    bl = in(reg) bl.add(bo),
                    sa = in(reg) sa,
                    sb = in(reg) sb,
                    options(nostack, readonly)
                );
            }
            let co = c.add(i * BLOCK * c_rs + (j - col_blocks.start) * BLOCK);
            asm!(
                "tilestored [{c0} + {sc}*1], tmm0",
                "tilestored [{c0} + {sc}*1 + 64], tmm1",
                "tilestored [{c1} + {sc}*1], tmm2",
                "tilestored [{c1} + {sc}*1 + 64], tmm3",
                c0 = in(reg) co,
                c1 = in(reg) co.add(16 * c_rs),
                sc = in(reg) sc,
                options(nostack)
            );
        }
    }
    asm!("tilerelease", options(nomem, nostack));
}

#[cfg(not(target_arch = "x86_64"))]
pub(crate) unsafe fn matmul(
    _c: *mut f32,
    _c_rs: usize,
    _a: LeftRef,
    _b: RightRef,
    _row_blocks: std::ops::Range<usize>,
    _col_blocks: std::ops::Range<usize>,
    _hi_only: bool,
) {
    unreachable!("AMX products exist only on x86_64")
}

#[cfg(test)]
impl Left {
    pub(crate) fn padded_rows(&self) -> usize {
        self.shape.rows
    }
}

#[cfg(test)]
impl Right {
    pub(crate) fn padded_cols(&self) -> usize {
        self.cols
    }
}

#[cfg(test)]
mod tests {
    use super::super::convert::split;
    use super::super::unit::amx_available as available;
    use super::*;

    fn lcg(seed: &mut u64) -> f32 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    #[test]
    fn split_keeps_sixteen_bits() {
        let mut s = 7;
        for _ in 0..10_000 {
            let x = lcg(&mut s) * 100.0;
            let (h, l) = split(x);
            let back = f32::from_bits(h) + f32::from_bits(l);
            assert!(((back - x) / x).abs() < 2f32.powi(-16), "{x} -> {back}");
        }
    }

    /// Odd sizes (padding in every dimension) against an f64 product.
    #[test]
    fn tile_product_matches_f64() {
        if !available() {
            eprintln!("no AMX on this CPU: tile product not exercised");
            return;
        }
        for (m, k, n) in [(37, 70, 45), (198, 256, 256), (5, 40, 3), (66, 66, 33)] {
            let mut s = (m * 1000 + k * 10 + n) as u64;
            let a: Vec<f32> = (0..m * k).map(|_| lcg(&mut s)).collect();
            let b: Vec<f32> = (0..k * n).map(|_| lcg(&mut s)).collect();
            let (la, rb) = (Left::of(&a, m, k), Right::of(&b, k, n));
            let cs = rb.padded_cols();
            let mut c = vec![f32::NAN; la.padded_rows() * cs];
            unsafe {
                matmul(
                    c.as_mut_ptr(),
                    cs,
                    la.view(),
                    rb.view(),
                    0..la.padded_rows() / BLOCK,
                    0..cs / BLOCK,
                    false,
                )
            };
            let mut worst = 0f64;
            for i in 0..m {
                for j in 0..n {
                    let (mut exact, mut size) = (0f64, 0f64);
                    for t in 0..k {
                        let p = a[i * k + t] as f64 * b[t * n + j] as f64;
                        exact += p;
                        size += p.abs();
                    }
                    worst = worst.max((c[i * cs + j] as f64 - exact).abs() / size);
                }
            }
            eprintln!("{m}×{k}×{n}: worst error {worst:.2e} of Σ|ab|");
            assert!(worst < 3e-5, "{m}×{k}×{n}: error {worst} of Σ|ab|");
            // Padding rows and columns come out as exact zeros.
            assert!(c[m * cs..].iter().all(|&v| v == 0.0));
        }
    }

    /// A left operand stored in two segments (one per thread) gives the same
    /// product as one stored whole, for column blocks written segment by segment.
    #[test]
    fn segmented_left_matches_whole() {
        if !available() {
            eprintln!("no AMX on this CPU: tile product not exercised");
            return;
        }
        let (m, k, n) = (70, 256, 64);
        let mut s = 3;
        let a: Vec<f32> = (0..m * k).map(|_| lcg(&mut s)).collect();
        let b: Vec<f32> = (0..k * n).map(|_| lcg(&mut s)).collect();
        let whole = Left::of(&a, m, k);
        let mut split = Left::segmented(m, k, &[0, 96]);
        let w = split.writer();
        // SAFETY: a covers m × k; each fill stays inside one segment.
        unsafe {
            w.fill(a.as_ptr(), k, m, 0, 96);
            w.fill(a.as_ptr().add(96), k, m, 96, k);
        }
        let rb = Right::of(&b, k, n);
        let product = |l: &Left| {
            let mut c = vec![0f32; l.padded_rows() * n];
            // SAFETY: c holds the padded rows × n; nothing else runs.
            unsafe {
                matmul(
                    c.as_mut_ptr(),
                    n,
                    l.view(),
                    rb.view(),
                    0..l.padded_rows() / BLOCK,
                    0..n / BLOCK,
                    false,
                )
            };
            c
        };
        assert_eq!(product(&whole), product(&split));
    }

    /// Products on more threads than cores (tile state saved and restored by
    /// the kernel at every switch) repeat exactly.
    #[test]
    fn tile_products_survive_thread_switches() {
        if !available() {
            eprintln!("no AMX on this CPU: tile product not exercised");
            return;
        }
        let threads: Vec<_> = (0..4)
            .map(|t| {
                std::thread::spawn(move || {
                    let (m, k, n) = (198, 256, 256);
                    let mut s = 100 + t as u64;
                    let a: Vec<f32> = (0..m * k).map(|_| lcg(&mut s)).collect();
                    let b: Vec<f32> = (0..k * n).map(|_| lcg(&mut s)).collect();
                    let (la, rb) = (Left::of(&a, m, k), Right::of(&b, k, n));
                    let cs = rb.padded_cols();
                    let run = || {
                        let mut c = vec![0f32; la.padded_rows() * cs];
                        unsafe {
                            matmul(
                                c.as_mut_ptr(),
                                cs,
                                la.view(),
                                rb.view(),
                                0..la.padded_rows() / BLOCK,
                                0..cs / BLOCK,
                                false,
                            )
                        };
                        c
                    };
                    let first = run();
                    (0..300).filter(|_| run() != first).count()
                })
            })
            .collect();
        let bad: Vec<usize> = threads.into_iter().map(|t| t.join().unwrap()).collect();
        assert!(
            bad.iter().all(|&b| b == 0),
            "products that changed: {bad:?}"
        );
    }
}
