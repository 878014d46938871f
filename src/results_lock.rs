//! One `bench` at a time per results folder: a lock file, `.bench.lock`, holding the
//! owner's process id (DESIGN.md, "Hostile input").
//!
//! Shards (`bench --shard I/N`) are made to run side by side on one folder and take no
//! lock; anything else that would write the same cells does. A lock whose process is gone
//! (killed outright, or a second Ctrl-C) is stale and taken over.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::exit::UsageError;

/// The lock file's name in a results folder.
pub const LOCK_FILE: &str = ".bench.lock";

/// A held lock; dropping it removes the file.
#[derive(Debug)]
pub struct ResultsLock {
    path: PathBuf,
}

/// Whether process `pid` is alive (Linux: `/proc/PID` exists; elsewhere assumed alive,
/// so that a lock is never stolen from a running bench).
fn alive(pid: u32) -> bool {
    if cfg!(target_os = "linux") {
        Path::new("/proc").join(pid.to_string()).exists()
    } else {
        true
    }
}

impl ResultsLock {
    /// Takes the lock of the results folder `root` (which exists), or refuses with a
    /// usage error naming the process that holds it.
    pub fn acquire(root: &Path) -> anyhow::Result<ResultsLock> {
        let path = root.join(LOCK_FILE);
        for _ in 0..2 {
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path)
            {
                Ok(mut f) => {
                    writeln!(f, "{}", std::process::id())
                        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
                    return Ok(ResultsLock { path });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    let text = std::fs::read_to_string(&path).unwrap_or_default();
                    match text.trim().parse::<u32>() {
                        Ok(pid) if pid != std::process::id() && !alive(pid) => {
                            // Stale: its bench is gone. Remove it and try once more (a
                            // bench starting at this very moment wins the create_new).
                            let _ = std::fs::remove_file(&path);
                        }
                        Ok(pid) => {
                            return Err(UsageError(format!(
                                "{} is in use by another bench (process {pid}, see {}); wait for it, \
                                 run shards with --shard I/N, or use another -o folder",
                                root.display(),
                                path.display()
                            ))
                            .into());
                        }
                        Err(_) => {
                            return Err(UsageError(format!(
                                "{} is locked by {}, which names no process; if no bench is running \
                                 on this folder, remove it",
                                root.display(),
                                path.display()
                            ))
                            .into());
                        }
                    }
                }
                Err(e) => return Err(anyhow::anyhow!("{}: {e}", path.display())),
            }
        }
        Err(UsageError(format!(
            "{} is in use by another bench that just started ({})",
            root.display(),
            path.display()
        ))
        .into())
    }
}

impl Drop for ResultsLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_is_refused_until_the_first_is_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let first = ResultsLock::acquire(dir.path()).unwrap();
        let lock = dir.path().join(LOCK_FILE);
        assert_eq!(
            std::fs::read_to_string(&lock).unwrap().trim(),
            std::process::id().to_string()
        );
        // The same process holds it: still refused (two benches in one process would
        // write the same cells too).
        let err = ResultsLock::acquire(dir.path()).unwrap_err().to_string();
        assert!(err.contains("in use by another bench"), "{err}");
        drop(first);
        assert!(!lock.exists());
        drop(ResultsLock::acquire(dir.path()).unwrap());
    }

    #[test]
    fn a_lock_of_a_process_that_is_gone_is_taken_over() {
        let dir = tempfile::tempdir().unwrap();
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let pid = child.id();
        child.wait().unwrap();
        std::fs::write(dir.path().join(LOCK_FILE), format!("{pid}\n")).unwrap();
        let lock = ResultsLock::acquire(dir.path()).unwrap();
        assert_eq!(
            std::fs::read_to_string(dir.path().join(LOCK_FILE))
                .unwrap()
                .trim(),
            std::process::id().to_string()
        );
        drop(lock);
        std::fs::write(dir.path().join(LOCK_FILE), "garbage").unwrap();
        let err = ResultsLock::acquire(dir.path()).unwrap_err().to_string();
        assert!(err.contains("names no process"), "{err}");
    }
}
