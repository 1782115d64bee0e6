//! The plain path's graph network: stock candle ops, batch-major, op for op as
//! the reference writes it, one candle module per layer over the network's
//! typed parameters (the tensors are the variables' own, so gradients reach
//! them).

use super::params::{self, Running};
use super::{Mode, Net};
use crate::config::ModelConfig;
use crate::kernels::ops::{BatchStats, Dropout, BN_EPS};
use candle_core::{Module, Tensor};

/// Graph convolution on batch-major h [B, N, F]: H·W, then A·, plus bias.
struct GraphConv {
    w: Tensor,
    a: Tensor,
    b: Tensor,
}

impl GraphConv {
    fn new(p: &params::GraphConv) -> Self {
        GraphConv {
            w: p.w.as_tensor().clone(),
            a: p.a.as_tensor().clone(),
            b: p.b.as_tensor().clone(),
        }
    }
}

impl Module for GraphConv {
    fn forward(&self, h: &Tensor) -> candle_core::Result<Tensor> {
        let s = h.broadcast_matmul(&self.w)?;
        let s = self.a.broadcast_matmul(&s)?;
        s.broadcast_add(&self.b)
    }
}

/// Batch norm per (node, feature) over the batch, then tanh, then dropout in
/// training; running statistics and no dropout in evaluation.
struct BatchNormTanh {
    gamma: Tensor,
    beta: Tensor,
    /// Running mean and variance (evaluation only).
    running: Option<(Tensor, Tensor)>,
}

impl BatchNormTanh {
    /// `running`: the layer's running statistics, where the forward uses them.
    fn new(
        p: &params::BatchNorm,
        nodes: usize,
        features: usize,
        running: Option<&Running>,
    ) -> anyhow::Result<Self> {
        let shape = (nodes, features);
        let gamma = p.gamma.as_tensor().clone();
        let running = match running {
            Some(r) => Some((
                Tensor::from_vec(r.mean.clone(), shape, gamma.device())?,
                Tensor::from_vec(r.var.clone(), shape, gamma.device())?,
            )),
            None => None,
        };
        Ok(BatchNormTanh {
            gamma,
            beta: p.beta.as_tensor().clone(),
            running,
        })
    }

    /// `dropout`: training mode with this layer's mask; its batch statistics
    /// go to `stats`.
    fn forward(
        &self,
        y: &Tensor,
        dropout: Option<Dropout>,
        stats: &mut Vec<BatchStats>,
    ) -> anyhow::Result<Tensor> {
        let (g, be) = (&self.gamma, &self.beta);
        let (b, n, f) = y.dims3()?;
        match (dropout, &self.running) {
            (Some(d), _) => {
                let mean = y.mean_keepdim(0)?;
                let c = y.broadcast_sub(&mean)?;
                let var = c.sqr()?.mean_keepdim(0)?;
                let xh = c.broadcast_div(&(&var + BN_EPS as f64)?.sqrt()?)?;
                let z = xh.broadcast_mul(g)?.broadcast_add(be)?;
                let mask = Tensor::from_vec(d.mask_bnf(b, n, f), (b, n, f), y.device())?;
                stats.push(BatchStats {
                    mean: mean.flatten_all()?.to_vec1()?,
                    var: var.flatten_all()?.to_vec1()?,
                    count: b,
                });
                Ok((z.tanh()? * mask)?)
            }
            (None, Some((rm, rv))) => {
                let xh = y
                    .broadcast_sub(rm)?
                    .broadcast_div(&(rv + BN_EPS as f64)?.sqrt()?)?;
                Ok(xh.broadcast_mul(g)?.broadcast_add(be)?.tanh()?)
            }
            (None, None) => anyhow::bail!("batch norm in evaluation without running statistics"),
        }
    }
}

/// A graph convolution followed by batch norm, tanh and dropout.
struct GraphConvBn {
    gc: GraphConv,
    bn: BatchNormTanh,
}

impl GraphConvBn {
    fn new(
        p: &params::GraphConvBn,
        nodes: usize,
        features: usize,
        running: Option<&Running>,
    ) -> anyhow::Result<Self> {
        Ok(GraphConvBn {
            gc: GraphConv::new(&p.gc),
            bn: BatchNormTanh::new(&p.bn, nodes, features, running)?,
        })
    }

    fn forward(
        &self,
        h: &Tensor,
        dropout: Option<Dropout>,
        stats: &mut Vec<BatchStats>,
    ) -> anyhow::Result<Tensor> {
        self.bn.forward(&self.gc.forward(h)?, dropout, stats)
    }
}

/// The residual GCN: input layer, `stages` blocks of two layers with a skip
/// connection, output layer plus the input.
struct Gcn {
    input: GraphConvBn,
    blocks: Vec<[GraphConvBn; 2]>,
    output: GraphConv,
    features: usize,
    dct_n: usize,
}

impl Gcn {
    /// `running`: every batch-norm layer's running statistics, in layer order,
    /// where the forward uses them (evaluation).
    fn new(
        p: &params::Gcn,
        cfg: &ModelConfig,
        running: Option<&[Running]>,
    ) -> anyhow::Result<Self> {
        let (nodes, h) = (cfg.nodes(), cfg.hidden);
        let stat = |layer: usize| running.map(|r| &r[layer]);
        let blocks = p
            .blocks
            .iter()
            .enumerate()
            .map(|(s, [a, b])| -> anyhow::Result<[GraphConvBn; 2]> {
                Ok([
                    GraphConvBn::new(a, nodes, h, stat(1 + 2 * s))?,
                    GraphConvBn::new(b, nodes, h, stat(2 + 2 * s))?,
                ])
            })
            .collect::<anyhow::Result<_>>()?;
        Ok(Gcn {
            input: GraphConvBn::new(&p.input, nodes, h, stat(0))?,
            blocks,
            output: GraphConv::new(&p.output),
            features: cfg.features,
            dct_n: cfg.dct_n,
        })
    }

    /// x [B, F, N] → [B, dct_n, features]; `dropout(layer)` gives each batch-norm
    /// layer's mask in training mode.
    fn forward(
        &self,
        x: &Tensor,
        dropout: impl Fn(usize) -> Option<Dropout>,
        stats: &mut Vec<BatchStats>,
    ) -> anyhow::Result<Tensor> {
        let x = x.transpose(1, 2)?.contiguous()?; // [B, N, F]
        let mut layer = 0;
        let mut y = self.input.forward(&x, dropout(layer), stats)?;
        for block in &self.blocks {
            let mut z = y.clone();
            for l in block {
                layer += 1;
                z = l.forward(&z, dropout(layer), stats)?;
            }
            y = (z + y)?;
        }
        let out = (self.output.forward(&y)? + x)?;
        Ok(out
            .narrow(1, 0, self.features)?
            .narrow(2, 0, self.dct_n)?
            .transpose(1, 2)?
            .contiguous()?)
    }
}

impl Net {
    pub(super) fn gcn_plain(
        &self,
        x: &Tensor,
        mode: Mode,
        stats: &mut Vec<BatchStats>,
    ) -> anyhow::Result<Tensor> {
        let running = self.running.lock().unwrap();
        let used = matches!(mode, Mode::Eval).then_some(running.as_slice());
        let gcn = Gcn::new(&self.params.gcn, &self.cfg, used)?;
        drop(running);
        gcn.forward(x, |layer| self.layer_dropout(mode, layer), stats)
    }
}
