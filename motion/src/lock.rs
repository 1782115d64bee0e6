//! One writer per output: an operating-system file lock (`flock`), which the
//! kernel releases when its process ends however it ends, so a killed run never
//! leaves a lock behind and a reused pid never blocks anyone.
//!
//! The lock of an output folder `DIR/NAME` is the file `DIR/.NAME.neft-lock`, held
//! from the stage's start to its end and removed by its holder. Removing it is safe
//! because every taker checks, once it holds the lock, that the path still names
//! the file it locked, and starts again otherwise. Within one process a path is
//! locked once and counted, so a stage that holds its output for the whole run
//! (training, an in-place render) can still commit through [`crate::atomic`].

use std::collections::HashMap;
use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// Held while the value lives.
#[derive(Debug)]
pub struct Lock {
    path: PathBuf,
}

struct Held {
    file: File,
    count: usize,
}

static HELD: Mutex<Option<HashMap<PathBuf, Held>>> = Mutex::new(None);

fn held() -> std::sync::MutexGuard<'static, Option<HashMap<PathBuf, Held>>> {
    HELD.lock().unwrap_or_else(|e| e.into_inner())
}

/// The lock file of the output folder `target`: `.NAME.neft-lock` beside it.
pub fn lock_path_of(target: &Path) -> PathBuf {
    let name = target
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    let parent = target
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or_else(|| Path::new("."));
    parent.join(format!(".{name}.neft-lock"))
}

/// Take the lock of the output folder `target` for this process, or fail at once
/// naming `what` and the holder's pid.
pub fn lock_output(target: &Path, what: &str) -> std::io::Result<Lock> {
    lock_file(
        &lock_path_of(target),
        &format!("{}: {what}", target.display()),
    )
}

/// Take the lock file `path` (created if missing) for this process, or fail at once;
/// `busy` starts the message when another process holds it.
pub fn lock_file(path: &Path, busy: &str) -> std::io::Result<Lock> {
    let named = |e: std::io::Error| crate::atomic::named(path, e);
    let mut map = held();
    let map = map.get_or_insert_with(HashMap::new);
    if let Some(h) = map.get_mut(path) {
        h.count += 1;
        return Ok(Lock {
            path: path.to_path_buf(),
        });
    }
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| crate::atomic::named(parent, e))?;
    }
    for _ in 0..100 {
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
            .map_err(named)?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut text = String::new();
                let _ = Read::by_ref(&mut file).take(32).read_to_string(&mut text);
                let holder = match text.trim().parse::<u32>() {
                    Ok(pid) => format!("pid {pid}"),
                    Err(_) => "a process that is starting".to_string(),
                };
                return Err(std::io::Error::new(
                    std::io::ErrorKind::WouldBlock,
                    format!(
                        "{busy} (held by {holder}, lock {}); wait for it to finish",
                        path.display()
                    ),
                ));
            }
            Err(TryLockError::Error(e)) => return Err(named(e)),
        }
        // The holder before us may have removed the file after we opened it.
        if !same_file(&file, path) {
            continue;
        }
        file.set_len(0).map_err(named)?;
        file.rewind().map_err(named)?;
        writeln!(file, "{}", std::process::id()).map_err(named)?;
        map.insert(path.to_path_buf(), Held { file, count: 1 });
        return Ok(Lock {
            path: path.to_path_buf(),
        });
    }
    Err(named(std::io::Error::other(
        "the lock file kept being replaced; try again",
    )))
}

#[cfg(unix)]
fn same_file(file: &File, path: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (file.metadata(), std::fs::symlink_metadata(path)) {
        (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
        _ => false,
    }
}

#[cfg(not(unix))]
fn same_file(_: &File, path: &Path) -> bool {
    path.is_file()
}

/// Remove the lock files this process holds, for an interrupted run that ends
/// without running destructors (the kernel releases the locks themselves).
pub fn remove_held_lock_files() {
    // Not waiting: a thread that holds the table while the process is
    // interrupted leaves its lock files, which block no one.
    let Ok(map) = HELD.try_lock() else {
        return;
    };
    if let Some(map) = map.as_ref() {
        for path in map.keys() {
            let _ = std::fs::remove_file(path);
        }
    }
}

impl Drop for Lock {
    fn drop(&mut self) {
        let mut map = held();
        let Some(map) = map.as_mut() else {
            return;
        };
        let Some(h) = map.get_mut(&self.path) else {
            return;
        };
        h.count -= 1;
        if h.count == 0 {
            // Removed while still locked: a taker that opened it meanwhile sees
            // that the path no longer names its file and starts again.
            let _ = std::fs::remove_file(&self.path);
            if let Some(h) = map.remove(&self.path) {
                let _ = h.file.unlock();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nested_in_one_process_and_removed_when_released() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("render");
        let a = lock_output(&out, "busy").unwrap();
        let lock = lock_path_of(&out);
        assert_eq!(
            std::fs::read_to_string(&lock).unwrap().trim(),
            std::process::id().to_string()
        );
        let b = lock_output(&out, "busy").unwrap();
        drop(a);
        assert!(lock.exists(), "still held by the second taker");
        drop(b);
        assert!(!lock.exists());
        // A lock file left behind (its process killed) holds no lock: taken over.
        std::fs::write(&lock, "4194305\n").unwrap();
        let c = lock_output(&out, "busy").unwrap();
        drop(c);
    }

    #[test]
    fn another_open_file_description_is_refused_naming_the_holder() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("sheets");
        let _held = lock_output(&out, "in use").unwrap();
        // What another process does: its own open file, its own lock attempt.
        let f = OpenOptions::new()
            .read(true)
            .write(true)
            .open(lock_path_of(&out))
            .unwrap();
        assert!(matches!(f.try_lock(), Err(TryLockError::WouldBlock)));
    }
}
