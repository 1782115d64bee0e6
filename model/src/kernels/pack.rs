//! Packing f32 operands into bf16 for the products of `bf16.rs`: A rows of bf16
//! (k contiguous), B in the pair layout of `amx.rs` (a `u32` at `(k / 2, col)`
//! holding rows 2·(k/2) and 2·(k/2)+1), both zero-padded.
//!
//! B is stored as panels of [`PANEL`] columns, each panel contiguous (pair rows
//! 128 bytes apart): a product reads B one 32-column block at a time, and a
//! panel is read straight through, where whole pair rows apart (1–16 KB here)
//! its rows would fall into a few L1 sets. (On this project's training step the
//! layout measured no faster or slower on its own.)
//!
//! Transposed views (the backward's Hᵀ, Sᵀ, Wᵀ) are the expensive case: their
//! source runs along the other direction. With AVX-512 they are converted in
//! 16 × 16 blocks of `u32` pairs and transposed in registers; elsewhere, and at
//! the edges, a scalar loop does the same. Both give the same bits.

use super::amx::{pad, AlignedF32};
use super::convert::{self, round};
use super::matrix::RawMat;

/// Columns per panel of a packed B (one output block's width).
pub(crate) const PANEL: usize = 32;

/// Offset of pair row `p`, column `c` in a packed B of `pairs_p` pair rows.
#[inline(always)]
pub(crate) fn right_at(pairs_p: usize, p: usize, c: usize) -> usize {
    (c / PANEL) * pairs_p * PANEL + p * PANEL + c % PANEL
}

/// Pack `a` [m, k] as bf16 rows of `kp` values (zero beyond k) into `dst`
/// (rows ≥ m; rows m.. of the padding are zeroed too).
///
/// # Safety
/// `a` readable over its span; `dst` holds `rows_p · kp` u16 (`kp` even); `dst`
/// need only be aligned for u16: pairs are written as unaligned u32.
pub(crate) unsafe fn pack_left(a: RawMat, dst: *mut u16, rows_p: usize, kp: usize) {
    let (m, k) = (a.rows(), a.cols());
    if a.cs() == 1 {
        for i in 0..m {
            let src = std::slice::from_raw_parts(a.ptr().add(i * a.rs()), k);
            let d = std::slice::from_raw_parts_mut(dst.add(i * kp), kp);
            convert::bf16_row(src, &mut d[..k]);
            d[k..].fill(0);
        }
    } else {
        for i in 0..m {
            std::slice::from_raw_parts_mut(dst.add(i * kp + k), kp - k).fill(0);
        }
        let d32 = dst.cast::<u32>();
        let (qv, iv) = if a.rs() == 1 && wide() {
            // Blocks of 16 pairs × 16 rows; the scalar loop takes the rest.
            let (qv, iv) = (k / 2 / 16 * 16, m / 16 * 16);
            #[cfg(target_arch = "x86_64")]
            for q0 in (0..qv).step_by(16) {
                for i0 in (0..iv).step_by(16) {
                    left_block(a, d32, kp / 2, q0, i0);
                }
            }
            (qv, iv)
        } else {
            (0, 0)
        };
        left_pairs(a, d32, kp / 2, 0..qv, iv..m);
        left_pairs(a, d32, kp / 2, qv..k / 2, 0..m);
        if k % 2 == 1 {
            let col = a.ptr().add((k - 1) * a.cs());
            for i in 0..m {
                *dst.add(i * kp + k - 1) = (round(*col.add(i * a.rs())) >> 16) as u16;
            }
        }
    }
    std::slice::from_raw_parts_mut(dst.add(m * kp), (rows_p - m) * kp).fill(0);
}

/// Scalar transposed packing of pairs `qs` (source rows 2q, 2q + 1 of the
/// transposed view) for destination rows `is`: one u32 pair per row.
unsafe fn left_pairs(
    a: RawMat,
    d32: *mut u32,
    pairs_per_row: usize,
    qs: std::ops::Range<usize>,
    is: std::ops::Range<usize>,
) {
    // Pairs outer: the source is read along its contiguous direction.
    for q in qs {
        let (c0, c1) = (
            a.ptr().add(2 * q * a.cs()),
            a.ptr().add((2 * q + 1) * a.cs()),
        );
        for i in is.clone() {
            let (e, o) = (*c0.add(i * a.rs()), *c1.add(i * a.rs()));
            // `d32` is only as aligned as the u16 rows it views (2 bytes).
            d32.add(i * pairs_per_row + q)
                .write_unaligned((round(e) >> 16) | round(o));
        }
    }
}

/// Pack `b` [k, n] in pair layout as panels of [`PANEL`] columns (see
/// [`right_at`]): `np` columns (zero beyond n, a multiple of `PANEL`), `kp / 2`
/// pair rows (zero beyond k).
///
/// # Safety
/// `b` readable over its span; `dst` holds `kp / 2 · np` u32.
pub(crate) unsafe fn pack_right(b: RawMat, dst: *mut u32, kp: usize, np: usize) {
    let (k, n) = (b.rows(), b.cols());
    let pairs = k.div_ceil(2);
    let pairs_p = kp / 2;
    debug_assert!(np.is_multiple_of(PANEL) && np >= n && pairs_p >= pairs);
    right_padding_columns(dst, pairs_p, n, np);
    if b.cs() == 1 {
        // The odd row of the last pair when k is odd (not allocated otherwise:
        // this runs on every product).
        let zeros = if k % 2 == 1 {
            vec![0f32; n]
        } else {
            Vec::new()
        };
        let panels = std::slice::from_raw_parts_mut(dst, np * pairs_p);
        for p in 0..pairs {
            let even = std::slice::from_raw_parts(b.ptr().add(2 * p * b.rs()), n);
            let odd = if 2 * p + 1 < k {
                std::slice::from_raw_parts(b.ptr().add((2 * p + 1) * b.rs()), n)
            } else {
                &zeros[..]
            };
            convert::bf16_pair_row_panels(even, odd, &mut panels[p * PANEL..], pairs_p * PANEL);
        }
    } else {
        let (pv, cv) = if b.rs() == 1 && wide() {
            // Blocks of 16 pair rows × 16 columns; the scalar loop takes the rest.
            let (pv, cv) = (k / 2 / 16 * 16, n / 16 * 16);
            #[cfg(target_arch = "x86_64")]
            for p0 in (0..pv).step_by(16) {
                for c0 in (0..cv).step_by(16) {
                    right_block(b, dst.add(right_at(pairs_p, p0, c0)), p0, c0);
                }
            }
            (pv, cv)
        } else {
            (0, 0)
        };
        right_pairs(b, dst, pairs_p, 0..pv, cv..n);
        right_pairs(b, dst, pairs_p, pv..pairs, 0..n);
    }
    right_padding_rows(dst, pairs_p, pairs, np);
}

/// Zero columns n..np of a packed B (`pairs_p` pair rows) in every pair row.
///
/// # Safety
/// `dst` holds `pairs_p · np` u32.
unsafe fn right_padding_columns(dst: *mut u32, pairs_p: usize, n: usize, np: usize) {
    // Columns n.. of the last panel, in every pair row.
    if !n.is_multiple_of(PANEL) {
        let start = right_at(pairs_p, 0, n / PANEL * PANEL);
        let last = std::slice::from_raw_parts_mut(dst.add(start), pairs_p * PANEL);
        for row in last.chunks_mut(PANEL) {
            row[n % PANEL..].fill(0);
        }
    }
    // Whole padding panels beyond it.
    let used = n.div_ceil(PANEL) * PANEL;
    std::slice::from_raw_parts_mut(dst.add(used * pairs_p), (np - used) * pairs_p).fill(0);
}

/// Zero pair rows `pairs`.. of a packed B in every panel.
///
/// # Safety
/// `dst` holds `pairs_p · np` u32.
unsafe fn right_padding_rows(dst: *mut u32, pairs_p: usize, pairs: usize, np: usize) {
    for panel in std::slice::from_raw_parts_mut(dst, np * pairs_p).chunks_mut(pairs_p * PANEL) {
        panel[pairs * PANEL..].fill(0);
    }
}

/// A left operand `[m, k]` packed once (the layout of [`pack_left`], in a
/// recycled buffer): for operands that several products read, or that their
/// producer writes packed directly.
pub(crate) struct PackedLeft {
    buf: AlignedF32,
    // Private: the products trust them to match the buffer's size.
    m: usize,
    k: usize,
}

impl PackedLeft {
    /// u32 words (two bf16 each) that `[m, k]` packs into.
    pub(crate) fn words(m: usize, k: usize) -> usize {
        pad(m) * pad(k) / 2
    }

    /// `a` packed into `buf` (of [`Self::words`] values, any contents).
    pub(crate) fn pack(a: RawMat, buf: AlignedF32) -> PackedLeft {
        let mut p = PackedLeft::room(a.rows(), a.cols(), buf);
        // SAFETY: a is a live view; the buffer holds pad(m) · pad(k) u16.
        unsafe { pack_left(a, p.as_mut_ptr(), pad(a.rows()), pad(a.cols())) };
        p
    }

    /// Room for `[m, k]` in `buf`, contents unset: the writer packs every
    /// row (see [`Self::row_mut`]) and then calls [`Self::zero_padding`].
    pub(crate) fn room(m: usize, k: usize, buf: AlignedF32) -> PackedLeft {
        assert_eq!(
            buf.len(),
            PackedLeft::words(m, k),
            "packed left operand size"
        );
        PackedLeft { buf, m, k }
    }

    /// `[m, k]` before padding.
    pub(crate) fn dims(&self) -> (usize, usize) {
        (self.m, self.k)
    }

    /// bf16 values per packed row.
    pub(crate) fn kp(&self) -> usize {
        pad(self.k)
    }

    pub(crate) fn as_ptr(&self) -> *const u16 {
        self.buf.as_ptr().cast()
    }

    fn as_mut_ptr(&mut self) -> *mut u16 {
        self.buf.as_mut_ptr().cast()
    }

    /// Row i's first k values.
    pub(crate) fn row_mut(&mut self, i: usize) -> &mut [u16] {
        assert!(i < self.m);
        let kp = self.kp();
        // SAFETY: row i < m lies within the pad(m) · kp values.
        unsafe { std::slice::from_raw_parts_mut(self.as_mut_ptr().add(i * kp), self.k) }
    }

    /// Zero what lies beyond `[m, k]`: columns k.. of every row, rows m...
    pub(crate) fn zero_padding(&mut self) {
        let (m, k, kp, mp) = (self.m, self.k, self.kp(), pad(self.m));
        // SAFETY: the buffer holds mp · kp u16.
        let all = unsafe { std::slice::from_raw_parts_mut(self.as_mut_ptr(), mp * kp) };
        for row in all[..m * kp].chunks_mut(kp) {
            row[k..].fill(0);
        }
        all[m * kp..].fill(0);
    }

    /// The buffer back, for recycling.
    pub(crate) fn into_buffer(self) -> AlignedF32 {
        self.buf
    }
}

/// A row-major `[r, c]` packed both ways in one pass over it: as the left
/// operand `[r, c]` and as the right operand `[r, c]` (same bits as
/// [`PackedLeft::pack`] and [`PackedRight::pack`]; for a gradient that is
/// the left operand of one product and the right of another).
pub(crate) fn pack_both(
    m: RawMat,
    left: AlignedF32,
    right: AlignedF32,
) -> (PackedLeft, PackedRight) {
    assert_eq!(m.cs(), 1, "pack_both reads rows");
    let (r, c) = (m.rows(), m.cols());
    let mut l = PackedLeft::room(r, c, left);
    let mut rt = PackedRight::room(r, c, right);
    let zeros = if r % 2 == 1 {
        vec![0f32; c]
    } else {
        Vec::new()
    };
    // SAFETY: `m` is a live view (`RawMat::of` checked its span).
    let row = |i: usize| unsafe { std::slice::from_raw_parts(m.ptr().add(i * m.rs()), c) };
    for p in 0..r.div_ceil(2) {
        let even = row(2 * p);
        convert::bf16_row(even, l.row_mut(2 * p));
        let odd = if 2 * p + 1 < r {
            let odd = row(2 * p + 1);
            convert::bf16_row(odd, l.row_mut(2 * p + 1));
            odd
        } else {
            &zeros[..]
        };
        rt.write_pair_row(p, even, odd);
    }
    l.zero_padding();
    rt.zero_padding();
    (l, rt)
}

/// A right operand `[k, n]` packed once (the layout of [`pack_right`]), as
/// [`PackedLeft`] for left ones.
pub(crate) struct PackedRight {
    buf: AlignedF32,
    // Private, as `PackedLeft`'s.
    k: usize,
    n: usize,
}

impl PackedRight {
    /// u32 words that `[k, n]` packs into.
    pub(crate) fn words(k: usize, n: usize) -> usize {
        pad(k) / 2 * pad(n)
    }

    /// `b` packed into `buf` (of [`Self::words`] values, any contents).
    pub(crate) fn pack(b: RawMat, buf: AlignedF32) -> PackedRight {
        let mut p = PackedRight::room(b.rows(), b.cols(), buf);
        // SAFETY: b is a live view; the buffer holds pad(k) / 2 · pad(n) u32.
        unsafe { pack_right(b, p.as_mut_ptr(), pad(b.rows()), pad(b.cols())) };
        p
    }

    /// Room for `[k, n]` in `buf`, contents unset: the writer fills every
    /// pair row (see [`Self::write_pair_row`]) and calls [`Self::zero_padding`].
    pub(crate) fn room(k: usize, n: usize, buf: AlignedF32) -> PackedRight {
        assert_eq!(
            buf.len(),
            PackedRight::words(k, n),
            "packed right operand size"
        );
        PackedRight { buf, k, n }
    }

    /// `[k, n]` before padding.
    pub(crate) fn dims(&self) -> (usize, usize) {
        (self.k, self.n)
    }

    /// Pair rows per panel.
    pub(crate) fn pairs_p(&self) -> usize {
        pad(self.k) / 2
    }

    pub(crate) fn as_ptr(&self) -> *const u32 {
        self.buf.as_ptr().cast()
    }

    fn as_mut_ptr(&mut self) -> *mut u32 {
        self.buf.as_mut_ptr().cast()
    }

    /// Pair row p from rows 2p (`even`) and 2p + 1 (`odd`, zeros when k is
    /// odd and this is the last pair), n values each.
    pub(crate) fn write_pair_row(&mut self, p: usize, even: &[f32], odd: &[f32]) {
        assert!(p < self.k.div_ceil(2) && even.len() == self.n && odd.len() == self.n);
        let panel = self.pairs_p() * PANEL;
        let len = panel * pad(self.n).div_ceil(PANEL);
        // SAFETY: the buffer holds pairs_p · pad(n) u32.
        let all = unsafe { std::slice::from_raw_parts_mut(self.as_mut_ptr(), len) };
        convert::bf16_pair_row_panels(even, odd, &mut all[p * PANEL..], panel);
    }

    /// Zero what lies beyond `[k, n]`.
    pub(crate) fn zero_padding(&mut self) {
        let (pairs_p, np) = (self.pairs_p(), pad(self.n));
        let (n, pairs) = (self.n, self.k.div_ceil(2));
        // SAFETY: the buffer holds pairs_p · np u32.
        unsafe {
            right_padding_columns(self.as_mut_ptr(), pairs_p, n, np);
            right_padding_rows(self.as_mut_ptr(), pairs_p, pairs, np);
        }
    }

    pub(crate) fn into_buffer(self) -> AlignedF32 {
        self.buf
    }
}

/// Scalar transposed packing of pair rows `ps`, columns `cs`.
unsafe fn right_pairs(
    b: RawMat,
    dst: *mut u32,
    pairs_p: usize,
    ps: std::ops::Range<usize>,
    cs: std::ops::Range<usize>,
) {
    let k = b.rows();
    // Pair rows outer: the source lines being read stay in L1 from one pair
    // row to the next.
    for p in ps {
        let odd = 2 * p + 1 < k;
        for c in cs.clone() {
            let col = b.ptr().add(c * b.cs());
            let e = round(*col.add(2 * p * b.rs())) >> 16;
            let o = if odd {
                round(*col.add((2 * p + 1) * b.rs()))
            } else {
                0
            };
            *dst.add(right_at(pairs_p, p, c)) = e | o;
        }
    }
}

/// Whether the 16 × 16 block kernels can run (AVX-512 F and BW).
fn wide() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        super::simd_level() == 2 && std::arch::is_x86_feature_detected!("avx512bw")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// 16 lanes rounded to bf16 (nearest, ties to even) in the high halves, as
/// [`round`] does one value.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn round16(x: *const f32) -> __m512i {
    let b = _mm512_loadu_si512(x.cast());
    let lsb = _mm512_and_si512(_mm512_srli_epi32::<16>(b), _mm512_set1_epi32(1));
    let r = _mm512_add_epi32(_mm512_add_epi32(b, _mm512_set1_epi32(0x7fff)), lsb);
    _mm512_and_si512(r, _mm512_set1_epi32(0xffff_0000_u32 as i32))
}

/// Store the transpose of 16 rows of 16 u32: `dst[c·ds + r] = rows[r][c]`.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn transpose_store(r: &[__m512i; 16], dst: *mut u32, ds: usize) {
    // Within 128-bit lanes: 32-bit, then 64-bit interleaves give, for each
    // group of four rows, columns j, j + 4, j + 8, j + 12 in one register.
    let mut t = [_mm512_setzero_si512(); 16];
    for i in 0..8 {
        t[2 * i] = _mm512_unpacklo_epi32(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm512_unpackhi_epi32(r[2 * i], r[2 * i + 1]);
    }
    let mut u = [_mm512_setzero_si512(); 16];
    for g in 0..4 {
        let (a, b) = (4 * g, 4 * g + 2);
        // u[g + 4j]: column j of every lane, rows 4g..4g + 4.
        u[g] = _mm512_unpacklo_epi64(t[a], t[b]);
        u[g + 4] = _mm512_unpackhi_epi64(t[a], t[b]);
        u[g + 8] = _mm512_unpacklo_epi64(t[a + 1], t[b + 1]);
        u[g + 12] = _mm512_unpackhi_epi64(t[a + 1], t[b + 1]);
    }
    // Across 128-bit lanes: lane l of u[g + 4j] holds column j + 4l of rows
    // 4g..4g + 4; gather the four row groups of each column.
    for j in 0..4 {
        let (q0, q1, q2, q3) = (u[4 * j], u[4 * j + 1], u[4 * j + 2], u[4 * j + 3]);
        let v0 = _mm512_shuffle_i32x4::<0x88>(q0, q1); // cols j, j+8: rows 0-3, 4-7
        let v1 = _mm512_shuffle_i32x4::<0xdd>(q0, q1); // cols j+4, j+12
        let v2 = _mm512_shuffle_i32x4::<0x88>(q2, q3); // cols j, j+8: rows 8-11, 12-15
        let v3 = _mm512_shuffle_i32x4::<0xdd>(q2, q3);
        let col = |c: usize| dst.add(c * ds).cast::<__m512i>();
        _mm512_storeu_si512(col(j), _mm512_shuffle_i32x4::<0x88>(v0, v2));
        _mm512_storeu_si512(col(j + 8), _mm512_shuffle_i32x4::<0xdd>(v0, v2));
        _mm512_storeu_si512(col(j + 4), _mm512_shuffle_i32x4::<0x88>(v1, v3));
        _mm512_storeu_si512(col(j + 12), _mm512_shuffle_i32x4::<0xdd>(v1, v3));
    }
}

/// Transposed left packing of pairs q0..q0 + 16 for rows i0..i0 + 16
/// (`a.rs == 1`: the source rows 2q, 2q + 1 are contiguous over i).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn left_block(a: RawMat, d32: *mut u32, pairs_per_row: usize, q0: usize, i0: usize) {
    let mut r = [_mm512_setzero_si512(); 16];
    for (qq, r) in r.iter_mut().enumerate() {
        let q = q0 + qq;
        let e = round16(a.ptr().add(2 * q * a.cs() + i0));
        let o = round16(a.ptr().add((2 * q + 1) * a.cs() + i0));
        *r = _mm512_or_si512(_mm512_srli_epi32::<16>(e), o);
    }
    // r[qq][ii] belongs at row i0 + ii, pair q0 + qq.
    transpose_store(&r, d32.add(i0 * pairs_per_row + q0), pairs_per_row);
}

/// Transposed right packing of pair rows p0..p0 + 16, columns c0..c0 + 16
/// (`b.rs == 1`: column c's values 2p, 2p + 1 are adjacent in the source),
/// written from `dst`, the packed position of (p0, c0) (the 16 columns lie in
/// one panel).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn right_block(b: RawMat, dst: *mut u32, p0: usize, c0: usize) {
    // The high halves of 32 rounded values, in order: 16 pairs.
    let high: [u16; 32] = std::array::from_fn(|j| 2 * j as u16 + 1);
    let idx = _mm512_loadu_si512(high.as_ptr().cast());
    let mut r = [_mm512_setzero_si512(); 16];
    for (cc, r) in r.iter_mut().enumerate() {
        let src = b.ptr().add((c0 + cc) * b.cs() + 2 * p0);
        *r = _mm512_permutex2var_epi16(round16(src), idx, round16(src.add(16)));
    }
    // r[cc][pp] belongs at pair row p0 + pp, column c0 + cc.
    transpose_store(&r, dst, PANEL);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(len: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..len)
            .map(|i| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let v = ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0;
                // Some exact ties and tiny values, where rounding is decided.
                match i % 7 {
                    0 => 1.0 + 2f32.powi(-8),
                    1 => v * 1e-30,
                    _ => v,
                }
            })
            .collect()
    }

    /// The packed bits of a transposed view equal the scalar loop's, for shapes
    /// with and without whole 16 × 16 blocks, odd k, and padding.
    #[test]
    fn transposed_packing_equals_the_scalar_loop() {
        let shapes = [
            (1, 1),
            (16, 32),
            (17, 33),
            (66, 66),
            (256, 1056),
            (33, 97),
            (48, 64),
            (5, 200),
        ];
        for &(m, k) in &shapes {
            // A [m, k] as the transpose of a stored [k, m] (row stride m + 3).
            let rs = m + 3;
            let src = values(k * rs, (m * 31 + k) as u64);
            let view = RawMat::of(&src, 0, k, m, rs).t();
            let (mp, kp) = (m.div_ceil(32) * 32, k.div_ceil(32) * 32);
            let mut got = vec![0xabcdu16; mp * kp];
            let mut want = vec![0x1234u16; mp * kp];
            unsafe {
                pack_left(view, got.as_mut_ptr(), mp, kp);
                // Reference: element by element.
                for i in 0..mp {
                    for t in 0..kp {
                        want[i * kp + t] = if i < m && t < k {
                            (round(src[t * rs + i]) >> 16) as u16
                        } else {
                            0
                        };
                    }
                }
            }
            assert_eq!(got, want, "left {m}×{k}");

            // B [k, n] with n = m, as the transpose of a stored [n, k].
            let n = m;
            let rs = k + 5;
            let src = values(n * rs, (n * 17 + k) as u64);
            let view = RawMat::of(&src, 0, n, k, rs).t();
            let np = n.div_ceil(32) * 32;
            let mut got = vec![0xdead_beefu32; kp / 2 * np];
            unsafe { pack_right(view, got.as_mut_ptr(), kp, np) };
            // The same B stored row-major [k, n]: the contiguous path, same bits.
            let rows: Vec<f32> = (0..k * n).map(|i| src[(i % n) * rs + i / n]).collect();
            let mut contiguous = vec![0x5555_aaaau32; kp / 2 * np];
            let view = RawMat::of(&rows, 0, k, n, n);
            unsafe { pack_right(view, contiguous.as_mut_ptr(), kp, np) };
            assert_eq!(contiguous, got, "right {k}×{n}: contiguous and transposed");
            for p in 0..kp / 2 {
                for c in 0..np {
                    let at = |t: usize| {
                        if t < k && c < n {
                            round(src[c * rs + t])
                        } else {
                            0
                        }
                    };
                    let want = (at(2 * p) >> 16) | at(2 * p + 1);
                    let got = got[right_at(kp / 2, p, c)];
                    assert_eq!(got, want, "right {k}×{n} at ({p}, {c})");
                }
            }
        }
    }
}
