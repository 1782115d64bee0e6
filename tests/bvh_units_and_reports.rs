//! BVH lengths in mm, cm or m (`neft export --units`) read back by `neft check-bvh
//! --units`; `--report json|junit` for CI; the mean-error gate beside the worst-frame one.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn neft(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_neft"))
        .args(args)
        .output()
        .unwrap()
}

fn ok(o: &Output) -> String {
    assert!(
        o.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Ground truth of S5/walking_1 exported in `units`; returns (bvh, the .txt).
fn export(tmp: &Path, units: &str) -> (PathBuf, PathBuf) {
    let data = tmp.join("data");
    if !data.exists() {
        ok(&neft(&[
            "synth",
            "--out",
            data.to_str().unwrap(),
            "--seed",
            "4",
        ]));
    }
    let out = tmp.join(format!("export-{units}"));
    ok(&neft(&[
        "export",
        "--data",
        data.to_str().unwrap(),
        "--sequence",
        "S5/walking_1",
        "--format",
        "bvh",
        "--out",
        out.to_str().unwrap(),
        "--units",
        units,
    ]));
    (
        out.join("S5/walking_1/gt.bvh"),
        data.join("S5/walking_1.txt"),
    )
}

/// The first OFFSET of the hierarchy below the root (the right hip), as written.
fn first_child_offset(bvh: &Path) -> Vec<f64> {
    let text = std::fs::read_to_string(bvh).unwrap();
    text.lines()
        .filter(|l| l.trim_start().starts_with("OFFSET"))
        .nth(1)
        .unwrap()
        .split_whitespace()
        .skip(1)
        .map(|x| x.parse().unwrap())
        .collect()
}

#[test]
fn units_scale_lengths_and_check_bvh_reads_them_back() {
    let tmp = tempfile::tempdir().unwrap();
    let (mm, txt) = export(tmp.path(), "mm");
    let (m, _) = export(tmp.path(), "m");
    let (cm, _) = export(tmp.path(), "cm");
    let (a, b, c) = (
        first_child_offset(&mm),
        first_child_offset(&m),
        first_child_offset(&cm),
    );
    for k in 0..3 {
        assert!((a[k] * 0.001 - b[k]).abs() < 1e-9, "{a:?} {b:?}");
        assert!((a[k] * 0.1 - c[k]).abs() < 1e-7, "{a:?} {c:?}");
    }
    assert!(a.iter().any(|x| x.abs() > 10.0), "{a:?}");
    let against = txt.to_str().unwrap();
    for (file, units) in [(&mm, "mm"), (&m, "m"), (&cm, "cm")] {
        ok(&neft(&[
            "check-bvh",
            file.to_str().unwrap(),
            "--against",
            against,
            "--units",
            units,
            "--tolerance-mm",
            "0.01",
        ]));
    }
    // Read as mm, a file in metres is a figure a thousand times too small: it fails.
    let o = neft(&["check-bvh", m.to_str().unwrap(), "--against", against]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("exceeds the tolerance"));
    let o = neft(&[
        "export",
        "--data",
        "x",
        "--sequence",
        "S5/walking_1",
        "--out",
        "y",
        "--units",
        "ft",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("expected mm, cm or m"));
}

#[test]
fn reports_for_ci_and_the_mean_gate() {
    let tmp = tempfile::tempdir().unwrap();
    let (bvh, txt) = export(tmp.path(), "mm");
    let (file, against) = (bvh.to_str().unwrap(), txt.to_str().unwrap());
    let out = ok(&neft(&[
        "check-bvh",
        file,
        "--against",
        against,
        "--report",
        "json",
        "--mean-tolerance-mm",
        "0.01",
    ]));
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["passed"], true);
    assert_eq!(v["joints"].as_array().unwrap().len(), 32);
    let mean = v["mean_mm"].as_f64().unwrap();
    assert!(mean > 0.0 && mean < 0.01, "{mean}");
    assert!(v["max_mm"].as_f64().unwrap() >= mean);
    assert_eq!(v["frames"], v["frame_max_mm"].as_array().unwrap().len());

    let junit = ok(&neft(&[
        "check-bvh",
        file,
        "--against",
        against,
        "--report",
        "junit",
    ]));
    assert!(junit.starts_with("<?xml"), "{junit}");
    assert!(
        junit.contains("<testsuite name=\"neft check-bvh\" tests=\"1\" failures=\"0\""),
        "{junit}"
    );
    assert!(!junit.contains("<failure"));

    // A mean gate below the file's rounding error: the mean fails, the worst frame passes.
    let gate = format!("{}", mean / 2.0);
    let o = neft(&[
        "check-bvh",
        file,
        "--against",
        against,
        "--report",
        "junit",
        "--mean-tolerance-mm",
        &gate,
    ]);
    assert_eq!(o.status.code(), Some(1));
    let junit = String::from_utf8_lossy(&o.stdout);
    assert!(junit.contains("tests=\"2\" failures=\"1\""), "{junit}");
    assert!(junit.contains("<failure message=\"mean error"), "{junit}");
    assert!(String::from_utf8_lossy(&o.stderr).contains("exceeds the mean tolerance"));
    let o = neft(&[
        "check-bvh",
        file,
        "--against",
        against,
        "--mean-tolerance-mm=-1",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--mean-tolerance-mm -1 must be a number ≥ 0")
    );
    // Text output names both gates.
    let text = ok(&neft(&[
        "check-bvh",
        file,
        "--against",
        against,
        "--mean-tolerance-mm",
        "1",
    ]));
    assert!(text.contains("mean within 1 mm"), "{text}");
}

/// `--rest tpose`: the hierarchy's rest has the arms out to the sides (left +X,
/// right −X), and the motion is unchanged in world space (check-bvh against the
/// ground truth at 0.01 mm), in mm and in m.
#[test]
fn tpose_rest_keeps_the_motion() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, txt) = export(tmp.path(), "mm");
    let data = tmp.path().join("data");
    for units in ["mm", "m"] {
        let out = tmp.path().join(format!("tpose-{units}"));
        ok(&neft(&[
            "export",
            "--data",
            data.to_str().unwrap(),
            "--sequence",
            "S5/walking_1",
            "--format",
            "bvh",
            "--out",
            out.to_str().unwrap(),
            "--units",
            units,
            "--rest",
            "tpose",
        ]));
        let bvh = out.join("S5/walking_1/gt.bvh");
        ok(&neft(&[
            "check-bvh",
            bvh.to_str().unwrap(),
            "--against",
            txt.to_str().unwrap(),
            "--units",
            units,
            "--tolerance-mm",
            "0.01",
        ]));
        let parsed = export::bvh::Bvh::read(&bvh).unwrap();
        let offset = |name: &str| {
            parsed
                .joints
                .iter()
                .find(|j| j.name == name)
                .unwrap()
                .offset
                .to_array()
        };
        let per_mm = if units == "m" { 0.001 } else { 1.0 };
        for (name, sign) in [("LeftForeArm", 1.0), ("RightForeArm", -1.0)] {
            let o = offset(name);
            assert!(
                (o[0] - sign * 278.88 * per_mm).abs() < 0.05 * per_mm && o[1].abs() < 1e-9,
                "{name}: {o:?}"
            );
        }
        // Legs and spine keep the skeleton's rest.
        assert!(offset("RightLeg")[1] < -400.0 * per_mm);
        assert!(offset("Neck")[1] > 200.0 * per_mm);
    }
    let o = neft(&[
        "export",
        "--data",
        "x",
        "--sequence",
        "S5/walking_1",
        "--out",
        "y",
        "--rest",
        "apose",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("expected h36m or tpose"));
}

/// The glb for animators: its default bind pose is a T-pose (arms out to the
/// sides, hands apart; `--rest h36m` keeps the skeleton's own, hands at one
/// point), a root-zeroed export stands on the floor (its lowest point over the
/// clip at y = 0, the lift in the manifest; none with `--keep-root`), its keys
/// fall on whole frames of the export rate, and its animation reproduces the
/// ground truth's joint positions (plus the lift). `neft render --input` reads
/// an export in any units at the figure's size.
#[test]
fn glb_for_animators_and_render_input_in_any_units() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, txt) = export(tmp.path(), "mm");
    let data = tmp.path().join("data");
    let run = |name: &str, extra: &[&str]| -> PathBuf {
        let out = tmp.path().join(name);
        let mut args = vec![
            "export",
            "--data",
            data.to_str().unwrap(),
            "--sequence",
            "S5/walking_1",
            "--format",
            "bvh,glb",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend(extra);
        ok(&neft(&args));
        out
    };
    let truth = motion::fk::positions(
        &motion::format::read_motion(&txt).unwrap(),
        motion::fk::FkOptions {
            every: 2,
            keep_root: false,
        },
    );
    let manifest = |out: &Path| -> Value {
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap()
    };
    // The bind pose's joint positions, from the inverse bind matrices (metres).
    let bind = |glb: &Path| -> Vec<[f64; 3]> {
        let bytes = std::fs::read(glb).unwrap();
        let (doc, bin) = export::gltf::read_glb_chunks(&bytes).unwrap();
        let acc =
            &doc["accessors"][doc["skins"][0]["inverseBindMatrices"].as_u64().unwrap() as usize];
        let view = &doc["bufferViews"][acc["bufferView"].as_u64().unwrap() as usize];
        let start = view["byteOffset"].as_u64().unwrap() as usize;
        let f = |i: usize| {
            f32::from_le_bytes(bin[start + 4 * i..start + 4 * i + 4].try_into().unwrap()) as f64
        };
        (0..32)
            .map(|j| [-f(16 * j + 12), -f(16 * j + 13), -f(16 * j + 14)])
            .collect()
    };
    let hand = |b: &[[f64; 3]], name: &str| {
        b[motion::skeleton::JOINT_NAMES
            .iter()
            .position(|n| *n == name)
            .unwrap()]
    };

    let default = run("default", &[]);
    let m = manifest(&default);
    assert_eq!(m["parameters"]["glb_rest"], "tpose");
    assert_eq!(m["parameters"]["bvh_rest"], "h36m");
    let lift = m["parameters"]["glb_lift_mm"].as_f64().unwrap();
    assert!((700.0..1100.0).contains(&lift), "lift {lift} mm");
    let glb = default.join("S5/walking_1/gt.glb");
    let (dt, poses) = export::gltf::read_glb_positions(&glb).unwrap();
    assert!((dt - 0.04).abs() < 1e-6);
    assert_eq!(poses.len(), truth.len());
    let mut worst = 0.0f64;
    let mut lowest = f64::INFINITY;
    for (p, t) in poses.iter().zip(&truth) {
        for (a, b) in p.iter().zip(t) {
            worst = worst.max((*a - (*b + glam::DVec3::new(0.0, lift, 0.0))).length());
            lowest = lowest.min(a.y);
        }
    }
    assert!(worst < 0.05, "glb vs ground truth + lift: {worst} mm");
    assert!(
        lowest.abs() < 0.05,
        "lowest point {lowest} mm, expected the floor"
    );
    let (l, r) = (
        hand(&bind(&glb), "LeftHand"),
        hand(&bind(&glb), "RightHand"),
    );
    assert!(
        l[0] > 0.4 && r[0] < -0.4 && (l[1] - r[1]).abs() < 1e-4,
        "T-pose hands {l:?} {r:?}"
    );
    // Keys at whole frames: key k at k frame times, to f32's precision.
    let bytes = std::fs::read(&glb).unwrap();
    let (doc, bin) = export::gltf::read_glb_chunks(&bytes).unwrap();
    let input = doc["animations"][0]["samplers"][0]["input"]
        .as_u64()
        .unwrap() as usize;
    let view =
        &doc["bufferViews"][doc["accessors"][input]["bufferView"].as_u64().unwrap() as usize];
    let start = view["byteOffset"].as_u64().unwrap() as usize;
    for k in 0..truth.len() {
        let t = f32::from_le_bytes(bin[start + 4 * k..start + 4 * k + 4].try_into().unwrap());
        assert_eq!(t, (k as f64 * 0.04) as f32, "key {k}");
    }

    let own = run("h36m", &["--rest", "h36m"]);
    let b = bind(&own.join("S5/walking_1/gt.glb"));
    let (l, r) = (hand(&b, "LeftHand"), hand(&b, "RightHand"));
    assert!(
        (glam::DVec3::from(l) - glam::DVec3::from(r)).length() < 1e-4,
        "the skeleton's own rest: hands at one point"
    );

    let kept = run("kept", &["--keep-root"]);
    assert_eq!(
        manifest(&kept)["parameters"]["glb_lift_mm"]
            .as_f64()
            .unwrap(),
        0.0
    );

    // render --input of exports in mm and in m: the same figure.
    let metres = run("metres", &["--units", "m"]);
    let mut images = Vec::new();
    for (name, out) in [("mm", &default), ("m", &metres)] {
        let r = tmp.path().join(format!("render-{name}"));
        ok(&neft(&[
            "render",
            "--input",
            out.to_str().unwrap(),
            "--engine",
            "builtin",
            "--size",
            "48",
            "--frames",
            "60..62",
            "--out",
            r.to_str().unwrap(),
        ]));
        images.push(
            export::render::DepthImage::read_png(&r.join("S5/walking_1/gt/frame_0060.png"))
                .unwrap(),
        );
    }
    let iou = export::render::silhouette_iou(&images[0], &images[1]);
    assert!(iou > 0.99, "mm and m exports render alike: IoU {iou}");
    let bad = tmp.path().join("bad");
    std::fs::create_dir_all(bad.join("S5/walking_1")).unwrap();
    let text = std::fs::read_to_string(default.join("S5/walking_1/gt.bvh")).unwrap();
    assert!(text.contains("OFFSET 0.000000 -442"));
    let scaled: String = text.replace("OFFSET 0.000000 -442", "OFFSET 0.000000 -44200");
    std::fs::write(bad.join("S5/walking_1/gt.bvh"), scaled).unwrap();
    let o = neft(&[
        "render",
        "--input",
        bad.to_str().unwrap(),
        "--engine",
        "builtin",
        "--out",
        tmp.path().join("rb").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("none of mm, cm or m"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}
