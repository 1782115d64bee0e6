//! `neft export`: one sequence's ground truth and, with a checkpoint, the model's
//! rolling prediction, as BVH and glTF binary, in a folder that appears atomically.
//!
//! Layout of `--out O`: `O/S5/walking_1/gt.{bvh,glb}`, `O/S5/walking_1/pred.{bvh,glb}`
//! and `O/manifest.json` (inputs with SHA-256, parameters, version, files written,
//! how well the prediction's rotations reproduce its positions).
//!
//! Both files are at the protocol's 25 Hz (every 2nd frame from frame 0) with the
//! root zeroed, frame for frame aligned; `--keep-root` keeps the ground truth's
//! integrated root trajectory and places each predicted pose on the ground truth's
//! root at that frame (the model predicts poses in the root's frame only).
//! `--rate 50` exports ground truth only, at the release's 50 Hz.
//!
//! The prediction covers the whole sequence: from frame H (the model's history
//! length) on, blocks of F future frames (10) are each predicted from the H
//! observed ground-truth frames before the block (rolling; the last block is cut to
//! the sequence). Frames 0..H have no prediction: they are the ground truth copied,
//! which the manifest records (`prediction.copied_frames`).

use crate::manifest::{
    ExportFile, ExportManifest, ExportParameters, ExportPrediction, InputFile, InputKind, Kind,
};
use anyhow::{bail, Context, Result};
use export::sequence::{export_ground_truth, export_prediction, rolling_prediction, Format};
use indicatif::{ProgressBar, ProgressStyle};
use model::data::PeriodSource;
use motion::dataset::SequenceId;
use motion::fk::{positions, root_trajectory, FkOptions, Pose};
use motion::manifest::{sha256_file, MANIFEST_FILE};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args, Clone, Debug)]
pub struct ExportArgs {
    /// Data folder in the Human3.6M layout (raw or retimed).
    #[arg(long)]
    pub data: PathBuf,
    /// The sequence, e.g. S5/walking_1.
    #[arg(long)]
    pub sequence: SequenceId,
    /// A trained checkpoint folder: also export its rolling prediction.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Formats, comma-separated: bvh, glb.
    #[arg(long, value_delimiter = ',', default_value = "bvh,glb")]
    pub format: Vec<Format>,
    /// Output folder; it appears atomically.
    #[arg(long)]
    pub out: PathBuf,
    /// Frame rate of the files: 25 (the protocol) or 50 (ground truth only).
    #[arg(long, default_value_t = 25)]
    pub rate: u32,
    /// The sequence's cycle period in 25 Hz frames, when the data folder has no
    /// retiming manifest (needed by multi-window models; above 0, at most 1000).
    #[arg(long, value_parser = crate::limits::positive(model::config::MAX_PERIOD_25HZ))]
    pub period: Option<f64>,
    /// Keep the root trajectory instead of zeroing it.
    #[arg(long)]
    pub keep_root: bool,
    /// Length unit of the BVH files: mm (the data's, and what `neft check-bvh`
    /// expects by default), cm, or m (Blender's importer at its default scale).
    #[arg(long, default_value = "mm")]
    pub units: export::bvh::Units,
    /// Rest (bind) pose of the files: h36m (the skeleton's own: arms straight up,
    /// both hands at one point) or tpose (arms out to the sides, for retargeting
    /// and skinning); the motion is the same in world space. Default: h36m for
    /// the BVH (the data's own offsets), tpose for the glb.
    #[arg(long)]
    pub rest: Option<export::bvh::Rest>,
}

impl ExportArgs {
    fn bvh_rest(&self) -> export::bvh::Rest {
        self.rest.unwrap_or(export::bvh::Rest::H36m)
    }

    fn glb_rest(&self) -> export::bvh::Rest {
        self.rest.unwrap_or(export::bvh::Rest::TPose)
    }
}

/// Rewrite the glb among `files` with the chosen options.
fn rewrite_glb(
    files: &[PathBuf],
    motion: &export::skeletal::SkeletalMotion,
    opts: &export::gltf::GlbOptions,
) -> Result<()> {
    if *opts == export::gltf::GlbOptions::default() {
        return Ok(());
    }
    for f in files
        .iter()
        .filter(|f| f.extension().is_some_and(|e| e == "glb"))
    {
        export::gltf::write_glb_with(f, motion, opts)
            .with_context(|| format!("writing {}", f.display()))?;
    }
    Ok(())
}

/// Rewrite the BVH among `files` with the chosen options (the shared writers write mm).
fn rewrite_bvh(
    files: &[PathBuf],
    motion: &export::skeletal::SkeletalMotion,
    opts: &export::bvh::WriteOptions,
) -> Result<()> {
    if *opts == export::bvh::WriteOptions::default() {
        return Ok(());
    }
    for f in files
        .iter()
        .filter(|f| f.extension().is_some_and(|e| e == "bvh"))
    {
        export::bvh::write_bvh_with(f, motion, opts)
            .with_context(|| format!("writing {}", f.display()))?;
    }
    Ok(())
}

/// What the export needs from a trained model.
pub trait PosePredictor {
    /// Observed frames (25 Hz) one prediction needs.
    fn history_frames(&self, period_25hz: f64) -> usize;
    /// Frames predicted at once.
    fn future_frames(&self) -> usize;
    /// Whether the cycle period matters (more than one window).
    fn needs_period(&self) -> bool;
    /// The next `future_frames()` poses (root zeroed, mm) after `history`.
    fn predict(&self, history: &[Pose], period_25hz: f64) -> Result<Vec<Pose>>;
}

/// The folders the export reads (its output may not overlap them).
fn export_inputs(a: &ExportArgs) -> Vec<&Path> {
    let mut v = vec![a.data.as_path()];
    v.extend(a.checkpoint.as_deref());
    v
}

/// Load a checkpoint as a predictor.
pub fn load_predictor(checkpoint: &Path) -> Result<Box<dyn PosePredictor>> {
    let p = model::Predictor::load(checkpoint)
        .with_context(|| format!("{}: cannot load the checkpoint", checkpoint.display()))?;
    Ok(Box::new(p))
}

impl PosePredictor for model::Predictor {
    fn history_frames(&self, period_25hz: f64) -> usize {
        model::Predictor::history_frames(self, period_25hz)
    }
    fn future_frames(&self) -> usize {
        model::Predictor::future_frames(self)
    }
    fn needs_period(&self) -> bool {
        self.config().windows > 1
    }
    fn predict(&self, history: &[Pose], period_25hz: f64) -> Result<Vec<Pose>> {
        model::Predictor::predict(self, history, period_25hz)
    }
}

/// The sequence's period (25 Hz frames) and where it came from: the data folder's
/// retiming manifest (or a synthetic folder's own anchor CSV), as `neft eval`
/// finds it, else `--period`; `None` when neither gives one.
fn period_for(a: &ExportArgs, source: &PeriodSource) -> Result<Option<(f64, String)>> {
    let from = match source {
        PeriodSource::Manifest(_, p) => format!("retiming manifest {}", p.display()),
        PeriodSource::Anchors(_, p) => format!("anchor CSV {}", p.display()),
        PeriodSource::None => String::new(),
    };
    if let Some(p) = source.period_25hz(&a.sequence)? {
        if a.period.is_some() {
            eprintln!("warning: --period ignored: the {from} gives the period");
        }
        return Ok(Some((p, from)));
    }
    match a.period {
        Some(p) if p.is_finite() && p > 0.0 => Ok(Some((p, "--period".into()))),
        Some(p) => bail!("--period {p}: must be a positive number of 25 Hz frames"),
        None => Ok(None),
    }
}

/// The period a predictor is called with: required by multi-window models.
fn model_period(
    a: &ExportArgs,
    source: &PeriodSource,
    model: &dyn PosePredictor,
) -> Result<(f64, String)> {
    match period_for(a, source)? {
        Some(p) => Ok(p),
        None if !model.needs_period() => Ok((0.0, "not needed (one window)".into())),
        None => bail!(
            "{}: no retiming manifest with {} and no --period: this model's older windows need the cycle period (25 Hz frames)",
            a.data.display(),
            a.sequence
        ),
    }
}

fn file_entry(root: &Path, path: &Path, frames: usize) -> Result<ExportFile> {
    let rel = path.strip_prefix(root).unwrap_or(path);
    Ok(ExportFile {
        path: rel.to_path_buf(),
        sha256: sha256_file(path)?,
        frames,
    })
}

fn input_file(path: &Path, kind: Option<InputKind>) -> Result<InputFile> {
    Ok(InputFile {
        path: path.to_path_buf(),
        sha256: sha256_file(path)?,
        kind,
    })
}

/// Hashes of the files of a checkpoint folder (or of the file itself).
fn checkpoint_inputs(dir: &Path) -> Result<Vec<InputFile>> {
    let mut out = Vec::new();
    if dir.is_file() {
        out.push(input_file(dir, None)?);
        return Ok(out);
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("{}: cannot read the checkpoint folder", dir.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    for f in files {
        out.push(input_file(&f, None)?);
    }
    Ok(out)
}

/// The checks of `neft export`'s flags that need no input (for `neft all`, before
/// any stage runs); returns the frame step of `--rate`.
pub fn check_args(a: &ExportArgs) -> Result<usize> {
    anyhow::ensure!(!a.format.is_empty(), "--format: nothing to write");
    let every = match a.rate {
        25 => 2,
        50 => 1,
        r => bail!("--rate {r}: expected 25 (the protocol) or 50 (the release)"),
    };
    if every == 1 && a.checkpoint.is_some() {
        bail!("--rate 50 exports ground truth only (the model predicts at 25 Hz): drop --checkpoint or use --rate 25");
    }
    Ok(every)
}

pub fn run(a: &ExportArgs) -> Result<()> {
    let t0 = Instant::now();
    let every = check_args(a)?;
    let mut formats: Vec<Format> = Vec::new();
    for f in &a.format {
        if !formats.contains(f) {
            formats.push(*f);
        }
    }
    motion::atomic::check_output(&a.out, "export", &export_inputs(a))?;
    let src = a.sequence.path_in(&a.data);
    let motion = motion::format::read_motion(&src)?;
    anyhow::ensure!(!motion.is_empty(), "{}: no frames", src.display());
    let periods = PeriodSource::for_folder(&a.data, None)?;
    if let PeriodSource::Manifest(m, _) = &periods {
        m.check_frames(&a.data, &a.sequence, motion.len())?;
    }
    // Load the model and its period before writing anything.
    let predictor = match &a.checkpoint {
        Some(c) => {
            let model = load_predictor(c)?;
            let period = model_period(a, &periods, model.as_ref())?;
            Some((model, period))
        }
        None => None,
    };

    let staging = motion::atomic::StagingDir::for_stage(&a.out, "export", &export_inputs(a))
        .with_context(|| format!("{}: cannot create the output folder", a.out.display()))?;
    let root = staging.path().to_path_buf();
    let seq_dir = root.join(a.sequence.relative_path().with_extension(""));
    std::fs::create_dir_all(&seq_dir)?;
    let bvh_opts = export::bvh::WriteOptions {
        units: a.units,
        rest: a.bvh_rest(),
    };
    let (gt, gt_files) = export_ground_truth(
        &motion,
        every,
        a.keep_root,
        &seq_dir.join(Kind::GroundTruth),
        &formats,
    )?;
    rewrite_bvh(&gt_files, &gt, &bvh_opts)?;
    // A root-zeroed glb stands on the floor (y = 0) for viewers and animators;
    // the BVH keeps the protocol's coordinates, which `neft check-bvh` compares.
    let mut lift_mm = if a.keep_root {
        0.0
    } else {
        export::skeletal::floor_lift_mm(&gt)
    };
    let mut inputs = vec![input_file(&src, Some(InputKind::Sequence))?];
    if a.data.join(MANIFEST_FILE).is_file() {
        let p = a.data.join(MANIFEST_FILE);
        inputs.push(input_file(&p, Some(InputKind::RetimingManifest))?);
    }
    let mut prediction = None;
    let mut pred = None;
    if let (Some((model, (period, period_source))), Some(ckpt)) = (&predictor, &a.checkpoint) {
        inputs.extend(checkpoint_inputs(ckpt)?);
        let observed = positions(
            &motion,
            FkOptions {
                every: 2,
                keep_root: false,
            },
        );
        let history = model.history_frames(*period);
        let future = model.future_frames();
        // A prediction needs its whole history and one frame after it; a shorter
        // sequence would export the ground truth copied under the prediction's name.
        anyhow::ensure!(
            observed.len() > history,
            "{}: {} frames at 25 Hz, but the model needs {} frames of history (and one more to predict); nothing was written",
            src.display(),
            observed.len(),
            history
        );
        let calls = observed
            .len()
            .saturating_sub(history)
            .div_ceil(future.max(1));
        let bar = ProgressBar::new(calls as u64).with_style(
            ProgressStyle::with_template(
                "predict {bar:30} {pos}/{len} blocks  {elapsed} (eta {eta})",
            )
            .unwrap(),
        );
        let rolled = rolling_prediction(&observed, history, future, |h| {
            bar.inc(1);
            model.predict(h, *period)
        })?;
        bar.finish_and_clear();
        let mut poses = rolled.poses;
        if a.keep_root {
            // Place every root-frame pose on the ground truth's root at that frame.
            let traj = root_trajectory(&motion);
            for (i, p) in poses.iter_mut().enumerate() {
                let r = &traj[2 * i];
                let g = r.rotation.transpose();
                for v in p.iter_mut() {
                    *v = g * *v + r.translation;
                }
            }
        }
        let (solved, pred_files) =
            export_prediction(&poses, 0.04, &seq_dir.join(Kind::Prediction), &formats)?;
        rewrite_bvh(&pred_files, &solved.motion, &bvh_opts)?;
        if !a.keep_root {
            // One height for both, so that they stand side by side.
            lift_mm = lift_mm.max(export::skeletal::floor_lift_mm(&solved.motion));
        }
        pred = Some((solved.motion.clone(), pred_files, poses.len()));
        let copied = rolled.horizon.iter().take_while(|h| **h == 0).count();
        eprintln!(
            "prediction: {} frames ({} copied from ground truth), rotations reproduce the predicted positions to {:.3} mm mean, {:.3} mm max",
            poses.len(),
            copied,
            solved.fit.mean,
            solved.fit.max
        );
        prediction = Some(ExportPrediction {
            checkpoint: Some(ckpt.clone()),
            period_25hz: (model.needs_period() || *period > 0.0).then_some(*period),
            period_source: period_source.clone(),
            history_frames: history,
            future_frames: future,
            copied_frames: Some(copied),
            copied_note: "frames before the first full history are the ground truth copied".into(),
            horizon: rolled.horizon,
            fit_mean_mm: solved.fit.mean,
            fit_max_mm: solved.fit.max,
            fit_note: "skeleton FK of the solved rotations vs the predicted positions (bone lengths fixed)".into(),
        });
    }
    let glb_opts = export::gltf::GlbOptions {
        rest: a.glb_rest(),
        lift_mm,
    };
    rewrite_glb(&gt_files, &gt, &glb_opts)?;
    let mut files = Vec::new();
    for f in &gt_files {
        files.push(file_entry(&root, f, gt.len())?);
    }
    if let Some((motion, pred_files, frames)) = &pred {
        rewrite_glb(pred_files, motion, &glb_opts)?;
        for f in pred_files {
            files.push(file_entry(&root, f, *frames)?);
        }
    }
    let manifest = ExportManifest {
        stage: "export".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        inputs,
        parameters: ExportParameters {
            sequence: a.sequence.to_string(),
            rate_hz: a.rate,
            frame_time_s: gt.frame_time,
            formats: formats.iter().map(|f| f.extension().to_string()).collect(),
            keep_root: a.keep_root,
            bvh_units: a.units.name().to_string(),
            bvh_rest: a.bvh_rest().to_string(),
            glb_rest: a.glb_rest().to_string(),
            glb_lift_mm: lift_mm,
            units: format!("{}, Y up (BVH); m, Y up (glTF)", a.units),
            bvh_rotation_order: "ZXY (Zrotation Xrotation Yrotation, R = Rz·Rx·Ry)".into(),
        },
        files,
        prediction,
        seconds: t0.elapsed().as_secs_f64(),
    };
    crate::manifest::write(&root.join(MANIFEST_FILE), &manifest)?;
    let out = staging.commit()?;
    eprintln!(
        "exported {} ({} frames at {} Hz) to {}",
        a.sequence,
        gt.len(),
        a.rate,
        out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use export::bvh::Bvh;

    /// A predictor that repeats the last observed pose, moved by a constant offset
    /// per step so that its output is not bone-length consistent.
    struct Repeat;
    impl PosePredictor for Repeat {
        fn history_frames(&self, _: f64) -> usize {
            50
        }
        fn future_frames(&self) -> usize {
            10
        }
        fn needs_period(&self) -> bool {
            false
        }
        fn predict(&self, h: &[Pose], _: f64) -> Result<Vec<Pose>> {
            let last = *h.last().unwrap();
            Ok((1..=10)
                .map(|k| {
                    let mut p = last;
                    p[19].x += k as f64;
                    p[19].y += k as f64;
                    p[19].z += k as f64;
                    p
                })
                .collect())
        }
    }

    fn args(data: &Path, out: &Path) -> ExportArgs {
        ExportArgs {
            data: data.into(),
            sequence: "S5/walking_1".parse().unwrap(),
            checkpoint: None,
            format: vec![Format::Bvh, Format::Glb],
            out: out.into(),
            rate: 25,
            period: None,
            keep_root: false,
            units: export::bvh::Units::Mm,
            rest: None,
        }
    }

    #[test]
    fn ground_truth_export_writes_files_and_manifest() {
        let Some(data) = testkit::h36m_dir() else {
            return;
        };
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path().join("out");
        run(&args(&data, &out)).unwrap();
        let bvh = Bvh::read(&out.join("S5/walking_1/gt.bvh")).unwrap();
        let m = motion::format::read_motion(&data.join("S5/walking_1.txt")).unwrap();
        assert_eq!(bvh.frames.len(), m.len().div_ceil(2));
        assert!(out.join("S5/walking_1/gt.glb").is_file());
        let man: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join(MANIFEST_FILE)).unwrap())
                .unwrap();
        assert_eq!(man["files"].as_array().unwrap().len(), 2);
        assert_eq!(man["inputs"][0]["sha256"].as_str().unwrap().len(), 64);
        // Failure leaves the previous output untouched and no staging folder.
        let mut bad = args(&data, &out);
        bad.sequence = "S5/walking_9".parse().unwrap();
        assert!(run(&bad).is_err());
        assert!(out.join("S5/walking_1/gt.bvh").is_file());
        let mut r50 = args(&data, &tmp.path().join("o50"));
        r50.checkpoint = Some(tmp.path().into());
        r50.rate = 50;
        assert!(run(&r50)
            .unwrap_err()
            .to_string()
            .contains("ground truth only"));
        assert_eq!(
            std::fs::read_dir(tmp.path()).unwrap().count(),
            1,
            "only the committed folder"
        );
    }

    #[test]
    fn rolling_prediction_files_are_aligned_with_ground_truth() {
        let Some(data) = testkit::h36m_dir() else {
            return;
        };
        let m = motion::format::read_motion(&data.join("S5/walking_1.txt")).unwrap();
        let observed = positions(
            &m,
            FkOptions {
                every: 2,
                keep_root: false,
            },
        );
        let model = Repeat;
        let rolled = rolling_prediction(&observed, 50, 10, |h| model.predict(h, 0.0)).unwrap();
        assert_eq!(rolled.poses.len(), observed.len());
        let tmp = tempfile::tempdir().unwrap();
        let (solved, files) = export_prediction(
            &rolled.poses,
            0.04,
            &tmp.path().join("pred"),
            &[Format::Bvh],
        )
        .unwrap();
        let back = Bvh::read(&files[0]).unwrap().h36m_positions().unwrap();
        assert_eq!(back.len(), observed.len());
        // Copied frames are the ground truth; predicted ones are the repeated pose.
        assert!((back[10][3] - observed[10][3]).length() < 1e-3);
        assert!((back[55][3] - observed[49][3]).length() < 1e-3);
        eprintln!(
            "repeat-last predictor (hand displaced): fit mean {:.3} mm, max {:.3} mm",
            solved.fit.mean, solved.fit.max
        );
        assert!(solved.fit.mean < 1.0);
    }

    #[test]
    fn export_with_a_model_checkpoint() {
        let Some(data) = testkit::h36m_dir() else {
            return;
        };
        let tmp = tempfile::tempdir().unwrap();
        // A small untrained model: the wiring, not the accuracy, is under test.
        let cfg = model::ModelConfig {
            hidden: 16,
            stages: 1,
            conv_channels: 16,
            ..Default::default()
        };
        let ckpt = tmp.path().join("ckpt");
        model::checkpoint::save_model(&ckpt, &model::Net::new(&cfg, 3).unwrap()).unwrap();
        let out = tmp.path().join("out");
        let mut a = args(&data, &out);
        a.sequence = "S5/walking_2".parse().unwrap();
        a.checkpoint = Some(ckpt);
        a.format = vec![Format::Bvh];
        run(&a).unwrap();
        let gt = Bvh::read(&out.join("S5/walking_2/gt.bvh")).unwrap();
        let pred = Bvh::read(&out.join("S5/walking_2/pred.bvh")).unwrap();
        assert_eq!(gt.frames.len(), pred.frames.len());
        let (g, p) = (gt.h36m_positions().unwrap(), pred.h36m_positions().unwrap());
        // Before the first full history the prediction is the ground truth.
        assert!((g[49][8] - p[49][8]).length() < 1e-3);
        assert!((g[60][8] - p[60][8]).length() > 1e-3);
        let man: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join(MANIFEST_FILE)).unwrap())
                .unwrap();
        assert_eq!(man["prediction"]["copied_frames"], 50);
        assert!(man["prediction"]["fit_mean_mm"]
            .as_f64()
            .unwrap()
            .is_finite());
        // A multi-window model without a period is refused before anything is written.
        let cfg3 = model::ModelConfig { windows: 3, ..cfg };
        let ckpt3 = tmp.path().join("ckpt3");
        model::checkpoint::save_model(&ckpt3, &model::Net::new(&cfg3, 3).unwrap()).unwrap();
        a.checkpoint = Some(ckpt3);
        a.out = tmp.path().join("out3");
        let e = run(&a).unwrap_err().to_string();
        assert!(e.contains("--period"), "{e}");
        assert!(!a.out.exists());
    }
}
