//! `neft all` end to end on the synthetic data (a small model so that it is quick):
//! same seed → identical outputs, a rerun skips everything, and changing one
//! parameter reruns only that stage and the ones after it.

use std::path::{Path, PathBuf};
use std::process::Command;

mod support;
use support::{config, SMALL_MODEL};

/// A small render beside the small model.
const SMALL_RENDER: &[&str] = &["--set", "render.size=128", "--set", "render.frames=60..68"];

fn all(runs: &Path, name: &str, extra: &[&str]) -> (String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_neft"))
        .arg("all")
        .arg("--config")
        .arg(config())
        .args([
            "--set",
            &format!("run.runs={}", runs.display()),
            "--name",
            name,
        ])
        .args(SMALL_MODEL)
        .args(SMALL_RENDER)
        .args(extra)
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "neft all failed:\n{out}\n{err}");
    (out, err)
}

fn files(root: &Path) -> Vec<PathBuf> {
    fn walk(d: &Path, root: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(d).unwrap().flatten() {
            let p = e.path();
            if p.file_name().unwrap().to_string_lossy().starts_with('.') {
                continue;
            }
            if p.is_dir() {
                walk(&p, root, out);
            } else {
                out.push(p.strip_prefix(root).unwrap().to_path_buf());
            }
        }
    }
    let mut v = Vec::new();
    walk(root, root, &mut v);
    v.sort();
    v
}

/// JSON with timing fields removed and the run folder's own path neutralised.
fn normalise_json(text: &str, run_root: &Path) -> serde_json::Value {
    fn strip(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(m) => {
                // The hash of an upstream file that records timings differs with them.
                let timed = m
                    .get("path")
                    .and_then(|p| p.as_str())
                    .is_some_and(|p| p.ends_with("manifest.json") || p.ends_with("state.json"));
                if timed {
                    m.remove("sha256");
                }
                m.retain(|k, _| {
                    let k = k.to_lowercase();
                    !(k.contains("second")
                        || k.contains("elapsed")
                        || k.contains("timing")
                        || k.contains("per_s")
                        || k.ends_with("_ms") && k.contains("latency")
                        || k == "started"
                        || k == "finished")
                });
                m.values_mut().for_each(strip);
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(strip),
            _ => {}
        }
    }
    let text = text.replace(&run_root.display().to_string(), "<run>");
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    strip(&mut v);
    v
}

#[test]
fn pipeline_is_deterministic_cached_and_incremental() {
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("runs");
    let (summary, _) = all(&runs, "a", &[]);
    for stage in [
        "synth", "retime", "train", "eval", "export", "render", "sheets",
    ] {
        assert!(
            summary.contains(&format!("{stage:<8} ran")),
            "{stage} did not run:\n{summary}"
        );
    }
    all(&runs, "b", &[]);
    let (a, b) = (runs.join("a"), runs.join("b"));
    let fa = files(&a);
    assert_eq!(fa, files(&b), "the two runs wrote different files");
    assert!(fa.iter().any(|f| f.extension().is_some_and(|e| e == "png")));
    assert!(fa.iter().any(|f| f.extension().is_some_and(|e| e == "bvh")));
    for f in &fa {
        let (x, y) = (
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
        );
        if f.extension().is_some_and(|e| e == "json") {
            let nx = normalise_json(&String::from_utf8(x).unwrap(), &a);
            let ny = normalise_json(&String::from_utf8(y).unwrap(), &b);
            assert!(
                nx == ny,
                "{} differs beyond timings:\n{nx}\n{ny}",
                f.display()
            );
        } else if f
            .extension()
            .is_some_and(|e| e == "md" || e == "csv" || e == "txt" || e == "bvh")
        {
            let sx = String::from_utf8_lossy(&x).replace(&a.display().to_string(), "<run>");
            let sy = String::from_utf8_lossy(&y).replace(&b.display().to_string(), "<run>");
            assert!(sx == sy, "{} differs", f.display());
        } else {
            assert!(x == y, "{} differs", f.display());
        }
    }
    // Nothing changed: everything is skipped.
    let (summary, _) = all(&runs, "a", &[]);
    assert_eq!(summary.matches(" skipped").count(), 7, "{summary}");
    // One render parameter changed: only render and sheets rerun.
    let (summary, _) = all(&runs, "a", &["--set", "render.frames=60..64"]);
    for stage in ["synth", "retime", "train", "eval", "export"] {
        assert!(
            summary.contains(&format!("{stage:<8} skipped")),
            "{stage}:\n{summary}"
        );
    }
    for stage in ["render", "sheets"] {
        assert!(
            summary.contains(&format!("{stage:<8} ran")),
            "{stage}:\n{summary}"
        );
    }
    // --force reruns everything.
    let (summary, _) = all(&runs, "a", &["--set", "render.frames=60..64", "--force"]);
    assert_eq!(summary.matches(" ran ").count(), 7, "{summary}");
}

#[test]
fn bad_configuration_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("bad.toml");
    std::fs::write(&bad, "[train]\nwindowz = 3\n").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_neft"))
        .args(["all", "--config", bad.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("bad.toml: [train] windowz: `neft train` has no flag --windowz"),
        "{e}"
    );
    std::fs::write(&bad, "[train\nwindows = 3\n").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_neft"))
        .args(["config", "show", "--config", bad.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("bad.toml"));
}

/// The cache is keyed on the program that made an output: the same executable
/// (even copied elsewhere) skips, a different one (here: one extra byte, as any
/// code change makes) reruns every stage, and the record names the build.
#[test]
fn a_different_build_recomputes() {
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("runs");
    let exe = |name: &str, extra: &[u8]| {
        let p = tmp.path().join(name);
        let mut bytes = std::fs::read(env!("CARGO_BIN_EXE_neft")).unwrap();
        bytes.extend_from_slice(extra);
        std::fs::write(&p, bytes).unwrap();
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o755)).unwrap();
        }
        p
    };
    let (same, other) = (exe("neft-copy", &[]), exe("neft-other", b"\0rebuilt"));
    let run = |bin: &Path| {
        let o = Command::new(bin)
            .args(["all", "--config"])
            .arg(config())
            .args(["--set", &format!("run.runs={}", runs.display())])
            .args(["--name", "b", "--until", "retime"])
            .output()
            .unwrap();
        let out = String::from_utf8_lossy(&o.stdout).into_owned();
        assert!(
            o.status.success(),
            "{out}\n{}",
            String::from_utf8_lossy(&o.stderr)
        );
        out
    };
    let first = run(Path::new(env!("CARGO_BIN_EXE_neft")));
    assert_eq!(first.matches(" ran ").count(), 2, "{first}");
    let copied = run(&same);
    assert_eq!(copied.matches(" skipped").count(), 2, "{copied}");
    let rebuilt = run(&other);
    assert_eq!(rebuilt.matches(" ran ").count(), 2, "{rebuilt}");
    let record: serde_json::Value =
        serde_json::from_slice(&std::fs::read(runs.join("b/.state/retime.json")).unwrap()).unwrap();
    let hash = record["build"]["executable_sha256"].as_str().unwrap();
    assert_eq!(hash.len(), 64, "{record}");
    let sha = {
        use sha2::Digest;
        hex::encode(sha2::Sha256::digest(std::fs::read(&other).unwrap()))
    };
    assert_eq!(hash, sha, "the record names the build that ran");
}
