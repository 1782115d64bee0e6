//! `neft predict`: streaming prediction, frames on stdin, the next 10 frames for each on stdout.

use crate::stats::percentile;
use anyhow::Context;
use model::Predictor;
use motion::fk::Pose;
use std::io::{BufRead, Read, Write};
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args, Clone, Debug)]
pub struct PredictArgs {
    /// Checkpoint folder (config.json + model.safetensors).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Cycle period in 25 Hz frames (needed by multi-window models; above 0, at most 1000).
    #[arg(long, value_parser = crate::limits::positive(model::config::MAX_PERIOD_25HZ))]
    pub period: Option<f64>,
    /// Compute device: cpu, or cuda[:N] in builds with the `cuda` feature.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Threads of one CPU prediction (1 or 2; at most 1024).
    #[arg(long, default_value_t = 2, value_parser = crate::limits::count(1, 1024))]
    pub threads: usize,
    /// Precision of the matrix products: f32, or bf16 (f32 accumulation).
    /// Default: the precision the checkpoint was trained in (f32 without a
    /// training state).
    #[arg(long)]
    pub precision: Option<model::Precision>,
}

/// Largest joint position accepted on stdin (mm).
pub const MAX_POSITION_MM: f64 = 1e7;

/// A field as an error shows it: at most 40 characters, control characters escaped.
fn shown(field: &str) -> String {
    let mut out: String = field
        .chars()
        .take(40)
        .flat_map(char::escape_debug)
        .collect();
    if field.chars().nth(40).is_some() {
        out.push_str("… (cut)");
    }
    out
}

/// The longest line `neft predict` reads (99 numbers need far fewer bytes).
const MAX_LINE: usize = 64 * 1024;

/// One stdin line: 99 expmap values (converted by forward kinematics, root
/// zeroed) or 96 joint positions (mm). Values must be finite and within
/// ±[`motion::format::MAX_ABS_VALUE`] (expmap) or ±[`MAX_POSITION_MM`].
pub fn parse_frame(line: &str, lineno: usize) -> anyhow::Result<Pose> {
    let mut vals: Vec<f64> = Vec::with_capacity(99);
    for (i, s) in line
        .split(|c: char| c == ',' || c.is_whitespace())
        .filter(|s| !s.is_empty())
        .enumerate()
    {
        anyhow::ensure!(
            i < 99,
            "stdin:{lineno}: more than 99 values, expected 99 (expmap) or 96 (positions)"
        );
        let v = s.parse::<f64>().map_err(|_| {
            anyhow::anyhow!(
                "stdin:{lineno}: field {}: `{}` is not a number",
                i + 1,
                shown(s)
            )
        })?;
        anyhow::ensure!(
            v.is_finite(),
            "stdin:{lineno}: field {}: `{}` is not finite",
            i + 1,
            shown(s)
        );
        vals.push(v);
    }
    let limit = if vals.len() == 99 {
        motion::format::MAX_ABS_VALUE
    } else {
        MAX_POSITION_MM
    };
    if let Some(i) = vals.iter().position(|v| v.abs() > limit) {
        anyhow::bail!(
            "stdin:{lineno}: field {}: {} is beyond ±{limit:e}",
            i + 1,
            vals[i]
        );
    }
    match vals.len() {
        99 => {
            let mut f = [0.0; 99];
            f.copy_from_slice(&vals);
            Ok(motion::fk::frame_positions(&f, None))
        }
        96 => {
            let mut p = [model::glam::DVec3::ZERO; 32];
            for (j, q) in p.iter_mut().enumerate() {
                *q = model::glam::DVec3::new(vals[3 * j], vals[3 * j + 1], vals[3 * j + 2]);
            }
            Ok(p)
        }
        n => anyhow::bail!("stdin:{lineno}: {n} values, expected 99 (expmap) or 96 (positions)"),
    }
}

pub fn run(a: &PredictArgs) -> anyhow::Result<()> {
    model::runtime::configure_threads();
    let pred = Predictor::load(&a.checkpoint)?.on_device(&model::select_device(&a.device)?)?;
    pred.net().set_eval_threads(a.threads);
    pred.net()
        .set_precision(checkpoint_precision(&a.checkpoint, a.precision)?);
    let period = match a.period {
        Some(p) => {
            model::config::check_period(p)?;
            p
        }
        None if pred.config().windows == 1 => 0.0,
        None => anyhow::bail!(
            "{}: a {}-window model needs --period (cycle period in 25 Hz frames)",
            a.checkpoint.display(),
            pred.config().windows
        ),
    };
    let need = pred.history_frames(period);
    eprintln!(
        "{}: reading frames (25 Hz) from stdin; predictions start after {need} frames",
        pred.config().name()
    );
    let stdin = std::io::stdin();
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    let mut history: std::collections::VecDeque<Pose> =
        std::collections::VecDeque::with_capacity(need + 1);
    let mut lat = Vec::new();
    let mut input = stdin.lock();
    let mut raw = Vec::new();
    let mut frames = 0usize;
    for i in 0.. {
        // Lines bounded as they are read: an endless line is an error, not memory.
        raw.clear();
        let n = (&mut input)
            .take(MAX_LINE as u64 + 1)
            .read_until(b'\n', &mut raw)
            .context("reading stdin")?;
        if n == 0 {
            break;
        }
        anyhow::ensure!(
            raw.len() <= MAX_LINE || raw.ends_with(b"\n"),
            "stdin:{}: longer than {MAX_LINE} bytes; a frame is one line of 96 or 99 numbers",
            i + 1
        );
        let line = std::str::from_utf8(&raw)
            .map_err(|_| anyhow::anyhow!("stdin:{}: not UTF-8 text", i + 1))?;
        if line.trim().is_empty() {
            continue;
        }
        history.push_back(parse_frame(line, i + 1)?);
        frames += 1;
        if history.len() > need {
            history.pop_front();
        }
        if history.len() == need {
            let h: Vec<Pose> = history.iter().copied().collect();
            let t0 = Instant::now();
            let future = pred.predict(&h, period)?;
            lat.push(t0.elapsed().as_secs_f64() * 1e3);
            for p in &future {
                let flat = motion::fk::flatten(p);
                let s: Vec<String> = flat.iter().map(|v| format!("{v:.3}")).collect();
                writeln!(out, "{}", s.join(","))?;
            }
            writeln!(out)?;
        }
    }
    out.flush()?;
    anyhow::ensure!(
        frames >= need,
        "stdin ended after {frames} frame(s); the {} model needs {need} before its first prediction, so nothing was predicted",
        pred.config().name()
    );
    lat.sort_by(|a, b| a.partial_cmp(b).unwrap());
    eprintln!(
        "{} predictions, latency per frame: median {:.2} ms, p90 {:.2} ms",
        lat.len(),
        percentile(&lat, 0.5),
        percentile(&lat, 0.9)
    );
    Ok(())
}

/// The precision asked for, else the one the checkpoint was trained in (f32
/// for a folder without a training state).
pub fn checkpoint_precision(
    dir: &std::path::Path,
    asked: Option<model::Precision>,
) -> anyhow::Result<model::Precision> {
    Ok(match asked {
        Some(p) => p,
        None => model::train::read_state(dir)?
            .map(|s| s.train.precision)
            .unwrap_or_default(),
    })
}
