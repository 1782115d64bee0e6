//! The VMC protocol (Virtual Motion Capture: OSC 1.0 over UDP) on the Human3.6M
//! skeleton.
//!
//! A VMC frame carries `/VMC/Ext/Root/Pos` (name, p.xyz, q.xyzw), one
//! `/VMC/Ext/Bone/Pos` per Unity HumanBodyBones bone (name, local p.xyz, local
//! q.xyzw), `/VMC/Ext/T` (seconds) and `/VMC/Ext/OK`. Unity's axes are left-handed
//! (x right, y up, z forward, metres); Human3.6M's right-handed (x to the
//! performer's left, y up, z forward, mm), so a point maps by mirroring x and a
//! quaternion `(x, y, z, w)` by `(x, −y, −z, w)`.
//!
//! Bone rotations are local and relative to a T-pose rest in which every bone's
//! frame is aligned with the world (Unity's normalised humanoid). The Human3.6M rest
//! has the arms straight up, so each joint `j` has a fixed rest rotation `A[j]`
//! taking the Human3.6M rest to the T-pose (a quarter turn about z for each arm
//! chain, the identity elsewhere): the VMC local rotation is
//! `L'[j] = A[parent] · L[j] · A[j]⁻¹` and the T-pose offset `A[parent] · offset[j]`.
//! The 23 bones below drive every Human3.6M joint that has a rotation of its own;
//! the rest (wrist ends, end sites) keep their parent's frame, as the exporter's IK
//! gives them.

use export::skeletal::SkeletalFrame;
use glam::{DQuat, DVec3};
use motion::skeleton::{NUM_JOINTS, OFFSETS_MM, PARENTS};
use rosc::{OscBundle, OscMessage, OscPacket, OscTime, OscType};

/// Unity's HumanBodyBones names (every bone a VMC sender may send).
pub const HUMAN_BODY_BONES: [&str; 55] = [
    "Hips",
    "LeftUpperLeg",
    "RightUpperLeg",
    "LeftLowerLeg",
    "RightLowerLeg",
    "LeftFoot",
    "RightFoot",
    "Spine",
    "Chest",
    "Neck",
    "Head",
    "LeftShoulder",
    "RightShoulder",
    "LeftUpperArm",
    "RightUpperArm",
    "LeftLowerArm",
    "RightLowerArm",
    "LeftHand",
    "RightHand",
    "LeftToes",
    "RightToes",
    "LeftEye",
    "RightEye",
    "Jaw",
    "LeftThumbProximal",
    "LeftThumbIntermediate",
    "LeftThumbDistal",
    "LeftIndexProximal",
    "LeftIndexIntermediate",
    "LeftIndexDistal",
    "LeftMiddleProximal",
    "LeftMiddleIntermediate",
    "LeftMiddleDistal",
    "LeftRingProximal",
    "LeftRingIntermediate",
    "LeftRingDistal",
    "LeftLittleProximal",
    "LeftLittleIntermediate",
    "LeftLittleDistal",
    "RightThumbProximal",
    "RightThumbIntermediate",
    "RightThumbDistal",
    "RightIndexProximal",
    "RightIndexIntermediate",
    "RightIndexDistal",
    "RightMiddleProximal",
    "RightMiddleIntermediate",
    "RightMiddleDistal",
    "RightRingProximal",
    "RightRingIntermediate",
    "RightRingDistal",
    "RightLittleProximal",
    "RightLittleIntermediate",
    "RightLittleDistal",
    "UpperChest",
];

/// The bones carried, each with the Human3.6M joint it drives (parents first).
pub const BONES: [(&str, usize); 23] = [
    ("Hips", 0),
    ("RightUpperLeg", 1),
    ("RightLowerLeg", 2),
    ("RightFoot", 3),
    ("RightToes", 4),
    ("LeftUpperLeg", 6),
    ("LeftLowerLeg", 7),
    ("LeftFoot", 8),
    ("LeftToes", 9),
    ("Spine", 11),
    ("Chest", 12),
    ("Neck", 13),
    ("Head", 14),
    ("LeftShoulder", 16),
    ("LeftUpperArm", 17),
    ("LeftLowerArm", 18),
    ("LeftHand", 19),
    ("LeftThumbProximal", 20),
    ("RightShoulder", 24),
    ("RightUpperArm", 25),
    ("RightLowerArm", 26),
    ("RightHand", 27),
    ("RightThumbProximal", 28),
];

/// Largest datagram read (UDP's own limit).
pub const MAX_DATAGRAM: usize = 65_536;
/// Most messages one datagram may hold (a frame needs about 60).
pub const MAX_MESSAGES: usize = 1024;
/// Deepest nesting of bundles accepted.
pub const MAX_DEPTH: usize = 8;
/// Largest position accepted (m).
pub const MAX_POSITION_M: f64 = 1e4;
/// Largest time accepted (s).
pub const MAX_TIME_S: f64 = 1e9;

/// Index into [`BONES`] of a bone name.
pub fn bone_index(name: &str) -> Option<usize> {
    BONES.iter().position(|(n, _)| *n == name)
}

/// The rotation from joint `j`'s Human3.6M rest frame to its T-pose frame.
pub fn tpose_rest(j: usize) -> DQuat {
    match j {
        16..=23 => DQuat::from_rotation_z(-std::f64::consts::FRAC_PI_2),
        24..=31 => DQuat::from_rotation_z(std::f64::consts::FRAC_PI_2),
        _ => DQuat::IDENTITY,
    }
}

/// Human3.6M (mm) → Unity (m), and back (the mirror is its own inverse).
pub fn to_unity_position(p_mm: DVec3) -> DVec3 {
    DVec3::new(-p_mm.x, p_mm.y, p_mm.z) / 1000.0
}
pub fn from_unity_position(p_m: DVec3) -> DVec3 {
    DVec3::new(-p_m.x, p_m.y, p_m.z) * 1000.0
}
/// A rotation mirrored in x (either way).
pub fn mirror_rotation(q: DQuat) -> DQuat {
    DQuat::from_xyzw(q.x, -q.y, -q.z, q.w)
}

/// A rigid transform in Human3.6M space (mm): the VMC root, or the hips in the world.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transform {
    pub rotation: DQuat,
    pub translation: DVec3,
}

impl Transform {
    pub const IDENTITY: Transform = Transform {
        rotation: DQuat::IDENTITY,
        translation: DVec3::ZERO,
    };
    pub fn apply(&self, p: DVec3) -> DVec3 {
        self.rotation * p + self.translation
    }
}

/// The bones of one frame in Human3.6M space: VMC local rotations (T-pose
/// relative) and the hips' position relative to the root (mm).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bones {
    pub local: [DQuat; BONES.len()],
    pub hips_position: DVec3,
}

impl Bones {
    /// Every bone at rest, the hips at the origin.
    pub const REST: Bones = Bones {
        local: [DQuat::IDENTITY; BONES.len()],
        hips_position: DVec3::ZERO,
    };

    /// The bones of a skeletal frame (its root rotation and translation become the
    /// hips' relative to the VMC root).
    pub fn from_skeletal(frame: &SkeletalFrame) -> Bones {
        let mut local = [DQuat::IDENTITY; BONES.len()];
        for (b, &(_, j)) in BONES.iter().enumerate() {
            let parent_rest = PARENTS[j].map(tpose_rest).unwrap_or(DQuat::IDENTITY);
            local[b] = (parent_rest * frame.rotations[j] * tpose_rest(j).conjugate()).normalize();
        }
        Bones {
            local,
            hips_position: frame.root_translation + DVec3::from(OFFSETS_MM[0]),
        }
    }

    /// The skeletal frame these bones give on the Human3.6M skeleton (its bone
    /// lengths, whatever lengths a sender's avatar has).
    pub fn to_skeletal(&self) -> SkeletalFrame {
        let mut rotations = [DQuat::IDENTITY; NUM_JOINTS];
        for (b, &(_, j)) in BONES.iter().enumerate() {
            let parent_rest = PARENTS[j].map(tpose_rest).unwrap_or(DQuat::IDENTITY);
            rotations[j] = (parent_rest.conjugate() * self.local[b] * tpose_rest(j)).normalize();
        }
        SkeletalFrame {
            root_translation: self.hips_position - DVec3::from(OFFSETS_MM[0]),
            rotations,
        }
    }
}

/// The skeletal frame in the world: the hips moved by the VMC root.
pub fn in_world(root: &Transform, frame: &SkeletalFrame) -> SkeletalFrame {
    let mut out = *frame;
    out.rotations[0] = (root.rotation * frame.rotations[0]).normalize();
    out.root_translation = root.apply(frame.root_translation + DVec3::from(OFFSETS_MM[0]))
        - DVec3::from(OFFSETS_MM[0]);
    out
}

fn floats(v: &[f64]) -> impl Iterator<Item = OscType> + '_ {
    v.iter().map(|&x| OscType::Float(x as f32))
}

fn pos_message(addr: &str, name: &str, p_mm: DVec3, q: DQuat) -> OscPacket {
    let p = to_unity_position(p_mm);
    let q = mirror_rotation(q);
    let mut args = vec![OscType::String(name.to_string())];
    args.extend(floats(&[p.x, p.y, p.z, q.x, q.y, q.z, q.w]));
    OscPacket::Message(OscMessage {
        addr: addr.to_string(),
        args,
    })
}

/// An NTP time tag (seconds since 1900) of a Unix time in seconds.
pub fn ntp_time(unix_s: f64) -> OscTime {
    let s = unix_s + 2_208_988_800.0;
    OscTime {
        seconds: s.floor() as u32,
        fractional: ((s - s.floor()) * 4_294_967_296.0) as u32,
    }
}

/// The Unix time of an NTP time tag; `None` for "immediately" (0.1).
pub fn unix_time(t: OscTime) -> Option<f64> {
    if t.seconds == 0 && t.fractional <= 1 {
        return None;
    }
    Some(t.seconds as f64 - 2_208_988_800.0 + t.fractional as f64 / 4_294_967_296.0)
}

/// One VMC frame as a bundle: OK, T, the root, then every bone. `stamp`: the
/// sender's wall clock (Unix seconds) for the bundle's time tag, which lets a
/// receiver measure the one-way delay; `None` sends "immediately".
pub fn encode_frame(
    root_name: &str,
    root: &Transform,
    bones: &Bones,
    time_s: f64,
    stamp: Option<f64>,
) -> Vec<u8> {
    let mut content = vec![
        OscPacket::Message(OscMessage {
            addr: "/VMC/Ext/OK".into(),
            args: vec![OscType::Int(1)],
        }),
        OscPacket::Message(OscMessage {
            addr: "/VMC/Ext/T".into(),
            args: vec![OscType::Float(time_s as f32)],
        }),
        pos_message(
            "/VMC/Ext/Root/Pos",
            root_name,
            root.translation,
            root.rotation,
        ),
    ];
    for (b, &(name, j)) in BONES.iter().enumerate() {
        let p = if j == 0 {
            bones.hips_position
        } else {
            let parent = PARENTS[j].expect("only the hips have no parent");
            tpose_rest(parent) * DVec3::from(OFFSETS_MM[j])
        };
        content.push(pos_message("/VMC/Ext/Bone/Pos", name, p, bones.local[b]));
    }
    let packet = OscPacket::Bundle(OscBundle {
        timetag: stamp.map(ntp_time).unwrap_or(OscTime {
            seconds: 0,
            fractional: 1,
        }),
        content,
    });
    rosc::encoder::encode(&packet).expect("a bundle of messages always encodes")
}

/// Why a datagram, or a part of it, was not used.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Reason {
    /// Not OSC 1.0 (truncated, bad sizes, bad padding, bad type tags).
    Malformed,
    /// Over [`MAX_DATAGRAM`] bytes, [`MAX_MESSAGES`] messages or [`MAX_DEPTH`] bundles deep.
    TooLarge,
    /// A bone name that is not one of Unity's HumanBodyBones.
    UnknownBone,
    /// NaN or infinity in a position, rotation or time.
    NotFinite,
    /// A position beyond ±[`MAX_POSITION_M`], a time beyond [`MAX_TIME_S`] or a
    /// quaternion far from unit length.
    OutOfRange,
    /// A VMC address with arguments of the wrong number or type.
    BadArguments,
    /// Bones with no `/VMC/Ext/T`: a frame needs the sender's time.
    NoTime,
    /// A frame older than the performer's latest (reordered or repeated).
    OutOfOrder,
    /// The sender's clock went back more than a second: the performer starts over.
    ClockBack,
    /// Over a second without frames, then frames again: the performer starts over.
    Gap,
    /// Over the per-performer frame rate allowed.
    RateLimited,
    /// A new sender beyond `--max-performers`.
    PerformerLimit,
    /// The pose asked for lies beyond the prediction (the last predicted frame was sent).
    BeyondHorizon,
    /// A performer silent for the drop time.
    Dropped,
    /// The model refused the history or predicted a non-finite pose (the frame was passed through).
    PredictionFailed,
    /// A frame waiting for its performer's forecast, replaced by the same
    /// performer's next frame before the forecast ran (the server was behind):
    /// the later frame is answered instead, the earlier one not at all.
    Superseded,
}

impl Reason {
    pub const ALL: [Reason; 16] = [
        Reason::Malformed,
        Reason::TooLarge,
        Reason::UnknownBone,
        Reason::NotFinite,
        Reason::OutOfRange,
        Reason::BadArguments,
        Reason::NoTime,
        Reason::OutOfOrder,
        Reason::ClockBack,
        Reason::Gap,
        Reason::RateLimited,
        Reason::PerformerLimit,
        Reason::BeyondHorizon,
        Reason::Dropped,
        Reason::PredictionFailed,
        Reason::Superseded,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Reason::Malformed => "malformed",
            Reason::TooLarge => "too_large",
            Reason::UnknownBone => "unknown_bone",
            Reason::NotFinite => "not_finite",
            Reason::OutOfRange => "out_of_range",
            Reason::BadArguments => "bad_arguments",
            Reason::NoTime => "no_time",
            Reason::OutOfOrder => "out_of_order",
            Reason::ClockBack => "clock_back",
            Reason::Gap => "gap",
            Reason::RateLimited => "rate_limited",
            Reason::PerformerLimit => "performer_limit",
            Reason::BeyondHorizon => "beyond_horizon",
            Reason::Dropped => "dropped",
            Reason::PredictionFailed => "prediction_failed",
            Reason::Superseded => "superseded",
        }
    }
}

/// What one datagram said, in Human3.6M space. Every field is checked: finite,
/// in range, quaternions normalised.
#[derive(Clone, Debug, Default)]
pub struct Datagram {
    pub time: Option<f64>,
    /// The bundle's time tag as Unix seconds (`None`: immediately, or a plain message).
    pub stamp: Option<f64>,
    pub root: Option<(String, Transform)>,
    pub bones: [Option<DQuat>; BONES.len()],
    pub hips_position: Option<DVec3>,
    pub upper_chest: Option<DQuat>,
    /// Messages refused, each with its reason and a short description.
    pub refused: Vec<(Reason, String)>,
}

impl Datagram {
    pub fn has_bones(&self) -> bool {
        self.root.is_some() || self.bones.iter().any(Option::is_some) || self.upper_chest.is_some()
    }
}

/// A name as a log line shows it: at most 40 characters, control characters escaped.
pub fn shown(s: &str) -> String {
    let mut out: String = s.chars().take(40).flat_map(char::escape_debug).collect();
    if s.chars().nth(40).is_some() {
        out.push_str("… (cut)");
    }
    out
}

/// Bundle structure checked before decoding: sizes within the datagram, at most
/// [`MAX_MESSAGES`] elements and [`MAX_DEPTH`] levels (rosc decodes nested
/// bundles by recursion, so depth is bounded here first).
fn check_structure(bytes: &[u8]) -> Result<(), Reason> {
    let mut stack: Vec<&[u8]> = vec![bytes];
    let mut elements = 0usize;
    let mut depth_of = vec![0usize];
    while let (Some(b), Some(depth)) = (stack.pop(), depth_of.pop()) {
        if !b.starts_with(b"#bundle\0") {
            continue;
        }
        if depth >= MAX_DEPTH {
            return Err(Reason::TooLarge);
        }
        if b.len() < 16 {
            return Err(Reason::Malformed);
        }
        let mut rest = &b[16..];
        while !rest.is_empty() {
            if rest.len() < 4 {
                return Err(Reason::Malformed);
            }
            let size = i32::from_be_bytes([rest[0], rest[1], rest[2], rest[3]]);
            if size < 0 || size as usize > rest.len() - 4 || size % 4 != 0 {
                return Err(Reason::Malformed);
            }
            elements += 1;
            if elements > MAX_MESSAGES {
                return Err(Reason::TooLarge);
            }
            stack.push(&rest[4..4 + size as usize]);
            depth_of.push(depth + 1);
            rest = &rest[4 + size as usize..];
        }
    }
    Ok(())
}

fn number(a: &OscType) -> Option<f64> {
    match a {
        OscType::Float(x) => Some(*x as f64),
        OscType::Double(x) => Some(*x),
        OscType::Int(x) => Some(*x as f64),
        _ => None,
    }
}

/// Name, position (Human3.6M mm) and rotation (Human3.6M, normalised) of a
/// `…/Pos` message.
fn pos_args(m: &OscMessage) -> Result<(String, DVec3, DQuat), (Reason, String)> {
    let bad = |r: Reason, what: String| Err((r, format!("{}: {what}", m.addr)));
    let (Some(OscType::String(name)), true) = (m.args.first(), m.args.len() >= 8) else {
        return bad(
            Reason::BadArguments,
            format!(
                "expected a name and 7 numbers, found {} arguments",
                m.args.len()
            ),
        );
    };
    let mut v = [0.0f64; 7];
    for (i, a) in m.args[1..8].iter().enumerate() {
        match number(a) {
            Some(x) => v[i] = x,
            None => {
                return bad(
                    Reason::BadArguments,
                    format!("{}: argument {} is not a number", shown(name), i + 2),
                )
            }
        }
    }
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return bad(
            Reason::NotFinite,
            format!("{}: argument {} is {}", shown(name), i + 2, v[i]),
        );
    }
    if let Some(i) = v[..3].iter().position(|x| x.abs() > MAX_POSITION_M) {
        return bad(
            Reason::OutOfRange,
            format!(
                "{}: position {} is beyond ±{MAX_POSITION_M} m",
                shown(name),
                v[i]
            ),
        );
    }
    let q = DQuat::from_xyzw(v[3], v[4], v[5], v[6]);
    let n = q.length();
    if !(0.5..=2.0).contains(&n) {
        return bad(
            Reason::OutOfRange,
            format!(
                "{}: quaternion of length {n} (expected a unit quaternion)",
                shown(name)
            ),
        );
    }
    Ok((
        name.clone(),
        from_unity_position(DVec3::new(v[0], v[1], v[2])),
        mirror_rotation(q / n),
    ))
}

fn message(m: &OscMessage, out: &mut Datagram) {
    match m.addr.as_str() {
        "/VMC/Ext/T" => match m.args.first().and_then(number) {
            Some(t) if !t.is_finite() => out
                .refused
                .push((Reason::NotFinite, format!("/VMC/Ext/T: time is {t}"))),
            Some(t) if t.abs() > MAX_TIME_S => out.refused.push((
                Reason::OutOfRange,
                format!("/VMC/Ext/T: time {t} is beyond ±{MAX_TIME_S} s"),
            )),
            Some(t) => out.time = Some(t),
            None => out.refused.push((
                Reason::BadArguments,
                "/VMC/Ext/T: expected one number (seconds)".into(),
            )),
        },
        "/VMC/Ext/Root/Pos" => match pos_args(m) {
            Ok((name, p, q)) => {
                out.root = Some((
                    name,
                    Transform {
                        rotation: q,
                        translation: p,
                    },
                ))
            }
            Err(e) => out.refused.push(e),
        },
        "/VMC/Ext/Bone/Pos" => match pos_args(m) {
            Ok((name, p, q)) => {
                if let Some(b) = bone_index(&name) {
                    out.bones[b] = Some(q);
                    if b == 0 {
                        out.hips_position = Some(p);
                    }
                } else if name == "UpperChest" {
                    out.upper_chest = Some(q);
                } else if !HUMAN_BODY_BONES.contains(&name.as_str()) {
                    out.refused.push((
                        Reason::UnknownBone,
                        format!(
                            "/VMC/Ext/Bone/Pos: `{}` is not a HumanBodyBones name",
                            shown(&name)
                        ),
                    ));
                }
                // Fingers, eyes and jaw have no Human3.6M joint: not used.
            }
            Err(e) => out.refused.push(e),
        },
        // OK, blend shapes, cameras, trackers: not needed here.
        _ => {}
    }
}

/// Decode one datagram. A datagram that is not OSC at all is an `Err`; refused
/// messages inside an accepted one are listed in [`Datagram::refused`].
pub fn decode(bytes: &[u8]) -> Result<Datagram, (Reason, String)> {
    if bytes.len() > MAX_DATAGRAM {
        return Err((
            Reason::TooLarge,
            format!("{} bytes, more than {MAX_DATAGRAM}", bytes.len()),
        ));
    }
    check_structure(bytes).map_err(|r| {
        (
            r,
            match r {
                Reason::TooLarge => format!(
                    "more than {MAX_MESSAGES} messages or bundles nested more than {MAX_DEPTH} deep"
                ),
                _ => "bundle element sizes do not add up to the datagram".into(),
            },
        )
    })?;
    let (_, packet) = rosc::decoder::decode_udp(bytes)
        .map_err(|e| (Reason::Malformed, format!("not OSC 1.0: {e}")))?;
    let mut out = Datagram::default();
    if let OscPacket::Bundle(b) = &packet {
        out.stamp = unix_time(b.timetag);
    }
    let mut stack = vec![&packet];
    while let Some(p) = stack.pop() {
        match p {
            OscPacket::Message(m) => message(m, &mut out),
            OscPacket::Bundle(b) => stack.extend(b.content.iter().rev()),
        }
    }
    Ok(out)
}

/// A performer's bones as they stand: every update merged, missing bones kept.
#[derive(Clone, Debug)]
pub struct BoneState {
    pub root_name: String,
    pub root: Transform,
    pub bones: Bones,
    upper_chest: DQuat,
}

impl Default for BoneState {
    fn default() -> Self {
        BoneState {
            root_name: "root".into(),
            root: Transform::IDENTITY,
            bones: Bones::REST,
            upper_chest: DQuat::IDENTITY,
        }
    }
}

impl BoneState {
    pub fn merge(&mut self, d: &Datagram) {
        if let Some((name, root)) = &d.root {
            self.root_name.clone_from(name);
            self.root = *root;
        }
        for (b, q) in d.bones.iter().enumerate() {
            if let Some(q) = q {
                self.bones.local[b] = *q;
            }
        }
        if let Some(p) = d.hips_position {
            self.bones.hips_position = p;
        }
        if let Some(q) = d.upper_chest {
            self.upper_chest = q;
        }
    }

    /// The frame on the Human3.6M skeleton, in the world (root applied). An
    /// UpperChest, which Human3.6M lacks, is folded into the chest.
    pub fn world_frame(&self) -> SkeletalFrame {
        let mut bones = self.bones;
        let chest = bone_index("Chest").expect("Chest is a carried bone");
        bones.local[chest] = (bones.local[chest] * self.upper_chest).normalize();
        in_world(&self.root, &bones.to_skeletal())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bone_names_are_human_body_bones_and_drive_every_rotating_joint() {
        for (name, j) in BONES {
            assert!(HUMAN_BODY_BONES.contains(&name), "{name}");
            assert!(motion::skeleton::has_children(j));
        }
        // Every other joint with a child has no offset to it: its rotation moves nothing.
        for j in 0..NUM_JOINTS {
            if BONES.iter().all(|&(_, b)| b != j) {
                for c in motion::skeleton::children(j) {
                    assert_eq!(DVec3::from(OFFSETS_MM[c]).length(), 0.0, "joint {j}");
                }
            }
        }
    }

    #[test]
    fn tpose_rest_puts_the_arms_out_to_the_sides_in_unity_axes() {
        let rest = Bones::REST.to_skeletal().positions();
        // Human3.6M's left wrist lies at +x of the chest; in Unity at −x (the
        // avatar's left), at shoulder height.
        let (chest, wrist) = (rest[12], rest[19]);
        assert!(wrist.x - chest.x > 600.0, "{wrist:?}");
        assert!((wrist.y - rest[17].y).abs() < 1e-9);
        assert!(to_unity_position(wrist).x < -0.6);
        let right = rest[27];
        assert!(right.x - chest.x < -600.0 && to_unity_position(right).x > 0.6);
    }

    #[test]
    fn structure_checks_bound_depth_and_count() {
        // Bundles nested 100 deep.
        let mut p = OscPacket::Message(OscMessage {
            addr: "/a".into(),
            args: vec![],
        });
        for _ in 0..100 {
            p = OscPacket::Bundle(OscBundle {
                timetag: OscTime {
                    seconds: 0,
                    fractional: 1,
                },
                content: vec![p],
            });
        }
        let bytes = rosc::encoder::encode(&p).unwrap();
        assert_eq!(decode(&bytes).unwrap_err().0, Reason::TooLarge);
        assert_eq!(
            decode(&bytes[..bytes.len() - 3]).unwrap_err().0,
            Reason::Malformed
        );
    }
}
