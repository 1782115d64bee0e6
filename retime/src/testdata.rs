//! Where tests find the real Human3.6M files.
//!
//! One setting: the environment variable `NEFT_H36M` names the folder holding
//! `S1/ … S11/` (CI points it at `../shared/data/h36m`). The skeleton sheet and the
//! authors' anchor CSV are looked up beside it (`../h36m_skeleton.json`,
//! `../annotations/human3.6_retimed_interpolation_NeFT_net.csv`). Without the
//! setting, tests that need the data are skipped with a message — except under
//! `CI=true`, where missing data is a failure.

use std::path::PathBuf;

/// The environment variable naming the Human3.6M folder.
pub const DATA_ENV: &str = "NEFT_H36M";

fn require(what: &str) -> Option<PathBuf> {
    let ci = std::env::var("CI")
        .map(|v| v == "true" || v == "1")
        .unwrap_or(false);
    if ci {
        panic!("CI=true but {what} is not available: set {DATA_ENV} to the Human3.6M folder (e.g. ../shared/data/h36m)");
    }
    eprintln!("skipping: {what} not available (set {DATA_ENV} to the Human3.6M folder)");
    None
}

/// The Human3.6M folder, if configured and present.
pub fn h36m_dir() -> Option<PathBuf> {
    match std::env::var_os(DATA_ENV) {
        Some(p) => {
            let p = PathBuf::from(p);
            if p.join("S5").join("walking_1.txt").is_file() {
                Some(p)
            } else {
                require(&format!("{} (no S5/walking_1.txt inside)", p.display()))
            }
        }
        None => require("the Human3.6M data"),
    }
}

/// The skeleton fact sheet beside the data folder.
pub fn skeleton_json() -> Option<PathBuf> {
    let p = h36m_dir()?.join("..").join("h36m_skeleton.json");
    if p.is_file() {
        Some(p)
    } else {
        require(&p.display().to_string())
    }
}

/// The authors' anchor CSV beside the data folder.
pub fn anchors_csv() -> Option<PathBuf> {
    let p = h36m_dir()?
        .join("..")
        .join("annotations")
        .join("human3.6_retimed_interpolation_NeFT_net.csv");
    if p.is_file() {
        Some(p)
    } else {
        require(&p.display().to_string())
    }
}
