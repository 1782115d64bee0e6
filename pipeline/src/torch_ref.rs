//! The PyTorch reference of `neft bench model`: runs `bench/torch_bench.py` (the
//! same networks and workloads in PyTorch) with a Python that has torch.

use anyhow::Context;
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// Figures of one model, as the script prints them.
#[derive(Clone, Debug, Deserialize)]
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

/// The PyTorch configurations `neft bench model` times by default.
pub const CONFIGS: &str = "eager,eager-bf16,compile,compile-bf16";

#[derive(Clone, Debug, Deserialize)]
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

/// Fails early when `$NEFT_TORCH_PYTHON` names a Python without torch, so a
/// benchmark run does not find out only after its own half.
pub fn check_requested_python() -> anyhow::Result<()> {
    find_python().map(|_| ())
}

/// Runs the PyTorch reference on `models` (names as in `neft bench model`) in
/// each of `configs` (comma-separated, see [`CONFIGS`]).
/// Ok(None): no Python with torch, or the script is not where this build or
/// the current directory has it.
pub fn run_reference(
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
