//! The data stage through the `neft` binary: bad inputs give clear errors and leave
//! no output; an interrupted retime leaves nothing and a rerun completes.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

fn neft() -> Command {
    Command::new(env!("CARGO_BIN_EXE_neft"))
}

fn run(args: &[&str]) -> Output {
    neft().args(args).output().expect("neft runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// One synthetic dataset for every test of this file.
fn synth() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("synth-seed3");
        let o = run(&["synth", "--out", dir.to_str().unwrap(), "--seed", "3"]);
        assert!(o.status.success(), "{}", stderr(&o));
        dir
    })
}

/// A data folder with S5/walking_1 (possibly edited) and its CSV row (possibly edited).
fn small_dataset(
    edit_file: impl Fn(String) -> String,
    edit_row: impl Fn(String) -> String,
) -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    let src = synth();
    std::fs::create_dir_all(d.path().join("data/S5")).unwrap();
    let text = std::fs::read_to_string(src.join("S5/walking_1.txt")).unwrap();
    std::fs::write(d.path().join("data/S5/walking_1.txt"), edit_file(text)).unwrap();
    let csv = std::fs::read_to_string(src.join("anchors.csv")).unwrap();
    let mut lines = csv.lines();
    let header = lines.next().unwrap().to_string();
    let row = lines
        .find(|l| l.starts_with("walking1_s5.txt,"))
        .unwrap()
        .to_string();
    std::fs::write(
        d.path().join("anchors.csv"),
        format!("{header}\n{}\n", edit_row(row)),
    )
    .unwrap();
    d
}

/// `neft retime` on a small dataset with its own CSV into `out`.
fn retime_small(d: &tempfile::TempDir, out: &Path, extra: &[&str]) -> Output {
    let data = d.path().join("data");
    let csv = d.path().join("anchors.csv");
    let mut args = vec![
        "retime",
        "--data",
        data.to_str().unwrap(),
        "--anchors",
        csv.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    run(&args)
}

/// Retime the small dataset and expect failure with all of `wants` in the message
/// and no output folder.
fn expect_retime_error(d: &tempfile::TempDir, extra: &[&str], wants: &[&str]) {
    let out = d.path().join("out");
    let o = retime_small(d, &out, extra);
    let e = stderr(&o);
    assert!(!o.status.success(), "expected failure, got success");
    for w in wants {
        assert!(e.contains(w), "error {e:?} lacks {w:?}");
    }
    assert!(!out.exists(), "partial output left behind");
    let leftovers: Vec<_> = std::fs::read_dir(d.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".out"))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
}

fn edit_line(text: String, line: usize, f: impl Fn(&str) -> String) -> String {
    text.lines()
        .enumerate()
        .map(|(i, l)| if i + 1 == line { f(l) } else { l.to_string() })
        .collect::<Vec<_>>()
        .join("\n")
        + "\n"
}

fn set_field(row: String, index: usize, value: &str) -> String {
    let mut f: Vec<String> = row.split(',').map(str::to_string).collect();
    f[index] = value.to_string();
    f.join(",")
}

#[test]
fn clean_small_dataset_retimes() {
    let d = small_dataset(|t| t, |r| r);
    let out = d.path().join("out");
    let o = retime_small(&d, &out, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    let s = &m["sequences"][0];
    assert_eq!(s["id"], "S5/walking_1");
    assert_eq!(s["source_sha256"].as_str().unwrap().len(), 64);
    let period = s["period"].as_f64().unwrap();
    let cycles = s["cycles"].as_u64().unwrap() as f64;
    assert_eq!(
        s["frames_out"].as_f64().unwrap(),
        (cycles * period).floor() + 1.0
    );
    let lines = std::fs::read_to_string(out.join("S5/walking_1.txt"))
        .unwrap()
        .lines()
        .count();
    assert_eq!(lines as u64, s["frames_out"].as_u64().unwrap());
}

#[test]
fn truncated_line() {
    let d = small_dataset(
        |t| edit_line(t, 10, |l| l[..l.len() / 2].to_string()),
        |r| r,
    );
    expect_retime_error(&d, &[], &["walking_1.txt:10:"]);
}

#[test]
fn wrong_column_count() {
    let d = small_dataset(|t| edit_line(t, 7, |l| format!("{l},0.0")), |r| r);
    expect_retime_error(
        &d,
        &[],
        &["walking_1.txt:7: expected 99 columns, found 100"],
    );
}

#[test]
fn non_number() {
    let d = small_dataset(|t| edit_line(t, 12, |l| l.replacen(",", ",abc", 1)), |r| r);
    expect_retime_error(&d, &[], &["walking_1.txt:12: column 2: expected a number"]);
}

#[test]
fn nan_value() {
    let d = small_dataset(
        |t| {
            edit_line(t, 5, |l| {
                let mut f: Vec<&str> = l.split(',').collect();
                f[40] = "NaN";
                f.join(",")
            })
        },
        |r| r,
    );
    expect_retime_error(
        &d,
        &[],
        &["walking_1.txt:5: column 41: value \"NaN\" is not finite"],
    );
}

#[test]
fn empty_file() {
    let d = small_dataset(|_| String::new(), |r| r);
    expect_retime_error(&d, &[], &["walking_1.txt: empty file"]);
}

#[test]
fn unknown_sequence_in_anchor_csv() {
    let d = small_dataset(
        |t| t,
        |r| {
            format!(
                "{r}\n{}",
                r.replacen("walking1_s5.txt", "walking1_s9.txt", 1)
            )
        },
    );
    expect_retime_error(
        &d,
        &[],
        &["anchors.csv:3: Dataset:", "S9/walking_1, which is not in"],
    );
}

#[test]
fn unsorted_anchors() {
    let d = small_dataset(|t| t, |r| set_field(r, 7, "1"));
    expect_retime_error(&d, &[], &["anchors.csv:2: column", "anchors not sorted"]);
}

#[test]
fn out_of_range_anchor() {
    let d = small_dataset(|t| t, |r| format!("{r},99999"));
    expect_retime_error(
        &d,
        &[],
        &["anchors.csv:2: column", "anchor 99999 is out of range"],
    );
}

#[test]
fn duplicate_anchor_strict() {
    let d = small_dataset(
        |t| t,
        |r| {
            let f: Vec<&str> = r.split(',').collect();
            let dup = f[6].to_string();
            let mut g: Vec<String> = f.iter().map(|s| s.to_string()).collect();
            g.insert(7, dup);
            g.join(",")
        },
    );
    expect_retime_error(&d, &["--strict"], &["anchors.csv:2: column", "is repeated"]);
}

#[test]
fn non_positive_period() {
    let d = small_dataset(|t| t, |r| set_field(r, 1, "0"));
    expect_retime_error(
        &d,
        &[],
        &["anchors.csv:2: Period: period must be a positive"],
    );
    let d = small_dataset(|t| t, |r| set_field(r, 1, "-70"));
    expect_retime_error(&d, &[], &["anchors.csv:2: Period:"]);
}

#[test]
fn unwritable_output_folder() {
    let d = small_dataset(|t| t, |r| r);
    let ro = d.path().join("readonly");
    std::fs::create_dir_all(&ro).unwrap();
    std::fs::write(ro.join("blocker"), "a file where a folder is needed").unwrap();
    // A file in the way of the output's parent is unwritable even for root.
    let out = ro.join("blocker").join("out");
    let o = retime_small(&d, &out, &[]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("blocker"), "{e}");
}

/// `neft retime` of the whole synthetic set into `out`.
fn retime_synth(out: &Path) -> Vec<String> {
    let data = synth();
    ["retime", "--data"]
        .iter()
        .map(|a| a.to_string())
        .chain([data.display().to_string(), "--anchors".into()])
        .chain([
            data.join("anchors.csv").display().to_string(),
            "--out".into(),
        ])
        .chain([out.display().to_string()])
        .collect()
}

/// Whether `dir` holds the staging folder of an output `retimed`.
fn staging_in(dir: &Path) -> bool {
    std::fs::read_dir(dir).unwrap().flatten().any(|e| {
        e.file_name()
            .to_string_lossy()
            .starts_with(".retimed.staging")
    })
}

#[test]
fn killed_retime_leaves_nothing_and_rerun_completes() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("retimed");
    let args = retime_synth(&out);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    // Kill it as soon as it has started writing into its staging folder; a run
    // that finished first proves nothing, so it is cleared and tried again.
    let mut killed_mid_run = false;
    for _ in 0..5 {
        let mut child = neft()
            .args(&args)
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
        loop {
            let staging = staging_in(d.path());
            if staging || std::time::Instant::now() > deadline {
                break;
            }
            if child.try_wait().unwrap().is_some() {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        let _ = child.kill(); // SIGKILL
        if !child.wait().unwrap().success() {
            assert!(!out.exists(), "a killed run left a partial output folder");
            killed_mid_run = true;
            break;
        }
        std::fs::remove_dir_all(&out).unwrap();
    }
    assert!(
        killed_mid_run,
        "retime finished before it could be killed, five times"
    );
    let o = neft().args(&args).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["sequences"].as_array().unwrap().len(), 28);
    for s in m["sequences"].as_array().unwrap() {
        let id = s["id"].as_str().unwrap();
        let n = std::fs::read_to_string(out.join(format!("{id}.txt")))
            .unwrap()
            .lines()
            .count();
        assert_eq!(n as u64, s["frames_out"].as_u64().unwrap(), "{id}");
    }
    let left: Vec<_> = std::fs::read_dir(d.path())
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(left.is_empty(), "stale temporary folders: {left:?}");
}

/// Ctrl-C (SIGINT) or SIGTERM while the output is being staged: the process
/// removes its staging folder before it ends, and an earlier output stays whole.
#[cfg(unix)]
#[test]
fn interrupted_retime_removes_its_staging_folder() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("retimed");
    let args = retime_synth(&out);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let first = run(&args);
    assert!(first.status.success(), "{}", stderr(&first));
    let manifest = std::fs::read(out.join("manifest.json")).unwrap();
    for (signal, code) in [(libc::SIGINT, 130), (libc::SIGTERM, 143)] {
        let mut interrupted = false;
        for _ in 0..5 {
            let child = neft()
                .args(&args)
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap();
            let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
            let staging = || staging_in(d.path());
            while !staging() && std::time::Instant::now() < deadline {
                std::thread::sleep(std::time::Duration::from_millis(1));
            }
            // SAFETY: sending a signal to our own child.
            unsafe { libc::kill(child.id() as i32, signal) };
            let o = child.wait_with_output().unwrap();
            if o.status.success() {
                continue; // finished first: proves nothing
            }
            assert_eq!(o.status.code(), Some(code), "{}", stderr(&o));
            assert!(
                stderr(&o).contains("unfinished folder(s) removed"),
                "{}",
                stderr(&o)
            );
            assert!(!staging(), "an interrupted run left its staging folder");
            assert!(
                !d.path().join(".retimed.neft-lock").exists(),
                "an interrupted run left its lock file"
            );
            assert_eq!(std::fs::read(out.join("manifest.json")).unwrap(), manifest);
            interrupted = true;
            break;
        }
        assert!(interrupted, "retime finished before the signal, five times");
    }
}

#[test]
fn fk_prints_96_values_per_protocol_frame() {
    let file = synth().join("S5/walking_1.txt");
    let frames = std::fs::read_to_string(&file).unwrap().lines().count();
    let o = run(&["fk", file.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8(o.stdout).unwrap();
    let rows: Vec<&str> = text.lines().collect();
    assert_eq!(rows.len(), frames.div_ceil(2));
    assert!(rows.iter().all(|r| r.split(',').count() == 96));
    // Root zeroed: the first joint is at the origin.
    assert!(rows[3]
        .split(',')
        .take(3)
        .all(|v| v.parse::<f64>().unwrap() == 0.0));
    let kept = run(&["fk", file.to_str().unwrap(), "--every", "1", "--keep-root"]);
    let text = String::from_utf8(kept.stdout).unwrap();
    assert_eq!(text.lines().count(), frames);
    let last: Vec<f64> = text
        .lines()
        .last()
        .unwrap()
        .split(',')
        .map(|v| v.parse().unwrap())
        .collect();
    assert!(
        last[0].abs() + last[2].abs() > 1000.0,
        "the root walked somewhere"
    );
}

#[test]
fn anchors_detect_and_compare_on_synthetic_truth() {
    let data = synth();
    let o = run(&[
        "anchors",
        "compare",
        "--data",
        data.to_str().unwrap(),
        "--anchors",
        data.join("anchors.csv").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8(o.stdout).unwrap();
    let total = text.lines().last().unwrap();
    let pct: f64 = total
        .rsplit('(')
        .next()
        .unwrap()
        .trim_end_matches("%)")
        .parse()
        .unwrap();
    assert!(pct >= 95.0, "{total}");
}
