//! `neft eval --zero-older`: a `stack` checkpoint evaluated with its older windows zeroed.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod support;
use support::SMALL_NETWORK;

fn neft(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_neft"))
        .args(args)
        .output()
        .expect("neft runs")
}

fn ok(args: &[&str]) -> Output {
    let o = neft(args);
    assert!(
        o.status.success(),
        "neft {args:?} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Quick training of the small network over every 60th start frame.
const QUICK: [&str; 5] = ["--preset", "quick", "--skip", "60", "--quiet"];

/// Synthetic data under `t/syn`, retimed on its own anchors into `t/ret`.
fn retimed_synth(t: &Path) -> PathBuf {
    let (syn, ret) = (t.join("syn"), t.join("ret"));
    ok(&["synth", "--out", s(&syn)]);
    ok(&[
        "retime",
        "--data",
        s(&syn),
        "--anchors",
        s(&syn.join("anchors.csv")),
        "--out",
        s(&ret),
    ]);
    ret
}

/// `neft eval --zero-older`: a `stack` checkpoint evaluated with its older windows
/// zeroed predicts what the same weights with `zero_older` in their config predict,
/// differs from them with the windows in where the gate lets them through, and is
/// refused for a model without older windows.
#[test]
fn eval_with_older_windows_zeroed() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let ret = retimed_synth(t);
    let train = |out: &Path, extra: &[&str]| {
        let mut args = vec!["train", "--data", s(&ret), "--out", s(out), "--epochs", "1"];
        args.extend(QUICK);
        args.extend_from_slice(SMALL_NETWORK);
        args.extend(extra);
        ok(&args);
    };
    let eval = |ck: &Path, out: &Path, extra: &[&str]| {
        let mut args = vec![
            "eval",
            "--checkpoint",
            s(ck),
            "--data",
            s(&ret),
            "--out",
            s(out),
        ];
        args.extend(extra);
        neft(&args)
    };
    let predictions = |ev: &Path| std::fs::read_to_string(ev.join("predictions.csv")).unwrap();
    let model_of = |ev: &Path| -> String {
        let j: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(ev.join("mpjpe.json")).unwrap()).unwrap();
        j["model"].as_str().unwrap().to_string()
    };
    // A gate wide enough to let the older window through.
    let ck = t.join("ck");
    train(
        &ck,
        &["--windows", "2", "--fusion", "stack", "--tau", "1e6"],
    );
    let (plain, zeroed) = (t.join("ev-plain"), t.join("ev-zeroed"));
    assert!(eval(&ck, &plain, &[]).status.success());
    let o = eval(&ck, &zeroed, &["--zero-older"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(model_of(&plain), "2w-stack");
    assert_eq!(model_of(&zeroed), "2w-stack-zeroed");
    assert_ne!(
        predictions(&plain),
        predictions(&zeroed),
        "zeroing the older window changed nothing although the gate is open"
    );
    // The same weights with `zero_older` in their config.
    let ck_cfg = t.join("ck-cfg");
    std::fs::create_dir(&ck_cfg).unwrap();
    for f in ["model.safetensors", ".neft-output.json"] {
        std::fs::copy(ck.join(f), ck_cfg.join(f)).unwrap();
    }
    let cfg = std::fs::read_to_string(ck.join("config.json")).unwrap();
    assert!(cfg.contains("\"zero_older\": false"), "{cfg}");
    let cfg = cfg.replace("\"zero_older\": false", "\"zero_older\": true");
    std::fs::write(ck_cfg.join("config.json"), cfg).unwrap();
    let by_cfg = t.join("ev-cfg");
    assert!(eval(&ck_cfg, &by_cfg, &[]).status.success());
    assert_eq!(predictions(&zeroed), predictions(&by_cfg));
    // No older windows: refused, naming the checkpoint, nothing written.
    let one = t.join("one");
    train(&one, &[]);
    let refused = t.join("ev-one");
    let o = eval(&one, &refused, &["--zero-older"]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains(s(&one)) && e.contains("1w") && e.contains("stack"),
        "{e}"
    );
    assert!(
        !refused.exists(),
        "a refused evaluation wrote {}",
        refused.display()
    );
}
