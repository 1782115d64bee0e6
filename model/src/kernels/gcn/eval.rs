//! The evaluation engine: the GCN's forward with running statistics, every
//! layer's output columns cut into slabs that two threads claim as they go.

use super::{GcnWeights, Layer};
use crate::kernels::amx;
use crate::kernels::matrix::RawMat;
use crate::kernels::ops;
use crate::kernels::unit::{self, Unit};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// One layer's W `[fin, fout]` and A `[nodes, nodes]` for the tile unit.
pub(crate) struct TileLayer {
    w: amx::Right,
    a: amx::Left,
}

/// Buffers of one evaluation forward at one batch size and slab count, kept
/// between calls (fresh ones would be page faults on every prediction).
pub(crate) struct EvalScratch {
    batch: usize,
    slabs: usize,
    /// Each slab's S = H·W (padded rows × `s_cols`).
    s: Vec<amx::AlignedF32>,
    s_cols: usize,
    /// h, z1, z2 at hidden width, slab-major (see `GcnWeights::eval_slab`).
    act: [amx::AlignedF32; 3],
    /// The output, [nodes·batch, features].
    out: amx::AlignedF32,
    /// The tile path's operands.
    tiles: Option<TileScratch>,
}

/// Operands of the tile path.
struct TileScratch {
    /// The GCN input split for the tile unit.
    left_in: amx::Left,
    /// Hidden-width layer outputs split for the tile unit, alternating by
    /// step, one segment per slab.
    left: [amx::Left; 2],
    /// Per slab: one batch element's S as a right operand (nodes as rows),
    /// and Y = A·S (padded nodes × `s_cols`).
    parts: Vec<(amx::Right, amx::AlignedF32)>,
}

impl GcnWeights {
    /// Evaluation forward of x [nodes, batch, features] (node-major): returns the
    /// output in the same layout. With `threads` = 2 every layer's output columns
    /// are cut into two slabs that this thread and a helper thread claim as they
    /// go: if the helper is slow to start or loses its core, this thread does
    /// the rest. With `tiles` (and [`unit::amx_available`]) the products run on the
    /// AMX tile unit (see `amx.rs`), otherwise on the vector units.
    ///
    /// `unit` is the unit of bf16 products (`Unit::F32`: f32 products): on the
    /// tile path `Unit::Amx` keeps only the hi parts of the split operands; on
    /// the vector path the products run on `unit` (see `bf16.rs`).
    pub(crate) fn eval_forward(
        &self,
        x: &[f32],
        batch: usize,
        threads: usize,
        tiles: bool,
        unit: Unit,
    ) -> Vec<f32> {
        let (n, fx) = (self.nodes, self.features());
        assert_eq!(x.len(), n * batch * fx, "GCN input size");
        let slabs = if threads.clamp(1, 2) == 1 { 1 } else { SLABS };
        // bf16 products forced onto AVX512-BF16 take the vector path.
        let tiles = tiles && unit::amx_available() && unit != Unit::Avx512Bf16;
        let rows = n * batch;
        let layers = tiles.then(|| {
            self.tiles.get_or_init(|| {
                self.layers
                    .iter()
                    .map(|l| TileLayer {
                        w: amx::Right::of(&l.w, l.fin, l.fout),
                        a: amx::Left::of(&l.a, n, n),
                    })
                    .collect()
            })
        });
        let taken = {
            let mut pool = self.eval_scratch.lock().unwrap();
            pool.iter()
                .position(|t| (t.batch, t.slabs, t.tiles.is_some()) == (batch, slabs, tiles))
                .map(|i| pool.swap_remove(i))
        };
        let mut sc = taken.unwrap_or_else(|| self.new_scratch(batch, slabs, tiles));
        let [h, z1, z2] = &mut sc.act;
        let act = [h.as_mut_ptr(), z1.as_mut_ptr(), z2.as_mut_ptr()];
        let tile_plan = match (&mut sc.tiles, layers) {
            (Some(t), Some(layers)) => {
                // SAFETY: x holds rows × fx values; the scratch is ours alone.
                unsafe { t.left_in.writer().fill(x.as_ptr(), fx, rows, 0, fx) };
                Some(TilePlan {
                    layers,
                    left_in: t.left_in.view(),
                    left: [t.left[0].writer(), t.left[1].writer()],
                    parts: t
                        .parts
                        .iter_mut()
                        .map(|p| (p.0.writer(), p.1.as_mut_ptr()))
                        .collect(),
                })
            }
            _ => None,
        };
        let plan = EvalPlan {
            x: x.as_ptr(),
            act,
            out: sc.out.as_mut_ptr(),
            s: sc.s.iter_mut().map(|s| s.as_mut_ptr()).collect(),
            s_cols: sc.s_cols,
            batch,
            slabs,
            next: AtomicUsize::new(0),
            done: AtomicUsize::new(0),
            failed: AtomicBool::new(false),
            tiles: tile_plan,
            unit,
        };
        self.run_plan(&plan);
        drop(plan);
        let out = sc.out.as_slice().to_vec();
        let mut pool = self.eval_scratch.lock().unwrap();
        // Two kept: a streaming predictor's batch 1 and an evaluation's batch
        // size (its last, smaller batch then pushes out the oldest).
        if pool.len() >= 2 {
            pool.remove(0);
        }
        pool.push(sc);
        out
    }

    /// Blocks of `width` columns (in units of [`amx::BLOCK`]) of one slab.
    fn slab_blocks(width: usize, slab: usize, slabs: usize) -> (usize, usize) {
        let blocks = amx::pad(width) / amx::BLOCK;
        (slab * blocks / slabs, (slab + 1) * blocks / slabs)
    }

    fn new_scratch(&self, batch: usize, slabs: usize, tiles: bool) -> EvalScratch {
        let (n, fx, hidden) = (self.nodes, self.features(), self.layers[0].fout);
        let rows = n * batch;
        // Each slab's widest column range over the hidden and the output layers.
        let s_cols = (0..slabs)
            .flat_map(|s| [hidden, fx].map(|w| Self::slab_blocks(w, s, slabs)))
            .map(|(j0, j1)| (j1 - j0) * amx::BLOCK)
            .max()
            .unwrap()
            .max(amx::BLOCK);
        let starts: Vec<usize> = (0..slabs)
            .map(|s| Self::slab_blocks(hidden, s, slabs))
            .filter(|(j0, j1)| j0 < j1)
            .map(|(j0, _)| j0 * amx::BLOCK)
            .collect();
        EvalScratch {
            batch,
            slabs,
            s: (0..slabs)
                .map(|_| amx::AlignedF32::zeros(amx::pad(rows) * s_cols))
                .collect(),
            s_cols,
            act: [0; 3].map(|_| amx::AlignedF32::zeros(rows * amx::pad(hidden))),
            out: amx::AlignedF32::zeros(rows * fx),
            tiles: tiles.then(|| TileScratch {
                left_in: amx::Left::zeros(rows, fx),
                left: [0; 2].map(|_| amx::Left::segmented(rows, hidden, &starts)),
                parts: (0..slabs)
                    .map(|_| {
                        (
                            amx::Right::zeros(n, s_cols),
                            amx::AlignedF32::zeros(amx::pad(n) * s_cols),
                        )
                    })
                    .collect(),
            }),
        }
    }

    /// Run a plan's steps on this thread, and on the helper thread too when
    /// the plan has more than one slab per step.
    fn run_plan(&self, plan: &EvalPlan) {
        if plan.slabs == 1 {
            // SAFETY: one thread owns every buffer.
            unsafe { self.eval_worker(plan) };
        } else {
            helper_pool().in_place_scope(|sc| {
                // SAFETY (both calls): slabs of one step write disjoint columns,
                // and a step starts only once every slab of the previous one is done.
                sc.spawn(move |_| unsafe { self.eval_worker(plan) });
                unsafe { self.eval_worker(plan) };
            });
        }
    }

    /// Claim and run slabs until none is left. Step k runs layer k: the input
    /// layer, two per residual block, then the output layer.
    ///
    /// # Safety
    /// `p`'s buffers as allocated by `eval_forward`; all workers share `p`.
    unsafe fn eval_worker(&self, p: &EvalPlan) {
        /// Marks the plan failed when this worker unwinds.
        struct OnPanic<'a>(&'a AtomicBool);
        impl Drop for OnPanic<'_> {
            fn drop(&mut self) {
                if std::thread::panicking() {
                    self.0.store(true, Ordering::Release);
                }
            }
        }
        let _guard = OnPanic(&p.failed);
        let total = self.layers.len() * p.slabs;
        loop {
            let claim = p.next.fetch_add(1, Ordering::AcqRel);
            if claim >= total {
                return;
            }
            let (k, slab) = (claim / p.slabs, claim % p.slabs);
            // Wait until every slab of the previous step is written.
            let mut spins = 0u32;
            while p.done.load(Ordering::Acquire) < k * p.slabs {
                if p.failed.load(Ordering::Acquire) {
                    return;
                }
                if spins < 1 << 12 {
                    std::hint::spin_loop();
                    spins += 1;
                } else {
                    std::thread::yield_now();
                }
            }
            self.eval_slab(p, k, slab);
            p.done.fetch_add(1, Ordering::AcqRel);
        }
    }

    /// One slab (a range of output columns) of step k.
    ///
    /// Hidden-width activations are kept slab-major: each slab's columns are a
    /// row-major block of their own (row stride the slab's padded width), so
    /// the two threads never write into the same stretch of memory. (Written
    /// row-interleaved, each core's prefetchers pull the other's freshly
    /// written lines back and forth: two threads were slower than one.)
    ///
    /// # Safety
    /// As [`GcnWeights::eval_worker`].
    unsafe fn eval_slab(&self, p: &EvalPlan, k: usize, slab: usize) {
        #[cfg(test)]
        if slab == 0 && k == self.panic_at_step.load(Ordering::Relaxed) {
            panic!("a failing slab (test)");
        }
        let (n, batch) = (self.nodes, p.batch);
        let rows = n * batch;
        let last = k + 1 == self.layers.len();
        let l = &self.layers[k];
        let (fin, fo) = (l.fin, l.fout);
        let (j0, j1) = Self::slab_blocks(fo, slab, p.slabs);
        if j0 == j1 {
            return;
        }
        let (c0, c1) = (j0 * amx::BLOCK, (j1 * amx::BLOCK).min(fo));
        let width = (j1 - j0) * amx::BLOCK;
        let [h, z1, z2] = p.act;
        // The layer's input (h, or z1 inside a block) and output, and where
        // this slab's output columns go.
        let (input, output) = match k {
            0 => (None, h),
            _ if last => (Some(h), p.out),
            k if k % 2 == 1 => (Some(h), z1),
            _ => (Some(z1), z2),
        };
        let (dst, dst_rs) = if last {
            (p.out.add(c0), fo)
        } else {
            (output.add(rows * c0), width)
        };
        let (s, s_cols) = (p.s[slab], p.s_cols);
        let a_rows = |bi: usize| (s.add(bi * s_cols), batch * s_cols);
        match &p.tiles {
            Some(t) => {
                // S = H·W, then per batch element Y = A·S with S's rows (nodes)
                // as the right operand.
                let tl = &t.layers[k];
                let h_split = if k == 0 {
                    t.left_in
                } else {
                    t.left[(k - 1) % 2].view()
                };
                let row_blocks = 0..amx::pad(rows) / amx::BLOCK;
                let hi_only = p.unit == Unit::Amx;
                amx::matmul(s, s_cols, h_split, tl.w.view(), row_blocks, j0..j1, hi_only);
                let (s_right, y) = t.parts[slab];
                for bi in 0..batch {
                    let (sb, sb_rs) = a_rows(bi);
                    s_right.fill(sb, sb_rs, n, 0, width);
                    let node_blocks = 0..amx::pad(n) / amx::BLOCK;
                    amx::matmul(
                        y,
                        s_cols,
                        tl.a.view(),
                        s_right.view(),
                        node_blocks,
                        0..j1 - j0,
                        hi_only,
                    );
                    // Batch norm + tanh straight out of Y (no copy first).
                    for ni in 0..n {
                        let src = std::slice::from_raw_parts(y.add(ni * s_cols), c1 - c0);
                        let out = dst.add((ni * batch + bi) * dst_rs);
                        let out = std::slice::from_raw_parts_mut(out, c1 - c0);
                        match &l.bn {
                            Some(bn) => {
                                let at = ni * fo + c0..ni * fo + c1;
                                ops::affine_tanh_into(
                                    src,
                                    out,
                                    &bn.scale[at.clone()],
                                    &bn.shift[at],
                                );
                            }
                            None => out.copy_from_slice(src),
                        }
                    }
                }
            }
            None => {
                // S = H·W over the input's slab-major segments, then Y = A·S.
                let w_cols = |r0: usize, r1: usize| {
                    RawMat::raw(l.w.as_ptr().add(r0 * fo + c0), r1 - r0, c1 - c0, fo)
                };
                match input {
                    None => {
                        let xv = RawMat::raw(p.x, rows, fin, fin);
                        crate::kernels::bf16::gemm_raw(
                            p.unit,
                            s,
                            s_cols,
                            false,
                            xv,
                            w_cols(0, fin),
                        );
                    }
                    Some(buf) => {
                        for g in 0..p.slabs {
                            let (g0, g1) = Self::slab_blocks(fin, g, p.slabs);
                            let (r0, r1) = (g0 * amx::BLOCK, (g1 * amx::BLOCK).min(fin));
                            if r0 >= r1 {
                                continue;
                            }
                            let hv = RawMat::raw(
                                buf.add(rows * r0),
                                rows,
                                r1 - r0,
                                (g1 - g0) * amx::BLOCK,
                            );
                            crate::kernels::bf16::gemm_raw(
                                p.unit,
                                s,
                                s_cols,
                                r0 > 0,
                                hv,
                                w_cols(r0, r1),
                            );
                        }
                    }
                }
                let av = RawMat::raw(l.a.as_ptr(), n, n, n);
                for bi in 0..batch {
                    let (sb, sb_rs) = a_rows(bi);
                    let sv = RawMat::raw(sb, n, c1 - c0, sb_rs);
                    let d = dst.add(bi * dst_rs);
                    crate::kernels::bf16::gemm_raw(p.unit, d, batch * dst_rs, false, av, sv);
                }
            }
        }
        let after = if last {
            After::AddInput
        } else if k > 0 && k.is_multiple_of(2) {
            After::AddInto(h.add(rows * c0))
        } else {
            After::Nothing
        };
        let normalised = p.tiles.is_some();
        self.finish_cols(p, l, dst, dst_rs, normalised, after, c0, c1);
        // This slab's columns of the next step's input are final: split them.
        if let (Some(t), false) = (&p.tiles, last) {
            let next = match after {
                After::AddInto(h) => h,
                _ => dst,
            };
            t.left[k % 2].fill(next, dst_rs, rows, c0, c1);
        }
    }

    /// Batch norm + tanh (unless `normalised`: already applied) and what
    /// follows the layer, on columns c0..c1 of its output, which hold A·H·W
    /// there: `dst` points at column c0 of row 0, rows `rs` apart (an `AddInto`
    /// target likewise).
    ///
    /// # Safety
    /// As [`GcnWeights::eval_worker`]; no other thread touches these columns.
    #[allow(clippy::too_many_arguments)]
    unsafe fn finish_cols(
        &self,
        p: &EvalPlan,
        l: &Layer,
        dst: *mut f32,
        rs: usize,
        normalised: bool,
        after: After,
        c0: usize,
        c1: usize,
    ) {
        let (n, batch, fo) = (self.nodes, p.batch, l.fout);
        let row = |r: usize| std::slice::from_raw_parts_mut(dst.add(r * rs), c1 - c0);
        if let (Some(bn), false) = (&l.bn, normalised) {
            for ni in 0..n {
                let sc = &bn.scale[ni * fo + c0..ni * fo + c1];
                let sh = &bn.shift[ni * fo + c0..ni * fo + c1];
                for bi in 0..batch {
                    ops::affine_tanh_inplace(row(ni * batch + bi), sc, sh);
                }
            }
        }
        match after {
            After::Nothing => {}
            After::AddInto(h) => {
                for r in 0..n * batch {
                    let hr = std::slice::from_raw_parts_mut(h.add(r * rs), c1 - c0);
                    hr.iter_mut().zip(row(r).iter()).for_each(|(h, z)| *h += z);
                }
            }
            After::AddInput => {
                for r in 0..n * batch {
                    let xr = std::slice::from_raw_parts(p.x.add(r * fo + c0), c1 - c0);
                    let o = row(r);
                    for ((o, &xv), &bias) in o.iter_mut().zip(xr).zip(&l.b[c0..c1]) {
                        *o += xv + bias;
                    }
                }
            }
        }
    }
}

/// The one persistent helper thread of evaluation forwards (a fresh thread per
/// call would pay for its start and for fresh packing buffers in gemm each time).
pub(crate) fn helper_pool() -> &'static rayon::ThreadPool {
    static POOL: std::sync::OnceLock<rayon::ThreadPool> = std::sync::OnceLock::new();
    POOL.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .thread_name(|_| "gcn-eval-helper".into())
            .build()
            .expect("starting the evaluation helper thread")
    })
}

/// Column slabs per layer when two threads share an evaluation forward.
const SLABS: usize = 2;

/// What follows a layer in the evaluation forward, on the same columns.
#[derive(Clone, Copy)]
enum After {
    Nothing,
    /// A residual block's end: add the output into this buffer (same layout).
    AddInto(*mut f32),
    /// The output layer: add the GCN input and the bias.
    AddInput,
}

/// The evaluation buffers (raw: workers write disjoint slabs of them) and the
/// slab counters the workers share.
struct EvalPlan<'a> {
    x: *const f32,
    /// h, z1, z2 (slab-major, see `GcnWeights::eval_slab`).
    act: [*mut f32; 3],
    out: *mut f32,
    /// Each slab's S = H·W, row stride `s_cols`.
    s: Vec<*mut f32>,
    s_cols: usize,
    batch: usize,
    slabs: usize,
    /// Next slab to claim (step · slabs + slab).
    next: AtomicUsize,
    /// Slabs finished.
    done: AtomicUsize,
    /// Set when a worker panicked: the other stops waiting for slabs that will
    /// never be finished (the panic then reaches the caller, not a hang).
    failed: AtomicBool,
    /// Products on the tile unit, with their buffers.
    tiles: Option<TilePlan<'a>>,
    /// The unit of bf16 products (`Unit::F32`: f32 products).
    unit: Unit,
}

/// The tile path's weights and raw buffers (see `TileScratch`).
struct TilePlan<'a> {
    layers: &'a [TileLayer],
    left_in: amx::LeftRef,
    left: [amx::LeftWriter; 2],
    /// Per slab: one batch element's S as a right operand, and Y = A·S.
    parts: Vec<(amx::RightWriter, *mut f32)>,
}

// SAFETY: workers only touch disjoint slabs between step boundaries (see eval_worker).
unsafe impl Sync for EvalPlan<'_> {}

#[cfg(test)]
mod tests {
    use super::super::{BnParams, GcnWeights, Layer};
    use super::Unit;

    fn layer(name: &str, n: usize, fin: usize, fout: usize, bn: bool) -> Layer {
        let fill = |len: usize, seed: usize| -> Vec<f32> {
            (0..len)
                .map(|i| (((i * 7919 + seed * 104729) % 1000) as f32 / 1000.0 - 0.5) * 0.1)
                .collect()
        };
        Layer {
            name: name.into(),
            fin,
            fout,
            w: fill(fin * fout, 1),
            a: fill(n * n, 2),
            b: fill(fout, 3),
            bn: bn.then(|| BnParams {
                gamma: vec![1.0; n * fout],
                beta: vec![0.0; n * fout],
                scale: vec![1.0; n * fout],
                shift: vec![0.0; n * fout],
            }),
        }
    }

    fn weights(n: usize, f: usize, hidden: usize) -> GcnWeights {
        let layers = vec![
            layer("in", n, f, hidden, true),
            layer("b0a", n, hidden, hidden, true),
            layer("b0b", n, hidden, hidden, true),
            layer("out", n, hidden, f, false),
        ];
        GcnWeights::new(n, 1, layers)
    }

    /// A worker that panics in the middle of a two-thread forward: the other one
    /// stops waiting for its slabs, and the panic reaches the caller (before the
    /// fix the survivor spun for ever).
    #[test]
    fn a_panicking_worker_is_an_error_not_a_hang() {
        let (n, f, hidden, batch) = (6, 40, 256, 3);
        let x: Vec<f32> = (0..n * batch * f).map(|i| (i % 13) as f32 * 0.01).collect();
        let good = weights(n, f, hidden).eval_forward(&x, batch, 2, false, Unit::F32);
        assert!(good.iter().all(|v| v.is_finite()));
        for step in 0..4 {
            let w = weights(n, f, hidden);
            w.panic_at_step
                .store(step, std::sync::atomic::Ordering::Relaxed);
            let x = x.clone();
            let (tx, rx) = std::sync::mpsc::channel();
            std::thread::spawn(move || {
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    w.eval_forward(&x, batch, 2, false, Unit::F32)
                }));
                let _ = tx.send(r.is_err());
            });
            let panicked = rx
                .recv_timeout(std::time::Duration::from_secs(120))
                .unwrap_or_else(|_| {
                    panic!("step {step}: the forward hung after a worker panicked")
                });
            assert!(panicked, "step {step}: the panic did not reach the caller");
        }
    }
}
