//! Processes killed mid-stage (SIGKILL) leave the previous output or none, and a
//! rerun completes correctly.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

mod support;
use support::SMALL_NETWORK;

fn neft() -> Command {
    Command::new(env!("CARGO_BIN_EXE_neft"))
}

fn synth() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("synth-faults");
        let o = neft()
            .args(["synth", "--out", dir.to_str().unwrap(), "--seed", "5"])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        dir
    })
}

/// Start `args` (with `envs` set), SIGKILL it once `ready()` holds (or it has run
/// `max`), and return whether it was killed before finishing.
fn kill_when(
    args: &[&str],
    envs: &[(&str, &Path)],
    ready: impl Fn() -> bool,
    max: Duration,
) -> bool {
    let mut child = neft()
        .args(args)
        .envs(envs.iter().copied())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while !ready() && start.elapsed() < max {
        if child.try_wait().unwrap().is_some() {
            return false;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let finished = child.try_wait().unwrap().is_some();
    let _ = child.kill();
    let _ = child.wait();
    !finished
}

/// [`kill_when`] until a kill lands before the run finishes (after `reset()`
/// clears a finished run's output), at most five tries: a test of what a kill
/// leaves behind must not pass because the run was quicker than the kill.
fn kill_mid_run(
    args: &[&str],
    envs: &[(&str, &Path)],
    ready: impl Fn() -> bool,
    max: Duration,
    reset: impl Fn(),
) {
    for _ in 0..5 {
        if kill_when(args, envs, &ready, max) {
            return;
        }
        reset();
    }
    panic!("the run finished before it could be killed, five times: {args:?}");
}

#[test]
fn killed_training_resumes_and_completes() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = tmp.path().join("ckpt");
    let data = synth();
    let mut base = vec![
        "train",
        "--data",
        data.to_str().unwrap(),
        "--out",
        ckpt.to_str().unwrap(),
        "--epochs",
        "3",
        "--skip",
        "150",
        "--quiet",
    ];
    base.extend_from_slice(SMALL_NETWORK);
    let state = ckpt.join("state.json");
    let reset = || {
        let _ = std::fs::remove_dir_all(&ckpt);
    };
    kill_mid_run(
        &base,
        &[],
        || state.is_file(),
        Duration::from_secs(300),
        reset,
    );
    // What is there is a whole checkpoint of a completed epoch.
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
    let epoch = s["epoch"].as_u64().unwrap();
    assert!((1..3).contains(&epoch), "epoch {epoch}");
    for f in ["config.json", "model.safetensors", "optimizer.safetensors"] {
        assert!(ckpt.join(f).is_file(), "{f} missing from a checkpoint");
    }
    let mut args = base.clone();
    args.push("--resume");
    let o = neft().args(&args).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
    assert_eq!(s["epoch"].as_u64().unwrap(), 3);
    assert_eq!(s["train_loss"].as_array().unwrap().len(), 3);
    let left: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(left.is_empty(), "temporary folders left: {left:?}");
}

/// A bf16 run records its precision and product unit in the checkpoint,
/// resumes in bf16 without being told, and refuses to resume in f32.
#[test]
fn bf16_run_resumes_in_bf16_and_refuses_f32() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = tmp.path().join("ckpt");
    let data = synth();
    let run = |epochs: &str, extra: &[&str]| {
        let mut args = vec![
            "train",
            "--data",
            data.to_str().unwrap(),
            "--out",
            ckpt.to_str().unwrap(),
            "--epochs",
            "2",
            "--stop-after",
            epochs,
            "--skip",
            "150",
            "--quiet",
        ];
        args.extend_from_slice(SMALL_NETWORK);
        args.extend_from_slice(extra);
        neft().args(&args).output().unwrap()
    };
    let o = run("1", &["--precision", "bf16"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let state = || -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(ckpt.join("state.json")).unwrap()).unwrap()
    };
    let s = state();
    assert_eq!(s["train"]["precision"], "bf16");
    let unit = s["units"][0].as_str().unwrap().to_string();
    assert!(
        ["amx", "avx512bf16", "f32"].contains(&unit.as_str()),
        "{unit}"
    );
    let o = run("2", &["--resume", "--precision", "f32"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("trained in bf16 and resumes only in bf16"),
        "{err}"
    );
    assert_eq!(
        state()["epoch"],
        1,
        "the refused resume changed the checkpoint"
    );
    let o = run("2", &["--resume"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = state();
    assert_eq!(s["epoch"], 2);
    assert_eq!(s["train"]["precision"], "bf16");
    assert_eq!(s["units"].as_array().unwrap().len(), 2);
}

/// Without `--precision`, training is bf16 exactly where bf16 products run on the
/// AMX tile unit, and f32 where a lower unit is all there is (or the tile unit is
/// switched off).
#[test]
fn default_precision_is_bf16_only_on_the_tile_unit() {
    let tmp = tempfile::tempdir().unwrap();
    let data = synth();
    let train = |name: &str, env: Option<(&str, &str)>| -> serde_json::Value {
        let ckpt = tmp.path().join(name);
        let mut cmd = neft();
        cmd.args(["train", "--data", data.to_str().unwrap(), "--out"])
            .arg(&ckpt)
            .args(["--epochs", "1", "--skip", "150", "--quiet"])
            .args(SMALL_NETWORK)
            .env_remove("NEFT_BF16_UNIT");
        if let Some((k, v)) = env {
            cmd.env(k, v);
        }
        let o = cmd.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_str(&std::fs::read_to_string(ckpt.join("state.json")).unwrap()).unwrap()
    };
    // Settings every CPU accepts: bf16 forced down to f32, and the tile unit off.
    for (i, (k, v)) in [("NEFT_BF16_UNIT", "f32"), ("NEFT_AMX", "0")]
        .into_iter()
        .enumerate()
    {
        let s = train(&format!("forced{i}"), Some((k, v)));
        assert_eq!(s["train"]["precision"], "f32", "{k}={v}");
    }
    let s = train("default", None);
    let (precision, unit) = (&s["train"]["precision"], &s["units"][0]);
    assert!(
        (precision == "bf16" && unit == "amx") || precision == "f32",
        "default precision {precision} on unit {unit}"
    );
}

#[test]
fn killed_render_rerun_renders_the_rest() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("render");
    let data = synth();
    let args = [
        "render",
        "--data",
        data.to_str().unwrap(),
        "--sequence",
        "S5/walking_1",
        "--out",
        out.to_str().unwrap(),
        "--engine",
        "builtin",
        "--size",
        "128",
        "--frames",
        "0..240",
        "--threads",
        "1",
    ];
    // The runs' own temporary folder, to see what they leave there.
    let temp = tmp.path().join("temp");
    std::fs::create_dir_all(&temp).unwrap();
    let envs = [("TMPDIR", temp.as_path())];
    // Kill it once some frames exist (the render folder or its staging sibling).
    let parent = tmp.path().to_path_buf();
    let reset = || {
        let _ = std::fs::remove_dir_all(&out);
    };
    kill_mid_run(
        &args,
        &envs,
        || pngs(&parent).len() >= 3,
        Duration::from_secs(120),
        reset,
    );
    assert!(
        pngs(&parent).len() < 240,
        "the killed render had already rendered every frame"
    );
    let scratch = |d: &Path| -> Vec<String> {
        std::fs::read_dir(d)
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with("neft-render-"))
            .collect()
    };
    assert!(
        !scratch(&temp).is_empty(),
        "the killed render left no scratch folder, so its removal is not tested"
    );
    // A frame a killed run had half written.
    let frames_dir = out.join("S5").join("walking_1").join("gt");
    let half = frames_dir.join(".frame_0239.png.tmp-999999999");
    std::fs::write(&half, b"half a PNG").unwrap();
    let o = neft().args(args).envs(envs).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let all = pngs(&out);
    assert_eq!(all.len(), 240, "every frame rendered after the rerun");
    for p in all {
        image::open(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    }
    assert!(!half.exists(), "the half-written frame was left");
    assert_eq!(
        scratch(&temp),
        Vec::<String>::new(),
        "scratch folders left in the temporary folder"
    );
}

/// Blender's Python, or None (a skip, except under CI=true where it is a failure).
fn blender_python() -> Option<PathBuf> {
    let p = std::env::var_os("NEFT_BLENDER_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python"));
    let ok = Command::new(&p)
        .args(["-c", "import bpy"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if ok {
        return Some(p);
    }
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!(
            "CI=true but Blender's bpy is not importable with {}",
            p.display()
        );
    }
    eprintln!(
        "skipping: no Python with bpy at {} (set NEFT_BLENDER_PYTHON)",
        p.display()
    );
    None
}

fn pngs(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        if let Ok(rd) = std::fs::read_dir(&d) {
            for e in rd.flatten() {
                let p = e.path();
                if p.is_dir() {
                    stack.push(p);
                } else if p.to_string_lossy().ends_with(".png") {
                    out.push(p);
                }
            }
        }
    }
    out
}

/// Mark a stand-in interpreter script executable.
fn make_executable(path: &Path) {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755)).unwrap();
}

/// `neft render` of six small frames of the synthetic S5/walking_1 into `out` with
/// Blender.
fn blender_render_args(out: &Path) -> Vec<String> {
    let data = synth().to_str().unwrap();
    let out = out.to_str().unwrap();
    [
        "render",
        "--data",
        data,
        "--sequence",
        "S5/walking_1",
        "--out",
        out,
        "--engine",
        "blender",
        "--size",
        "64",
        "--frames",
        "0..6",
    ]
    .map(String::from)
    .to_vec()
}

#[test]
fn blender_crash_mid_render_is_reported_and_rerun_completes() {
    let Some(python) = blender_python() else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("render");
    // A Blender that dies (SIGKILL) once it has written its first frame.
    let wrapper = tmp.path().join("crashing-python");
    std::fs::write(
        &wrapper,
        format!(
            "#!/usr/bin/env bash\n\
             if [ \"$1\" = \"-c\" ]; then exec {py:?} \"$@\"; fi\n\
             {py:?} \"$@\" &\n\
             pid=$!\n\
             for i in $(seq 1 3000); do\n\
               if find {out:?} -name 'frame_*.png' 2>/dev/null | grep -q .; then break; fi\n\
               sleep 0.05\n\
             done\n\
             kill -9 $pid\n\
             exit 137\n",
            py = python,
            out = out
        ),
    )
    .unwrap();
    make_executable(&wrapper);
    let args = blender_render_args(&out);
    // The run's own temporary folder, to see what Blender and the run leave there.
    let temp = tmp.path().join("temp");
    std::fs::create_dir_all(&temp).unwrap();
    let o = neft()
        .args(&args)
        .env("NEFT_BLENDER_PYTHON", &wrapper)
        .env("TMPDIR", &temp)
        .output()
        .unwrap();
    assert!(!o.status.success(), "a crashed Blender must fail the stage");
    let left: Vec<_> = std::fs::read_dir(&temp)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    assert!(left.is_empty(), "left in the temporary folder: {left:?}");
    let hidden: Vec<_> = std::fs::read_dir(out.join("S5").join("walking_1").join("gt"))
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        // `.neft-frames.json` is the folder's record of the frames it wrote.
        .filter(|n| n.starts_with('.') && !n.ends_with(".tmp.png") && n != ".neft-frames.json")
        .collect();
    assert!(
        hidden.is_empty(),
        "job files left in the output: {hidden:?}"
    );
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("Blender"), "{e}");
    let partial = pngs(&out);
    assert!(
        partial
            .iter()
            .all(|p| !p.file_name().unwrap().to_string_lossy().starts_with('.')),
        "half-written frames left: {partial:?}"
    );
    assert!(partial.len() < 6, "the crash happened before the end");
    // A frame a killed Blender had half written (its pid gone).
    let half = out
        .join("S5")
        .join("walking_1")
        .join("gt")
        .join(".frame_0005.999999999.tmp.png");
    std::fs::write(&half, b"half a PNG").unwrap();
    // The rerun with a working Blender renders the rest.
    let o = neft()
        .args(&args)
        .env("NEFT_BLENDER_PYTHON", &python)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!half.exists(), "the half-written frame was left");
    let all = pngs(&out);
    assert_eq!(all.len(), 6, "{all:?}");
    for p in all {
        image::open(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    }
}

/// A `neft render` killed on its own (not its process group) takes its Blender
/// with it: here a "Blender" that passes the bpy probe and then waits silently, so
/// that only the run's death can end it.
#[test]
#[cfg(target_os = "linux")]
fn killed_render_takes_its_blender_with_it() {
    let tmp = tempfile::tempdir().unwrap();
    let pid_file = tmp.path().join("blender.pid");
    let wrapper = tmp.path().join("silent-python");
    std::fs::write(
        &wrapper,
        format!(
            "#!/usr/bin/env bash\n\
             if [ \"$1\" = \"-c\" ]; then echo 4.5.15; exit 0; fi\n\
             echo $$ > {pid:?}.tmp && mv {pid:?}.tmp {pid:?}\n\
             exec sleep 300\n",
            pid = pid_file
        ),
    )
    .unwrap();
    make_executable(&wrapper);
    let out = tmp.path().join("render");
    let mut run = neft()
        .args(blender_render_args(&out))
        .env("NEFT_BLENDER_PYTHON", &wrapper)
        .env("TMPDIR", tmp.path())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    let blender = loop {
        if let Some(pid) = std::fs::read_to_string(&pid_file)
            .ok()
            .and_then(|s| s.trim().parse::<u32>().ok())
        {
            break pid;
        }
        assert!(
            run.try_wait().unwrap().is_none(),
            "the render ended before starting its Blender"
        );
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "no Blender started"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(
        motion::child::running(blender),
        "the stand-in Blender is not running"
    );
    run.kill().unwrap();
    run.wait().unwrap();
    let killed = Instant::now();
    while motion::child::running(blender) && killed.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let orphaned = motion::child::running(blender);
    if orphaned {
        // SAFETY: a plain kill(2) of the pid the stand-in wrote.
        unsafe { libc::kill(blender as i32, libc::SIGKILL) };
    }
    assert!(!orphaned, "Blender outlived the killed render by 10 s");
}

/// A PyTorch reference file that is missing or not what `cargo xtask torch-ref`
/// writes, an unknown model, or a device this build cannot use, fails `neft
/// bench model` before it measures anything.
#[test]
fn bench_model_rejects_what_it_cannot_use_up_front() {
    // Fails, prints nothing on stdout, and returns what it said on stderr.
    let fails_up_front = |args: &[&str]| -> String {
        let out = neft().args(["bench", "model"]).args(args).output().unwrap();
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(out.stdout.is_empty(), "{args:?} printed before failing");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("none.json");
    let err = fails_up_front(&["--models", "1w", "--torch-ref", missing.to_str().unwrap()]);
    assert!(err.contains("none.json"), "{err}");
    let wrong = tmp.path().join("wrong.json");
    std::fs::write(
        &wrong,
        r#"{"torch_version": "2", "threads": 2, "models": [{"name": "1w"}]}"#,
    )
    .unwrap();
    let err = fails_up_front(&["--models", "1w", "--torch-ref", wrong.to_str().unwrap()]);
    assert!(
        err.contains("wrong.json:1: not the JSON of `cargo xtask torch-ref`"),
        "{err}"
    );
    let err = fails_up_front(&["--models", "1w,2w"]);
    assert!(err.contains("unknown model `2w`"), "{err}");
    if !cfg!(feature = "cuda") {
        let err = fails_up_front(&["--models", "1w", "--device", "cuda"]);
        assert!(err.contains("no CUDA support"), "{err}");
    }
}

/// `NEFT_AMX` takes 0 or 1 and nothing else, checked before any work.
#[test]
fn a_bad_amx_setting_is_named() {
    let out = neft()
        .args(["config", "show"])
        .env("NEFT_AMX", "off")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("NEFT_AMX=off") && err.contains("must be 0"),
        "{err}"
    );
    assert!(out.stdout.is_empty(), "printed before failing");
    for ok in ["0", "1"] {
        let out = neft()
            .args(["config", "show"])
            .env("NEFT_AMX", ok)
            .output()
            .unwrap();
        assert!(out.status.success(), "NEFT_AMX={ok} refused");
    }
}

/// `NEFT_BF16_UNIT` must name a unit, and one this CPU has: refused before any work.
#[test]
fn a_bad_bf16_unit_setting_is_named() {
    let out = neft()
        .args(["config", "show"])
        .env("NEFT_BF16_UNIT", "avx2")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("NEFT_BF16_UNIT=`avx2`") && err.contains("expected amx, avx512bf16 or f32"),
        "{err}"
    );
    assert!(out.stdout.is_empty(), "printed before failing");
    // f32 is always there; with NEFT_AMX=0 the tile unit is not.
    let out = neft()
        .args(["config", "show"])
        .env("NEFT_BF16_UNIT", "f32")
        .output()
        .unwrap();
    assert!(out.status.success(), "NEFT_BF16_UNIT=f32 refused");
    let out = neft()
        .args(["config", "show"])
        .env("NEFT_BF16_UNIT", "amx")
        .env("NEFT_AMX", "0")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("does not allow that unit"), "{err}");
}

/// `--precision` takes f32 or bf16 only.
#[test]
fn a_bad_precision_is_named() {
    let out = neft()
        .args(["bench", "model", "--precision", "fp16", "--models", "1w"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("unknown precision `fp16`"), "{err}");
    let out = neft()
        .args(["predict", "--checkpoint", "nowhere", "--precision", "half"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("unknown precision `half`"), "{err}");
}

/// Output into a pipe its reader has closed ends the process quietly (as with
/// `neft config show | head -1`), not with a panic.
#[test]
fn a_closed_pipe_ends_quietly() {
    let mut child = neft()
        .args(["config", "show"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !err.contains("panicked") && !err.contains("Broken pipe"),
        "{err}"
    );
}
