//! `neft comfy submit` and `neft comfy models` end to end against a local ComfyUI
//! stand-in (ComfyUI's endpoints and reply shapes), on sheets made by `neft sheets`.

#[path = "../export/tests/support/comfy_standin.rs"]
mod standin;

use serde_json::Value;
use standin::{Mode, StandIn};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

fn neft(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_neft"))
        .args(args)
        .output()
        .unwrap()
}

fn text(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// A sheets folder (two sheets, seeds 7 and 8), made once and copied per test.
fn sheets_template() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let root = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("comfy-roundtrip");
        let _ = std::fs::remove_dir_all(&root);
        let p = |s: &str| root.join(s).display().to_string();
        for args in [
            vec!["synth", "--out", &p("data"), "--seed", "3"],
            vec![
                "render",
                "--data",
                &p("data"),
                "--sequence",
                "S5/walking_1",
                "--out",
                &p("render"),
                "--engine",
                "builtin",
                "--size",
                "64",
                "--frames",
                "0..8",
                "--threads",
                "1",
            ],
            vec![
                "sheets",
                "--render",
                &p("render"),
                "--out",
                &p("sheets"),
                "--k",
                "4",
                "--seeds",
                "7,8",
                "--checkpoint",
                "ckpt.safetensors",
                "--controlnet",
                "depth.pth",
            ],
        ] {
            let o = neft(&args);
            assert!(o.status.success(), "{args:?}: {:?}", text(&o));
        }
        root.join("sheets")
    })
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.path().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

fn sheets(tmp: &Path) -> PathBuf {
    let d = tmp.join("sheets");
    copy_dir(sheets_template(), &d);
    d
}

fn files(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .map(|r| {
            r.map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

fn submit(srv: &StandIn, dir: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "comfy",
        "submit",
        "--server",
        &srv.url,
        "--dir",
        dir.to_str().unwrap(),
        "--poll-ms",
        "20",
    ];
    args.extend_from_slice(extra);
    neft(&args)
}

#[test]
fn submit_waits_reports_and_downloads() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = sheets(tmp.path());
    let srv = StandIn::start(Mode::Http);
    srv.state.lock().unwrap().fail_seeds = vec![8];
    let o = submit(&srv, &dir, &[]);
    let (out, err) = text(&o);
    // One seed fails in execution: reported with ComfyUI's node and message, exit 1.
    assert_eq!(o.status.code(), Some(1), "{out}\n{err}");
    assert_eq!(
        out.matches("FAILED at node 8 (KSampler)").count(),
        2,
        "{out}"
    );
    assert!(
        out.contains("torch.OutOfMemoryError: Allocation on device"),
        "{out}"
    );
    assert!(err.contains("2 of 4 prompt(s) failed"), "{err}");
    assert!(
        err.contains("checkpoint ckpt.safetensors: on the server"),
        "{err}"
    );
    {
        let s = srv.state.lock().unwrap();
        // Uploaded under exactly the names the workflows load.
        let names: Vec<&String> = s.inputs.keys().collect();
        assert_eq!(
            names,
            ["S5_walking_1_sheet_0000.png", "S5_walking_1_sheet_0001.png"]
        );
        for i in 0..2 {
            let local = dir.join(format!("S5/walking_1/sheet_{i:04}"));
            let wf: Value = serde_json::from_str(
                &std::fs::read_to_string(local.with_extension("workflow.json")).unwrap(),
            )
            .unwrap();
            assert_eq!(
                wf["3"]["inputs"]["image"],
                format!("S5_walking_1_sheet_{i:04}.png"),
                "the saved workflow loads the uploaded name"
            );
            assert_eq!(
                s.inputs[&format!("S5_walking_1_sheet_{i:04}.png")],
                std::fs::read(local.with_extension("png")).unwrap()
            );
        }
        assert_eq!(s.prompts.len(), 4);
        for (_, wf) in &s.prompts {
            let image = wf["3"]["inputs"]["image"].as_str().unwrap();
            assert!(s.inputs.contains_key(image));
        }
    }
    let generated = dir.join("generated");
    assert_eq!(
        files(&generated),
        [
            "S5_walking_1_sheet_0000_seed7.png",
            "S5_walking_1_sheet_0001_seed7.png",
            "manifest.json"
        ]
    );
    // The downloaded image is the server's output (the stand-in returns the loaded sheet).
    assert_eq!(
        std::fs::read(generated.join("S5_walking_1_sheet_0001_seed7.png")).unwrap(),
        std::fs::read(dir.join("S5/walking_1/sheet_0001.png")).unwrap()
    );
    let m: Value =
        serde_json::from_str(&std::fs::read_to_string(generated.join("manifest.json")).unwrap())
            .unwrap();
    assert_eq!(m["stage"], "diffuse");
    let prompts = m["prompts"].as_array().unwrap();
    assert_eq!(prompts.len(), 4);
    let ids: Vec<String> = srv
        .state
        .lock()
        .unwrap()
        .prompts
        .iter()
        .map(|p| p.0.clone())
        .collect();
    for p in prompts {
        assert!(ids.contains(&p["prompt_id"].as_str().unwrap().to_string()));
        assert_eq!(p["checkpoints"], serde_json::json!(["ckpt.safetensors"]));
        assert_eq!(p["controlnets"], serde_json::json!(["depth.pth"]));
        let want = if p["seed"] == 8 { "failed" } else { "success" };
        assert_eq!(p["status"], want, "{p}");
    }

    // A rerun that succeeds: nothing added to ComfyUI's input folder, and locally
    // only the images of the prompts that failed before.
    srv.state.lock().unwrap().fail_seeds.clear();
    let o = submit(&srv, &dir, &[]);
    assert!(o.status.success(), "{:?}", text(&o));
    assert_eq!(srv.state.lock().unwrap().inputs.len(), 2);
    let after = files(&generated);
    assert_eq!(after.len(), 5, "{after:?}");
    let o = submit(&srv, &dir, &[]);
    assert!(o.status.success(), "{:?}", text(&o));
    assert_eq!(files(&generated), after, "a rerun added files");
    assert_eq!(srv.state.lock().unwrap().inputs.len(), 2);
}

#[test]
fn models_are_checked_before_anything_is_queued() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = sheets(tmp.path());
    let srv = StandIn::start(Mode::Http);
    let o = neft(&["comfy", "models", "--server", &srv.url]);
    let (out, _) = text(&o);
    assert!(o.status.success());
    assert!(
        out.contains("checkpoints (2):\n  v1-5-pruned-emaonly.safetensors\n  ckpt.safetensors")
            && out.contains("  depth.pth"),
        "{out}"
    );
    srv.state.lock().unwrap().checkpoints = vec!["sd_xl_base_1.0.safetensors".into()];
    let o = submit(&srv, &dir, &[]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        err.contains(
            "lacks checkpoint \"ckpt.safetensors\" (the server has: sd_xl_base_1.0.safetensors)"
        ) && err.contains("ControlNet depth.pth: on the server")
            && err.contains("nothing was queued"),
        "{err}"
    );
    let s = srv.state.lock().unwrap();
    assert!(s.inputs.is_empty() && s.prompts.is_empty());
    assert!(!dir.join("generated").exists());
}

#[test]
fn https_no_wait_and_ca_cert() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = sheets(tmp.path());
    let srv = StandIn::start(Mode::Https);
    let ca = tmp.path().join("ca.pem");
    std::fs::write(&ca, srv.cert_pem.as_ref().unwrap()).unwrap();
    let o = submit(&srv, &dir, &["--no-wait"]);
    assert_eq!(
        o.status.code(),
        Some(1),
        "an untrusted certificate is refused"
    );
    let o = submit(
        &srv,
        &dir,
        &["--no-wait", "--ca-cert", ca.to_str().unwrap()],
    );
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    assert_eq!(out.matches(": queued, prompt ").count(), 4, "{out}");
    assert!(err.contains("queued 4 prompt(s)"), "{err}");
    assert!(
        !dir.join("generated").exists(),
        "--no-wait downloads nothing"
    );
    let s = srv.state.lock().unwrap();
    assert_eq!(s.prompts.len(), 4);
    assert!(s.requests.iter().all(|r| !r.starts_with("GET /history")));
}

#[test]
fn names_from_sheets_and_server_stay_inside() {
    let tmp = tempfile::tempdir().unwrap();
    let srv = StandIn::start(Mode::Http);
    std::fs::write(tmp.path().join("secret.png"), b"\x89PNG\r\n\x1a\nsecret").unwrap();
    for (from, to) in [
        ("\"sheet_0000.png\"", "\"../../../secret.png\""),
        ("\"sheet_0000.png\"", "\"/etc/passwd\""),
        ("\"sheet_0000.workflow.json\"", "\"../../x.workflow.json\""),
        ("\"S5_walking_1_sheet_0000.png\"", "\"../evil.png\""),
    ] {
        let dir = tmp.path().join("s1");
        let _ = std::fs::remove_dir_all(&dir);
        copy_dir(sheets_template(), &dir);
        let info = dir.join("S5/walking_1/sheet_0000.json");
        let t = std::fs::read_to_string(&info).unwrap();
        std::fs::write(&info, t.replacen(from, to, 1)).unwrap();
        let o = submit(&srv, &dir, &[]);
        let (_, err) = text(&o);
        assert_eq!(o.status.code(), Some(1), "{to}: {err}");
        assert!(
            err.contains("sheet_0000.json") && err.contains(&to[1..to.len() - 1]),
            "{err}"
        );
        let s = srv.state.lock().unwrap();
        assert!(
            s.requests.is_empty(),
            "{to}: the server was asked {:?}",
            s.requests
        );
    }

    // A server naming its output "../evil.png": that prompt fails, nothing written outside.
    let dir = sheets(tmp.path());
    srv.state.lock().unwrap().fake_output_name = Some(("".into(), "../evil.png".into()));
    let o = submit(&srv, &dir, &[]);
    let (out, _) = text(&o);
    assert_eq!(o.status.code(), Some(1));
    assert_eq!(out.matches("not a plain file name").count(), 4, "{out}");
    assert!(!dir.join("evil.png").exists() && !tmp.path().join("evil.png").exists());
    assert_eq!(files(&dir.join("generated")), ["manifest.json"]);

    // An --out the user owns is refused, untouched.
    let mine = tmp.path().join("mine");
    std::fs::create_dir_all(&mine).unwrap();
    std::fs::write(mine.join("notes.txt"), "keep").unwrap();
    srv.state.lock().unwrap().fake_output_name = None;
    let o = submit(&srv, &dir, &["--out", mine.to_str().unwrap()]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(1));
    assert!(err.contains("did not write"), "{err}");
    assert_eq!(files(&mine), ["notes.txt"]);
}

#[test]
fn bad_client_limits_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = sheets(tmp.path());
    for (flag, value, msg) in [
        ("--request-timeout-s", "0", "--request-timeout-s 0"),
        ("--request-timeout-s", "nan", "--request-timeout-s NaN"),
        ("--max-reply-mb", "0", "--max-reply-mb 0"),
        (
            "--deadline-s",
            "1e30",
            "--deadline-s 1000000000000000000000000000000",
        ),
        ("--poll-ms", "1", "--poll-ms 1"),
    ] {
        let o = neft(&[
            "comfy",
            "submit",
            "--server",
            "http://127.0.0.1:9",
            "--dir",
            dir.to_str().unwrap(),
            flag,
            value,
        ]);
        let (_, err) = text(&o);
        assert_eq!(o.status.code(), Some(1), "{flag} {value}: {err}");
        assert!(err.contains(msg), "{flag} {value}: {err}");
    }
    let o = neft(&["comfy", "models", "--server", "ftp://x"]);
    assert!(text(&o)
        .1
        .contains("expected http://HOST:PORT or https://HOST:PORT"));
}

/// `neft all` runs the diffuse stage when `[comfy] server` is set, caches it like the
/// other stages, and leaves it off otherwise.
#[test]
fn all_runs_the_diffuse_stage_when_a_server_is_configured() {
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("runs");
    let srv = StandIn::start(Mode::Http);
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../neft.toml");
    let all = |extra: &[&str]| {
        let mut args = vec![
            "all".to_string(),
            "--config".into(),
            config.display().to_string(),
            "--name".into(),
            "c".into(),
            "--set".into(),
            format!("run.runs={}", runs.display()),
        ];
        for s in [
            "train.epochs=1",
            "train.skip=60",
            "train.hidden=32",
            "train.stages=1",
            "train.conv-channels=32",
            "render.size=64",
            // One window of four frames: one sheet.
            "render.frames=60..64",
            "sheets.seeds=5",
        ] {
            args.extend(["--set".into(), s.into()]);
        }
        args.extend(extra.iter().map(|s| s.to_string()));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = neft(&args);
        let (out, err) = text(&o);
        assert!(o.status.success(), "{out}\n{err}");
        out
    };
    // A bad server URL is refused before the first stage runs.
    let o = neft(&[
        "all",
        "--config",
        config.to_str().unwrap(),
        "--name",
        "c",
        "--set",
        &format!("run.runs={}", runs.display()),
        "--set",
        "comfy.server=ftp://gpu",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        text(&o)
            .1
            .contains("[comfy] server: ComfyUI server URL \"ftp://gpu\""),
        "{:?}",
        text(&o)
    );
    assert!(!runs.join("c/synth").exists());
    let summary = all(&[]);
    assert!(summary.contains("diffuse  off"), "{summary}");
    assert!(srv.state.lock().unwrap().requests.is_empty());
    let server = format!("comfy.server={}", srv.url);
    let with = ["--set", &server, "--set", "comfy.poll-ms=20"];
    let summary = all(&with);
    assert!(summary.contains("sheets   skipped"), "{summary}");
    assert!(summary.contains("diffuse  ran"), "{summary}");
    let diffuse = runs.join("c/diffuse");
    let made = files(&diffuse);
    assert!(
        made == ["S5_walking_1_sheet_0000_seed5.png", "manifest.json"],
        "{made:?}"
    );
    let queued = srv.state.lock().unwrap().prompts.len();
    let summary = all(&with);
    assert!(summary.contains("diffuse  skipped"), "{summary}");
    assert_eq!(
        srv.state.lock().unwrap().prompts.len(),
        queued,
        "a cached stage queued again"
    );
}

/// The presets: SD1.5 sheets of 256-px cells by default, SDXL of 384-px cells with
/// its own template and model names; `--cell` overrides either.
#[test]
fn presets_set_the_cell_size_template_and_models() {
    let tmp = tempfile::tempdir().unwrap();
    let render = sheets_template().parent().unwrap().join("render");
    let size = |dir: &Path| {
        let img = image::open(dir.join("S5/walking_1/sheet_0000.png")).unwrap();
        (img.width(), img.height())
    };
    // The shared sheets: defaults (sd15), one ground-truth row of four 256-px cells.
    assert_eq!(size(sheets_template()), (1024, 256));
    let sdxl = tmp.path().join("sdxl");
    let o = neft(&[
        "sheets",
        "--render",
        render.to_str().unwrap(),
        "--out",
        sdxl.to_str().unwrap(),
        "--preset",
        "sdxl",
    ]);
    assert!(o.status.success(), "{:?}", text(&o));
    assert_eq!(size(&sdxl), (1536, 384));
    let wf: Value = serde_json::from_str(
        &std::fs::read_to_string(sdxl.join("S5/walking_1/sheet_0000.workflow.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(wf["1"]["inputs"]["ckpt_name"], "sd_xl_base_1.0.safetensors");
    assert_eq!(wf["8"]["inputs"]["sampler_name"], "dpmpp_2m");
    assert_eq!(wf["7"]["inputs"]["width"], 1536);
    let cell = tmp.path().join("cell");
    let o = neft(&[
        "sheets",
        "--render",
        render.to_str().unwrap(),
        "--out",
        cell.to_str().unwrap(),
        "--cell",
        "96",
    ]);
    assert!(o.status.success(), "{:?}", text(&o));
    assert_eq!(size(&cell), (384, 128));
    let o = neft(&[
        "sheets",
        "--render",
        render.to_str().unwrap(),
        "--out",
        tmp.path().join("x").to_str().unwrap(),
        "--cell",
        "100000",
    ]);
    assert!(text(&o).1.contains("--cell 100000: expected 16 to 2048"));
    assert!(!tmp.path().join("x").exists());
}
