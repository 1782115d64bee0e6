//! What the end-to-end tests share: the checked-in configuration and a small
//! model trained through the pipeline in seconds.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// `--set` flags that make `neft all`'s model small and its training one quick epoch.
pub const SMALL_MODEL: &[&str] = &[
    "--set",
    "train.epochs=1",
    "--set",
    "train.skip=60",
    "--set",
    "train.hidden=32",
    "--set",
    "train.stages=1",
    "--set",
    "train.conv-channels=32",
];

/// `neft train` flags for a network small enough to train in seconds.
pub const SMALL_NETWORK: &[&str] = &["--hidden", "16", "--stages", "1", "--conv-channels", "16"];

/// The repository's `neft.toml`.
pub fn config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../neft.toml")
}

/// Run `neft ARGS`, failing the test with its output unless it succeeds.
pub fn neft_ok(args: &[&str]) {
    let o = Command::new(env!("CARGO_BIN_EXE_neft"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "neft {args:?}\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// `neft all --until train` on the synthetic data with [`SMALL_MODEL`]: the run
/// folder `runs/name` with `retime/` and `train/`.
pub fn train_small(runs: &Path, name: &str) -> PathBuf {
    let runs_set = format!("run.runs={}", runs.display());
    let config = config();
    let mut args = vec!["all", "--config", config.to_str().unwrap(), "--name", name];
    args.extend(["--set", &runs_set]);
    args.extend_from_slice(SMALL_MODEL);
    args.extend(["--until", "train"]);
    neft_ok(&args);
    runs.join(name)
}
