//! Hostile inputs through the `neft` binary, one test per class: outputs never
//! replace what the user owns, names from outside stay inside their folder,
//! numbers are bounded before use, non-finite values never reach an output, two
//! files of one sequence are an error, the configuration is checked whole before
//! any stage, one writer per run folder, and OS errors name their path. Each case
//! asserts the exit code, the message, and that nothing outside `--out` changed
//! and no partial output remains.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;

fn neft() -> Command {
    Command::new(env!("CARGO_BIN_EXE_neft"))
}

fn synth() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("synth-hostile");
        let o = neft()
            .args(["synth", "--out", dir.to_str().unwrap(), "--seed", "9"])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        dir
    })
}

/// Every file and folder under `root` (hidden ones too) with its contents.
fn snapshot(root: &Path) -> BTreeMap<PathBuf, Option<Vec<u8>>> {
    fn walk(d: &Path, root: &Path, out: &mut BTreeMap<PathBuf, Option<Vec<u8>>>) {
        for e in std::fs::read_dir(d).unwrap().flatten() {
            let p = e.path();
            let rel = p.strip_prefix(root).unwrap().to_path_buf();
            let t = std::fs::symlink_metadata(&p).unwrap().file_type();
            if t.is_dir() {
                out.insert(rel, None);
                walk(&p, root, out);
            } else if t.is_symlink() {
                // The link itself, never what it leads to (a device, say).
                let to = std::fs::read_link(&p).unwrap();
                out.insert(rel, Some(to.to_string_lossy().as_bytes().to_vec()));
            } else if t.is_file() {
                out.insert(rel, Some(std::fs::read(&p).unwrap_or_default()));
            } else {
                // A pipe or a device: its name only (reading could block).
                out.insert(rel, Some(b"<special>".to_vec()));
            }
        }
    }
    let mut m = BTreeMap::new();
    walk(root, root, &mut m);
    m
}

/// A sandbox: `data/` (S5/walking_1 and S5/walking_2 of the synthetic set with
/// their CSV rows in `anchors.csv`), and a user's `home/` with notes.
struct Sandbox {
    dir: tempfile::TempDir,
}

impl Sandbox {
    fn new() -> Sandbox {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::create_dir_all(d.join("data/S5")).unwrap();
        for s in ["walking_1", "walking_2"] {
            std::fs::copy(
                synth().join(format!("S5/{s}.txt")),
                d.join(format!("data/S5/{s}.txt")),
            )
            .unwrap();
        }
        std::fs::write(d.join("data/NOTES.md"), "the user's notes\n").unwrap();
        let csv = std::fs::read_to_string(synth().join("anchors.csv")).unwrap();
        let mut lines = csv.lines();
        let mut out = vec![lines.next().unwrap().to_string()];
        out.extend(
            lines
                .filter(|l| l.starts_with("walking1_s5.txt,") || l.starts_with("walking2_s5.txt,"))
                .map(str::to_string),
        );
        std::fs::write(d.join("anchors.csv"), out.join("\n") + "\n").unwrap();
        std::fs::create_dir_all(d.join("home/docs")).unwrap();
        std::fs::write(d.join("home/docs/thesis.tex"), "chapter 1\n").unwrap();
        Sandbox { dir }
    }
    fn p(&self, rel: &str) -> PathBuf {
        self.dir.path().join(rel)
    }
    fn s(&self, rel: &str) -> String {
        self.p(rel).display().to_string()
    }
    /// Run `neft args` (in the sandbox) and expect exit `code` with every `wants`
    /// in stderr and the sandbox exactly as before.
    fn refused(&self, args: &[&str], code: i32, wants: &[&str]) -> Output {
        self.refused_with(args, None, code, wants)
    }
    fn refused_with(
        &self,
        args: &[&str],
        stdin: Option<&str>,
        code: i32,
        wants: &[&str],
    ) -> Output {
        let before = snapshot(self.dir.path());
        let mut c = neft();
        c.args(args).current_dir(self.dir.path());
        c.stdin(if stdin.is_some() {
            Stdio::piped()
        } else {
            Stdio::null()
        });
        c.stdout(Stdio::piped()).stderr(Stdio::piped());
        let mut child = c.spawn().unwrap();
        if let Some(text) = stdin {
            use std::io::Write;
            let _ = child.stdin.take().unwrap().write_all(text.as_bytes());
        }
        let o = child.wait_with_output().unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(code), "{args:?}: {e}");
        assert!(!e.contains("panicked"), "{args:?}: {e}");
        for w in wants {
            assert!(e.contains(w), "{args:?}: error {e:?} lacks {w:?}");
        }
        let after = snapshot(self.dir.path());
        assert_eq!(
            before.keys().collect::<Vec<_>>(),
            after.keys().collect::<Vec<_>>(),
            "{args:?} changed the files"
        );
        assert!(before == after, "{args:?} changed a file's contents");
        o
    }
    /// [`Sandbox::refused`] with extra environment variables.
    fn refused_with_env(&self, args: &[&str], env: &[(&str, &str)], code: i32, wants: &[&str]) {
        let before = snapshot(self.dir.path());
        let o = neft()
            .args(args)
            .envs(env.iter().copied())
            .current_dir(self.dir.path())
            .stdin(Stdio::null())
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(code), "{args:?}: {e}");
        for w in wants {
            assert!(e.contains(w), "{args:?}: error {e:?} lacks {w:?}");
        }
        assert!(
            before == snapshot(self.dir.path()),
            "{args:?} changed the files"
        );
    }
    fn ok(&self, args: &[&str]) -> Output {
        let o = neft()
            .args(args)
            .current_dir(self.dir.path())
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        o
    }
}

fn retime<'a>(sb: &'a Sandbox, data: &'a str, out: &'a str) -> Vec<String> {
    vec![
        "retime".into(),
        "--data".into(),
        sb.s(data),
        "--anchors".into(),
        sb.s("anchors.csv"),
        "--out".into(),
        out.into(),
    ]
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

/// Training flags of a very small model over a few samples (seconds per epoch).
const TINY_TRAINING: &[&str] = &[
    "--skip",
    "400",
    "--val-skip",
    "400",
    "--hidden",
    "8",
    "--stages",
    "1",
    "--conv-channels",
    "8",
    "--batch",
    "16",
    "--quiet",
];

/// A tiny trained checkpoint (one epoch of a very small model).
fn checkpoint() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("ckpt-hostile");
        let _ = std::fs::remove_dir_all(&dir);
        let o = neft()
            .args([
                "train",
                "--data",
                synth().to_str().unwrap(),
                "--out",
                dir.to_str().unwrap(),
            ])
            .args(["--epochs", "1"])
            .args(TINY_TRAINING)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        dir
    })
}

#[test]
fn outputs_never_replace_what_the_user_owns() {
    let sb = Sandbox::new();
    let data = sb.s("data");
    // --out equal to, inside, or containing an input.
    sb.refused(
        &strs(&retime(&sb, "data", &data)),
        1,
        &["the output folder is the input"],
    );
    sb.refused(
        &strs(&retime(&sb, "data", &sb.s("data/S5/out"))),
        1,
        &["is inside the input"],
    );
    sb.refused(
        &strs(&retime(&sb, "data", &sb.s(""))),
        1,
        &["contains the input"],
    );
    // An existing folder that no stage wrote, or that another stage wrote.
    sb.refused(
        &strs(&retime(&sb, "data", &sb.s("home"))),
        1,
        &[
            "home already exists and is not a previous output of `neft retime`",
            "nothing was changed",
        ],
    );
    sb.refused(
        &[
            "export",
            "--data",
            &data,
            "--sequence",
            "S5/walking_1",
            "--out",
            &sb.s("home"),
        ],
        1,
        &["home already exists and is not a previous output of `neft export`"],
    );
    sb.refused(
        &["synth", "--out", "."],
        1,
        &["is not a previous output of `neft synth`"],
    );
    sb.refused(
        &[
            "train",
            "--data",
            &data,
            "--out",
            &sb.s("home"),
            "--epochs",
            "1",
        ],
        1,
        &["home already exists and is not a previous output of `neft train`"],
    );
    sb.refused(
        &[
            "render",
            "--data",
            &data,
            "--sequence",
            "S5/walking_1",
            "--out",
            &sb.s("home"),
            "--engine",
            "builtin",
        ],
        1,
        &["not a previous output of `neft render`"],
    );
    sb.refused(
        &[
            "all",
            "--set",
            &format!("run.runs={}", sb.s("")),
            "--name",
            "home",
        ],
        1,
        &["not a previous output of `neft all`"],
    );
    // A previous output of the same stage is replaced; of another stage, refused.
    sb.ok(&strs(&retime(&sb, "data", &sb.s("retimed"))));
    sb.ok(&strs(&retime(&sb, "data", &sb.s("retimed"))));
    assert!(sb.p("retimed/S5/walking_1.txt").is_file());
    sb.refused(
        &["synth", "--out", &sb.s("retimed")],
        1,
        &["it is an output of `neft retime`"],
    );
    // An empty folder the user made is fine.
    std::fs::create_dir_all(sb.p("empty")).unwrap();
    sb.ok(&strs(&retime(&sb, "data", &sb.s("empty"))));
}

#[test]
fn reruns_keep_what_the_user_added_to_an_output() {
    let sb = Sandbox::new();
    let notes = |dir: &str| {
        std::fs::write(sb.p(&format!("{dir}/NOTES.md")), "mine\n").unwrap();
        std::fs::create_dir_all(sb.p(&format!("{dir}/work"))).unwrap();
        std::fs::write(sb.p(&format!("{dir}/work/a.txt")), "a\n").unwrap();
    };
    let kept = |dir: &str| {
        assert_eq!(
            std::fs::read_to_string(sb.p(&format!("{dir}/NOTES.md"))).unwrap(),
            "mine\n",
            "{dir}"
        );
        assert!(sb.p(&format!("{dir}/work/a.txt")).is_file(), "{dir}");
    };
    sb.ok(&strs(&retime(&sb, "data", &sb.s("retimed"))));
    notes("retimed");
    std::fs::write(sb.p("retimed/S5/mine.txt"), "x").unwrap();
    sb.ok(&strs(&retime(&sb, "data", &sb.s("retimed"))));
    kept("retimed");
    assert!(sb.p("retimed/S5/mine.txt").is_file());
    assert!(sb.p("retimed/S5/walking_1.txt").is_file());
    // A training run saves its checkpoint folder every epoch.
    let train = |extra: &[&str]| {
        let mut a = vec![
            "train".to_string(),
            "--data".into(),
            synth().display().to_string(),
            "--out".into(),
            sb.s("ck"),
        ];
        a.extend(["--epochs", "2"].map(String::from));
        a.extend(TINY_TRAINING.iter().map(|x| x.to_string()));
        a.extend(extra.iter().map(|x| x.to_string()));
        sb.ok(&strs(&a));
    };
    train(&["--stop-after", "1"]);
    notes("ck");
    train(&["--resume"]);
    kept("ck");
    train(&[]);
    kept("ck");
    let ev = sb.s("ev");
    let eval = [
        "eval",
        "--checkpoint",
        &sb.s("ck"),
        "--data",
        synth().to_str().unwrap(),
        "--out",
        &ev,
    ];
    sb.ok(&eval);
    notes("ev");
    sb.ok(&eval);
    kept("ev");
    // A plot replaces only a plot of its own.
    let plot = |to: &str| ["eval", "--compare", "ev", "--plot", to].map(String::from);
    sb.refused(
        &strs(&plot("home/docs/thesis.tex")),
        1,
        &[
            "home/docs/thesis.tex: exists and is not a plot written by neft",
            "nothing was changed",
        ],
    );
    sb.refused(&strs(&plot("home")), 1, &["home: is a folder"]);
    // Flags that would be ignored are errors.
    let eval_with = |flag: &str, value: &str| {
        let args = [
            "eval",
            "--checkpoint",
            "ck",
            "--data",
            "data",
            "--out",
            "e2",
            flag,
            value,
        ];
        args.map(String::from)
    };
    sb.refused(
        &strs(&eval_with("--plot", "p.png")),
        1,
        &["--plot draws a comparison"],
    );
    sb.refused(
        &["eval", "--compare", "ev", "--checkpoint", "ck"],
        2,
        &["cannot be used with"],
    );
    sb.refused(
        &strs(&eval_with("--dense-step", "3")),
        1,
        &["--dense-step applies to --protocol dense only"],
    );
    sb.refused(&strs(&plot("nowhere/p.png")), 1, &["writing nowhere/p.png"]);
    sb.ok(&strs(&plot("p.png")));
    sb.ok(&strs(&plot("p.png")));
    assert!(image::open(sb.p("p.png")).unwrap().width() >= 800);
    // A render writes its frames in place: a rerun keeps the user's files there,
    // renders again a frame that is not whole, and on a new scene removes only
    // what it rendered.
    let render = |size: &str, frames: &str| {
        [
            "render",
            "--data",
            "data",
            "--sequence",
            "S5/walking_1",
            "--out",
            "r",
            "--engine",
            "builtin",
            "--size",
            size,
            "--frames",
            frames,
        ]
        .map(String::from)
    };
    sb.ok(&strs(&render("16", "0..3")));
    let gt = "r/S5/walking_1/gt";
    notes(gt);
    std::fs::write(sb.p(&format!("{gt}/frame_0001.png")), "").unwrap();
    let png = std::fs::read(sb.p(&format!("{gt}/frame_0002.png"))).unwrap();
    std::fs::write(sb.p(&format!("{gt}/frame_0002.png")), &png[..png.len() / 2]).unwrap();
    let o = sb.ok(&strs(&render("16", "0..3")));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("rendered 2 frames"), "{e}");
    for f in 0..3 {
        let img = image::open(sb.p(&format!("{gt}/frame_{f:04}.png"))).unwrap();
        assert_eq!(img.width(), 16);
    }
    kept(gt);
    sb.ok(&strs(&render("20", "0..2")));
    kept(gt);
    assert!(!sb.p(&format!("{gt}/frame_0002.png")).exists());
    assert_eq!(
        image::open(sb.p(&format!("{gt}/frame_0001.png")))
            .unwrap()
            .width(),
        20
    );
}

#[test]
fn names_from_outside_stay_inside_their_folder() {
    let sb = Sandbox::new();
    // A path that is not UTF-8 cannot go into a manifest: refused before any work.
    #[cfg(unix)]
    {
        use std::os::unix::ffi::OsStrExt;
        let bad = std::ffi::OsStr::from_bytes(b"walk\xff.bvh");
        let before = snapshot(sb.dir.path());
        let o = neft()
            .arg("render")
            .arg("--bvh")
            .arg(bad)
            .args(["--out", "r", "--engine", "builtin"])
            .current_dir(sb.dir.path())
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{e}");
        assert!(
            e.contains("argument 3 (walk\u{fffd}.bvh) is not UTF-8 text"),
            "{e}"
        );
        assert!(before == snapshot(sb.dir.path()));
    }
    std::fs::create_dir_all(sb.p("victim")).unwrap();
    std::fs::copy(sb.p("data/S5/walking_1.txt"), sb.p("victim/evil_1.txt")).unwrap();
    let data = sb.s("data");
    sb.refused(
        &[
            "export",
            "--data",
            &data,
            "--sequence",
            "S5/../../victim/evil_1",
            "--out",
            &sb.s("out"),
        ],
        2,
        &["is not a sequence name", "one name expected"],
    );
    sb.refused(
        &[
            "render",
            "--data",
            &data,
            "--sequence",
            "S5/../../victim/evil_1",
            "--out",
            &sb.s("out"),
            "--engine",
            "builtin",
        ],
        1,
        &["is not a sequence name"],
    );
    for name in ["..", ".", "a/b", "/tmp/x"] {
        sb.refused(
            &[
                "all",
                "--set",
                &format!("run.runs={}", sb.s("runs")),
                "--name",
                name,
            ],
            1,
            &["--name"],
        );
    }
    sb.refused(
        &[
            "all",
            "--set",
            "run.name=..",
            "--set",
            &format!("run.runs={}", sb.s("runs")),
        ],
        1,
        &["[run] name \"..\""],
    );
    // A CSV row naming a path.
    let csv = std::fs::read_to_string(sb.p("anchors.csv")).unwrap();
    std::fs::write(
        sb.p("evil.csv"),
        csv.replace("walking2_s5.txt", "../../evil2_s5.txt"),
    )
    .unwrap();
    sb.refused(
        &[
            "retime",
            "--data",
            &data,
            "--anchors",
            &sb.s("evil.csv"),
            "--out",
            &sb.s("out"),
        ],
        1,
        &["evil.csv:3: Dataset", "is not a sequence name"],
    );
    // A render manifest naming a folder outside the render folder.
    std::fs::create_dir_all(sb.p("render")).unwrap();
    std::fs::write(
        sb.p("render/manifest.json"),
        r#"{"stage":"render","sequences":[{"name":"../../victim","kinds":{"gt":{"frames":[0,4]}}}]}"#,
    )
    .unwrap();
    sb.refused(
        &[
            "sheets",
            "--render",
            &sb.s("render"),
            "--out",
            &sb.s("sheets"),
        ],
        1,
        &["sequences[0].name", "`.` and `..` are not names"],
    );
}

#[test]
fn numbers_are_bounded_before_use() {
    let sb = Sandbox::new();
    let data = sb.s("data");
    let csv = std::fs::read_to_string(sb.p("anchors.csv")).unwrap();
    let set_period = |p: &str| {
        let lines: Vec<String> = csv
            .lines()
            .map(|l| {
                let mut f: Vec<&str> = l.split(',').collect();
                if l.starts_with("walking1_s5") {
                    f[1] = p;
                }
                f.join(",")
            })
            .collect();
        lines.join("\n") + "\n"
    };
    for (p, want) in [
        ("1e17", "is beyond 10000 frames"),
        ("1e20", "is beyond"),
        ("inf", "positive"),
        ("3", "but its anchors are a median"),
        ("500", "more than a factor 2"),
    ] {
        std::fs::write(sb.p("big.csv"), set_period(p)).unwrap();
        sb.refused(
            &[
                "retime",
                "--data",
                &data,
                "--anchors",
                &sb.s("big.csv"),
                "--out",
                &sb.s("out"),
            ],
            1,
            &["big.csv:2: Period", want],
        );
    }
    std::fs::write(
        sb.p("big.csv"),
        csv.replacen(",mp4,mp4,0,", ",mp4,mp4,0,99999999999,", 1),
    )
    .unwrap();
    sb.refused(
        &[
            "retime",
            "--data",
            &data,
            "--anchors",
            &sb.s("big.csv"),
            "--out",
            &sb.s("out"),
        ],
        1,
        &["big.csv:2: column 6", "is beyond"],
    );
    let out = sb.s("out");
    for size in ["65536", "100000", "0", "4294967295"] {
        sb.refused(
            &[
                "render",
                "--data",
                &data,
                "--sequence",
                "S5/walking_1",
                "--out",
                &out,
                "--size",
                size,
            ],
            2,
            &["--size", "16..=4096"],
        );
    }
    let train = |flag: &str, v: &str| {
        vec![
            "train".to_string(),
            "--data".into(),
            data.clone(),
            "--out".into(),
            out.clone(),
            format!("--{flag}={v}"),
        ]
    };
    for (flag, v) in [
        ("hidden", "0"),
        ("stages", "0"),
        ("conv-channels", "0"),
        ("batch", "0"),
        ("epochs", "0"),
        ("workers", "0"),
        ("hidden", "99999999"),
        ("lr", "-1"),
        ("lr", "NaN"),
        ("lr", "inf"),
        ("lr", "0"),
        ("windows", "1000"),
    ] {
        sb.refused(
            &strs(&train(flag, v)),
            2,
            &[&format!("--{flag}"), "out of range"],
        );
    }
    let ck = checkpoint().display().to_string();
    for p in ["1e30", "-1", "NaN", "0"] {
        sb.refused(
            &["predict", "--checkpoint", &ck, &format!("--period={p}")],
            2,
            &["--period", "out of range"],
        );
    }
    sb.refused(
        &["predict", "--checkpoint", &ck, "--threads", "0"],
        2,
        &["--threads"],
    );
    sb.refused(
        &["fk", &sb.s("data/S5/walking_1.txt"), "--every", "0"],
        2,
        &["--every"],
    );
    // Periods read from a retimed folder's manifest, edited by hand.
    sb.ok(&strs(&retime(&sb, "data", &sb.s("retimed"))));
    // An anchor CSV beside a retimed folder would be ignored: refused instead.
    sb.refused(
        &[
            "train",
            "--data",
            "retimed",
            "--anchors",
            "anchors.csv",
            "--out",
            "t",
        ],
        1,
        &[
            "--anchors anchors.csv: retimed is a retimed folder",
            "drop --anchors",
        ],
    );
    let manifest = std::fs::read_to_string(sb.p("retimed/manifest.json")).unwrap();
    let mut doc: serde_json::Value = serde_json::from_str(&manifest).unwrap();
    // `neft export` of S5/walking_1 from `data` with the tiny checkpoint.
    let export_from = |data: &str, out: &str| {
        [
            "export",
            "--data",
            data,
            "--sequence",
            "S5/walking_1",
            "--checkpoint",
            &ck,
            "--out",
            out,
        ]
        .map(String::from)
    };
    let export = export_from("retimed", "x");
    let export = strs(&export);
    let write = |doc: &serde_json::Value| {
        std::fs::write(
            sb.p("retimed/manifest.json"),
            serde_json::to_string_pretty(doc).unwrap(),
        )
        .unwrap()
    };
    for bad in [0.0, -50.0, 0.25, 1e300] {
        doc["sequences"][1]["period"] = serde_json::json!(bad);
        write(&doc);
        sb.refused(
            &export,
            1,
            &[
                "retimed/manifest.json:",
                "sequences[1].period (S5/walking_2)",
                "is not a period",
            ],
        );
    }
    doc["sequences"][1] = doc["sequences"][0].clone();
    write(&doc);
    sb.refused(
        &export,
        1,
        &["sequences[1].id", "S5/walking_1 is listed twice"],
    );
    // A retimed folder that lost a file, or whose file was cut after retiming, is
    // damaged: refused by the stages that read it, naming the manifest's entry.
    std::fs::write(sb.p("retimed/manifest.json"), &manifest).unwrap();
    let eval = [
        "eval",
        "--checkpoint",
        &ck,
        "--data",
        "retimed",
        "--out",
        "ev",
    ];
    std::fs::rename(sb.p("retimed/S5/walking_2.txt"), sb.p("walking_2.kept")).unwrap();
    sb.refused(
        &eval,
        1,
        &[
            "retimed/manifest.json:",
            "sequences[1].id",
            "S5/walking_2 is listed but its file",
            "is missing",
        ],
    );
    std::fs::rename(sb.p("walking_2.kept"), sb.p("retimed/S5/walking_2.txt")).unwrap();
    let mut doc: serde_json::Value = serde_json::from_str(&manifest).unwrap();
    let written = doc["sequences"][0]["frames_out"].as_u64().unwrap();
    doc["sequences"][0]["frames_out"] = serde_json::json!(written + 1);
    write(&doc);
    let cut = [
        "retimed/manifest.json:",
        "sequences[0].frames_out (S5/walking_1)",
        &format!("{} frames written, but", written + 1),
        &format!("has {written}; retime again"),
    ];
    sb.refused(&eval, 1, &cut);
    sb.refused(&export, 1, &cut);
    std::fs::write(sb.p("retimed/manifest.json"), &manifest).unwrap();
    // A synthetic folder's manifest is not a retimed folder's: its anchor CSV gives
    // the period, as for `neft eval`.
    let o = sb.ok(&strs(&export_from(
        synth().to_str().unwrap(),
        "synth-export",
    )));
    assert!(String::from_utf8_lossy(&o.stderr).contains("prediction:"));
    // Its manifest, edited, is checked before a render trusts it.
    let text = std::fs::read_to_string(sb.p("synth-export/manifest.json")).unwrap();
    let mut doc: serde_json::Value = serde_json::from_str(&text).unwrap();
    for (field, bad, want) in [
        (
            "copied_frames",
            serde_json::json!(1_000_000_000_000u64),
            "prediction.copied_frames 1000000000000 is more than",
        ),
        ("copied_frames", serde_json::json!(-1), "not valid JSON"),
        (
            "period_25hz",
            serde_json::json!(1e300),
            "prediction.period_25hz",
        ),
    ] {
        let kept = doc["prediction"][field].clone();
        doc["prediction"][field] = bad;
        std::fs::write(sb.p("synth-export/manifest.json"), doc.to_string()).unwrap();
        sb.refused(
            &[
                "render",
                "--input",
                "synth-export",
                "--out",
                "r-edit",
                "--engine",
                "builtin",
                "--size",
                "16",
                "--frames",
                "0..2",
            ],
            1,
            &["synth-export/manifest.json", want],
        );
        doc["prediction"][field] = kept;
    }
    std::fs::write(sb.p("synth-export/manifest.json"), text).unwrap();
    // An anchor CSV row for a sequence the folder lacks names the CSV's line.
    std::fs::create_dir_all(sb.p("one/S5")).unwrap();
    std::fs::copy(sb.p("data/S5/walking_1.txt"), sb.p("one/S5/walking_1.txt")).unwrap();
    let o = sb.refused(
        &[
            "anchors",
            "compare",
            "--data",
            "one",
            "--anchors",
            "anchors.csv",
        ],
        1,
        &["anchors.csv:3: Dataset: walking2_s5.txt names S5/walking_2, which is not in one"],
    );
    assert!(o.stdout.is_empty(), "printed before failing");
    // A sequence shorter than one history has no prediction to export.
    let text = std::fs::read_to_string(sb.p("data/S5/walking_1.txt")).unwrap();
    std::fs::create_dir_all(sb.p("short/S5")).unwrap();
    let head: Vec<&str> = text.lines().take(100).collect();
    std::fs::write(sb.p("short/S5/walking_1.txt"), head.join("\n") + "\n").unwrap();
    sb.refused(
        &strs(&export_from("short", "x")),
        1,
        &[
            "walking_1.txt: 50 frames at 25 Hz",
            "needs 50 frames of history",
        ],
    );
}

#[test]
fn non_finite_values_never_reach_an_output() {
    let sb = Sandbox::new();
    let text = std::fs::read_to_string(sb.p("data/S5/walking_1.txt")).unwrap();
    let poison = |v: &str| {
        let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
        let mut f: Vec<String> = lines[4].split(',').map(str::to_string).collect();
        f[10] = v.to_string();
        lines[4] = f.join(",");
        lines.join("\n") + "\n"
    };
    std::fs::write(sb.p("data/S5/walking_1.txt"), poison("2e154")).unwrap();
    let f = sb.s("data/S5/walking_1.txt");
    sb.refused(
        &strs(&retime(&sb, "data", &sb.s("out"))),
        1,
        &["walking_1.txt:5: column 11", "\"2e154\" is beyond"],
    );
    sb.refused(
        &["anchors", "detect", &f],
        1,
        &["walking_1.txt:5: column 11"],
    );
    std::fs::write(sb.p("data/S5/walking_1.txt"), poison("1e300")).unwrap();
    let o = sb.refused(&["fk", &f], 1, &["walking_1.txt:5: column 11", "is beyond"]);
    assert!(o.stdout.is_empty(), "fk printed before failing");
    // `neft predict`: NaN, inf and huge values on stdin.
    let ck = checkpoint().display().to_string();
    let line: Vec<String> = (0..96)
        .map(|c| format!("{}", (c as f64).sin() * 100.0))
        .collect();
    for bad in ["NaN", "inf", "1e300"] {
        let mut l = line.clone();
        l[3] = bad.into();
        let input = format!("{}\n{}\n", line.join(","), l.join(","));
        let o = sb.refused_with(
            &["predict", "--checkpoint", &ck],
            Some(&input),
            1,
            &["stdin:2: field 4"],
        );
        assert!(o.stdout.is_empty());
    }
    // Too few frames for one prediction, an endless line, a huge field.
    for (input, want) in [
        (String::new(), "stdin ended after 0 frame(s)"),
        (
            format!("{}\n", line.join(",")),
            "stdin ended after 1 frame(s)",
        ),
        ("0".repeat(200_000), "stdin:1: longer than 65536 bytes"),
        (
            format!("{}\n", "x".repeat(5000)),
            "`xxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxx… (cut)`",
        ),
    ] {
        let o = sb.refused_with(&["predict", "--checkpoint", &ck], Some(&input), 1, &[want]);
        assert!(o.stderr.len() < 1000, "the error echoes too much");
    }
    // Weights that are not finite: every stage that loads them refuses them.
    let nan_ck = sb.p("nan-ck");
    std::fs::create_dir_all(&nan_ck).unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(checkpoint().join(f), nan_ck.join(f)).unwrap();
    }
    let mut bytes = std::fs::read(nan_ck.join("model.safetensors")).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let (name, info) = header
        .as_object()
        .unwrap()
        .iter()
        .find(|(k, v)| *k != "__metadata__" && v["dtype"] == "F32")
        .unwrap();
    let at = 8 + n + info["data_offsets"][0].as_u64().unwrap() as usize;
    bytes[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(nan_ck.join("model.safetensors"), bytes).unwrap();
    let nan_ck = nan_ck.display().to_string();
    let want = format!("tensor `{name}`: value 0 is NaN");
    sb.refused(
        &[
            "eval",
            "--checkpoint",
            &nan_ck,
            "--data",
            synth().to_str().unwrap(),
            "--out",
            "ev",
        ],
        1,
        &["model.safetensors", &want],
    );
    sb.refused_with(
        &["predict", "--checkpoint", &nan_ck],
        Some(&format!("{}\n", line.join(","))),
        1,
        &[&want],
    );
}

#[test]
fn two_files_of_one_sequence_are_an_error() {
    let sb = Sandbox::new();
    std::fs::copy(
        sb.p("data/S5/walking_1.txt"),
        sb.p("data/S5/walking_01.txt"),
    )
    .unwrap();
    for args in [
        retime(&sb, "data", &sb.s("out")),
        vec![
            "train".into(),
            "--data".into(),
            sb.s("data"),
            "--out".into(),
            sb.s("out"),
        ],
    ] {
        sb.refused(
            &strs(&args),
            1,
            &[
                "walking_1.txt",
                "walking_01.txt",
                "are both sequence S5/walking_1",
            ],
        );
    }
}

#[test]
fn configuration_is_checked_whole_before_any_stage() {
    let sb = Sandbox::new();
    let runs = format!("run.runs={}", sb.s("runs"));
    for (toml, want) in [
        (
            "[retime]\nstrict = \"yes\"\n",
            "[retime] strict: expected true or false, found \"yes\"",
        ),
        (
            "[retime]\nstrict = 1\n",
            "[retime] strict: expected true or false",
        ),
        ("[sheets]\nk = \"many\"\n", "[sheets] k = \"many\""),
        ("[train]\nhidden = 0\n", "[train] hidden = \"0\""),
        ("[train]\nlr = -1.0\n", "[train] lr"),
        ("[render]\nsize = 65536\n", "[render] size"),
        ("[export]\nformat = \"bvh,obj\"\n", "[export] format"),
        ("[run]\nname = \"../x\"\n", "[run] name"),
    ] {
        std::fs::write(sb.p("bad.toml"), toml).unwrap();
        sb.refused(
            &["all", "--config", &sb.s("bad.toml"), "--set", &runs],
            1,
            &["bad.toml", want],
        );
        sb.refused(
            &["config", "show", "--config", &sb.s("bad.toml")],
            1,
            &[want],
        );
    }
    // A later stage's required flag missing: reported before the first stage runs.
    std::fs::write(sb.p("bad.toml"), "[train]\nepochs = 1\n").unwrap();
    sb.refused(
        &["all", "--config", &sb.s("bad.toml"), "--set", &runs],
        1,
        &["[export]", "--sequence", "bad.toml"],
    );
    sb.refused(
        &["all", "--config", &sb.s("missing.toml"), "--set", &runs],
        1,
        &["missing.toml", "cannot read"],
    );
    sb.refused(
        &["config", "show", "--config", &sb.s("missing.toml")],
        1,
        &["missing.toml"],
    );
    sb.refused(
        &["all", "--set", &runs, "--set", "sheets.k=x"],
        1,
        &["sheets.k=x"],
    );
    // Values a later stage checks itself, checked before the first stage runs.
    for (set, want) in [
        ("render.frames=4..0", "[render] --frames \"4..0\" is empty"),
        ("render.frames=every=0", "[render] --frames \"every=0\""),
        (
            "render.view=azimuth=9999",
            "[render] --view \"azimuth=9999\"",
        ),
        (
            "render.bvh=missing.bvh",
            "[render] --bvh missing.bvh: no such file",
        ),
        ("sheets.cell=5", "[sheets] --cell 5"),
        ("sheets.strength=NaN", "[sheets] --strength NaN"),
        ("sheets.steps=0", "[sheets] --steps 0"),
        (
            "sheets.template=missing.json",
            "[sheets] missing.json: cannot read",
        ),
        ("sheets.seeds=1,1", "[sheets] --seeds: 1 is given twice"),
        ("export.rate=30", "[export] --rate 30"),
    ] {
        sb.refused(
            &["all", "--set", &runs, "--set", set],
            1,
            &[want, &format!("with --set {runs} --set {set}")],
        );
    }
    // Only the default neft.toml may be absent (the sandbox has none).
    sb.ok(&["config", "show"]);
}

#[test]
fn one_writer_per_run_folder() {
    let sb = Sandbox::new();
    let runs = format!("run.runs={}", sb.s("runs"));
    let args = ["all", "--set", &runs, "--name", "r", "--until", "synth"];
    sb.ok(&args);
    let lock = sb.p("runs/r/.state/lock");
    assert!(!lock.exists(), "the lock outlived the run");
    // A live holder (an operating-system lock on the file, as another `neft all`
    // holds it): refused with its pid.
    std::fs::write(&lock, format!("{}\n", std::process::id())).unwrap();
    let held = std::fs::OpenOptions::new().write(true).open(&lock).unwrap();
    held.try_lock().unwrap();
    sb.refused(
        &args,
        1,
        &[
            &format!("pid {}", std::process::id()),
            "in use by another `neft all`",
        ],
    );
    drop(held);
    // A file naming a live process that holds no lock (a pid since reused by
    // another program) blocks nobody.
    let mut holder = Command::new("sleep").arg("60").spawn().unwrap();
    std::fs::write(&lock, format!("{}\n", holder.id())).unwrap();
    // The holder killed: its stale lock is taken over, and the stage record it had
    // half written is removed.
    sb.ok(&args);
    assert!(!lock.exists());
    // A killed run: the stage record it had half written is removed.
    let half = sb.p(&format!("runs/r/.state/.synth.json.tmp-{}", holder.id()));
    std::fs::write(&half, "{").unwrap();
    holder.kill().unwrap();
    holder.wait().unwrap();
    let o = sb.ok(&args);
    assert!(String::from_utf8_lossy(&o.stderr).contains("unchanged, skipped"));
    assert!(!lock.exists());
    assert!(
        !half.exists(),
        "a killed run's half-written record was left"
    );
}

#[test]
fn os_errors_name_their_path() {
    let sb = Sandbox::new();
    std::fs::write(sb.p("blocker"), "a file where a folder is needed").unwrap();
    let inside_file = sb.s("blocker/out");
    for args in [
        retime(&sb, "data", &inside_file),
        vec!["synth".into(), "--out".into(), inside_file.clone()],
        vec![
            "render".into(),
            "--data".into(),
            sb.s("data"),
            "--sequence".into(),
            "S5/walking_1".into(),
            "--out".into(),
            inside_file.clone(),
            "--engine".into(),
            "builtin".into(),
        ],
        vec![
            "export".into(),
            "--data".into(),
            sb.s("data"),
            "--sequence".into(),
            "S5/walking_1".into(),
            "--out".into(),
            inside_file.clone(),
        ],
    ] {
        sb.refused(&strs(&args), 1, &["blocker"]);
    }
    // A data file that is a device or a pipe: an error, not a hang or all memory.
    #[cfg(unix)]
    {
        let walking_1 = sb.p("data/S5/walking_1.txt");
        let kept = std::fs::read(&walking_1).unwrap();
        std::fs::remove_file(&walking_1).unwrap();
        std::os::unix::fs::symlink("/dev/zero", &walking_1).unwrap();
        sb.refused(
            &strs(&retime(&sb, "data", &sb.s("out"))),
            1,
            &["walking_1.txt", "not a regular file"],
        );
        sb.refused(
            &["fk", &sb.s("data/S5/walking_1.txt")],
            1,
            &["not a regular file"],
        );
        std::fs::remove_file(&walking_1).unwrap();
        let made = Command::new("mkfifo").arg(&walking_1).status().unwrap();
        assert!(made.success());
        sb.refused(
            &strs(&retime(&sb, "data", &sb.s("out"))),
            1,
            &["walking_1.txt", "not a regular file"],
        );
        std::fs::remove_file(&walking_1).unwrap();
        std::fs::write(&walking_1, kept).unwrap();
    }
    // A folder no one may write into, even root.
    sb.refused(&["synth", "--out", "/proc/neft-out"], 1, &["/proc"]);
    // `--out .` names the folder it resolved to.
    sb.refused(&strs(&retime(&sb, "data", ".")), 1, &[". ("]);
}

/// One writer per output folder, for every stage: while another process holds a
/// stage's output (its `.NAME.neft-lock` beside it), a second writer is refused
/// at once, naming the holder, and nothing changes.
#[test]
fn one_writer_per_output_folder() {
    let sb = Sandbox::new();
    let hold = |name: &str| {
        let lock = sb.p(&format!(".{name}.neft-lock"));
        std::fs::write(&lock, format!("{}\n", std::process::id())).unwrap();
        let f = std::fs::OpenOptions::new().write(true).open(&lock).unwrap();
        f.try_lock().unwrap();
        f
    };
    let pid = format!("pid {}", std::process::id());
    let busy = "another neft is writing this output folder";
    let _r = hold("R");
    sb.refused(
        &[
            "render",
            "--data",
            &sb.s("data"),
            "--sequence",
            "S5/walking_1",
            "--out",
            "R",
            "--engine",
            "builtin",
            "--size",
            "32",
            "--frames",
            "0..2",
        ],
        1,
        &["R", busy, &pid],
    );
    let _s = hold("S");
    sb.refused(&["synth", "--out", "S"], 1, &["S", busy, &pid]);
    let _t = hold("T");
    let mut train = vec![
        "train",
        "--data",
        synth().to_str().unwrap(),
        "--out",
        "T",
        "--epochs",
        "1",
    ];
    train.extend(TINY_TRAINING);
    sb.refused(&train, 1, &["T", busy, &pid]);
    // Released: the stage runs and leaves no lock file behind.
    drop(_s);
    std::fs::remove_file(sb.p(".S.neft-lock")).unwrap();
    sb.ok(&["synth", "--out", "S"]);
    assert!(!sb.p(".S.neft-lock").exists());
    assert!(sb.p("S/manifest.json").is_file());
}

/// Settings, the environment and special files: `--set` is read as TOML (spaces
/// around names), environment variables are bounded, a pipe or a device as a
/// configuration or anchor file is refused without blocking or filling memory,
/// and a missing temporary folder is named, never created.
#[test]
fn settings_environment_and_special_files() {
    let sb = Sandbox::new();
    let o = sb.ok(&[
        "config",
        "show",
        "--set",
        "run.data = /x/y",
        "--set",
        "train .epochs=3",
    ]);
    let shown = String::from_utf8_lossy(&o.stdout);
    assert!(shown.contains("data = \"/x/y\""), "{shown}");
    let train = shown
        .split("[train]")
        .nth(1)
        .unwrap()
        .split("\n[")
        .next()
        .unwrap();
    assert!(train.contains("epochs = \"3\""), "{train}");
    sb.refused(
        &["config", "show", "--set", "run.colour=red"],
        1,
        &["[run] colour"],
    );
    sb.refused(
        &["config", "show", "--set", "trian.epochs=3"],
        1,
        &["[trian]", "unknown stage"],
    );
    // RAYON_NUM_THREADS beyond the bound: named, before any work.
    let o = neft()
        .args(["synth", "--out", &sb.s("rayon")])
        .env("RAYON_NUM_THREADS", "100000")
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains("RAYON_NUM_THREADS=100000: must be a whole number"),
        "{e}"
    );
    assert!(!sb.p("rayon").exists());
    // A pipe with no writer and /dev/zero as --config and --anchors.
    let fifo = sb.p("fifo");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    for special in [fifo.display().to_string(), "/dev/zero".to_string()] {
        sb.refused(
            &["config", "show", "--config", &special],
            1,
            &[&special, "not a regular file"],
        );
        sb.refused(
            &[
                "retime",
                "--data",
                &sb.s("data"),
                "--anchors",
                &special,
                "--out",
                "rt",
            ],
            1,
            &[&special, "not a regular file"],
        );
        sb.refused(
            &["all", "--config", &special],
            1,
            &[&special, "not a regular file"],
        );
    }
    // TMPDIR naming a folder that does not exist, or a file.
    for (tmp, why) in [
        (sb.s("missing/tmp"), "No such file"),
        (sb.s("data/NOTES.md"), "not a folder"),
    ] {
        sb.refused_with_env(
            &[
                "render",
                "--data",
                &sb.s("data"),
                "--sequence",
                "S5/walking_1",
                "--out",
                "R2",
                "--engine",
                "builtin",
                "--size",
                "32",
                "--frames",
                "0..2",
            ],
            &[("TMPDIR", &tmp)],
            1,
            &[&format!("TMPDIR={tmp}"), why],
        );
    }
    assert!(!sb.p("missing").exists(), "TMPDIR was created");
}

/// A checkpoint is checked against its configuration before its weights are
/// read: an unknown configuration field, a tensor stored in another type (same
/// bytes), and a file larger than the configuration's weights are refused.
#[test]
fn checkpoints_are_checked_before_loading() {
    let sb = Sandbox::new();
    let copy = |name: &str| {
        let d = sb.p(name);
        std::fs::create_dir_all(&d).unwrap();
        for f in ["config.json", "model.safetensors"] {
            std::fs::copy(checkpoint().join(f), d.join(f)).unwrap();
        }
        d
    };
    let eval = |ck: &Path| -> Vec<String> {
        [
            "eval",
            "--checkpoint",
            ck.to_str().unwrap(),
            "--data",
            synth().to_str().unwrap(),
            "--out",
            "ev",
        ]
        .map(String::from)
        .to_vec()
    };
    let extra = copy("extra-field");
    let text = std::fs::read_to_string(extra.join("config.json")).unwrap();
    std::fs::write(
        extra.join("config.json"),
        text.replacen('{', "{\"windowz\": 3,", 1),
    )
    .unwrap();
    sb.refused(
        &strs(&eval(&extra)),
        1,
        &["config.json", "unknown field `windowz`"],
    );

    let retyped = copy("retyped");
    let mut bytes = std::fs::read(retyped.join("model.safetensors")).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = String::from_utf8(bytes[8..8 + n].to_vec()).unwrap();
    let at = header.find("\"F32\"").unwrap();
    bytes[8 + at + 1] = b'I';
    std::fs::write(retyped.join("model.safetensors"), &bytes).unwrap();
    sb.refused(
        &strs(&eval(&retyped)),
        1,
        &["model.safetensors", "is stored as I32"],
    );

    // Outside the sandbox, whose snapshot would read the gigabyte.
    let elsewhere = tempfile::tempdir().unwrap();
    let grown = elsewhere.path().join("grown");
    std::fs::create_dir_all(&grown).unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(checkpoint().join(f), grown.join(f)).unwrap();
    }
    let f = std::fs::OpenOptions::new()
        .append(true)
        .open(grown.join("model.safetensors"))
        .unwrap();
    // A gigabyte more (sparse: nothing is written).
    f.set_len(f.metadata().unwrap().len() + (1 << 30)).unwrap();
    drop(f);
    sb.refused(
        &strs(&eval(&grown)),
        1,
        &["model.safetensors", "bytes of weights the config needs"],
    );
}
