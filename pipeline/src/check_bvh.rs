//! `neft check-bvh`: compare a BVH, through its own forward kinematics, with ground
//! truth (a 50 Hz expmap `.txt` of the release or another BVH) and fail beyond a
//! tolerance. Used by CI on exported files.

use anyhow::{bail, Context, Result};
use export::bvh::Bvh;
use export::check::compare;
use retime::fk::{positions, FkOptions, Pose};
use retime::skeleton::FRAME_RATE_HZ;
use std::path::{Path, PathBuf};

#[derive(clap::Args, Clone, Debug)]
pub struct CheckBvhArgs {
    /// The BVH file to check (H3.6M hierarchy, mm).
    pub file: PathBuf,
    /// Ground truth: an expmap .txt (50 Hz) or a .bvh.
    #[arg(long)]
    pub against: PathBuf,
    /// Fail when the largest joint error of any frame exceeds this (mm).
    #[arg(long, default_value_t = 1.0)]
    pub tolerance_mm: f64,
    /// Use every N-th ground-truth frame. Default: the ratio of the two frame times
    /// (a 25 Hz BVH against a 50 Hz .txt: 2).
    #[arg(long)]
    pub every: Option<usize>,
    /// Keep the ground truth's root trajectory (.txt only); default: root zeroed, as
    /// the protocol and `neft export` without --keep-root.
    #[arg(long)]
    pub keep_root: bool,
    /// Print every frame's error, not only the worst ones.
    #[arg(long)]
    pub per_frame: bool,
}

/// The outcome of a check.
#[derive(Clone, Debug)]
pub struct CheckOutcome {
    pub comparison: export::check::Comparison,
    pub every: usize,
    pub passed: bool,
}

fn is_bvh(p: &Path) -> bool {
    p.extension().is_some_and(|x| x.eq_ignore_ascii_case("bvh"))
}

/// Run the comparison without printing; errors for unreadable or mismatched inputs.
pub fn check(a: &CheckBvhArgs) -> Result<CheckOutcome> {
    anyhow::ensure!(
        a.tolerance_mm.is_finite() && a.tolerance_mm >= 0.0,
        "--tolerance-mm {} must be a number ≥ 0",
        a.tolerance_mm
    );
    let bvh = Bvh::read(&a.file)?;
    let ours = bvh.h36m_positions()?;
    let (ref_dt, reference_all): (f64, Option<Vec<Pose>>) = if is_bvh(&a.against) {
        if a.keep_root {
            bail!("--keep-root applies to .txt ground truth; a BVH's root is used as it is");
        }
        let r = Bvh::read(&a.against)?;
        (r.frame_time, Some(r.h36m_positions()?))
    } else {
        (1.0 / FRAME_RATE_HZ, None)
    };
    let ratio = bvh.frame_time / ref_dt;
    let from_times = ratio.round().max(1.0) as usize;
    let times_agree = (ratio - ratio.round()).abs() < 1e-3 * ratio.max(1.0) && ratio.round() >= 1.0;
    let every = match a.every {
        Some(0) => bail!("--every must be at least 1"),
        Some(n) => {
            if !times_agree || n != from_times {
                eprintln!(
                    "warning: --every {n} overrides the frame times ({}: {} s, ground truth: {} s)",
                    a.file.display(),
                    bvh.frame_time,
                    ref_dt
                );
            }
            n
        }
        None => {
            if !times_agree {
                bail!(
                    "{}: Frame Time {} s is not a whole multiple of the ground truth's {} s ({}); pass --every to force a step",
                    a.file.display(),
                    bvh.frame_time,
                    ref_dt,
                    a.against.display()
                );
            }
            from_times
        }
    };
    let reference: Vec<Pose> = match reference_all {
        Some(r) => r.into_iter().step_by(every).collect(),
        None => {
            let m = retime::format::read_motion(&a.against)?;
            positions(
                &m,
                FkOptions {
                    every,
                    keep_root: a.keep_root,
                },
            )
        }
    };
    if ours.len() != reference.len() {
        bail!(
            "{} has {} frames but {} has {} (one every {every} ground-truth frames): the files do not cover the same frames",
            a.file.display(),
            ours.len(),
            a.against.display(),
            reference.len()
        );
    }
    anyhow::ensure!(!ours.is_empty(), "{}: no frames", a.file.display());
    let comparison = compare(&ours, &reference);
    let passed = comparison.max <= a.tolerance_mm;
    Ok(CheckOutcome {
        comparison,
        every,
        passed,
    })
}

pub fn run(a: &CheckBvhArgs) -> Result<()> {
    let o = check(a).with_context(|| format!("check-bvh {}", a.file.display()))?;
    println!(
        "{} against {} (one every {} ground-truth frames{}):",
        a.file.display(),
        a.against.display(),
        o.every,
        if a.keep_root {
            ", root kept"
        } else {
            ", root zeroed"
        }
    );
    print!("{}", o.comparison.report(10, a.per_frame));
    if !o.passed {
        bail!(
            "largest error {:.6} mm (frame {}, joint {}) exceeds the tolerance of {} mm",
            o.comparison.max,
            o.comparison.worst.0,
            retime::skeleton::JOINT_NAMES[o.comparison.worst.1],
            a.tolerance_mm
        );
    }
    println!("ok: within {} mm", a.tolerance_mm);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use export::sequence::{export_ground_truth, Format};

    fn args(file: &Path, against: &Path) -> CheckBvhArgs {
        CheckBvhArgs {
            file: file.into(),
            against: against.into(),
            tolerance_mm: 0.01,
            every: None,
            keep_root: false,
            per_frame: false,
        }
    }

    #[test]
    fn exported_ground_truth_passes_and_a_changed_one_fails() {
        let Some(dir) = retime::testdata::h36m_dir() else {
            return;
        };
        let txt = dir.join("S5/walking_2.txt");
        let m = retime::format::read_motion(&txt).unwrap();
        let tmp = tempfile::tempdir().unwrap();
        // 25 Hz, root zeroed, against the 50 Hz text: every 2nd frame.
        let (_, f) =
            export_ground_truth(&m, 2, false, &tmp.path().join("a"), &[Format::Bvh]).unwrap();
        let o = check(&args(&f[0], &txt)).unwrap();
        assert_eq!(o.every, 2);
        assert!(
            o.passed && o.comparison.mean < 1e-3,
            "{}",
            o.comparison.mean
        );
        // 50 Hz with the trajectory.
        let (_, g) =
            export_ground_truth(&m, 1, true, &tmp.path().join("b"), &[Format::Bvh]).unwrap();
        let mut a = args(&g[0], &txt);
        a.keep_root = true;
        let o = check(&a).unwrap();
        assert_eq!(o.every, 1);
        assert!(o.passed);
        // Without --keep-root the trajectory shows as an error.
        a.keep_root = false;
        assert!(!check(&a).unwrap().passed);
        assert!(run(&a).is_err());
        // Against a BVH: a 25 Hz file against the 50 Hz one.
        let o = check(&args(&f[0], &g[0])).unwrap_or_else(|e| panic!("{e:#}"));
        assert_eq!(o.every, 2);
        assert!(!o.passed, "the 50 Hz file keeps the root");
        // One changed angle fails the check.
        let text = std::fs::read_to_string(&f[0]).unwrap();
        let mut lines: Vec<String> = text.lines().map(String::from).collect();
        let k = lines.len() - 5;
        let mut v: Vec<String> = lines[k].split(' ').map(String::from).collect();
        let x: f64 = v[20].parse().unwrap();
        v[20] = format!("{:.6}", x + 0.5);
        lines[k] = v.join(" ");
        let bad = tmp.path().join("bad.bvh");
        std::fs::write(&bad, lines.join("\n")).unwrap();
        let o = check(&args(&bad, &txt)).unwrap();
        assert!(
            !o.passed && o.comparison.worst.0 == k - (lines.len() - o.comparison.frame_max.len())
        );
        // Different lengths are an error naming both files.
        let short = tmp.path().join("short.bvh");
        let (_, s) = export_ground_truth(
            &retime::Motion {
                frames: m.frames[..100].to_vec(),
            },
            2,
            false,
            &short.with_extension(""),
            &[Format::Bvh],
        )
        .unwrap();
        let e = check(&args(&s[0], &txt)).unwrap_err().to_string();
        assert!(
            e.contains("50 frames") && e.contains("walking_2.txt"),
            "{e}"
        );
    }
}
