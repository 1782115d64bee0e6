//! A second, independent reading of the BVH files we write: the `bvh_anim`
//! crate's parser, and forward kinematics over its data written here (channels
//! in listed order, column vectors, position channels replacing the offset's
//! component as Blender reads them), so the exporters' files are checked by a
//! reader that shares no code with ours.

use glam::{DMat3, DVec3};
use std::collections::BTreeMap;
use std::path::Path;

/// World positions (file units) of every joint and End Site of every frame, by
/// name; an End Site is named `"<joint> End Site"`.
pub struct BvhAnimPositions {
    pub frame_time: f64,
    pub frames: Vec<BTreeMap<String, DVec3>>,
}

/// Parse `path` with `bvh_anim` and run its hierarchy. Values pass through the
/// crate's `f32`, so positions agree with an `f64` reader to about 1e-4 of the
/// figure's size, not to the file's last digit.
pub fn bvh_anim_positions(path: &Path) -> Result<BvhAnimPositions, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let bvh = bvh_anim::from_bytes(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
    let vec = |v: &mint::Vector3<f32>| DVec3::new(v.x as f64, v.y as f64, v.z as f64);
    let joints: Vec<_> = bvh.joints().map(|j| j.data().clone()).collect();
    let mut frames = Vec::with_capacity(bvh.num_frames());
    for frame in bvh.frames() {
        let mut world: Vec<(DMat3, DVec3)> = Vec::with_capacity(joints.len());
        let mut named = BTreeMap::new();
        for data in &joints {
            let mut t = vec(data.offset());
            let mut replaced = [false; 3];
            let mut r = DMat3::IDENTITY;
            for c in data.channels() {
                let v = frame[c] as f64;
                use bvh_anim::ChannelType::*;
                match c.channel_type() {
                    PositionX | PositionY | PositionZ => {
                        let a = match c.channel_type() {
                            PositionX => 0,
                            PositionY => 1,
                            _ => 2,
                        };
                        if !replaced[a] {
                            t[a] = 0.0;
                            replaced[a] = true;
                        }
                        t[a] += v;
                    }
                    RotationX => r *= DMat3::from_rotation_x(v.to_radians()),
                    RotationY => r *= DMat3::from_rotation_y(v.to_radians()),
                    RotationZ => r *= DMat3::from_rotation_z(v.to_radians()),
                }
            }
            let w = match data.parent_index() {
                None => (r, t),
                Some(p) => {
                    let (pr, pp) = world[p];
                    (pr * r, pp + pr * t)
                }
            };
            world.push(w);
            let name = String::from_utf8_lossy(data.name().as_ref()).into_owned();
            if let Some(end) = data.end_site() {
                named.insert(format!("{name} End Site"), w.1 + w.0 * vec(end));
            }
            named.insert(name, w.1);
        }
        frames.push(named);
    }
    Ok(BvhAnimPositions {
        frame_time: bvh.frame_time().as_secs_f64(),
        frames,
    })
}

/// The largest distance between `bvh_anim`'s positions and `ours` (per frame,
/// `(name, position)` for every joint and End Site); an error when the frame
/// counts differ or a name is missing on either side.
pub fn max_difference(
    theirs: &BvhAnimPositions,
    ours: &[Vec<(String, DVec3)>],
) -> Result<f64, String> {
    if theirs.frames.len() != ours.len() {
        return Err(format!(
            "bvh_anim reads {} frames, ours {}",
            theirs.frames.len(),
            ours.len()
        ));
    }
    let mut worst = 0.0f64;
    for (f, (t, o)) in theirs.frames.iter().zip(ours).enumerate() {
        if t.len() != o.len() {
            return Err(format!(
                "frame {f}: bvh_anim has {} joints and End Sites, ours {}",
                t.len(),
                o.len()
            ));
        }
        for (name, p) in o {
            let q = t
                .get(name)
                .ok_or_else(|| format!("frame {f}: bvh_anim has no joint {name:?}"))?;
            worst = worst.max(p.distance(*q));
        }
    }
    Ok(worst)
}
