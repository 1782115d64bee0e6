//! `cargo xtask torch-ref`: what it refuses before running anything, and that it
//! never writes over a file that is not one of its reports.

use std::process::Command;

fn xtask(args: &[&str], python: Option<&str>) -> std::process::Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_xtask"));
    c.arg("torch-ref").args(args);
    match python {
        Some(p) => c.env("NEFT_TORCH_PYTHON", p),
        None => c.env_remove("NEFT_TORCH_PYTHON"),
    };
    c.output().unwrap()
}

#[test]
fn bad_requests_are_refused_and_foreign_files_kept() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("torch.json");
    let o = tmp.path().join("torch.json");
    let o = o.to_str().unwrap();
    let err = |r: std::process::Output| {
        assert!(!r.status.success());
        String::from_utf8_lossy(&r.stderr).into_owned()
    };
    let e = err(xtask(&["--out", o, "--configs", "eager,fast"], None));
    assert!(e.contains("unknown configuration `fast`"), "{e}");
    let e = err(xtask(&["--out", o, "--models", "1w,2w"], None));
    assert!(e.contains("unknown model `2w`"), "{e}");
    // Asked for, but without torch: an error, not a silent skip.
    let e = err(xtask(&["--out", o, "--models", "1w"], Some("/bin/false")));
    assert!(e.contains("NEFT_TORCH_PYTHON=/bin/false"), "{e}");
    assert!(!out.exists());
    std::fs::write(&out, "my notes").unwrap();
    let e = err(xtask(&["--out", o, "--models", "1w"], None));
    assert!(
        e.contains("is not a report of `cargo xtask torch-ref`"),
        "{e}"
    );
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "my notes");
}
