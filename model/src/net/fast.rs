//! The fast path's graph network: the GCN's parameters as plain arrays for the
//! kernels, the GCN as one op, and the gradients it hands back.

use super::{Forward, Mode, Net};
use crate::kernels::gcn::{GcnGrads, GcnTrain, GcnWeights};
use crate::kernels::ops::{BatchStats, BN_EPS};
use anyhow::Context;
use candle_core::Tensor;
use std::sync::{Arc, Mutex};

impl Net {
    /// The GCN's parameters (and evaluation-mode batch norm folded with each
    /// layer's bias: scale = γ/√(var + ε), shift = β + (bias − mean)·scale).
    pub(super) fn gcn_weights(&self) -> anyhow::Result<Arc<GcnWeights>> {
        if let Some(w) = self.gcn_cache.lock().unwrap().as_ref() {
            return Ok(w.clone());
        }
        let cfg = &self.cfg;
        let (h, fx) = (cfg.hidden, 2 * cfg.dct_n);
        let running = self.running.lock().unwrap();
        let typed = self.params.gcn.layers();
        let mut layers = Vec::with_capacity(typed.len());
        for (i, (name, gc, bn)) in typed.into_iter().enumerate() {
            let fin = if i == 0 { fx } else { h };
            let fout = if bn.is_none() { fx } else { h };
            let b = Net::values(&gc.b)?;
            let bn = match bn {
                None => None,
                Some(bn) => {
                    let gamma = Net::values(&bn.gamma)?;
                    let beta = Net::values(&bn.beta)?;
                    let r = &running[i];
                    let scale: Vec<f32> = gamma
                        .iter()
                        .zip(&r.var)
                        .map(|(g, v)| g / (v + BN_EPS).sqrt())
                        .collect();
                    let shift: Vec<f32> = beta
                        .iter()
                        .zip(&r.mean)
                        .zip(&scale)
                        .enumerate()
                        .map(|(k, ((be, m), sc))| be + (b[k % fout] - m) * sc)
                        .collect();
                    Some(crate::kernels::gcn::BnParams {
                        gamma,
                        beta,
                        scale,
                        shift,
                    })
                }
            };
            layers.push(crate::kernels::gcn::Layer {
                name,
                fin,
                fout,
                w: Net::values(&gc.w)?,
                a: Net::values(&gc.a)?,
                b,
                bn,
            });
        }
        drop(running);
        let w = Arc::new(GcnWeights::new(cfg.nodes(), cfg.stages, layers));
        *self.gcn_cache.lock().unwrap() = Some(w.clone());
        Ok(w)
    }

    /// Fast GCN on x [B, F, N]: returns [B, dct_n, 66].
    pub(super) fn gcn_fast(
        &self,
        x: &Tensor,
        mode: Mode,
        stats: &mut Vec<BatchStats>,
        grads: &mut Option<Arc<Mutex<Option<GcnGrads>>>>,
    ) -> anyhow::Result<Tensor> {
        // Node-major [N, B, F].
        let x = x.permute((2, 0, 1))?.contiguous()?;
        let (n, b, f) = x.dims3()?;
        let weights = self.gcn_weights()?;
        let out = match mode {
            Mode::Train { seed, batch_offset } => {
                let mut op = GcnTrain::new(
                    weights,
                    self.pool.clone(),
                    self.cfg.dropout as f32,
                    seed,
                    batch_offset,
                );
                op.unit = self.product_unit();
                let (st, gr) = (op.stats_out.clone(), op.grads_out.clone());
                let out = x.apply_op1(op)?;
                stats.extend(st.lock().unwrap().drain(..));
                *grads = Some(gr);
                out
            }
            Mode::Eval => {
                let xv = x.flatten_all()?.to_vec1::<f32>()?;
                let ov = weights.eval_forward(
                    &xv,
                    b,
                    self.eval_threads(),
                    self.eval_tiles(),
                    self.product_unit(),
                );
                Tensor::from_vec(ov, (n, b, f), &self.device)?
            }
        };
        // First 66 nodes, first dct_n features → [B, dct_n, 66].
        Ok(out
            .narrow(0, 0, self.cfg.features)?
            .narrow(2, 0, self.cfg.dct_n)?
            .permute((1, 2, 0))?
            .contiguous()?)
    }

    /// Gradients of every parameter (parameter order, flattened) after
    /// `loss.backward()` gave `store`: the fast GCN's from its side channel, the
    /// rest from candle; a parameter off the graph gets zeros.
    pub fn gradients(
        &self,
        fwd: &Forward,
        store: &candle_core::backprop::GradStore,
    ) -> anyhow::Result<Vec<Vec<f32>>> {
        let mut side: std::collections::HashMap<String, Vec<f32>> = match &fwd.gcn_grads {
            Some(slot) => slot
                .lock()
                .unwrap()
                .take()
                .context("the GCN's gradients are missing: was backward run on this forward?")?
                .by_name
                .into_iter()
                .collect(),
            None => Default::default(),
        };
        let mut out = Vec::with_capacity(self.vars.len());
        for (name, var) in &self.vars {
            out.push(match side.remove(name) {
                Some(g) => g,
                None => match store.get(var.as_tensor()) {
                    Some(g) => g.flatten_all()?.to_vec1::<f32>()?,
                    None => vec![0.0; var.elem_count()],
                },
            });
        }
        Ok(out)
    }
}
