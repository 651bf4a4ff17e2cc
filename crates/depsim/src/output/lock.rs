//! One writer per output folder: a lock file `.depsim.lock` holding the writer's process id,
//! locked with the operating system's advisory file lock (`File::try_lock`) for the life of
//! the run, `depsim field` or `depsim convergence` that writes into the folder.
//!
//! The operating system releases the lock when its process ends in any way (SIGKILL
//! included), so a lock file whose lock is free belongs to a dead process: it is taken over
//! with a warning naming that process. The file is removed when the holder finishes.

use std::fs::{File, OpenOptions};
use std::io::{self, Read, Seek, SeekFrom, Write};
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

/// The lock file's name inside the output folder.
pub const LOCK_FILE: &str = ".depsim.lock";

/// The held lock of one output folder; dropping it removes the lock file and releases it.
#[derive(Debug)]
pub struct OutputLock {
    path: PathBuf,
    file: File,
}

/// Why a folder could not be locked.
#[derive(Debug)]
pub enum LockError {
    /// Another live process holds the lock; its process id as the lock file gives it.
    Held {
        /// The lock file.
        path: PathBuf,
        /// The holder's process id, as the lock file gives it.
        pid: Option<u32>,
    },
    /// The lock file could not be created, read or locked.
    Io {
        /// The lock file.
        path: PathBuf,
        /// The I/O error.
        error: io::Error,
    },
}

impl std::fmt::Display for LockError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LockError::Held { path, pid } => write!(
                f,
                "another depsim process{} is writing into this folder (its lock {}); wait for it \
                 to finish, or choose another --out",
                pid.map(|p| format!(" (pid {p})")).unwrap_or_default(),
                path.display()
            ),
            LockError::Io { path, error } => write!(f, "{}: {error}", path.display()),
        }
    }
}

impl OutputLock {
    /// Lock `dir` (which must exist) for this process. A lock file left by a process that
    /// ended without removing it is taken over: the returned message names that process.
    pub fn acquire(dir: &Path) -> Result<(OutputLock, Option<String>), LockError> {
        let path = dir.join(LOCK_FILE);
        let io_err = |error: io::Error| LockError::Io {
            path: path.clone(),
            error,
        };
        // A holder that finishes removes the file between our open and our lock: the lock we
        // then get is on a file no one else sees, so check it is still the one at `path`.
        loop {
            let mut file = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&path)
                .map_err(io_err)?;
            match file.try_lock() {
                Ok(()) => {}
                Err(std::fs::TryLockError::WouldBlock) => {
                    return Err(LockError::Held {
                        pid: read_pid(&mut file),
                        path,
                    })
                }
                Err(std::fs::TryLockError::Error(e)) => return Err(io_err(e)),
            }
            let same = match (file.metadata(), std::fs::metadata(&path)) {
                (Ok(a), Ok(b)) => a.ino() == b.ino() && a.dev() == b.dev(),
                _ => false,
            };
            if !same {
                continue;
            }
            let stale = read_pid(&mut file).filter(|&p| p != std::process::id());
            file.set_len(0).map_err(io_err)?;
            file.seek(SeekFrom::Start(0)).map_err(io_err)?;
            writeln!(file, "{}", std::process::id()).map_err(io_err)?;
            file.sync_all().map_err(io_err)?;
            let note = stale.map(|p| {
                format!(
                    "{}: took over the lock of process {p}, which ended without releasing it",
                    path.display()
                )
            });
            return Ok((OutputLock { path, file }, note));
        }
    }
}

/// The process id a lock file holds, if it holds one.
fn read_pid(file: &mut File) -> Option<u32> {
    let mut s = String::new();
    file.seek(SeekFrom::Start(0)).ok()?;
    file.read_to_string(&mut s).ok()?;
    s.trim().parse().ok()
}

impl Drop for OutputLock {
    fn drop(&mut self) {
        // Remove the file while it is still locked, so no one locks a file about to vanish
        // without noticing (acquire's inode check).
        let _ = std::fs::remove_file(&self.path);
        let _ = self.file.unlock();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("depsim-lock-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_second_lock_of_a_held_folder_is_refused_naming_the_holder() {
        let d = scratch("held");
        let (lock, note) = OutputLock::acquire(&d).unwrap();
        assert!(note.is_none());
        let text = std::fs::read_to_string(d.join(LOCK_FILE)).unwrap();
        assert_eq!(text.trim(), std::process::id().to_string());
        // A second open file description of the same file: the lock is per description, so
        // this is refused as a second process would be.
        match OutputLock::acquire(&d) {
            Err(LockError::Held { pid, .. }) => assert_eq!(pid, Some(std::process::id())),
            other => panic!("expected Held, got {other:?}"),
        }
        drop(lock);
        assert!(
            !d.join(LOCK_FILE).exists(),
            "the holder removes its lock file"
        );
        let (_again, note) = OutputLock::acquire(&d).unwrap();
        assert!(note.is_none());
    }

    #[test]
    fn the_lock_file_of_a_dead_process_is_taken_over_with_a_note() {
        let d = scratch("stale");
        // The file a killed process leaves: its pid, no lock held.
        std::fs::write(d.join(LOCK_FILE), "4194303\n").unwrap();
        let (_lock, note) = OutputLock::acquire(&d).unwrap();
        let note = note.expect("a note on the stale lock");
        assert!(note.contains("process 4194303"), "{note}");
        let text = std::fs::read_to_string(d.join(LOCK_FILE)).unwrap();
        assert_eq!(text.trim(), std::process::id().to_string());
    }
}
