//! One writer per run folder: `neft all` holds an operating-system lock on
//! `RUN/.state/lock` (with its pid inside, for the message) while it runs. A
//! second run is refused naming the holder's pid; the kernel releases the lock of
//! a killed run, so a leftover file (or a pid since reused) never blocks anyone.

use anyhow::Result;
use std::path::Path;

/// Held while the value lives; the lock file is removed on drop.
pub struct RunLock {
    _lock: motion::lock::Lock,
}

impl RunLock {
    pub fn acquire(path: &Path) -> Result<RunLock> {
        let run = path.parent().and_then(Path::parent).unwrap_or(path);
        let busy = format!(
            "{}: the run folder is in use by another `neft all`",
            run.display()
        );
        Ok(RunLock {
            _lock: motion::lock::lock_file(path, &busy)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn second_holder_refused_leftover_file_taken_over() {
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("lock");
        let held = RunLock::acquire(&path).unwrap();
        // Another holder, as another process would hold it: its own open file.
        let other = std::fs::File::open(&path).unwrap();
        drop(held);
        assert!(!path.exists());
        std::fs::write(&path, format!("{}\n", std::process::id())).unwrap();
        let mine = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        mine.try_lock().unwrap();
        let e = RunLock::acquire(&path).err().unwrap().to_string();
        assert!(e.contains(&format!("pid {}", std::process::id())), "{e}");
        assert!(e.contains("in use by another `neft all`"), "{e}");
        drop(mine);
        drop(other);
        // A file naming a live pid but holding no lock (a pid reused): taken over.
        std::fs::write(&path, "1\n").unwrap();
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
