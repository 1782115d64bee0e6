//! Evaluation mode of the fast path on plain arrays: the key/query convolutions
//! as matrix products over overlapping row views (im2col without copying: rows
//! t..t+k of a time-major window are contiguous), the attention and DCTs as
//! small loops, then the GCN engine. At batch 1 the graph-building overhead of
//! stock ops would cost as much as the arithmetic.

use super::Net;
use crate::config::{Fusion, CONV_K1, CONV_K2};
use crate::kernels::matrix::RawMat;
use candle_core::Tensor;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

/// Row-major copies of the attention's parameters.
pub(super) struct AttentionWeights {
    /// [CONV_K1·66, channels], [CONV_K2·channels, channels].
    key: [Vec<f32>; 2],
    query: [Vec<f32>; 2],
    /// softmax(α) of `attend` (empty otherwise).
    alpha: Vec<f32>,
    /// The DCT [dct_n, T] and its inverse [T, dct_n], as plain arrays.
    dct: Vec<f32>,
    idct: Vec<f32>,
}

impl Net {
    pub(super) fn attention_weights(&self) -> anyhow::Result<Arc<AttentionWeights>> {
        if let Some(w) = self.att_cache.lock().unwrap().as_ref() {
            return Ok(w.clone());
        }
        let alpha = if self.cfg.fusion == Fusion::Attend && self.cfg.windows > 1 {
            candle_nn::ops::softmax(self.alpha()?, 0)?.to_vec1::<f32>()?
        } else {
            Vec::new()
        };
        let w = Arc::new(AttentionWeights {
            key: [
                Net::values(&self.params.key.w1)?,
                Net::values(&self.params.key.w2)?,
            ],
            query: [
                Net::values(&self.params.query.w1)?,
                Net::values(&self.params.query.w2)?,
            ],
            alpha,
            dct: self.dct.flatten_all()?.to_vec1::<f32>()?,
            idct: self.idct.flatten_all()?.to_vec1::<f32>()?,
        });
        *self.att_cache.lock().unwrap() = Some(w.clone());
        Ok(w)
    }

    /// Evaluation forward: windows [B, ≥history, 66] → frames [B, M + future, 66].
    pub(super) fn eval_native(&self, windows: &[Tensor]) -> anyhow::Result<Tensor> {
        let cfg = &self.cfg;
        let prepared = self.prepared_windows(windows)?;
        anyhow::ensure!(
            prepared.len() == cfg.windows,
            "model expects {} windows, got {}",
            cfg.windows,
            prepared.len()
        );
        let batch = prepared[0].dim(0)?;
        let xs: Vec<Vec<f32>> = prepared
            .iter()
            .map(|w| w.flatten_all()?.to_vec1::<f32>())
            .collect::<candle_core::Result<_>>()?;
        let att = self.attention_weights()?;
        let gcn = self.gcn_weights()?;
        let (h, c, m, dn) = (cfg.history, cfg.features, cfg.kernel, cfg.dct_n);
        let (t_len, fx, nodes) = (cfg.subseq(), 2 * cfg.dct_n, cfg.nodes());
        let dct = &att.dct;
        let mut gin = vec![0f32; nodes * batch * fx];
        let window = |i: usize, bi: usize| &xs[i][bi * h * c..(bi + 1) * h * c];
        let stack = cfg.fusion == Fusion::Stack || cfg.windows == 1;
        let (p, ch) = (cfg.positions(), cfg.conv_channels);
        // The convolutions, shared out to both threads as tasks: each window's key
        // in two halves of its output rows (each half recomputes the few first-layer
        // rows it shares with the other), and the queries (`stack`: every window's
        // own; `attend`: window 0's).
        #[derive(Clone, Copy)]
        enum Task {
            Key { bi: usize, i: usize, half: usize },
            Query { bi: usize, i: usize },
        }
        let mut tasks = Vec::new();
        for bi in 0..batch {
            for i in 0..cfg.windows {
                tasks.push(Task::Key { bi, i, half: 0 });
                tasks.push(Task::Key { bi, i, half: 1 });
                if stack || i == 0 {
                    tasks.push(Task::Query { bi, i });
                }
            }
        }
        let slot = |bi: usize, i: usize| bi * cfg.windows + i;
        let keys: Vec<std::sync::Mutex<Vec<f32>>> = (0..batch * cfg.windows)
            .map(|_| std::sync::Mutex::new(vec![0f32; p * ch]))
            .collect();
        let queries: Vec<std::sync::Mutex<Vec<f32>>> = (0..batch * cfg.windows)
            .map(|_| Default::default())
            .collect();
        let next = AtomicUsize::new(0);
        let work = || loop {
            let k = next.fetch_add(1, Ordering::Relaxed);
            match tasks.get(k) {
                None => return,
                Some(&Task::Key { bi, i, half }) => {
                    let (r0, r1) = (half * p / 2, (half + 1) * p / 2);
                    let rows = self.conv_rows(&window(i, bi)[r0 * c..], r1 - r0, &att.key);
                    keys[slot(bi, i)].lock().unwrap()[r0 * ch..r1 * ch].copy_from_slice(&rows);
                }
                Some(&Task::Query { bi, i }) => {
                    let q = self.conv_rows(
                        &window(i, bi)[(h - m) * c..],
                        m + 2 - CONV_K1 - CONV_K2,
                        &att.query,
                    );
                    *queries[slot(bi, i)].lock().unwrap() = q;
                }
            }
        };
        if self.eval_threads() > 1 && tasks.len() > 1 {
            crate::kernels::gcn::helper_pool().in_place_scope(|sc| {
                sc.spawn(|_| work());
                work();
            });
        } else {
            work();
        }
        let keys: Vec<Vec<f32>> = keys.into_iter().map(|k| k.into_inner().unwrap()).collect();
        let queries: Vec<Vec<f32>> = queries
            .into_iter()
            .map(|q| q.into_inner().unwrap())
            .collect();
        // Per (sample, window): the DCT of the padded last M frames (where used)
        // and the attention sum.
        let mut results = Vec::with_capacity(batch * cfg.windows);
        for bi in 0..batch {
            for i in 0..cfg.windows {
                let x = window(i, bi);
                let q = &queries[slot(bi, if stack { i } else { 0 })];
                let sum = self.attention_sum(x, &keys[slot(bi, i)], q, dct);
                let last = if stack || i == 0 {
                    self.dct_last_native(x, dct)
                } else {
                    Vec::new()
                };
                results.push((last, sum));
            }
        }
        for bi in 0..batch {
            let of = |i: usize| &results[bi * cfg.windows + i];
            // (node block, DCT of the padded last M frames, attention sum)
            let mut blocks: Vec<(usize, &[f32], Vec<f32>)> = Vec::new();
            if stack {
                for i in 0..cfg.windows {
                    blocks.push((i, &of(i).0, of(i).1.clone()));
                }
            } else {
                let mut mixed = vec![0f32; dn * c];
                for i in 0..cfg.windows {
                    let a = att.alpha[i];
                    mixed
                        .iter_mut()
                        .zip(&of(i).1)
                        .for_each(|(o, v)| *o += a * v);
                }
                blocks.push((0, &of(0).0, mixed));
            }
            for (blk, last, sum) in blocks {
                for cc in 0..c {
                    let row = ((blk * c + cc) * batch + bi) * fx;
                    for k in 0..dn {
                        gin[row + k] = last[k * c + cc];
                        gin[row + dn + k] = sum[k * c + cc];
                    }
                }
            }
        }
        let out = gcn.eval_forward(
            &gin,
            batch,
            self.eval_threads(),
            self.eval_tiles(),
            self.product_unit(),
        );
        // First 66 nodes, first dct_n coefficients, through the inverse DCT.
        let idct = &att.idct;
        let mut frames = vec![0f32; batch * t_len * c];
        for bi in 0..batch {
            for cc in 0..c {
                let coef = &out[(cc * batch + bi) * fx..(cc * batch + bi) * fx + dn];
                for t in 0..t_len {
                    let d = &idct[t * dn..(t + 1) * dn];
                    frames[(bi * t_len + t) * c + cc] =
                        d.iter().zip(coef).map(|(a, b)| a * b).sum::<f32>();
                }
            }
        }
        Ok(Tensor::from_vec(
            frames,
            (batch, t_len, c),
            &candle_core::Device::Cpu,
        )?)
    }

    /// The two convolutions (k6, k5, ReLU, no bias): `out_rows` output rows [·,
    /// channels] from the time-major rows of 66 starting at x[0] (which must hold
    /// out_rows + 9 frames).
    fn conv_rows(&self, x: &[f32], out_rows: usize, w: &[Vec<f32>; 2]) -> Vec<f32> {
        let (c, ch) = (self.cfg.features, self.cfg.conv_channels);
        let r1 = out_rows + CONV_K2 - 1;
        let unit = self.product_unit();
        let mut h1 = vec![0f32; r1 * ch];
        crate::kernels::bf16::gemm_into(
            unit,
            &mut h1,
            ch,
            false,
            RawMat::of(x, 0, r1, CONV_K1 * c, c),
            RawMat::of(&w[0], 0, CONV_K1 * c, ch, ch),
        );
        h1.iter_mut().for_each(|v| *v = v.max(0.0));
        let r2 = out_rows;
        let mut h2 = vec![0f32; r2 * ch];
        crate::kernels::bf16::gemm_into(
            unit,
            &mut h2,
            ch,
            false,
            RawMat::of(&h1, 0, r2, CONV_K2 * ch, ch),
            RawMat::of(&w[1], 0, CONV_K2 * ch, ch, ch),
        );
        h2.iter_mut().for_each(|v| *v = v.max(0.0));
        h2
    }

    /// Attention of query `q` over window `x` [history, 66] with keys `key`
    /// [positions, channels]: the DCT [dct_n, 66] of the attention-weighted sum of
    /// the sliding sub-sequences.
    fn attention_sum(&self, x: &[f32], key: &[f32], q: &[f32], dct: &[f32]) -> Vec<f32> {
        let cfg = &self.cfg;
        let (c, t_len, p) = (cfg.features, cfg.subseq(), cfg.positions());
        let ch = cfg.conv_channels;
        let score: Vec<f32> = (0..p)
            .map(|s| {
                key[s * ch..(s + 1) * ch]
                    .iter()
                    .zip(q)
                    .map(|(a, b)| a * b)
                    .sum::<f32>()
                    + 1e-15
            })
            .collect();
        let total: f32 = score.iter().sum();
        let mut w = vec![0f32; t_len * c];
        for (s, sc) in score.iter().enumerate() {
            let a = sc / total;
            let sub = &x[s * c..(s + t_len) * c];
            w.iter_mut().zip(sub).for_each(|(o, v)| *o += a * v);
        }
        dct_frames(dct, &w, t_len, c)
    }

    /// DCT of the last M frames padded by repeating the last frame.
    fn dct_last_native(&self, x: &[f32], dct: &[f32]) -> Vec<f32> {
        let cfg = &self.cfg;
        let (c, h, m, t_len) = (cfg.features, cfg.history, cfg.kernel, cfg.subseq());
        let mut y = Vec::with_capacity(t_len * c);
        y.extend_from_slice(&x[(h - m) * c..h * c]);
        for _ in m..t_len {
            y.extend_from_slice(&x[(h - 1) * c..h * c]);
        }
        dct_frames(dct, &y, t_len, c)
    }
}

/// D [dct_n, T] · frames [T, C].
fn dct_frames(dct: &[f32], frames: &[f32], t_len: usize, c: usize) -> Vec<f32> {
    let dn = dct.len() / t_len;
    let mut out = vec![0f32; dn * c];
    for k in 0..dn {
        let o = &mut out[k * c..(k + 1) * c];
        for t in 0..t_len {
            let d = dct[k * t_len + t];
            o.iter_mut()
                .zip(&frames[t * c..(t + 1) * c])
                .for_each(|(a, v)| *a += d * v);
        }
    }
    out
}
