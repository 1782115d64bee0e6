//! BVH files of a procedural walk in the conventions of three exporters, written
//! for the tests: Mixamo (`mixamorig:` prefixes, cm, 30 fps, `Zrotation Xrotation
//! Yrotation`), CMU/cgspeed (cm, 120 fps, `Zrotation Yrotation Xrotation`, a
//! zero-length `LHipJoint`), MotionBuilder/MocapBank (`Hips Chest LeftCollar
//! LeftShoulder LeftElbow …`, mm, 60 fps, 6 channels on every joint).
//!
//! The figure stands along +Y, faces +Z (its left is +X), walks along +Z, about
//! 1.75 m tall. One gait cycle lasts `period_s`; the right foot lands once per cycle.
#![allow(dead_code)]

use std::f64::consts::TAU;
use std::fmt::Write as _;

/// How a joint moves (degrees about x, y, z) at phase `ph` of the cycle.
#[derive(Clone, Copy, PartialEq)]
pub enum Anim {
    None,
    Thigh(f64),
    Knee(f64),
    /// Keeps the foot level (undoes the thigh's and knee's pitch).
    Ankle(f64),
    Arm(f64),
    Elbow(f64),
    Spine,
}

/// One joint: name, parent index, offset (mm, Y up, facing +Z), motion; `end`:
/// an End Site instead of a joint.
pub struct J {
    pub name: String,
    pub parent: Option<usize>,
    pub offset: [f64; 3],
    pub anim: Anim,
    pub end: bool,
}

pub struct Style {
    /// File units per mm.
    pub per_mm: f64,
    pub fps: f64,
    pub root_channels: &'static str,
    pub joint_channels: &'static str,
    /// Non-root joints carry position channels (holding their offsets).
    pub joint_positions: bool,
}

/// Thigh swing amplitude (degrees).
const SWING: f64 = 25.0;
/// Leg length (hip to ankle, mm).
const LEG: f64 = 850.0;
/// Standing height of the hips (mm).
const HIPS_Y: f64 = 970.0;

fn angles(anim: Anim, ph: f64) -> [f64; 3] {
    let a = |side: f64| side * SWING * (TAU * ph).sin();
    let knee = |side: f64| 50.0 * (side * (TAU * ph).cos()).max(0.0);
    match anim {
        Anim::None => [0.0; 3],
        // Forward is −x rotation for a leg hanging down.
        Anim::Thigh(side) => [-a(side), 0.0, 0.0],
        // The knee bends in the swing (while the thigh moves forward).
        Anim::Knee(side) => [knee(side), 0.0, 0.0],
        Anim::Ankle(side) => [a(side) - knee(side), 0.0, 0.0],
        // T-pose arms lowered (z) and swung opposite to the legs (y).
        Anim::Arm(side) => [0.0, 0.5 * a(side), -side * 75.0],
        Anim::Elbow(side) => [0.0, -side * 20.0, 0.0],
        Anim::Spine => [0.0, 4.0 * (TAU * ph).sin(), 0.0],
    }
}

/// The BVH text: `frames` frames of walking with a cycle of `period_s` seconds.
pub fn write(joints: &[J], style: &Style, frames: usize, period_s: f64) -> String {
    let mut s = String::from("HIERARCHY\n");
    fn emit(s: &mut String, joints: &[J], style: &Style, j: usize, depth: usize) {
        let ind = "\t".repeat(depth);
        let o = joints[j].offset.map(|v| v * style.per_mm);
        if joints[j].end {
            let _ = writeln!(s, "{ind}End Site\n{ind}{{");
            let _ = writeln!(
                s,
                "{ind}\tOFFSET {:.6} {:.6} {:.6}\n{ind}}}",
                o[0], o[1], o[2]
            );
            return;
        }
        let kw = if joints[j].parent.is_none() {
            "ROOT"
        } else {
            "JOINT"
        };
        let _ = writeln!(s, "{ind}{kw} {}\n{ind}{{", joints[j].name);
        let _ = writeln!(s, "{ind}\tOFFSET {:.6} {:.6} {:.6}", o[0], o[1], o[2]);
        let ch = if joints[j].parent.is_none() {
            style.root_channels
        } else if style.joint_positions {
            // Position channels first, as MotionBuilder writes them.
            return_channels(style)
        } else {
            style.joint_channels
        };
        let _ = writeln!(s, "{ind}\tCHANNELS {} {ch}", ch.split_whitespace().count());
        for c in (0..joints.len()).filter(|&c| joints[c].parent == Some(j)) {
            emit(s, joints, style, c, depth + 1);
        }
        let _ = writeln!(s, "{ind}}}");
    }
    fn return_channels(style: &Style) -> &'static str {
        if style.joint_channels.contains("position") {
            style.joint_channels
        } else {
            "Xposition Yposition Zposition Zrotation Xrotation Yrotation"
        }
    }
    emit(&mut s, joints, style, 0, 0);
    let _ = writeln!(
        s,
        "MOTION\nFrames: {frames}\nFrame Time: {:.8}",
        1.0 / style.fps
    );
    let stride = 4.0 * LEG * SWING.to_radians().sin();
    for f in 0..frames {
        let t = f as f64 / style.fps;
        let ph = t / period_s;
        let mut vals: Vec<f64> = Vec::new();
        let walk = |j: usize, vals: &mut Vec<f64>| {
            let ch = if joints[j].parent.is_none() {
                style.root_channels
            } else if style.joint_positions {
                return_channels(style)
            } else {
                style.joint_channels
            };
            let rot = angles(joints[j].anim, ph);
            let a = SWING.to_radians() * (TAU * ph).sin();
            let pos = if joints[j].parent.is_none() {
                // Hips dip so that the stance foot stays on the ground.
                [0.0, HIPS_Y - LEG * (1.0 - a.cos()), stride * ph]
            } else {
                joints[j].offset
            };
            for c in ch.split_whitespace() {
                vals.push(match c {
                    "Xposition" => pos[0] * style.per_mm,
                    "Yposition" => pos[1] * style.per_mm,
                    "Zposition" => pos[2] * style.per_mm,
                    "Xrotation" => rot[0],
                    "Yrotation" => rot[1],
                    "Zrotation" => rot[2],
                    other => panic!("channel {other}"),
                });
            }
        };
        // Channel values in file order (depth-first, as written).
        fn order(joints: &[J], j: usize, out: &mut Vec<usize>) {
            if joints[j].end {
                return;
            }
            out.push(j);
            for c in (0..joints.len()).filter(|&c| joints[c].parent == Some(j)) {
                order(joints, c, out);
            }
        }
        let mut seq = Vec::new();
        order(joints, 0, &mut seq);
        for j in seq {
            walk(j, &mut vals);
        }
        let line: Vec<String> = vals.iter().map(|v| format!("{v:.6}")).collect();
        let _ = writeln!(s, "{}", line.join(" "));
    }
    s
}

struct Builder(Vec<J>);

impl Builder {
    fn add(&mut self, name: &str, parent: Option<usize>, offset: [f64; 3], anim: Anim) -> usize {
        self.0.push(J {
            name: name.into(),
            parent,
            offset,
            anim,
            end: false,
        });
        self.0.len() - 1
    }
    fn end(&mut self, parent: usize, offset: [f64; 3]) {
        self.0.push(J {
            name: String::new(),
            parent: Some(parent),
            offset,
            anim: Anim::None,
            end: true,
        });
    }
}

/// Names of one rig's parts, `{s}` standing for the side word.
struct Names {
    hips: &'static str,
    spine: &'static [&'static str],
    neck: &'static [&'static str],
    head: &'static str,
    head_top_joint: Option<&'static str>,
    hip_joint: Option<&'static str>,
    thigh: &'static str,
    knee: &'static str,
    ankle: &'static str,
    toe: Option<&'static str>,
    toe_end_joint: Option<&'static str>,
    collar: &'static str,
    upper_arm: &'static str,
    forearm: &'static str,
    hand: &'static str,
    finger: Option<&'static str>,
    prefix: &'static str,
}

fn build(n: &Names) -> Vec<J> {
    let p = |s: &str| format!("{}{s}", n.prefix);
    let side_name = |pat: &str, left: bool| {
        p(&pat
            .replace("{s}", if left { "Left" } else { "Right" })
            .replace("{c}", if left { "L" } else { "R" }))
    };
    let mut b = Builder(Vec::new());
    let hips = b.add(&p(n.hips), None, [0.0, 0.0, 0.0], Anim::None);
    for left in [true, false] {
        let sx = if left { 1.0 } else { -1.0 };
        let side = sx;
        let mut at = hips;
        let mut off = [sx * 95.0, -60.0, 0.0];
        if let Some(h) = n.hip_joint {
            // CMU: a zero-length joint at the pelvis centre, then the hip.
            at = b.add(&side_name(h, left), Some(at), [0.0, 0.0, 0.0], Anim::None);
        }
        let thigh = b.add(&side_name(n.thigh, left), Some(at), off, Anim::Thigh(side));
        off = [0.0, -430.0, 0.0];
        let knee = b.add(&side_name(n.knee, left), Some(thigh), off, Anim::Knee(side));
        let ankle = b.add(
            &side_name(n.ankle, left),
            Some(knee),
            [0.0, -420.0, 0.0],
            Anim::Ankle(side),
        );
        match n.toe {
            Some(t) => {
                let toe = b.add(
                    &side_name(t, left),
                    Some(ankle),
                    [0.0, -60.0, 130.0],
                    Anim::None,
                );
                match n.toe_end_joint {
                    Some(e) => {
                        let te =
                            b.add(&side_name(e, left), Some(toe), [0.0, 0.0, 60.0], Anim::None);
                        b.end(te, [0.0, 0.0, 20.0]);
                    }
                    None => b.end(toe, [0.0, 0.0, 60.0]),
                }
            }
            None => b.end(ankle, [0.0, -60.0, 150.0]),
        }
    }
    let mut at = hips;
    let steps = [100.0, 130.0, 130.0, 130.0];
    for (k, s) in n.spine.iter().enumerate() {
        let anim = if k == 0 { Anim::Spine } else { Anim::None };
        at = b.add(&p(s), Some(at), [0.0, steps[k.min(3)], 0.0], anim);
    }
    let chest = at;
    let spine_len: f64 = steps.iter().take(n.spine.len()).sum();
    // Necks share 150 mm; the head's joint sits at 1.52 m whatever the spine.
    let neck_total = 150.0 + (490.0 - spine_len).max(0.0) - 60.0;
    for s in n.neck {
        at = b.add(
            &p(s),
            Some(at),
            [0.0, neck_total / n.neck.len() as f64, 0.0],
            Anim::None,
        );
    }
    // The head's joint at 1.65 m, its top at 1.75 m.
    let head = b.add(&p(n.head), Some(at), [0.0, 40.0, 0.0], Anim::None);
    match n.head_top_joint {
        Some(t) => {
            let top = b.add(&p(t), Some(head), [0.0, 90.0, 0.0], Anim::None);
            b.end(top, [0.0, 10.0, 0.0]);
        }
        None => b.end(head, [0.0, 100.0, 0.0]),
    }
    for left in [true, false] {
        let sx = if left { 1.0 } else { -1.0 };
        let collar = b.add(
            &side_name(n.collar, left),
            Some(chest),
            [sx * 40.0, 120.0, 0.0],
            Anim::None,
        );
        let arm = b.add(
            &side_name(n.upper_arm, left),
            Some(collar),
            [sx * 130.0, 0.0, 0.0],
            Anim::Arm(sx),
        );
        let fore = b.add(
            &side_name(n.forearm, left),
            Some(arm),
            [sx * 280.0, 0.0, 0.0],
            Anim::Elbow(sx),
        );
        let hand = b.add(
            &side_name(n.hand, left),
            Some(fore),
            [sx * 250.0, 0.0, 0.0],
            Anim::None,
        );
        match n.finger {
            Some(f) => {
                let fi = b.add(
                    &side_name(f, left),
                    Some(hand),
                    [sx * 90.0, 0.0, 0.0],
                    Anim::None,
                );
                b.end(fi, [sx * 40.0, 0.0, 0.0]);
            }
            None => b.end(hand, [sx * 100.0, 0.0, 0.0]),
        }
    }
    b.0
}

pub struct Walk {
    pub text: String,
    pub period_frames: f64,
    pub fps: f64,
}

fn walk(n: &Names, style: Style, cycles: f64, period_s: f64) -> Walk {
    let frames = (cycles * period_s * style.fps).round() as usize;
    Walk {
        text: write(&build(n), &style, frames, period_s),
        period_frames: period_s * style.fps,
        fps: style.fps,
    }
}

/// Mixamo: `mixamorig:` names, cm, 30 fps.
pub fn mixamo(cycles: f64) -> Walk {
    mixamo_in(cycles, 0.1, 30.0)
}

/// The Mixamo rig in other units (file units per mm) and rates.
pub fn mixamo_in(cycles: f64, per_mm: f64, fps: f64) -> Walk {
    let n = Names {
        prefix: "mixamorig:",
        hips: "Hips",
        spine: &["Spine", "Spine1", "Spine2"],
        neck: &["Neck"],
        head: "Head",
        head_top_joint: Some("HeadTop_End"),
        hip_joint: None,
        thigh: "{s}UpLeg",
        knee: "{s}Leg",
        ankle: "{s}Foot",
        toe: Some("{s}ToeBase"),
        toe_end_joint: Some("{s}Toe_End"),
        collar: "{s}Shoulder",
        upper_arm: "{s}Arm",
        forearm: "{s}ForeArm",
        hand: "{s}Hand",
        finger: Some("{s}HandIndex1"),
    };
    let style = Style {
        per_mm,
        fps,
        root_channels: "Xposition Yposition Zposition Zrotation Xrotation Yrotation",
        joint_channels: "Zrotation Xrotation Yrotation",
        joint_positions: false,
    };
    walk(&n, style, cycles, 1.1)
}

/// CMU (cgspeed's BVH conversion): cm, 120 fps, `Zrotation Yrotation Xrotation`.
pub fn cmu(cycles: f64) -> Walk {
    let n = Names {
        prefix: "",
        hips: "Hips",
        spine: &["LowerBack", "Spine", "Spine1"],
        neck: &["Neck", "Neck1"],
        head: "Head",
        head_top_joint: None,
        hip_joint: Some("{c}HipJoint"),
        thigh: "{s}UpLeg",
        knee: "{s}Leg",
        ankle: "{s}Foot",
        toe: Some("{s}ToeBase"),
        toe_end_joint: None,
        collar: "{s}Shoulder",
        upper_arm: "{s}Arm",
        forearm: "{s}ForeArm",
        hand: "{s}Hand",
        finger: Some("{s}FingerBase"),
    };
    let style = Style {
        per_mm: 0.1,
        fps: 120.0,
        root_channels: "Xposition Yposition Zposition Zrotation Yrotation Xrotation",
        joint_channels: "Zrotation Yrotation Xrotation",
        joint_positions: false,
    };
    walk(&n, style, cycles, 1.0)
}

/// MotionBuilder / MocapBank: `Hips Chest LeftCollar LeftShoulder LeftElbow`, mm,
/// 60 fps, position channels on every joint.
pub fn motionbuilder(cycles: f64) -> Walk {
    let n = Names {
        prefix: "",
        hips: "Hips",
        spine: &["Chest", "Chest2", "Chest3"],
        neck: &["Neck"],
        head: "Head",
        head_top_joint: None,
        hip_joint: None,
        thigh: "{s}Hip",
        knee: "{s}Knee",
        ankle: "{s}Ankle",
        toe: Some("{s}Toe"),
        toe_end_joint: None,
        collar: "{s}Collar",
        upper_arm: "{s}Shoulder",
        forearm: "{s}Elbow",
        hand: "{s}Wrist",
        finger: None,
    };
    let style = Style {
        per_mm: 1.0,
        fps: 60.0,
        root_channels: "Xposition Yposition Zposition Zrotation Xrotation Yrotation",
        joint_channels: "Xposition Yposition Zposition Zrotation Xrotation Yrotation",
        joint_positions: true,
    };
    walk(&n, style, cycles, 1.05)
}
