//! The protocol's samples: 25 Hz (every 2nd frame), root zeroed, forward
//! kinematics, the 22 benchmark joints (66 values per frame), and windows shifted
//! back by whole cycles.

use crate::config::ModelConfig;
use anyhow::Context;
use candle_core::{Device, Tensor};
use motion::dataset::SequenceId;
use motion::fk::{FkOptions, Pose};
use motion::skeleton::{ACTIONS, JOINTS_USED_22};
use std::path::{Path, PathBuf};

/// One sequence at 25 Hz.
pub struct Sequence {
    pub id: SequenceId,
    pub path: PathBuf,
    /// All 32 joints (mm, root zeroed).
    pub poses: Vec<Pose>,
    /// The 22 used joints, 66 values per frame, row-major [T, 66].
    pub frames: Vec<f32>,
    /// Cycle period at 25 Hz (from the retime manifest or the anchor CSV), if known.
    pub period_25hz: Option<f64>,
}

impl Sequence {
    pub fn len(&self) -> usize {
        self.poses.len()
    }
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }
}

/// The 66 model values of a pose.
pub fn used_values(p: &Pose) -> [f32; 66] {
    let mut out = [0f32; 66];
    for (k, &j) in JOINTS_USED_22.iter().enumerate() {
        out[3 * k] = p[j].x as f32;
        out[3 * k + 1] = p[j].y as f32;
        out[3 * k + 2] = p[j].z as f32;
    }
    out
}

/// Where the cycle period of each sequence comes from.
pub enum PeriodSource {
    /// A retimed folder's manifest.json.
    Manifest(retime::manifest::RetimeManifest, PathBuf),
    /// The authors' anchor CSV (`Period` column, 50 Hz frames).
    Anchors(retime::anchors::AnchorTable, PathBuf),
    None,
}

impl PeriodSource {
    /// The retime manifest when `dir` is a retimed folder, else the anchor CSV when
    /// given, else the folder's own `anchors.csv` (a synthetic dataset has one).
    pub fn for_folder(dir: &Path, anchors: Option<&Path>) -> anyhow::Result<PeriodSource> {
        anyhow::ensure!(dir.is_dir(), "data folder {} does not exist", dir.display());
        let m = dir.join(motion::manifest::MANIFEST_FILE);
        let retimed = m.is_file() && motion::manifest::stage_of(dir).as_deref() != Some("synth");
        if let (true, Some(a)) = (retimed, anchors) {
            anyhow::bail!(
                "--anchors {}: {} is a retimed folder, whose manifest gives the periods; drop --anchors",
                a.display(),
                dir.display()
            );
        }
        let own_csv = dir.join("anchors.csv");
        let anchors = anchors.or_else(|| own_csv.is_file().then_some(own_csv.as_path()));
        if retimed {
            return Ok(PeriodSource::Manifest(
                retime::manifest::RetimeManifest::read(dir)?,
                m,
            ));
        }
        if let Some(a) = anchors {
            let table = retime::anchors::read_csv(a)?;
            return Ok(PeriodSource::Anchors(table, a.to_path_buf()));
        }
        Ok(PeriodSource::None)
    }

    /// Period at 25 Hz of one sequence.
    pub fn period_25hz(&self, id: &SequenceId) -> anyhow::Result<Option<f64>> {
        Ok(match self {
            PeriodSource::Manifest(m, p) => Some(
                m.sequence(id)
                    .with_context(|| format!("{}: no entry for sequence {id}", p.display()))?
                    .period_25hz(),
            ),
            PeriodSource::Anchors(t, p) => Some(
                t.get(id)
                    .with_context(|| {
                        format!(
                            "{}: no row for sequence {id} ({})",
                            p.display(),
                            id.csv_name()
                        )
                    })?
                    .period
                    / 2.0,
            ),
            PeriodSource::None => None,
        })
    }
}

/// Load the walking sequences of `subjects` from a data folder (raw or retimed).
pub fn load(dir: &Path, subjects: &[u32], periods: &PeriodSource) -> anyhow::Result<Vec<Sequence>> {
    let found = motion::dataset::discover(dir)?;
    let wanted =
        |id: &SequenceId| subjects.contains(&id.subject) && ACTIONS.contains(&id.action.as_str());
    let manifest = match periods {
        PeriodSource::Manifest(m, _) => {
            let ids: Vec<_> = found.iter().map(|(id, _)| id).collect();
            m.check_present(dir, &ids, wanted)?;
            Some(m)
        }
        _ => None,
    };
    let mut out = Vec::new();
    for &s in subjects {
        let mine: Vec<_> = found
            .iter()
            .filter(|(id, _)| id.subject == s && wanted(id))
            .collect();
        anyhow::ensure!(
            !mine.is_empty(),
            "data folder {} has no walking sequences of subject S{s} (expected {}/S{s}/walking_1.txt …)",
            dir.display(),
            dir.display()
        );
        for (id, path) in mine {
            let motion = motion::format::read_motion(path)?;
            if let Some(m) = manifest {
                m.check_frames(dir, id, motion.len())?;
            }
            let poses = motion::fk::positions(
                &motion,
                FkOptions {
                    every: 2,
                    keep_root: false,
                },
            );
            let mut frames = Vec::with_capacity(poses.len() * 66);
            for p in &poses {
                frames.extend_from_slice(&used_values(p));
            }
            out.push(Sequence {
                id: id.clone(),
                path: path.clone(),
                poses,
                frames,
                period_25hz: periods.period_25hz(id)?,
            });
        }
    }
    out.sort_by_key(|s| s.id.to_string());
    Ok(out)
}

/// Window shift of a sequence for a config (25 Hz frames), 0 for one window.
pub fn shift_for(seq: &Sequence, cfg: &ModelConfig) -> anyhow::Result<usize> {
    if cfg.windows == 1 {
        return Ok(0);
    }
    let p = seq.period_25hz.with_context(|| {
        format!(
            "{}: a {}-window model needs the cycle period: use a retimed folder (manifest.json) or give --anchors",
            seq.id, cfg.windows
        )
    })?;
    Ok(cfg.shift(p))
}

/// A sample: the current window starts at `start` (observed frames
/// start..start+history, future after it); window i starts i·shift earlier.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Sample {
    pub seq: usize,
    pub start: usize,
}

/// Training samples with complete history (no clamping): every `skip`-th start.
pub fn training_samples(
    seqs: &[Sequence],
    cfg: &ModelConfig,
    skip: usize,
) -> anyhow::Result<Vec<Sample>> {
    let mut out = Vec::new();
    let total = cfg.history + cfg.future;
    for (k, s) in seqs.iter().enumerate() {
        let back = (cfg.windows - 1) * shift_for(s, cfg)?;
        if s.len() < back + total {
            continue;
        }
        let mut t = back;
        while t + total <= s.len() {
            out.push(Sample { seq: k, start: t });
            t += skip.max(1);
        }
    }
    anyhow::ensure!(
        !out.is_empty(),
        "no sequence is long enough for {} frames of history + {} future",
        cfg.history_frames(seqs.first().and_then(|s| s.period_25hz).unwrap_or(0.0)),
        cfg.future
    );
    Ok(out)
}

/// Window tensors ([B, history, 66] each, window 0 first) and, when the future is
/// inside the sequence, the target [B, M + future, 66]. Frames before the
/// sequence start are clamped to frame 0 (older windows near the start).
pub fn gather(
    seqs: &[Sequence],
    samples: &[Sample],
    cfg: &ModelConfig,
    with_target: bool,
) -> anyhow::Result<(Vec<Tensor>, Option<Tensor>)> {
    let dev = Device::Cpu;
    let b = samples.len();
    let h = cfg.history;
    let mut windows = Vec::with_capacity(cfg.windows);
    let mut shifts = Vec::with_capacity(b);
    for s in samples {
        shifts.push(shift_for(&seqs[s.seq], cfg)?);
    }
    for i in 0..cfg.windows {
        let mut buf = Vec::with_capacity(b * h * 66);
        for (s, &shift) in samples.iter().zip(&shifts) {
            let seq = &seqs[s.seq];
            for t in 0..h {
                let f = (s.start + t) as i64 - (i * shift) as i64;
                let f = f.clamp(0, seq.len() as i64 - 1) as usize;
                buf.extend_from_slice(&seq.frames[f * 66..(f + 1) * 66]);
            }
        }
        windows.push(Tensor::from_vec(buf, (b, h, 66), &dev)?);
    }
    let target = if with_target {
        let n = cfg.subseq();
        let mut buf = Vec::with_capacity(b * n * 66);
        for s in samples {
            let seq = &seqs[s.seq];
            let first = s.start + h - cfg.kernel;
            anyhow::ensure!(
                first + n <= seq.len(),
                "{}: sample at {} runs past the end",
                seq.id,
                s.start
            );
            buf.extend_from_slice(&seq.frames[first * 66..(first + n) * 66]);
        }
        Some(Tensor::from_vec(buf, (b, n, 66), &dev)?)
    } else {
        None
    };
    Ok((windows, target))
}
