//! Data stage of the NeFT-Net pipeline: the Human3.6M exponential-map format, the
//! 32-joint skeleton and its forward kinematics, rotation maths, right-foot anchors
//! (annotated or detected), the periodic time warp ("retiming") and a synthetic
//! walking generator in the same format.

pub mod anchors;
pub mod atomic;
pub mod dataset;
pub mod error;
pub mod fk;
pub mod format;
pub mod manifest;
pub mod names;
pub mod rotation;
pub mod skeleton;
pub mod synth;
pub mod testdata;
pub mod warp;

pub use error::DataError;
pub use format::{Frame, Motion};
