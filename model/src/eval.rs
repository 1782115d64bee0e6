//! Evaluation: the SRNN 256-draw protocol (and a dense one), MPJPE per future
//! frame over all 32 joints (the 22 predicted, the coinciding joints copied, the
//! rest as in the last observed frame), per action and averaged.
//!
//! History before frame 0 (older windows of multi-window models near a sequence
//! start) is clamped: such frames repeat frame 0.

use crate::data::{self, Sample, Sequence};
use crate::net::{Mode, Net};
use anyhow::Context as _;
use motion::fk::Pose;
use motion::skeleton::{ACTIONS, JOINTS_COPIED, JOINTS_USED_22, NUM_JOINTS};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

/// Test points.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Protocol {
    /// 256 per action: numpy RandomState(1234567890), 128 rounds of two draws.
    Srnn256,
    /// Every `step`-th start frame of every test sequence.
    Dense { step: usize },
}

impl Protocol {
    pub fn name(&self) -> String {
        match self {
            Protocol::Srnn256 => "srnn256".into(),
            Protocol::Dense { step } => format!("dense{step}"),
        }
    }
}

/// One test point: sample and where it came from.
#[derive(Clone, Debug)]
pub struct TestPoint {
    pub action: String,
    pub subaction: u32,
    pub sample: Sample,
}

/// Test points of `protocol` over the test sequences (both subactions of every action needed).
pub fn test_points(
    seqs: &[Sequence],
    protocol: Protocol,
    future: usize,
    history: usize,
) -> anyhow::Result<Vec<TestPoint>> {
    let mut out = Vec::new();
    for action in ACTIONS {
        let find = |sub: u32| {
            seqs.iter()
                .position(|s| s.id.action == action && s.id.subaction == sub)
                .ok_or_else(|| {
                    let subject = seqs.first().map(|s| s.id.subject).unwrap_or(5);
                    let folder = seqs
                        .first()
                        .and_then(|s| s.path.parent())
                        .map(|p| format!(" in {}", p.display()))
                        .unwrap_or_default();
                    anyhow::anyhow!(
                        "the test data lack S{subject}/{action}_{sub}{folder} (the protocol needs both subactions of every action)"
                    )
                })
        };
        let (i1, i2) = (find(1)?, find(2)?);
        match protocol {
            Protocol::Srnn256 => {
                let (a, b) =
                    crate::mt::protocol_starts(seqs[i1].len(), seqs[i2].len()).map_err(|e| {
                        anyhow::anyhow!(
                            "{} / {}: {e}",
                            seqs[i1].path.display(),
                            seqs[i2].path.display()
                        )
                    })?;
                for (&sa, &sb) in a.iter().zip(&b) {
                    for (idx, sub, start) in [(i1, 1, sa), (i2, 2, sb)] {
                        out.push(TestPoint {
                            action: action.to_string(),
                            subaction: sub,
                            sample: Sample { seq: idx, start },
                        });
                    }
                }
            }
            Protocol::Dense { step } => {
                for (idx, sub) in [(i1, 1), (i2, 2)] {
                    let n = seqs[idx].len();
                    anyhow::ensure!(
                        n >= history + future,
                        "{}: {n} frames at 25 Hz, too short for {history} + {future}",
                        seqs[idx].path.display()
                    );
                    let mut t = 0;
                    while t + history + future <= n {
                        out.push(TestPoint {
                            action: action.to_string(),
                            subaction: sub,
                            sample: Sample { seq: idx, start: t },
                        });
                        t += step.max(1);
                    }
                }
            }
        }
    }
    Ok(out)
}

/// Future 32-joint poses for each sample (eval mode), batched.
pub fn predict_samples(
    net: &Net,
    seqs: &[Sequence],
    samples: &[Sample],
) -> anyhow::Result<Vec<Vec<Pose>>> {
    let cfg = &net.cfg;
    let mut out = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(64) {
        let (windows, _) = data::gather(seqs, chunk, cfg, false)?;
        let fwd = net.forward(&windows, Mode::Eval)?;
        let v = fwd.frames.flatten_all()?.to_vec1::<f32>()?;
        let per = cfg.subseq() * cfg.features;
        for (k, s) in chunk.iter().enumerate() {
            let last = &seqs[s.seq].poses[s.start + cfg.history - 1];
            let frames = &v[k * per..(k + 1) * per];
            out.push(fill_poses(frames, cfg.kernel, cfg.future, last));
        }
    }
    Ok(out)
}

/// 32-joint poses of the future frames of one output [M + future, 66]: the 22
/// predicted joints, the coinciding joints copied, the others as in `last`.
pub fn fill_poses(frames: &[f32], kernel: usize, future: usize, last: &Pose) -> Vec<Pose> {
    (0..future)
        .map(|k| {
            let row = &frames[(kernel + k) * 66..(kernel + k + 1) * 66];
            let mut p = *last;
            for (i, &j) in JOINTS_USED_22.iter().enumerate() {
                p[j] = glam::DVec3::new(
                    row[3 * i] as f64,
                    row[3 * i + 1] as f64,
                    row[3 * i + 2] as f64,
                );
            }
            for (dst, src) in JOINTS_COPIED {
                p[dst] = p[src];
            }
            p
        })
        .collect()
}

/// Mean joint error (mm, 32 joints) of two poses.
pub fn pose_error(a: &Pose, b: &Pose) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x - *y).length())
        .sum::<f64>()
        / NUM_JOINTS as f64
}

/// MPJPE averaged over samples and future frames (validation).
pub fn mean_future_mpjpe(net: &Net, seqs: &[Sequence], samples: &[Sample]) -> anyhow::Result<f64> {
    let preds = predict_samples(net, seqs, samples)?;
    let (mut sum, mut n) = (0.0, 0usize);
    for (s, p) in samples.iter().zip(&preds) {
        for (k, pose) in p.iter().enumerate() {
            sum += pose_error(pose, &seqs[s.seq].poses[s.start + net.cfg.history + k]);
            n += 1;
        }
    }
    Ok(sum / n.max(1) as f64)
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MpjpeReport {
    pub protocol: String,
    pub model: String,
    pub checkpoint: String,
    pub data: String,
    pub frames_ms: Vec<f64>,
    pub actions: BTreeMap<String, Vec<f64>>,
    pub average: Vec<f64>,
    pub samples_per_action: BTreeMap<String, usize>,
}

pub struct Evaluation {
    pub report: MpjpeReport,
    pub points: Vec<TestPoint>,
    pub predictions: Vec<Vec<Pose>>,
    /// History length (frames): a point's first predicted frame is start + history.
    pub history: usize,
    /// MPJPE (mm) of each test point at each future frame.
    pub errors: Vec<Vec<f64>>,
    /// Gait phase of each test point's first predicted frame, where the data are
    /// retimed (see [`Evaluation::set_phases`]).
    pub phases: Option<PhaseInfo>,
}

/// Gait phases of the test points on retimed data, where every right-foot cycle
/// lasts exactly one period and frame 0 is a right-foot placement, so the phase of
/// frame t is (t mod p) / p.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PhaseInfo {
    /// Period (25 Hz frames) of each test sequence, by action and subaction.
    pub periods: BTreeMap<String, f64>,
    /// Phase in [0, 1) of each test point's first predicted frame (written to
    /// samples.csv beside each point's errors, not repeated in phase.json).
    #[serde(skip, default)]
    pub phase: Vec<f64>,
    /// Right-foot placement: phase 0 by construction of the retimed data.
    pub right_foot_phase: f64,
    /// Left-foot placement, estimated per cycle as the frame where the left foot
    /// reaches farthest in front of the right one (where the heel strikes, as in
    /// the anchor detector); circular mean over the test sequences' cycles.
    pub left_foot_phase: Option<f64>,
}

/// Circular mean of phases in [0, 1).
fn circular_mean(phases: &[f64]) -> Option<f64> {
    if phases.is_empty() {
        return None;
    }
    let tau = std::f64::consts::TAU;
    let (s, c) = phases.iter().fold((0.0, 0.0), |(s, c), p| {
        (s + (tau * p).sin(), c + (tau * p).cos())
    });
    Some((s.atan2(c) / tau).rem_euclid(1.0))
}

/// Left-foot placement phases of one retimed sequence (root zeroed, 25 Hz).
fn left_foot_phases(poses: &[Pose], period: f64) -> Vec<f64> {
    use motion::skeleton::{LEFT_FOOT, RIGHT_FOOT};
    let horiz = |v: glam::DVec3| glam::DVec2::new(v.x, v.z);
    let cycles = (poses.len() as f64 / period).floor() as usize;
    // Walking direction in the root frame: at a right-foot placement the right foot
    // is in front of the left.
    let mut fwd = glam::DVec2::ZERO;
    for c in 0..=cycles {
        let t = (c as f64 * period).round() as usize;
        if let Some(p) = poses.get(t) {
            fwd += horiz(p[RIGHT_FOOT] - p[LEFT_FOOT]);
        }
    }
    let Some(fwd) = fwd.try_normalize() else {
        return Vec::new();
    };
    (0..cycles)
        .filter_map(|c| {
            let lo = (c as f64 * period).round() as usize;
            let hi = (((c + 1) as f64) * period).round() as usize;
            (lo..hi.min(poses.len()))
                .max_by(|&a, &b| {
                    let r = |t: usize| horiz(poses[t][LEFT_FOOT] - poses[t][RIGHT_FOOT]).dot(fwd);
                    r(a).total_cmp(&r(b))
                })
                .map(|t| (t as f64 / period).rem_euclid(1.0))
        })
        .collect()
}

impl Evaluation {
    /// Record the gait phase of every test point; only meaningful on retimed data
    /// (every cycle exactly one period, starting at a right-foot placement).
    pub fn set_phases(&mut self, seqs: &[Sequence]) -> anyhow::Result<()> {
        let mut periods = BTreeMap::new();
        let mut phase = Vec::with_capacity(self.points.len());
        for pt in &self.points {
            let seq = &seqs[pt.sample.seq];
            let p = seq
                .period_25hz
                .with_context(|| format!("{}: no cycle period known", seq.path.display()))?;
            anyhow::ensure!(
                p.is_finite() && p >= 1.0,
                "{}: cycle period {p} is not usable",
                seq.path.display()
            );
            periods.insert(format!("{}_{}", pt.action, pt.subaction), p);
            let first = (pt.sample.start + self.history) as f64;
            phase.push((first / p).fract());
        }
        let mut left = Vec::new();
        let mut seen = std::collections::BTreeSet::new();
        for pt in &self.points {
            if seen.insert(pt.sample.seq) {
                let seq = &seqs[pt.sample.seq];
                left.extend(left_foot_phases(&seq.poses, seq.period_25hz.unwrap_or(1.0)));
            }
        }
        self.phases = Some(PhaseInfo {
            periods,
            phase,
            right_foot_phase: 0.0,
            left_foot_phase: circular_mean(&left),
        });
        Ok(())
    }
}

/// Evaluate a network on the test sequences.
pub fn evaluate(net: &Net, seqs: &[Sequence], protocol: Protocol) -> anyhow::Result<Evaluation> {
    let cfg = &net.cfg;
    for s in seqs {
        anyhow::ensure!(
            s.len() >= cfg.history + cfg.future,
            "{}: {} frames at 25 Hz, too short for {} history + {} future frames",
            s.path.display(),
            s.len(),
            cfg.history,
            cfg.future
        );
        data::shift_for(s, cfg)?;
    }
    let points = test_points(seqs, protocol, cfg.future, cfg.history)?;
    let samples: Vec<Sample> = points.iter().map(|p| p.sample).collect();
    let predictions = predict_samples(net, seqs, &samples)?;
    let mut sums: BTreeMap<String, (Vec<f64>, usize)> = BTreeMap::new();
    let mut errors = Vec::with_capacity(points.len());
    for (pt, pred) in points.iter().zip(&predictions) {
        let e = sums
            .entry(pt.action.clone())
            .or_insert((vec![0.0; cfg.future], 0));
        let seq = &seqs[pt.sample.seq];
        let mut per_frame = Vec::with_capacity(cfg.future);
        for (k, pose) in pred.iter().enumerate() {
            let err = pose_error(pose, &seq.poses[pt.sample.start + cfg.history + k]);
            e.0[k] += err;
            per_frame.push(err);
        }
        errors.push(per_frame);
        e.1 += 1;
    }
    let actions: BTreeMap<String, Vec<f64>> = sums
        .iter()
        .map(|(a, (v, n))| (a.clone(), v.iter().map(|x| x / *n as f64).collect()))
        .collect();
    let average = (0..cfg.future)
        .map(|k| actions.values().map(|v| v[k]).sum::<f64>() / actions.len() as f64)
        .collect();
    Ok(Evaluation {
        report: MpjpeReport {
            protocol: protocol.name(),
            model: cfg.name(),
            checkpoint: String::new(),
            data: String::new(),
            frames_ms: (1..=cfg.future).map(|k| k as f64 * 40.0).collect(),
            actions,
            average,
            samples_per_action: sums.iter().map(|(a, (_, n))| (a.clone(), *n)).collect(),
        },
        points,
        predictions,
        history: cfg.history,
        errors,
        phases: None,
    })
}

/// samples.csv: one row per test point: action, subaction, start frame, first
/// predicted frame (25 Hz), gait phase of that frame (empty where unknown), and the
/// MPJPE (mm) at each future frame.
pub fn samples_csv(ev: &Evaluation) -> String {
    let future = ev.errors.first().map(|e| e.len()).unwrap_or(0);
    let mut s = String::from("action,subaction,start,first_future,phase");
    for k in 1..=future {
        let _ = write!(s, ",mpjpe_{k}");
    }
    s.push('\n');
    for (i, (pt, errs)) in ev.points.iter().zip(&ev.errors).enumerate() {
        let _ = write!(
            s,
            "{},{},{},{},",
            pt.action,
            pt.subaction,
            pt.sample.start,
            pt.sample.start + ev.history
        );
        if let Some(ph) = &ev.phases {
            let _ = write!(s, "{:.4}", ph.phase[i]);
        }
        for e in errs {
            let _ = write!(s, ",{e:.3}");
        }
        s.push('\n');
    }
    s
}

/// Markdown table of a report: one row per action and the average.
pub fn markdown_table(r: &MpjpeReport) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "MPJPE (mm), model {}, protocol {}\n",
        r.model, r.protocol
    );
    let _ = write!(s, "| action |");
    for ms in &r.frames_ms {
        let _ = write!(s, " {ms:.0} ms |");
    }
    let _ = write!(s, "\n|---|");
    for _ in &r.frames_ms {
        let _ = write!(s, "---|");
    }
    s.push('\n');
    let rows = r
        .actions
        .iter()
        .map(|(a, v)| (a.as_str(), v))
        .chain([("average", &r.average)]);
    for (a, v) in rows {
        let _ = write!(s, "| {a} |");
        for x in v {
            let _ = write!(s, " {x:.2} |");
        }
        s.push('\n');
    }
    s
}

/// CSV of a report: action, frame, ms, mpjpe.
pub fn mpjpe_csv(r: &MpjpeReport) -> String {
    let mut s = String::from("action,frame,ms,mpjpe_mm\n");
    let rows = r
        .actions
        .iter()
        .map(|(a, v)| (a.as_str(), v))
        .chain([("average", &r.average)]);
    for (a, v) in rows {
        for (k, x) in v.iter().enumerate() {
            let _ = writeln!(s, "{a},{},{},{x:.4}", k + 1, r.frames_ms[k]);
        }
    }
    s
}

/// predictions.csv: action, subaction, start frame, future frame, joint, x, y, z.
pub fn predictions_csv(ev: &Evaluation) -> String {
    let mut s = String::from("action,subaction,start,future_frame,joint,x,y,z\n");
    for (pt, pred) in ev.points.iter().zip(&ev.predictions) {
        for (k, pose) in pred.iter().enumerate() {
            for (j, p) in pose.iter().enumerate() {
                let _ = writeln!(
                    s,
                    "{},{},{},{},{j},{:.3},{:.3},{:.3}",
                    pt.action,
                    pt.subaction,
                    pt.sample.start,
                    k + 1,
                    p.x,
                    p.y,
                    p.z
                );
            }
        }
    }
    s
}

/// Write an evaluation folder atomically: mpjpe.json, mpjpe.csv, mpjpe.md, predictions.csv.
pub fn write_evaluation(
    out: &Path,
    ev: &Evaluation,
    figures: &dyn crate::Figures,
) -> anyhow::Result<()> {
    let staging = motion::atomic::StagingDir::for_stage(out, "eval", &[])?;
    let p = staging.path();
    // Errors name the file (the standard library's do not).
    let write =
        |name: &str, text: String| motion::atomic::write_file(&p.join(name), text.as_bytes());
    write("mpjpe.json", serde_json::to_string_pretty(&ev.report)?)?;
    write("mpjpe.csv", mpjpe_csv(&ev.report))?;
    write("mpjpe.md", markdown_table(&ev.report))?;
    write("predictions.csv", predictions_csv(ev))?;
    write("samples.csv", samples_csv(ev))?;
    if let Some(ph) = &ev.phases {
        write("phase.json", serde_json::to_string_pretty(ph)?)?;
    }
    let series = vec![(ev.report.model.clone(), ev.report.average.clone())];
    figures.evaluation(
        &p.join("mpjpe.png"),
        "MPJPE per future frame (S5)",
        &ev.report.frames_ms,
        &series,
    )?;
    staging.commit()?;
    Ok(())
}

/// Read `RUN/mpjpe.json` (RUN an evaluation folder, or the file itself).
pub fn read_report(run: &Path) -> anyhow::Result<MpjpeReport> {
    let path = if run.is_dir() {
        run.join("mpjpe.json")
    } else {
        run.to_path_buf()
    };
    let text =
        motion::format::read_text(&path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    serde_json::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{}:{}: field mpjpe: {e}", path.display(), e.line()))
}

/// Side-by-side markdown table of the average MPJPE per future frame.
pub fn compare_table(runs: &[(String, MpjpeReport)]) -> String {
    let mut s = String::new();
    let frames = runs.first().map(|(_, r)| r.frames_ms.len()).unwrap_or(0);
    let _ = write!(s, "| run | protocol |");
    for k in 1..=frames {
        let _ = write!(s, " {} |", k);
    }
    let _ = write!(s, "\n|---|---|");
    for _ in 0..frames {
        let _ = write!(s, "---|");
    }
    s.push('\n');
    for (name, r) in runs {
        let _ = write!(s, "| {name} | {} |", r.protocol);
        for x in &r.average {
            let _ = write!(s, " {x:.2} |");
        }
        s.push('\n');
    }
    s
}
