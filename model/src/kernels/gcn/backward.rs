//! The GCN in training mode as one candle op: the forward keeps what the
//! backward needs in recycled buffers, and the backward is written out by hand.

use super::{BufferPool, GcnGrads, GcnWeights, Layer};
use crate::kernels::amx::AlignedF32;
use crate::kernels::matrix::RawMat;
use crate::kernels::ops::{self, BatchStats, Dropout};
use crate::kernels::unit::Unit;
use candle_core::{CpuStorage, Layout, Shape, Tensor};
use std::sync::{Arc, Mutex};

/// Per batch-norm layer: S = H·W and Y = A·S (bias left out: batch norm's
/// mean subtraction cancels it), and the batch mean and 1/σ of Y.
#[derive(Default)]
struct BnSaved {
    s: Vec<AlignedF32>,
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
    /// The output layer's S.
    s_out: AlignedF32,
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
    ) -> AlignedF32 {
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
    ) -> AlignedF32 {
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
            s_out: AlignedF32::zeros(0),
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
            gy.iter_mut().zip(g_y.iter()).for_each(|(a, b)| *a += b);
            self.pool.give(g_y);
        }
        let g_in = self.layer_bwd(0, &sv.x, &gy, &sv, &mut grads);
        self.pool.give(gy);
        let mut gx = g;
        gx.iter_mut().zip(g_in.iter()).for_each(|(a, b)| *a += b);
        self.pool.give(g_in);
        for v in sv.bn.s.into_iter().chain(sv.bn.y).chain(sv.ys).chain(sv.z1) {
            self.pool.give(v);
        }
        self.pool.give(sv.s_out);
        *self.grads_out.lock().unwrap() = Some(GcnGrads { by_name: grads });
        Ok(Some(Tensor::from_vec(gx, (n, batch, fx), grad.device())?))
    }
}
