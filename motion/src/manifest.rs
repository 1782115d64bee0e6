//! What every stage's manifest shares: its file name, content hashes, and the
//! `stage` field that says which stage wrote a folder.

use sha2::{Digest, Sha256};
use std::path::Path;

/// File name of every stage's manifest inside its output folder.
pub const MANIFEST_FILE: &str = "manifest.json";

/// SHA-256 of a byte string, hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// SHA-256 of a file, hex.
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    Ok(sha256_hex(&std::fs::read(path)?))
}

/// The `stage` named by `DIR/manifest.json`, if the folder has a readable one
/// (a retimed folder says `retime`, a synthetic dataset `synth`).
pub fn stage_of(dir: &Path) -> Option<String> {
    let text = crate::format::read_text(&dir.join(MANIFEST_FILE)).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    v.get("stage")?.as_str().map(str::to_string)
}
