//! ComfyUI: workflow templates with `{{name}}` placeholders and their filling
//! ([`template`]), the API format's structural check ([`workflow`]) and the
//! client that talks to a ComfyUI server ([`client`]).

pub mod client;
pub mod template;
pub mod workflow;

pub use client::{Client, ClientOptions};
pub use template::*;
pub use workflow::*;
