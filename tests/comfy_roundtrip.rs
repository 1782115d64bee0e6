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
            ".neft-output.json",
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
    assert_eq!(after.len(), 6, "{after:?}");
    // Only the two prompts that failed were queued again.
    assert_eq!(srv.state.lock().unwrap().prompts.len(), 6);
    let o = submit(&srv, &dir, &[]);
    assert!(o.status.success(), "{:?}", text(&o));
    assert_eq!(files(&generated), after, "a rerun added files");
    assert_eq!(srv.state.lock().unwrap().inputs.len(), 2);
    assert_eq!(
        srv.state.lock().unwrap().prompts.len(),
        6,
        "a rerun queued prompts whose images are there"
    );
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
    assert_eq!(
        files(&dir.join("generated")),
        [".neft-output.json", "manifest.json"]
    );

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
        ("--per-server", "0", "--per-server 0"),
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
    let o = neft(&[
        "comfy",
        "submit",
        "--server",
        "http://127.0.0.1:9",
        "--server",
        "http://127.0.0.1:9/",
        "--dir",
        dir.to_str().unwrap(),
    ]);
    assert!(
        text(&o)
            .1
            .contains("the server http://127.0.0.1:9 is given twice"),
        "{:?}",
        text(&o)
    );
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
        made == [
            ".neft-output.json",
            "S5_walking_1_sheet_0000_seed5.png",
            "manifest.json"
        ],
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

/// A copy of the shared sheets whose every sheet has the seeds `seeds`.
fn sheets_with_seeds(tmp: &Path, seeds: &[u64]) -> PathBuf {
    let d = sheets(tmp);
    for i in 0..2 {
        let p = d.join(format!("S5/walking_1/sheet_{i:04}.json"));
        let mut v: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        v["seeds"] = serde_json::json!(seeds);
        std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    }
    d
}

fn submit_args(servers: &[&StandIn], dir: &Path, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = [
        "comfy",
        "submit",
        "--dir",
        dir.to_str().unwrap(),
        "--poll-ms",
        "20",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    for s in servers {
        args.extend(["--server".to_string(), s.url.clone()]);
    }
    args.extend(extra.iter().map(|s| s.to_string()));
    args
}

fn submit_to(servers: &[&StandIn], dir: &Path, extra: &[&str]) -> Output {
    let args = submit_args(servers, dir, extra);
    neft(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

fn spawn_submit(servers: &[&StandIn], dir: &Path, extra: &[&str]) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_neft"))
        .args(submit_args(servers, dir, extra))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap()
}

/// A stand-in that takes `ms` per prompt, like one GPU, and answers `/history`
/// as soon as a prompt is done.
fn gpu(ms: u64) -> StandIn {
    let s = StandIn::start(Mode::Http);
    {
        let mut st = s.state.lock().unwrap();
        st.work_ms = ms;
        st.first_poll_empty = false;
    }
    s
}

fn wait_for(what: &str, mut f: impl FnMut() -> bool) {
    let t = std::time::Instant::now();
    while !f() {
        assert!(t.elapsed().as_secs() < 60, "timed out waiting for {what}");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}

/// (loaded image, seed) of every prompt a stand-in ran to the end.
fn ran(s: &StandIn) -> Vec<(String, u64)> {
    s.state
        .lock()
        .unwrap()
        .executed
        .iter()
        .map(|(_, seed, img)| (img.clone(), *seed))
        .collect()
}

/// The prompts a submit's journal records as made.
fn journal_records(journal: &Path) -> Vec<Value> {
    std::fs::read_to_string(journal)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|v| v["status"] == "success")
        .collect()
}

fn manifest_of(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap()
}

/// Every prompt in the manifest succeeded, was made by the server it names (that
/// server ran its prompt id), and its image is that server's output.
fn check_made_by(generated: &Path, sheets: &Path, servers: &[&StandIn], n: usize) {
    let m = manifest_of(generated);
    let prompts = m["prompts"].as_array().unwrap();
    assert_eq!(prompts.len(), n);
    for p in prompts {
        assert_eq!(p["status"], "success", "{p}");
        let url = p["comfy_server"].as_str().unwrap();
        let srv = servers.iter().find(|s| s.url == url).unwrap();
        let id = p["prompt_id"].as_str().unwrap();
        assert!(
            srv.state.lock().unwrap().executed.iter().any(|e| e.0 == id),
            "{url} did not run {id}"
        );
        let stem = p["sheet"].as_str().unwrap();
        let file = p["images"][0]["file"].as_str().unwrap();
        let i: usize = stem[stem.len() - 4..].parse().unwrap();
        assert_eq!(
            std::fs::read(generated.join(file)).unwrap(),
            std::fs::read(sheets.join(format!("S5/walking_1/sheet_{i:04}.png"))).unwrap(),
            "{file}"
        );
    }
}

#[test]
fn several_servers_share_the_load_and_one_without_the_model_is_left_out() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = sheets_with_seeds(tmp.path(), &[1, 2, 3, 4, 5, 6]);
    let (a, b, c) = (gpu(60), gpu(60), gpu(60));
    let lacking = gpu(60);
    lacking.state.lock().unwrap().checkpoints = vec!["other.safetensors".into()];
    let o = submit_to(
        &[&a, &lacking, &b, &c],
        &dir,
        &["--per-server", "2", "--progress", "json"],
    );
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    assert!(
        err.contains(&format!("server {} left out:", lacking.url))
            && err.contains("lacks checkpoint \"ckpt.safetensors\""),
        "{err}"
    );
    {
        let l = lacking.state.lock().unwrap();
        assert!(l.prompts.is_empty() && l.inputs.is_empty());
    }
    // Every prompt ran exactly once, spread over the three.
    let mut all: Vec<(String, u64)> = [&a, &b, &c].iter().flat_map(|s| ran(s)).collect();
    assert_eq!(all.len(), 12, "{all:?}");
    all.sort();
    all.dedup();
    assert_eq!(all.len(), 12, "a prompt ran twice");
    for s in [&a, &b, &c] {
        let mine = ran(s);
        assert!(mine.len() >= 2, "{}: only {} prompt(s)", s.url, mine.len());
        // Sheets went only to the servers that ran their prompts.
        for name in s.state.lock().unwrap().inputs.keys() {
            assert!(
                mine.iter().any(|(img, _)| img == name),
                "{name} on {}",
                s.url
            );
        }
    }
    let generated = dir.join("generated");
    check_made_by(&generated, &dir, &[&a, &b, &c], 12);
    assert!(!generated.join("progress.jsonl").exists());
    // The JSON lines for other tools.
    let events: Vec<Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l}: {e}")))
        .collect();
    let count = |k: &str| events.iter().filter(|e| e["event"] == k).count();
    assert_eq!(count("done"), 12, "{out}");
    assert_eq!(count("queued"), 12, "{out}");
    assert!(count("progress") >= 12, "{out}");
    for e in events.iter().filter(|e| e["event"] == "progress") {
        assert!(e["value"].as_u64() <= e["max"].as_u64(), "{e}");
    }
    let last = events.last().unwrap();
    assert_eq!(last["event"], "summary");
    assert_eq!(last["success"], 12);
}

#[test]
fn a_server_that_goes_away_hands_its_prompts_to_the_others() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = sheets_with_seeds(tmp.path(), &[1, 2, 3, 4, 5, 6]);
    let (a, b, c) = (gpu(80), gpu(80), gpu(80));
    let child = spawn_submit(&[&a, &b, &c], &dir, &["--per-server", "2"]);
    wait_for("b to run a prompt", || {
        !b.state.lock().unwrap().executed.is_empty()
    });
    b.state.lock().unwrap().down = true;
    let o = child.wait_with_output().unwrap();
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    assert!(
        err.contains(&format!("server {} stopped answering", b.url)),
        "{err}"
    );
    let generated = dir.join("generated");
    check_made_by(&generated, &dir, &[&a, &b, &c], 12);
    // On the servers that stayed, nothing ran twice.
    let mut stayed: Vec<(String, u64)> = [&a, &c].iter().flat_map(|s| ran(s)).collect();
    let n = stayed.len();
    stayed.sort();
    stayed.dedup();
    assert_eq!(
        stayed.len(),
        n,
        "a prompt ran twice on the servers that stayed"
    );
    let m = manifest_of(&generated);
    let by_b = m["prompts"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| p["comfy_server"] == b.url.as_str())
        .count();
    assert!(by_b < 12 && n + by_b >= 12, "b made {by_b}, the others {n}");

    // When every server goes away: the run fails naming each one's last error,
    // and a rerun into the same folder with a server that works finishes it.
    let dir = sheets_with_seeds(&tmp.path().join("2"), &[1, 2, 3]);
    let (d, e) = (gpu(150), gpu(150));
    let child = spawn_submit(&[&d, &e], &dir, &["--per-server", "1"]);
    let journal = dir.join("generated/progress.jsonl");
    wait_for("a prompt recorded", || {
        !journal_records(&journal).is_empty()
    });
    d.state.lock().unwrap().down = true;
    e.state.lock().unwrap().down = true;
    let o = child.wait_with_output().unwrap();
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("no ComfyUI server is left: ")
            && err.contains(&format!("{}: ", d.url))
            && err.contains(&format!("{}: ", e.url))
            && err.contains("a rerun into"),
        "{err}"
    );
    let generated = dir.join("generated");
    assert!(generated.join("progress.jsonl").exists());
    assert!(!generated.join("manifest.json").exists());
    let f = gpu(0);
    let o = submit_to(&[&f], &dir, &[]);
    assert!(o.status.success(), "{:?}", text(&o));
    let m = manifest_of(&generated);
    assert_eq!(m["prompts"].as_array().unwrap().len(), 6);
    assert!(
        f.state.lock().unwrap().prompts.len() < 6,
        "nothing was kept"
    );
}

#[test]
fn an_interrupted_submit_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = sheets(tmp.path());
    let srv = gpu(250);
    let generated = dir.join("generated");
    let pngs = || {
        files(&generated)
            .into_iter()
            .filter(|f| f.ends_with(".png"))
            .collect::<Vec<_>>()
    };
    let journal = generated.join("progress.jsonl");
    let child = spawn_submit(&[&srv], &dir, &["--per-server", "1"]);
    wait_for("two prompts recorded", || {
        journal_records(&journal).len() >= 2
    });
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGINT) }, 0);
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(130), "{:?}", text(&o));
    let made: Vec<String> = journal_records(&journal)
        .iter()
        .map(|r| r["images"][0]["file"].as_str().unwrap().to_string())
        .collect();
    assert!((2..4).contains(&made.len()), "{made:?}");
    assert!(pngs().len() >= made.len());
    assert!(!generated.join("manifest.json").exists());
    // One of the images damaged: it is made again, the others kept.
    let cut = generated.join(&made[0]);
    let bytes = std::fs::read(&cut).unwrap();
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let before = srv.state.lock().unwrap().prompts.len();
    srv.state.lock().unwrap().work_ms = 0;
    let o = submit_to(&[&srv], &dir, &[]);
    let (_, err) = text(&o);
    assert!(o.status.success(), "{err}");
    let kept = made.len() - 1;
    assert!(
        err.contains(&format!(
            "{kept} of 4 prompt(s) already downloaded and whole"
        )),
        "{err}"
    );
    assert_eq!(srv.state.lock().unwrap().prompts.len() - before, 4 - kept);
    assert_eq!(
        std::fs::read(&cut).unwrap(),
        bytes,
        "the damaged image was not made again"
    );
    assert!(!generated.join("progress.jsonl").exists());
    check_made_by(&generated, &dir, &[&srv], 4);

    // A deadline that passes mid-run: the same.
    let out2 = tmp.path().join("g2");
    srv.state.lock().unwrap().work_ms = 200;
    let o = submit_to(
        &[&srv],
        &dir,
        &[
            "--out",
            out2.to_str().unwrap(),
            "--per-server",
            "1",
            "--deadline-s",
            "0.5",
        ],
    );
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("submit deadline"), "{err}");
    srv.state.lock().unwrap().work_ms = 0;
    let o = submit_to(&[&srv], &dir, &["--out", out2.to_str().unwrap()]);
    assert!(o.status.success(), "{:?}", text(&o));
    check_made_by(&out2, &dir, &[&srv], 4);
}

#[test]
fn lying_servers_and_closed_websockets_still_run_every_prompt_once() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = sheets_with_seeds(tmp.path(), &[1, 2, 3]);
    let (a, b, c) = (gpu(40), gpu(40), gpu(40));
    {
        let mut s = a.state.lock().unwrap();
        s.queue_lie = Some(serde_json::json!("lots"));
        s.bogus_events = true;
    }
    b.state.lock().unwrap().ws_close_after = Some(3);
    c.state.lock().unwrap().ws_refuse = true;
    let o = submit_to(&[&a, &b, &c], &dir, &["--progress", "json"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    assert!(
        err.contains(&format!("server {} sent what does not fit", a.url))
            && err.contains(&format!("live events from {} ended", b.url))
            && err.contains(&format!("no live events from {}", c.url)),
        "{err}"
    );
    let mut all: Vec<(String, u64)> = [&a, &b, &c].iter().flat_map(|s| ran(s)).collect();
    assert_eq!(all.len(), 6);
    all.sort();
    all.dedup();
    assert_eq!(all.len(), 6);
    check_made_by(&dir.join("generated"), &dir, &[&a, &b, &c], 6);
    // Progress only for prompts of this submit, never beyond its max.
    let m = manifest_of(&dir.join("generated"));
    let ids: Vec<&str> = m["prompts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["prompt_id"].as_str().unwrap())
        .collect();
    for l in out.lines() {
        let e: Value = serde_json::from_str(l).unwrap();
        if e["event"] == "progress" {
            assert!(ids.contains(&e["prompt_id"].as_str().unwrap()), "{e}");
            assert!(e["value"].as_u64() <= e["max"].as_u64(), "{e}");
        }
    }
}

/// `[comfy] servers = [...]` in a configuration: every URL is checked before the
/// first stage runs.
#[test]
fn configured_servers_are_checked_before_any_stage() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("neft.toml");
    std::fs::write(
        &cfg,
        "[run]\nruns = \"runs\"\n[comfy]\nservers = [\"http://127.0.0.1:1\", \"ftp://gpu2\"]\n",
    )
    .unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_neft"))
        .args(["all", "--config", cfg.to_str().unwrap()])
        .current_dir(tmp.path())
        .output()
        .unwrap();
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("neft.toml: [comfy] server: ComfyUI server URL \"ftp://gpu2\""),
        "{err}"
    );
    assert!(!tmp.path().join("runs").exists());
}
