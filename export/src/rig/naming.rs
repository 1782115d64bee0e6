//! Joint roles from the names real exporters write: prefixes dropped, the side
//! read from its marker, the rest matched against keywords (see [`super`]).

/// Which body part a joint starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    Pelvis,
    Spine,
    Neck,
    Head,
    Clavicle,
    UpperArm,
    Forearm,
    Hand,
    Finger,
    /// The short bone from the pelvis centre to a hip (CMU `LHipJoint`).
    HipBone,
    Thigh,
    Shin,
    Foot,
    Toe,
    Other,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    Left,
    Right,
    Centre,
}

/// The sided bones of CMU's ASF skeleton, without their side letter.
const ASF_BONES: [&str; 12] = [
    "hipjoint", "femur", "tibia", "foot", "toes", "clavicle", "humerus", "radius", "wrist", "hand",
    "fingers", "thumb",
];

/// The side marker of a name and the name without it (lower case, no separators).
pub(crate) fn split_side(raw: &str) -> (Side, String) {
    // Drop namespace prefixes (`mixamorig:`, `Armature|`) and Rigify layer prefixes.
    let base = raw.rsplit([':', '|']).next().unwrap_or(raw);
    let base = ["DEF-", "ORG-", "MCH-", "Bip01 ", "Bip001 "]
        .iter()
        .fold(base, |s, p| s.strip_prefix(p).unwrap_or(s));
    let lower = base.to_ascii_lowercase();
    let tokens: Vec<&str> = lower
        .split([' ', '_', '.', '-'])
        .filter(|t| !t.is_empty())
        .collect();
    let join = |skip: &dyn Fn(usize, &str) -> bool| -> String {
        tokens
            .iter()
            .enumerate()
            .filter(|(i, t)| !skip(*i, t))
            .map(|(_, t)| *t)
            .collect()
    };
    let side_of = |t: &str| match t {
        "l" | "left" => Some(Side::Left),
        "r" | "right" => Some(Side::Right),
        _ => None,
    };
    // A whole token: `thigh.L`, `L_Thigh`, `Bip01 L Thigh`.
    if let Some((i, s)) = tokens
        .iter()
        .enumerate()
        .find_map(|(i, t)| side_of(t).map(|s| (i, s)))
    {
        if tokens.len() > 1 {
            return (s, join(&|k, _| k == i));
        }
    }
    let flat: String = tokens.concat();
    for (word, side) in [("left", Side::Left), ("right", Side::Right)] {
        if let Some(rest) = flat.strip_prefix(word) {
            return (side, rest.to_string());
        }
        if let Some(rest) = flat.strip_suffix(word) {
            return (side, rest.to_string());
        }
    }
    // CMU's ASF names: a lower-case side letter before a bone word (`lfemur`,
    // `rhumerus`, `lhipjoint`); `lowerback` and `lowerneck` are no side.
    for (letter, side) in [('l', Side::Left), ('r', Side::Right)] {
        if let Some(rest) = flat.strip_prefix(letter) {
            if ASF_BONES.contains(&rest) {
                return (side, rest.to_string());
            }
        }
    }
    // CMU style: `lShldr`, `LHipJoint`, `rThigh` (a side letter, then an upper-case letter).
    let b = base.as_bytes();
    if b.len() >= 2 && b[1].is_ascii_uppercase() {
        match b[0] {
            b'l' | b'L' => return (Side::Left, flat[1..].to_string()),
            b'r' | b'R' => return (Side::Right, flat[1..].to_string()),
            _ => {}
        }
    }
    (Side::Centre, flat)
}

/// The role a name says, before structural corrections.
pub(super) fn role_of_name(s: &str, side: Side) -> Role {
    let has = |w: &[&str]| w.iter().any(|k| s.contains(k));
    if has(&[
        "thumb", "index", "middle", "ring", "pinky", "little", "finger", "carpal",
    ]) {
        return Role::Finger;
    }
    if has(&["toe"]) {
        return Role::Toe;
    }
    if has(&["hipjoint", "buttock"]) {
        return Role::HipBone;
    }
    if has(&["hand", "wrist", "palm"]) {
        return Role::Hand;
    }
    if has(&["forearm", "lowerarm", "lowarm", "elbow", "radius"]) {
        return Role::Forearm;
    }
    if has(&["collar", "clavicle"]) {
        return Role::Clavicle;
    }
    if has(&["shoulder"]) {
        // Corrected to the upper arm when the rig also has a collar bone.
        return Role::Clavicle;
    }
    if has(&["upperarm", "uparm", "shldr", "humerus", "arm"]) {
        return Role::UpperArm;
    }
    if has(&["upleg", "upperleg", "thigh", "femur"]) {
        return Role::Thigh;
    }
    if side != Side::Centre && has(&["hip"]) {
        return Role::Thigh;
    }
    if has(&["shin", "calf", "knee", "lowerleg", "lowleg", "tibia", "leg"]) {
        return Role::Shin;
    }
    if has(&["foot", "ankle"]) {
        return Role::Foot;
    }
    if has(&["neck"]) {
        return Role::Neck;
    }
    if has(&["headtop", "headend", "headsite", "headnub"]) {
        return Role::Other;
    }
    if has(&["head"]) {
        return Role::Head;
    }
    if has(&["hips", "hip", "pelvis"]) {
        return Role::Pelvis;
    }
    if has(&[
        "spine", "chest", "abdomen", "back", "torso", "waist", "thorax",
    ]) {
        return Role::Spine;
    }
    Role::Other
}
