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
//!
//! Replacing a previous output keeps what the user put into it: the marker lists
//! every file the stage wrote, and whatever else the old folder holds is linked
//! into the new one at the same place before the swap (see [`StagingDir::commit`]).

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

/// Unfinished folders of this process (staged outputs, scratch folders): removed
/// if the process is interrupted ([`clean_up_on_interrupt`]).
static UNFINISHED: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

fn unfinished() -> std::sync::MutexGuard<'static, Vec<PathBuf>> {
    UNFINISHED.lock().unwrap_or_else(|e| e.into_inner())
}

fn forget_unfinished(path: &Path) {
    unfinished().retain(|p| p != path);
}

/// Make Ctrl-C (SIGINT), SIGTERM and SIGHUP end the process only after removing
/// its unfinished folders, which a killed run would otherwise leave behind until
/// the next run into the same place. Call first thing in `main`, before any other
/// thread starts: the signals are blocked in every thread and taken by one that
/// waits for them. (Children get the default mask: the standard library resets it.)
#[cfg(unix)]
pub fn clean_up_on_interrupt() {
    // SAFETY: sigset_t is plain data that sigemptyset initialises; the calls are
    // given valid pointers, and blocking signals has no other effect.
    let set = unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        for s in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
            libc::sigaddset(&mut set, s);
        }
        libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut());
        set
    };
    std::thread::spawn(move || loop {
        let mut sig = 0;
        // SAFETY: `set` is initialised above; `sig` is a valid out-pointer.
        if unsafe { libc::sigwait(&set, &mut sig) } != 0 {
            continue;
        }
        // Held to the end: a commit in progress finishes first, and none starts.
        let open = unfinished();
        // The other threads go on writing meanwhile: a folder that gained a file
        // while it was being removed (not empty), or was made again, is removed
        // again until it stays gone.
        for p in open.iter() {
            let mut gone_since = 0;
            for _ in 0..200 {
                match std::fs::symlink_metadata(p) {
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                        gone_since += 1;
                        if gone_since >= 3 {
                            break;
                        }
                    }
                    _ => {
                        gone_since = 0;
                        let _ = std::fs::remove_dir_all(p);
                    }
                }
                std::thread::sleep(std::time::Duration::from_millis(1));
            }
        }
        crate::lock::remove_held_lock_files();
        eprintln!(
            "\ninterrupted (signal {sig}); {} unfinished folder(s) removed, earlier outputs kept",
            open.len()
        );
        std::process::exit(128 + sig);
    });
}

#[cfg(not(unix))]
pub fn clean_up_on_interrupt() {}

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
        let text = crate::format::read_text(&dir.join(name)).ok()?;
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
        // A run collected by `neft results collect` before it wrote the marker.
        "results" => has(".neft-results-run"),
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

/// The marker of a finished output: also every file and folder the stage wrote.
fn marker_text_listing(stage: &str, written: &[String]) -> String {
    serde_json::json!({"stage": stage, "version": env!("CARGO_PKG_VERSION"), "written": written})
        .to_string()
        + "\n"
}

/// The lock of an output folder, refused while another process writes it.
fn lock_output(target: &Path, resolved: &Path) -> std::io::Result<crate::lock::Lock> {
    crate::lock::lock_output(
        resolved,
        &format!(
            "{}: another neft is writing this output folder",
            target.display()
        ),
    )
}

/// An output folder a stage writes into in place, held for this process until
/// dropped ([`crate::lock`]).
#[derive(Debug)]
pub struct InPlace {
    pub path: PathBuf,
    /// Whether this claim made the folder: then a run that wrote nothing into it
    /// (it failed first) leaves no folder holding only the marker.
    created: bool,
    _lock: crate::lock::Lock,
}

impl Drop for InPlace {
    fn drop(&mut self) {
        if !self.created {
            return;
        }
        let only_marker = std::fs::read_dir(&self.path).is_ok_and(|entries| {
            let names: Vec<_> = entries.flatten().map(|e| e.file_name()).collect();
            names.len() == 1 && names[0] == OUTPUT_MARKER
        });
        if only_marker {
            let _ = std::fs::remove_file(self.path.join(OUTPUT_MARKER));
            let _ = std::fs::remove_dir(&self.path);
        }
    }
}

/// For stages that write into their folder in place (caching frames between runs):
/// [`check_output`], take the folder's lock (one writer at a time), then create
/// the folder and its marker.
pub fn claim_in_place(target: &Path, stage: &str, inputs: &[&Path]) -> std::io::Result<InPlace> {
    let resolved = check_output(target, stage, inputs)?;
    let lock = lock_output(target, &resolved)?;
    // Checked again under the lock: another writer may have finished meanwhile.
    let resolved = check_output(target, stage, inputs)?;
    let created = !resolved.exists();
    std::fs::create_dir_all(&resolved).map_err(|e| named(target, e))?;
    let claim = InPlace {
        path: resolved,
        created,
        _lock: lock,
    };
    write_file(
        &claim.path.join(OUTPUT_MARKER),
        marker_text(stage).as_bytes(),
    )?;
    Ok(claim)
}

/// Hold the output folder `target` of a stage for this whole process's run (a
/// training that commits every epoch): a second writer is refused until dropped.
pub fn hold_output(target: &Path) -> std::io::Result<crate::lock::Lock> {
    let resolved = resolve(target)?;
    lock_output(target, &resolved)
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
    /// The stage whose output this is ([`StagingDir::for_stage`]): its marker then
    /// lists what the stage wrote.
    stage: Option<String>,
    committed: bool,
    /// One writer per output folder ([`crate::lock`]), held until commit or drop.
    _lock: Option<crate::lock::Lock>,
}

impl StagingDir {
    /// Start building the output folder `target` of `stage`, after
    /// [`check_output`]; the committed folder gets the stage's [`OUTPUT_MARKER`].
    pub fn for_stage(target: &Path, stage: &str, inputs: &[&Path]) -> std::io::Result<Self> {
        let resolved = check_output(target, stage, inputs)?;
        let lock = lock_output(target, &resolved)?;
        let mut s = StagingDir::new(&resolved)?;
        s.stage = Some(stage.to_string());
        s._lock = Some(lock);
        Ok(s)
    }

    /// Start building `target`, replacing whatever is there on commit: for
    /// folders wholly the program's own; stage outputs use [`StagingDir::for_stage`].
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
        {
            // Made and registered under the lock the interrupt handler takes, so
            // that an interrupt never falls between the two.
            let mut open = unfinished();
            std::fs::create_dir_all(&tmp).map_err(|e| named(&tmp, e))?;
            open.push(tmp.clone());
        }
        Ok(StagingDir {
            target: target.to_path_buf(),
            tmp,
            stage: None,
            committed: false,
            _lock: None,
        })
    }

    /// Where to write the folder's contents.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// Replace `target` with the staged folder.
    ///
    /// Whatever the previous output holds that its stage did not write (a file or
    /// folder the user added) is kept: hard-linked into the staged folder at the
    /// same place before the swap, so that at every moment it exists in the target.
    /// For a previous output whose marker lists no files (written by an earlier
    /// version) everything the new output does not replace is kept. A kept file
    /// where the new output writes one is refused, and then nothing is changed.
    /// A folder made with [`StagingDir::new`] (the program's own) is replaced whole.
    pub fn commit(mut self) -> std::io::Result<PathBuf> {
        if let Some(stage) = &self.stage {
            let written = entries_under(&self.tmp)?;
            write_file(
                &self.tmp.join(OUTPUT_MARKER),
                marker_text_listing(stage, &written).as_bytes(),
            )?;
        }
        if self.target.exists() {
            if self.stage.is_some() {
                let written = written_by_stage(&self.target);
                keep_foreign(&self.target, &self.tmp, "", written.as_ref())?;
            }
            let old = tmp_sibling(&self.target, "old");
            // No interruption between the two renames (it waits for this lock).
            let mut open = unfinished();
            std::fs::rename(&self.target, &old).map_err(|e| named(&self.target, e))?;
            if let Err(e) = std::fs::rename(&self.tmp, &self.target) {
                // Put the previous output back rather than leave none.
                let _ = std::fs::rename(&old, &self.target);
                return Err(named(&self.target, e));
            }
            open.retain(|p| p != &self.tmp);
            drop(open);
            let _ = std::fs::remove_dir_all(&old);
        } else {
            let mut open = unfinished();
            std::fs::rename(&self.tmp, &self.target).map_err(|e| named(&self.target, e))?;
            open.retain(|p| p != &self.tmp);
        }
        self.committed = true;
        Ok(self.target.clone())
    }
}

/// Every entry under `dir` as a `/`-separated relative path, folders ending in
/// `/`, sorted; the marker itself left out. Links are entries, not followed.
fn entries_under(dir: &Path) -> std::io::Result<Vec<String>> {
    fn walk(root: &Path, rel: &str, out: &mut Vec<String>) -> std::io::Result<()> {
        let here = root.join(rel);
        for e in std::fs::read_dir(&here).map_err(|e| named(&here, e))? {
            let e = e.map_err(|e| named(&here, e))?;
            let name = e.file_name().to_string_lossy().into_owned();
            if rel.is_empty() && name == OUTPUT_MARKER {
                continue;
            }
            let is_dir = e.file_type().map_err(|err| named(&e.path(), err))?.is_dir();
            if is_dir {
                let sub = format!("{rel}{name}/");
                out.push(sub.clone());
                walk(root, &sub, out)?;
            } else {
                out.push(format!("{rel}{name}"));
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(dir, "", &mut out)?;
    out.sort();
    Ok(out)
}

/// What the stage that wrote `dir` listed in its marker; `None` where the marker
/// lists nothing (an earlier version's output, or none at all).
fn written_by_stage(dir: &Path) -> Option<std::collections::HashSet<String>> {
    let text = crate::format::read_text(&dir.join(OUTPUT_MARKER)).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    let list = v.get("written")?.as_array()?;
    Some(
        list.iter()
            .filter_map(|x| x.as_str().map(str::to_string))
            .collect(),
    )
}

/// Link into `new` every entry of `old` (under `rel`) that is not the program's:
/// not in `written`, or, where nothing is listed, not replaced by `new`.
fn keep_foreign(
    old: &Path,
    new: &Path,
    rel: &str,
    written: Option<&std::collections::HashSet<String>>,
) -> std::io::Result<()> {
    let here = old.join(rel);
    for e in std::fs::read_dir(&here).map_err(|e| named(&here, e))? {
        let e = e.map_err(|e| named(&here, e))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if rel.is_empty() && name == OUTPUT_MARKER {
            continue;
        }
        let from = e.path();
        let to = new.join(rel).join(e.file_name());
        let is_dir = e.file_type().map_err(|err| named(&from, err))?.is_dir();
        let key = if is_dir {
            format!("{rel}{name}/")
        } else {
            format!("{rel}{name}")
        };
        let taken = std::fs::symlink_metadata(&to).ok();
        let listed = written.is_some_and(|w| w.contains(&key));
        if is_dir && (listed || written.is_none()) {
            // The program's folder (or maybe so): look inside.
            keep_foreign(old, new, &key, written)?;
        } else if listed || (written.is_none() && taken.is_some()) {
            // The program's file, replaced by the new output.
        } else if taken.is_some() {
            return Err(refused(format!(
                "{}: not written by neft, and the new output writes {}; nothing was changed (move it out of the folder)",
                from.display(),
                to.display()
            )));
        } else {
            link_tree(&from, &to)?;
        }
    }
    Ok(())
}

/// Hard-link the file or folder tree `from` to `to` (folders made anew).
fn link_tree(from: &Path, to: &Path) -> std::io::Result<()> {
    let cannot = |e: std::io::Error| {
        std::io::Error::new(
            e.kind(),
            format!(
                "{}: cannot keep it in the new output ({e}); nothing was changed (move it out of the folder)",
                from.display()
            ),
        )
    };
    if let Some(parent) = to.parent() {
        std::fs::create_dir_all(parent).map_err(cannot)?;
    }
    let meta = std::fs::symlink_metadata(from).map_err(cannot)?;
    if meta.is_dir() {
        std::fs::create_dir(to).map_err(cannot)?;
        for e in std::fs::read_dir(from).map_err(cannot)? {
            let e = e.map_err(cannot)?;
            link_tree(&e.path(), &to.join(e.file_name()))?;
        }
        Ok(())
    } else {
        // A link to a symbolic link is a link to the link, not to its target.
        std::fs::hard_link(from, to).map_err(cannot)
    }
}

impl Drop for StagingDir {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.tmp);
            forget_unfinished(&self.tmp);
        }
    }
}

/// Whether process `pid` still runs: `None` where the system cannot say (no
/// `/proc`), so that nothing of a possibly live run is removed there.
fn process_alive(pid: u32) -> Option<bool> {
    if !Path::new("/proc/self").exists() {
        return None;
    }
    Some(pid == std::process::id() || Path::new(&format!("/proc/{pid}")).exists())
}

/// Written into every scratch folder: the kind of scratch, so that only the
/// program's own leftovers are ever removed.
const SCRATCH_MARKER: &str = ".neft-scratch";

/// A private working folder under the system's temporary folder (`$TMPDIR`),
/// `neft-KIND-PID-N`, removed when dropped. A run killed before it could remove its
/// own leaves it behind, so making one also removes the scratch folders of the same
/// kind whose process is gone (only folders that hold the scratch marker).
pub struct ScratchDir {
    path: PathBuf,
}

impl ScratchDir {
    /// A scratch folder of `kind` (letters, digits and `-`) under `$TMPDIR`.
    pub fn new(kind: &str) -> std::io::Result<Self> {
        // The system's temporary folder must exist: it is not the program's to
        // create (and a mistyped TMPDIR would be made and left behind).
        let parent = std::env::temp_dir();
        let why = match std::fs::metadata(&parent) {
            Ok(m) if m.is_dir() => None,
            Ok(_) => Some("it is not a folder".to_string()),
            Err(e) => Some(e.to_string()),
        };
        if let Some(why) = why {
            let var = if std::env::var_os("TMPDIR").is_some() {
                "TMPDIR="
            } else {
                "the temporary folder "
            };
            return Err(std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!(
                    "{var}{}: {why}; point TMPDIR at an existing folder for scratch files",
                    parent.display()
                ),
            ));
        }
        Self::make(&parent, kind)
    }

    /// A scratch folder of `kind` under `parent` (created if missing).
    pub fn new_in(parent: &Path, kind: &str) -> std::io::Result<Self> {
        std::fs::create_dir_all(parent).map_err(|e| named(parent, e))?;
        Self::make(parent, kind)
    }

    fn make(parent: &Path, kind: &str) -> std::io::Result<Self> {
        static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        assert!(
            !kind.is_empty() && kind.chars().all(|c| c.is_ascii_alphanumeric() || c == '-'),
            "scratch kind {kind:?}"
        );
        remove_stale_scratch(parent, kind);
        let pid = std::process::id();
        // A folder of this name can only be left by an earlier process that had
        // this pid: skip it rather than reuse what it held.
        for _ in 0..1000 {
            let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let path = parent.join(format!("neft-{kind}-{pid}-{n}"));
            let mut open = unfinished();
            match std::fs::create_dir(&path) {
                Ok(()) => {
                    open.push(path.clone());
                    drop(open);
                    let s = ScratchDir { path };
                    write_file(&s.path.join(SCRATCH_MARKER), kind.as_bytes())?;
                    return Ok(s);
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(e) => return Err(named(&path, e)),
            }
        }
        Err(refused(format!(
            "{}: no free name for a scratch folder neft-{kind}-{pid}-N",
            parent.display()
        )))
    }

    /// Where to work.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.path);
        forget_unfinished(&self.path);
    }
}

/// Remove `neft-KIND-PID-N` scratch folders under `parent` whose process is gone
/// and whose marker names `kind`.
fn remove_stale_scratch(parent: &Path, kind: &str) {
    let Ok(entries) = std::fs::read_dir(parent) else {
        return;
    };
    let prefix = format!("neft-{kind}-");
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some((pid, n)) = name.strip_prefix(&prefix).and_then(|r| r.split_once('-')) else {
            continue;
        };
        let (Ok(pid), true) = (pid.parse::<u32>(), n.bytes().all(|b| b.is_ascii_digit())) else {
            continue;
        };
        if n.is_empty() || process_alive(pid) != Some(false) {
            continue;
        }
        let path = e.path();
        // Not following links: a link named like a scratch folder is not one.
        let is_dir = std::fs::symlink_metadata(&path).is_ok_and(|m| m.is_dir());
        let ours = std::fs::read(path.join(SCRATCH_MARKER)).is_ok_and(|m| m == kind.as_bytes());
        if is_dir && ours {
            let _ = std::fs::remove_dir_all(&path);
        }
    }
}

/// Remove the temporary files of [`write_file`] (`.NAME.tmp-PID`) that killed runs
/// left directly in `dir`, only those whose process is gone: for folders a stage
/// writes into in place, where no folder rename clears them.
pub fn remove_stale_temp_files(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some((_, pid)) = name.strip_prefix('.').and_then(|r| r.rsplit_once(".tmp-")) else {
            continue;
        };
        // This process's own may be being written right now by another thread.
        if !pid
            .parse::<u32>()
            .is_ok_and(|p| process_alive(p) == Some(false))
        {
            continue;
        }
        let path = e.path();
        if std::fs::symlink_metadata(&path).is_ok_and(|m| m.is_file()) {
            let _ = std::fs::remove_file(&path);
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
                // Gone, or this process's own (left by an earlier run with the
                // same pid, or replaced by this run).
                let stale = pid
                    .parse::<u32>()
                    .is_ok_and(|p| p == std::process::id() || process_alive(p) == Some(false));
                if stale {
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
    fn replacing_an_output_keeps_what_the_user_added() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        let s = StagingDir::for_stage(&out, "eval", &[]).unwrap();
        std::fs::create_dir_all(s.path().join("S5")).unwrap();
        std::fs::write(s.path().join("S5/old.csv"), "old").unwrap();
        std::fs::write(s.path().join("report.json"), "1").unwrap();
        s.commit().unwrap();
        // The user's own files, beside and inside the program's.
        std::fs::write(out.join("NOTES.md"), "mine").unwrap();
        std::fs::write(out.join("S5/mine.txt"), "also mine").unwrap();
        std::fs::create_dir_all(out.join("work/deep")).unwrap();
        std::fs::write(out.join("work/deep/x"), "x").unwrap();
        #[cfg(unix)]
        std::os::unix::fs::symlink("/nonexistent", out.join("link")).unwrap();
        let s = StagingDir::for_stage(&out, "eval", &[]).unwrap();
        std::fs::create_dir_all(s.path().join("S5")).unwrap();
        std::fs::write(s.path().join("S5/new.csv"), "new").unwrap();
        std::fs::write(s.path().join("report.json"), "2").unwrap();
        s.commit().unwrap();
        let read = |p: &str| std::fs::read_to_string(out.join(p)).unwrap();
        assert_eq!(read("NOTES.md"), "mine");
        assert_eq!(read("S5/mine.txt"), "also mine");
        assert_eq!(read("work/deep/x"), "x");
        assert_eq!(read("report.json"), "2");
        assert_eq!(read("S5/new.csv"), "new");
        // What the previous run wrote and this one did not is gone.
        assert!(!out.join("S5/old.csv").exists());
        #[cfg(unix)]
        assert_eq!(
            std::fs::read_link(out.join("link")).unwrap(),
            Path::new("/nonexistent")
        );
        // The kept files stay the user's on the next run too.
        let s = StagingDir::for_stage(&out, "eval", &[]).unwrap();
        std::fs::write(s.path().join("report.json"), "3").unwrap();
        s.commit().unwrap();
        assert_eq!(read("NOTES.md"), "mine");
        assert_eq!(read("S5/mine.txt"), "also mine");
        assert!(!out.join("S5/new.csv").exists());
        // A user's file where the new output writes one: refused, nothing changed.
        let s = StagingDir::for_stage(&out, "eval", &[]).unwrap();
        std::fs::write(s.path().join("report.json"), "4").unwrap();
        std::fs::write(s.path().join("NOTES.md"), "the program's").unwrap();
        let e = s.commit().unwrap_err().to_string();
        assert!(e.contains("NOTES.md: not written by neft"), "{e}");
        assert_eq!(read("NOTES.md"), "mine");
        assert_eq!(read("report.json"), "3");
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, ["out"], "nothing left beside the output");
    }

    #[test]
    fn replacing_an_earlier_versions_output_keeps_all_it_does_not_replace() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        std::fs::create_dir_all(&out).unwrap();
        std::fs::write(out.join(OUTPUT_MARKER), marker_text("eval")).unwrap();
        std::fs::write(out.join("report.json"), "1").unwrap();
        std::fs::write(out.join("precious.txt"), "mine").unwrap();
        let s = StagingDir::for_stage(&out, "eval", &[]).unwrap();
        std::fs::write(s.path().join("report.json"), "2").unwrap();
        s.commit().unwrap();
        assert_eq!(
            std::fs::read_to_string(out.join("report.json")).unwrap(),
            "2"
        );
        assert_eq!(
            std::fs::read_to_string(out.join("precious.txt")).unwrap(),
            "mine"
        );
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

    #[test]
    fn scratch_is_removed_when_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let s = ScratchDir::new_in(dir.path(), "render").unwrap();
        let p = s.path().to_path_buf();
        std::fs::write(p.join("a.bvh"), b"x").unwrap();
        let other = ScratchDir::new_in(dir.path(), "render").unwrap();
        assert_ne!(p, other.path());
        assert!(
            p.join("a.bvh").exists(),
            "a second scratch folder removed the first"
        );
        drop(s);
        assert!(!p.exists());
        assert!(other.path().exists());
    }

    #[test]
    fn stale_scratch_of_dead_process_is_removed_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let make = |name: &str, marker: Option<&str>| {
            let p = dir.path().join(name);
            std::fs::create_dir_all(&p).unwrap();
            std::fs::write(p.join("frame.png"), b"x").unwrap();
            if let Some(m) = marker {
                std::fs::write(p.join(SCRATCH_MARKER), m).unwrap();
            }
            p
        };
        let dead = make("neft-render-999999999-0", Some("render"));
        // Not ours: no marker, another kind's marker, another kind, a name that only
        // looks alike, and a live process's folder.
        let unmarked = make("neft-render-999999998-0", None);
        let other_marker = make("neft-render-999999997-0", Some("bench-render"));
        let other_kind = make("neft-bench-render-999999999-0", Some("bench-render"));
        let odd = make("neft-render-999999999-x", Some("render"));
        let live = make(
            &format!("neft-render-{}-77", std::process::id()),
            Some("render"),
        );
        let s = ScratchDir::new_in(dir.path(), "render").unwrap();
        assert!(!dead.exists(), "a dead run's scratch was kept");
        for p in [&unmarked, &other_marker, &other_kind, &odd, &live] {
            assert!(p.join("frame.png").exists(), "{} was removed", p.display());
        }
        drop(s);
    }

    #[test]
    fn stale_temp_files_of_dead_processes_are_removed_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let file = |name: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, b"x").unwrap();
            p
        };
        let dead = file(".frame_0001.png.tmp-999999999");
        let kept = [
            file(&format!(".frame_0002.png.tmp-{}", std::process::id())),
            file("frame_0003.png"),
            file(".frame_0004.png.tmp-abc"),
            file("frame_0005.png.tmp-999999999"),
        ];
        let dead_dir = dir.path().join(".d.tmp-999999999");
        std::fs::create_dir(&dead_dir).unwrap();
        remove_stale_temp_files(dir.path());
        assert!(!dead.exists(), "a dead run's temporary file was kept");
        for p in kept.iter().chain([&dead_dir]) {
            assert!(p.exists(), "{} was removed", p.display());
        }
    }

    #[test]
    fn a_claim_that_wrote_nothing_leaves_no_folder() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("render");
        drop(claim_in_place(&out, "render", &[]).unwrap());
        assert!(!out.exists(), "a folder holding only the marker was left");
        let c = claim_in_place(&out, "render", &[]).unwrap();
        std::fs::write(out.join("frame_0000.png"), "x").unwrap();
        drop(c);
        assert!(out.join("frame_0000.png").is_file());
        // A folder that existed before the claim stays, marker and all.
        let kept = d.path().join("kept");
        std::fs::create_dir(&kept).unwrap();
        drop(claim_in_place(&kept, "render", &[]).unwrap());
        assert!(kept.join(OUTPUT_MARKER).is_file());
    }
}
