//! The plain path's graph network: stock candle ops, batch-major, op for op as
//! the reference writes it, one candle module per layer built from a
//! `VarBuilder` over the network's parameters.

use super::{Mode, Net};
use crate::config::ModelConfig;
use crate::kernels::ops::{BatchStats, Dropout, BN_EPS};
use candle_core::{DType, Module, Tensor};
use candle_nn::VarBuilder;
use std::collections::BTreeMap;

/// Graph convolution on batch-major h [B, N, F]: H·W, then A·, plus bias.
struct GraphConv {
    w: Tensor,
    a: Tensor,
    b: Tensor,
}

impl GraphConv {
    fn new(vb: VarBuilder, fin: usize, fout: usize, nodes: usize) -> candle_core::Result<Self> {
        Ok(GraphConv {
            w: vb.get((fin, fout), "w")?,
            a: vb.get((nodes, nodes), "a")?,
            b: vb.get((1, fout), "b")?,
        })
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
    /// `buffers`: the running statistics by name, where the forward uses them.
    fn new(
        vb: VarBuilder,
        nodes: usize,
        features: usize,
        buffers: Option<&BTreeMap<String, Vec<f32>>>,
    ) -> anyhow::Result<Self> {
        let shape = (nodes, features);
        let running = match buffers {
            Some(buf) => {
                let stat = |which: &str| -> anyhow::Result<Tensor> {
                    let name = format!("{}.{which}", vb.prefix());
                    Ok(Tensor::from_vec(buf[&name].clone(), shape, vb.device())?)
                };
                Some((stat("running_mean")?, stat("running_var")?))
            }
            None => None,
        };
        Ok(BatchNormTanh {
            gamma: vb.get(shape, "gamma")?,
            beta: vb.get(shape, "beta")?,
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
        vb: VarBuilder,
        fin: usize,
        fout: usize,
        nodes: usize,
        buffers: Option<&BTreeMap<String, Vec<f32>>>,
    ) -> anyhow::Result<Self> {
        Ok(GraphConvBn {
            gc: GraphConv::new(vb.clone(), fin, fout, nodes)?,
            bn: BatchNormTanh::new(vb.pp("bn"), nodes, fout, buffers)?,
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
    fn new(
        vb: VarBuilder,
        cfg: &ModelConfig,
        buffers: Option<&BTreeMap<String, Vec<f32>>>,
    ) -> anyhow::Result<Self> {
        let (nodes, fin, h) = (cfg.nodes(), 2 * cfg.dct_n, cfg.hidden);
        let blocks = (0..cfg.stages)
            .map(|s| -> anyhow::Result<[GraphConvBn; 2]> {
                let layer = |part: usize| {
                    GraphConvBn::new(vb.pp(format!("b{s}.{part}")), h, h, nodes, buffers)
                };
                Ok([layer(1)?, layer(2)?])
            })
            .collect::<anyhow::Result<_>>()?;
        Ok(Gcn {
            input: GraphConvBn::new(vb.pp("in"), fin, h, nodes, buffers)?,
            blocks,
            output: GraphConv::new(vb.pp("out"), h, fin, nodes)?,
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
    /// The parameters as a `VarBuilder` (the tensors are the variables' own, so
    /// gradients reach them).
    fn var_builder(&self) -> VarBuilder<'static> {
        let ts = self
            .vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        VarBuilder::from_tensors(ts, DType::F32, &self.device)
    }

    pub(super) fn gcn_plain(
        &self,
        x: &Tensor,
        mode: Mode,
        stats: &mut Vec<BatchStats>,
    ) -> anyhow::Result<Tensor> {
        let buffers = self.buffers.lock().unwrap();
        let running = matches!(mode, Mode::Eval).then_some(&*buffers);
        let gcn = Gcn::new(self.var_builder().pp("gcn"), &self.cfg, running)?;
        drop(buffers);
        gcn.forward(x, |layer| self.layer_dropout(mode, layer), stats)
    }
}
