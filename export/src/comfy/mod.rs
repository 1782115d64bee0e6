//! ComfyUI: workflow templates with `{{name}}` placeholders and their filling
//! ([`template`]), the API format's checks ([`workflow`]), the client that talks
//! to a ComfyUI server ([`client`]) and its live events over the WebSocket ([`ws`]).

pub mod client;
pub mod template;
pub mod workflow;
pub mod ws;

pub use client::{Client, ClientOptions};
pub use template::*;
pub use workflow::*;

use anyhow::Context;
use std::path::Path;

/// The largest workflow template, sheet JSON or workflow read (the shipped ones
/// are about 2 KB; a large user workflow a few hundred KB).
pub const MAX_WORKFLOW_BYTES: u64 = 16 << 20;
/// The largest `--ca-cert` file read (a certificate is about 2 KB; a bundle of
/// every public root about 250 KB).
pub const MAX_CA_CERT_BYTES: u64 = 4 << 20;

/// Read a small input file whole: only a regular file (links followed; not a pipe
/// or a device, which could block or never end) of at most `max` bytes, checked
/// before reading. `what` names it in errors.
pub fn read_small_file(path: &Path, max: u64, what: &str) -> anyhow::Result<Vec<u8>> {
    let meta = std::fs::metadata(path)
        .with_context(|| format!("{}: cannot read {what}", path.display()))?;
    anyhow::ensure!(
        meta.is_file(),
        "{}: {what} is not a regular file (a folder, device or pipe is not read)",
        path.display()
    );
    anyhow::ensure!(
        meta.len() <= max,
        "{}: {what} is {} bytes, more than the {} KiB accepted",
        path.display(),
        meta.len(),
        max >> 10
    );
    // Bounded while it is read too (it may grow meanwhile).
    let bytes = motion::format::read_bounded(path, max)
        .with_context(|| format!("{}: cannot read {what}", path.display()))?;
    Ok(bytes)
}

/// Text from a server, safe to print: control characters (ESC, CR, BEL, newlines…)
/// are written as escapes, so a reply cannot move the cursor, recolour the terminal
/// or forge a line of output.
pub fn printable(s: &str) -> String {
    if !s.chars().any(char::is_control) {
        return s.to_string();
    }
    let mut out = String::with_capacity(s.len() + 8);
    for c in s.chars() {
        match c {
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            '\t' => out.push_str("\\t"),
            c if c.is_control() => out.push_str(&format!("\\u{{{:x}}}", c as u32)),
            c => out.push(c),
        }
    }
    out
}
