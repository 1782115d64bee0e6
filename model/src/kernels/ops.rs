//! Fused kernels of the graph network's inner loop (used by `gcn`): batch
//! norm (training statistics or running statistics) + tanh + dropout in one
//! pass, with a backward pass that recomputes tanh instead of storing it. Activations use the node-major
//! layout `[nodes, batch, features]`, so per-(node, feature) statistics over the
//! batch are contiguous, vectorisable loops.

#[cfg(target_arch = "x86_64")]
use super::simd_level;
use candle_core::{CpuStorage, Layout, Result, Shape, Tensor};

/// Batch-norm epsilon (PyTorch's default).
pub(crate) const BN_EPS: f32 = 1e-5;

multiversion! {
    /// Training forward of one row: out = mask · tanh((y − μ)·σ⁻¹·γ + β).
    pub(crate) fn bn_fwd_row(y: &[f32], out: &mut [f32], m: &[f32], is: &[f32], gg: &[f32], bb: &[f32], seed: u32, base: u32, thr: u32, sc: f32) {
        let it = out.iter_mut().zip(y).zip(m).zip(is).zip(gg).zip(bb);
        for (fi, (((((o, &x), &mu), &s), &g), &b)) in it.enumerate() {
            let z = (x - mu) * s * g + b;
            let k = keep(seed, base.wrapping_add(fi as u32), thr);
            let t = fast_tanh(z) * sc;
            *o = if k { t } else { 0.0 };
        }
    }
}

multiversion! {
    /// Backward of one row, first pass: x̂ and g_z = dL/d(pre-tanh) (tanh
    /// recomputed); accumulates Σ g_z·x̂ (γ's gradient) and Σ g_z (β's).
    pub(crate) fn bn_bwd_row(y: &[f32], go: &[f32], xh: &mut [f32], gz: &mut [f32], ga: &mut [f32], gb: &mut [f32], m: &[f32], is: &[f32], gg: &[f32], bb: &[f32], seed: u32, base: u32, thr: u32, sc: f32) {
        let outs = xh.iter_mut().zip(gz.iter_mut()).zip(ga.iter_mut()).zip(gb.iter_mut());
        let ins = y.iter().zip(go).zip(m).zip(is).zip(gg).zip(bb);
        for (fi, ((((xo, zo), a), bs), (((((&yv, &g_out), &mu), &s), &g), &b))) in outs.zip(ins).enumerate() {
            let x = (yv - mu) * s;
            let t = fast_tanh(x * g + b);
            let k = keep(seed, base.wrapping_add(fi as u32), thr);
            let d = if k { g_out * sc } else { 0.0 };
            let z = d * (1.0 - t * t);
            *xo = x;
            *zo = z;
            *a += z * x;
            *bs += z;
        }
    }
}

multiversion! {
    /// Backward of one row, second pass: g_y = γσ⁻¹(g_z − Σg_z/B − x̂·Σg_z·x̂/B).
    pub(crate) fn bn_bwd_input_row(gy: &mut [f32], gz: &[f32], xh: &[f32], is: &[f32], gg: &[f32], ga: &[f32], gb: &[f32], inv_b: f32) {
        let it = gy.iter_mut().zip(gz).zip(xh).zip(is).zip(gg).zip(ga).zip(gb);
        for ((((((o, &z), &x), &s), &g), &a), &b) in it {
            *o = g * s * (z - b * inv_b - x * a * inv_b);
        }
    }
}

multiversion! {
    /// Evaluation row in place, portable form of [`affine_tanh_inplace`].
    fn affine_tanh_rows(y: &mut [f32], a: &[f32], c: &[f32]) {
        for ((x, &s), &t) in y.iter_mut().zip(a).zip(c) {
            *x = fast_tanh(*x * s + t);
        }
    }
}

/// Evaluation row in place: y ← tanh(y·scale + shift). With AVX-512 the
/// rational tanh's division is a 14-bit reciprocal estimate refined by one
/// Newton step (full f32 precision at a fraction of a division's cost: the
/// division was the slowest part of batch-1 prediction's elementwise work).
/// On AVX2 the same trick bought too little to keep (the row's share of a
/// profile of `neft bench serve` went from 9.1 % to 8.6 %), so the compiled
/// portable form runs there.
pub(crate) fn affine_tanh_inplace(y: &mut [f32], a: &[f32], c: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if simd_level() == 2 {
        let n = y.len().min(a.len()).min(c.len());
        let p = y.as_mut_ptr();
        // SAFETY: AVX-512F is available (detected); p covers n values.
        unsafe { affine_tanh_avx512(p, p, n, a, c) };
        return;
    }
    affine_tanh_rows(y, a, c);
}

/// [`affine_tanh_inplace`] from `src` into `dst` (saves a copy where the
/// product landed in a scratch buffer).
pub(crate) fn affine_tanh_into(src: &[f32], dst: &mut [f32], a: &[f32], c: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if simd_level() == 2 {
        let n = src.len().min(dst.len()).min(a.len()).min(c.len());
        // SAFETY: AVX-512F is available (detected); both cover n values.
        unsafe { affine_tanh_avx512(src.as_ptr(), dst.as_mut_ptr(), n, a, c) };
        return;
    }
    dst.copy_from_slice(src);
    affine_tanh_rows(dst, a, c);
}

/// dst[i] = tanh(src[i]·a[i] + c[i]) for i < n; `src` may equal `dst`.
///
/// # Safety
/// AVX-512F available; src readable and dst writable over n values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::excessive_precision)]
unsafe fn affine_tanh_avx512(src: *const f32, dst: *mut f32, n: usize, a: &[f32], c: &[f32]) {
    use std::arch::x86_64::*;
    assert!(n <= a.len() && n <= c.len());
    let full = n / 16 * 16;
    let k = |v: f32| _mm512_set1_ps(v);
    let mut i = 0;
    while i < full {
        // SAFETY: i + 16 <= n, within src, dst, a and c.
        let yv = _mm512_loadu_ps(src.add(i));
        let av = _mm512_loadu_ps(a.as_ptr().add(i));
        let cv = _mm512_loadu_ps(c.as_ptr().add(i));
        let x = _mm512_fmadd_ps(yv, av, cv);
        let x = _mm512_min_ps(_mm512_max_ps(x, k(-7.905_311)), k(7.905_311));
        let x2 = _mm512_mul_ps(x, x);
        let mut p = k(-2.760_768_5e-16);
        for coef in [
            2.000_187_9e-13,
            -8.604_671_5e-11,
            5.122_297e-8,
            1.485_722_4e-5,
            6.372_619_3e-4,
            4.893_524_6e-3,
        ] {
            p = _mm512_fmadd_ps(p, x2, k(coef));
        }
        p = _mm512_mul_ps(p, x);
        let mut q = k(1.198_258_4e-6);
        for coef in [1.185_347_1e-4, 2.268_434_6e-3, 4.893_525_2e-3] {
            q = _mm512_fmadd_ps(q, x2, k(coef));
        }
        let r = _mm512_rcp14_ps(q);
        // r ← r·(2 − q·r)
        let r = _mm512_mul_ps(r, _mm512_fnmadd_ps(q, r, k(2.0)));
        _mm512_storeu_ps(dst.add(i), _mm512_mul_ps(p, r));
        i += 16;
    }
    for j in full..n {
        *dst.add(j) = fast_tanh(*src.add(j) * a[j] + c[j]);
    }
}

/// tanh as a rational polynomial (odd degree 13 over even degree 6) that
/// compiles to straight-line, vectorisable code; max error ~1e-7 on f32.
#[inline(always)]
#[allow(clippy::excessive_precision)]
pub(crate) fn fast_tanh(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let mut p = -2.760_768_5e-16f32;
    p = p * x2 + 2.000_187_9e-13;
    p = p * x2 - 8.604_671_5e-11;
    p = p * x2 + 5.122_297e-8;
    p = p * x2 + 1.485_722_4e-5;
    p = p * x2 + 6.372_619_3e-4;
    p = p * x2 + 4.893_524_6e-3;
    p *= x;
    let mut q = 1.198_258_4e-6f32;
    q = q * x2 + 1.185_347_1e-4;
    q = q * x2 + 2.268_434_6e-3;
    q = q * x2 + 4.893_525_2e-3;
    p / q
}

/// Dropout mask: a counter-based hash of (seed, logical element index), so the
/// mask is the same whatever the memory layout or batch split, costs a few
/// integer multiplies per element and needs no stored state.
#[inline(always)]
pub(crate) fn keep(seed: u32, index: u32, threshold: u32) -> bool {
    let mut x = index.wrapping_mul(0x9E37_79B9) ^ seed;
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^= x >> 16;
    x >= threshold
}

/// Dropout parameters of one layer call.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Dropout {
    /// Drop probability.
    pub(crate) p: f32,
    pub(crate) seed: u32,
    /// Offset of this worker's first sample within the whole batch, and the
    /// whole batch's size: the mask index is the sample's logical position.
    pub(crate) batch_offset: usize,
}

impl Dropout {
    pub(crate) fn threshold(&self) -> u32 {
        (self.p as f64 * 4294967296.0).min(4294967295.0) as u32
    }
    pub(crate) fn scale(&self) -> f32 {
        if self.p >= 1.0 {
            0.0
        } else {
            1.0 / (1.0 - self.p)
        }
    }
    /// Logical index of element (sample b, node n, feature f) in a [B, N, F] batch.
    #[inline(always)]
    pub(crate) fn index(&self, b: usize, n: usize, f: usize, nodes: usize, feats: usize) -> u32 {
        (((self.batch_offset + b) * nodes + n) * feats + f) as u32
    }
    /// The mask (0 or 1/(1-p)) as a [B, N, F] row-major vector.
    pub(crate) fn mask_bnf(&self, batch: usize, nodes: usize, feats: usize) -> Vec<f32> {
        let (t, s) = (self.threshold(), self.scale());
        let mut out = Vec::with_capacity(batch * nodes * feats);
        for b in 0..batch {
            for n in 0..nodes {
                for f in 0..feats {
                    let k = keep(self.seed, self.index(b, n, f, nodes, feats), t);
                    out.push(if k { s } else { 0.0 });
                }
            }
        }
        out
    }
}

/// Batch statistics of one batch-norm call (biased variance), per (node, feature).
#[derive(Clone, Debug, Default)]
pub struct BatchStats {
    pub mean: Vec<f32>,
    pub var: Vec<f32>,
    pub count: usize,
}

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let v = match s {
        CpuStorage::F32(v) => v,
        _ => candle_core::bail!("{what}: expected f32"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{what}: expected a contiguous tensor"),
    }
}

/// Batch-norm statistics of one node over the batch: its [B, F] rows `y` → F
/// means, biased variances and inverse standard deviations (the outputs are
/// overwritten).
pub(crate) fn node_stats(y: &[f32], b: usize, m: &mut [f32], v: &mut [f32], is: &mut [f32]) {
    let f = m.len();
    let inv_b = 1.0 / b as f32;
    m.fill(0.0);
    for row in y.chunks_exact(f).take(b) {
        for (a, &x) in m.iter_mut().zip(row) {
            *a += x;
        }
    }
    m.iter_mut().for_each(|a| *a *= inv_b);
    v.fill(0.0);
    for row in y.chunks_exact(f).take(b) {
        for ((a, &x), &mu) in v.iter_mut().zip(row).zip(m.iter()) {
            let d = x - mu;
            *a += d * d;
        }
    }
    v.iter_mut().for_each(|a| *a *= inv_b);
    for (s, &v) in is.iter_mut().zip(v.iter()) {
        *s = 1.0 / (v + BN_EPS).sqrt();
    }
}

/// im2col for a 1-D convolution over time-major frames: x [B, L, C] →
/// [B, L − k + 1, k·C] (column j·C + c = x[t + j, c]). Its backward scatters the
/// gradient back in one pass (a narrow + cat chain would pad with zeros per tap).
pub(crate) struct Im2Col {
    pub(crate) k: usize,
}

impl candle_core::CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "im2col-1d"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, len, c) = l.shape().dims3()?;
        let x = contiguous_f32(s, l, "im2col input")?;
        let k = self.k;
        let lo = len + 1 - k;
        let mut out = Vec::with_capacity(b * lo * k * c);
        for bi in 0..b {
            for t in 0..lo {
                let first = (bi * len + t) * c;
                out.extend_from_slice(&x[first..first + k * c]);
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((b, lo, k * c))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (b, len, c) = arg.dims3()?;
        let k = self.k;
        let lo = len + 1 - k;
        let g = grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let mut gx = vec![0f32; b * len * c];
        for bi in 0..b {
            for t in 0..lo {
                let src = &g[(bi * lo + t) * k * c..(bi * lo + t + 1) * k * c];
                let first = (bi * len + t) * c;
                for (d, s) in gx[first..first + k * c].iter_mut().zip(src) {
                    *d += s;
                }
            }
        }
        Ok(Some(Tensor::from_vec(gx, (b, len, c), arg.device())?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_tanh_matches_libm() {
        let mut worst = 0f32;
        for i in -20000..=20000 {
            let x = i as f32 * 0.0005;
            worst = worst.max((fast_tanh(x) - x.tanh()).abs());
        }
        assert!(worst < 2e-6, "max |fast_tanh - tanh| = {worst}");
        assert_eq!(fast_tanh(50.0), fast_tanh(8.0));
        assert!((fast_tanh(50.0) - 1.0).abs() < 1e-6);
    }

    /// The dispatched form (in place and into), the portable form (compiled
    /// for this CPU's widest units) and, where the CPU has it, the AVX-512
    /// form, each against libm over the clamp's range and a ragged tail (the
    /// dispatch alone runs only one of the last two).
    #[test]
    fn affine_tanh_paths_agree() {
        let n = 16 * 40 + 13;
        let y: Vec<f32> = (0..n).map(|i| (i as f32 - 330.0) * 0.031).collect();
        let a: Vec<f32> = (0..n).map(|i| 0.25 + (i % 9) as f32 * 0.2).collect();
        let c: Vec<f32> = (0..n).map(|i| (i % 5) as f32 * 0.3 - 0.6).collect();
        let check = |name: &str, got: &[f32]| {
            for i in 0..n {
                let want = (y[i] * a[i] + c[i]).tanh();
                assert!(
                    (got[i] - want).abs() < 2e-6,
                    "{name} {i}: {} vs {want}",
                    got[i]
                );
            }
        };
        let mut fast = y.clone();
        affine_tanh_inplace(&mut fast, &a, &c);
        check("dispatched", &fast);
        let mut into = vec![f32::NAN; n];
        affine_tanh_into(&y, &mut into, &a, &c);
        assert_eq!(into, fast);
        let mut portable = y.clone();
        affine_tanh_rows(&mut portable, &a, &c);
        check("portable", &portable);
        #[cfg(target_arch = "x86_64")]
        if simd_level() == 2 {
            let mut out = vec![f32::NAN; n];
            // SAFETY: AVX-512F detected; both buffers hold n values.
            unsafe { affine_tanh_avx512(y.as_ptr(), out.as_mut_ptr(), n, &a, &c) };
            check("avx512", &out);
        }
    }

    #[test]
    fn dropout_mask_rate() {
        let d = Dropout {
            p: 0.3,
            seed: 7,
            batch_offset: 0,
        };
        let m = d.mask_bnf(16, 66, 256);
        let dropped = m.iter().filter(|&&x| x == 0.0).count() as f64 / m.len() as f64;
        assert!((dropped - 0.3).abs() < 0.01, "dropped fraction {dropped}");
        let kept: Vec<_> = m.iter().filter(|&&x| x != 0.0).collect();
        assert!((kept[0] - 1.0 / 0.7).abs() < 1e-6);
    }
}
