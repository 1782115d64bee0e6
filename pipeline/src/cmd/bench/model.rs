//! `neft bench model`: training throughput and batch-1 prediction latency of the
//! models, beside the PyTorch reference's figures where `cargo xtask torch-ref`
//! measured them.

use crate::stats::percentile;
use anyhow::Context;
use model::data::{Sample, Sequence};
use model::{Fusion, ModelConfig, Predictor};
use motion::fk::Pose;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args, Clone, Debug)]
pub struct BenchModelArgs {
    /// Timed training steps per model (after warm-up; 1 to 100000).
    #[arg(long, default_value_t = 10, value_parser = crate::limits::count(1, 100_000))]
    pub steps: usize,
    /// Warm-up steps per model (0 to 100000).
    #[arg(long, default_value_t = 2, value_parser = crate::limits::count(0, 100_000))]
    pub warmup: usize,
    /// Batch-1 predictions timed per model (1 to 100000).
    #[arg(long, default_value_t = 50, value_parser = crate::limits::count(1, 100_000))]
    pub predictions: usize,
    /// Samples per training batch (1 to 65536).
    #[arg(long, default_value_t = 32, value_parser = crate::limits::count(1, 65_536))]
    pub batch: usize,
    /// Data-parallel training workers (1 to 1024).
    #[arg(long, default_value_t = 2, value_parser = crate::limits::count(1, 1024))]
    pub workers: usize,
    /// Compute device: cpu, or cuda[:N] in builds with the `cuda` feature
    /// (one worker there).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Threads of one batch-1 prediction on the CPU (1 or 2; at most 1024).
    #[arg(long, default_value_t = 2, value_parser = crate::limits::count(1, 1024))]
    pub predict_threads: usize,
    /// Models to measure (comma-separated subset of 1w,3w-stack,3w-attend).
    #[arg(long, default_value = "1w,3w-stack,3w-attend")]
    pub models: String,
    /// Precisions of our matrix products to measure, each model in each
    /// (comma-separated subset of f32,bf16).
    #[arg(long, default_value = "f32,bf16")]
    pub precision: String,
    /// The PyTorch reference's figures for the same workloads, as
    /// `cargo xtask torch-ref --out FILE` writes them: printed beside ours, with
    /// the ratios. Without it only our figures are printed.
    #[arg(long)]
    pub torch_ref: Option<PathBuf>,
}

/// Random-walk sequences standing in for data (speed does not depend on values).
fn bench_sequences(frames: usize) -> Vec<Sequence> {
    let mut rng = model::rng::Rng::new(3);
    (0..2)
        .map(|k| {
            let mut v = vec![0f32; frames * 66];
            for t in 1..frames {
                for j in 0..66 {
                    v[t * 66 + j] = v[(t - 1) * 66 + j] + (rng.next_f64() as f32 - 0.5) * 20.0;
                }
            }
            Sequence {
                id: motion::dataset::SequenceId::new(1, "walking", k + 1),
                path: PathBuf::from("bench"),
                poses: vec![[model::glam::DVec3::ZERO; 32]; frames],
                frames: v,
                period_25hz: Some(40.0),
            }
        })
        .collect()
}

struct BenchRow {
    name: String,
    /// Multiply-adds of one sample's matrix products.
    products: model::ProductCount,
    precision: model::Precision,
    unit: &'static str,
    params: usize,
    train_sps: f64,
    median_ms: f64,
    p90_ms: f64,
}

fn bench_one(
    cfg: &ModelConfig,
    precision: model::Precision,
    a: &BenchModelArgs,
    seqs: &[Sequence],
) -> anyhow::Result<BenchRow> {
    let device = model::select_device(&a.device)?;
    let workers = if device.is_cpu() { a.workers } else { 1 };
    let net = model::Net::new(cfg, 1)?.to_device(&device)?;
    net.set_eval_threads(a.predict_threads);
    net.set_precision(precision);
    let unit = if device.is_cpu() {
        net.product_unit().name()
    } else {
        "f32"
    };
    let mut adam = model::train::Adam::new(&net);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(workers.max(1))
        .build()?;
    let back = cfg.history_frames(40.0) - cfg.history;
    let batch: Vec<Sample> = (0..a.batch)
        .map(|i| Sample {
            seq: i % 2,
            start: back + 7 * i,
        })
        .collect();
    let mut times = Vec::new();
    for s in 0..(a.warmup + a.steps) {
        let t0 = Instant::now();
        let step = model::train::Step {
            seed: s as u64,
            workers,
            lr: 1e-5,
            max_norm: 1.0,
        };
        step.run(&net, &mut adam, seqs, &batch, &pool)?;
        if s >= a.warmup {
            times.push(t0.elapsed().as_secs_f64());
        }
    }
    times.sort_by(|x, y| x.partial_cmp(y).unwrap());
    let train_sps = a.batch as f64 / percentile(&times, 0.5);
    let pred = Predictor::from_net(net);
    let hist: Vec<Pose> = (0..pred.history_frames(40.0))
        .map(|t| {
            let mut p = [model::glam::DVec3::ZERO; 32];
            for (j, q) in p.iter_mut().enumerate() {
                *q = model::glam::DVec3::splat((t * 3 + j) as f64);
            }
            p
        })
        .collect();
    let mut lat = Vec::new();
    for i in 0..(a.predictions + 5) {
        let t0 = Instant::now();
        let out = pred.predict(&hist, 40.0)?;
        std::hint::black_box(out);
        if i >= 5 {
            lat.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    lat.sort_by(|x, y| x.partial_cmp(y).unwrap());
    Ok(BenchRow {
        name: cfg.name(),
        products: cfg.product_count(),
        precision,
        unit,
        params: pred.net().parameter_count(),
        train_sps,
        median_ms: percentile(&lat, 0.5),
        p90_ms: percentile(&lat, 0.9),
    })
}

/// The f32 FMA peak (GFLOP/s) on `train` and on `predict` threads, printed.
fn fma_peaks(train: usize, predict: usize) -> (Option<f64>, Option<f64>) {
    let time = std::time::Duration::from_millis(300);
    let Some(p) = model::runtime::fma_peak(train, time) else {
        println!("f32 FMA peak: no vector FMA unit to measure here");
        return (None, None);
    };
    let on = |threads: usize| match threads {
        1 => Some(p.one),
        t if t == p.threads => Some(p.all),
        t => model::runtime::fma_peak(t, time).map(|q| q.all),
    };
    let (t, q) = (on(train), on(predict));
    let mut line = format!(
        "f32 FMA peak measured now ({} loop): {:.1} GFLOP/s on one thread, {:.1} on {} at once",
        p.isa, p.one, p.all, p.threads
    );
    if let (Some(q), false) = (q, predict == 1 || predict == p.threads) {
        line += &format!(", {q:.1} on {predict}");
    }
    println!("{line}");
    println!("GFLOP/s count one sample's matrix products (ModelConfig::product_count); % is of the peak on the threads the workload uses (products on the AMX tile unit can exceed it)");
    (t, q)
}

pub fn run(a: &BenchModelArgs) -> anyhow::Result<()> {
    model::runtime::configure_threads();
    let seqs = bench_sequences(400);
    let configs = [
        ModelConfig::default(),
        ModelConfig {
            windows: 3,
            fusion: Fusion::Stack,
            ..ModelConfig::default()
        },
        ModelConfig {
            windows: 3,
            fusion: Fusion::Attend,
            ..ModelConfig::default()
        },
    ];
    // Fail before any output on a device this build or machine cannot use, or
    // on a reference file that cannot be read.
    model::select_device(&a.device)?;
    let torch = a.torch_ref.as_deref().map(read_torch_report).transpose()?;
    let precisions: Vec<model::Precision> = a
        .precision
        .split(',')
        .map(|p| p.trim().parse::<model::Precision>())
        .collect::<anyhow::Result<_>>()
        .context("--precision")?;
    let wanted: Vec<&str> = a.models.split(',').map(str::trim).collect();
    for w in &wanted {
        anyhow::ensure!(
            configs.iter().any(|c| c.name() == *w),
            "--models: unknown model `{w}` (expected 1w, 3w-stack, 3w-attend)"
        );
    }

    println!(
        "neft bench model: device {}, batch {}, {} workers, {} threads per prediction, RAYON_NUM_THREADS={}, median of {} steps after {} warm-up",
        a.device,
        a.batch,
        a.workers,
        a.predict_threads,
        std::env::var("RAYON_NUM_THREADS").unwrap_or_default(),
        a.steps,
        a.warmup
    );
    if a.device == "cpu" {
        println!(
            "f32 prediction products: {}",
            if model::runtime::amx_available() {
                "AMX tile unit (f32 split into bf16 parts, f32 accumulation; NEFT_AMX=0 for the vector units)"
            } else {
                "vector units (no AMX tile unit here, or NEFT_AMX=0)"
            }
        );
        let unit = model::runtime::Unit::selected();
        println!(
            "bf16 products (f32 accumulation): {} ({}; {}=avx512bf16 or f32 forces a lower unit)",
            unit.name(),
            match unit {
                model::runtime::Unit::Amx => "AMX tile unit",
                model::runtime::Unit::Avx512Bf16 =>
                    "AVX512-BF16 vdpbf16ps, no AMX here or NEFT_AMX=0",
                model::runtime::Unit::F32 => "no bf16 unit here: f32 products",
            },
            model::runtime::UNIT_VAR
        );
    }
    // The arithmetic units' ceiling, measured now: training runs on `workers`
    // threads, a prediction on `predict_threads`.
    let (train_peak, predict_peak) = match a.device.as_str() {
        "cpu" => fma_peaks(a.workers, a.predict_threads),
        _ => (None, None),
    };
    let share = |gflops: f64, peak: Option<f64>| match peak {
        Some(p) => format!("{gflops:.1} ({:.0} %)", 100.0 * gflops / p),
        None => format!("{gflops:.1}"),
    };
    println!("| model | precision | product unit | parameters | train samples/s | batch-1 predict median ms | p90 ms | train GFLOP/s | predict GFLOP/s |");
    println!("|---|---|---|---|---|---|---|---|---|");
    let mut rows = Vec::new();
    for cfg in configs
        .iter()
        .filter(|c| wanted.contains(&c.name().as_str()))
    {
        for &precision in &precisions {
            let r = bench_one(cfg, precision, a, &seqs)?;
            println!(
                "| {} | {} | {} | {} | {:.1} | {:.2} | {:.2} | {} | {} |",
                r.name,
                r.precision,
                r.unit,
                r.params,
                r.train_sps,
                r.median_ms,
                r.p90_ms,
                share(r.products.training_flop() * r.train_sps / 1e9, train_peak),
                share(
                    r.products.prediction_flop() / r.median_ms / 1e6,
                    predict_peak
                )
            );
            rows.push(r);
        }
    }
    match torch {
        Some(t) => {
            println!(
                "PyTorch {} reference (bench/torch_bench.py, {} threads, same workloads; eager-bf16 = torch.autocast(\"cpu\", dtype=torch.bfloat16), compile = torch.compile)",
                t.torch_version, t.threads
            );
            println!("| model | PyTorch configuration | parameters | train samples/s | predict median ms | p90 ms |");
            println!("|---|---|---|---|---|---|");
            for p in &t.models {
                println!(
                    "| {} | {} | {} | {:.1} | {:.2} | {:.2} |",
                    p.name,
                    p.config,
                    p.parameters,
                    p.train_samples_per_s,
                    p.predict_median_ms,
                    p.predict_p90_ms
                );
            }
            println!("Ours against the fastest PyTorch configuration of each model (training: highest samples/s; prediction: lowest median); ratios > 1: ours faster");
            println!("| model | precision | fastest PyTorch training | train ours/PyTorch | 3× PyTorch training, GFLOP/s (share of peak) | fastest PyTorch prediction | median PyTorch/ours | p90 PyTorch/ours |");
            println!("|---|---|---|---|---|---|---|---|");
            for r in &rows {
                let peers: Vec<_> = t.models.iter().filter(|p| p.name == r.name).collect();
                anyhow::ensure!(
                    !peers.is_empty(),
                    "PyTorch reference has no figures for {}",
                    r.name
                );
                for p in &peers {
                    anyhow::ensure!(
                        p.parameters == r.params,
                        "{}: PyTorch model has {} parameters, ours {}",
                        r.name,
                        p.parameters,
                        r.params
                    );
                }
                let train = peers
                    .iter()
                    .max_by(|x, y| x.train_samples_per_s.total_cmp(&y.train_samples_per_s))
                    .unwrap();
                let pred = peers
                    .iter()
                    .min_by(|x, y| x.predict_median_ms.total_cmp(&y.predict_median_ms))
                    .unwrap();
                println!(
                    "| {} | {} | {} {:.1}/s | {:.2} | {} | {} {:.2} ms | {:.2} | {:.2} |",
                    r.name,
                    r.precision,
                    train.config,
                    train.train_samples_per_s,
                    r.train_sps / train.train_samples_per_s,
                    share(
                        3.0 * r.products.training_flop() * train.train_samples_per_s / 1e9,
                        train_peak
                    ),
                    pred.config,
                    pred.predict_median_ms,
                    pred.predict_median_ms / r.median_ms,
                    pred.predict_p90_ms / r.p90_ms
                );
            }
        }
        None => println!(
            "(no PyTorch reference figures: `cargo xtask torch-ref --out FILE` measures them, `--torch-ref FILE` prints them beside ours; `just bench` does both)"
        ),
    }
    Ok(())
}

/// Figures of one model in one PyTorch configuration, as `bench/torch_bench.py`
/// prints them.
#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct TorchRow {
    name: String,
    /// eager, eager-bf16 (bf16 autocast), compile (torch.compile) or compile-bf16.
    config: String,
    parameters: usize,
    train_samples_per_s: f64,
    predict_median_ms: f64,
    predict_p90_ms: f64,
}

#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct TorchReport {
    torch_version: String,
    threads: usize,
    models: Vec<TorchRow>,
}

fn read_torch_report(path: &std::path::Path) -> anyhow::Result<TorchReport> {
    let text = motion::format::read_text(path)
        .with_context(|| format!("--torch-ref {}", path.display()))?;
    let report: TorchReport = serde_json::from_str(&text).map_err(|e| {
        anyhow::anyhow!(
            "--torch-ref {}:{}: not the JSON of `cargo xtask torch-ref`: {e}",
            path.display(),
            e.line()
        )
    })?;
    for r in &report.models {
        anyhow::ensure!(
            r.train_samples_per_s.is_finite()
                && r.train_samples_per_s > 0.0
                && r.predict_median_ms.is_finite()
                && r.predict_median_ms > 0.0
                && r.predict_p90_ms.is_finite()
                && r.predict_p90_ms > 0.0,
            "--torch-ref {}: model {} ({}): figures must be positive numbers",
            path.display(),
            motion::names::shown(&r.name),
            motion::names::shown(&r.config)
        );
    }
    Ok(report)
}
