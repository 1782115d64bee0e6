//! Right-foot anchors: the authors' annotation CSV, validation, repair of annotation
//! errors, and automatic detection from forward kinematics.
//!
//! An anchor is a right-foot placement (the frame the foot lands), in 50 Hz source
//! frames. The CSV's first entry, 0, marks the sequence start, not a placement; it is
//! kept in [`AnnotatedSequence::start`] and left out of the anchor list.
//!
//! By concern: `csv` reads and validates the annotation file, `repair` fixes its
//! annotation errors, and `detect` finds placements from the motion itself.

mod csv;
mod detect;
mod repair;

pub use csv::{
    parse_csv, read_csv, strip_end_marker, validate, AnchorTable, AnnotatedSequence, MAX_FRAME,
    MAX_PERIOD,
};
pub use detect::{detect, detect_from_signals, foot_signals, matched, DetectOptions, FootSignals};
pub use repair::{median_cycle, repair, RepairOptions, Repaired};
