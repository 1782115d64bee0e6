//! The residual graph network run as hand-scheduled kernels: the whole GCN
//! (input layer, residual blocks, output layer) is one node of candle's graph.
//!
//! Why: as stock candle ops, every one of its ~100 graph nodes costs a zeroed
//! gradient buffer, an accumulating add and a copy in backward, about a third of
//! a training step. Here the forward keeps what the backward needs in recycled
//! buffers, the backward is written out by hand (parameter gradients come back
//! through a side channel, see [`GcnGrads`]), and evaluation can split every
//! layer's output columns over two threads, which is what makes batch-1
//! prediction fast. The plain path (`net/plain.rs`) is the reference it is tested
//! against.
//!
//! Layout: activations are node-major `[nodes, batch, features]` row-major; a
//! layer computes S = H·W (as `[nodes·batch, fin] · [fin, fout]`), then
//! Y = A·S (as `[nodes, nodes] · [nodes, batch·fout]`), then batch norm, tanh
//! and dropout. Layer order: `gcn.in`, `gcn.b{s}.1`, `gcn.b{s}.2` …, `gcn.out`.

mod backward;
mod eval;

use crate::kernels::amx::AlignedF32;
pub(crate) use backward::GcnTrain;
pub(crate) use eval::helper_pool;
use eval::{EvalScratch, TileLayer};
use std::sync::Mutex;

/// One graph convolution's parameters (row-major copies of the variables).
pub(crate) struct Layer {
    pub(crate) name: String,
    pub(crate) fin: usize,
    pub(crate) fout: usize,
    /// [fin, fout]
    pub(crate) w: Vec<f32>,
    /// [nodes, nodes]
    pub(crate) a: Vec<f32>,
    /// [fout]
    pub(crate) b: Vec<f32>,
    /// Batch norm that follows (all layers but the last).
    pub(crate) bn: Option<BnParams>,
}

pub(crate) struct BnParams {
    /// γ, β [nodes, fout].
    pub(crate) gamma: Vec<f32>,
    pub(crate) beta: Vec<f32>,
    /// Evaluation-mode batch norm folded with the layer's bias:
    /// tanh(Y·scale + shift), Y = A·H·W without bias.
    pub(crate) scale: Vec<f32>,
    pub(crate) shift: Vec<f32>,
}

/// A snapshot of the GCN's parameters and running statistics.
pub(crate) struct GcnWeights {
    pub(crate) nodes: usize,
    pub(crate) stages: usize,
    /// Input layer, then two per block, then the output layer.
    pub(crate) layers: Vec<Layer>,
    /// The layers' W and A split for the tile unit (made on first use).
    pub(crate) tiles: std::sync::OnceLock<Vec<TileLayer>>,
    /// Evaluation buffers, kept between calls.
    pub(crate) eval_scratch: Mutex<Vec<EvalScratch>>,
    /// A step whose first slab panics, for the test of a worker that fails.
    #[cfg(test)]
    pub(crate) panic_at_step: std::sync::atomic::AtomicUsize,
}

impl GcnWeights {
    pub(crate) fn new(nodes: usize, stages: usize, layers: Vec<Layer>) -> GcnWeights {
        GcnWeights {
            nodes,
            stages,
            layers,
            tiles: Default::default(),
            eval_scratch: Default::default(),
            #[cfg(test)]
            panic_at_step: std::sync::atomic::AtomicUsize::new(usize::MAX),
        }
    }

    pub(crate) fn out_layer(&self) -> &Layer {
        self.layers.last().unwrap()
    }

    /// Input features of the GCN (2·dct_n).
    pub(crate) fn features(&self) -> usize {
        self.layers[0].fin
    }
}

/// Gradients of the GCN's parameters by variable name (`gcn.in.w`, `gcn.in.bn.gamma`, …).
#[derive(Default)]
pub(crate) struct GcnGrads {
    pub(crate) by_name: Vec<(String, Vec<f32>)>,
}

/// Buffers recycled between steps: fresh ones would be zeroed pages each time.
/// They start on a cache line: the tile unit stores product rows whole, and a
/// row that straddles two lines costs two (measured: a quarter of a layer's
/// product time at 16-byte offsets, which is where large allocations start).
#[derive(Default)]
pub(crate) struct BufferPool {
    free: Mutex<Vec<AlignedF32>>,
}

impl BufferPool {
    /// A buffer of `len` values with arbitrary (finite) contents.
    pub(crate) fn take(&self, len: usize) -> AlignedF32 {
        let mut free = self.free.lock().unwrap();
        if let Some(i) = free.iter().position(|v| v.len() == len) {
            return free.swap_remove(i);
        }
        drop(free);
        AlignedF32::zeros(len)
    }

    pub(crate) fn give(&self, v: AlignedF32) {
        let mut free = self.free.lock().unwrap();
        // Bounded, oldest first out: sizes no longer used age out.
        if free.len() >= 256 {
            free.remove(0);
        }
        free.push(v);
    }
}
