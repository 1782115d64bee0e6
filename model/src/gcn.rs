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
    /// Evaluation buffers of the tile path, kept between calls (fresh ones
    /// would be page faults on every prediction).
    pub tile_scratch: Mutex<Vec<TileScratch>>,
}

impl GcnWeights {
    pub fn new(nodes: usize, stages: usize, layers: Vec<Layer>) -> GcnWeights {
        GcnWeights {
            nodes,
            stages,
            layers,
            tiles: Default::default(),
            tile_scratch: Default::default(),
        }
    }
}

/// One layer's W `[fin, fout]` and A `[nodes, nodes]` for the tile unit.
pub struct TileLayer {
    w: amx::Right,
    a: amx::Left,
}

/// Buffers of one tile-path evaluation at one batch size and slab count.
pub struct TileScratch {
    batch: usize,
    slabs: usize,
    /// The GCN input split for the tile unit.
    left_in: amx::Left,
    /// Hidden-width layer outputs split for the tile unit, alternating by
    /// step, one segment per slab.
    left: [amx::Left; 2],
    /// Each slab's own S, right operand and Y.
    parts: Vec<SlabScratch>,
    /// h, z1, z2 at hidden width, slab-major (see `GcnWeights::tile_slab`).
    act: [amx::AlignedF32; 3],
    /// The output, [nodes·batch, features].
    out: amx::AlignedF32,
}

/// One slab's scratch: S = H·W (padded rows × `cols`), one batch element's S
/// as the right operand of A·S, and Y = A·S (padded nodes × `cols`).
struct SlabScratch {
    s: amx::AlignedF32,
    s_right: amx::Right,
    y: amx::AlignedF32,
    cols: usize,
}

impl TileScratch {
    fn new(n: usize, batch: usize, slabs: usize, hidden: usize, fx: usize) -> TileScratch {
        let rows = n * batch;
        let starts: Vec<usize> = (0..slabs)
            .map(|s| GcnWeights::slab_blocks(hidden, s, slabs))
            .filter(|(j0, j1)| j0 < j1)
            .map(|(j0, _)| j0 * amx::BLOCK)
            .collect();
        let parts = (0..slabs)
            .map(|s| {
                let widest = [hidden, fx]
                    .iter()
                    .map(|&w| {
                        let (j0, j1) = GcnWeights::slab_blocks(w, s, slabs);
                        (j1 - j0) * amx::BLOCK
                    })
                    .max()
                    .unwrap()
                    .max(amx::BLOCK);
                SlabScratch {
                    s: amx::AlignedF32::zeros(amx::pad(rows) * widest),
                    s_right: amx::Right::zeros(n, widest),
                    y: amx::AlignedF32::zeros(amx::pad(n) * widest),
                    cols: widest,
                }
            })
            .collect();
        TileScratch {
            batch,
            slabs,
            left_in: amx::Left::zeros(rows, fx),
            left: [0; 2].map(|_| amx::Left::segmented(rows, hidden, &starts)),
            parts,
            act: [0; 3].map(|_| amx::AlignedF32::zeros(rows * amx::pad(hidden))),
            out: amx::AlignedF32::zeros(rows * fx),
        }
    }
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
    ptr: *const f32,
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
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
    unsafe fn raw(ptr: *const f32, rows: usize, cols: usize, rs: usize) -> RawMat<'a> {
        RawMat {
            ptr,
            rows,
            cols,
            rs,
            cs: 1,
            _borrow: std::marker::PhantomData,
        }
    }

    fn t(self) -> RawMat<'a> {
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
unsafe fn gemm_raw(dst: *mut f32, dst_rs: usize, accumulate: bool, a: RawMat, b: RawMat) {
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

/// Safe form of [`gemm_raw`] for a whole destination slice.
pub(crate) fn gemm_into(dst: &mut [f32], dst_rs: usize, accumulate: bool, a: RawMat, b: RawMat) {
    if a.rows > 0 && b.cols > 0 {
        assert!(
            (a.rows - 1) * dst_rs + b.cols <= dst.len(),
            "matmul output out of bounds"
        );
    }
    // SAFETY: the views were bounds-checked when made from live slices that the
    // caller still borrows; dst is an exclusive borrow of the checked size.
    unsafe { gemm_raw(dst.as_mut_ptr(), dst_rs, accumulate, a, b) }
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
    /// are cut into slabs that this thread and a helper thread claim as they go:
    /// if the helper is slow to start or loses its core, this thread does the rest.
    /// With `tiles` (and [`amx::available`]) the products run on the AMX tile
    /// unit (see `amx.rs`); otherwise on the vector units.
    pub fn eval_forward(&self, x: &[f32], batch: usize, threads: usize, tiles: bool) -> Vec<f32> {
        let n = self.nodes;
        let fx = self.features();
        assert_eq!(x.len(), n * batch * fx, "GCN input size");
        let slabs = if threads.clamp(1, 2) == 1 { 1 } else { SLABS };
        if tiles && amx::available() {
            return self.eval_forward_tiles(x, batch, slabs);
        }
        let hidden = self.layers[0].fout;
        let len = n * batch * hidden;
        // S of the output layer is fx wide, which may exceed the hidden width.
        let mut bufs = [len, len, len, n * batch * hidden.max(fx)].map(amx::AlignedF32::zeros);
        let mut out = amx::AlignedF32::zeros(n * batch * fx);
        let plan = EvalPlan {
            x: x.as_ptr(),
            h: bufs[0].as_mut_ptr(),
            z1: bufs[1].as_mut_ptr(),
            z2: bufs[2].as_mut_ptr(),
            s: bufs[3].as_mut_ptr(),
            out: out.as_mut_ptr(),
            batch,
            slabs,
            next: AtomicUsize::new(0),
            done: AtomicUsize::new(0),
            tiles: None,
        };
        self.run_plan(&plan);
        drop(bufs);
        out.as_slice().to_vec()
    }

    /// Blocks of `width` columns (in units of [`amx::BLOCK`]) of one slab.
    fn slab_blocks(width: usize, slab: usize, slabs: usize) -> (usize, usize) {
        let blocks = amx::pad(width) / amx::BLOCK;
        (slab * blocks / slabs, (slab + 1) * blocks / slabs)
    }

    /// [`GcnWeights::eval_forward`] with every product on the tile unit.
    fn eval_forward_tiles(&self, x: &[f32], batch: usize, slabs: usize) -> Vec<f32> {
        let (n, fx) = (self.nodes, self.features());
        let hidden = self.layers[0].fout;
        let rows = n * batch;
        let layers = self.tiles.get_or_init(|| {
            self.layers
                .iter()
                .map(|l| TileLayer {
                    w: amx::Right::of(&l.w, l.fin, l.fout),
                    a: amx::Left::of(&l.a, n, n),
                })
                .collect()
        });
        let taken = {
            let mut pool = self.tile_scratch.lock().unwrap();
            pool.iter()
                .position(|t| t.batch == batch && t.slabs == slabs)
                .map(|i| pool.swap_remove(i))
        };
        let mut sc = taken.unwrap_or_else(|| TileScratch::new(n, batch, slabs, hidden, fx));
        // SAFETY: x holds rows × fx values; the scratch is ours alone.
        unsafe { sc.left_in.writer().fill(x.as_ptr(), fx, rows, 0, fx) };
        let [h, z1, z2] = &mut sc.act;
        let act = [h.as_mut_ptr(), z1.as_mut_ptr(), z2.as_mut_ptr()];
        let parts = sc
            .parts
            .iter_mut()
            .map(|p| SlabPlan {
                s: p.s.as_mut_ptr(),
                s_right: p.s_right.writer(),
                y: p.y.as_mut_ptr(),
                cols: p.cols,
            })
            .collect();
        let plan = EvalPlan {
            x: x.as_ptr(),
            h: act[0],
            z1: act[1],
            z2: act[2],
            s: std::ptr::null_mut(),
            out: sc.out.as_mut_ptr(),
            batch,
            slabs,
            next: AtomicUsize::new(0),
            done: AtomicUsize::new(0),
            tiles: Some(TilePlan {
                layers,
                left_in: sc.left_in.view(),
                left: [sc.left[0].writer(), sc.left[1].writer()],
                parts,
            }),
        };
        self.run_plan(&plan);
        drop(plan);
        let out = sc.out.as_slice().to_vec();
        self.tile_scratch.lock().unwrap().push(sc);
        out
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

    /// Steps of the evaluation forward, in order: (layer, input, output, what
    /// follows on the output's columns). Step k runs layer k.
    fn eval_steps(&self, p: &EvalPlan) -> Vec<(usize, *const f32, *mut f32, After)> {
        let mut steps = vec![(0, p.x, p.h, After::Nothing)];
        for s in 0..self.stages {
            steps.push((1 + 2 * s, p.h as *const f32, p.z1, After::Nothing));
            steps.push((2 + 2 * s, p.z1 as *const f32, p.z2, After::AddInto(p.h)));
        }
        steps.push((
            self.layers.len() - 1,
            p.h as *const f32,
            p.out,
            After::AddInput,
        ));
        steps
    }

    /// Claim and run slabs until none is left.
    ///
    /// # Safety
    /// `p`'s buffers as allocated by `eval_forward`; all workers share `p`.
    unsafe fn eval_worker(&self, p: &EvalPlan) {
        let steps = self.eval_steps(p);
        let total = steps.len() * p.slabs;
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
            match &p.tiles {
                Some(t) => self.tile_slab(p, t, k, slab),
                None => {
                    let (li, inp, dst, after) = steps[k];
                    self.eval_slab(p, li, inp, dst, after, slab);
                }
            }
            p.done.fetch_add(1, Ordering::AcqRel);
        }
    }

    /// One slab (a range of output columns) of layer `li`, on the vector units.
    ///
    /// # Safety
    /// As [`GcnWeights::eval_worker`]; no other thread touches these columns of
    /// `dst` or of the scratch S during the call.
    unsafe fn eval_slab(
        &self,
        p: &EvalPlan,
        li: usize,
        inp: *const f32,
        dst: *mut f32,
        after: After,
        slab: usize,
    ) {
        let (n, batch) = (self.nodes, p.batch);
        let l = &self.layers[li];
        let (fin, fo) = (l.fin, l.fout);
        let (c0, c1) = (slab * fo / p.slabs, (slab + 1) * fo / p.slabs);
        if c0 == c1 {
            return;
        }
        let hv = RawMat::raw(inp, n * batch, fin, fin);
        let wv = RawMat::raw(l.w.as_ptr().add(c0), fin, c1 - c0, fo);
        gemm_raw(p.s.add(c0), fo, false, hv, wv);
        let av = RawMat::raw(l.a.as_ptr(), n, n, n);
        for bi in 0..batch {
            let sv = RawMat::raw(p.s.add(bi * fo + c0), n, c1 - c0, batch * fo);
            gemm_raw(dst.add(bi * fo + c0), batch * fo, false, av, sv);
        }
        let after = match after {
            After::AddInto(h) => After::AddInto(h.add(c0)),
            a => a,
        };
        self.finish_cols(p, l, dst.add(c0), fo, after, c0, c1);
    }

    /// One slab of step k on the tile unit. Hidden-width activations are kept
    /// slab-major (each slab's columns a row-major block of their own, row
    /// stride the slab's padded width), so the two threads never write into
    /// the same stretch of memory.
    ///
    /// # Safety
    /// As [`GcnWeights::eval_worker`].
    unsafe fn tile_slab(&self, p: &EvalPlan, t: &TilePlan, k: usize, slab: usize) {
        let (n, batch) = (self.nodes, p.batch);
        let rows = n * batch;
        let last = k == 2 * self.stages + 1;
        let li = if last { self.layers.len() - 1 } else { k };
        let (l, tl) = (&self.layers[li], &t.layers[li]);
        let fo = l.fout;
        let (j0, j1) = Self::slab_blocks(fo, slab, p.slabs);
        if j0 == j1 {
            return;
        }
        let (c0, c1) = (j0 * amx::BLOCK, (j1 * amx::BLOCK).min(fo));
        let width = (j1 - j0) * amx::BLOCK;
        let part = &t.parts[slab];
        // S = H·W for this slab's columns.
        let input = if k == 0 {
            t.left_in
        } else {
            t.left[(k - 1) % 2].view()
        };
        let row_blocks = 0..amx::pad(rows) / amx::BLOCK;
        amx::matmul(part.s, part.cols, input, tl.w.view(), row_blocks, j0..j1);
        // Where this slab's columns of the layer's output go.
        let (dst, dst_rs) = if last {
            (p.out.add(c0), fo)
        } else {
            let buf = match k {
                0 => p.h,
                k if k % 2 == 1 => p.z1,
                _ => p.z2,
            };
            (buf.add(rows * c0), width)
        };
        for bi in 0..batch {
            // Y = A·S of one batch element: its S rows (nodes) are the right operand.
            part.s_right
                .fill(part.s.add(bi * part.cols), batch * part.cols, n, 0, width);
            let node_blocks = 0..amx::pad(n) / amx::BLOCK;
            amx::matmul(
                part.y,
                part.cols,
                tl.a.view(),
                part.s_right.view(),
                node_blocks,
                0..j1 - j0,
            );
            for ni in 0..n {
                std::ptr::copy_nonoverlapping(
                    part.y.add(ni * part.cols),
                    dst.add((ni * batch + bi) * dst_rs),
                    c1 - c0,
                );
            }
        }
        let after = if last {
            After::AddInput
        } else if k > 0 && k.is_multiple_of(2) {
            After::AddInto(p.h.add(rows * c0))
        } else {
            After::Nothing
        };
        self.finish_cols(p, l, dst, dst_rs, after, c0, c1);
        // This slab's columns of the next step's input are final: split them.
        if !last {
            let next = match after {
                After::AddInto(h) => h,
                _ => dst,
            };
            t.left[k % 2].fill(next, dst_rs, rows, c0, c1);
        }
    }

    /// Batch norm + tanh and what follows the layer, on columns c0..c1 of its
    /// output, which hold A·H·W there: `dst` points at column c0 of row 0,
    /// rows `rs` apart (an `AddInto` target likewise).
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
        after: After,
        c0: usize,
        c1: usize,
    ) {
        let (n, batch, fo) = (self.nodes, p.batch, l.fout);
        let row = |r: usize| std::slice::from_raw_parts_mut(dst.add(r * rs), c1 - c0);
        if let Some(bn) = &l.bn {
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

/// The evaluation buffers (raw: workers write disjoint columns of them) and the
/// slab counters the workers share.
struct EvalPlan<'a> {
    x: *const f32,
    h: *mut f32,
    z1: *mut f32,
    z2: *mut f32,
    /// S of the vector-unit path (the tile path keeps one per slab).
    s: *mut f32,
    out: *mut f32,
    batch: usize,
    slabs: usize,
    /// Next slab to claim (step · slabs + slab).
    next: AtomicUsize,
    /// Slabs finished.
    done: AtomicUsize,
    /// Products on the tile unit, with their buffers.
    tiles: Option<TilePlan<'a>>,
}

/// The tile path's weights and raw buffers (see `TileScratch`).
struct TilePlan<'a> {
    layers: &'a [TileLayer],
    left_in: amx::LeftRef,
    left: [amx::LeftWriter; 2],
    parts: Vec<SlabPlan>,
}

/// One slab's own buffers (see `SlabScratch`).
struct SlabPlan {
    s: *mut f32,
    s_right: amx::RightWriter,
    y: *mut f32,
    cols: usize,
}

// SAFETY: workers only touch disjoint columns between step boundaries (see eval_worker).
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
            saved: Mutex::new(None),
        }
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
        gemm_into(
            &mut s,
            fo,
            false,
            RawMat::of(inp, 0, n * batch, l.fin, l.fin),
            RawMat::of(&l.w, 0, l.fin, fo, fo),
        );
        let mut y = self.pool.take(len);
        gemm_into(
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
        gemm_into(
            &mut gs,
            bf,
            false,
            RawMat::of(&l.a, 0, n, n, n).t(),
            RawMat::of(gy, 0, n, bf, bf),
        );
        // dA = dY·Sᵀ.
        let mut ga = vec![0f32; n * n];
        gemm_into(
            &mut ga,
            n,
            false,
            RawMat::of(gy, 0, n, bf, bf),
            RawMat::of(s, 0, n, bf, bf).t(),
        );
        // dW = Hᵀ·dS over [N·B, ·].
        let mut gw = vec![0f32; fin * fo];
        gemm_into(
            &mut gw,
            fo,
            false,
            RawMat::of(inp, 0, n * batch, fin, fin).t(),
            RawMat::of(&gs, 0, n * batch, fo, fo),
        );
        // dH = dS·Wᵀ.
        let mut gh = self.pool.take(n * batch * fin);
        gemm_into(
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
        gemm_into(
            &mut s_out,
            fx,
            false,
            RawMat::of(last, 0, n * batch, lo.fin, lo.fin),
            RawMat::of(&lo.w, 0, lo.fin, fx, fx),
        );
        let mut out = vec![0f32; n * batch * fx];
        gemm_into(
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Batch-1 evaluation time of a paper-sized 3-window stack GCN, per path.
    #[test]
    #[ignore]
    fn eval_forward_speed() {
        let (n, hidden, fx, stages) = (198usize, 256usize, 40usize, 12usize);
        let mut seed = 1u64;
        let mut r = |len: usize, scale: f32| -> Vec<f32> {
            (0..len)
                .map(|_| {
                    seed = seed
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    (((seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0) * scale
                })
                .collect()
        };
        let mut layers = Vec::new();
        let dims: Vec<(usize, usize)> = std::iter::once((fx, hidden))
            .chain((0..2 * stages).map(|_| (hidden, hidden)))
            .chain(std::iter::once((hidden, fx)))
            .collect();
        for (i, &(fin, fout)) in dims.iter().enumerate() {
            let last = i == dims.len() - 1;
            layers.push(Layer {
                name: format!("l{i}"),
                fin,
                fout,
                w: r(fin * fout, 0.1),
                a: r(n * n, 0.1),
                b: r(fout, 0.1),
                bn: (!last).then(|| BnParams {
                    gamma: vec![1.0; n * fout],
                    beta: vec![0.0; n * fout],
                    scale: vec![1.0; n * fout],
                    shift: vec![0.0; n * fout],
                }),
            });
        }
        let g = GcnWeights::new(n, stages, layers);
        let x = r(n * fx, 1.0);
        for (tiles, threads) in [(false, 1), (false, 2), (true, 1), (true, 2)] {
            for _ in 0..20 {
                g.eval_forward(&x, 1, threads, tiles);
            }
            let mut times: Vec<f64> = (0..200)
                .map(|_| {
                    let t = std::time::Instant::now();
                    std::hint::black_box(g.eval_forward(&x, 1, threads, tiles));
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            times.sort_by(f64::total_cmp);
            eprintln!(
                "tiles {tiles} threads {threads}: median {:.3} ms",
                times[100]
            );
        }
    }
}
