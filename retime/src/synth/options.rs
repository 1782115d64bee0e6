//! What to generate, and what a generated sequence holds.

use motion::dataset::SequenceId;
use motion::format::Motion;

/// The anchor file written beside the sequences.
pub const ANCHORS_FILE: &str = "anchors.csv";

/// What to generate.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthOptions {
    /// Master seed: the same seed gives byte-identical data.
    pub seed: u64,
    pub subjects: Vec<u32>,
    pub actions: Vec<String>,
    pub subactions: Vec<u32>,
    /// Frames per sequence (50 Hz), drawn per sequence in `min_frames..=max_frames`.
    pub min_frames: usize,
    pub max_frames: usize,
    /// Cycle-to-cycle tempo variation: each cycle lasts the nominal period times a
    /// factor in `1 ± tempo_variation`.
    pub tempo_variation: f64,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            seed: 0,
            subjects: motion::skeleton::ALL_SUBJECTS.to_vec(),
            actions: motion::skeleton::ACTIONS
                .iter()
                .map(|a| a.to_string())
                .collect(),
            subactions: vec![1, 2],
            min_frames: 1500,
            max_frames: 3500,
            tempo_variation: 0.10,
        }
    }
}

impl SynthOptions {
    /// Shortest sequence accepted: a few cycles of the slowest gait.
    pub const MIN_FRAMES: usize = 400;

    /// Check the options; the message names the offending field.
    pub fn validate(&self) -> Result<(), String> {
        if self.subjects.is_empty() || self.actions.is_empty() || self.subactions.is_empty() {
            return Err(
                "subjects, actions and subactions must each name at least one value".into(),
            );
        }
        if self.min_frames < Self::MIN_FRAMES {
            return Err(format!(
                "min_frames: {} is below {}",
                self.min_frames,
                Self::MIN_FRAMES
            ));
        }
        if self.max_frames < self.min_frames {
            return Err(format!(
                "max_frames: {} is below min_frames {}",
                self.max_frames, self.min_frames
            ));
        }
        if !(0.0..=0.3).contains(&self.tempo_variation) {
            return Err(format!(
                "tempo_variation: {} is outside 0..=0.3",
                self.tempo_variation
            ));
        }
        for a in &self.actions {
            let ok = !a.is_empty()
                && a.chars().all(|c| c.is_ascii_lowercase())
                && !a.ends_with(|c: char| c.is_ascii_digit());
            if !ok {
                return Err(format!(
                    "actions: {a:?} must be lowercase letters (like \"walking\")"
                ));
            }
        }
        let dup = |v: &[String]| {
            let mut s = v.to_vec();
            s.sort();
            s.windows(2).any(|w| w[0] == w[1])
        };
        let subj: Vec<String> = self.subjects.iter().map(|s| s.to_string()).collect();
        let subs: Vec<String> = self.subactions.iter().map(|s| s.to_string()).collect();
        if dup(&subj) || dup(&self.actions) || dup(&subs) {
            return Err("subjects, actions and subactions must not repeat a value".into());
        }
        Ok(())
    }

    /// The sequences these options describe, in subject, action, subaction order.
    pub fn ids(&self) -> Vec<SequenceId> {
        let mut out = Vec::new();
        for &s in &self.subjects {
            for a in &self.actions {
                for &sub in &self.subactions {
                    out.push(SequenceId::new(s, a, sub));
                }
            }
        }
        out
    }
}

/// One generated sequence and its ground truth.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthSequence {
    pub id: SequenceId,
    pub motion: Motion,
    /// Nominal cycle period in 50 Hz frames (a multiple of 0.5, like the authors').
    pub period: f64,
    /// True right-foot placements (heel strikes), 50 Hz frame indices, increasing,
    /// all in `1..len`.
    pub anchors: Vec<usize>,
}
