//! The plain path's graph network: stock candle ops, batch-major, op for op as
//! the reference writes it.

use super::{Mode, Net};
use crate::kernels::ops::{BatchStats, BN_EPS};
use candle_core::Tensor;

impl Net {
    /// Reference graph convolution on batch-major h [B, N, F]: X·W, then A·, plus bias.
    pub(super) fn gc_plain(&self, h: &Tensor, name: &str) -> anyhow::Result<Tensor> {
        let s = h.broadcast_matmul(self.var(&format!("{name}.w")))?;
        let s = self.var(&format!("{name}.a")).broadcast_matmul(&s)?;
        Ok(s.broadcast_add(self.var(&format!("{name}.b")))?)
    }

    pub(super) fn bn_act_plain(
        &self,
        y: &Tensor,
        layer: usize,
        name: &str,
        mode: Mode,
        stats: &mut Vec<BatchStats>,
    ) -> anyhow::Result<Tensor> {
        let g = self.var(&format!("{name}.bn.gamma"));
        let be = self.var(&format!("{name}.bn.beta"));
        let (b, n, f) = y.dims3()?;
        match self.layer_dropout(mode, layer) {
            Some(d) => {
                let mean = y.mean_keepdim(0)?;
                let c = y.broadcast_sub(&mean)?;
                let var = c.sqr()?.mean_keepdim(0)?;
                let xh = c.broadcast_div(&(&var + BN_EPS as f64)?.sqrt()?)?;
                let z = xh.broadcast_mul(g)?.broadcast_add(be)?;
                let mask = Tensor::from_vec(d.mask_bnf(b, n, f), (b, n, f), &self.device)?;
                stats.push(BatchStats {
                    mean: mean.flatten_all()?.to_vec1()?,
                    var: var.flatten_all()?.to_vec1()?,
                    count: b,
                });
                Ok((z.tanh()? * mask)?)
            }
            None => {
                let buf = self.buffers.lock().unwrap();
                let shape = (n, f);
                let rm = Tensor::from_vec(
                    buf[&format!("{name}.bn.running_mean")].clone(),
                    shape,
                    &self.device,
                )?;
                let rv = Tensor::from_vec(
                    buf[&format!("{name}.bn.running_var")].clone(),
                    shape,
                    &self.device,
                )?;
                let xh = y
                    .broadcast_sub(&rm)?
                    .broadcast_div(&(rv + BN_EPS as f64)?.sqrt()?)?;
                Ok(xh.broadcast_mul(g)?.broadcast_add(be)?.tanh()?)
            }
        }
    }

    pub(super) fn gcn_plain(
        &self,
        x: &Tensor,
        mode: Mode,
        stats: &mut Vec<BatchStats>,
    ) -> anyhow::Result<Tensor> {
        let x = x.transpose(1, 2)?.contiguous()?; // [B, N, F]
        let mut layer = 0;
        let y = self.gc_plain(&x, "gcn.in")?;
        let mut y = self.bn_act_plain(&y, layer, "gcn.in", mode, stats)?;
        for s in 0..self.cfg.stages {
            let mut z = y.clone();
            for part in 1..=2 {
                layer += 1;
                let name = format!("gcn.b{s}.{part}");
                z = self.gc_plain(&z, &name)?;
                z = self.bn_act_plain(&z, layer, &name, mode, stats)?;
            }
            y = (z + y)?;
        }
        let out = (self.gc_plain(&y, "gcn.out")? + x)?;
        Ok(out
            .narrow(1, 0, self.cfg.features)?
            .narrow(2, 0, self.cfg.dct_n)?
            .transpose(1, 2)?
            .contiguous()?)
    }
}
