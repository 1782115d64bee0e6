//! A deterministic synthetic walking generator in exactly the release's format.
//!
//! It is the project's embedded default dataset: the same folder layout
//! (`S<subject>/<action>_<subaction>.txt`, 99 columns, 50 Hz) and an anchor CSV in
//! the authors' format, so every stage runs without external data.
//!
//! How a sequence is made:
//! - A *clock* maps time to gait phase Φ (one unit = one right-foot cycle, integer
//!   Φ = right heel strike). Cycle lengths vary from cycle to cycle (a clamped
//!   AR(1) draw within ±`tempo_variation` of the nominal period) and Φ(t) is a
//!   monotone cubic through the heel strikes, so the phase rate changes smoothly.
//!   Everything else is a function of Φ: the motion is a time-warped periodic
//!   walk (plus turning and noise), which is what retiming has to undo.
//! - The pelvis follows a path (straight with a slow meander for `walking`, a gentle
//!   continuous turn for `walkingtogether`) at one stride per cycle, with lateral
//!   sway, a surge within the step, pelvic twist, obliquity and tilt. Its height
//!   passes through values set by the supporting leg's planned knee flexion (nearly
//!   straight at heel strike, flexed under load, straighter at mid-stance) within
//!   what the legs can reach, which gives the vertical bob.
//! - Feet are placed on the ground along the path; each stance rolls over the heel,
//!   stays flat, then rolls over the ball of the foot, and each swing is a smooth arc
//!   to the next placement. The legs reach the planned ankles by two-bone inverse
//!   kinematics, so a stance foot does not slide and the right heel strikes happen
//!   exactly at the anchors.
//! - The trunk counter-rotates against the pelvis, the arms swing against the
//!   legs, and smooth low-amplitude noise plus a little per-frame jitter keeps the
//!   cycles from being identical.
//!
//! World coordinates while designing: y up, ground at y = 0, a body faces +z and its
//! left is +x (the skeleton's rest pose). Frame 0's root frame (the origin of the
//! integrated trajectory) is kept level, so in forward kinematics with the root
//! kept the ground stays at one height. Frames are built as column-vector
//! rotations `G` (body → world); the release stores, per joint, the exponential
//! map of the row-vector local rotation, i.e. of `(G_parentᵀ G)ᵀ` (see [`motion::fk`]).
//!
//! By concern: `options` (what to generate), `gait` (cycle timing and each
//! subject's style), `seed` (random streams), `clock` (tempo variation), `path`
//! (the root trajectory), `feet` (placements, swing and leg IK), `pose`
//! (rotation and noise helpers), `sequence` (building a sequence's frames) and
//! `write` (the dataset folder and its anchor CSV).

mod clock;
mod feet;
mod gait;
mod options;
mod path;
mod pose;
mod seed;
mod sequence;
mod write;

pub use options::{SynthOptions, SynthSequence, ANCHORS_FILE};
pub use sequence::{generate, generate_sequence};
pub use write::{anchors_csv, write_dataset};

#[cfg(test)]
mod tests;
