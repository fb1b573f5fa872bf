//! The work-directory lock: taken before any input is read, so a second run on the same work
//! directory (a cron job overlapping the previous one) stops with exit 75 instead of colliding.
//! The lock file holds `pid@host`; a lock whose process no longer exists on this host is stale
//! and taken over.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{Error, WriteError};

/// Held lock; removed on drop.
pub struct WorkLock {
    path: PathBuf,
}

fn host() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname").map(|s| s.trim().to_string()).unwrap_or_else(|_| "unknown-host".into())
}

fn alive(pid: u32) -> bool {
    Path::new(&format!("/proc/{pid}")).exists()
}

impl WorkLock {
    /// Takes the lock of `dir` (which must exist).
    pub fn acquire(dir: &Path) -> Result<WorkLock, Error> {
        let path = dir.join("lock");
        let me = format!("{}@{}", std::process::id(), host());
        for _ in 0..3 {
            match std::fs::OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(mut f) => {
                    f.write_all(me.as_bytes()).and_then(|_| f.sync_all()).map_err(|e| WriteError::Io { path: path.clone(), source: e })?;
                    return Ok(WorkLock { path });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    let holder = std::fs::read_to_string(&path).unwrap_or_default();
                    let (pid, h) = holder.split_once('@').unwrap_or(("", ""));
                    // An empty lock older than a few seconds: its writer was killed between
                    // creating and writing it.
                    let abandoned = holder.is_empty()
                        && std::fs::metadata(&path)
                            .and_then(|m| m.modified())
                            .ok()
                            .and_then(|t| t.elapsed().ok())
                            .is_some_and(|age| age.as_secs() >= 10);
                    let stale = abandoned || (h == host() && pid.parse::<u32>().is_ok_and(|p| !alive(p)));
                    if !stale {
                        let holder =
                            if holder.is_empty() { "another run (lock being written)".into() } else { format!("process {pid} on {h}") };
                        return Err(Error::Locked { path, holder });
                    }
                    tracing::warn!(lock = %path.display(), holder = %holder, "removing a stale lock (its process is gone)");
                    let _ = std::fs::remove_file(&path);
                }
                Err(e) => return Err(WriteError::Create { path, source: e }.into()),
            }
        }
        Err(Error::Locked { path, holder: "a run that keeps re-taking it".into() })
    }
}

impl Drop for WorkLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn second_lock_is_refused_and_stale_lock_taken_over() {
        let dir = tempfile::tempdir().unwrap();
        let a = WorkLock::acquire(dir.path()).unwrap();
        let e = WorkLock::acquire(dir.path()).err().expect("held");
        assert_eq!(e.exit_code(), crate::error::ExitCode::TempFail);
        assert!(e.to_string().contains(&std::process::id().to_string()), "{e}");
        drop(a);
        // A lock of a process that no longer exists on this host.
        std::fs::write(dir.path().join("lock"), format!("{}@{}", u32::MAX - 7, host())).unwrap();
        let _b = WorkLock::acquire(dir.path()).unwrap();
    }
}
