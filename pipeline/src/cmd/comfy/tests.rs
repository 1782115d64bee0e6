//! The render → sheets chain on a small generated sequence, and the sheet-JSON reader.
use super::jobs::{read_sheet, read_sheets};
use super::*;
use crate::cmd::render::{self, Engine, RenderArgs};
use crate::cmd::sheets::{self, SheetsArgs};
use motion::dataset::SequenceId;
use serde_json::{json, Value};
use std::path::Path;

fn data_dir(dir: &Path, frames: usize) -> PathBuf {
    let id = SequenceId::new(5, "walking", 1);
    let opts = retime::synth::SynthOptions {
        min_frames: 400,
        max_frames: 400,
        ..Default::default()
    };
    let mut motion = retime::synth::generate_sequence(&id, &opts).motion;
    motion.frames.truncate(frames);
    let data = dir.join("data");
    motion::format::write_motion(&id.path_in(&data), &motion).unwrap();
    data
}

fn render_args(data: &Path, out: &Path, frames: &str) -> RenderArgs {
    RenderArgs {
        input: None,
        data: Some(data.to_path_buf()),
        sequence: vec!["S5/walking_1".into()],
        out: out.to_path_buf(),
        engine: Engine::Builtin,
        size: 48,
        frames: Some(frames.into()),
        keep_root: false,
        threads: 2,
        artist: Default::default(),
    }
}

fn sheets_args(render: &Path, out: &Path) -> SheetsArgs {
    SheetsArgs {
        render: render.to_path_buf(),
        out: out.to_path_buf(),
        k: 4,
        selection: Default::default(),
        template: None,
        seeds: vec![7, 8],
        preset: sheets::Preset::Sd15,
        cell: Some(48),
        checkpoint: Some("ckpt.safetensors".into()),
        controlnet: Some("depth.pth".into()),
        strength: None,
        steps: Some(20),
        cfg: None,
        positive: "person walking forward, side view, consistent lighting".into(),
        negative: "bad".into(),
    }
}

#[test]
fn render_sheets_read_back() {
    let tmp = tempfile::tempdir().unwrap();
    let data = data_dir(tmp.path(), 60);
    let rdir = tmp.path().join("render");
    render::run(&render_args(&data, &rdir, "0..9")).unwrap();
    let frame = rdir.join("S5/walking_1/gt/frame_0003.png");
    assert!(frame.is_file());
    // A rerun renders only what is missing.
    std::fs::remove_file(&frame).unwrap();
    let before = std::fs::metadata(rdir.join("S5/walking_1/gt/frame_0000.png"))
        .unwrap()
        .modified()
        .unwrap();
    render::run(&render_args(&data, &rdir, "0..9")).unwrap();
    assert!(frame.is_file());
    let after = std::fs::metadata(rdir.join("S5/walking_1/gt/frame_0000.png"))
        .unwrap()
        .modified()
        .unwrap();
    assert_eq!(before, after, "an existing frame was rendered again");

    let sdir = tmp.path().join("sheets");
    sheets::run(&sheets_args(&rdir, &sdir)).unwrap();
    // 9 frames, K = 4: two complete windows.
    let info: Value = serde_json::from_str(
        &std::fs::read_to_string(sdir.join("S5/walking_1/sheet_0001.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(info["frames"], json!([4, 5, 6, 7]));
    assert_eq!(info["rows"], json!(["gt"]));
    assert!(!sdir.join("S5/walking_1/sheet_0002.json").exists());
    let img =
        export::render::DepthImage::read_png(&sdir.join("S5/walking_1/sheet_0000.png")).unwrap();
    assert_eq!((img.width, img.height), (192, 64));

    // Every sheet JSON reads back with its names inside the folder.
    let (_, jobs) = read_sheets(&sdir).unwrap();
    assert_eq!(jobs.len(), 2);
    assert_eq!(jobs[0].upload_name, "S5_walking_1_sheet_0000.png");
    assert_eq!(jobs[1].seeds, [7, 8]);

    // A frame the render manifest lists but is gone: a clear error, no output.
    std::fs::remove_file(rdir.join("S5/walking_1/gt/frame_0005.png")).unwrap();
    let sdir2 = tmp.path().join("sheets2");
    let e = sheets::run(&sheets_args(&rdir, &sdir2)).unwrap_err();
    let msg = format!("{e:#}");
    assert!(
        msg.contains("frame_0005.png") && msg.contains("missing"),
        "{msg}"
    );
    assert!(!sdir2.exists(), "partial sheets output left behind");
}

#[test]
fn bad_render_input_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let data = data_dir(tmp.path(), 0);
    let e = render::run(&render_args(&data, &tmp.path().join("r"), "0..4")).unwrap_err();
    let msg = format!("{e:#}");
    assert!(
        msg.contains("walking_1.txt") && msg.contains("empty"),
        "{msg}"
    );
    let data = data_dir(tmp.path(), 20);
    let e = render::run(&render_args(&data, &tmp.path().join("r"), "0..40")).unwrap_err();
    assert!(format!("{e:#}").contains("only 10 frames"), "{e:#}");
    let e = sheets::run(&sheets_args(
        &tmp.path().join("nothing"),
        &tmp.path().join("s"),
    ))
    .unwrap_err();
    assert!(format!("{e:#}").contains("manifest.json"), "{e:#}");
}

/// A small deterministic generator for the mutation test.
struct XorShift(u64);
impl XorShift {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

fn listing(dir: &Path) -> Vec<(PathBuf, u64)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let len = std::fs::metadata(&p).unwrap().len();
                out.push((p, len));
            }
        }
    }
    out.sort();
    out
}

/// The sheet-JSON reader on 10,000 seeded mutations of a real sheet JSON
/// (flipped, inserted and deleted bytes, truncation, huge and non-finite
/// numbers, names leading out of the folder): it never panics, never writes,
/// and every refusal names the file it read.
#[test]
fn mutated_sheet_json_never_panics_nor_writes() {
    let tmp = tempfile::tempdir().unwrap();
    let data = data_dir(tmp.path(), 60);
    let rdir = tmp.path().join("render");
    render::run(&render_args(&data, &rdir, "0..4")).unwrap();
    let sdir = tmp.path().join("sheets");
    sheets::run(&sheets_args(&rdir, &sdir)).unwrap();
    let info_path = sdir.join("S5/walking_1/sheet_0000.json");
    let original = std::fs::read(&info_path).unwrap();
    read_sheet(&sdir, &info_path).unwrap();
    std::fs::write(tmp.path().join("outside.png"), b"secret").unwrap();
    let text = String::from_utf8(original.clone()).unwrap();
    let swaps: &[(&str, &str)] = &[
        ("\"sheet_0000.png\"", "\"../../../outside.png\""),
        ("\"sheet_0000.png\"", "\"/etc/passwd\""),
        ("\"sheet_0000.png\"", "\"..\""),
        (
            "\"sheet_0000.workflow.json\"",
            "\"../walking_1/sheet_0000.workflow.json\"",
        ),
        ("\"S5_walking_1_sheet_0000.png\"", "\"../x.png\""),
        ("\"S5_walking_1_sheet_0000.png\"", "\"\""),
        ("7,", "1e400,"),
        ("7,", "-1,"),
        ("7,", "18446744073709551616,"),
        ("7,", "NaN,"),
        ("\"index\": 0", "\"index\": 1e308"),
    ];
    let before = listing(tmp.path());
    let mut rng = XorShift(0x5eed_c0ff_ee15_0012);
    let (mut accepted, mut refused) = (0, 0);
    for case in 0..10_000 {
        let mut bytes = original.clone();
        let edits = 1 + rng.below(4);
        for _ in 0..edits {
            match rng.below(6) {
                0 if !bytes.is_empty() => {
                    let i = rng.below(bytes.len());
                    bytes[i] ^= 1 << rng.below(8);
                }
                1 => {
                    let i = rng.below(bytes.len() + 1);
                    bytes.insert(i, rng.next() as u8);
                }
                2 if !bytes.is_empty() => {
                    let i = rng.below(bytes.len());
                    bytes.remove(i);
                }
                3 => {
                    let n = rng.below(bytes.len() + 1);
                    bytes.truncate(n);
                }
                _ => {
                    let (from, to) = swaps[rng.below(swaps.len())];
                    bytes = text.replacen(from, to, 1).into_bytes();
                }
            }
        }
        std::fs::write(&info_path, &bytes).unwrap();
        let r = std::panic::catch_unwind(|| read_sheet(&sdir, &info_path));
        let r = r.unwrap_or_else(|_| {
            panic!(
                "case {case} panicked on {:?}",
                String::from_utf8_lossy(&bytes)
            )
        });
        match r {
            Ok(job) => {
                accepted += 1;
                // Whatever was accepted stays inside the folder.
                assert!(job
                    .png
                    .canonicalize()
                    .unwrap()
                    .starts_with(sdir.canonicalize().unwrap()));
                assert!(!job.upload_name.contains(['/', '\\']) && job.upload_name != "..");
            }
            Err(e) => {
                refused += 1;
                let msg = format!("{e:#}");
                assert!(msg.contains("sheet_0000"), "case {case}: {msg}");
            }
        }
    }
    std::fs::write(&info_path, &original).unwrap();
    assert_eq!(
        listing(tmp.path()),
        before,
        "the reader wrote or removed files"
    );
    assert!(
        refused > 1000 && accepted > 10,
        "accepted {accepted}, refused {refused}"
    );
    for (from, to) in &swaps[..6] {
        std::fs::write(&info_path, text.replacen(from, to, 1)).unwrap();
        let e = read_sheet(&sdir, &info_path).unwrap_err();
        assert!(format!("{e:#}").contains("sheet_0000.json"), "{e:#}");
    }
    // A link inside the folder that leads out of it is refused too.
    #[cfg(unix)]
    {
        let link = sdir.join("S5/walking_1/link.png");
        std::os::unix::fs::symlink(tmp.path().join("outside.png"), &link).unwrap();
        std::fs::write(
            &info_path,
            text.replacen("\"sheet_0000.png\"", "\"link.png\"", 1),
        )
        .unwrap();
        let e = format!("{:#}", read_sheet(&sdir, &info_path).unwrap_err());
        assert!(e.contains("outside the sheets folder"), "{e}");
    }
}
