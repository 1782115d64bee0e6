//! The periodic time warp ("retiming", paper §3.1).
//!
//! For anchors `a_0 < a_1 < … < a_C` and period `P`, output frame `k` lies in cycle
//! `c = ⌊k/P⌋` at phase `φ = k/P − c` and samples the source at
//! `t = a_c + φ·(a_{c+1} − a_c)`, so every cycle lasts exactly `P` output frames and
//! output frame `c·P` is source frame `a_c`. Fractional `t` is sampled by slerp of
//! every joint's local rotation (shortest arc) and, for the root, slerp of the
//! integrated global heading and lerp of the integrated global position — never of
//! the stored per-frame changes, which would make a slowed-down cycle walk farther.
//! The warped trajectory is re-encoded as changes; output frame 0 holds the change
//! from the identity to the first pose, so the output keeps the source's global
//! placement.

use crate::anchors::{self, DetectOptions, RepairOptions};
use crate::manifest::{RetimeManifest, RetimedSequence};
use glam::{DQuat, DVec3};
use motion::atomic::StagingDir;
use motion::dataset::{discover, SequenceId};
use motion::error::DataError;
use motion::fk::{root_delta, root_trajectory, RootPose};
use motion::format::{Frame, Motion};
use motion::manifest::{sha256_hex, MANIFEST_FILE};
use motion::rotation::{expmap_to_quat, matrix_to_quat, quat_to_expmap, quat_to_matrix, slerp};
use motion::skeleton::{COLUMNS, NUM_JOINTS};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// How the requested period is turned into the output period.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PeriodRounding {
    /// To the nearest even number of 50 Hz frames (half-way rounds up), so that the
    /// period at the model's 25 Hz is a whole number of frames: 72.5 → 72, 75 → 76.
    Even,
    /// Keep the period as requested (fractional periods are warped exactly).
    None,
}

impl PeriodRounding {
    pub fn apply(self, period: f64) -> f64 {
        match self {
            PeriodRounding::Even => ((period / 2.0).round() * 2.0).max(2.0),
            PeriodRounding::None => period,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            PeriodRounding::Even => "even",
            PeriodRounding::None => "none",
        }
    }
}

impl std::str::FromStr for PeriodRounding {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "even" => Ok(PeriodRounding::Even),
            "none" => Ok(PeriodRounding::None),
            _ => Err(format!(
                "unknown period rounding {s:?} (expected even or none)"
            )),
        }
    }
}

/// Per-frame quantities the warp interpolates.
struct Samples {
    joints: Vec<[DQuat; NUM_JOINTS]>,
    root: Vec<(DQuat, DVec3)>,
}

fn samples(motion: &Motion) -> Samples {
    let traj = root_trajectory(motion);
    let joints = motion
        .frames
        .iter()
        .map(|f| {
            let mut q = [DQuat::IDENTITY; NUM_JOINTS];
            for (j, qj) in q.iter_mut().enumerate().skip(1) {
                let c = 3 + 3 * j;
                *qj = expmap_to_quat(DVec3::new(f[c], f[c + 1], f[c + 2]));
            }
            q
        })
        .collect();
    let root = traj
        .iter()
        .map(|p| (matrix_to_quat(p.rotation), p.translation))
        .collect();
    Samples { joints, root }
}

/// Number of output frames for `cycles` cycles of `period` frames (the last anchor included).
pub fn output_frames(cycles: usize, period: f64) -> usize {
    (cycles as f64 * period + 1e-9).floor() as usize + 1
}

/// The source time sampled by output frame `k`.
pub fn source_time(k: usize, anchors: &[usize], period: f64) -> f64 {
    let cycles = anchors.len() - 1;
    let x = k as f64 / period;
    let c = (x.floor() as usize).min(cycles - 1);
    let phase = x - c as f64;
    anchors[c] as f64 + phase * (anchors[c + 1] - anchors[c]) as f64
}

/// Warp `motion` so that each cycle between consecutive `anchors` lasts `period` frames.
pub fn warp(motion: &Motion, anchors: &[usize], period: f64) -> Motion {
    assert!(anchors.len() >= 2, "the warp needs at least two anchors");
    assert!(period > 0.0);
    assert!(*anchors.last().unwrap() < motion.len());
    let s = samples(motion);
    let n_out = output_frames(anchors.len() - 1, period);
    let last = motion.len() - 1;
    let mut prev = RootPose::IDENTITY;
    let mut frames = Vec::with_capacity(n_out);
    for k in 0..n_out {
        let t = source_time(k, anchors, period);
        let i = (t.floor() as usize).min(last);
        let u = if i == last { 0.0 } else { t - i as f64 };
        let i1 = (i + 1).min(last);
        let mut f: Frame = [0.0; COLUMNS];
        for j in 1..NUM_JOINTS {
            let q = if u == 0.0 {
                s.joints[i][j]
            } else {
                slerp(s.joints[i][j], s.joints[i1][j], u)
            };
            let r = quat_to_expmap(q);
            f[3 + 3 * j..6 + 3 * j].copy_from_slice(&r.to_array());
        }
        let (qa, ta) = s.root[i];
        let (qb, tb) = s.root[i1];
        let cur = RootPose {
            rotation: quat_to_matrix(if u == 0.0 { qa } else { slerp(qa, qb, u) }),
            translation: ta.lerp(tb, u),
        };
        let (d, r) = root_delta(&prev, &cur);
        f[0..3].copy_from_slice(&d.to_array());
        f[3..6].copy_from_slice(&r.to_array());
        prev = cur;
        frames.push(f);
    }
    Motion { frames }
}

/// Where the anchors come from.
#[derive(Clone, Debug)]
pub enum AnchorSource {
    Csv(PathBuf),
    Detect,
}

/// Options of [`retime_dataset`].
#[derive(Clone, Debug)]
pub struct RetimeOptions {
    pub anchors: AnchorSource,
    pub rounding: PeriodRounding,
    /// Treat repeated anchors as errors instead of repairing them.
    pub strict: bool,
    pub repair: RepairOptions,
    pub detect: DetectOptions,
}

impl Default for RetimeOptions {
    fn default() -> Self {
        RetimeOptions {
            anchors: AnchorSource::Detect,
            rounding: PeriodRounding::Even,
            strict: false,
            repair: RepairOptions::default(),
            detect: DetectOptions::default(),
        }
    }
}

/// Retime one sequence that has been read already.
pub fn retime_sequence(
    id: &SequenceId,
    source: &Path,
    bytes: &[u8],
    motion: &Motion,
    annotated: Option<(&anchors::AnnotatedSequence, &Path)>,
    opts: &RetimeOptions,
) -> Result<(RetimedSequence, Motion), DataError> {
    let landings = anchors::detect(motion, opts.detect);
    let mut end_marker = None;
    let (input, requested) = match annotated {
        Some((entry, csv)) => {
            let (entry, end) = anchors::strip_end_marker(entry, motion.len());
            end_marker = end;
            anchors::validate(&entry, motion.len(), csv, opts.strict)?;
            // A period far from the anchors' own spacing is a typo: retiming to
            // it would squeeze or stretch every cycle by that factor.
            if entry.anchors.len() >= 3 {
                let spacing = anchors::median_cycle(&entry.anchors);
                let ratio = entry.period / spacing;
                if !(0.5..=2.0).contains(&ratio) {
                    return Err(DataError::field(
                        csv,
                        entry.line,
                        "Period",
                        format!(
                            "{} gives period {}, but its anchors are a median {spacing} frames apart (more than a factor 2 from it)",
                            entry.id.csv_name(),
                            entry.period
                        ),
                    ));
                }
            }
            (entry.anchors.clone(), entry.period)
        }
        None => {
            let m = anchors::median_cycle(&landings);
            (landings.clone(), m)
        }
    };
    let mut repaired = anchors::repair(&input, &landings, opts.repair);
    if let Some(c) = end_marker {
        repaired.corrections.insert(0, c);
    }
    if repaired.anchors.len() < 2 {
        return Err(DataError::invalid(
            source,
            format!(
                "{id}: only {} usable anchor(s); at least two right-foot placements are needed",
                repaired.anchors.len()
            ),
        ));
    }
    if requested <= 0.0 || !requested.is_finite() {
        return Err(DataError::invalid(
            source,
            format!("{id}: no period could be estimated"),
        ));
    }
    if requested > anchors::MAX_PERIOD {
        return Err(DataError::invalid(
            source,
            format!(
                "{id}: period {requested} is beyond {} frames",
                anchors::MAX_PERIOD
            ),
        ));
    }
    let period = opts.rounding.apply(requested);
    if period < crate::manifest::MIN_PERIOD {
        return Err(DataError::invalid(
            source,
            format!(
                "{id}: period {period} is shorter than {} frames at 50 Hz (one frame at the model's 25 Hz)",
                crate::manifest::MIN_PERIOD
            ),
        ));
    }
    // Bounded before allocating: a period can stretch a sequence, not explode it.
    let n_out = output_frames(repaired.anchors.len() - 1, period);
    let max_out = 10 * motion.len() + 10_000;
    if n_out > max_out || n_out == 0 {
        return Err(DataError::invalid(
            source,
            format!(
                "{id}: period {period} over {} cycles gives {n_out} frames; expected 1 to {max_out} (10 × the {} input frames + 10000)",
                repaired.anchors.len() - 1,
                motion.len()
            ),
        ));
    }
    let out = warp(motion, &repaired.anchors, period);
    let cycles = repaired.anchors.len() - 1;
    Ok((
        RetimedSequence {
            id: id.clone(),
            source: source.display().to_string(),
            source_sha256: sha256_hex(bytes),
            period_requested: requested,
            period,
            anchors_input: input,
            anchors_used: repaired.anchors,
            corrections: repaired.corrections,
            frames_in: motion.len(),
            frames_out: out.len(),
            cycles,
        },
        out,
    ))
}

/// Retime every sequence of `data` into `out` (same layout, plus `manifest.json`).
/// `out` appears whole or not at all. `progress` is called once per finished file.
pub fn retime_dataset(
    data: &Path,
    out: &Path,
    opts: &RetimeOptions,
    progress: &(dyn Fn(&SequenceId) + Sync),
) -> Result<RetimeManifest, DataError> {
    let started = std::time::Instant::now();
    let files = discover(data)?;
    let (table, csv_hash) = match &opts.anchors {
        AnchorSource::Csv(p) => {
            let bytes = motion::format::read_input(p).map_err(|e| DataError::io(p, e))?;
            let text = String::from_utf8(bytes.clone())
                .map_err(|_| DataError::invalid(p, "anchor CSV is not valid UTF-8"))?;
            let table = anchors::parse_csv(&text, p)?;
            // Every annotated sequence must exist in the data folder.
            for e in &table.entries {
                if !files.iter().any(|(id, _)| id == &e.id) {
                    return Err(DataError::field(
                        p,
                        e.line,
                        "Dataset",
                        format!(
                            "{} names {}, which is not in {}",
                            e.id.csv_name(),
                            e.id,
                            data.display()
                        ),
                    ));
                }
            }
            (Some(table), Some(sha256_hex(&bytes)))
        }
        AnchorSource::Detect => (None, None),
    };
    if let Some(t) = &table {
        for (id, path) in &files {
            if t.get(id).is_none() {
                return Err(DataError::invalid(
                    path,
                    format!(
                        "{id} has no row in the anchor CSV {} (add one, or use --detect)",
                        t.path.display()
                    ),
                ));
            }
        }
    }
    let mut inputs: Vec<&Path> = vec![data];
    if let AnchorSource::Csv(p) = &opts.anchors {
        inputs.push(p);
    }
    let staging =
        StagingDir::for_stage(out, "retime", &inputs).map_err(|e| DataError::write(out, e))?;
    let results: Result<Vec<RetimedSequence>, DataError> = files
        .par_iter()
        .map(|(id, path)| {
            let bytes = motion::format::read_input(path).map_err(|e| DataError::io(path, e))?;
            let motion = motion::format::parse_motion(&bytes, path)?;
            let annotated = table
                .as_ref()
                .map(|t| (t.get(id).expect("checked above"), t.path.as_path()));
            let (info, warped) = retime_sequence(id, path, &bytes, &motion, annotated, opts)?;
            let target = id.path_in(staging.path());
            std::fs::create_dir_all(target.parent().unwrap())
                .map_err(|e| DataError::write(&target, e))?;
            motion::format::write_motion(&target, &warped)?;
            progress(id);
            Ok(info)
        })
        .collect();
    let sequences = results?;
    let manifest = RetimeManifest {
        stage: "retime".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        anchors: match opts.anchors {
            AnchorSource::Csv(_) => "csv".into(),
            AnchorSource::Detect => "detected".into(),
        },
        anchors_csv: match &opts.anchors {
            AnchorSource::Csv(p) => Some(p.display().to_string()),
            AnchorSource::Detect => None,
        },
        anchors_csv_sha256: csv_hash,
        period_rounding: opts.rounding.name().into(),
        sequences,
        seconds: started.elapsed().as_secs_f64(),
    };
    let json = serde_json::to_string_pretty(&manifest).expect("manifest serialises");
    let mpath = staging.path().join(MANIFEST_FILE);
    motion::atomic::write_file(&mpath, json.as_bytes()).map_err(|e| DataError::write(&mpath, e))?;
    staging.commit().map_err(|e| DataError::write(out, e))?;
    Ok(manifest)
}

#[cfg(test)]
mod tests {
    use super::*;
    use motion::fk::frame_positions;
    use motion::rotation::angle_between;

    /// A motion whose joint 2 rotates at constant speed about x and whose root walks
    /// forward with changes expressed in the previous root frame.
    fn ramp(n: usize) -> Motion {
        let mut frames = Vec::new();
        for t in 0..n {
            let mut f = [0.0; COLUMNS];
            f[3 + 3 * 2] = 0.01 * t as f64;
            if t > 0 {
                f[2] = 10.0; // 10 mm forward per frame
                f[4] = 0.002; // slow turn
            }
            frames.push(f);
        }
        Motion { frames }
    }

    #[test]
    fn period_rounding() {
        assert_eq!(PeriodRounding::Even.apply(72.5), 72.0);
        assert_eq!(PeriodRounding::Even.apply(75.0), 76.0);
        assert_eq!(PeriodRounding::Even.apply(80.0), 80.0);
        assert_eq!(PeriodRounding::None.apply(72.5), 72.5);
    }

    #[test]
    fn every_cycle_lasts_the_period_and_anchor_frames_are_kept() {
        let m = ramp(400);
        let anchors = [10, 70, 150, 215, 300];
        let p = 70.0;
        let out = warp(&m, &anchors, p);
        assert_eq!(out.len(), 4 * 70 + 1);
        for (c, &a) in anchors.iter().enumerate() {
            let k = c * 70;
            let qa = expmap_to_quat(DVec3::from_slice(&m.frames[a][9..12]));
            let qb = expmap_to_quat(DVec3::from_slice(&out.frames[k][9..12]));
            assert!(angle_between(qa, qb) < 1e-9, "anchor {c}");
        }
        // Inside a cycle the phase is linear: joint 2's angle (0.01 rad per source
        // frame) advances by (a_{c+1} − a_c)/P per output frame.
        let step = |k: usize| out.frames[k + 1][9] - out.frames[k][9];
        assert!((step(5) - 0.01 * 60.0 / 70.0).abs() < 1e-9);
        assert!((step(75) - 0.01 * 80.0 / 70.0).abs() < 1e-9);
    }

    #[test]
    fn root_trajectory_is_warped_not_its_changes() {
        let m = ramp(400);
        let anchors = [0, 100, 300];
        // Slow the first cycle down and speed the second up.
        let out = warp(&m, &anchors, 150.0);
        let src = root_trajectory(&m);
        let dst = root_trajectory(&out);
        // Same global pose at the anchors: the distance walked is unchanged.
        for (c, &a) in anchors.iter().enumerate() {
            let k = c * 150;
            assert!(
                (src[a].translation - dst[k].translation).length() < 1e-6,
                "anchor {c}"
            );
            let qa = matrix_to_quat(src[a].rotation);
            let qb = matrix_to_quat(dst[k].rotation);
            assert!(angle_between(qa, qb) < 1e-9);
        }
        // Halfway through the first cycle the root is halfway along it.
        let mid = (src[50].translation - dst[75].translation).length();
        assert!(mid < 1e-6, "{mid}");
    }

    #[test]
    fn fractional_period_and_fractional_samples() {
        let m = ramp(200);
        let out = warp(&m, &[0, 73, 145], 72.5);
        assert_eq!(out.len(), 146);
        let t = source_time(36, &[0, 73, 145], 72.5);
        assert!((t - 36.0 * 73.0 / 72.5).abs() < 1e-12);
        // Poses come from slerp: bone lengths are kept.
        let pose = frame_positions(&out.frames[37], None);
        let rest = frame_positions(&[0.0; COLUMNS], None);
        assert!(((pose[3] - pose[2]).length() - (rest[3] - rest[2]).length()).abs() < 1e-9);
    }

    /// Real data: the retimed S5 walking_1 has every cycle exactly the period long and
    /// the poses at anchor frames equal the source's.
    #[test]
    fn real_s5_walking_1() {
        let (Some(dir), Some(csv)) = (testkit::h36m_dir(), testkit::anchors_csv()) else {
            return;
        };
        let id: SequenceId = "S5/walking_1".parse().unwrap();
        let path = id.path_in(&dir);
        let bytes = std::fs::read(&path).unwrap();
        let m = motion::format::parse_motion(&bytes, &path).unwrap();
        let table = anchors::read_csv(&csv).unwrap();
        let entry = table.get(&id).unwrap();
        let opts = RetimeOptions {
            anchors: AnchorSource::Csv(csv.clone()),
            ..Default::default()
        };
        let (info, out) =
            retime_sequence(&id, &path, &bytes, &m, Some((entry, &csv)), &opts).unwrap();
        assert_eq!(info.period_requested, 72.5);
        assert_eq!(info.period, 72.0);
        assert_eq!(info.frames_out, info.cycles * 72 + 1);
        assert_eq!(out.len(), info.frames_out);
        let src = root_trajectory(&m);
        let dst = root_trajectory(&out);
        for (c, &a) in info.anchors_used.iter().enumerate() {
            let k = c * 72;
            let p_src = frame_positions(&m.frames[a], Some(&src[a]));
            let p_dst = frame_positions(&out.frames[k], Some(&dst[k]));
            for j in 0..NUM_JOINTS {
                assert!(
                    (p_src[j] - p_dst[j]).length() < 1e-3,
                    "anchor {c} joint {j}"
                );
            }
        }
        // Detected placements in the output fall one period apart.
        let detected = anchors::detect(&out, DetectOptions::default());
        let m_out = anchors::median_cycle(&detected);
        assert!((m_out - 72.0).abs() <= 2.0, "median detected cycle {m_out}");
    }
}
