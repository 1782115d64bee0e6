//! `cargo xtask torch-ref`: the PyTorch reference of `neft bench model`. Runs
//! `bench/torch_bench.py` (the same networks and workloads in PyTorch) with a
//! Python that has torch and writes its figures as JSON, which
//! `neft bench model --torch-ref FILE` prints beside its own.

use anyhow::Context;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// Figures of one model, as the script prints them.
#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct TorchRow {
    pub name: String,
    /// eager, eager-bf16 (bf16 autocast), compile (torch.compile) or compile-bf16.
    #[serde(default = "eager")]
    pub config: String,
    pub parameters: usize,
    pub train_samples_per_s: f64,
    pub predict_median_ms: f64,
    pub predict_p90_ms: f64,
}

fn eager() -> String {
    "eager".into()
}

/// The PyTorch configurations timed by default.
pub const CONFIGS: &str = "eager,eager-bf16,compile,compile-bf16";

#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct TorchReport {
    pub torch_version: String,
    pub threads: usize,
    pub models: Vec<TorchRow>,
    /// The interpreter that ran the script (not part of its output).
    #[serde(skip)]
    pub python: PathBuf,
}

/// The environment variable naming a Python with torch.
pub const PYTHON_VAR: &str = "NEFT_TORCH_PYTHON";

fn has_torch(python: &Path) -> bool {
    Command::new(python)
        .args(["-c", "import torch"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}

fn repo_root() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    root.canonicalize().unwrap_or(root)
}

/// The interpreter to use: `$NEFT_TORCH_PYTHON` alone when set (an error if it
/// lacks torch: it was asked for), else the repository's or the current
/// directory's `.venv`, else `python3`; None when none of those has torch.
fn find_python() -> anyhow::Result<Option<PathBuf>> {
    if let Some(p) = std::env::var_os(PYTHON_VAR).filter(|p| !p.is_empty()) {
        let p = PathBuf::from(p);
        anyhow::ensure!(
            has_torch(&p),
            "{PYTHON_VAR}={}: `import torch` fails with that Python",
            p.display()
        );
        return Ok(Some(p));
    }
    let candidates = [
        repo_root().join(".venv/bin/python"),
        PathBuf::from(".venv/bin/python"),
        PathBuf::from("python3"),
    ];
    Ok(candidates.into_iter().find(|p| has_torch(p)))
}

fn find_script() -> Option<PathBuf> {
    [
        repo_root().join("bench/torch_bench.py"),
        PathBuf::from("bench/torch_bench.py"),
    ]
    .into_iter()
    .find(|p| p.is_file())
}

/// Runs the PyTorch reference on `models` (names as in `neft bench model`) in
/// each of `configs` (comma-separated, see [`CONFIGS`]).
/// Ok(None): no Python with torch, or the script is not where this build or
/// the current directory has it.
fn run_reference(
    models: &[&str],
    steps: usize,
    warmup: usize,
    predictions: usize,
    batch: usize,
    threads: usize,
    configs: &str,
) -> anyhow::Result<Option<TorchReport>> {
    let Some(python) = find_python()? else {
        return Ok(None);
    };
    let Some(script) = find_script() else {
        eprintln!(
            "bench/torch_bench.py not found (looked in {} and the current directory)",
            repo_root().display()
        );
        return Ok(None);
    };
    eprintln!(
        "running the PyTorch reference ({} {})…",
        python.display(),
        script.display()
    );
    let mut cmd = Command::new(&python);
    // A benchmark killed on its own does not leave PyTorch holding the CPU.
    motion::child::end_with_parent(&mut cmd);
    let out = cmd
        .arg(&script)
        .args(["--models", &models.join(",")])
        .args(["--steps", &steps.to_string()])
        .args(["--warmup", &warmup.to_string()])
        .args(["--predictions", &predictions.to_string()])
        .args(["--batch", &batch.to_string()])
        .args(["--threads", &threads.to_string()])
        .args(["--configs", configs])
        .stdin(Stdio::null())
        .output()
        .with_context(|| format!("running {}", python.display()))?;
    let stderr = String::from_utf8_lossy(&out.stderr);
    anyhow::ensure!(
        out.status.success(),
        "{} {} failed ({}):\n{}",
        python.display(),
        script.display(),
        out.status,
        stderr.trim_end()
    );
    let mut report: TorchReport = serde_json::from_slice(&out.stdout).with_context(|| {
        format!(
            "{}: output is not the expected JSON:\n{}\n{}",
            script.display(),
            String::from_utf8_lossy(&out.stdout).trim_end(),
            stderr.trim_end()
        )
    })?;
    report.python = python;
    Ok(Some(report))
}

#[derive(clap::Args, Clone, Debug)]
pub struct TorchRefArgs {
    /// Models to time (comma-separated subset of 1w,3w-stack,3w-attend).
    #[arg(long, default_value = "1w,3w-stack,3w-attend")]
    pub models: String,
    /// Timed training steps per model (after warm-up), as `neft bench model --steps`.
    #[arg(long, default_value_t = 10)]
    pub steps: usize,
    /// Warm-up steps per model.
    #[arg(long, default_value_t = 2)]
    pub warmup: usize,
    /// Batch-1 predictions timed per model.
    #[arg(long, default_value_t = 50)]
    pub predictions: usize,
    /// Samples per training batch.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Threads PyTorch may use (as many as our training workers).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// PyTorch configurations (comma-separated subset of eager,eager-bf16,compile,compile-bf16).
    #[arg(long, default_value = CONFIGS)]
    pub configs: String,
    /// Where the figures go (JSON for `neft bench model --torch-ref`); written
    /// only when a Python with torch ran the reference.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(a: &TorchRefArgs) -> anyhow::Result<()> {
    let known: Vec<&str> = CONFIGS.split(',').collect();
    for c in a.configs.split(',').map(str::trim) {
        anyhow::ensure!(
            known.contains(&c),
            "--configs: unknown configuration `{c}` (expected a subset of {CONFIGS})"
        );
    }
    let models: Vec<&str> = a.models.split(',').map(str::trim).collect();
    for m in &models {
        anyhow::ensure!(
            ["1w", "3w-stack", "3w-attend"].contains(m),
            "--models: unknown model `{m}` (expected 1w, 3w-stack, 3w-attend)"
        );
    }
    for (name, v) in [
        ("--steps", a.steps),
        ("--predictions", a.predictions),
        ("--batch", a.batch),
        ("--threads", a.threads),
    ] {
        anyhow::ensure!(
            (1..=100_000).contains(&v),
            "{name} {v}: must be 1 to 100000"
        );
    }
    // Never over a file of someone else's: only an earlier report is replaced.
    if std::fs::symlink_metadata(&a.out).is_ok() {
        let earlier = motion::format::read_text(&a.out)
            .ok()
            .and_then(|t| serde_json::from_str::<TorchReport>(&t).ok());
        anyhow::ensure!(
            earlier.is_some(),
            "--out {}: exists and is not a report of `cargo xtask torch-ref`; nothing was changed",
            a.out.display()
        );
    }
    match run_reference(
        &models,
        a.steps,
        a.warmup,
        a.predictions,
        a.batch,
        a.threads,
        &a.configs,
    )? {
        Some(report) => {
            motion::atomic::write_file(&a.out, serde_json::to_string_pretty(&report)?.as_bytes())?;
            eprintln!(
                "PyTorch {} reference ({}): {} rows in {}",
                report.torch_version,
                report.python.display(),
                report.models.len(),
                a.out.display()
            );
        }
        None => eprintln!(
            "no Python with torch (set {PYTHON_VAR}=/path/to/python): no reference figures written"
        ),
    }
    Ok(())
}
