//! Whole sequences: ground truth from the exponential maps, predictions from joint
//! positions, rolling predictions over a sequence, and writing the files.

use crate::check::{compare, Comparison};
use crate::skeletal::{from_motion, SkeletalMotion};
use motion::fk::Pose;
use motion::Motion;
use std::path::{Path, PathBuf};

/// Output formats.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Format {
    Bvh,
    Glb,
}

impl Format {
    pub fn extension(self) -> &'static str {
        match self {
            Format::Bvh => "bvh",
            Format::Glb => "glb",
        }
    }
}

impl std::str::FromStr for Format {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "bvh" => Ok(Format::Bvh),
            "glb" | "gltf" => Ok(Format::Glb),
            other => Err(format!(
                "unknown export format {other:?} (expected bvh or glb)"
            )),
        }
    }
}

/// Write `motion` as `<stem>.<ext>` for every format, each file atomically.
/// Returns the paths written.
pub(crate) fn write_files(
    motion: &SkeletalMotion,
    stem: &Path,
    formats: &[Format],
) -> std::io::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for &f in formats {
        let path = stem.with_extension(f.extension());
        match f {
            Format::Bvh => crate::bvh::write_bvh(&path, motion)?,
            Format::Glb => crate::gltf::write_glb(&path, motion)?,
        }
        out.push(path);
    }
    Ok(out)
}

/// Ground truth of a 50 Hz motion at every `every`-th frame (2: the protocol's
/// 25 Hz), root trajectory kept or zeroed; see [`crate::skeletal::from_motion`].
pub fn export_ground_truth(
    motion: &Motion,
    every: usize,
    keep_root: bool,
    stem: &Path,
    formats: &[Format],
) -> anyhow::Result<(SkeletalMotion, Vec<PathBuf>)> {
    anyhow::ensure!(
        !motion.is_empty(),
        "{}: no frames to export",
        stem.display()
    );
    let s = from_motion(motion, every, keep_root);
    let files = write_files(&s, stem, formats)?;
    Ok((s, files))
}

/// A prediction turned into rotations, and how far the skeleton's FK of those
/// rotations is from the predicted positions (bone lengths are fixed).
#[derive(Clone, Debug)]
pub struct SolvedPrediction {
    pub motion: SkeletalMotion,
    pub fit: Comparison,
}

/// Rotations for predicted joint positions (mm), `frame_time` seconds apart
/// (0.04 at the model's 25 Hz). Nothing is written when a position is not finite.
pub(crate) fn solve_prediction(
    poses: &[Pose],
    frame_time: f64,
    source_name: &str,
) -> anyhow::Result<SolvedPrediction> {
    let motion = crate::ik::solve(poses, frame_time, source_name)?;
    let fit = compare(&motion.positions(), poses);
    Ok(SolvedPrediction { motion, fit })
}

/// [`solve_prediction`], then write the files.
pub fn export_prediction(
    poses: &[Pose],
    frame_time: f64,
    stem: &Path,
    formats: &[Format],
) -> anyhow::Result<(SolvedPrediction, Vec<PathBuf>)> {
    let solved = solve_prediction(poses, frame_time, &stem.display().to_string())?;
    let files = write_files(&solved.motion, stem, formats)?;
    Ok((solved, files))
}

/// A prediction as long as the observed sequence, frame for frame.
#[derive(Clone, Debug)]
pub struct RollingPrediction {
    pub poses: Vec<Pose>,
    /// Per frame: 0 where the frame is ground truth copied (not enough history),
    /// else how many frames ahead of the last observed frame it was predicted (1..=future).
    pub horizon: Vec<usize>,
}

/// Rolling predictions over a whole sequence: the sequence is cut into blocks of
/// `future` frames from frame `history` on; each block is predicted from the
/// `history` observed frames before it (ground truth), the last block truncated to
/// the sequence. The first `history` frames have no prediction and are the ground
/// truth copied (`horizon` 0).
pub fn rolling_prediction(
    observed: &[Pose],
    history: usize,
    future: usize,
    mut predict: impl FnMut(&[Pose]) -> anyhow::Result<Vec<Pose>>,
) -> anyhow::Result<RollingPrediction> {
    anyhow::ensure!(future > 0, "the predictor predicts no frames");
    let n = observed.len();
    let mut poses = observed[..history.min(n)].to_vec();
    let mut horizon = vec![0; poses.len()];
    let mut start = history;
    while start < n {
        let pred = predict(&observed[start - history..start])?;
        anyhow::ensure!(
            pred.len() >= future.min(n - start),
            "the predictor returned {} frames, expected {future}",
            pred.len()
        );
        for (k, p) in pred.into_iter().take(future.min(n - start)).enumerate() {
            poses.push(p);
            horizon.push(k + 1);
        }
        start += future;
    }
    Ok(RollingPrediction { poses, horizon })
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;
    use motion::skeleton::NUM_JOINTS;

    fn pose(v: f64) -> Pose {
        [DVec3::splat(v); NUM_JOINTS]
    }

    #[test]
    fn rolling_prediction_is_aligned_and_as_long() {
        let obs: Vec<Pose> = (0..27).map(|i| pose(i as f64)).collect();
        // A predictor that knows the future exactly: the result must equal the input.
        let r = rolling_prediction(&obs, 5, 10, |h| {
            let last = h.last().unwrap()[0].x;
            Ok((1..=10).map(|k| pose(last + k as f64)).collect())
        })
        .unwrap();
        assert_eq!(r.poses.len(), obs.len());
        for (a, b) in r.poses.iter().zip(&obs) {
            assert_eq!(a[0], b[0]);
        }
        assert_eq!(&r.horizon[..7], &[0, 0, 0, 0, 0, 1, 2]);
        assert_eq!(r.horizon[15], 1);
        assert_eq!(*r.horizon.last().unwrap(), 2);
        // A short history: every call sees exactly `history` frames.
        let mut calls = 0;
        rolling_prediction(&obs, 5, 10, |h| {
            assert_eq!(h.len(), 5);
            calls += 1;
            Ok(vec![pose(0.0); 10])
        })
        .unwrap();
        assert_eq!(calls, 3);
    }

    #[test]
    fn short_predictions_are_an_error() {
        let obs: Vec<Pose> = (0..20).map(|i| pose(i as f64)).collect();
        let e = rolling_prediction(&obs, 5, 10, |_| Ok(vec![pose(0.0); 3])).unwrap_err();
        assert!(e.to_string().contains("returned 3 frames"));
    }

    #[test]
    fn formats_parse() {
        assert_eq!("BVH".parse::<Format>().unwrap(), Format::Bvh);
        assert!("fbx".parse::<Format>().is_err());
    }
}
