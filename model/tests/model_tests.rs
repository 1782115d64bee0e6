mod common;

use common::*;
use model::data::{self, Sample};
use model::net::{mpjpe_loss, Mode, Net};
use model::train::{batch_gradients, part_gradients_with, TrainConfig, TrainInputs};
use model::{Fusion, ModelConfig};

#[test]
fn parameter_count_matches_reference() {
    // The PyTorch reference (History Repeats Itself, 22 joints) has 3,415,952
    // trainable parameters; batch-norm running statistics are buffers.
    let net = Net::new(&ModelConfig::default(), 0).unwrap();
    assert_eq!(net.parameter_count(), 3_415_952);
    assert_eq!(format!("{:.2}", net.parameter_count() as f64 / 1e6), "3.42");
    let buffers: usize = net
        .tensors()
        .unwrap()
        .iter()
        .filter(|(name, _)| name.contains(".running_"))
        .map(|(_, t)| t.elem_count())
        .sum();
    assert_eq!(buffers, 25 * 2 * 66 * 256);
}

fn windows_of(
    seqs: &[data::Sequence],
    cfg: &ModelConfig,
    starts: &[usize],
) -> (Vec<candle_core::Tensor>, candle_core::Tensor) {
    let samples: Vec<Sample> = starts
        .iter()
        .map(|&s| Sample {
            seq: s % seqs.len(),
            start: s,
        })
        .collect();
    let (w, t) = data::gather(seqs, &samples, cfg, true).unwrap();
    (w, t.unwrap())
}

#[test]
fn attention_weights_sum_to_one() {
    let cfg = tiny(1, Fusion::Stack);
    let net = Net::new(&cfg, 3).unwrap();
    let seqs = synth_subject(1, 200);
    let (w, _) = windows_of(&seqs, &cfg, &[0, 17, 33, 90]);
    let query = candle_core::Tensor::ones(
        (4, 1, 8),
        candle_core::DType::F32,
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let (att, _) = net.attend(&w[0], &query, true).unwrap();
    assert_eq!(att.dims(), &[4, 31, 1]);
    let sums = att
        .sum(1)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    for s in sums {
        assert!((s - 1.0).abs() < 1e-5, "attention sums to {s}");
    }
    let v = att.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(v.iter().all(|&x| x >= 0.0));
}

/// The fast path equals the plain path: outputs and every parameter gradient,
/// in training mode (same dropout masks) and in evaluation mode.
#[test]
fn fast_path_matches_plain_path() {
    let seqs = synth_subject(1, 300);
    for cfg in [
        tiny(1, Fusion::Stack),
        tiny(3, Fusion::Stack),
        tiny(3, Fusion::Attend),
        tiny(2, Fusion::Stack),
    ] {
        let net = Net::new(&cfg, 11).unwrap();
        let back = cfg.history_frames(40.0) - cfg.history;
        let (w, t) = windows_of(
            &seqs,
            &cfg,
            &[back, back + 5, back + 23, back + 61, back + 100, back + 7],
        );
        let mode = Mode::Train {
            seed: 99,
            batch_offset: 0,
        };
        let f = net.forward_with(&w, mode, true).unwrap();
        let p = net.forward_with(&w, mode, false).unwrap();
        let fv = f.frames.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let pv = p.frames.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(
            rel_diff(&fv, &pv) < 1e-4,
            "{}: train outputs differ {}",
            cfg.name(),
            rel_diff(&fv, &pv)
        );
        for (a, b) in f.stats.iter().zip(&p.stats) {
            assert!(rel_diff(&a.mean, &b.mean) < 1e-4 && rel_diff(&a.var, &b.var) < 1e-4);
        }
        let gf = mpjpe_loss(&f.frames, &t).unwrap().backward().unwrap();
        let gp = mpjpe_loss(&p.frames, &t).unwrap().backward().unwrap();
        // The fast path gives exactly zero for the bias a training-mode batch
        // norm cancels; the plain path's is ~0 up to rounding.
        let fast_grads = net.gradients(&f, &gf).unwrap();
        let all: Vec<(String, Vec<f32>, Vec<f32>)> = net
            .parameters()
            .iter()
            .zip(fast_grads)
            .map(|((name, v), a)| {
                let b = gp
                    .get(v.as_tensor())
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap();
                (name.clone(), a, b)
            })
            .collect();
        let global = all
            .iter()
            .flat_map(|(_, _, b)| b.iter())
            .fold(0f64, |m, x| m.max(x.abs() as f64));
        for (name, a, b) in &all {
            assert!(
                grads_close(a, b, global),
                "{}: gradient of {name} differs (relative {})",
                cfg.name(),
                rel_diff(a, b)
            );
        }
        // Non-trivial running statistics, then evaluation mode.
        net.update_running(&[f.stats]);
        let eval = |w: &[candle_core::Tensor], fast: bool| -> Vec<f32> {
            net.forward_with(w, Mode::Eval, fast)
                .unwrap()
                .frames
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        let pe = eval(&w, false);
        // The whole batch and a single sample, on one thread and split over two.
        let single: Vec<candle_core::Tensor> =
            w.iter().map(|t| t.narrow(0, 2, 1).unwrap()).collect();
        let pe1 = eval(&single, false);
        // Products on the vector units, then on the AMX tile unit where there is one.
        for tiles in [false, true] {
            net.set_eval_tiles(tiles);
            if tiles && !net.eval_tiles() {
                eprintln!("no AMX tile unit here: the tile path is not exercised");
                continue;
            }
            for threads in [1, 2] {
                net.set_eval_threads(threads);
                let fe = eval(&w, true);
                assert!(
                    rel_diff(&fe, &pe) < 1e-4,
                    "{}: eval outputs differ on {threads} threads (tiles {tiles}): {}",
                    cfg.name(),
                    rel_diff(&fe, &pe)
                );
                let fe1 = eval(&single, true);
                assert!(
                    rel_diff(&fe1, &pe1) < 1e-4,
                    "{}: batch-1 eval outputs differ on {threads} threads (tiles {tiles}): {}",
                    cfg.name(),
                    rel_diff(&fe1, &pe1)
                );
            }
        }
    }
}

/// At the paper's size (256 hidden features, 12 residual blocks) the products
/// on the AMX tile unit keep the vector units' predictions: 1 window, and the
/// 3-window stack (198 graph nodes), at batch 1 and batch 3, on two threads.
#[test]
fn tile_path_keeps_paper_size_predictions() {
    let seqs = synth_subject(1, 600);
    for windows in [1, 3] {
        let cfg = ModelConfig {
            windows,
            fusion: Fusion::Stack,
            tau: 200.0,
            ..ModelConfig::default()
        };
        let net = Net::new(&cfg, 3).unwrap();
        if !net.eval_tiles() {
            eprintln!("no AMX tile unit here: the tile path is not exercised");
            return;
        }
        let back = cfg.history_frames(40.0) - cfg.history;
        let (w, _) = windows_of(&seqs, &cfg, &[back, back + 17, back + 90]);
        let single: Vec<candle_core::Tensor> =
            w.iter().map(|t| t.narrow(0, 1, 1).unwrap()).collect();
        for input in [&single, &w] {
            let eval = |tiles: bool| -> Vec<f32> {
                net.set_eval_tiles(tiles);
                net.forward_with(input, Mode::Eval, true)
                    .unwrap()
                    .frames
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            };
            let (vector, tile) = (eval(false), eval(true));
            let worst = vector
                .iter()
                .zip(&tile)
                .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(
                rel_diff(&tile, &vector) < 1e-4 && worst < 0.01,
                "{}: tile path off by {worst} mm (relative {})",
                cfg.name(),
                rel_diff(&tile, &vector)
            );
        }
    }
}

/// Data-parallel gradients equal the sample-weighted mean of one worker's
/// gradients over the same parts, and are deterministic. (Fast against plain
/// is `fast_path_matches_plain_path`'s job.)
#[test]
fn data_parallel_matches_plain_parts() {
    let seqs = synth_subject(1, 300);
    let cfg = tiny(1, Fusion::Stack);
    let net = Net::new(&cfg, 5).unwrap();
    let batch: Vec<Sample> = (0..10)
        .map(|i| Sample {
            seq: i % 4,
            start: 13 * i,
        })
        .collect();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let (loss, g, stats) = batch_gradients(&net, &seqs, &batch, 42, 2, Some(&pool)).unwrap();
    let (loss2, g2, _) = batch_gradients(&net, &seqs, &batch, 42, 2, Some(&pool)).unwrap();
    assert_eq!(loss, loss2);
    assert_eq!(g, g2);
    assert_eq!(stats.len(), 2);
    let a = part_gradients_with(&net, &seqs, &batch[..5], 0, 42, true).unwrap();
    let b = part_gradients_with(&net, &seqs, &batch[5..], 5, 42, true).unwrap();
    assert!(((a.loss + b.loss) / 2.0 - loss).abs() / loss < 1e-6);
    let global = g
        .iter()
        .flat_map(|v| v.iter())
        .fold(0f64, |m, x| m.max(x.abs() as f64));
    #[allow(clippy::needless_range_loop)]
    for k in 0..g.len() {
        let want: Vec<f32> = a.grads[k]
            .iter()
            .zip(&b.grads[k])
            .map(|(x, y)| (x + y) / 2.0)
            .collect();
        // Same arithmetic per part: only the weighting's rounding remains.
        let worst = g[k]
            .iter()
            .zip(&want)
            .fold(0f64, |m, (x, y)| m.max((x - y).abs() as f64));
        assert!(
            worst <= 1e-6 * global,
            "parameter {k}: differs by {worst} (largest gradient {global})"
        );
    }
}

/// Central finite differences agree with autograd (fused backward included).
#[test]
fn finite_difference_gradient_check() {
    // Inputs scaled to O(1) so a step of h stays in the locally linear regime
    // of the ReLU convolutions.
    let mut seqs = synth_subject(1, 200);
    for s in &mut seqs {
        s.frames.iter_mut().for_each(|x| *x *= 0.01);
    }
    for cfg in [
        ModelConfig {
            dropout: 0.0,
            ..tiny(1, Fusion::Stack)
        },
        ModelConfig {
            dropout: 0.0,
            ..tiny(2, Fusion::Attend)
        },
    ] {
        let net = Net::new(&cfg, 21).unwrap();
        let back = cfg.history_frames(40.0) - cfg.history;
        let (w, t) = windows_of(&seqs, &cfg, &[back, back + 9, back + 31, back + 77]);
        let mode = Mode::Train {
            seed: 1,
            batch_offset: 0,
        };
        let loss_of = |net: &Net| -> f64 {
            let f = net.forward_with(&w, mode, true).unwrap();
            mpjpe_loss(&f.frames, &t)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap() as f64
        };
        let f = net.forward_with(&w, mode, true).unwrap();
        let store = mpjpe_loss(&f.frames, &t).unwrap().backward().unwrap();
        let all_grads = net.gradients(&f, &store).unwrap();
        let mut checked = 0;
        let mut rng = model::rng::Rng::new(5);
        let names: Vec<String> = net.parameters().keys().cloned().collect();
        for (k, name) in names.iter().enumerate() {
            let var = &net.parameters()[name];
            let g: Vec<f64> = all_grads[k].iter().map(|&x| x as f64).collect();
            let norm = g.iter().map(|x| x * x).sum::<f64>().sqrt();
            if norm < 1e-2 {
                continue; // e.g. the bias before a training-mode batch norm (true gradient 0)
            }
            let orig = var
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            // Directional derivatives: along the gradient (expected ‖g‖) and along
            // a random ±1 direction restricted to the largest entries (expected ⟨g, d⟩).
            let along: Vec<f64> = g.iter().map(|x| x / norm).collect();
            let mut idx: Vec<usize> = (0..g.len()).collect();
            idx.sort_by(|&a, &b| g[b].abs().partial_cmp(&g[a].abs()).unwrap());
            let mut random = vec![0f64; g.len()];
            for &i in idx.iter().take(8) {
                random[i] = if rng.next_f64() < 0.5 { -1.0 } else { 1.0 } / 8f64.sqrt();
            }
            // gcn.in.w multiplies raw DCT coefficients (the DC term is large) before a
            // batch norm over 4 samples: too curved for a random-direction difference.
            let dirs = if name == "gcn.in.w" {
                vec![along]
            } else {
                vec![along, random]
            };
            for d in dirs {
                let want: f64 = g.iter().zip(&d).map(|(a, b)| a * b).sum();
                let h = 1e-3;
                let shifted = |sign: f64| -> Vec<f32> {
                    orig.iter()
                        .zip(&d)
                        .map(|(&p, &x)| (p as f64 + sign * h * x) as f32)
                        .collect()
                };
                net.set_parameter(
                    name,
                    &candle_core::Tensor::from_vec(shifted(1.0), var.dims(), var.device()).unwrap(),
                )
                .unwrap();
                let up = loss_of(&net);
                net.set_parameter(
                    name,
                    &candle_core::Tensor::from_vec(shifted(-1.0), var.dims(), var.device())
                        .unwrap(),
                )
                .unwrap();
                let down = loss_of(&net);
                net.set_parameter(
                    name,
                    &candle_core::Tensor::from_vec(orig.clone(), var.dims(), var.device()).unwrap(),
                )
                .unwrap();
                let fd = (up - down) / (2.0 * h);
                // f32 rounding of the loss bounds what a difference can resolve.
                let noise =
                    6.0 * (up.abs().max(down.abs()) as f32 * f32::EPSILON) as f64 / (2.0 * h);
                eprintln!("{}: {name}: fd {fd:.5} autograd {want:.5}", cfg.name());
                assert!(
                    (fd - want).abs() <= 0.1 * want.abs() + noise,
                    "{}: {name}: finite difference {fd}, autograd {want}",
                    cfg.name()
                );
                checked += 1;
            }
        }
        assert!(checked >= 10, "too few entries checked: {checked}");
    }
}

fn tiny_train(epochs: usize, skip: usize) -> TrainConfig {
    TrainConfig {
        epochs,
        skip,
        batch: 16,
        lr: 2e-3,
        max_norm: 1.0,
        seed: 7,
        workers: 2,
        val_skip: 40,
        precision: model::Precision::F32,
    }
}

/// A few hundred steps on periodic synthetic data lower the loss clearly.
#[test]
fn training_lowers_the_loss() {
    let train_seqs: Vec<_> = [1, 6].iter().flat_map(|&s| synth_subject(s, 400)).collect();
    let val_seqs = synth_subject(11, 200);
    let dir = tempfile::tempdir().unwrap();
    let inputs = TrainInputs {
        model: tiny(1, Fusion::Stack),
        train: tiny_train(12, 2),
        train_seqs: &train_seqs,
        val_seqs: &val_seqs,
        data_desc: "synthetic".into(),
        stop_after: None,
        device: candle_core::Device::Cpu,
    };
    // 8 sequences × ~170 starts / 2 / 16 ≈ 43 steps per epoch, ~500 steps.
    let state = model::train::train(
        &inputs,
        &dir.path().join("run"),
        false,
        false,
        &common::Recorder,
    )
    .unwrap();
    let first = state.train_loss[0];
    let last = *state.train_loss.last().unwrap();
    assert!(last < 0.5 * first, "train loss {first} -> {last}");
    assert!(state.val_mpjpe.last().unwrap() < &state.val_mpjpe[0]);
    // The curves are redrawn into the checkpoint with every epoch's numbers.
    assert_eq!(
        std::fs::read_to_string(dir.path().join("run").join("training.png")).unwrap(),
        format!(
            "{} {:?} {:?}",
            inputs.model.name(),
            state.train_loss,
            state.val_mpjpe
        )
    );
}

/// Stopping after one epoch and resuming equals the uninterrupted run, bit for bit.
#[test]
fn resume_equals_uninterrupted() {
    let train_seqs = synth_subject(1, 260);
    let val_seqs = synth_subject(11, 200);
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(2, Fusion::Stack);
    let mk = |stop| TrainInputs {
        model: cfg.clone(),
        train: tiny_train(3, 7),
        train_seqs: &train_seqs,
        val_seqs: &val_seqs,
        data_desc: "synthetic".into(),
        stop_after: stop,
        device: candle_core::Device::Cpu,
    };
    let a = dir.path().join("a");
    let b = dir.path().join("b");
    let sa = model::train::train(&mk(None), &a, false, false, &model::NoFigures).unwrap();
    let s1 = model::train::train(&mk(Some(1)), &b, false, false, &model::NoFigures).unwrap();
    assert_eq!(s1.epoch, 1);
    let sb = model::train::train(&mk(None), &b, true, false, &model::NoFigures).unwrap();
    assert_eq!(sa.epoch, 3);
    assert_eq!(sa.train_loss, sb.train_loss);
    assert_eq!(sa.val_mpjpe, sb.val_mpjpe);
    assert_eq!(sa.rng, sb.rng);
    let na = model::checkpoint::load_model(&a)
        .unwrap()
        .tensors()
        .unwrap();
    let nb = model::checkpoint::load_model(&b)
        .unwrap()
        .tensors()
        .unwrap();
    for (k, t) in &na {
        let x = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let y = nb[k].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(x, y, "{k} differs after resume");
    }
    // A different training config refuses to resume.
    let mut other = mk(None);
    other.train.lr = 1e-3;
    let err = model::train::train(&other, &b, true, false, &model::NoFigures)
        .err()
        .unwrap();
    assert!(
        format!("{err:#}").contains("training config differs"),
        "{err:#}"
    );
    assert!(
        format!("{err:#}").contains("lr: 0.002 in the checkpoint, 0.001 requested"),
        "{err:#}"
    );
}

#[test]
fn save_load_gives_identical_outputs() {
    let seqs = synth_subject(1, 300);
    for cfg in [tiny(1, Fusion::Stack), tiny(3, Fusion::Attend)] {
        let net = Net::new(&cfg, 9).unwrap();
        let back = cfg.history_frames(40.0) - cfg.history;
        let (w, _) = windows_of(&seqs, &cfg, &[back, back + 40]);
        let f = net
            .forward_with(
                &w,
                Mode::Train {
                    seed: 3,
                    batch_offset: 0,
                },
                true,
            )
            .unwrap();
        net.update_running(&[f.stats]);
        let dir = tempfile::tempdir().unwrap();
        model::checkpoint::save_model(&dir.path().join("m"), &net).unwrap();
        let loaded = model::checkpoint::load_model(&dir.path().join("m")).unwrap();
        assert_eq!(*loaded.config(), cfg);
        let a = net
            .forward_with(&w, Mode::Eval, true)
            .unwrap()
            .frames
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let b = loaded
            .forward_with(&w, Mode::Eval, true)
            .unwrap()
            .frames
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(a, b);
        // The public predictor agrees with the network on the same history.
        let pred = model::Predictor::load(&dir.path().join("m")).unwrap();
        let need = pred.history_frames(40.0);
        let hist = &seqs[0].poses[..need];
        let out = pred.predict(hist, 40.0).unwrap();
        assert_eq!(out.len(), pred.future_frames());
        let s = Sample {
            seq: 0,
            start: need - cfg.history,
        };
        let direct = model::eval::predict_samples(&loaded, &seqs, &[s]).unwrap();
        assert_eq!(out, direct[0]);
        // One batch of three histories gives each its own prediction.
        let hists: Vec<&[motion::fk::Pose]> = (0..3)
            .map(|k| &seqs[0].poses[7 * k..7 * k + need])
            .collect();
        let batch = pred.predict_batch(&hists, 40.0).unwrap();
        assert_eq!(batch.len(), 3);
        for (h, b) in hists.iter().zip(&batch) {
            let one = pred.predict(h, 40.0).unwrap();
            for (p, q) in one.iter().zip(b) {
                for j in 0..p.len() {
                    assert!((p[j] - q[j]).length() < 1e-3, "{:?} vs {:?}", p[j], q[j]);
                }
            }
        }
        assert_ne!(batch[0], batch[1]);
        let short = pred.predict(&hist[1..], 40.0).err().unwrap();
        assert!(format!("{short}").contains("needs"), "{short}");
    }
}

#[test]
fn stack_gate_and_control() {
    let seqs = synth_subject(1, 300);
    // Shift off the exact 40-frame cycle so the windows differ.
    let cfg = ModelConfig {
        offset: 3,
        ..tiny(3, Fusion::Stack)
    };
    let back = cfg.history_frames(40.0) - cfg.history;
    let (w, _) = windows_of(&seqs, &cfg, &[back]);
    let run = |c: &ModelConfig| {
        let net = Net::new(c, 4).unwrap();
        net.forward_with(&w, Mode::Eval, true)
            .unwrap()
            .frames
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    // τ = 1 mm: the gate is ~0 for real differences, the same as the zeroed control.
    let faithful = run(&ModelConfig {
        tau: 1.0,
        ..cfg.clone()
    });
    let zeroed = run(&ModelConfig {
        zero_older: true,
        ..cfg.clone()
    });
    let wide = run(&ModelConfig {
        tau: 1e5,
        ..cfg.clone()
    });
    assert!(rel_diff(&faithful, &zeroed) < 1e-5);
    assert!(rel_diff(&wide, &zeroed) > 1e-3);
}

/// Training through the fast path follows the plain path's loss curve: the same
/// initialisation, batches, dropout masks and optimizer, step after step.
#[test]
fn fast_and_plain_training_follow_the_same_loss_curve() {
    let seqs = synth_subject(1, 300);
    for cfg in [tiny(1, Fusion::Stack), tiny(3, Fusion::Attend)] {
        let back = cfg.history_frames(40.0) - cfg.history;
        let nets = [Net::new(&cfg, 8).unwrap(), Net::new(&cfg, 8).unwrap()];
        let mut adams = [
            model::train::Adam::new(&nets[0]),
            model::train::Adam::new(&nets[1]),
        ];
        let mut curves = [Vec::new(), Vec::new()];
        for step in 0..25 {
            let batch: Vec<Sample> = (0..8)
                .map(|i| Sample {
                    seq: (step + i) % seqs.len(),
                    start: back + (37 * step + 11 * i) % 150,
                })
                .collect();
            for (k, fast) in [true, false].into_iter().enumerate() {
                let r = part_gradients_with(&nets[k], &seqs, &batch, 0, step as u64, fast).unwrap();
                let mut g = r.grads;
                model::train::clip_global_norm(&mut g, 1.0);
                adams[k].update(&nets[k], &g, 5e-4).unwrap();
                nets[k].update_running(&[r.stats]);
                curves[k].push(r.loss as f64);
            }
        }
        let worst = curves[0]
            .iter()
            .zip(&curves[1])
            .map(|(f, p)| (f - p).abs() / p.abs())
            .fold(0f64, f64::max);
        eprintln!(
            "{}: largest relative loss difference over 25 steps {worst:.2e}",
            cfg.name()
        );
        for (step, (f, p)) in curves[0].iter().zip(&curves[1]).enumerate() {
            assert!(
                (f - p).abs() <= 1e-5 * p.abs(),
                "{}: step {step}: fast loss {f}, plain loss {p}",
                cfg.name()
            );
        }
        // The curve moved: this compares training, not two idle networks.
        assert!(
            curves[1][24] < curves[1][0],
            "{}: {:?}",
            cfg.name(),
            curves[1]
        );
    }
}

/// A joint predicted exactly (distance 0) adds 0 to the loss's gradient, as
/// torch.norm's subgradient; elsewhere the gradient is the unit direction
/// (pred − target)/‖pred − target‖ over the number of joint-frames.
#[test]
fn loss_gradient_at_an_exactly_predicted_joint() {
    use candle_core::{Device, Tensor, Var};
    // [B = 1, T = 2, 2 joints]: frame 0's joint 1 equals its target exactly.
    let pred = vec![
        1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0, 0.5, -1.0, 2.0, 7.0, 7.0, 7.0,
    ];
    let mut target = pred.clone();
    let offsets = [
        [3.0f32, 4.0, 0.0],
        [0.0; 3],
        [1.0, 2.0, 2.0],
        [0.0, 0.0, -2.0],
    ];
    for (j, o) in offsets.iter().enumerate() {
        for c in 0..3 {
            target[3 * j + c] -= o[c];
        }
    }
    let p = Var::from_tensor(&Tensor::from_vec(pred, (1, 2, 6), &Device::Cpu).unwrap()).unwrap();
    let t = Tensor::from_vec(target, (1, 2, 6), &Device::Cpu).unwrap();
    let loss = mpjpe_loss(p.as_tensor(), &t).unwrap();
    let value = loss.to_scalar::<f32>().unwrap();
    assert!(
        (value - (5.0 + 0.0 + 3.0 + 2.0) / 4.0).abs() < 1e-6,
        "loss {value}"
    );
    let g = loss
        .backward()
        .unwrap()
        .get(p.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    for (j, o) in offsets.iter().enumerate() {
        let norm = o.iter().map(|x| x * x).sum::<f32>().sqrt();
        for c in 0..3 {
            let want = if norm == 0.0 { 0.0 } else { o[c] / norm / 4.0 };
            let got = g[3 * j + c];
            assert!(
                (got - want).abs() < 1e-6,
                "joint-frame {j}, coordinate {c}: gradient {got}, expected {want}"
            );
        }
    }
}

/// A training batch in which one sample's joint is predicted exactly (the
/// observed frames are reproduced to ~10 µm late in training, so this happens)
/// gives finite gradients for every parameter, on both paths.
#[test]
fn exact_prediction_keeps_gradients_finite() {
    let seqs = synth_subject(1, 300);
    let cfg = tiny(3, Fusion::Attend);
    let net = Net::new(&cfg, 11).unwrap();
    let back = cfg.history_frames(40.0) - cfg.history;
    let (w, t) = windows_of(&seqs, &cfg, &[back, back + 5, back + 23, back + 61]);
    let mode = Mode::Train {
        seed: 99,
        batch_offset: 0,
    };
    for fast in [true, false] {
        let f = net.forward_with(&w, mode, fast).unwrap();
        let (b, frames, feats) = f.frames.dims3().unwrap();
        // Sample 2, observed frame 3, joint 7: target := prediction.
        let pv = f.frames.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let mut tv = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let at = (2 * frames + 3) * feats + 3 * 7;
        tv[at..at + 3].copy_from_slice(&pv[at..at + 3]);
        let target = candle_core::Tensor::from_vec(tv, (b, frames, feats), net.device()).unwrap();
        let loss = mpjpe_loss(&f.frames, &target).unwrap();
        assert!(loss.to_scalar::<f32>().unwrap().is_finite());
        let store = loss.backward().unwrap();
        let grads = net.gradients(&f, &store).unwrap();
        for ((name, _), g) in net.parameters().iter().zip(&grads) {
            let bad = g.iter().filter(|x| !x.is_finite()).count();
            assert_eq!(bad, 0, "fast {fast}: {bad} non-finite gradients of {name}");
        }
        // Not a vacuous check: the gradients are non-zero.
        assert!(grads.iter().flatten().any(|&x| x != 0.0));
    }
}
