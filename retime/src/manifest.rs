//! The retime stage's manifest: per sequence what was done (anchors, repairs,
//! periods). What every manifest shares is in [`motion::manifest`].

use motion::dataset::SequenceId;
use motion::manifest::MANIFEST_FILE;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One correction of the anchor list.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Correction {
    /// `duplicate`, `spurious` (anchor dropped), `missed` (anchor inserted) or `moved`.
    pub kind: String,
    /// The anchor frame(s) concerned (50 Hz source frames).
    pub frames: Vec<usize>,
    /// What was done and why, for people.
    pub detail: String,
}

/// What retiming did to one sequence.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RetimedSequence {
    pub id: SequenceId,
    /// Source file (as given) and its SHA-256.
    pub source: String,
    pub source_sha256: String,
    /// The annotated or estimated period (50 Hz frames, may be fractional).
    pub period_requested: f64,
    /// The period of the output (50 Hz frames): every cycle lasts exactly this long.
    pub period: f64,
    /// Anchors as read (annotated) or detected, before repair.
    pub anchors_input: Vec<usize>,
    /// Anchors the warp used, after repair (50 Hz source frames).
    pub anchors_used: Vec<usize>,
    pub corrections: Vec<Correction>,
    pub frames_in: usize,
    pub frames_out: usize,
    /// Number of whole cycles in the output.
    pub cycles: usize,
}

impl RetimedSequence {
    /// The cycle period at the model's 25 Hz.
    pub fn period_25hz(&self) -> f64 {
        self.period / 2.0
    }
}

/// The manifest of `neft retime`'s output folder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RetimeManifest {
    pub stage: String,
    pub version: String,
    /// `csv` or `detected`.
    pub anchors: String,
    /// The anchor CSV and its hash, when one was used.
    pub anchors_csv: Option<String>,
    pub anchors_csv_sha256: Option<String>,
    /// How the period was rounded: `even` (to an even number of 50 Hz frames, so
    /// that half of it is a whole number of 25 Hz frames) or `none`.
    pub period_rounding: String,
    pub sequences: Vec<RetimedSequence>,
    pub seconds: f64,
}

impl RetimeManifest {
    /// Read `DIR/manifest.json` of a retimed folder.
    pub fn read(dir: &Path) -> Result<Self, motion::DataError> {
        let path = dir.join(MANIFEST_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| motion::DataError::io(&path, e))?;
        serde_json::from_str(&text).map_err(|e| motion::DataError::Field {
            path: path.clone(),
            line: e.line(),
            field: "manifest".into(),
            message: e.to_string(),
        })
    }
    pub fn sequence(&self, id: &SequenceId) -> Option<&RetimedSequence> {
        self.sequences.iter().find(|s| &s.id == id)
    }
}
