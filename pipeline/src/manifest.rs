//! The manifests of the export, render and sheets stages: one definition each,
//! written by the stage and read by the stages after it.
//!
//! Every manifest is written with its keys in sorted order (through
//! [`serde_json::Value`], whose objects sort their keys), whatever the order of
//! the fields here. Readers take what a field-less or older manifest lacks as
//! absent (`#[serde(default)]`).

use anyhow::{Context, Result};
use motion::manifest::MANIFEST_FILE;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Ground truth or prediction: a row of a sheet, a sub-folder of an export or render.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub enum Kind {
    #[serde(rename = "gt")]
    GroundTruth,
    #[serde(rename = "pred")]
    Prediction,
}

impl Kind {
    /// Both, ground truth first (the order of rows and folders).
    pub const ALL: [Kind; 2] = [Kind::GroundTruth, Kind::Prediction];

    /// The name in files and folders.
    pub fn name(self) -> &'static str {
        match self {
            Kind::GroundTruth => "gt",
            Kind::Prediction => "pred",
        }
    }
}

impl std::fmt::Display for Kind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl AsRef<Path> for Kind {
    fn as_ref(&self) -> &Path {
        Path::new(self.name())
    }
}

/// Write a manifest as pretty JSON with sorted keys, atomically.
pub fn write<T: Serialize>(path: &Path, manifest: &T) -> Result<()> {
    let text = to_pretty(manifest)?;
    motion::atomic::write_file(path, text.as_bytes())?;
    Ok(())
}

/// Compact JSON with sorted keys.
pub fn to_compact<T: Serialize>(value: &T) -> Result<String> {
    Ok(serde_json::to_string(&serde_json::to_value(value)?)?)
}

/// Pretty JSON with sorted keys.
pub fn to_pretty<T: Serialize>(value: &T) -> Result<String> {
    Ok(serde_json::to_string_pretty(&serde_json::to_value(value)?)?)
}

/// A stage folder's manifest, if it has one that reads as `T`.
pub fn read_in<T: for<'de> Deserialize<'de>>(dir: &Path) -> Option<T> {
    let text = motion::format::read_text(&dir.join(MANIFEST_FILE)).ok()?;
    serde_json::from_str(&text).ok()
}

/// A stage folder's manifest; `missing` says what to do without one.
pub fn read<T: for<'de> Deserialize<'de>>(dir: &Path, missing: &str) -> Result<(PathBuf, T)> {
    let path = dir.join(MANIFEST_FILE);
    let text = motion::format::read_text(&path)
        .with_context(|| format!("{}: {missing}", path.display()))?;
    let value = serde_json::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{}:{}: not valid JSON: {e}", path.display(), e.line()))?;
    Ok((path, value))
}

/// An input file and its hash.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct InputFile {
    pub path: PathBuf,
    pub sha256: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kind: Option<InputKind>,
}

/// What an export input is (checkpoint files say nothing).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum InputKind {
    #[serde(rename = "sequence")]
    Sequence,
    #[serde(rename = "retiming manifest")]
    RetimingManifest,
}

/// `neft export`'s manifest.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct ExportManifest {
    pub stage: String,
    pub version: String,
    pub inputs: Vec<InputFile>,
    pub parameters: ExportParameters,
    pub files: Vec<ExportFile>,
    /// Absent (null) for ground truth alone.
    pub prediction: Option<ExportPrediction>,
    pub seconds: f64,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct ExportParameters {
    pub sequence: String,
    pub rate_hz: u32,
    pub frame_time_s: f64,
    pub formats: Vec<String>,
    pub keep_root: bool,
    pub bvh_units: String,
    pub bvh_rest: String,
    /// The glb's bind pose (`h36m` or `tpose`).
    pub glb_rest: String,
    /// Added to the glb's root height in every frame (mm): a root-zeroed export
    /// stands on y = 0.
    pub glb_lift_mm: f64,
    pub units: String,
    pub bvh_rotation_order: String,
}

/// A file written by the export (path relative to its folder).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct ExportFile {
    pub path: PathBuf,
    pub sha256: String,
    pub frames: usize,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct ExportPrediction {
    /// The checkpoint the predictions came from: the model.
    pub checkpoint: Option<PathBuf>,
    /// The cycle period the model was called with; null when it needs none.
    pub period_25hz: Option<f64>,
    pub period_source: String,
    pub history_frames: usize,
    pub future_frames: usize,
    /// Leading prediction frames that are copied ground truth.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub copied_frames: Option<usize>,
    pub copied_note: String,
    pub horizon: Vec<usize>,
    pub fit_mean_mm: f64,
    pub fit_max_mm: f64,
    pub fit_note: String,
}

impl ExportManifest {
    /// The model the predictions came from (its checkpoint).
    pub fn model(&self) -> Option<&Path> {
        self.prediction.as_ref()?.checkpoint.as_deref()
    }

    /// The retiming manifest the export read, if any.
    pub fn retiming_manifest(&self) -> Option<&Path> {
        self.inputs
            .iter()
            .find(|i| i.kind == Some(InputKind::RetimingManifest))
            .map(|i| i.path.as_path())
    }
}

/// `neft render`'s manifest.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct RenderManifest {
    pub stage: String,
    pub version: String,
    pub engine: String,
    pub params: RenderParams,
    /// The model of the export rendered, if it names one.
    pub model: Option<PathBuf>,
    pub inputs: Vec<RenderInput>,
    pub sequences: Vec<RenderedSequence>,
    pub timings: RenderTimings,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct RenderParams {
    pub size: u32,
    pub frames: Option<String>,
    pub keep_root: bool,
    pub projection: String,
    pub depth: String,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct RenderTimings {
    pub total_s: f64,
    pub render_s: f64,
    pub frames_rendered: usize,
    pub frames_per_s: f64,
}

/// A file a sequence was rendered from.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RenderInput {
    pub path: PathBuf,
    pub sha256: String,
    pub sequence: String,
    pub kind: Kind,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct RenderedSequence {
    pub name: String,
    pub kinds: BTreeMap<Kind, RenderedFrames>,
    pub cycle: Option<GaitCycle>,
    /// A rig other than Human3.6M (from --bvh).
    pub rig: Option<RigInfo>,
    pub view: String,
    pub near: f64,
    pub far: f64,
    pub camera: Option<export::scene::Camera>,
    /// For a walk that turns: one camera per gait cycle, following its heading
    /// (`camera` is the first); absent where one camera sees the whole clip.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub turns: Option<Vec<CameraSpan>>,
}

/// The camera that sees frames `[first, end)` of a sequence.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraSpan {
    pub frames: [usize; 2],
    pub camera: export::scene::Camera,
}

/// The frames rendered of one kind of a sequence.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct RenderedFrames {
    /// Older manifests give only `frames`.
    pub frame_list: Option<Vec<usize>>,
    pub total_frames: usize,
    pub rendered_now: usize,
    pub dir: String,
    /// `[first, last + 1]`, when the frames are consecutive.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub frames: Option<[usize; 2]>,
    /// Leading prediction frames that are copied ground truth.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub copied_frames: Option<usize>,
}

/// A gait cycle: its first frame, period (frames) and where it came from.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct GaitCycle {
    pub start: usize,
    pub period: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
}

/// What `neft render` made of a --bvh file's rig.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct RigInfo {
    /// `mm`, `cm`, `m`, `in`, or `fitted` (no unit gave a human height: scaled to 1.75 m).
    pub units: String,
    /// How the unit was found, in words.
    #[serde(default)]
    pub units_note: String,
    #[serde(default)]
    pub mm_per_unit: f64,
    /// The joint that carries the body (below any dummy root).
    #[serde(default)]
    pub body_root: String,
    /// Where the up axis came from (`--up`, the motion, the rest pose).
    #[serde(default)]
    pub up_source: String,
    pub units_detected: bool,
    pub height_mm: f64,
    pub up: glam::DVec3,
    pub forward: glam::DVec3,
    pub travels: bool,
    pub fps: f64,
    pub joints: serde_json::Value,
    pub h36m_body: bool,
}

/// A rendered kind's skeleton file, for the overlays.
pub const SKELETON_FILE: &str = "skeleton.json";

/// The skeleton as the render's camera sees it: bones and the joints' pixel
/// positions per rendered frame.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SkeletonFile {
    /// (parent, child) joint indices.
    pub bones: Vec<(usize, usize)>,
    pub width: u32,
    pub height: u32,
    /// Frame → the joints' (column, row) in pixels.
    pub joints2d: BTreeMap<usize, Vec<[f64; 2]>>,
}

/// `neft render`'s check that frames on disk belong to the very same scene,
/// inputs and engine (`OUT/<sequence>/scene.json`).
#[derive(Clone, Debug, Serialize)]
pub struct SceneFile<'a> {
    pub engine: &'static str,
    pub scene: &'a export::scene::Scene,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub turns: Option<Vec<CameraSpan>>,
    pub inputs: BTreeMap<Kind, String>,
    pub keep_root: bool,
    pub units: Option<&'static str>,
    pub script_sha256: Option<String>,
}

/// `neft sheets`' manifest.
#[derive(Clone, Debug, Serialize)]
pub struct SheetsManifest {
    pub stage: String,
    pub version: String,
    pub inputs: Vec<InputFile>,
    pub template: InputFile,
    pub params: SheetsParams,
    pub model: Option<PathBuf>,
    pub sheets: Vec<SheetEntry>,
    pub selection: Vec<SheetSelection>,
    pub overlays: Vec<OverlayStrip>,
    pub timings: SheetsTimings,
}

/// The parameters of `neft sheets`, each preset default filled in.
#[derive(Clone, Debug, Serialize)]
pub struct SheetsParams {
    pub k: usize,
    pub frames: String,
    pub seeds: Vec<u64>,
    pub preset: String,
    pub cell: u32,
    pub checkpoint: String,
    pub controlnet: String,
    pub strength: f64,
    pub steps: u32,
    pub cfg: f64,
    pub sampler: String,
    pub scheduler: String,
    pub positive: String,
    pub negative: String,
}

/// One sheet's JSON (`sheet_NNNN.json`), which `neft comfy submit` reads field by
/// field, checking every name it gives ([`crate::cmd::comfy`]).
#[derive(Clone, Debug, Serialize)]
pub struct SheetInfo {
    pub sequence: String,
    pub index: usize,
    pub frames: Vec<usize>,
    pub rows: Vec<Kind>,
    pub model: Option<PathBuf>,
    pub width: u32,
    pub height: u32,
    pub cells: Vec<export::sheets::Cell>,
    /// The sheet image, beside this file.
    pub sheet: String,
    pub overlay: Option<String>,
    pub sheet_sha256: String,
    /// The name the workflow loads the image by on the server.
    pub upload_name: String,
    pub workflow: String,
    pub seeds: Vec<u64>,
    /// Workflow inputs (node, input) that take the seed and the image.
    pub seed_inputs: Vec<(String, String)>,
    pub image_inputs: Vec<(String, String)>,
}

#[derive(Clone, Debug, Serialize)]
pub struct SheetsTimings {
    pub total_s: f64,
}

/// One sheet in the sheets manifest: where its JSON is.
#[derive(Clone, Debug, Serialize)]
pub struct SheetEntry {
    pub sequence: String,
    pub index: usize,
    pub json: String,
}

/// How a sequence's sheets chose their frames.
#[derive(Clone, Debug, Serialize)]
pub struct SheetSelection {
    pub sequence: String,
    /// `cycle` or `consecutive`.
    pub frames: &'static str,
    pub cycle: Option<GaitCycle>,
}

/// A sequence's overlay strip.
#[derive(Clone, Debug, Serialize)]
pub struct OverlayStrip {
    pub sequence: String,
    pub strip: String,
    pub frames: Vec<usize>,
}

/// `neft comfy submit`'s manifest.
#[derive(Clone, Debug, Serialize)]
pub struct DiffuseManifest {
    pub stage: String,
    pub version: String,
    /// The first server given (the only one, usually).
    pub server: String,
    /// Every server given; each prompt names the one that ran it.
    pub servers: Vec<String>,
    pub inputs: Vec<InputFile>,
    pub prompts: Vec<PromptRecord>,
}

/// What became of one prompt.
#[derive(Clone, Debug, Serialize)]
pub struct PromptRecord {
    pub sequence: String,
    pub index: u64,
    /// The sheet's file stem.
    #[serde(rename = "sheet")]
    pub stem: String,
    pub seed: u64,
    pub prompt_id: Option<String>,
    /// `queued`, `success`, `refused` or `failed`.
    pub status: &'static str,
    pub message: Option<String>,
    pub images: Vec<PromptImage>,
    pub checkpoints: Vec<String>,
    pub controlnets: Vec<String>,
    /// The server that ran the prompt (after a failover, the last one).
    pub comfy_server: Option<String>,
    /// SHA-256 of the workflow queued (seed set, before the upload name): a rerun
    /// keeps an image only if its prompt is the same.
    pub workflow_sha256: String,
}

impl PromptRecord {
    /// Whether the prompt went through (or is still on its way).
    pub fn ok(&self) -> bool {
        matches!(self.status, "success" | "queued")
    }
}

/// An image a prompt made: the file written and where the server kept it.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct PromptImage {
    pub file: String,
    pub sha256: String,
    pub server: export::comfy::client::ImageRef,
}
