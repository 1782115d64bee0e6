//! glTF binary export: the Khronos validator reports no errors, and the file's own
//! node hierarchy and animation reproduce our joint positions.

use export::check::compare;
use export::gltf::{read_glb_positions, to_glb};
use export::sequence::{export_ground_truth, export_prediction, Format};
use export::skeletal::{from_motion, SkeletalMotion};
use motion::fk::{positions, FkOptions};
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn ci() -> bool {
    std::env::var("CI")
        .map(|v| v == "true" || v == "1")
        .unwrap_or(false)
}

/// A motion that needs no data: every joint swinging.
fn synthetic(frames: usize) -> motion::Motion {
    motion::Motion {
        frames: (0..frames)
            .map(|t| {
                let mut f = [0.0; 99];
                f[2] = 8.0;
                f[4] = 0.01;
                for (c, v) in f.iter_mut().enumerate().skip(6) {
                    *v = ((c * 5 + t) as f64 * 0.21).sin() * 0.7;
                }
                f
            })
            .collect(),
    }
}

fn sample_motion() -> motion::Motion {
    match testkit::h36m_dir() {
        Some(dir) => {
            let mut m = motion::format::read_motion(&dir.join("S5/walking_1.txt")).unwrap();
            m.frames.truncate(500);
            m
        }
        None => synthetic(120),
    }
}

/// Run the Khronos validator on `files`; `None` when it is not installed (outside CI).
fn validate(files: &[PathBuf]) -> Option<String> {
    let root = repo_root();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/gltf_validate.js");
    let node = std::env::var("NEFT_NODE").unwrap_or_else(|_| "node".into());
    let installed = root.join("node_modules/gltf-validator").is_dir();
    let out = if installed {
        Command::new(&node)
            .arg(&script)
            .args(files)
            .env("NODE_PATH", root.join("node_modules"))
            .output()
            .ok()
    } else {
        None
    };
    let Some(out) = out.filter(|o| o.status.code() != Some(3)) else {
        let why = format!(
            "the glTF validator is not available (node {node:?}, {}): run `npm install` at the repository root",
            root.join("node_modules/gltf-validator").display()
        );
        if ci() {
            panic!("CI=true but {why}");
        }
        eprintln!("skipping: {why}");
        return None;
    };
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "glTF validator found errors:\n{text}");
    Some(text)
}

#[test]
fn gltf_files_pass_the_khronos_validator() {
    let m = sample_motion();
    let dir = tempfile::tempdir().unwrap();
    let (_, mut files) =
        export_ground_truth(&m, 2, true, &dir.path().join("gt"), &[Format::Glb]).unwrap();
    let poses = positions(
        &m,
        FkOptions {
            every: 2,
            keep_root: false,
        },
    );
    let (_, pred) =
        export_prediction(&poses, 0.04, &dir.path().join("pred"), &[Format::Glb]).unwrap();
    files.extend(pred);
    // A single frame is a valid animation too.
    let one = dir.path().join("one.glb");
    let mut single = from_motion(&m, 2, false);
    single.frames.truncate(1);
    std::fs::write(&one, to_glb(&single)).unwrap();
    files.push(one);
    if let Some(report) = validate(&files) {
        eprintln!("{report}");
        assert_eq!(
            report.matches(": 0 errors").count(),
            files.len(),
            "{report}"
        );
        // The check can fail: a glb cut short is refused.
        let bytes = std::fs::read(&files[0]).unwrap();
        let cut = dir.path().join("cut.glb");
        std::fs::write(&cut, &bytes[..bytes.len() - 100]).unwrap();
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/gltf_validate.js");
        let node = std::env::var("NEFT_NODE").unwrap_or_else(|_| "node".into());
        let out = Command::new(node)
            .arg(script)
            .arg(&cut)
            .env("NODE_PATH", repo_root().join("node_modules"))
            .output()
            .unwrap();
        assert_eq!(
            out.status.code(),
            Some(1),
            "{}",
            String::from_utf8_lossy(&out.stdout)
        );
    }
}

#[test]
fn gltf_animation_reproduces_joint_positions() {
    let m = sample_motion();
    let dir = tempfile::tempdir().unwrap();
    for keep_root in [false, true] {
        let (s, files) =
            export_ground_truth(&m, 2, keep_root, &dir.path().join("gt"), &[Format::Glb]).unwrap();
        let (dt, ours) = read_glb_positions(&files[0]).unwrap();
        assert!((dt - 0.04).abs() < 1e-6, "key spacing {dt}");
        let fk = positions(
            &m,
            FkOptions {
                every: 2,
                keep_root,
            },
        );
        assert_eq!(ours.len(), fk.len());
        let c = compare(&ours, &fk);
        eprintln!(
            "glb vs FK (keep_root {keep_root}): mean {:.2e} mm, max {:.2e} mm",
            c.mean, c.max
        );
        // Stored as 32-bit floats in metres.
        assert!(
            c.mean < 0.01 && c.max < 0.05,
            "mean {} max {}",
            c.mean,
            c.max
        );
        assert_eq!(s.len(), fk.len());
    }
}

#[test]
fn gltf_glb_structure() {
    let s: SkeletalMotion = from_motion(&synthetic(10), 2, true);
    let bytes = to_glb(&s);
    assert_eq!(&bytes[0..4], b"glTF");
    assert_eq!(
        u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize,
        bytes.len()
    );
    assert_eq!(bytes.len() % 4, 0);
    let (doc, bin) = export::gltf::read_glb_chunks(&bytes).unwrap();
    assert_eq!(
        doc["buffers"][0]["byteLength"].as_u64().unwrap() as usize,
        bin.len()
    );
    assert_eq!(doc["nodes"].as_array().unwrap().len(), 33);
    assert_eq!(doc["skins"][0]["joints"].as_array().unwrap().len(), 32);
    // One rotation channel per joint with a child, plus the root translation.
    assert_eq!(
        doc["animations"][0]["channels"].as_array().unwrap().len(),
        26
    );
}
