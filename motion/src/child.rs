//! Child processes (Blender, the PyTorch reference) that do not outlive the run
//! that started them.
//!
//! Why: a `neft` killed on its own (SIGKILL, or a signal sent to it rather than to
//! its process group) would otherwise leave its Blender rendering into a folder
//! nobody reads, or a PyTorch benchmark holding the CPU for minutes.

use std::process::Command;

/// Make `cmd`'s process receive SIGKILL when the thread that spawns it ends, the
/// run's death included (Linux's parent-death signal; elsewhere nothing changes).
/// The spawning thread must wait for the child, as `output()`/`wait()` do.
pub fn end_with_parent(cmd: &mut Command) -> &mut Command {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::process::CommandExt;
        let parent = std::process::id() as libc::pid_t;
        // SAFETY: the closure runs between fork and exec and only makes two
        // async-signal-safe system calls.
        unsafe {
            cmd.pre_exec(move || {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // The run died between fork and prctl: the signal will never come.
                if libc::getppid() != parent {
                    return Err(std::io::Error::other(
                        "the process that started this one has ended",
                    ));
                }
                Ok(())
            });
        }
    }
    cmd
}

/// Whether process `pid` is running, from Linux's `/proc` (false without it). A
/// zombie has ended: only its parent has not yet collected it.
pub fn running(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|s| s.rsplit_once(") ").map(|(_, r)| !r.starts_with('Z')))
        .unwrap_or(false)
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;
    use std::time::{Duration, Instant};

    /// A child started through `end_with_parent` by a thread that then ends
    /// is killed; one started without it lives on.
    #[test]
    fn child_is_killed_when_its_starting_thread_ends() {
        let start = |guarded: bool| {
            std::thread::spawn(move || {
                let mut cmd = Command::new("sleep");
                cmd.arg("30");
                if guarded {
                    end_with_parent(&mut cmd);
                }
                cmd.spawn().unwrap()
            })
            .join()
            .unwrap()
        };
        let mut guarded = start(true);
        let mut free = start(false);
        let t = Instant::now();
        while running(guarded.id()) && t.elapsed() < Duration::from_secs(10) {
            std::thread::sleep(Duration::from_millis(20));
        }
        let guarded_alive = running(guarded.id());
        let free_alive = running(free.id());
        let _ = free.kill();
        let _ = guarded.kill();
        let _ = free.wait();
        let _ = guarded.wait();
        assert!(
            !guarded_alive,
            "the guarded child outlived its starting thread"
        );
        assert!(free_alive, "the unguarded child should still run");
    }
}
