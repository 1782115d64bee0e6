//! `neft check-bvh`: compare a BVH, through its own forward kinematics, with ground
//! truth (a 50 Hz expmap `.txt` of the release or another BVH) and fail beyond a
//! tolerance. Used by CI on exported files.

use anyhow::{bail, Context, Result};
use export::bvh::Bvh;
use export::check::compare;
use motion::fk::{positions, FkOptions, Pose};
use motion::skeleton::FRAME_RATE_HZ;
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
    /// Also fail when the mean joint error over all frames exceeds this (mm): a
    /// gate for prediction BVHs, whose worst frame is not the point.
    #[arg(long)]
    pub mean_tolerance_mm: Option<f64>,
    /// The length unit of the BVH's offsets and root positions (`neft export --units`).
    #[arg(long, default_value = "mm")]
    pub units: export::bvh::Units,
    /// Report format on stdout: a table, JSON, or JUnit XML for CI services.
    #[arg(long, value_enum, default_value_t = Report::Text)]
    pub report: Report,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq)]
pub enum Report {
    Text,
    Json,
    Junit,
}

/// The outcome of a check.
#[derive(Clone, Debug)]
pub struct CheckOutcome {
    pub comparison: export::check::Comparison,
    pub every: usize,
    pub passed: bool,
    /// The worst-frame gate and the mean gate (true when none was asked for).
    pub worst_ok: bool,
    pub mean_ok: bool,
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
    if let Some(m) = a.mean_tolerance_mm {
        anyhow::ensure!(
            m.is_finite() && m >= 0.0,
            "--mean-tolerance-mm {m} must be a number ≥ 0"
        );
    }
    let bvh = Bvh::read(&a.file)?;
    // Positions in mm whatever unit the file was written in.
    let to_mm = 1.0 / a.units.per_mm();
    let ours: Vec<Pose> = bvh
        .h36m_positions()?
        .into_iter()
        .map(|p| p.map(|v| v * to_mm))
        .collect();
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
            let m = motion::format::read_motion(&a.against)?;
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
    anyhow::ensure!(
        comparison.max.is_finite() && comparison.mean.is_finite(),
        "{}: its joint positions are not finite",
        a.file.display()
    );
    let worst_ok = comparison.max <= a.tolerance_mm;
    let mean_ok = a.mean_tolerance_mm.is_none_or(|m| comparison.mean <= m);
    Ok(CheckOutcome {
        comparison,
        every,
        passed: worst_ok && mean_ok,
        worst_ok,
        mean_ok,
    })
}

fn worst_message(o: &CheckOutcome, a: &CheckBvhArgs) -> String {
    format!(
        "largest error {:.6} mm (frame {}, joint {}) exceeds the tolerance of {} mm",
        o.comparison.max,
        o.comparison.worst.0,
        motion::skeleton::JOINT_NAMES[o.comparison.worst.1],
        a.tolerance_mm
    )
}

fn mean_message(o: &CheckOutcome, m: f64) -> String {
    format!(
        "mean error {:.6} mm exceeds the mean tolerance of {m} mm",
        o.comparison.mean
    )
}

/// The outcome as JSON: the gates, the totals and every joint's mean and max.
pub fn json_report(o: &CheckOutcome, a: &CheckBvhArgs) -> serde_json::Value {
    let c = &o.comparison;
    serde_json::json!({
        "file": a.file, "against": a.against, "every": o.every, "units": a.units.name(),
        "frames": c.frame_max.len(),
        "mean_mm": c.mean, "max_mm": c.max,
        "worst": {"frame": c.worst.0, "joint": motion::skeleton::JOINT_NAMES[c.worst.1]},
        "tolerance_mm": a.tolerance_mm, "mean_tolerance_mm": a.mean_tolerance_mm,
        "passed": o.passed, "worst_passed": o.worst_ok, "mean_passed": o.mean_ok,
        "joints": (0..motion::skeleton::NUM_JOINTS).map(|j| serde_json::json!({
            "joint": motion::skeleton::JOINT_NAMES[j], "mean_mm": c.joint_mean[j], "max_mm": c.joint_max[j]})).collect::<Vec<_>>(),
        "frame_max_mm": c.frame_max,
    })
}

fn xml_escape(s: &str) -> String {
    s.chars()
        .map(|c| match c {
            '&' => "&amp;".into(),
            '<' => "&lt;".into(),
            '>' => "&gt;".into(),
            '"' => "&quot;".into(),
            '\'' => "&apos;".into(),
            c if (c as u32) < 0x20 && !matches!(c, '\n' | '\t' | '\r') => " ".into(),
            c => c.to_string(),
        })
        .collect()
}

/// The outcome as JUnit XML: one test case per gate, the table as system-out.
pub fn junit_report(o: &CheckOutcome, a: &CheckBvhArgs) -> String {
    let file = a.file.display().to_string();
    let mut cases = vec![(
        format!("worst frame within {} mm", a.tolerance_mm),
        (!o.worst_ok).then(|| worst_message(o, a)),
    )];
    if let Some(m) = a.mean_tolerance_mm {
        cases.push((
            format!("mean within {m} mm"),
            (!o.mean_ok).then(|| mean_message(o, m)),
        ));
    }
    let failures = cases.iter().filter(|c| c.1.is_some()).count();
    let mut x = String::from("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n");
    x += &format!(
        "<testsuites tests=\"{n}\" failures=\"{failures}\">\n  <testsuite name=\"neft check-bvh\" tests=\"{n}\" failures=\"{failures}\" errors=\"0\">\n",
        n = cases.len()
    );
    for (name, failure) in &cases {
        x += &format!(
            "    <testcase classname=\"{}\" name=\"{}\">\n",
            xml_escape(&file),
            xml_escape(name)
        );
        if let Some(f) = failure {
            x += &format!(
                "      <failure message=\"{}\" type=\"tolerance\">{}</failure>\n",
                xml_escape(f),
                xml_escape(f)
            );
        }
        x += "    </testcase>\n";
    }
    x += &format!(
        "    <system-out>{}</system-out>\n  </testsuite>\n</testsuites>\n",
        xml_escape(&o.comparison.report(10, a.per_frame))
    );
    x
}

pub fn run(a: &CheckBvhArgs) -> Result<()> {
    let o = check(a).with_context(|| format!("check-bvh {}", a.file.display()))?;
    let mut failures = Vec::new();
    if !o.worst_ok {
        failures.push(worst_message(&o, a));
    }
    if let (false, Some(m)) = (o.mean_ok, a.mean_tolerance_mm) {
        failures.push(mean_message(&o, m));
    }
    match a.report {
        Report::Text => {}
        Report::Json => println!("{}", serde_json::to_string_pretty(&json_report(&o, a))?),
        Report::Junit => print!("{}", junit_report(&o, a)),
    }
    if a.report != Report::Text {
        if !failures.is_empty() {
            bail!("{}", failures.join("; "));
        }
        return Ok(());
    }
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
    if !failures.is_empty() {
        bail!("{}", failures.join("; "));
    }
    match a.mean_tolerance_mm {
        Some(m) => println!("ok: within {} mm, mean within {m} mm", a.tolerance_mm),
        None => println!("ok: within {} mm", a.tolerance_mm),
    }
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
            mean_tolerance_mm: None,
            units: export::bvh::Units::Mm,
            report: Report::Text,
        }
    }

    #[test]
    fn exported_ground_truth_passes_and_a_changed_one_fails() {
        let Some(dir) = testkit::h36m_dir() else {
            return;
        };
        let txt = dir.join("S5/walking_2.txt");
        let m = motion::format::read_motion(&txt).unwrap();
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
            &motion::Motion {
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
