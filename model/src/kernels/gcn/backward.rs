//! The GCN in training mode as one candle op: the forward keeps what the
//! backward needs in recycled buffers, and the backward is written out by hand.

use super::{BufferPool, GcnGrads, GcnWeights, Layer};
use crate::kernels::amx::AlignedF32;
use crate::kernels::bf16::{gemm_ops, Lhs, Rhs};
use crate::kernels::convert;
use crate::kernels::matrix::RawMat;
use crate::kernels::ops::{self, BatchStats, Dropout};
use crate::kernels::pack::{pack_both, PackedLeft, PackedRight};
use crate::kernels::unit::Unit;
use candle_core::{CpuStorage, Layout, Shape, Tensor};
use std::sync::{Arc, Mutex};

/// What a graph convolution Y = A·(H·W)'s backward reads of its forward.
enum ConvSaved {
    /// f32 products: S = H·W (H is the layer's saved input).
    F32 { s: AlignedF32 },
    /// bf16 products: Sᵀ and Hᵀ packed for dA = dY·Sᵀ and dW = Hᵀ·dS, made
    /// in the forward while S and H are still in cache (in the backward both
    /// would be read back from memory and transposed there).
    Packed { st: PackedRight, ht: PackedLeft },
}

/// The gradient dY of a graph convolution's output as its backward reads it.
enum GradY<'a> {
    F32(&'a [f32]),
    /// bf16: dY `[N, B·F]` packed as the left operand of dA = dY·Sᵀ and the
    /// right operand of dS = Aᵀ·dY.
    Packed(&'a PackedLeft, &'a PackedRight),
}

/// Per batch-norm layer: the convolution's saved values (bias left out:
/// batch norm's mean subtraction cancels it), Y = A·S, and the batch mean and
/// 1/σ of Y.
#[derive(Default)]
struct BnSaved {
    conv: Vec<ConvSaved>,
    y: Vec<AlignedF32>,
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
    ys: Vec<AlignedF32>,
    /// Output of block s's first layer.
    z1: Vec<AlignedF32>,
    /// The output layer's convolution.
    conv_out: Option<ConvSaved>,
}

/// Training-mode GCN as one candle op on x [N, B, fx] → [N, B, fx].
pub(crate) struct GcnTrain {
    pub(crate) weights: Arc<GcnWeights>,
    pub(crate) pool: Arc<BufferPool>,
    pub(crate) p: f32,
    pub(crate) seed: u64,
    pub(crate) batch_offset: usize,
    /// Batch statistics per batch-norm layer (y + bias, as the reference sees them).
    pub(crate) stats_out: Arc<Mutex<Vec<BatchStats>>>,
    /// Parameter gradients, filled by the backward pass.
    pub(crate) grads_out: Arc<Mutex<Option<GcnGrads>>>,
    /// The unit of the matrix products (`Unit::F32`: f32 operands; otherwise
    /// bf16 operands, f32 accumulation, see `bf16.rs`).
    pub(crate) unit: Unit,
    saved: Mutex<Option<Saved>>,
}

impl GcnTrain {
    pub(crate) fn new(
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

    /// Whether products take packed bf16 operands (a bf16 unit this CPU has).
    fn packed(&self) -> bool {
        self.unit != Unit::F32 && self.unit.usable()
    }

    /// Y = A·(H·W) into `y` ([N, B·fout]) for input `inp` [N·B, fin];
    /// returns what the backward needs.
    fn conv_fwd(&self, l: &Layer, inp: &[f32], batch: usize, y: &mut [f32]) -> ConvSaved {
        let n = self.weights.nodes;
        let (fin, fo) = (l.fin, l.fout);
        let (nb, bf) = (n * batch, batch * fo);
        let mut s = self.pool.take(nb * fo);
        let h = RawMat::of(inp, 0, nb, fin, fin);
        self.mm(&mut s, fo, false, h, RawMat::of(&l.w, 0, fin, fo, fo));
        let sm = RawMat::of(&s, 0, n, bf, bf);
        self.mm(y, bf, false, RawMat::of(&l.a, 0, n, n, n), sm);
        if !self.packed() {
            return ConvSaved::F32 { s };
        }
        let st = PackedRight::pack(sm.t(), self.pool.take(PackedRight::words(bf, n)));
        let ht = PackedLeft::pack(h.t(), self.pool.take(PackedLeft::words(fin, nb)));
        self.pool.give(s);
        ConvSaved::Packed { st, ht }
    }

    fn give_conv(&self, c: ConvSaved) {
        match c {
            ConvSaved::F32 { s } => self.pool.give(s),
            ConvSaved::Packed { st, ht } => {
                self.pool.give(st.into_buffer());
                self.pool.give(ht.into_buffer());
            }
        }
    }

    /// A product on this op's unit (see `bf16::gemm_into`).
    fn mm(&self, dst: &mut [f32], dst_rs: usize, accumulate: bool, a: RawMat, b: RawMat) {
        crate::kernels::bf16::gemm_into(self.unit, dst, dst_rs, accumulate, a, b)
    }

    fn dropout(&self, layer: usize) -> Dropout {
        Dropout {
            p: self.p,
            seed: crate::rng::mix(self.seed, layer as u64) as u32,
            batch_offset: self.batch_offset,
        }
    }

    /// Forward of one batch-norm layer: returns its output; fills s, y, mean, inv_std.
    fn layer_fwd(&self, li: usize, inp: &[f32], batch: usize, sv: &mut BnSaved) -> AlignedF32 {
        let w = &self.weights;
        let l = &w.layers[li];
        let bn = l.bn.as_ref().unwrap();
        let (n, fo) = (w.nodes, l.fout);
        let len = n * batch * fo;
        let mut y = self.pool.take(len);
        let conv = self.conv_fwd(l, inp, batch, &mut y);
        let d = self.dropout(li);
        let (thr, sc) = (d.threshold(), d.scale());
        let mut out = self.pool.take(len);
        let (mut mean, mut var, mut inv_std) =
            (vec![0f32; n * fo], vec![0f32; n * fo], vec![0f32; n * fo]);
        // Node by node: a node's [B, F] rows stay in cache from its
        // statistics to its output.
        for ni in 0..n {
            let r = ni * fo..(ni + 1) * fo;
            ops::node_stats(
                &y[ni * batch * fo..(ni + 1) * batch * fo],
                batch,
                &mut mean[r.clone()],
                &mut var[r.clone()],
                &mut inv_std[r.clone()],
            );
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
        sv.conv.push(conv);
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
    ) -> AlignedF32 {
        let w = &self.weights;
        let l = &w.layers[li];
        let bn = l.bn.as_ref().unwrap();
        let (n, fo, batch) = (w.nodes, l.fout, sv.batch);
        let len = n * batch * fo;
        let (y, mean, inv_std) = (&sv.bn.y[li], &sv.bn.mean[li], &sv.bn.inv_std[li]);
        let d = self.dropout(li);
        let (thr, sc) = (d.threshold(), d.scale());
        let bf = batch * fo;
        let mut g_gamma = vec![0f32; n * fo];
        let mut g_beta = vec![0f32; n * fo];
        // x̂ and dL/d(pre-tanh) of one node's [B, F] rows: both passes of a
        // node run back to back, so these stay in cache (a layer-sized pair
        // of buffers would go out to memory and come back).
        let mut node = self.pool.take(2 * bf);
        let inv_b = 1.0 / batch as f32;
        // dY of node ni: [B·F] contiguous, row ni of dY as [N, B·F].
        let mut node_grad = |ni: usize, row: &mut [f32]| {
            let r = ni * fo..(ni + 1) * fo;
            let (ga, gb) = (&mut g_gamma[r.clone()], &mut g_beta[r.clone()]);
            let (xh, gz) = node.split_at_mut(bf);
            for bi in 0..batch {
                let o = (ni * batch + bi) * fo;
                let c = bi * fo..(bi + 1) * fo;
                ops::bn_bwd_row(
                    &y[o..o + fo],
                    &g_out[o..o + fo],
                    &mut xh[c.clone()],
                    &mut gz[c],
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
            for bi in 0..batch {
                let c = bi * fo..(bi + 1) * fo;
                ops::bn_bwd_input_row(
                    &mut row[c.clone()],
                    &gz[c.clone()],
                    &xh[c],
                    &inv_std[r.clone()],
                    &bn.gamma[r.clone()],
                    ga,
                    gb,
                    inv_b,
                );
            }
        };
        let g_in = if self.packed() {
            // dY goes straight into its two packed forms, two node rows at a
            // time: in f32 it would be written out and read back twice.
            let mut gyl = PackedLeft::room(n, bf, self.pool.take(PackedLeft::words(n, bf)));
            let mut gyr = PackedRight::room(n, bf, self.pool.take(PackedRight::words(n, bf)));
            let mut rows = self.pool.take(2 * bf);
            for p in 0..n.div_ceil(2) {
                let (even, odd) = rows.split_at_mut(bf);
                node_grad(2 * p, even);
                convert::bf16_row(even, gyl.row_mut(2 * p));
                if 2 * p + 1 < n {
                    node_grad(2 * p + 1, odd);
                    convert::bf16_row(odd, gyl.row_mut(2 * p + 1));
                } else {
                    odd.fill(0.0);
                }
                gyr.write_pair_row(p, even, odd);
            }
            gyl.zero_padding();
            gyr.zero_padding();
            self.pool.give(rows);
            self.pool.give(node);
            let gy = GradY::Packed(&gyl, &gyr);
            let g_in = self.conv_bwd(l, inp, &sv.bn.conv[li], gy, batch, grads);
            self.pool.give(gyl.into_buffer());
            self.pool.give(gyr.into_buffer());
            g_in
        } else {
            let mut gy = self.pool.take(len);
            for ni in 0..n {
                node_grad(ni, &mut gy[ni * bf..(ni + 1) * bf]);
            }
            self.pool.give(node);
            let g_in = self.conv_bwd(l, inp, &sv.bn.conv[li], GradY::F32(&gy), batch, grads);
            self.pool.give(gy);
            g_in
        };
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
        saved: &ConvSaved,
        gy: GradY,
        batch: usize,
        grads: &mut Vec<(String, Vec<f32>)>,
    ) -> AlignedF32 {
        let n = self.weights.nodes;
        let (fin, fo) = (l.fin, l.fout);
        let (nb, bf) = (n * batch, batch * fo);
        let a = RawMat::of(&l.a, 0, n, n, n);
        let w = RawMat::of(&l.w, 0, fin, fo, fo);
        let mut gs = self.pool.take(n * bf);
        let mut ga = vec![0f32; n * n];
        let mut gw = vec![0f32; fin * fo];
        let mut gh = self.pool.take(nb * fin);
        match (saved, gy) {
            (ConvSaved::F32 { s }, GradY::F32(gy)) => {
                let gym = RawMat::of(gy, 0, n, bf, bf);
                // dS = Aᵀ·dY over [N, B·F].
                self.mm(&mut gs, bf, false, a.t(), gym);
                // dA = dY·Sᵀ.
                self.mm(&mut ga, n, false, gym, RawMat::of(s, 0, n, bf, bf).t());
                let gsm = RawMat::of(&gs, 0, nb, fo, fo);
                // dW = Hᵀ·dS over [N·B, ·].
                self.mm(
                    &mut gw,
                    fo,
                    false,
                    RawMat::of(inp, 0, nb, fin, fin).t(),
                    gsm,
                );
                // dH = dS·Wᵀ.
                self.mm(&mut gh, fin, false, gsm, w.t());
            }
            (ConvSaved::Packed { st, ht }, GradY::Packed(gyl, gyr)) => {
                let u = self.unit;
                gemm_ops(u, &mut gs, bf, false, Lhs::Mat(a.t()), Rhs::Packed(gyr));
                gemm_ops(u, &mut ga, n, false, Lhs::Packed(gyl), Rhs::Packed(st));
                // dS is read by both remaining products: packed once each way.
                let gsm = RawMat::of(&gs, 0, nb, fo, fo);
                let words = (PackedLeft::words(nb, fo), PackedRight::words(nb, fo));
                let (gsl, gsr) = pack_both(gsm, self.pool.take(words.0), self.pool.take(words.1));
                gemm_ops(u, &mut gw, fo, false, Lhs::Packed(ht), Rhs::Packed(&gsr));
                gemm_ops(u, &mut gh, fin, false, Lhs::Packed(&gsl), Rhs::Mat(w.t()));
                self.pool.give(gsl.into_buffer());
                self.pool.give(gsr.into_buffer());
            }
            _ => unreachable!("a layer's saved values and its gradient share one unit"),
        }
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
            conv_out: None,
        };
        self.stats_out.lock().unwrap().clear();
        let y0 = self.layer_fwd(0, &x, batch, &mut sv.bn);
        sv.ys.push(y0);
        for s in 0..w.stages {
            let z1 = self.layer_fwd(1 + 2 * s, &sv.ys[s], batch, &mut sv.bn);
            let mut z2 = self.layer_fwd(2 + 2 * s, &z1, batch, &mut sv.bn);
            z2.iter_mut()
                .zip(sv.ys[s].iter())
                .for_each(|(z, y)| *z += y);
            sv.z1.push(z1);
            sv.ys.push(z2);
        }
        let lo = w.out_layer();
        let mut out = vec![0f32; n * batch * fx];
        sv.conv_out = Some(self.conv_fwd(lo, &sv.ys[w.stages], batch, &mut out));
        for (r, row) in out.chunks_mut(fx).enumerate() {
            let xr = &x[r * fx..(r + 1) * fx];
            for ((o, &xv), &bias) in row.iter_mut().zip(xr).zip(&lo.b) {
                *o += xv + bias;
            }
        }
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
        let conv_out = sv.conv_out.as_ref().expect("saved by the forward");
        let mut gy = if self.packed() {
            let gm = RawMat::of(&g, 0, n, batch * fx, batch * fx);
            let words = (
                PackedLeft::words(n, batch * fx),
                PackedRight::words(n, batch * fx),
            );
            let (gyl, gyr) = pack_both(gm, self.pool.take(words.0), self.pool.take(words.1));
            let gy = GradY::Packed(&gyl, &gyr);
            let gy = self.conv_bwd(lo, &sv.ys[w.stages], conv_out, gy, batch, &mut grads);
            self.pool.give(gyl.into_buffer());
            self.pool.give(gyr.into_buffer());
            gy
        } else {
            let gy = GradY::F32(&g);
            self.conv_bwd(lo, &sv.ys[w.stages], conv_out, gy, batch, &mut grads)
        };
        grads.push((format!("{}.b", lo.name), gb));
        for s in (0..w.stages).rev() {
            // ys[s+1] = z2 + ys[s]: d(z2) = d(ys[s] via skip) = gy.
            let g_z1 = self.layer_bwd(2 + 2 * s, &sv.z1[s], &gy, &sv, &mut grads);
            let g_y = self.layer_bwd(1 + 2 * s, &sv.ys[s], &g_z1, &sv, &mut grads);
            self.pool.give(g_z1);
            gy.iter_mut().zip(g_y.iter()).for_each(|(a, b)| *a += b);
            self.pool.give(g_y);
        }
        let g_in = self.layer_bwd(0, &sv.x, &gy, &sv, &mut grads);
        self.pool.give(gy);
        let mut gx = g;
        gx.iter_mut().zip(g_in.iter()).for_each(|(a, b)| *a += b);
        self.pool.give(g_in);
        for c in sv.bn.conv.into_iter().chain(sv.conv_out) {
            self.give_conv(c);
        }
        for v in sv.bn.y.into_iter().chain(sv.ys).chain(sv.z1) {
            self.pool.give(v);
        }
        *self.grads_out.lock().unwrap() = Some(GcnGrads { by_name: grads });
        Ok(Some(Tensor::from_vec(gx, (n, batch, fx), grad.device())?))
    }
}
