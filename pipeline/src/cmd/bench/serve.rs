//! `neft bench serve`: what predicting ahead buys a viewer behind a delayed link,
//! and what it costs the server.
//!
//! Each S5 sequence is sent as `neft stream` sends it (50 Hz VMC bundles, the
//! root kept) through the emulated link (one-way delay, ±jitter, loss; seeded)
//! into `live::server` on a virtual clock. A viewer beside the server shows, at
//! every 20 ms display tick, the latest answer that has arrived; its error is
//! against the sender's true pose at the tick (MPJPE over the 32 joints, mm):
//! root-relative (the pose) and in the world (root included, what the viewer
//! sees). Methods: the latest received pose as it is, constant-velocity
//! extrapolation of every joint (dead reckoning) and the model, both of the
//! latter through the same server (same resampling, root extrapolation and IK),
//! with `ahead` the link's nominal delay; and the first model again with `--ahead
//! auto`, the delay measured from the bundles' time tags (the sender's clock).

use crate::cmd::serve::load_predictor;
use crate::stats::percentile;
use anyhow::Context;
use live::forecast::{DeadReckoning, Forecaster, ModelForecaster};
use live::link::{schedule, Link, LinkConfig};
use live::server::{Ahead, Sample, Server, ServerConfig};
use live::vmc::{self, BoneState, Bones, Transform};
use motion::dataset::SequenceId;
use motion::fk::Pose;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args, Clone, Debug)]
pub struct BenchServeArgs {
    /// Checkpoint folders to measure (comma-separated; the first also gives the timings).
    #[arg(long, value_delimiter = ',', required = true)]
    pub checkpoint: Vec<PathBuf>,
    /// Data folder with the S5 sequences (raw Human3.6M: a live stream is not retimed).
    #[arg(long)]
    pub data: PathBuf,
    /// Sequences sent (comma-separated).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "S5/walking_1,S5/walking_2,S5/walkingtogether_1,S5/walkingtogether_2"
    )]
    pub sequences: Vec<SequenceId>,
    /// One-way delays (ms, comma-separated, each 0 to 400).
    #[arg(long, value_delimiter = ',', default_value = "50,100,200,300,400")]
    pub delays: Vec<f64>,
    /// Jitter (± ms, uniform; 0 to 1000).
    #[arg(long, default_value_t = 20.0, value_parser = crate::limits::non_negative(1000.0))]
    pub jitter: f64,
    /// Loss probability (0 to 1).
    #[arg(long, default_value_t = 0.02, value_parser = crate::limits::non_negative(1.0))]
    pub loss: f64,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Cycle period for multi-window checkpoints (25 Hz frames).
    #[arg(long, value_parser = crate::limits::positive(model::config::MAX_PERIOD_25HZ))]
    pub period: Option<f64>,
    /// Threads of one prediction (1 to 1024).
    #[arg(long, default_value_t = 1, value_parser = crate::limits::count(1, 1024))]
    pub threads: usize,
    /// Batch-1 predictions timed alone (1 to 100000).
    #[arg(long, default_value_t = 200, value_parser = crate::limits::count(1, 100_000))]
    pub predictions: usize,
}

/// The first checkpoint's forecaster.
fn models_f0(models: &[(String, model::Predictor, f64)]) -> ModelForecaster<'_> {
    ModelForecaster {
        predictor: &models[0].1,
        period_25hz: models[0].2,
    }
}

/// Display ticks start here (s): the model's 2 s history, the largest delay and margin.
const FIRST_TICK_S: f64 = 3.0;
const TICK_S: f64 = 0.02;

struct Run {
    rel: f64,
    world: f64,
    ticks: usize,
    costs_ms: Vec<f64>,
}

fn mpjpe(a: &Pose, b: &Pose) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x - *y).length())
        .sum::<f64>()
        / a.len() as f64
}

/// The sequence's 50 Hz truth: the frames as sent, and their samples.
struct Truth {
    bytes: Vec<Vec<u8>>,
    /// The same frames with the sender's clock in each bundle's time tag (the
    /// sequence time), which `--ahead auto` measures the one-way delay from.
    stamped: Vec<Vec<u8>>,
    samples: Vec<Sample>,
}

fn truth(data: &std::path::Path, seq: &SequenceId) -> anyhow::Result<Truth> {
    let m = motion::format::read_motion(&seq.path_in(data))?;
    let skel = export::skeletal::from_motion(&m, 1, true);
    let mut bytes = Vec::with_capacity(skel.len());
    let mut stamped = Vec::with_capacity(skel.len());
    let mut samples = Vec::with_capacity(skel.len());
    for (i, f) in skel.frames.iter().enumerate() {
        let t = i as f64 * skel.frame_time;
        let b = vmc::encode_frame(
            "root",
            &Transform::IDENTITY,
            &Bones::from_skeletal(f),
            t,
            None,
        );
        let mut state = BoneState::default();
        state.merge(&vmc::decode(&b).map_err(|(_, e)| anyhow::anyhow!(e))?);
        samples.push(Sample::of(t, &state));
        stamped.push(vmc::encode_frame(
            "root",
            &Transform::IDENTITY,
            &Bones::from_skeletal(f),
            t,
            Some(t),
        ));
        bytes.push(b);
    }
    Ok(Truth {
        bytes,
        stamped,
        samples,
    })
}

/// What the viewer shows from a time on.
#[derive(Clone, Copy)]
struct Shown {
    from: f64,
    rel: Pose,
    world: Pose,
}

/// The viewer's error over the display ticks, given what it shows when.
fn score(truth: &Truth, mut shown: Vec<Shown>) -> (f64, f64, usize) {
    shown.sort_by(|a, b| a.from.total_cmp(&b.from));
    let end = (truth.samples.len() - 1) as f64 * 0.02;
    let (mut rel, mut world, mut n) = (0.0, 0.0, 0usize);
    let mut k = 0usize;
    let mut cur: Option<&Shown> = None;
    let mut t = FIRST_TICK_S;
    while t <= end {
        while k < shown.len() && shown[k].from <= t {
            cur = Some(&shown[k]);
            k += 1;
        }
        if let Some(s) = cur {
            let i = (t / 0.02).round() as usize;
            let tr = &truth.samples[i];
            rel += mpjpe(&s.rel, &tr.rel);
            world += mpjpe(&s.world, &tr.world());
            n += 1;
        }
        t += TICK_S;
    }
    (rel / n.max(1) as f64, world / n.max(1) as f64, n)
}

fn link(a: &BenchServeArgs, delay_ms: f64, seq_index: usize) -> Link {
    Link::new(LinkConfig {
        delay_s: delay_ms / 1e3,
        jitter_s: a.jitter / 1e3,
        loss: a.loss,
        reorder: 0.0,
        seed: a.seed.wrapping_mul(1000).wrapping_add(seq_index as u64),
    })
}

/// The latest pose received, shown as it is.
fn latest(truth: &Truth, arrivals: &[(f64, usize)]) -> Run {
    let mut newest: Option<usize> = None;
    let mut shown = Vec::new();
    for &(a, i) in arrivals {
        if newest.is_some_and(|n| n >= i) {
            continue;
        }
        newest = Some(i);
        let s = &truth.samples[i];
        shown.push(Shown {
            from: a,
            rel: s.rel,
            world: s.world(),
        });
    }
    let (rel, world, ticks) = score(truth, shown);
    Run {
        rel,
        world,
        ticks,
        costs_ms: vec![],
    }
}

/// Through the server with `forecaster`, `ahead_s` ahead (None: `--ahead auto`,
/// the delay measured from the stamped bundles).
fn served(
    truth: &Truth,
    arrivals: &[(f64, usize)],
    forecaster: &dyn Forecaster,
    ahead_s: Option<f64>,
    predict_every: usize,
) -> Run {
    let (ahead, bytes) = match ahead_s {
        Some(s) => (Ahead::Fixed(s), &truth.bytes),
        None => (Ahead::Auto { fallback: 0.1 }, &truth.stamped),
    };
    let mut server = Server::new(ServerConfig {
        ahead,
        max_performers: 1,
        silence_s: 1e9,
        max_rate_hz: 1e6,
        predict_every,
    });
    let from: SocketAddr = "127.0.0.1:1".parse().expect("an address");
    let mut shown = Vec::new();
    let mut costs = Vec::new();
    for &(a, i) in arrivals {
        let t0 = Instant::now();
        let out = server.receive(from, &bytes[i], a, forecaster);
        let cost = t0.elapsed().as_secs_f64() * 1e3;
        if let (Some(o), Some(ans)) = (out, &server.last_answer) {
            if o.predicted {
                costs.push(cost);
                shown.push(Shown {
                    from: a,
                    rel: ans.rel,
                    world: ans.rel.map(|p| ans.hips.apply(p)),
                });
            }
        }
    }
    let (rel, world, ticks) = score(truth, shown);
    Run {
        rel,
        world,
        ticks,
        costs_ms: costs,
    }
}

pub fn run(a: &BenchServeArgs) -> anyhow::Result<()> {
    for &d in &a.delays {
        anyhow::ensure!(
            d.is_finite() && (0.0..=400.0).contains(&d),
            "--delays: {d} is not a delay from 0 to 400 ms"
        );
    }
    let truths: Vec<(SequenceId, Truth)> = a
        .sequences
        .iter()
        .map(|s| Ok((s.clone(), truth(&a.data, s).with_context(|| s.to_string())?)))
        .collect::<anyhow::Result<_>>()?;
    let models: Vec<(String, model::Predictor, f64)> = a
        .checkpoint
        .iter()
        .map(|c| {
            let (p, period) = load_predictor(c, a.threads, None, a.period)?;
            Ok((
                format!("{} ({})", p.config().name(), c.display()),
                p,
                period,
            ))
        })
        .collect::<anyhow::Result<_>>()?;
    let need = models[0].1.history_frames(models[0].2);
    let dr = DeadReckoning {
        history: need,
        future: models[0].1.future_frames(),
    };
    println!(
        "{} sequences ({}), 50 Hz, jitter ±{} ms, loss {} %, seed {}; display ticks every 20 ms from {FIRST_TICK_S} s; MPJPE over 32 joints (mm)",
        truths.len(),
        a.sequences.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", "),
        a.jitter,
        a.loss * 100.0,
        a.seed
    );
    println!();
    let mut header =
        "| delay (ms) | latest pose: pose / world | dead reckoning: pose / world |".to_string();
    for (name, _, _) in &models {
        header += &format!(" {name}: pose / world |");
    }
    header += &format!(" {}, --ahead auto: pose / world |", models[0].0);
    println!("{header}");
    println!("|---|---|---|{}", "---|".repeat(models.len() + 1));
    let mut first_costs = Vec::new();
    let timed_delay = if a.delays.contains(&200.0) {
        200.0
    } else {
        a.delays[0]
    };
    for &d in &a.delays {
        let mut sums = vec![(0.0, 0.0, 0usize); 3 + models.len()];
        for (k, (_, tr)) in truths.iter().enumerate() {
            let sent: Vec<f64> = (0..tr.samples.len()).map(|i| i as f64 * 0.02).collect();
            let arrivals = schedule(&mut link(a, d, k), &sent, 0.02);
            let mut runs = vec![
                latest(tr, &arrivals),
                served(tr, &arrivals, &dr, Some(d / 1e3), 1),
            ];
            for (_, p, period) in &models {
                let f = ModelForecaster {
                    predictor: p,
                    period_25hz: *period,
                };
                runs.push(served(tr, &arrivals, &f, Some(d / 1e3), 1));
            }
            // The first model again, its `ahead` measured from the link.
            runs.push(served(tr, &arrivals, &models_f0(&models), None, 1));
            // The costs at 200 ms (else at the first delay), over every sequence.
            if d == timed_delay {
                first_costs.extend_from_slice(&runs[2].costs_ms);
            }
            for (s, r) in sums.iter_mut().zip(&runs) {
                // Weighted by ticks: every displayed frame counts once.
                s.0 += r.rel * r.ticks as f64;
                s.1 += r.world * r.ticks as f64;
                s.2 += r.ticks;
            }
        }
        let mut row = format!("| {d:.0} |");
        for (rel, world, n) in &sums {
            let n = (*n).max(1) as f64;
            row += &format!(" {:.1} / {:.1} |", rel / n, world / n);
        }
        println!("{row}");
    }
    println!();
    // Predicting every 2nd or 4th 25 Hz frame, interpolating in the last prediction.
    let (name0, p0, period0) = &models[0];
    let f0 = ModelForecaster {
        predictor: p0,
        period_25hz: *period0,
    };
    println!("{name0}, 200 ms delay, predicting every n-th 25 Hz frame:");
    println!();
    println!("| every | pose / world (mm) | processing per frame p50 / p99 / max (ms) |");
    println!("|---|---|---|");
    for every in [1usize, 2, 4] {
        let (mut rel, mut world, mut n) = (0.0, 0.0, 0usize);
        let mut costs = Vec::new();
        for (k, (_, tr)) in truths.iter().enumerate() {
            let sent: Vec<f64> = (0..tr.samples.len()).map(|i| i as f64 * 0.02).collect();
            let arrivals = schedule(&mut link(a, 200.0, k), &sent, 0.02);
            let r = served(tr, &arrivals, &f0, Some(0.2), every);
            rel += r.rel * r.ticks as f64;
            world += r.world * r.ticks as f64;
            n += r.ticks;
            costs.extend(r.costs_ms);
        }
        costs.sort_by(f64::total_cmp);
        let n = n.max(1) as f64;
        println!(
            "| {every} | {:.1} / {:.1} | {:.3} / {:.3} / {:.3} |",
            rel / n,
            world / n,
            percentile(&costs, 0.5),
            percentile(&costs, 0.99),
            costs.last().copied().unwrap_or(f64::NAN)
        );
    }
    println!();
    // The server's cost per frame against the batch-1 prediction alone.
    first_costs.sort_by(f64::total_cmp);
    let history: Vec<Pose> = truths[0].1.samples[..2 * need]
        .iter()
        .step_by(2)
        .map(|s| s.rel)
        .collect();
    let mut alone = Vec::new();
    for i in 0..a.predictions + 5 {
        let t0 = Instant::now();
        std::hint::black_box(p0.predict(&history, *period0)?);
        if i >= 5 {
            alone.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    alone.sort_by(f64::total_cmp);
    println!("{name0}, {} thread(s), {} ms delay: processing per answered frame (decode, resample, predict on each new 25 Hz frame, IK, encode) against the batch-1 prediction alone", a.threads, timed_delay);
    println!();
    println!("| | p50 (ms) | p99 (ms) | max (ms) |");
    println!("|---|---|---|---|");
    println!(
        "| server, per frame ({} frames) | {:.3} | {:.3} | {:.3} |",
        first_costs.len(),
        percentile(&first_costs, 0.5),
        percentile(&first_costs, 0.99),
        first_costs.last().copied().unwrap_or(f64::NAN)
    );
    println!(
        "| batch-1 prediction alone ({} runs) | {:.3} | {:.3} | {:.3} |",
        alone.len(),
        percentile(&alone, 0.5),
        percentile(&alone, 0.99),
        alone.last().copied().unwrap_or(f64::NAN)
    );
    println!();
    // Batched forward passes: predictions per second, and performers at 25 Hz.
    println!("{name0}, {} thread(s): batched predictions", a.threads);
    println!();
    let mut allowed = Vec::new();
    println!("| batch | median per batch (ms) | predictions/s | performers at 25 Hz (÷ 25) |");
    println!("|---|---|---|---|");
    for b in [1usize, 2, 4, 8, 16, 32, 64] {
        let hs: Vec<&[Pose]> = (0..b).map(|_| history.as_slice()).collect();
        let mut times = Vec::new();
        let reps = (200 / b).max(10);
        for i in 0..reps + 2 {
            let t0 = Instant::now();
            std::hint::black_box(p0.predict_batch(&hs, *period0)?);
            if i >= 2 {
                times.push(t0.elapsed().as_secs_f64() * 1e3);
            }
        }
        times.sort_by(f64::total_cmp);
        let med = percentile(&times, 0.5);
        let per_s = b as f64 / (med / 1e3);
        println!("| {b} | {med:.3} | {per_s:.0} | {:.0} |", per_s / 25.0);
        allowed.push((b, per_s / 25.0));
    }
    println!();
    performers_sustained(&truths, &f0, &history, &allowed, name0, a.threads)?;
    Ok(())
}

/// 40 ms ticks of `performers` performers, each sending one frame per tick
/// (virtual clock, each on its own stretch of a sequence; performer k starts at
/// tick k mod 4, so that with prediction on every n-th frame they take turns):
/// per tick the server takes every datagram, then runs the forecasts due as one
/// batched forward pass. Returns the processing time of each tick after the
/// histories are full (ms), and the frames answered with a prediction.
fn ticks(
    truths: &[(SequenceId, Truth)],
    forecaster: &dyn Forecaster,
    history: &[Pose],
    performers: usize,
    every: usize,
    measured: usize,
) -> Ticks {
    let mut server = Server::new(ServerConfig {
        ahead: Ahead::Fixed(0.2),
        max_performers: performers,
        silence_s: 1e9,
        max_rate_hz: 1e6,
        predict_every: every,
    });
    let need = forecaster.history_frames();
    let warm = need + 4;
    let (mut times, mut alone, mut answered) = (Vec::new(), Vec::new(), 0);
    for tick in 0..warm + measured {
        let t0 = Instant::now();
        let mut outs = Vec::new();
        for k in 0..performers {
            if tick < k % 4 {
                continue;
            }
            let tr = &truths[k % truths.len()].1;
            let frames = tr.bytes.len() / 2;
            let start = (17 * k) % frames.saturating_sub(warm + measured + 4).max(1);
            let i = 2 * ((start + tick) % frames);
            let from = SocketAddr::from(([127, 0, 0, 1], 10_000 + k as u16));
            outs.extend(server.ingest(from, &tr.bytes[i], tick as f64 * 0.04, need));
        }
        outs.extend(server.flush(forecaster));
        std::hint::black_box(&outs);
        if tick >= warm {
            times.push(t0.elapsed().as_secs_f64() * 1e3);
            answered += outs.iter().filter(|o| o.predicted).count();
            // The batched forward pass alone for as many performers as are
            // due per tick (all of them, or with `every` > 1 their turn:
            // performers ÷ every, rounded up), right after the tick: the same
            // moment of the host.
            let due = performers.div_ceil(every.max(1)).max(1);
            let hs: Vec<&[Pose]> = (0..due).map(|_| history).collect();
            let t1 = Instant::now();
            std::hint::black_box(forecaster.forecast(&hs).ok());
            alone.push(t1.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ticks {
        server: times,
        alone,
        answered,
    }
}

/// One trial of [`ticks`]: each measured tick's processing through the
/// server and the batched forward pass alone for the performers due, timed
/// right after it (ms), and the frames answered with a prediction.
struct Ticks {
    server: Vec<f64>,
    alone: Vec<f64>,
    answered: usize,
}

/// Trials of each performer count: a shared host's stalls land in a tick's
/// tail at random, so one run of 100 ticks decides a count by chance near the
/// limit; a count is on time when most of its trials are.
const TRIALS: usize = 3;

/// One trial's p50 and p99 of a tick (ms) through the server and of the
/// forward pass alone in the same ticks, and the frames answered.
#[derive(Clone, Copy)]
struct Trial {
    server: (f64, f64),
    alone: (f64, f64),
    answered: usize,
}

/// A count's trials.
struct Trials {
    runs: Vec<Trial>,
}

impl Trials {
    fn run(
        truths: &[(SequenceId, Truth)],
        forecaster: &dyn Forecaster,
        history: &[Pose],
        performers: usize,
        every: usize,
    ) -> Trials {
        let stats = |mut v: Vec<f64>| {
            v.sort_by(f64::total_cmp);
            (percentile(&v, 0.5), percentile(&v, 0.99))
        };
        let runs = (0..TRIALS)
            .map(|_| {
                let t = ticks(truths, forecaster, history, performers, every, 100);
                Trial {
                    server: stats(t.server),
                    alone: stats(t.alone),
                    answered: t.answered,
                }
            })
            .collect();
        Trials { runs }
    }
    /// Trials on time through the server (p99 of a tick under 40 ms).
    fn server_on_time(&self) -> usize {
        self.runs.iter().filter(|r| r.server.1 < 40.0).count()
    }
    /// Trials whose forward pass alone was on time.
    fn alone_on_time(&self) -> usize {
        self.runs.iter().filter(|r| r.alone.1 < 40.0).count()
    }
    /// The median trial by the server's p99.
    fn median(&self) -> Trial {
        let mut r = self.runs.clone();
        r.sort_by(|a, b| a.server.1.total_cmp(&b.server.1));
        r[TRIALS / 2]
    }
}

/// The most performers at 25 Hz the server keeps on time (p99 of a tick's
/// processing under one 40 ms frame in most of [`TRIALS`] runs), predicting
/// every 1st, 2nd and 4th frame, against what the batched forward pass's
/// throughput allows, and against the most performers whose forward pass
/// alone, timed in the same ticks, is on time by the same rule (a host whose
/// speed changes for seconds at a time moves both alike).
fn performers_sustained(
    truths: &[(SequenceId, Truth)],
    forecaster: &dyn Forecaster,
    history: &[Pose],
    allowed: &[(usize, f64)],
    name: &str,
    threads: usize,
) -> anyhow::Result<()> {
    println!("{name}, {threads} thread(s): performers at 25 Hz through the server, forecasts batched across performers (100 ticks of 40 ms after the histories fill, {TRIALS} trials per count; on time: p99 of a tick under 40 ms in most trials); beside it the batched forward pass alone for the performers due, timed right after each tick, on time by the same rule");
    println!();
    println!("| predict every | performers on time | trials on time at that count / at one more | tick p50 / p99 (ms) at that count (median trial) | forward alone p50 / p99 (ms), same ticks | answered with a prediction | batched forward allows (predictions/s ÷ 25 × every) | share | forward alone on time up to | server / forward alone |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let majority = TRIALS / 2 + 1;
    for every in [1usize, 2, 4] {
        let mut measured: Vec<(usize, Trials)> = Vec::new();
        let at = |n: usize, measured: &mut Vec<(usize, Trials)>| -> (usize, usize) {
            if let Some((_, t)) = measured.iter().find(|(m, _)| *m == n) {
                return (t.server_on_time(), t.alone_on_time());
            }
            let t = Trials::run(truths, forecaster, history, n, every);
            let r = (t.server_on_time(), t.alone_on_time());
            measured.push((n, t));
            r
        };
        // The largest count for which `ok` holds, by doubling, then bisection.
        // (Counts measured once serve both searches.)
        let search = |ok: &dyn Fn((usize, usize)) -> bool, measured: &mut Vec<(usize, Trials)>| {
            let (mut best, mut n) = (0, 1);
            while n <= 1024 && ok(at(n, measured)) {
                best = n;
                n *= 2;
            }
            let mut step = best / 2;
            while step >= 1 && best > 0 {
                if ok(at(best + step, measured)) {
                    best += step;
                }
                step /= 2;
            }
            best
        };
        let best = search(&|r| r.0 >= majority, &mut measured);
        let alone_best = search(&|r| r.1 >= majority, &mut measured);
        let next = at(best + 1, &mut measured).0;
        // The throughput at the largest measured batch not above the count due
        // per tick (performers ÷ every).
        let per_tick = (best / every).max(1);
        let allow = allowed
            .iter()
            .rfind(|(b, _)| *b <= per_tick)
            .or(allowed.first())
            .map(|(_, p)| p * every as f64)
            .unwrap_or(f64::NAN);
        let none = Trial {
            server: (f64::NAN, f64::NAN),
            alone: (f64::NAN, f64::NAN),
            answered: 0,
        };
        let (k, m) = match measured.iter().find(|(m, _)| *m == best) {
            Some((_, t)) => (t.server_on_time(), t.median()),
            None => (0, none),
        };
        let ((p50, p99), (a50, a99), answered) = (m.server, m.alone, m.answered);
        println!(
            "| {every} | {best} | {k} / {next} of {TRIALS} | {p50:.2} / {p99:.2} | {a50:.2} / {a99:.2} | {answered} | {allow:.0} | {:.0} % | {alone_best} | {:.0} % |",
            100.0 * best as f64 / allow,
            100.0 * best as f64 / alone_best.max(1) as f64
        );
    }
    Ok(())
}
