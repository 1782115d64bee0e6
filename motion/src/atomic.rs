//! Outputs that appear whole or not at all, and never over what the user owns.
//!
//! Files are written to a temporary sibling and renamed; stage folders are built in
//! a temporary sibling folder (`.OUT.tmp-PID`) and renamed over the target at the
//! end, so an interrupted run leaves the previous output (or none), never a partial
//! one. Leftover temporary folders from killed runs are removed on the next run.
//!
//! A stage claims its output folder first ([`claim_output`]): an existing folder is
//! replaced only when it is a previous output of the same stage (its
//! [`OUTPUT_MARKER`], or for outputs written before the marker existed, its
//! `manifest.json`, says so) or empty, and an output equal to, inside, or around
//! one of the stage's inputs is refused. Every error names its path.

use std::io::Write;
use std::path::{Component, Path, PathBuf};

/// Written into every stage output folder: which stage wrote it.
pub const OUTPUT_MARKER: &str = ".neft-output.json";

/// An I/O error with its path in the message (the standard library's never has one).
pub fn named(path: &Path, e: std::io::Error) -> std::io::Error {
    std::io::Error::new(e.kind(), format!("{}: {e}", path.display()))
}

fn refused(message: String) -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::AlreadyExists, message)
}

/// The absolute form of `path`, links resolved, without requiring it to exist: its
/// longest existing ancestor canonicalised, the rest appended (`.` dropped, `..`
/// taken lexically).
pub fn resolve(path: &Path) -> std::io::Result<PathBuf> {
    let abs = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir()
            .map_err(|e| named(Path::new("."), e))?
            .join(path)
    };
    let mut base = abs.clone();
    let mut rest: Vec<std::ffi::OsString> = Vec::new();
    let canon = loop {
        match base.canonicalize() {
            Ok(c) => break c,
            Err(_) => {
                let Some(name) = base.file_name() else {
                    break base.clone();
                };
                rest.push(name.to_os_string());
                if !base.pop() {
                    break base.clone();
                }
            }
        }
    };
    let mut out = canon;
    for c in rest.iter().rev() {
        out.push(c);
    }
    // `..` and `.` in the part that does not exist yet.
    let mut norm = PathBuf::new();
    for c in out.components() {
        match c {
            Component::ParentDir => {
                norm.pop();
            }
            Component::CurDir => {}
            other => norm.push(other.as_os_str()),
        }
    }
    Ok(norm)
}

/// Which stage wrote `dir`, if it says so.
pub fn stage_of_output(dir: &Path) -> Option<String> {
    let read = |name: &str| -> Option<String> {
        let text = std::fs::read_to_string(dir.join(name)).ok()?;
        let v: serde_json::Value = serde_json::from_str(&text).ok()?;
        v.get("stage")?.as_str().map(str::to_string)
    };
    read(OUTPUT_MARKER).or_else(|| read(crate::manifest::MANIFEST_FILE))
}

/// Outputs written before the marker existed, recognised by their files.
fn legacy_output_of(dir: &Path, stage: &str) -> bool {
    let has = |f: &str| dir.join(f).is_file();
    match stage {
        "train" => has("config.json") && has("model.safetensors"),
        "eval" => has("mpjpe.json"),
        // A run folder of `neft all`.
        "all" => dir.join(".state").is_dir(),
        _ => false,
    }
}

/// Check that `stage` may write (or replace) the folder `target`, whose inputs are
/// `inputs`; returns the resolved target. Nothing is touched.
///
/// Refused: a target that is a file, the root folder, equal to, inside or around an
/// input, or an existing non-empty folder that is not a previous output of `stage`.
pub fn check_output(target: &Path, stage: &str, inputs: &[&Path]) -> std::io::Result<PathBuf> {
    let resolved = resolve(target)?;
    // The path as given, and where it leads when that differs (`.`, links).
    let shown = if resolve_shown_same(target, &resolved) {
        target.display().to_string()
    } else {
        format!("{} ({})", target.display(), resolved.display())
    };
    if resolved.parent().is_none() {
        return Err(refused(format!(
            "{shown}: the output folder would be the file-system root; choose another"
        )));
    }
    for input in inputs {
        let i = resolve(input)?;
        let relation = if i == resolved {
            "is"
        } else if i.starts_with(&resolved) {
            "contains"
        } else if resolved.starts_with(&i) {
            "is inside"
        } else {
            continue;
        };
        return Err(refused(format!(
            "{shown}: the output folder {relation} the input {}; nothing was changed (choose an output outside the inputs)",
            input.display()
        )));
    }
    match std::fs::symlink_metadata(&resolved) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(resolved),
        Err(e) => Err(named(target, e)),
        Ok(m) if m.is_dir() => {
            let owned = stage_of_output(&resolved).as_deref() == Some(stage)
                || legacy_output_of(&resolved, stage);
            let empty = std::fs::read_dir(&resolved)
                .map_err(|e| named(target, e))?
                .next()
                .is_none();
            if owned || empty {
                Ok(resolved)
            } else {
                let what = match stage_of_output(&resolved) {
                    Some(s) => format!("it is an output of `neft {s}`"),
                    None => format!("it has no {OUTPUT_MARKER} or manifest.json naming a stage"),
                };
                Err(refused(format!(
                    "{shown} already exists and is not a previous output of `neft {stage}` ({what}); nothing was changed (choose another output folder, or move it away yourself)"
                )))
            }
        }
        Ok(_) => Err(refused(format!(
            "{shown} exists and is not a folder; nothing was changed"
        ))),
    }
}

fn resolve_shown_same(target: &Path, resolved: &Path) -> bool {
    target.is_absolute() && target.components().eq(resolved.components())
        || !target.is_absolute()
            && target
                .components()
                .all(|c| matches!(c, Component::Normal(_)))
}

fn marker_text(stage: &str) -> String {
    serde_json::json!({"stage": stage, "version": env!("CARGO_PKG_VERSION")}).to_string() + "\n"
}

/// For stages that write into their folder in place (caching frames between runs):
/// [`check_output`], then create the folder and its marker.
pub fn claim_in_place(target: &Path, stage: &str, inputs: &[&Path]) -> std::io::Result<PathBuf> {
    let resolved = check_output(target, stage, inputs)?;
    std::fs::create_dir_all(&resolved).map_err(|e| named(target, e))?;
    write_file(&resolved.join(OUTPUT_MARKER), marker_text(stage).as_bytes())?;
    Ok(resolved)
}

fn tmp_sibling(path: &Path, tag: &str) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    let parent = path.parent().unwrap_or_else(|| Path::new("."));
    parent.join(format!(".{name}.{tag}-{}", std::process::id()))
}

/// Write `bytes` to `path` atomically. Errors name `path`.
pub fn write_file(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    if let Some(parent) = path.parent() {
        if !parent.as_os_str().is_empty() {
            std::fs::create_dir_all(parent).map_err(|e| named(parent, e))?;
        }
    }
    let tmp = tmp_sibling(path, "tmp");
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        // No fsync: atomicity against interruption comes from the rename; stage
        // folders get theirs from the folder rename.
        f.write_all(bytes)?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(|e| named(path, e))
}

/// A stage output folder under construction. Write into [`StagingDir::path`], then
/// call [`StagingDir::commit`]; dropping it without committing removes it.
pub struct StagingDir {
    target: PathBuf,
    tmp: PathBuf,
    committed: bool,
}

impl StagingDir {
    /// Start building the output folder `target` of `stage`, after
    /// [`check_output`]; the staged folder gets the stage's [`OUTPUT_MARKER`].
    pub fn for_stage(target: &Path, stage: &str, inputs: &[&Path]) -> std::io::Result<Self> {
        let resolved = check_output(target, stage, inputs)?;
        let s = StagingDir::new(&resolved)?;
        write_file(&s.tmp.join(OUTPUT_MARKER), marker_text(stage).as_bytes())?;
        Ok(s)
    }

    /// Start building `target`, replacing whatever is there on commit: for scratch
    /// folders of the program's own; stage outputs use [`StagingDir::for_stage`].
    /// Removes stale temporary folders of earlier runs.
    pub fn new(target: &Path) -> std::io::Result<Self> {
        let parent = target
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or_else(|| Path::new("."));
        std::fs::create_dir_all(parent).map_err(|e| named(parent, e))?;
        remove_stale(target);
        let tmp = tmp_sibling(target, "staging");
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(|e| named(&tmp, e))?;
        }
        std::fs::create_dir_all(&tmp).map_err(|e| named(&tmp, e))?;
        Ok(StagingDir {
            target: target.to_path_buf(),
            tmp,
            committed: false,
        })
    }

    /// Where to write the folder's contents.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// Replace `target` with the staged folder.
    pub fn commit(mut self) -> std::io::Result<PathBuf> {
        if self.target.exists() {
            let old = tmp_sibling(&self.target, "old");
            std::fs::rename(&self.target, &old).map_err(|e| named(&self.target, e))?;
            if let Err(e) = std::fs::rename(&self.tmp, &self.target) {
                // Put the previous output back rather than leave none.
                let _ = std::fs::rename(&old, &self.target);
                return Err(named(&self.target, e));
            }
            let _ = std::fs::remove_dir_all(&old);
        } else {
            std::fs::rename(&self.tmp, &self.target).map_err(|e| named(&self.target, e))?;
        }
        self.committed = true;
        Ok(self.target.clone())
    }
}

impl Drop for StagingDir {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

/// Remove `.NAME.staging-*` / `.NAME.old-*` / `.NAME.tmp-*` left by killed runs
/// (only those whose process is gone).
fn remove_stale(target: &Path) {
    let Some(name) = target.file_name().map(|n| n.to_string_lossy().into_owned()) else {
        return;
    };
    let parent = target
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or_else(|| Path::new("."));
    let Ok(entries) = std::fs::read_dir(parent) else {
        return;
    };
    for e in entries.flatten() {
        let n = e.file_name().to_string_lossy().into_owned();
        for tag in ["staging", "old", "tmp"] {
            let prefix = format!(".{name}.{tag}-");
            if let Some(pid) = n.strip_prefix(&prefix) {
                let alive = pid
                    .parse::<u32>()
                    .map(|p| p == std::process::id() || Path::new(&format!("/proc/{p}")).exists())
                    .unwrap_or(false);
                if !alive || pid.parse::<u32>().ok() == Some(std::process::id()) {
                    let p = e.path();
                    let _ = if p.is_dir() {
                        std::fs::remove_dir_all(&p)
                    } else {
                        std::fs::remove_file(&p)
                    };
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn staging_commits_whole_or_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        {
            let s = StagingDir::new(&out).unwrap();
            std::fs::write(s.path().join("a.txt"), "a").unwrap();
            // dropped without commit
        }
        assert!(!out.exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        let s = StagingDir::new(&out).unwrap();
        std::fs::write(s.path().join("b.txt"), "b").unwrap();
        s.commit().unwrap();
        assert_eq!(std::fs::read_to_string(out.join("b.txt")).unwrap(), "b");
        // Replacing keeps only the new content.
        let s = StagingDir::new(&out).unwrap();
        std::fs::write(s.path().join("c.txt"), "c").unwrap();
        s.commit().unwrap();
        assert!(!out.join("b.txt").exists());
        assert!(out.join("c.txt").exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn claims_refuse_what_the_stage_did_not_write() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let input = d.join("data");
        std::fs::create_dir_all(input.join("S5")).unwrap();
        for (out, want) in [
            (input.clone(), "is the input"),
            (input.join("S5/x"), "is inside the input"),
            (d.to_path_buf(), "contains the input"),
        ] {
            let e = check_output(&out, "retime", &[&input])
                .unwrap_err()
                .to_string();
            assert!(e.contains(want), "{e}");
        }
        let home = d.join("home");
        std::fs::create_dir_all(&home).unwrap();
        std::fs::write(home.join("notes.md"), "mine").unwrap();
        let e = StagingDir::for_stage(&home, "export", &[])
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("is not a previous output of `neft export`"),
            "{e}"
        );
        assert_eq!(
            std::fs::read_to_string(home.join("notes.md")).unwrap(),
            "mine"
        );
        std::fs::write(d.join("file"), "x").unwrap();
        assert!(check_output(&d.join("file"), "export", &[]).is_err());
        // What a stage wrote, it may replace; another stage may not.
        let out = d.join("out");
        let s = StagingDir::for_stage(&out, "export", &[&input]).unwrap();
        s.commit().unwrap();
        assert!(out.join(OUTPUT_MARKER).is_file());
        assert!(StagingDir::for_stage(&out, "export", &[&input]).is_ok());
        let e = check_output(&out, "render", &[]).unwrap_err().to_string();
        assert!(e.contains("it is an output of `neft export`"), "{e}");
        // An empty folder is no one's loss.
        std::fs::create_dir_all(d.join("empty")).unwrap();
        assert!(check_output(&d.join("empty"), "render", &[]).is_ok());
        // The file-system root is never an output folder.
        let e = check_output(Path::new("/"), "x", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("root"), "{e}");
    }

    #[test]
    fn resolve_handles_missing_parts_and_dots() {
        let dir = tempfile::tempdir().unwrap();
        let base = dir.path().canonicalize().unwrap();
        assert_eq!(
            resolve(&dir.path().join("a/./b/../c")).unwrap(),
            base.join("a/c")
        );
    }

    #[test]
    fn stale_staging_of_dead_process_is_removed() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        let stale = dir.path().join(".out.staging-999999999");
        std::fs::create_dir_all(&stale).unwrap();
        let s = StagingDir::new(&out).unwrap();
        assert!(!stale.exists());
        drop(s);
    }
}
