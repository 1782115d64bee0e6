//! The network's parameters as typed layers: the one source of truth. Both
//! paths read their weights from these fields; the names that checkpoints,
//! the optimizer and the gradients use are derived from this structure in one
//! place ([`Params::named`], [`Gcn::layers`]).

use crate::config::{Fusion, ModelConfig, CONV_K1, CONV_K2};
use candle_core::{Device, Tensor, Var};
use std::collections::BTreeMap;

/// Graph convolution: H·W, then A·, plus bias.
pub(crate) struct GraphConv {
    pub w: Var,
    pub a: Var,
    pub b: Var,
}

/// Batch norm per (node, feature): scale and shift (trained).
pub(crate) struct BatchNorm {
    pub gamma: Var,
    pub beta: Var,
}

/// A graph convolution followed by batch norm (then tanh and dropout).
pub(crate) struct GraphConvBn {
    pub gc: GraphConv,
    pub bn: BatchNorm,
}

/// Two convolutions over time (kernels `CONV_K1`, `CONV_K2`, no bias) as im2col
/// weights [k·C_in, C_out].
pub(crate) struct ConvStack {
    pub w1: Var,
    pub w2: Var,
}

/// The residual GCN: input layer, `stages` blocks of two layers, output layer.
pub(crate) struct Gcn {
    pub input: GraphConvBn,
    pub blocks: Vec<[GraphConvBn; 2]>,
    pub output: GraphConv,
}

/// Every trained parameter of the network.
pub(crate) struct Params {
    /// Attention keys and queries (History Repeats Itself's convolutions).
    pub key: ConvStack,
    pub query: ConvStack,
    /// `attend` fusion over more than one window: the windows' logits.
    pub alpha: Option<Var>,
    pub gcn: Gcn,
}

/// Running statistics of one batch-norm layer (not trained).
#[derive(Clone, Debug)]
pub(crate) struct Running {
    pub mean: Vec<f32>,
    pub var: Vec<f32>,
}

/// How a fresh network fills a tensor.
#[derive(Clone, Copy)]
pub(crate) enum Init {
    /// Uniform in ±bound, drawn in construction order.
    Uniform(f64),
    Const(f32),
}

/// Where a network's tensors come from: a fresh initialisation or saved weights.
pub(crate) trait Source {
    fn param(&mut self, name: &str, shape: &[usize], init: Init) -> anyhow::Result<Var>;
    fn running(&mut self, name: &str, len: usize, init: f32) -> anyhow::Result<Vec<f32>>;
}

impl GraphConv {
    fn build(
        src: &mut dyn Source,
        name: &str,
        fin: usize,
        fout: usize,
        nodes: usize,
    ) -> anyhow::Result<Self> {
        // PyTorch's default for these layers: uniform ±1/√out for all three.
        let bound = Init::Uniform(1.0 / (fout as f64).sqrt());
        Ok(GraphConv {
            w: src.param(&format!("{name}.w"), &[fin, fout], bound)?,
            a: src.param(&format!("{name}.a"), &[nodes, nodes], bound)?,
            b: src.param(&format!("{name}.b"), &[1, fout], bound)?,
        })
    }

    fn vars(&self) -> [(&'static str, &Var); 3] {
        [("w", &self.w), ("a", &self.a), ("b", &self.b)]
    }

    fn try_map(&self, f: &dyn Fn(&Var) -> anyhow::Result<Var>) -> anyhow::Result<Self> {
        Ok(GraphConv {
            w: f(&self.w)?,
            a: f(&self.a)?,
            b: f(&self.b)?,
        })
    }
}

impl GraphConvBn {
    fn build(
        src: &mut dyn Source,
        name: &str,
        fin: usize,
        fout: usize,
        nodes: usize,
    ) -> anyhow::Result<Self> {
        let gc = GraphConv::build(src, name, fin, fout, nodes)?;
        let shape = [nodes, fout];
        Ok(GraphConvBn {
            gc,
            bn: BatchNorm {
                gamma: src.param(&format!("{name}.bn.gamma"), &shape, Init::Const(1.0))?,
                beta: src.param(&format!("{name}.bn.beta"), &shape, Init::Const(0.0))?,
            },
        })
    }

    fn try_map(&self, f: &dyn Fn(&Var) -> anyhow::Result<Var>) -> anyhow::Result<Self> {
        Ok(GraphConvBn {
            gc: self.gc.try_map(f)?,
            bn: BatchNorm {
                gamma: f(&self.bn.gamma)?,
                beta: f(&self.bn.beta)?,
            },
        })
    }
}

impl ConvStack {
    fn build(src: &mut dyn Source, name: &str, cin: usize, c: usize) -> anyhow::Result<Self> {
        // PyTorch's default for convolutions: uniform ±1/√fan_in.
        let (fan1, fan2) = (cin * CONV_K1, c * CONV_K2);
        Ok(ConvStack {
            w1: src.param(
                &format!("{name}.w1"),
                &[fan1, c],
                Init::Uniform(1.0 / (fan1 as f64).sqrt()),
            )?,
            w2: src.param(
                &format!("{name}.w2"),
                &[fan2, c],
                Init::Uniform(1.0 / (fan2 as f64).sqrt()),
            )?,
        })
    }

    fn try_map(&self, f: &dyn Fn(&Var) -> anyhow::Result<Var>) -> anyhow::Result<Self> {
        Ok(ConvStack {
            w1: f(&self.w1)?,
            w2: f(&self.w2)?,
        })
    }
}

/// Name of block `s`'s layer `part` (1 or 2).
fn block_name(s: usize, part: usize) -> String {
    format!("gcn.b{s}.{part}")
}

impl Gcn {
    /// The layers in order, each with its name: the batch-normalised ones
    /// (input, then each block's two), then the output layer without.
    pub fn layers(&self) -> Vec<(String, &GraphConv, Option<&BatchNorm>)> {
        let mut v = vec![("gcn.in".to_string(), &self.input.gc, Some(&self.input.bn))];
        for (s, block) in self.blocks.iter().enumerate() {
            for (i, l) in block.iter().enumerate() {
                v.push((block_name(s, i + 1), &l.gc, Some(&l.bn)));
            }
        }
        v.push(("gcn.out".to_string(), &self.output, None));
        v
    }
}

/// Names of the batch-normalised layers, in order (as [`Gcn::layers`]).
pub(crate) fn bn_layer_names(stages: usize) -> Vec<String> {
    let mut v = vec!["gcn.in".to_string()];
    for s in 0..stages {
        v.push(block_name(s, 1));
        v.push(block_name(s, 2));
    }
    v
}

impl Params {
    /// Every parameter of `cfg`'s network from `src`, in the order a fresh
    /// network draws them: attention (key, then query), then the GCN from its
    /// input layer to its output layer.
    pub fn build(cfg: &ModelConfig, src: &mut dyn Source) -> anyhow::Result<Params> {
        let (c, h, f) = (cfg.conv_channels, cfg.hidden, cfg.features);
        let key = ConvStack::build(src, "att.key", f, c)?;
        let query = ConvStack::build(src, "att.query", f, c)?;
        let (nodes, fin) = (cfg.nodes(), 2 * cfg.dct_n);
        let input = GraphConvBn::build(src, "gcn.in", fin, h, nodes)?;
        let blocks = (0..cfg.stages)
            .map(|s| -> anyhow::Result<[GraphConvBn; 2]> {
                Ok([
                    GraphConvBn::build(src, &block_name(s, 1), h, h, nodes)?,
                    GraphConvBn::build(src, &block_name(s, 2), h, h, nodes)?,
                ])
            })
            .collect::<anyhow::Result<_>>()?;
        let output = GraphConv::build(src, "gcn.out", h, fin, nodes)?;
        let alpha = if cfg.fusion == Fusion::Attend && cfg.windows > 1 {
            Some(src.param("att.alpha", &[cfg.windows], Init::Const(0.0))?)
        } else {
            None
        };
        Ok(Params {
            key,
            query,
            alpha,
            gcn: Gcn {
                input,
                blocks,
                output,
            },
        })
    }

    /// The running statistics of every batch-norm layer from `src`, in layer
    /// order (a fresh network: mean 0, variance 1).
    pub fn build_running(cfg: &ModelConfig, src: &mut dyn Source) -> anyhow::Result<Vec<Running>> {
        let n = cfg.nodes() * cfg.hidden;
        bn_layer_names(cfg.stages)
            .iter()
            .map(|l| {
                Ok(Running {
                    mean: src.running(&format!("{l}.bn.running_mean"), n, 0.0)?,
                    var: src.running(&format!("{l}.bn.running_var"), n, 1.0)?,
                })
            })
            .collect()
    }

    /// Every parameter by its name, in name order: the order of the optimizer's
    /// moments and of [`crate::Net::gradients`], and the checkpoint's names.
    pub fn named(&self) -> BTreeMap<String, Var> {
        let mut out = BTreeMap::new();
        for (name, s) in [("att.key", &self.key), ("att.query", &self.query)] {
            out.insert(format!("{name}.w1"), s.w1.clone());
            out.insert(format!("{name}.w2"), s.w2.clone());
        }
        if let Some(a) = &self.alpha {
            out.insert("att.alpha".to_string(), a.clone());
        }
        for (name, gc, bn) in self.gcn.layers() {
            for (part, v) in gc.vars() {
                out.insert(format!("{name}.{part}"), v.clone());
            }
            if let Some(bn) = bn {
                out.insert(format!("{name}.bn.gamma"), bn.gamma.clone());
                out.insert(format!("{name}.bn.beta"), bn.beta.clone());
            }
        }
        out
    }

    /// The same structure with every parameter mapped (e.g. to another device).
    pub fn try_map(&self, f: &dyn Fn(&Var) -> anyhow::Result<Var>) -> anyhow::Result<Params> {
        Ok(Params {
            key: self.key.try_map(f)?,
            query: self.query.try_map(f)?,
            alpha: self.alpha.as_ref().map(f).transpose()?,
            gcn: Gcn {
                input: self.gcn.input.try_map(f)?,
                blocks: self
                    .gcn
                    .blocks
                    .iter()
                    .map(|[a, b]| Ok([a.try_map(f)?, b.try_map(f)?]))
                    .collect::<anyhow::Result<_>>()?,
                output: self.gcn.output.try_map(f)?,
            },
        })
    }
}

/// A fresh network's tensors: PyTorch's default initialisations, uniform draws
/// from one generator in construction order.
pub(crate) struct Fresh {
    pub rng: crate::rng::Rng,
    pub device: Device,
}

impl Source for Fresh {
    fn param(&mut self, _: &str, shape: &[usize], init: Init) -> anyhow::Result<Var> {
        let t = match init {
            Init::Uniform(bound) => {
                let n: usize = shape.iter().product();
                let v: Vec<f32> = (0..n)
                    .map(|_| ((self.rng.next_f64() * 2.0 - 1.0) * bound) as f32)
                    .collect();
                Tensor::from_vec(v, shape, &self.device)?
            }
            Init::Const(c) => Tensor::full(c, shape, &self.device)?,
        };
        Ok(Var::from_tensor(&t)?)
    }

    fn running(&mut self, _: &str, len: usize, init: f32) -> anyhow::Result<Vec<f32>> {
        Ok(vec![init; len])
    }
}

/// Saved tensors by name, each checked against the shape the config needs;
/// remembers which it used, so that tensors the config does not use are found.
pub(crate) struct Saved<'a> {
    pub tensors: &'a BTreeMap<String, Tensor>,
    pub used: std::collections::BTreeSet<String>,
}

impl Saved<'_> {
    fn get(&mut self, name: &str) -> anyhow::Result<&Tensor> {
        let t = self.tensors.get(name).ok_or_else(|| {
            anyhow::anyhow!("weights lack tensor `{name}` required by the config")
        })?;
        self.used.insert(name.to_string());
        Ok(t)
    }

    /// The first saved tensor the config does not use, if any.
    pub fn unused(&self) -> Option<&str> {
        self.tensors
            .keys()
            .find(|k| !self.used.contains(*k))
            .map(String::as_str)
    }
}

impl Source for Saved<'_> {
    fn param(&mut self, name: &str, shape: &[usize], _: Init) -> anyhow::Result<Var> {
        let t = self.get(name)?;
        anyhow::ensure!(
            t.dims() == shape,
            "tensor `{name}` has shape {:?} but the config needs {shape:?}",
            t.dims()
        );
        Ok(Var::from_tensor(&t.to_dtype(candle_core::DType::F32)?)?)
    }

    fn running(&mut self, name: &str, len: usize, _: f32) -> anyhow::Result<Vec<f32>> {
        let t = self.get(name)?;
        anyhow::ensure!(
            t.elem_count() == len,
            "tensor `{name}` has {} values but the config needs {len}",
            t.elem_count()
        );
        Ok(t.flatten_all()?
            .to_dtype(candle_core::DType::F32)?
            .to_vec1::<f32>()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every parameter appears once by its checkpoint name, the running
    /// statistics beside each batch-normalised layer, and a saved network
    /// lacking, adding or reshaping a tensor is refused by name.
    #[test]
    fn names_come_from_the_layers_and_saved_weights_are_checked() {
        let cfg = ModelConfig {
            windows: 2,
            fusion: Fusion::Attend,
            stages: 1,
            ..ModelConfig::default()
        };
        let mut fresh = Fresh {
            rng: crate::rng::Rng::new(1),
            device: Device::Cpu,
        };
        let p = Params::build(&cfg, &mut fresh).unwrap();
        let names: Vec<String> = p.named().into_keys().collect();
        let mut want = vec!["att.alpha".to_string()];
        for s in ["key", "query"] {
            want.extend([format!("att.{s}.w1"), format!("att.{s}.w2")]);
        }
        for l in ["gcn.in", "gcn.b0.1", "gcn.b0.2", "gcn.out"] {
            want.extend(["w", "a", "b"].map(|x| format!("{l}.{x}")));
            if l != "gcn.out" {
                want.extend([format!("{l}.bn.gamma"), format!("{l}.bn.beta")]);
            }
        }
        want.sort();
        assert_eq!(names, want);
        assert_eq!(
            bn_layer_names(1),
            p.gcn.layers()[..3]
                .iter()
                .map(|l| l.0.clone())
                .collect::<Vec<_>>()
        );

        let mut tensors: BTreeMap<String, Tensor> = p
            .named()
            .into_iter()
            .map(|(k, v)| (k, v.as_tensor().clone()))
            .collect();
        let running = Params::build_running(&cfg, &mut fresh).unwrap();
        for (l, r) in bn_layer_names(1).iter().zip(&running) {
            let n = r.mean.len();
            tensors.insert(
                format!("{l}.bn.running_mean"),
                Tensor::zeros(n, candle_core::DType::F32, &Device::Cpu).unwrap(),
            );
            tensors.insert(
                format!("{l}.bn.running_var"),
                Tensor::ones(n, candle_core::DType::F32, &Device::Cpu).unwrap(),
            );
        }
        let load = |t: &BTreeMap<String, Tensor>| -> anyhow::Result<()> {
            let mut saved = Saved {
                tensors: t,
                used: Default::default(),
            };
            Params::build(&cfg, &mut saved)?;
            Params::build_running(&cfg, &mut saved)?;
            match saved.unused() {
                Some(n) => anyhow::bail!("unused {n}"),
                None => Ok(()),
            }
        };
        load(&tensors).unwrap();
        let mut missing = tensors.clone();
        missing.remove("gcn.b0.2.a");
        assert!(load(&missing)
            .unwrap_err()
            .to_string()
            .contains("lack tensor `gcn.b0.2.a`"));
        let mut extra = tensors.clone();
        extra.insert(
            "gcn.b1.1.w".into(),
            Tensor::zeros(1, candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
        assert_eq!(load(&extra).unwrap_err().to_string(), "unused gcn.b1.1.w");
        let mut reshaped = tensors;
        reshaped.insert(
            "att.alpha".into(),
            Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
        assert!(load(&reshaped)
            .unwrap_err()
            .to_string()
            .contains("tensor `att.alpha` has shape [3]"));
    }
}
