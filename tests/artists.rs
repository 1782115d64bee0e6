//! From any BVH an artist brings to sheets: `neft render --bvh` on three rigs'
//! files (framing, the gait cycle, the sheets' frames), the prediction/ground-truth
//! overlay, and bad input through the command line.

#[path = "../export/tests/rigs/mod.rs"]
mod rigs;

use serde_json::Value;
use std::path::Path;
use std::process::Command;

fn neft() -> Command {
    Command::new(env!("CARGO_BIN_EXE_neft"))
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{cmd:?} failed:\n{err}");
    err
}

/// Exit status and stderr of a command that must fail cleanly (1 or 2, no panic).
fn run_err(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    let code = out.status.code();
    assert!(
        matches!(code, Some(1) | Some(2)),
        "{cmd:?}: expected exit 1 or 2, got {code:?}:\n{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    err
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn bvh_of_three_rigs_to_cycle_sheets() {
    let dir = tempfile::tempdir().unwrap();
    let walks = [
        ("mixamo_walk", rigs::mixamo(3.2)),
        ("cmu_walk", rigs::cmu(3.2)),
        ("mb_walk", rigs::motionbuilder(3.2)),
    ];
    let mut cmd = neft();
    cmd.args([
        "render", "--engine", "builtin", "--size", "64", "--frames", "cycle",
    ]);
    cmd.arg("--bvh");
    for (name, w) in &walks {
        let p = dir.path().join(format!("{name}.bvh"));
        std::fs::write(&p, &w.text).unwrap();
        cmd.arg(p);
    }
    let out = dir.path().join("render");
    cmd.arg("--out").arg(&out);
    let log = run_ok(&mut cmd);
    assert!(log.contains("units cm (from its height)"), "{log}");
    let m = json(&out.join("manifest.json"));
    for (name, w) in &walks {
        let seq = m["sequences"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["name"] == *name)
            .unwrap_or_else(|| panic!("no sequence {name}"));
        let period = seq["cycle"]["period"].as_f64().unwrap();
        assert!(
            (period - w.period_frames).abs() <= 0.03 * w.period_frames + 1.0,
            "{name}: period {period}, true {}",
            w.period_frames
        );
        let frames: Vec<usize> = seq["kinds"]["gt"]["frame_list"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f.as_u64().unwrap() as usize)
            .collect();
        // Two whole cycles fit: 4 frames each, evenly spaced a quarter cycle apart.
        assert_eq!(frames.len(), 8, "{name}: {frames:?}");
        for w4 in frames.chunks(4) {
            assert!(((w4[3] - w4[0]) as f64) < period, "{name}: {w4:?}");
            for p in w4.windows(2) {
                let d = (p[1] - p[0]) as f64;
                assert!((d - period / 4.0).abs() <= 1.0, "{name}: {w4:?}");
            }
        }
        // Framing: the body inside every cell, filling 70–95 % of its height over the clip.
        let (mut y0, mut y1) = (u32::MAX, 0);
        for f in &frames {
            let img = image::open(out.join(name).join("gt").join(format!("frame_{f:04}.png")))
                .unwrap()
                .into_luma16();
            for (x, y, p) in img.enumerate_pixels() {
                if p.0[0] > 0 {
                    assert!(
                        x > 0 && y > 0 && x < 63 && y < 63,
                        "{name} frame {f}: touches the border"
                    );
                    y0 = y0.min(y);
                    y1 = y1.max(y);
                }
            }
        }
        let fill = (y1 - y0 + 1) as f64 / 64.0;
        assert!((0.70..=0.95).contains(&fill), "{name}: fills {fill}");
    }
    // Sheets: each sheet's frames span one cycle.
    let sheets = dir.path().join("sheets");
    run_ok(
        neft()
            .args(["sheets", "--render"])
            .arg(&out)
            .arg("--out")
            .arg(&sheets),
    );
    let sm = json(&sheets.join("manifest.json"));
    assert!(sm["selection"]
        .as_array()
        .unwrap()
        .iter()
        .all(|s| s["frames"] == "cycle"));
    let s0 = json(&sheets.join("mixamo_walk/sheet_0000.json"));
    let f: Vec<u64> = s0["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_eq!(f.len(), 4);
    assert!(((f[3] - f[0]) as f64) < walks[0].1.period_frames);
    assert!(sheets.join("mixamo_walk/sheet_0001.png").is_file());
}

#[test]
fn views_and_units_flags() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("walk.bvh");
    std::fs::write(&p, rigs::mixamo_in(1.2, 1.0 / 25.4, 24.0).text).unwrap();
    for view in ["front", "back", "three-quarter", "azimuth=200"] {
        let out = dir.path().join(format!("r_{view}"));
        run_ok(
            neft()
                .args([
                    "render", "--engine", "builtin", "--size", "32", "--frames", "0..2", "--view",
                    view, "--bvh",
                ])
                .arg(&p)
                .arg("--out")
                .arg(&out),
        );
        let m = json(&out.join("manifest.json"));
        assert_eq!(m["sequences"][0]["rig"]["units"], "in", "{view}");
        assert_eq!(m["sequences"][0]["view"], view);
    }
    // --units overrides the detection.
    let out = dir.path().join("r_cm");
    run_ok(
        neft()
            .args([
                "render", "--engine", "builtin", "--size", "32", "--frames", "every=10", "--units",
                "cm", "--bvh",
            ])
            .arg(&p)
            .arg("--out")
            .arg(&out),
    );
    let m = json(&out.join("manifest.json"));
    assert_eq!(m["sequences"][0]["rig"]["units"], "cm");
    assert_eq!(
        m["sequences"][0]["kinds"]["gt"]["frame_list"],
        serde_json::json!([0, 10, 20, 30])
    );
}

#[test]
fn bad_artist_input_is_a_clear_error_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let w = rigs::mixamo(1.0).text;
    let write = |name: &str, text: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let head = &w[..w.find("Frames:").unwrap()];
    let cases: Vec<(Vec<String>, &str)> = vec![
        (
            vec![
                "--bvh".into(),
                write(
                    "empty.bvh",
                    &format!("{head}Frames: 0\nFrame Time: 0.0333\n"),
                )
                .display()
                .to_string(),
            ],
            "no frames",
        ),
        (
            vec![
                "--bvh".into(),
                write(
                    "huge.bvh",
                    &w.replacen("Frames: 33", "Frames: 18446744073709551615", 1),
                )
                .display()
                .to_string(),
            ],
            "Frames: 18446744073709551615 is more than",
        ),
        (
            vec![
                "--bvh".into(),
                write(
                    "nan.bvh",
                    &w.replacen(
                        "Frame Time: 0.03333333\n0.000000",
                        "Frame Time: 0.03333333\nnan",
                        1,
                    ),
                )
                .display()
                .to_string(),
            ],
            "not finite",
        ),
        (
            vec![
                "--bvh".into(),
                write("ok.bvh", &w).display().to_string(),
                "--units".into(),
                "furlong".into(),
            ],
            "--units \"furlong\"",
        ),
        (
            vec![
                "--bvh".into(),
                dir.path().join("ok.bvh").display().to_string(),
                "--view".into(),
                "top".into(),
            ],
            "--view \"top\"",
        ),
        (
            vec![
                "--bvh".into(),
                dir.path().join("ok.bvh").display().to_string(),
                "--frames".into(),
                "every=0".into(),
            ],
            "every=N",
        ),
        (
            {
                std::fs::create_dir_all(dir.path().join("a")).unwrap();
                vec![
                    "--bvh".into(),
                    write("a/ok.bvh", &w).display().to_string(),
                    dir.path().join("ok.bvh").display().to_string(),
                ]
            },
            "both would be sequence \"ok\"",
        ),
    ];
    for (k, (args, want)) in cases.iter().enumerate() {
        let out = dir.path().join(format!("out{k}"));
        let mut cmd = neft();
        cmd.args(["render", "--engine", "builtin", "--size", "32"])
            .args(args)
            .arg("--out")
            .arg(&out);
        let err = run_err(&mut cmd);
        assert!(err.contains(want), "case {k}: want {want:?} in:\n{err}");
        assert!(!out.exists(), "case {k}: {} was created", out.display());
    }
    // A figure that stands still has no gait cycle: `--frames cycle` says so, and
    // sheets fall back to consecutive frames, saying so too.
    let lines: Vec<&str> = w.lines().collect();
    let ft = lines
        .iter()
        .position(|l| l.starts_with("Frame Time"))
        .unwrap();
    let still: Vec<&str> = lines[..=ft]
        .iter()
        .copied()
        .chain(std::iter::repeat_n(lines[ft + 1], lines.len() - ft - 1))
        .collect();
    let still_path = write("still.bvh", &(still.join("\n") + "\n"));
    // No cycle: `--frames cycle` renders evenly spaced frames, says so, exits 0,
    // and sheets compose those frames.
    let out = dir.path().join("still_cycle");
    let err = run_ok(
        neft()
            .args([
                "render", "--engine", "builtin", "--size", "32", "--frames", "cycle", "--bvh",
            ])
            .arg(&still_path)
            .arg("--out")
            .arg(&out),
    );
    assert!(
        err.contains("no gait cycle found in sequence still")
            && err.contains("rendering 4 evenly spaced frames instead"),
        "{err}"
    );
    let m = json(&out.join("manifest.json"));
    let listed = m["sequences"][0]["kinds"]["gt"]["frame_list"]
        .as_array()
        .unwrap()
        .len();
    assert_eq!(listed, 4);
    let sheets = dir.path().join("still_cycle_sheets");
    let log = run_ok(
        neft()
            .args(["sheets", "--render"])
            .arg(&out)
            .arg("--out")
            .arg(&sheets),
    );
    assert!(
        log.contains(
            "no 4 consecutive rendered frames; 1 sheet(s) of the 4 rendered frames in order"
        ),
        "{log}"
    );
    assert_eq!(
        json(&sheets.join("manifest.json"))["selection"][0]["frames"],
        "rendered"
    );
    let out = dir.path().join("still_all");
    run_ok(
        neft()
            .args([
                "render", "--engine", "builtin", "--size", "32", "--frames", "0..8", "--bvh",
            ])
            .arg(&still_path)
            .arg("--out")
            .arg(&out),
    );
    let sheets = dir.path().join("still_sheets");
    let log = run_ok(
        neft()
            .args(["sheets", "--render"])
            .arg(&out)
            .arg("--out")
            .arg(&sheets),
    );
    assert!(
        log.contains("records no gait cycle; sheets of consecutive frames instead"),
        "{log}"
    );
    assert_eq!(
        json(&sheets.join("manifest.json"))["selection"][0]["frames"],
        "consecutive"
    );

    // A file of the user's named like a frame is never replaced, reused or
    // removed: a rerun with more frames, or with a changed scene, stops before
    // anything changes and names it; once it is moved away the rerun completes.
    let out = dir.path().join("own_frame");
    let render = |frames: &str, size: &str| {
        let mut c = neft();
        c.args([
            "render", "--engine", "builtin", "--size", size, "--frames", frames, "--bvh",
        ])
        .arg(&still_path)
        .arg("--out")
        .arg(&out);
        c
    };
    run_ok(&mut render("0..4", "32"));
    let frames_dir = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.is_dir())
        .unwrap()
        .join("gt");
    assert!(frames_dir.join("frame_0003.png").is_file());
    let mine = frames_dir.join("frame_0006.png");
    std::fs::copy(frames_dir.join("frame_0003.png"), &mine).unwrap();
    let before = std::fs::read(&mine).unwrap();
    let listing = |d: &Path| {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    let files_before = listing(&frames_dir);
    let err = run_err(&mut render("0..8", "32"));
    assert!(
        err.contains("frame_0006.png: is named like a rendered frame but was not written by neft render; nothing was changed"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(&mine).unwrap(),
        before,
        "the user's file is kept"
    );
    assert_eq!(listing(&frames_dir), files_before);
    // A changed scene removes the frames it wrote, not the user's file.
    run_ok(&mut render("0..2", "48"));
    assert_eq!(
        std::fs::read(&mine).unwrap(),
        before,
        "the user's file is kept"
    );
    assert!(!frames_dir.join("frame_0003.png").exists());
    std::fs::rename(&mine, dir.path().join("moved.png")).unwrap();
    run_ok(&mut render("0..8", "32"));
    assert!(frames_dir.join("frame_0006.png").is_file());
    // Now ours: a changed scene removes it with the others.
    run_ok(&mut render("0..2", "48"));
    assert!(!frames_dir.join("frame_0006.png").exists());
    assert!(frames_dir.join("frame_0001.png").is_file());

    // Fewer rendered frames than a sheet shows: the error says what is missing.
    let out = dir.path().join("still_three");
    run_ok(
        neft()
            .args([
                "render", "--engine", "builtin", "--size", "32", "--frames", "0..3", "--bvh",
            ])
            .arg(&still_path)
            .arg("--out")
            .arg(&out),
    );
    let err = run_err(
        neft()
            .args(["sheets", "--render"])
            .arg(&out)
            .arg("--out")
            .arg(dir.path().join("still_three_sheets")),
    );
    assert!(
        err.contains("3 rendered frame(s) in common, fewer than the 4 a sheet shows (--k 4): render at least 4 frames"),
        "{err}"
    );

    // An image size beyond the bound, before anything is written.
    let out = dir.path().join("huge_size");
    let err = run_err(
        neft()
            .args(["render", "--engine", "builtin", "--size", "65536", "--bvh"])
            .arg(dir.path().join("ok.bvh"))
            .arg("--out")
            .arg(&out),
    );
    assert!(err.contains("65536 is not in 16..=4096"), "{err}");
    assert!(!out.exists());

    // check-bvh reads the same header bounds.
    let huge = dir.path().join("huge.bvh");
    let err = run_err(
        neft()
            .arg("check-bvh")
            .arg(&huge)
            .arg("--against")
            .arg(&huge),
    );
    assert!(err.contains("huge.bvh:") && err.contains("Frames"), "{err}");
}

/// A BVH of the Human3.6M hierarchy through --bvh keeps the Human3.6M body.
#[test]
fn a_human36m_bvh_keeps_its_body() {
    use export::sequence::{export_ground_truth, Format};
    let dir = tempfile::tempdir().unwrap();
    let id: motion::dataset::SequenceId = "S5/walking_1".parse().unwrap();
    let opts = retime::synth::SynthOptions {
        min_frames: 400,
        max_frames: 400,
        ..Default::default()
    };
    let motion = retime::synth::generate_sequence(&id, &opts).motion;
    let (_, files) =
        export_ground_truth(&motion, 2, true, &dir.path().join("h36m"), &[Format::Bvh]).unwrap();
    let out = dir.path().join("render");
    let log = run_ok(
        neft()
            .args([
                "render", "--engine", "builtin", "--size", "48", "--frames", "cycle", "--bvh",
            ])
            .arg(&files[0])
            .arg("--out")
            .arg(&out),
    );
    assert!(
        log.contains("units mm") && log.contains("Human3.6M body"),
        "{log}"
    );
    let m = json(&out.join("manifest.json"));
    assert_eq!(m["sequences"][0]["rig"]["h36m_body"], true);
    let name = m["sequences"][0]["name"].as_str().unwrap().to_string();
    let scene = json(&out.join(&name).join("scene.json"));
    let body = export::body::BodySpec::h36m_default();
    assert_eq!(scene["scene"]["body"], serde_json::to_value(&body).unwrap());
    let f = m["sequences"][0]["kinds"]["gt"]["frame_list"][0]
        .as_u64()
        .unwrap();
    let img = image::open(out.join(&name).join(format!("gt/frame_{f:04}.png")))
        .unwrap()
        .into_luma16();
    assert!(img.pixels().filter(|p| p.0[0] > 0).count() > 200);
}

#[test]
fn overlay_of_prediction_over_ground_truth() {
    use export::sequence::{export_ground_truth, Format};
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("export/S5/walking_1");
    std::fs::create_dir_all(&input).unwrap();
    let id: motion::dataset::SequenceId = "S5/walking_1".parse().unwrap();
    let opts = retime::synth::SynthOptions {
        min_frames: 400,
        max_frames: 400,
        ..Default::default()
    };
    let motion = retime::synth::generate_sequence(&id, &opts).motion;
    export_ground_truth(&motion, 2, false, &input.join("gt"), &[Format::Bvh]).unwrap();
    // A "prediction": the same walk a few frames late.
    let mut late = motion.clone();
    late.frames.rotate_right(6);
    export_ground_truth(&late, 2, false, &input.join("pred"), &[Format::Bvh]).unwrap();
    let out = dir.path().join("render");
    run_ok(
        neft()
            .args([
                "render", "--engine", "builtin", "--size", "48", "--frames", "cycle", "--input",
            ])
            .arg(dir.path().join("export"))
            .arg("--out")
            .arg(&out),
    );
    let sheets = dir.path().join("sheets");
    run_ok(
        neft()
            .args(["sheets", "--render"])
            .arg(&out)
            .arg("--out")
            .arg(&sheets),
    );
    let s = sheets.join("S5/walking_1");
    let info = json(&s.join("sheet_0000.json"));
    assert_eq!(info["overlay"], "sheet_0000.overlay.png");
    for f in ["sheet_0000.overlay.png", "overlay_strip.png"] {
        let img = image::open(s.join(f)).unwrap().into_rgb8();
        let red = img
            .pixels()
            .filter(|p| p.0 == export::sheets::PREDICTION_RED)
            .count();
        let green = img
            .pixels()
            .filter(|p| p.0 == export::sheets::GROUND_TRUTH_GREEN)
            .count();
        assert!(
            red > 50 && green > 50,
            "{f}: {red} red, {green} green pixels"
        );
    }
    let overlay = image::open(s.join("sheet_0000.overlay.png")).unwrap();
    assert_eq!(overlay.width(), 4 * 48);
}

/// `neft render --bvh … --engine blender`: Blender's importer places the rig as we
/// do (the script checks it) and renders the cycle frames. Skipped without bpy
/// unless CI=true.
#[test]
fn blender_renders_a_bvh_through_the_cli() {
    if !export::blender::available() {
        let ci = std::env::var("CI")
            .map(|v| v == "true" || v == "1")
            .unwrap_or(false);
        assert!(!ci, "CI=true but Blender's bpy is not available");
        eprintln!("skipping: bpy not available");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("mb_walk.bvh");
    std::fs::write(&p, rigs::motionbuilder(2.2).text).unwrap();
    let out = dir.path().join("render");
    run_ok(
        neft()
            .args([
                "render",
                "--engine",
                "blender",
                "--size",
                "48",
                "--frames",
                "cycle=2",
                "--threads",
                "2",
                "--bvh",
            ])
            .arg(&p)
            .arg("--out")
            .arg(&out),
    );
    let m = json(&out.join("manifest.json"));
    assert_eq!(m["engine"], "blender");
    let frames = m["sequences"][0]["kinds"]["gt"]["frame_list"]
        .as_array()
        .unwrap()
        .clone();
    assert!(frames.len() >= 2);
    // The built-in renderer on the same frames: the same silhouettes.
    let out2 = dir.path().join("render_builtin");
    run_ok(
        neft()
            .args([
                "render", "--engine", "builtin", "--size", "48", "--frames", "cycle=2", "--bvh",
            ])
            .arg(&p)
            .arg("--out")
            .arg(&out2),
    );
    for f in frames {
        let name = format!("mb_walk/gt/frame_{:04}.png", f.as_u64().unwrap());
        let a = export::render::DepthImage::read_png(&out.join(&name)).unwrap();
        let b = export::render::DepthImage::read_png(&out2.join(&name)).unwrap();
        let iou = export::render::silhouette_iou(&a, &b);
        assert!(iou >= 0.95, "{name}: IoU {iou}");
    }
}

/// A clip with more joint positions than a render takes (here 1000 joints ×
/// 10,001 frames from a 120 kB file) is refused after reading, before the render
/// multiplies it in memory; nothing is written.
#[test]
fn a_clip_beyond_the_render_bound_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let mut t = String::from(
        "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n",
    );
    for i in 1..1000 {
        t.push_str(&format!(
            "JOINT j{i}\n{{\n  OFFSET 0 1 0\n  CHANNELS 0\n}}\n"
        ));
    }
    t.push_str("}\n");
    t.push_str("MOTION\nFrames: 10001\nFrame Time: 0.0333333\n");
    t.push_str(&"0 90 0 0 0 0\n".repeat(10001));
    let bvh = tmp.path().join("long.bvh");
    std::fs::write(&bvh, t).unwrap();
    let out = tmp.path().join("R");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_neft"))
        .args(["render", "--engine", "builtin", "--size", "32", "--bvh"])
        .arg(&bvh)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains("10001 frames × 1000 joints is more than the 10000000 joint positions"),
        "{e}"
    );
    assert!(!out.exists());
}

/// A valid straight chain of 200 joints (End Site outside the joint count) is a
/// figure like any other: rendered, no "non-finite joint positions", no
/// marker-only folder left.
#[test]
fn a_straight_chain_of_200_joints_renders() {
    let dir = tempfile::tempdir().unwrap();
    let n = 200;
    let mut t = String::from("HIERARCHY\nROOT j0\n{\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n");
    for i in 1..n {
        t += &format!(
            "JOINT j{i}\n{{\n  OFFSET 0 1 0\n  CHANNELS 3 Zrotation Xrotation Yrotation\n"
        );
    }
    t += "End Site\n{\n  OFFSET 0 1 0\n}\n";
    t += &"}\n".repeat(n);
    t += "MOTION\nFrames: 6\nFrame Time: 0.0333333\n";
    for f in 0..6 {
        let mut row = vec![0.0f64; 6 + 3 * (n - 1)];
        row[2] = f as f64;
        t += &(row
            .iter()
            .map(|v| v.to_string())
            .collect::<Vec<_>>()
            .join(" ")
            + "\n");
    }
    let bvh = dir.path().join("chain.bvh");
    std::fs::write(&bvh, t).unwrap();
    let out = dir.path().join("render");
    let log = run_ok(
        neft()
            .args(["render", "--engine", "builtin", "--size", "32", "--bvh"])
            .arg(&bvh)
            .arg("--out")
            .arg(&out),
    );
    assert!(log.contains("201 joints, 6 frames"), "{log}");
    let frames = out.join("chain/gt");
    let pngs = std::fs::read_dir(&frames)
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .ends_with(".png")
        })
        .count();
    assert_eq!(pngs, 6, "every frame");
}
