//! One writer per run folder: `neft all` holds `RUN/.state/lock` (its pid) while
//! it runs. A second run refuses with the holder's pid; a lock left by a process
//! that no longer exists (killed) is taken over.

use anyhow::{bail, Context, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Held while the value lives; the lock file is removed on drop.
pub struct RunLock {
    path: PathBuf,
}

/// Whether a process with this id exists.
fn alive(pid: u32) -> bool {
    if pid == 0 || pid > i32::MAX as u32 {
        return false;
    }
    // SAFETY: signal 0 sends nothing; it only checks that the process exists.
    let r = unsafe { libc::kill(pid as i32, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

impl RunLock {
    pub fn acquire(path: &Path) -> Result<RunLock> {
        for _ in 0..3 {
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(path)
            {
                Ok(mut f) => {
                    writeln!(f, "{}", std::process::id())
                        .with_context(|| format!("{}: cannot write", path.display()))?;
                    return Ok(RunLock {
                        path: path.to_path_buf(),
                    });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    let read_pid = || {
                        std::fs::read_to_string(path)
                            .ok()
                            .and_then(|t| t.trim().parse::<u32>().ok())
                    };
                    // A holder that just created the file may not have written its pid yet.
                    let pid = read_pid().or_else(|| {
                        std::thread::sleep(std::time::Duration::from_millis(200));
                        read_pid()
                    });
                    match pid {
                        Some(p) if alive(p) => bail!(
                            "{}: the run folder is in use by another `neft all` (pid {p}); wait for it to finish",
                            path.parent().and_then(Path::parent).unwrap_or(path).display()
                        ),
                        _ => {
                            tracing::warn!("{}: removing the stale lock of a process that is gone", path.display());
                            std::fs::remove_file(path)
                                .with_context(|| format!("{}: cannot remove the stale lock", path.display()))?;
                        }
                    }
                }
                Err(e) => {
                    return Err(e)
                        .with_context(|| format!("{}: cannot create the lock", path.display()))
                }
            }
        }
        bail!("{}: could not take the run lock", path.display())
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn second_holder_refused_stale_lock_recovered() {
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("lock");
        let held = RunLock::acquire(&path).unwrap();
        let e = RunLock::acquire(&path).err().unwrap().to_string();
        assert!(e.contains(&format!("pid {}", std::process::id())), "{e}");
        drop(held);
        assert!(!path.exists());
        // A pid that cannot exist (above the kernel's pid_max).
        std::fs::write(&path, "4194305\n").unwrap();
        let l = RunLock::acquire(&path).unwrap();
        assert_eq!(
            std::fs::read_to_string(&path).unwrap().trim(),
            std::process::id().to_string()
        );
        drop(l);
        std::fs::write(&path, "garbage").unwrap();
        assert!(RunLock::acquire(&path).is_ok());
    }
}
