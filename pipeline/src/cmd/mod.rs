//! One module per `neft` subcommand, named after it: its arguments and its `run`.

pub mod all;
pub mod anchors;
pub mod bench;
pub mod check_bvh;
pub mod comfy;
pub mod config;
pub mod eval;
pub mod export;
pub mod fk;
pub mod predict;
pub mod render;
pub mod retime;
pub mod serve;
pub mod sheets;
pub mod stream;
pub mod synth;
pub mod train;
