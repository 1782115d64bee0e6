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

/// The shortest period a manifest may give (50 Hz frames): one 25 Hz frame.
pub const MIN_PERIOD: f64 = 2.0;
/// The longest period a manifest may give (50 Hz frames), as for an anchor CSV's.
pub const MAX_PERIOD: f64 = crate::anchors::MAX_PERIOD;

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
        let text = motion::format::read_text(&path).map_err(|e| motion::DataError::io(&path, e))?;
        Self::parse(&text, &path)
    }

    /// [`RetimeManifest::read`] of text already read from `path` (named in errors).
    pub fn parse(text: &str, path: &Path) -> Result<Self, motion::DataError> {
        let path = path.to_path_buf();
        let m: RetimeManifest =
            serde_json::from_str(text).map_err(|e| motion::DataError::Field {
                path: path.clone(),
                line: e.line(),
                field: "manifest".into(),
                message: e.to_string(),
            })?;
        m.check(&path, text)?;
        Ok(m)
    }

    /// The periods and names a reader relies on: every period finite and within
    /// what the retime stage writes, every sequence listed once.
    fn check(&self, path: &Path, text: &str) -> Result<(), motion::DataError> {
        let line_of = |i: usize| entry_line(text, i, "period");
        if self.stage != "retime" {
            return Err(motion::DataError::Field {
                path: path.to_path_buf(),
                line: text
                    .lines()
                    .position(|l| l.contains("\"stage\""))
                    .map_or(0, |i| i + 1),
                field: "stage".into(),
                message: format!("{:?}: not the manifest of a retimed folder", self.stage),
            });
        }
        let mut seen = std::collections::HashSet::new();
        for (i, s) in self.sequences.iter().enumerate() {
            // The requested period may be below the output's (rounding lifts it).
            for (name, v, min, least) in [
                (
                    "period",
                    s.period,
                    MIN_PERIOD,
                    format!("at least {MIN_PERIOD}"),
                ),
                (
                    "period_requested",
                    s.period_requested,
                    f64::MIN_POSITIVE,
                    "above 0".to_string(),
                ),
            ] {
                if !(v.is_finite() && (min..=MAX_PERIOD).contains(&v)) {
                    return Err(motion::DataError::Field {
                        path: path.to_path_buf(),
                        line: line_of(i),
                        field: format!("sequences[{i}].{name} ({})", s.id),
                        message: format!(
                            "{v} is not a period: one is {least} and at most {MAX_PERIOD} frames at 50 Hz"
                        ),
                    });
                }
            }
            if !seen.insert(&s.id) {
                return Err(motion::DataError::Field {
                    path: path.to_path_buf(),
                    line: line_of(i),
                    field: format!("sequences[{i}].id"),
                    message: format!("{} is listed twice", s.id),
                });
            }
        }
        Ok(())
    }
    pub fn sequence(&self, id: &SequenceId) -> Option<&RetimedSequence> {
        self.sequences.iter().find(|s| &s.id == id)
    }

    /// Every listed sequence that `wanted` selects has its file in `dir` (one of
    /// `found`): a folder that lost a file is damaged, not smaller.
    pub fn check_present(
        &self,
        dir: &Path,
        found: &[&SequenceId],
        wanted: impl Fn(&SequenceId) -> bool,
    ) -> Result<(), motion::DataError> {
        for (i, s) in self.sequences.iter().enumerate() {
            if wanted(&s.id) && !found.contains(&&s.id) {
                return Err(entry_error(
                    dir,
                    i,
                    format!("sequences[{i}].id"),
                    format!(
                        "{} is listed but its file {} is missing; retime again",
                        s.id,
                        s.id.path_in(dir).display()
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The file of `id` as read has the frames the manifest says were written: one
    /// that differs was edited or cut after retiming, and its cycles no longer
    /// last one period.
    pub fn check_frames(
        &self,
        dir: &Path,
        id: &SequenceId,
        frames: usize,
    ) -> Result<(), motion::DataError> {
        let Some((i, s)) = self.sequences.iter().enumerate().find(|(_, s)| &s.id == id) else {
            return Ok(());
        };
        if s.frames_out == frames {
            return Ok(());
        }
        Err(entry_error(
            dir,
            i,
            format!("sequences[{i}].frames_out ({id})"),
            format!(
                "{} frames written, but {} has {frames}; retime again",
                s.frames_out,
                id.path_in(dir).display()
            ),
        ))
    }
}

/// An error in the `i`-th sequence's entry of `dir`'s manifest, at the line of its
/// `"id"` (the manifest is read again for it: errors only; 0 when it cannot be).
fn entry_error(dir: &Path, i: usize, field: String, message: String) -> motion::DataError {
    let path = dir.join(MANIFEST_FILE);
    let line = motion::format::read_text(&path).map_or(0, |text| entry_line(&text, i, "id"));
    motion::DataError::Field {
        path,
        line,
        field,
        message,
    }
}

/// The line of the `i`-th sequence's `"key":` in a manifest's text (pretty-printed,
/// so each key of an entry is on its own line), 0 when there is none.
fn entry_line(text: &str, i: usize, key: &str) -> usize {
    text.match_indices(&format!("\"{key}\":"))
        .nth(i)
        .map_or(0, |(at, _)| text[..at].lines().count())
}

#[cfg(test)]
mod tests {
    use super::entry_line;

    #[test]
    fn entry_line_finds_each_sequence_key() {
        let text = "{\n  \"sequences\": [\n    {\n      \"id\": \"S5/walking_1\",\n      \"period\": 80.0\n    },\n    {\n      \"id\": \"S5/walking_2\",\n      \"period\": 76.0\n    }\n  ]\n}\n";
        assert_eq!(entry_line(text, 0, "id"), 4);
        assert_eq!(entry_line(text, 1, "id"), 8);
        assert_eq!(entry_line(text, 1, "period"), 9);
        assert_eq!(entry_line(text, 2, "id"), 0);
    }
}
