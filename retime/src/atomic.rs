//! Outputs that appear whole or not at all.
//!
//! Files are written to a temporary sibling and renamed; stage folders are built in
//! a temporary sibling folder (`.OUT.tmp-PID`) and renamed over the target at the
//! end, so an interrupted run leaves the previous output (or none), never a partial
//! one. Leftover temporary folders from killed runs are removed on the next run.

use std::io::Write;
use std::path::{Path, PathBuf};

fn tmp_sibling(path: &Path, tag: &str) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    let parent = path.parent().unwrap_or_else(|| Path::new("."));
    parent.join(format!(".{name}.{tag}-{}", std::process::id()))
}

/// Write `bytes` to `path` atomically.
pub fn write_file(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    if let Some(parent) = path.parent() {
        if !parent.as_os_str().is_empty() {
            std::fs::create_dir_all(parent)?;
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
    result
}

/// A stage output folder under construction. Write into [`StagingDir::path`], then
/// call [`StagingDir::commit`]; dropping it without committing removes it.
pub struct StagingDir {
    target: PathBuf,
    tmp: PathBuf,
    committed: bool,
}

impl StagingDir {
    /// Start building `target`. Removes stale temporary folders of earlier runs.
    pub fn new(target: &Path) -> std::io::Result<Self> {
        let parent = target
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or_else(|| Path::new("."));
        std::fs::create_dir_all(parent)?;
        remove_stale(target);
        let tmp = tmp_sibling(target, "staging");
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp)?;
        }
        std::fs::create_dir_all(&tmp)?;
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
            std::fs::rename(&self.target, &old)?;
            std::fs::rename(&self.tmp, &self.target)?;
            let _ = std::fs::remove_dir_all(&old);
        } else {
            std::fs::rename(&self.tmp, &self.target)?;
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
