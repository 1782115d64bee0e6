//! The 32-joint Human3.6M skeleton of the exponential-map release (lengths in mm).
//!
//! Constants mirror the data's fact sheet; a test checks them against the JSON.

/// Number of joints in the skeleton.
pub const NUM_JOINTS: usize = 32;
/// Columns per frame in the exponential-map text format: 3 root translation change,
/// 3 root rotation change, then 31 joints × 3 exponential-map components.
pub const COLUMNS: usize = 99;
/// Capture rate of the release.
pub const FRAME_RATE_HZ: f64 = 50.0;

/// Joint names, index = joint id.
pub const JOINT_NAMES: [&str; NUM_JOINTS] = [
    "Hips",
    "RightUpLeg",
    "RightLeg",
    "RightFoot",
    "RightToeBase",
    "RightToeSite",
    "LeftUpLeg",
    "LeftLeg",
    "LeftFoot",
    "LeftToeBase",
    "LeftToeSite",
    "Spine",
    "Spine1",
    "Neck",
    "Head",
    "HeadSite",
    "LeftShoulder",
    "LeftArm",
    "LeftForeArm",
    "LeftHand",
    "LeftHandThumb",
    "LeftThumbSite",
    "LeftWristEnd",
    "LeftWristSite",
    "RightShoulder",
    "RightArm",
    "RightForeArm",
    "RightHand",
    "RightHandThumb",
    "RightThumbSite",
    "RightWristEnd",
    "RightWristSite",
];

/// Parent of each joint (`None` for the root).
pub const PARENTS: [Option<usize>; NUM_JOINTS] = [
    None,
    Some(0),
    Some(1),
    Some(2),
    Some(3),
    Some(4),
    Some(0),
    Some(6),
    Some(7),
    Some(8),
    Some(9),
    Some(0),
    Some(11),
    Some(12),
    Some(13),
    Some(14),
    Some(12),
    Some(16),
    Some(17),
    Some(18),
    Some(19),
    Some(20),
    Some(19),
    Some(22),
    Some(12),
    Some(24),
    Some(25),
    Some(26),
    Some(27),
    Some(28),
    Some(27),
    Some(30),
];

/// Offset of each joint from its parent, in mm, in the parent's frame.
pub const OFFSETS_MM: [[f64; 3]; NUM_JOINTS] = [
    [0.0, 0.0, 0.0],
    [-132.948591, 0.0, 0.0],
    [0.0, -442.894612, 0.0],
    [0.0, -454.206447, 0.0],
    [0.0, 0.0, 162.767078],
    [0.0, 0.0, 74.999437],
    [132.948826, 0.0, 0.0],
    [0.0, -442.894413, 0.0],
    [0.0, -454.20659, 0.0],
    [0.0, 0.0, 162.767426],
    [0.0, 0.0, 74.999948],
    [0.0, 0.1, 0.0],
    [0.0, 233.383263, 0.0],
    [0.0, 257.077681, 0.0],
    [0.0, 121.134938, 0.0],
    [0.0, 115.002227, 0.0],
    [0.0, 257.077681, 0.0],
    [0.0, 151.034226, 0.0],
    [0.0, 278.882773, 0.0],
    [0.0, 251.733451, 0.0],
    [0.0, 0.0, 0.0],
    [0.0, 0.0, 99.999627],
    [0.0, 100.000188, 0.0],
    [0.0, 0.0, 0.0],
    [0.0, 257.077681, 0.0],
    [0.0, 151.031437, 0.0],
    [0.0, 278.892924, 0.0],
    [0.0, 251.72868, 0.0],
    [0.0, 0.0, 0.0],
    [0.0, 0.0, 99.999888],
    [0.0, 137.499922, 0.0],
    [0.0, 0.0, 0.0],
];

/// The 22 joints whose xyz (66 values) are the model's input and output.
pub const JOINTS_USED_22: [usize; 22] = [
    2, 3, 4, 5, 7, 8, 9, 10, 12, 13, 14, 15, 17, 18, 19, 21, 22, 25, 26, 27, 29, 30,
];

/// Joints the benchmark ignores (fixed or coinciding with another joint).
pub const JOINTS_IGNORED: [usize; 10] = [0, 1, 6, 11, 16, 20, 23, 24, 28, 31];

/// After prediction, joint `.0` takes the position of joint `.1` (they coincide).
pub const JOINTS_COPIED: [(usize, usize); 6] =
    [(16, 13), (20, 19), (23, 22), (24, 13), (28, 27), (31, 30)];

/// Subjects of the benchmark split.
pub const TRAIN_SUBJECTS: [u32; 5] = [1, 6, 7, 8, 9];
pub const VALIDATION_SUBJECTS: [u32; 1] = [11];
pub const TEST_SUBJECTS: [u32; 1] = [5];
/// All subjects of the walking release.
pub const ALL_SUBJECTS: [u32; 7] = [1, 5, 6, 7, 8, 9, 11];
/// Actions of the benchmark.
pub const ACTIONS: [&str; 2] = ["walking", "walkingtogether"];
/// Index of the right foot (ankle) joint.
pub const RIGHT_FOOT: usize = 3;
/// Index of the right toe joint.
pub const RIGHT_TOE: usize = 4;
/// Index of the left foot (ankle) joint.
pub const LEFT_FOOT: usize = 8;

/// Children of each joint, in index order.
pub fn children(joint: usize) -> Vec<usize> {
    (0..NUM_JOINTS)
        .filter(|&j| PARENTS[j] == Some(joint))
        .collect()
}

/// Joints whose rotation moves something: every joint with a child. Leaves (the
/// `…Site` joints) carry no rotation in BVH (End Site) or glTF animations.
pub fn has_children(joint: usize) -> bool {
    PARENTS.contains(&Some(joint))
}

/// Joint id by name.
pub fn joint_index(name: &str) -> Option<usize> {
    JOINT_NAMES.iter().position(|n| *n == name)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The constants must match the data's fact sheet when it is available.
    #[test]
    fn constants_match_fact_sheet() {
        let Some(path) = testkit::skeleton_json() else {
            return;
        };
        let text = std::fs::read_to_string(&path).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["columns_per_frame"].as_u64().unwrap() as usize, COLUMNS);
        assert_eq!(v["frame_rate_hz"].as_f64().unwrap(), FRAME_RATE_HZ);
        let names: Vec<&str> = v["joint_names"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_str().unwrap())
            .collect();
        assert_eq!(names, JOINT_NAMES);
        for (j, p) in v["parents"].as_array().unwrap().iter().enumerate() {
            let p = p.as_i64().unwrap();
            assert_eq!(PARENTS[j], if p < 0 { None } else { Some(p as usize) });
        }
        for (j, o) in v["offsets_mm"].as_array().unwrap().iter().enumerate() {
            for k in 0..3 {
                assert_eq!(
                    o[k].as_f64().unwrap(),
                    OFFSETS_MM[j][k],
                    "joint {j} axis {k}"
                );
            }
        }
        let b = &v["benchmark"];
        let used: Vec<usize> = b["joints_used_22"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as usize)
            .collect();
        assert_eq!(used, JOINTS_USED_22);
        let ignored: Vec<usize> = b["joints_ignored"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as usize)
            .collect();
        assert_eq!(ignored, JOINTS_IGNORED);
        let copied = b["joints_copied_after_prediction"].as_object().unwrap();
        assert_eq!(copied.len(), JOINTS_COPIED.len());
        for (k, src) in JOINTS_COPIED {
            assert_eq!(copied[&k.to_string()].as_u64().unwrap() as usize, src);
        }
        assert_eq!(JOINT_NAMES[RIGHT_FOOT], "RightFoot");
        assert_eq!(JOINT_NAMES[RIGHT_TOE], "RightToeBase");
        assert_eq!(JOINT_NAMES[LEFT_FOOT], "LeftFoot");
    }

    #[test]
    fn parents_precede_children() {
        for (j, p) in PARENTS.iter().enumerate().skip(1) {
            assert!(p.unwrap() < j);
        }
        assert!(PARENTS[0].is_none());
    }
}
