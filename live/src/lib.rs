//! Live motion streams: performers sending the VMC protocol (OSC 1.0 over UDP),
//! mapped onto the Human3.6M skeleton ([`vmc`]), resampled to the model's 25 Hz
//! and predicted ahead of the network delay per performer ([`server`]), with the
//! predictors to compare ([`forecast`]), what a live view shows of each performer
//! ([`view`]) and an emulated network link ([`link`]).
//!
//! Dependencies point one way: `vmc` ← `server` → `forecast`, `server` ← `view`;
//! `link` stands alone.
//! The socket loops live in the `neft` binary (`neft serve`, `neft stream`).

pub mod forecast;
pub mod link;
pub mod server;
pub mod view;
pub mod vmc;
