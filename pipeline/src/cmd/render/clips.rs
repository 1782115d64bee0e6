//! What `neft render` renders: the clips of an export folder, a data folder and
//! --bvh files of any rig, each with its gait cycle.

use super::RenderArgs;
use crate::manifest::{self, ExportManifest, Kind};
use anyhow::{bail, Context, Result};
use export::bvh::Bvh;
use export::rig::{axis_name, parse_up, Rig, RigOptions, Units};
use export::scene::side_view_axes;
use glam::DVec3;
use motion::dataset::SequenceId;
use motion::fk::Pose;
use motion::manifest::MANIFEST_FILE;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One animation to render: its poses (mm) and, for Blender, a BVH.
pub struct Source {
    pub kind: Kind,
    pub poses: Vec<Vec<DVec3>>,
    pub bvh: Option<PathBuf>,
    /// The file it came from (hashed into the manifest).
    pub file: PathBuf,
    pub zero_root: bool,
}

/// A sequence: ground truth and, if exported, the prediction.
pub struct Clip {
    pub name: String,
    pub sources: Vec<Source>,
    /// A rig other than Human3.6M (from --bvh).
    pub rig: Option<Rig>,
    /// The gait cycle: first frame, period (frames), where it came from.
    pub cycle: Option<(usize, f64, String)>,
}

/// Which of ground truth / prediction a BVH file of an export folder is, and the
/// sequence name left when that marker is removed from its relative path
/// (`S5/walking_1/gt.bvh`, `S5/walking_1_pred.bvh`, `pred/S5/walking_1.bvh` …).
pub fn classify(rel: &Path) -> (String, Kind) {
    let mut parts: Vec<String> = rel
        .with_extension("")
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    let markers: [(Kind, &[&str]); 2] = [
        (Kind::Prediction, &["pred", "prediction", "predicted"]),
        (
            Kind::GroundTruth,
            &["gt", "ground_truth", "groundtruth", "truth"],
        ),
    ];
    for (kind, names) in markers {
        if let Some(i) = parts
            .iter()
            .position(|p| names.contains(&p.to_ascii_lowercase().as_str()))
        {
            parts.remove(i);
            return (parts.join("/"), kind);
        }
        if let Some(last) = parts.last_mut() {
            for n in names {
                for sep in ['_', '.', '-'] {
                    let suffix = format!("{sep}{n}");
                    if last.to_ascii_lowercase().ends_with(&suffix) {
                        last.truncate(last.len() - suffix.len());
                        return (parts.join("/"), kind);
                    }
                }
            }
        }
    }
    (parts.join("/"), Kind::GroundTruth)
}

fn find_bvh(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .flatten()
        .collect();
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') {
            continue;
        }
        let p = e.path();
        if p.is_dir() {
            find_bvh(&p, out)?;
        } else if p.extension().is_some_and(|x| x.eq_ignore_ascii_case("bvh")) {
            out.push(p);
        }
    }
    Ok(())
}

/// Poses of an export's BVH file in millimetres, with the root zeroed unless
/// `keep_root`. `neft export --units` writes mm, cm or m: the file's unit is
/// read from its own bone lengths, which are the Human3.6M skeleton's.
fn bvh_poses(path: &Path, keep_root: bool) -> Result<Vec<Pose>> {
    let mut bvh = Bvh::read(path)?;
    if !keep_root {
        bvh.zero_root();
    }
    let map = bvh.h36m_joints()?;
    let length =
        |offsets: &mut dyn Iterator<Item = DVec3>| offsets.map(|o| o.length()).sum::<f64>();
    let ours = length(&mut (1..motion::skeleton::NUM_JOINTS).map(|j| bvh.joints[map[j]].offset));
    let h36m = length(
        &mut motion::skeleton::OFFSETS_MM[1..]
            .iter()
            .map(|&o| DVec3::from(o)),
    );
    let per_mm = ours / h36m;
    let unit = [export::bvh::Units::Mm, export::bvh::Units::Cm, export::bvh::Units::M]
        .into_iter()
        .find(|u| (per_mm / u.per_mm() - 1.0).abs() < 0.02)
        .with_context(|| {
            format!(
                "{}: its bones are {per_mm:.4} times the Human3.6M skeleton's in millimetres, which is none of mm, cm or m: not a `neft export` file",
                path.display()
            )
        })?;
    let scale = 1.0 / unit.per_mm();
    Ok(bvh
        .h36m_positions()?
        .into_iter()
        .map(|p| p.map(|v| v * scale))
        .collect())
}

fn to_vecs(poses: Vec<Pose>) -> Vec<Vec<DVec3>> {
    poses.into_iter().map(|p| p.to_vec()).collect()
}

/// Up axis of Human3.6M poses (as the side view takes it).
fn h36m_up(poses: &[Vec<DVec3>]) -> DVec3 {
    let p: Vec<&Pose> = poses
        .iter()
        .filter_map(|p| p.as_slice().try_into().ok())
        .collect();
    side_view_axes(&p).1
}

/// The gait cycle of Human3.6M poses: `period` (25 Hz frames) when known, else
/// from the right foot's contacts; the start is the first right-foot contact.
fn h36m_cycle(poses: &[Vec<DVec3>], period: Option<(f64, String)>) -> Option<(usize, f64, String)> {
    let up = h36m_up(poses);
    let toe = motion::skeleton::RIGHT_TOE;
    let h: Vec<f64> = poses.iter().map(|p| p[toe].dot(up)).collect();
    let found = export::rig::contact_cycle(&h);
    match period {
        Some((p, src)) if p.is_finite() && p >= 1.0 => Some((found.map_or(0, |(s, _)| s), p, src)),
        _ => found.map(|(s, p)| (s, p, "right-foot contacts".to_string())),
    }
}

/// The cycle period (25 Hz frames) an export folder's manifest gives, if any.
fn export_period(dir: &Path, name: &str) -> Option<(f64, String)> {
    let v: ExportManifest = manifest::read_in(dir)?;
    if let Some(p) = v.prediction.as_ref().and_then(|p| p.period_25hz) {
        return Some((p, "export manifest (retiming period)".into()));
    }
    // The retiming manifest the export read.
    let path = v.retiming_manifest()?;
    let id: SequenceId = name.parse().ok()?;
    let rm = retime::manifest::RetimeManifest::read(path.parent()?).ok()?;
    Some((rm.sequence(&id)?.period_25hz(), "retiming manifest".into()))
}

/// A sequence name for a --bvh file: its stem, with anything but letters, digits,
/// `-`, `_` and `.` replaced by `_`.
fn bvh_sequence_name(path: &Path) -> String {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let clean: String = stem
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "-_.".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect();
    let clean = clean.trim_start_matches('.').to_string();
    if clean.is_empty() || clean == MANIFEST_FILE {
        format!("{clean}motion")
    } else {
        clean
    }
}

/// The clips of --bvh files of any rig.
fn load_bvh_clips(a: &RenderArgs) -> Result<Vec<Clip>> {
    let units = Units::parse(&a.artist.units)?;
    let up = match a.artist.up.trim() {
        "auto" => None,
        u => Some(parse_up(u)?),
    };
    let mut clips: Vec<Clip> = Vec::new();
    let mut names: BTreeMap<String, PathBuf> = BTreeMap::new();
    for f in &a.artist.bvh {
        let name = bvh_sequence_name(f);
        if let Some(other) = names.get(&name) {
            bail!(
                "--bvh {} and {}: both would be sequence {name:?}; rename one",
                other.display(),
                f.display()
            );
        }
        names.insert(name.clone(), f.clone());
        let bvh = Bvh::read(f)?;
        // A render keeps every pose (for the framing and the gait cycle) several
        // times over: bounded by what a clip to render needs, not by the file.
        let positions = bvh.frames.len().saturating_mul(bvh.joints.len());
        anyhow::ensure!(
            positions <= MAX_RENDER_POSITIONS,
            "{}: {} frames × {} joints is more than the {MAX_RENDER_POSITIONS} joint positions a render takes; cut the clip (to its walking stretch, say)",
            f.display(),
            bvh.frames.len(),
            bvh.joints.len()
        );
        let opts = RigOptions {
            units,
            up,
            keep_root: a.keep_root,
        };
        let rig = Rig::from_bvh_with(&bvh, &opts)?;
        let gait = rig.gait_cycle();
        let fps = 1.0 / rig.frame_time;
        eprintln!(
            "{}: {} joints, {} frames at {} fps; body root {:?}{}; up {} ({}); units {}; figure {:.2} m tall; {}; cycle {}",
            f.display(),
            rig.joints.len(),
            rig.poses.len(),
            fps_text(fps),
            rig.joints[rig.body_root].name,
            if rig.body_root == 0 {
                String::new()
            } else {
                format!(" (below the dummy root {:?})", rig.joints[0].name)
            },
            axis_name(rig.up),
            rig.up_source,
            rig.units_note(),
            rig.height_mm / 1000.0,
            if rig.h36m {
                "Human3.6M body"
            } else {
                "body from its hierarchy"
            },
            match &gait {
                Some(g) => format!(
                    "{:.0} frames ({:.2} s) from frame {}, steadiest walking in frames {}..{}",
                    g.period,
                    g.period / fps,
                    g.start,
                    g.stretch[0],
                    g.stretch[1]
                ),
                None => "none found (no regular foot contacts)".to_string(),
            }
        );
        let cycle = gait.map(|g| (g.start, g.period, "foot contacts".to_string()));
        clips.push(Clip {
            name,
            sources: vec![Source {
                kind: Kind::GroundTruth,
                poses: rig.poses.clone(),
                bvh: Some(f.clone()),
                file: f.clone(),
                zero_root: false,
            }],
            rig: Some(rig),
            cycle,
        });
    }
    Ok(clips)
}

/// The clips of an export folder, a data folder and --bvh files.
pub fn load_clips(a: &RenderArgs, work: &Path) -> Result<Vec<Clip>> {
    let mut clips = if a.input.is_some() || a.data.is_some() {
        load_h36m_clips(a, work)?
    } else {
        Vec::new()
    };
    for c in load_bvh_clips(a)? {
        if clips.iter().any(|o| o.name == c.name) {
            bail!(
                "--bvh {}: sequence name {:?} is already taken by the export or data input",
                c.sources[0].file.display(),
                c.name
            );
        }
        clips.push(c);
    }
    anyhow::ensure!(
        !clips.is_empty(),
        "nothing to render: give --input EXPORT_DIR, --data DIR or --bvh FILE…"
    );
    Ok(clips)
}

fn load_h36m_clips(a: &RenderArgs, work: &Path) -> Result<Vec<Clip>> {
    if let Some(input) = &a.input {
        anyhow::ensure!(input.is_dir(), "--input {}: not a folder", input.display());
        let mut files = Vec::new();
        find_bvh(input, &mut files)?;
        anyhow::ensure!(
            !files.is_empty(),
            "{}: no .bvh files (is it a `neft export` folder?)",
            input.display()
        );
        let mut by_name: BTreeMap<String, Vec<Source>> = BTreeMap::new();
        for f in files {
            let rel = f.strip_prefix(input).unwrap_or(&f);
            let (name, kind) = classify(rel);
            if !a.sequence.is_empty() && !a.sequence.contains(&name) {
                continue;
            }
            let poses = to_vecs(bvh_poses(&f, a.keep_root)?);
            let list = by_name.entry(name.clone()).or_default();
            if list.iter().any(|s| s.kind == kind) {
                bail!(
                    "{}: a second {kind} file for sequence {name:?}",
                    f.display()
                );
            }
            list.push(Source {
                kind,
                poses,
                bvh: Some(f.clone()),
                file: f,
                zero_root: !a.keep_root,
            });
        }
        for s in &a.sequence {
            anyhow::ensure!(
                by_name.contains_key(s),
                "{}: no BVH files for sequence {s:?}",
                input.display()
            );
        }
        let mut clips = Vec::new();
        for (name, mut sources) in by_name {
            anyhow::ensure!(
                sources.iter().any(|s| s.kind == Kind::GroundTruth),
                "{}: sequence {name:?} has a prediction but no ground truth",
                input.display()
            );
            sources.sort_by_key(|s| s.kind);
            let cycle = h36m_cycle(&sources[0].poses, export_period(input, &name));
            clips.push(Clip {
                name,
                sources,
                rig: None,
                cycle,
            });
        }
        return Ok(clips);
    }
    let data = a
        .data
        .as_ref()
        .context("give --input EXPORT_DIR or --data DIR")?;
    anyhow::ensure!(
        !a.sequence.is_empty(),
        "--data needs --sequence (e.g. S5/walking_1)"
    );
    let retimed = if data.join(MANIFEST_FILE).is_file() {
        retime::manifest::RetimeManifest::read(data).ok()
    } else {
        None
    };
    let mut clips = Vec::new();
    for s in &a.sequence {
        let id: SequenceId = s
            .parse()
            .map_err(|e| anyhow::anyhow!("--sequence {s:?}: {e}"))?;
        let path = id.path_in(data);
        let motion = motion::format::read_motion(&path)?;
        anyhow::ensure!(
            !motion.is_empty(),
            "{}: the sequence has no frames",
            path.display()
        );
        let sk = export::skeletal::from_motion(&motion, 2, a.keep_root);
        let bvh = work.join(format!("{}.gt.bvh", id.to_string().replace('/', "_")));
        export::bvh::write_bvh(&bvh, &sk).with_context(|| format!("writing {}", bvh.display()))?;
        let poses = to_vecs(sk.positions());
        let period = retimed
            .as_ref()
            .and_then(|m| m.sequence(&id))
            .map(|q| (q.period_25hz(), "retiming manifest".to_string()));
        let cycle = h36m_cycle(&poses, period);
        clips.push(Clip {
            name: id.to_string(),
            sources: vec![Source {
                kind: Kind::GroundTruth,
                poses,
                bvh: Some(bvh),
                file: path,
                zero_root: false,
            }],
            rig: None,
            cycle,
        });
    }
    Ok(clips)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classifies_export_files() {
        assert_eq!(
            classify(Path::new("S5/walking_1/gt.bvh")),
            ("S5/walking_1".into(), Kind::GroundTruth)
        );
        assert_eq!(
            classify(Path::new("S5/walking_1/pred.bvh")),
            ("S5/walking_1".into(), Kind::Prediction)
        );
        assert_eq!(
            classify(Path::new("S5_walking_1_pred.bvh")),
            ("S5_walking_1".into(), Kind::Prediction)
        );
        assert_eq!(
            classify(Path::new("pred/S5/walking_1.bvh")),
            ("S5/walking_1".into(), Kind::Prediction)
        );
        assert_eq!(
            classify(Path::new("S5/walking_1.bvh")),
            ("S5/walking_1".into(), Kind::GroundTruth)
        );
    }
}

/// Most joint positions (frames × joints, End Sites included) of one `--bvh` clip:
/// about a gigabyte of the render's copies at most (a 100-joint rig for 28
/// minutes at 60 fps).
pub const MAX_RENDER_POSITIONS: usize = 10_000_000;

/// A frame rate as people write it: whole where it is (30, 120), else with the
/// digits that matter (29.97, 0.0167 for one frame a minute).
fn fps_text(fps: f64) -> String {
    if (fps - fps.round()).abs() < 1e-3 && fps >= 1.0 {
        format!("{:.0}", fps.round())
    } else {
        let digits = (3 - fps.abs().log10().floor() as i32).clamp(2, 6) as usize;
        format!("{fps:.digits$}")
    }
}

#[cfg(test)]
mod fps_tests {
    #[test]
    fn rates_print_with_their_digits() {
        assert_eq!(super::fps_text(30.0), "30");
        assert_eq!(super::fps_text(1.0 / 0.008333), "120.00");
        assert_eq!(super::fps_text(29.97), "29.97");
        assert_eq!(super::fps_text(1.0 / 60.0), "0.01667");
    }
}
