//! The foundation every stage builds on: the Human3.6M exponential-map format,
//! the 32-joint skeleton and its forward kinematics, rotation conversions, stage
//! folders written atomically, child processes that end with the run, what all
//! manifests share, checked names and small stable hashes.

pub mod atomic;
pub mod child;
pub mod dataset;
pub mod error;
pub mod fk;
pub mod format;
pub mod hash;
pub mod lock;
pub mod manifest;
pub mod names;
pub mod rotation;
pub mod skeleton;

pub use error::DataError;
pub use format::{Frame, Motion};
