//! Mixed-precision training against f32 training on the real data.

use model::data::Sample;
use model::net::Net;
use model::runtime::Unit;
use model::train::{batch_gradients, clip_global_norm, Adam};
use model::{Fusion, ModelConfig, Precision};

/// The losses of `steps` training steps of `net` (batches of 16 drawn from the
/// start frames in a fixed order), as `neft train` takes them: two
/// data-parallel workers, global-norm clipping, Adam, running statistics.
fn loss_curve(
    net: &Net,
    seqs: &[model::data::Sequence],
    samples: &[Sample],
    steps: usize,
) -> Vec<f64> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let mut adam = Adam::new(net);
    (0..steps)
        .map(|k| {
            let batch: Vec<Sample> = (0..16)
                .map(|i| samples[(k * 16 + i) * 7919 % samples.len()])
                .collect();
            let (loss, mut g, stats) =
                batch_gradients(net, seqs, &batch, 1000 + k as u64, 2, Some(&pool)).unwrap();
            clip_global_norm(&mut g, 1.0);
            adam.update(net, &g, 5e-4).unwrap();
            net.update_running(&stats);
            loss as f64
        })
        .collect()
}

/// bf16 training (bf16 operands, f32 accumulation) follows f32 training from the
/// same seed: over 200 steps on Human3.6M subject S1 the loss curves (means of
/// 20-step windows) stay within 2 % relative, on every bf16 unit this CPU has.
/// A reduced network (hidden 64, 4 residual blocks, 64 convolution channels)
/// keeps the test short; its products have the paper network's shapes in all
/// but width.
#[test]
fn bf16_training_follows_f32_loss_curve() {
    let Some(dir) = testkit::h36m_dir() else {
        return;
    };
    let periods = model::data::PeriodSource::None;
    let seqs = model::data::load(&dir, &[1], &periods).unwrap();
    let cfg = ModelConfig {
        windows: 1,
        fusion: Fusion::Stack,
        hidden: 64,
        stages: 4,
        conv_channels: 64,
        ..ModelConfig::default()
    };
    let samples = model::data::training_samples(&seqs, &cfg, 5).unwrap();
    let steps = 200;
    let reference = Net::new(&cfg, 3).unwrap();
    reference.set_precision(Precision::F32);
    let f32_curve = loss_curve(&reference, &seqs, &samples, steps);
    let windows = |c: &[f64]| -> Vec<f64> {
        c.chunks(20)
            .map(|w| w.iter().sum::<f64>() / w.len() as f64)
            .collect()
    };
    let f32_windows = windows(&f32_curve);
    eprintln!("f32 loss per 20 steps: {f32_windows:.2?}");
    // Training moved: the comparison is of learning curves, not idle networks.
    assert!(
        f32_windows[9] < 0.9 * f32_windows[0],
        "f32 loss did not fall: {f32_windows:?}"
    );
    let mut compared = 0;
    for unit in [Unit::Amx, Unit::Avx512Bf16] {
        if !unit.usable() {
            eprintln!("{}: not on this CPU, not compared", unit.name());
            continue;
        }
        let net = Net::new(&cfg, 3).unwrap();
        net.force_unit(unit);
        assert_eq!(net.product_unit(), unit);
        let curve = loss_curve(&net, &seqs, &samples, steps);
        let w = windows(&curve);
        let worst = w
            .iter()
            .zip(&f32_windows)
            .map(|(b, f)| (b - f).abs() / f)
            .fold(0f64, f64::max);
        eprintln!(
            "{}: loss per 20 steps {w:.2?}; largest relative difference {:.2} %",
            unit.name(),
            100.0 * worst
        );
        assert!(
            worst < 0.02,
            "{}: {w:?} vs f32 {f32_windows:?}",
            unit.name()
        );
        // bf16 really changed the arithmetic (the comparison is not of two f32 runs).
        assert_ne!(curve, f32_curve, "{}", unit.name());
        compared += 1;
    }
    if compared == 0 {
        // No bf16 unit: `--precision bf16` must be exactly the f32 run, not a
        // third arithmetic that nothing above compared.
        let net = Net::new(&cfg, 3).unwrap();
        net.set_precision(Precision::Bf16);
        assert_eq!(net.product_unit(), Unit::F32);
        assert_eq!(loss_curve(&net, &seqs, &samples, steps), f32_curve);
        eprintln!("no bf16 unit on this CPU: bf16 training ran in f32, the same losses");
    }
}

/// A network set to bf16 records the unit chosen at run time; f32 uses none.
#[test]
fn precision_selects_a_unit() {
    let cfg = ModelConfig {
        hidden: 16,
        stages: 1,
        conv_channels: 8,
        ..ModelConfig::default()
    };
    let net = Net::new(&cfg, 1).unwrap();
    assert_eq!(net.precision(), Precision::F32);
    assert_eq!(net.product_unit(), Unit::F32);
    net.set_precision(Precision::Bf16);
    assert_eq!(net.product_unit(), Unit::selected());
    assert!(net.product_unit().usable());
    // Forcing a unit the CPU lacks falls back to the best one below it.
    for unit in [Unit::Amx, Unit::Avx512Bf16, Unit::F32] {
        net.force_unit(unit);
        let got = net.product_unit();
        assert!(got <= unit && got.usable(), "{unit:?} -> {got:?}");
    }
}

/// Evaluation in bf16 stays close to f32 on every unit (the tile path keeps
/// only the hi parts of its split operands; the vector path runs the bf16
/// kernels), and really differs from it.
#[test]
fn bf16_predictions_stay_close_to_f32() {
    let cfg = ModelConfig {
        windows: 1,
        fusion: Fusion::Stack,
        hidden: 64,
        stages: 3,
        conv_channels: 32,
        ..ModelConfig::default()
    };
    let net = Net::new(&cfg, 5).unwrap();
    let mut s = 17u64;
    let mut walk = vec![0f32; 3 * cfg.history * 66];
    for t in 1..3 * cfg.history {
        for j in 0..66 {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let step = ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 20.0;
            walk[t * 66 + j] = walk[(t - 1) * 66 + j] + step;
        }
    }
    let x = candle_core::Tensor::from_vec(walk, (3, cfg.history, 66), &candle_core::Device::Cpu)
        .unwrap();
    let predict = |net: &Net| -> Vec<f32> {
        net.forward_with(std::slice::from_ref(&x), model::Mode::Eval, true)
            .unwrap()
            .frames
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    net.set_precision(Precision::F32);
    let reference = predict(&net);
    let scale = reference.iter().map(|v| v.abs()).fold(0f32, f32::max);
    for (unit, tiles) in [
        (Unit::Amx, true),
        (Unit::Amx, false),
        (Unit::Avx512Bf16, true),
    ] {
        if !unit.usable() {
            eprintln!("{}: not on this CPU, not compared", unit.name());
            continue;
        }
        net.force_unit(unit);
        net.set_eval_tiles(tiles);
        let got = predict(&net);
        let worst = got
            .iter()
            .zip(&reference)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        eprintln!(
            "{} (tiles {tiles}): largest difference {worst:.3} of outputs up to {scale:.0}",
            unit.name()
        );
        assert!(worst < 1e-2 * scale, "{}: {worst} of {scale}", unit.name());
        assert_ne!(got, reference, "{} computed in f32", unit.name());
    }
    // Without a bf16 unit, bf16 evaluation is the f32 evaluation, bit for bit.
    net.set_eval_tiles(true);
    net.set_precision(Precision::Bf16);
    if net.product_unit() == Unit::F32 {
        assert_eq!(predict(&net), reference);
        eprintln!("no bf16 unit on this CPU: bf16 evaluation ran in f32, the same outputs");
    }
}
