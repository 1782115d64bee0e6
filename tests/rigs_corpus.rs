//! Real motion files of many rigs (`tests/fixtures/rigs/`, their sources in
//! LICENSES.md, their truth written by hand in truth.toml): `neft render --bvh`
//! with the default `--frames cycle` on every one, checked against the truth —
//! up axis, unit and height, fps, the gait cycle within 15 % of the true stride
//! and starting inside the walking section — and on the frames: the figure's box
//! fills 72–95 % of the cell's height, it stays in place (its centre moves less
//! than 12 % of the width), and it is a body, not a stick or a blob (silhouette
//! pixels 18–55 % of its box, in the median frame; not the centre of a `lurching-walk`, whose
//! arms reach out and back). Clips that are no walk (kind `other`: a jump,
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
    /// The left and right thigh joints' names.
    hips: [String; 2],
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
        // A lurching walk's reach moves its box though its hips stay put.
        if cmax - cmin > 0.12 * SIZE as f64 && c.kind != "lurching-walk" {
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

/// The names of a BVH file's joints in the file's order, an End Site as
/// `"<parent> End Site"` (as `neft render`'s skeleton file lists them).
fn joint_names(bvh: &Path) -> Vec<String> {
    let mut names = Vec::new();
    let mut open: Vec<Option<String>> = Vec::new();
    let mut last: Option<String> = None;
    for line in std::fs::read_to_string(bvh).unwrap().lines() {
        let t: Vec<&str> = line.split_whitespace().collect();
        match t.first().copied() {
            Some("ROOT" | "JOINT") => {
                names.push(t[1].to_string());
                last = Some(t[1].to_string());
            }
            Some("End") => {
                let parent = open.last().cloned().flatten().unwrap();
                names.push(format!("{parent} End Site"));
                last = None;
            }
            Some("{") => open.push(last.take()),
            Some("}") => {
                open.pop();
            }
            Some("MOTION") => break,
            _ => {}
        }
    }
    names
}

/// Per rendered frame, the horizontal distance (pixels) between the two hip joints
/// in the skeleton file of `dir` (`…/gt`).
fn hip_gaps(dir: &Path, hips: [usize; 2]) -> Vec<(usize, f64)> {
    let sk: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("skeleton.json")).unwrap()).unwrap();
    let mut gaps: Vec<(usize, f64)> = sk["joints2d"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(f, joints)| {
            let x = |j: usize| joints[j][0].as_f64().unwrap();
            (f.parse().unwrap(), (x(hips[0]) - x(hips[1])).abs())
        })
        .collect();
    gaps.sort_by_key(|g| g.0);
    gaps
}

/// The side view sees every walk from its side on every sheet, also where the walk
/// turns (a curve, a figure of eight, a start-walk-stop that turns): the hip joints,
/// which stand a hip's width apart across the walker, nearly overlap in the side
/// view. Per sheet (the K = 4 frames of one gait cycle), the median of the side
/// view's hip gap over the front view's is at most tan 35° (the camera within 35° of
/// the walker's side); a camera fixed over a quarter turn sees the front (a ratio
/// near 1).
#[test]
fn the_side_view_follows_a_turning_walk_cycle_by_cycle() {
    let t = truth();
    let walks: Vec<&Clip> = t.clip.iter().filter(|c| c.kind != "other").collect();
    let dir = tempfile::tempdir().unwrap();
    let render = |view: &str| -> PathBuf {
        let out = dir.path().join(view);
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_neft"));
        cmd.args(["render", "--engine", "builtin", "--size", "96"]);
        cmd.args(["--frames", "cycle", "--view", view, "--bvh"]);
        for c in &walks {
            cmd.arg(corpus().join(&c.file));
        }
        cmd.arg("--out").arg(&out);
        let o = cmd.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        out
    };
    let (side, front) = (render("side"), render("front"));
    let limit = 35f64.to_radians().tan();
    let mut failures = Vec::new();
    let mut turning = 0;
    for c in &walks {
        let name = c.file.trim_end_matches(".bvh");
        let names = joint_names(&corpus().join(&c.file));
        let at = |n: &str| names.iter().position(|x| x == n).unwrap();
        let hips = [at(&c.hips[0]), at(&c.hips[1])];
        let s = hip_gaps(&side.join(name).join("gt"), hips);
        let f = hip_gaps(&front.join(name).join("gt"), hips);
        assert_eq!(
            s.len(),
            f.len(),
            "{name}: the two views rendered different frames"
        );
        let ratios: Vec<f64> = s.iter().zip(&f).map(|(a, b)| a.1 / b.1.max(1e-9)).collect();
        for (k, sheet) in ratios.chunks(4).enumerate() {
            let mut r = sheet.to_vec();
            r.sort_by(f64::total_cmp);
            let median = r[r.len() / 2];
            if median > limit {
                failures.push(format!(
                    "{}: sheet {k} (frames from {}): side/front hip gap {median:.2} (at most {limit:.2})",
                    c.file,
                    s[4 * k].0
                ));
            }
        }
        let m: Value =
            serde_json::from_str(&std::fs::read_to_string(side.join("manifest.json")).unwrap())
                .unwrap();
        let seq = m["sequences"]
            .as_array()
            .unwrap()
            .iter()
            .find(|q| q["name"] == name)
            .unwrap();
        if seq.get("turns").is_some() {
            turning += 1;
        }
        // A straight walk keeps one camera over the clip.
        if c.kind == "walk" && seq.get("turns").is_some() {
            failures.push(format!(
                "{}: a straight walk got one camera per cycle",
                c.file
            ));
        }
    }
    assert!(turning >= 2, "only {turning} clips followed a turn");
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Blender renders a turning walk with the same per-cycle cameras as the built-in
/// renderer: the same silhouettes on every frame (one Blender run per camera).
/// Skipped without bpy unless CI=true.
#[test]
fn blender_follows_the_turn_as_the_builtin_renderer_does() {
    if !export::blender::available() {
        let ci = std::env::var("CI").is_ok_and(|v| v == "true" || v == "1");
        assert!(!ci, "CI=true but Blender's bpy is not available");
        eprintln!("skipping: bpy not available");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let clip = corpus().join("bandai2_walk_turn_left.bvh");
    let render = |engine: &str| -> PathBuf {
        let out = dir.path().join(engine);
        let o = Command::new(env!("CARGO_BIN_EXE_neft"))
            .args([
                "render", "--engine", engine, "--size", "48", "--frames", "cycle=2",
            ])
            .args(["--threads", "2", "--bvh"])
            .arg(&clip)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        out
    };
    let (blender, builtin) = (render("blender"), render("builtin"));
    let m: Value =
        serde_json::from_str(&std::fs::read_to_string(blender.join("manifest.json")).unwrap())
            .unwrap();
    let seq = &m["sequences"][0];
    assert!(
        seq["turns"].as_array().is_some_and(|t| t.len() >= 3),
        "{seq}"
    );
    let frames = seq["kinds"]["gt"]["frame_list"].as_array().unwrap();
    assert!(frames.len() >= 6, "{frames:?}");
    for f in frames {
        let name = format!(
            "bandai2_walk_turn_left/gt/frame_{:04}.png",
            f.as_u64().unwrap()
        );
        let a = export::render::DepthImage::read_png(&blender.join(&name)).unwrap();
        let b = export::render::DepthImage::read_png(&builtin.join(&name)).unwrap();
        let iou = export::render::silhouette_iou(&a, &b);
        assert!(iou >= 0.95, "{name}: IoU {iou}");
    }
}
