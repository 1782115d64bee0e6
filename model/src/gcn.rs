//! The residual graph network run as hand-scheduled kernels: the whole GCN
//! (input layer, residual blocks, output layer) is one node of candle's graph.
//!
//! Why: as stock candle ops, every one of its ~100 graph nodes costs a zeroed
//! gradient buffer, an accumulating add and a copy in backward, about a third of
//! a training step. Here the forward keeps what the backward needs in recycled
//! buffers, the backward is written out by hand (parameter gradients come back
//! through a side channel, see [`GcnGrads`]), and evaluation can split every
//! layer's output columns over two threads, which is what makes batch-1
//! prediction fast. The plain path in `net.rs` is the reference it is tested
//! against.
//!
//! Layout: activations are node-major `[nodes, batch, features]` row-major; a
//! layer computes S = H·W (as `[nodes·batch, fin] · [fin, fout]`), then
//! Y = A·S (as `[nodes, nodes] · [nodes, batch·fout]`), then batch norm, tanh
//! and dropout. Layer order: `gcn.in`, `gcn.b{s}.1`, `gcn.b{s}.2` …, `gcn.out`.

use crate::amx;
use crate::bf16::Unit;
use crate::ops::{self, BatchStats, Dropout};
use candle_core::{CpuStorage, Layout, Shape, Tensor};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

/// One graph convolution's parameters (row-major copies of the variables).
pub struct Layer {
    pub name: String,
    pub fin: usize,
    pub fout: usize,
    /// [fin, fout]
    pub w: Vec<f32>,
    /// [nodes, nodes]
    pub a: Vec<f32>,
    /// [fout]
    pub b: Vec<f32>,
    /// Batch norm that follows (all layers but the last).
    pub bn: Option<BnParams>,
}

pub struct BnParams {
    /// γ, β [nodes, fout].
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
    /// Evaluation-mode batch norm folded with the layer's bias:
    /// tanh(Y·scale + shift), Y = A·H·W without bias.
    pub scale: Vec<f32>,
    pub shift: Vec<f32>,
}

/// A snapshot of the GCN's parameters and running statistics.
pub struct GcnWeights {
    pub nodes: usize,
    pub stages: usize,
    /// Input layer, then two per block, then the output layer.
    pub layers: Vec<Layer>,
    /// The layers' W and A split for the tile unit (made on first use).
    pub tiles: std::sync::OnceLock<Vec<TileLayer>>,
    /// Evaluation buffers, kept between calls.
    pub eval_scratch: Mutex<Vec<EvalScratch>>,
}

impl GcnWeights {
    pub fn new(nodes: usize, stages: usize, layers: Vec<Layer>) -> GcnWeights {
        GcnWeights {
            nodes,
            stages,
            layers,
            tiles: Default::default(),
            eval_scratch: Default::default(),
        }
    }
}

/// One layer's W `[fin, fout]` and A `[nodes, nodes]` for the tile unit.
pub struct TileLayer {
    w: amx::Right,
    a: amx::Left,
}

/// Buffers of one evaluation forward at one batch size and slab count, kept
/// between calls (fresh ones would be page faults on every prediction).
pub struct EvalScratch {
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

/// Gradients of the GCN's parameters by variable name (`gcn.in.w`, `gcn.in.bn.gamma`, …).
#[derive(Default)]
pub struct GcnGrads {
    pub by_name: Vec<(String, Vec<f32>)>,
}

/// Buffers recycled between steps: fresh ones would be zeroed pages each time.
#[derive(Default)]
pub struct BufferPool {
    free: Mutex<Vec<Vec<f32>>>,
}

impl BufferPool {
    /// A buffer of `len` values with arbitrary (finite) contents.
    pub fn take(&self, len: usize) -> Vec<f32> {
        let mut free = self.free.lock().unwrap();
        if let Some(i) = free.iter().position(|v| v.len() == len) {
            return free.swap_remove(i);
        }
        drop(free);
        vec![0.0; len]
    }

    pub fn give(&self, v: Vec<f32>) {
        let mut free = self.free.lock().unwrap();
        // Bounded, oldest first out: sizes no longer used age out.
        if free.len() >= 256 {
            free.remove(0);
        }
        free.push(v);
    }
}

/// A strided matrix view (element (r, c) at `ptr + r·rs + c·cs`), borrowing the
/// memory it points into for `'a`.
#[derive(Clone, Copy)]
pub(crate) struct RawMat<'a> {
    pub(crate) ptr: *const f32,
    pub(crate) rows: usize,
    pub(crate) cols: usize,
    pub(crate) rs: usize,
    pub(crate) cs: usize,
    _borrow: std::marker::PhantomData<&'a [f32]>,
}

impl<'a> RawMat<'a> {
    /// Row-major view of `rows × cols` with row stride `rs`, starting at `s[offset]`.
    pub(crate) fn of(
        s: &'a [f32],
        offset: usize,
        rows: usize,
        cols: usize,
        rs: usize,
    ) -> RawMat<'a> {
        let m = RawMat {
            ptr: s[offset..].as_ptr(),
            rows,
            cols,
            rs,
            cs: 1,
            _borrow: std::marker::PhantomData,
        };
        assert!(offset + m.span() <= s.len(), "matrix view out of bounds");
        m
    }

    /// Row-major view over raw memory (rows may overlap other threads' columns).
    ///
    /// # Safety
    /// `ptr` must stay readable over the view's span while the view is used.
    pub(crate) unsafe fn raw(ptr: *const f32, rows: usize, cols: usize, rs: usize) -> RawMat<'a> {
        RawMat {
            ptr,
            rows,
            cols,
            rs,
            cs: 1,
            _borrow: std::marker::PhantomData,
        }
    }

    pub(crate) fn t(self) -> RawMat<'a> {
        RawMat {
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
            ..self
        }
    }

    fn span(&self) -> usize {
        if self.rows == 0 || self.cols == 0 {
            0
        } else {
            (self.rows - 1) * self.rs + (self.cols - 1) * self.cs + 1
        }
    }
}

/// dst (rows × cols, row stride `dst_rs`) = [dst +] a·b, single-threaded.
///
/// # Safety
/// `a` and `b` must point to readable memory covering their spans, `dst` to
/// `(a.rows − 1)·dst_rs + b.cols` writable values that nothing else accesses
/// during the call, and `dst_rs ≥ b.cols`.
pub(crate) unsafe fn gemm_raw(
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    a: RawMat,
    b: RawMat,
) {
    assert_eq!(a.cols, b.rows, "matmul inner dimensions");
    assert!(dst_rs >= b.cols);
    if a.rows == 0 || b.cols == 0 {
        return;
    }
    gemm::gemm(
        a.rows,
        b.cols,
        a.cols,
        dst,
        1,
        dst_rs as isize,
        accumulate,
        a.ptr,
        a.cs as isize,
        a.rs as isize,
        b.ptr,
        b.cs as isize,
        b.rs as isize,
        1.0f32,
        1.0f32,
        false,
        false,
        false,
        gemm::Parallelism::None,
    );
}

impl GcnWeights {
    fn out_layer(&self) -> &Layer {
        self.layers.last().unwrap()
    }

    /// Input features of the GCN (2·dct_n).
    pub fn features(&self) -> usize {
        self.layers[0].fin
    }

    /// Evaluation forward of x [nodes, batch, features] (node-major): returns the
    /// output in the same layout. With `threads` = 2 every layer's output columns
    /// are cut into two slabs that this thread and a helper thread claim as they
    /// go: if the helper is slow to start or loses its core, this thread does
    /// the rest. With `tiles` (and [`amx::available`]) the products run on the
    /// AMX tile unit (see `amx.rs`), otherwise on the vector units.
    ///
    /// `unit` is the unit of bf16 products (`Unit::F32`: f32 products): on the
    /// tile path `Unit::Amx` keeps only the hi parts of the split operands; on
    /// the vector path the products run on `unit` (see `bf16.rs`).
    pub fn eval_forward(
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
        let tiles = tiles && amx::available() && unit != Unit::Avx512Bf16;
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
                        crate::bf16::gemm_raw(p.unit, s, s_cols, false, xv, w_cols(0, fin));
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
                            crate::bf16::gemm_raw(p.unit, s, s_cols, r0 > 0, hv, w_cols(r0, r1));
                        }
                    }
                }
                let av = RawMat::raw(l.a.as_ptr(), n, n, n);
                for bi in 0..batch {
                    let (sb, sb_rs) = a_rows(bi);
                    let sv = RawMat::raw(sb, n, c1 - c0, sb_rs);
                    let d = dst.add(bi * dst_rs);
                    crate::bf16::gemm_raw(p.unit, d, batch * dst_rs, false, av, sv);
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

/// Per batch-norm layer: S = H·W and Y = A·S (bias left out: batch norm's
/// mean subtraction cancels it), and the batch mean and 1/σ of Y.
#[derive(Default)]
struct BnSaved {
    s: Vec<Vec<f32>>,
    y: Vec<Vec<f32>>,
    mean: Vec<Vec<f32>>,
    inv_std: Vec<Vec<f32>>,
}

/// What the training forward keeps for the backward.
struct Saved {
    batch: usize,
    /// GCN input [N, B, fx].
    x: Vec<f32>,
    bn: BnSaved,
    /// ys[0] = input layer's output, ys[s + 1] = block s's output.
    ys: Vec<Vec<f32>>,
    /// Output of block s's first layer.
    z1: Vec<Vec<f32>>,
    /// The output layer's S.
    s_out: Vec<f32>,
}

/// Training-mode GCN as one candle op on x [N, B, fx] → [N, B, fx].
pub struct GcnTrain {
    pub weights: Arc<GcnWeights>,
    pub pool: Arc<BufferPool>,
    pub p: f32,
    pub seed: u64,
    pub batch_offset: usize,
    /// Batch statistics per batch-norm layer (y + bias, as the reference sees them).
    pub stats_out: Arc<Mutex<Vec<BatchStats>>>,
    /// Parameter gradients, filled by the backward pass.
    pub grads_out: Arc<Mutex<Option<GcnGrads>>>,
    /// The unit of the matrix products (`Unit::F32`: f32 operands; otherwise
    /// bf16 operands, f32 accumulation, see `bf16.rs`).
    pub unit: Unit,
    saved: Mutex<Option<Saved>>,
}

impl GcnTrain {
    pub fn new(
        weights: Arc<GcnWeights>,
        pool: Arc<BufferPool>,
        p: f32,
        seed: u64,
        batch_offset: usize,
    ) -> GcnTrain {
        GcnTrain {
            weights,
            pool,
            p,
            seed,
            batch_offset,
            stats_out: Arc::new(Mutex::new(Vec::new())),
            grads_out: Arc::new(Mutex::new(None)),
            unit: Unit::F32,
            saved: Mutex::new(None),
        }
    }

    /// A product on this op's unit (see `bf16::gemm_into`).
    fn mm(&self, dst: &mut [f32], dst_rs: usize, accumulate: bool, a: RawMat, b: RawMat) {
        crate::bf16::gemm_into(self.unit, dst, dst_rs, accumulate, a, b)
    }

    fn dropout(&self, layer: usize) -> Dropout {
        Dropout {
            p: self.p,
            seed: crate::rng::mix(self.seed, layer as u64) as u32,
            batch_offset: self.batch_offset,
        }
    }

    /// Forward of one batch-norm layer: returns its output; fills s, y, mean, inv_std.
    fn layer_fwd(&self, li: usize, inp: &[f32], batch: usize, sv: &mut BnSaved) -> Vec<f32> {
        let w = &self.weights;
        let l = &w.layers[li];
        let bn = l.bn.as_ref().unwrap();
        let (n, fo) = (w.nodes, l.fout);
        let len = n * batch * fo;
        let mut s = self.pool.take(len);
        self.mm(
            &mut s,
            fo,
            false,
            RawMat::of(inp, 0, n * batch, l.fin, l.fin),
            RawMat::of(&l.w, 0, l.fin, fo, fo),
        );
        let mut y = self.pool.take(len);
        self.mm(
            &mut y,
            batch * fo,
            false,
            RawMat::of(&l.a, 0, n, n, n),
            RawMat::of(&s, 0, n, batch * fo, batch * fo),
        );
        let (mean, inv_std, var) = ops::batch_stats(&y, n, batch, fo);
        let d = self.dropout(li);
        let (thr, sc) = (d.threshold(), d.scale());
        let mut out = self.pool.take(len);
        for ni in 0..n {
            let r = ni * fo..(ni + 1) * fo;
            for bi in 0..batch {
                let o = (ni * batch + bi) * fo;
                ops::bn_fwd_row(
                    &y[o..o + fo],
                    &mut out[o..o + fo],
                    &mean[r.clone()],
                    &inv_std[r.clone()],
                    &bn.gamma[r.clone()],
                    &bn.beta[r.clone()],
                    d.seed,
                    d.index(bi, ni, 0, n, fo),
                    thr,
                    sc,
                );
            }
        }
        // The running statistics follow y + bias (the reference adds the bias
        // before batch norm); the variance is unchanged by it.
        let mut m_ref = mean.clone();
        for (i, m) in m_ref.iter_mut().enumerate() {
            *m += l.b[i % fo];
        }
        self.stats_out.lock().unwrap().push(BatchStats {
            mean: m_ref,
            var,
            count: batch,
        });
        sv.s.push(s);
        sv.y.push(y);
        sv.mean.push(mean);
        sv.inv_std.push(inv_std);
        out
    }

    /// Backward of batch-norm layer `li` given d(output); returns d(input) and
    /// pushes the layer's parameter gradients.
    fn layer_bwd(
        &self,
        li: usize,
        inp: &[f32],
        g_out: &[f32],
        sv: &Saved,
        grads: &mut Vec<(String, Vec<f32>)>,
    ) -> Vec<f32> {
        let w = &self.weights;
        let l = &w.layers[li];
        let bn = l.bn.as_ref().unwrap();
        let (n, fo, batch) = (w.nodes, l.fout, sv.batch);
        let len = n * batch * fo;
        let (y, mean, inv_std) = (&sv.bn.y[li], &sv.bn.mean[li], &sv.bn.inv_std[li]);
        let d = self.dropout(li);
        let (thr, sc) = (d.threshold(), d.scale());
        let mut gz = self.pool.take(len);
        let mut xh = self.pool.take(len);
        let mut g_gamma = vec![0f32; n * fo];
        let mut g_beta = vec![0f32; n * fo];
        for ni in 0..n {
            let r = ni * fo..(ni + 1) * fo;
            let (ga, gb) = (&mut g_gamma[r.clone()], &mut g_beta[r.clone()]);
            for bi in 0..batch {
                let o = (ni * batch + bi) * fo;
                ops::bn_bwd_row(
                    &y[o..o + fo],
                    &g_out[o..o + fo],
                    &mut xh[o..o + fo],
                    &mut gz[o..o + fo],
                    ga,
                    gb,
                    &mean[r.clone()],
                    &inv_std[r.clone()],
                    &bn.gamma[r.clone()],
                    &bn.beta[r.clone()],
                    d.seed,
                    d.index(bi, ni, 0, n, fo),
                    thr,
                    sc,
                );
            }
        }
        let inv_b = 1.0 / batch as f32;
        let mut gy = self.pool.take(len);
        for ni in 0..n {
            let r = ni * fo..(ni + 1) * fo;
            for bi in 0..batch {
                let o = (ni * batch + bi) * fo;
                ops::bn_bwd_input_row(
                    &mut gy[o..o + fo],
                    &gz[o..o + fo],
                    &xh[o..o + fo],
                    &inv_std[r.clone()],
                    &bn.gamma[r.clone()],
                    &g_gamma[r.clone()],
                    &g_beta[r.clone()],
                    inv_b,
                );
            }
        }
        self.pool.give(gz);
        self.pool.give(xh);
        let g_in = self.conv_bwd(l, inp, &sv.bn.s[li], &gy, batch, grads);
        self.pool.give(gy);
        grads.push((format!("{}.b", l.name), vec![0.0; fo]));
        grads.push((format!("{}.bn.gamma", l.name), g_gamma));
        grads.push((format!("{}.bn.beta", l.name), g_beta));
        g_in
    }

    /// Backward of Y = A·(H·W) given dY: pushes dW and dA, returns dH.
    fn conv_bwd(
        &self,
        l: &Layer,
        inp: &[f32],
        s: &[f32],
        gy: &[f32],
        batch: usize,
        grads: &mut Vec<(String, Vec<f32>)>,
    ) -> Vec<f32> {
        let n = self.weights.nodes;
        let (fin, fo) = (l.fin, l.fout);
        let bf = batch * fo;
        // dS = Aᵀ·dY over [N, B·F].
        let mut gs = self.pool.take(n * bf);
        self.mm(
            &mut gs,
            bf,
            false,
            RawMat::of(&l.a, 0, n, n, n).t(),
            RawMat::of(gy, 0, n, bf, bf),
        );
        // dA = dY·Sᵀ.
        let mut ga = vec![0f32; n * n];
        self.mm(
            &mut ga,
            n,
            false,
            RawMat::of(gy, 0, n, bf, bf),
            RawMat::of(s, 0, n, bf, bf).t(),
        );
        // dW = Hᵀ·dS over [N·B, ·].
        let mut gw = vec![0f32; fin * fo];
        self.mm(
            &mut gw,
            fo,
            false,
            RawMat::of(inp, 0, n * batch, fin, fin).t(),
            RawMat::of(&gs, 0, n * batch, fo, fo),
        );
        // dH = dS·Wᵀ.
        let mut gh = self.pool.take(n * batch * fin);
        self.mm(
            &mut gh,
            fin,
            false,
            RawMat::of(&gs, 0, n * batch, fo, fo),
            RawMat::of(&l.w, 0, fin, fo, fo).t(),
        );
        self.pool.give(gs);
        grads.push((format!("{}.w", l.name), gw));
        grads.push((format!("{}.a", l.name), ga));
        gh
    }
}

fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [f32]> {
    let v = match s {
        CpuStorage::F32(v) => v,
        _ => candle_core::bail!("gcn: expected f32"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("gcn: expected a contiguous input"),
    }
}

impl candle_core::CustomOp1 for GcnTrain {
    fn name(&self) -> &'static str {
        "gcn-train"
    }

    fn cpu_fwd(&self, st: &CpuStorage, lay: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (n, batch, fx) = lay.shape().dims3()?;
        let w = &self.weights;
        if n != w.nodes || fx != w.features() {
            candle_core::bail!(
                "gcn: input [{n}, {batch}, {fx}] does not fit {} nodes × {} features",
                w.nodes,
                w.features()
            );
        }
        let x = f32_slice(st, lay)?.to_vec();
        let mut sv = Saved {
            batch,
            x: Vec::new(),
            bn: BnSaved::default(),
            ys: vec![],
            z1: vec![],
            s_out: vec![],
        };
        self.stats_out.lock().unwrap().clear();
        let y0 = self.layer_fwd(0, &x, batch, &mut sv.bn);
        sv.ys.push(y0);
        for s in 0..w.stages {
            let z1 = self.layer_fwd(1 + 2 * s, &sv.ys[s], batch, &mut sv.bn);
            let mut z2 = self.layer_fwd(2 + 2 * s, &z1, batch, &mut sv.bn);
            z2.iter_mut().zip(&sv.ys[s]).for_each(|(z, y)| *z += y);
            sv.z1.push(z1);
            sv.ys.push(z2);
        }
        let lo = w.out_layer();
        let last = &sv.ys[w.stages];
        let mut s_out = self.pool.take(n * batch * fx);
        self.mm(
            &mut s_out,
            fx,
            false,
            RawMat::of(last, 0, n * batch, lo.fin, lo.fin),
            RawMat::of(&lo.w, 0, lo.fin, fx, fx),
        );
        let mut out = vec![0f32; n * batch * fx];
        self.mm(
            &mut out,
            batch * fx,
            false,
            RawMat::of(&lo.a, 0, n, n, n),
            RawMat::of(&s_out, 0, n, batch * fx, batch * fx),
        );
        for (r, row) in out.chunks_mut(fx).enumerate() {
            let xr = &x[r * fx..(r + 1) * fx];
            for ((o, &xv), &bias) in row.iter_mut().zip(xr).zip(&lo.b) {
                *o += xv + bias;
            }
        }
        sv.s_out = s_out;
        sv.x = x;
        *self.saved.lock().unwrap() = Some(sv);
        Ok((CpuStorage::F32(out), lay.shape().clone()))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let sv = self
            .saved
            .lock()
            .unwrap()
            .take()
            .ok_or_else(|| candle_core::Error::Msg("gcn: backward without forward".into()))?;
        let w = &self.weights;
        let (n, batch, fx) = grad.dims3()?;
        let g = grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let mut grads = Vec::new();
        // out = A·(y·W) + b + x.
        let lo = w.out_layer();
        let mut gb = vec![0f32; fx];
        for row in g.chunks(fx) {
            gb.iter_mut().zip(row).for_each(|(a, v)| *a += v);
        }
        let mut gy = self.conv_bwd(lo, &sv.ys[w.stages], &sv.s_out, &g, batch, &mut grads);
        grads.push((format!("{}.b", lo.name), gb));
        for s in (0..w.stages).rev() {
            // ys[s+1] = z2 + ys[s]: d(z2) = d(ys[s] via skip) = gy.
            let g_z1 = self.layer_bwd(2 + 2 * s, &sv.z1[s], &gy, &sv, &mut grads);
            let g_y = self.layer_bwd(1 + 2 * s, &sv.ys[s], &g_z1, &sv, &mut grads);
            self.pool.give(g_z1);
            gy.iter_mut().zip(&g_y).for_each(|(a, b)| *a += b);
            self.pool.give(g_y);
        }
        let g_in = self.layer_bwd(0, &sv.x, &gy, &sv, &mut grads);
        self.pool.give(gy);
        let mut gx = g;
        gx.iter_mut().zip(&g_in).for_each(|(a, b)| *a += b);
        self.pool.give(g_in);
        for v in sv.bn.s.into_iter().chain(sv.bn.y).chain(sv.ys).chain(sv.z1) {
            self.pool.give(v);
        }
        self.pool.give(sv.s_out);
        *self.grads_out.lock().unwrap() = Some(GcnGrads { by_name: grads });
        Ok(Some(Tensor::from_vec(gx, (n, batch, fx), grad.device())?))
    }
}
