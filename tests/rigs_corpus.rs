//! Real motion files of many rigs (`tests/fixtures/rigs/`, their sources in
//! LICENSES.md, their truth written by hand in truth.toml): `neft render --bvh`
//! with the default `--frames cycle` on every one, checked against the truth —
//! up axis, unit and height, fps, the gait cycle within 15 % of the true stride
//! and starting inside the walking section — and on the frames: the figure's box
//! fills 72–95 % of the cell's height, it stays in place (its centre moves less
//! than 12 % of the width), and it is a body, not a stick or a blob (silhouette
//! pixels 18–55 % of its box, in the median frame). Clips that are no walk (kind `other`: a jump,
//! jumping in place, a step and turn) are checked for all but the cycle and the
//! framing.

use serde::Deserialize;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

#[derive(Debug, Deserialize)]
struct Truth {
    clip: Vec<Clip>,
}

#[derive(Debug, Deserialize)]
struct Clip {
    file: String,
    family: String,
    kind: String,
    up: String,
    unit: String,
    height: Option<f64>,
    fps: f64,
    stride: Option<f64>,
    walking: Option<[usize; 2]>,
}

fn corpus() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/rigs")
}

fn truth() -> Truth {
    let text = std::fs::read_to_string(corpus().join("truth.toml")).unwrap();
    toml::from_str(&text).unwrap()
}

fn axis(name: &str) -> [f64; 3] {
    let (sign, a) = match name.strip_prefix('-') {
        Some(a) => (-1.0, a),
        None => (1.0, name.trim_start_matches('+')),
    };
    let mut v = [0.0; 3];
    v["xyz".find(a).unwrap()] = sign;
    v
}

fn mm_per(unit: &str) -> f64 {
    match unit {
        "mm" => 1.0,
        "cm" => 10.0,
        "m" => 1000.0,
        "in" => 25.4,
        u => panic!("unit {u}"),
    }
}

/// The figure's box (x0, y0, x1, y1) and its silhouette pixel count in a frame.
fn silhouette(path: &Path) -> Option<(u32, u32, u32, u32, usize)> {
    let img = image::open(path).unwrap().into_luma16();
    let mut b = (u32::MAX, u32::MAX, 0, 0, 0);
    for (x, y, p) in img.enumerate_pixels() {
        if p.0[0] > 0 {
            b = (b.0.min(x), b.1.min(y), b.2.max(x), b.3.max(y), b.4 + 1);
        }
    }
    (b.4 > 0).then_some(b)
}

const SIZE: u32 = 96;

#[test]
fn every_corpus_file_renders_a_standing_framed_body_over_its_true_cycle() {
    let t = truth();
    let families: std::collections::BTreeSet<&str> =
        t.clip.iter().map(|c| c.family.as_str()).collect();
    let walks = t.clip.iter().filter(|c| c.stride.is_some()).count();
    assert!(
        walks >= 20 && families.len() >= 8,
        "{walks} walks, {families:?}"
    );
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("render");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_neft"));
    cmd.args(["render", "--engine", "builtin", "--size", &SIZE.to_string()]);
    cmd.args(["--frames", "cycle", "--bvh"]);
    for c in &t.clip {
        cmd.arg(corpus().join(&c.file));
    }
    cmd.arg("--out").arg(&out);
    let o = cmd.output().unwrap();
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{log}");
    let m: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    let mut failures = Vec::new();
    for c in &t.clip {
        let name = c.file.trim_end_matches(".bvh");
        let seq = m["sequences"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["name"] == name)
            .unwrap_or_else(|| panic!("no sequence {name}"));
        let rig = &seq["rig"];
        let mut fail = |what: String| failures.push(format!("{}: {what}", c.file));
        // Up axis, unit, height, fps as recorded.
        let up: Vec<f64> = rig["up"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        if up != axis(&c.up) {
            fail(format!("up {up:?}, true {}", c.up));
        }
        let fps = rig["fps"].as_f64().unwrap();
        if (fps - c.fps).abs() > 0.01 * c.fps {
            fail(format!("fps {fps}, true {}", c.fps));
        }
        let height_mm = rig["height_mm"].as_f64().unwrap();
        let units = rig["units"].as_str().unwrap();
        if c.unit == "none" {
            if units != "fitted" || (height_mm - 1750.0).abs() > 1.0 {
                fail(format!(
                    "units {units}, height {height_mm} mm: expected scaled to 1.75 m"
                ));
            }
            let per = rig["mm_per_unit"].as_f64().unwrap();
            if let Some(h) = c.height {
                if (1750.0 / per - h).abs() > 0.05 * h {
                    fail(format!("height {} units, true {h}", 1750.0 / per));
                }
            }
        } else {
            if units != c.unit {
                fail(format!("units {units}, true {}", c.unit));
            }
            if let Some(h) = c.height {
                let truth_mm = h * mm_per(&c.unit);
                if (height_mm - truth_mm).abs() > 0.05 * truth_mm {
                    fail(format!("height {height_mm} mm, true {truth_mm} mm"));
                }
            }
        }
        // The cycle: within 15 % of the true stride, starting in the walking section.
        if let (Some(stride), Some([a, b])) = (c.stride, c.walking) {
            match seq["cycle"]["period"].as_f64() {
                None => fail(format!("no cycle found (true stride {stride})")),
                Some(p) => {
                    if (p - stride).abs() > 0.15 * stride {
                        fail(format!("cycle {p} frames, true {stride}"));
                    }
                    let start = seq["cycle"]["start"].as_u64().unwrap() as usize;
                    if !(a..=b).contains(&start) {
                        fail(format!(
                            "cycle starts at {start}, outside the walk {a}..{b}"
                        ));
                    }
                }
            }
        }
        // The frames: framed, in place, a body.
        let frames: Vec<u64> = seq["kinds"]["gt"]["frame_list"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f.as_u64().unwrap())
            .collect();
        if frames.len() < 4 {
            fail(format!("{} frames rendered", frames.len()));
        }
        if c.kind == "other" {
            // A jump or a turn on the spot crouches and spins: no walker's framing.
            continue;
        }
        let (mut cmin, mut cmax) = (f64::MAX, f64::MIN);
        let mut shares = Vec::new();
        for f in &frames {
            let path = out.join(name).join("gt").join(format!("frame_{f:04}.png"));
            let Some((x0, y0, x1, y1, n)) = silhouette(&path) else {
                fail(format!("frame {f} is empty"));
                continue;
            };
            let fill = (y1 - y0 + 1) as f64 / SIZE as f64;
            if !(0.72..=0.95).contains(&fill) {
                fail(format!(
                    "frame {f}: the figure fills {fill:.2} of the height"
                ));
            }
            let area = ((x1 - x0 + 1) * (y1 - y0 + 1)) as f64;
            shares.push(n as f64 / area);
            let centre = 0.5 * (x0 + x1) as f64;
            cmin = cmin.min(centre);
            cmax = cmax.max(centre);
        }
        // A body, not a stick or a blob: the median frame's silhouette share.
        shares.sort_by(f64::total_cmp);
        let share = shares.get(shares.len() / 2).copied().unwrap_or(0.0);
        if !(0.18..=0.55).contains(&share) {
            fail(format!(
                "silhouette {share:.2} of the figure's box (median frame)"
            ));
        }
        if cmax - cmin > 0.12 * SIZE as f64 {
            fail(format!(
                "the figure's centre moves {:.1} px of {SIZE}",
                cmax - cmin
            ));
        }
        eprintln!(
            "{} ({}, {}): up {:?}, units {units}, {:.2} m, silhouette {share:.2}, centre within {:.1} px, cycle {} from {}, frames {frames:?}",
            c.file,
            c.family,
            c.kind,
            up,
            height_mm / 1000.0,
            cmax - cmin,
            seq["cycle"]["period"],
            seq["cycle"]["start"]
        );
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
