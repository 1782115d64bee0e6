//! Data stage of the NeFT-Net pipeline: right-foot anchors (annotated or
//! detected), the periodic time warp ("retiming") and a synthetic walking
//! generator in the Human3.6M format. The format, skeleton, forward kinematics
//! and rotations it works on are in the `motion` crate.

pub mod anchors;
pub mod manifest;
pub mod synth;
pub mod warp;
