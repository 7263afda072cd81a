//! Crash-safe file replacement: a new version is written to a hidden
//! temporary file in the same directory, flushed to the disk, renamed over
//! the final name, and the directory is flushed so the rename itself
//! survives a power cut. rename(2) within one filesystem is atomic, so
//! readers (and a process restarted after SIGKILL) see either the whole old
//! version or the whole new one, never a prefix.
//!
//! Left-over temporary files (from a writer killed between create and
//! rename) are hidden, never read, and removed by the next writer of the
//! session ([`remove_orphan_temps`]).

use super::error::{Result, SessionError};
use std::fs::{self, File, OpenOptions};
use std::io::{self, Write};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Marks temporary files; see [`is_temp_name`].
const TEMP_MARK: &str = ".tmp-";

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// True for names this module gives to temporary files.
pub fn is_temp_name(file_name: &str) -> bool {
    file_name.starts_with('.') && file_name.contains(TEMP_MARK)
}

fn temp_path_for(path: &Path) -> Result<PathBuf> {
    let name =
        path.file_name()
            .and_then(|n| n.to_str())
            .ok_or_else(|| SessionError::UnsafeName {
                name: path.display().to_string(),
                what: "file to write",
                why: "it has no UTF-8 file name",
            })?;
    let n = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    Ok(path.with_file_name(format!(".{name}{TEMP_MARK}{}-{n}", std::process::id())))
}

/// Atomically replaces `path` with `bytes`. See [`write_atomic_with`].
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |f| f.write_all(bytes))
}

/// Atomically replaces `path` with whatever `fill` writes into the
/// temporary file. On any failure (ENOSPC included) the temporary file is
/// removed and `path` keeps its previous version; the error names `path`.
pub fn write_atomic_with(
    path: &Path,
    fill: impl FnOnce(&mut File) -> io::Result<()>,
) -> Result<()> {
    write_atomic_durable(path, true, fill)
}

/// [`write_atomic_with`], flushing to the disk only when `sync` is true.
/// Without the flushes the replacement is still atomic for every process
/// (a killed writer leaves the old or the new version), but a power cut may
/// lose the new version or, on some filesystems, leave it empty.
pub fn write_atomic_durable(
    path: &Path,
    sync: bool,
    fill: impl FnOnce(&mut File) -> io::Result<()>,
) -> Result<()> {
    let temp = temp_path_for(path)?;
    let dir = parent_dir(path);
    let written = (|| -> io::Result<()> {
        let mut file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o644)
            .open(&temp)?;
        fill(&mut file)?;
        // The data must be on disk before the rename makes it visible, or a
        // power cut could leave the final name pointing at an empty inode.
        if sync {
            file.sync_data()?;
        }
        Ok(())
    })();
    if let Err(e) = written {
        // Best effort: a temp file we cannot remove is still hidden and
        // ignored by readers.
        let _ = fs::remove_file(&temp);
        return Err(SessionError::io(path, "write", e));
    }
    if let Err(e) = fs::rename(&temp, path) {
        let _ = fs::remove_file(&temp);
        return Err(SessionError::io(path, "rename into place", e));
    }
    if sync {
        sync_dir(dir)?;
    }
    Ok(())
}

fn parent_dir(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// Flushes a directory's entries (new names, renames) to the disk.
pub fn sync_dir(dir: &Path) -> Result<()> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| SessionError::io(dir, "flush directory", e))
}

/// Creates `dir` (and parents) and flushes the parent of each newly made
/// level so the directory survives a crash.
pub fn create_dir_durable(dir: &Path) -> Result<()> {
    if dir.is_dir() {
        return Ok(());
    }
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        create_dir_durable(parent)?;
    }
    match fs::create_dir(dir) {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::AlreadyExists && dir.is_dir() => return Ok(()),
        Err(e) => return Err(SessionError::io(dir, "create directory", e)),
    }
    sync_dir(parent_dir(dir))
}

/// Removes temporary files left in `dir` by killed writers; returns what was
/// removed. Only the session's writer (which holds its lock) may call this:
/// a live writer's temp file must not disappear under it.
pub fn remove_orphan_temps(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut removed = Vec::new();
    for path in orphan_temps(dir)? {
        fs::remove_file(&path)
            .map_err(|e| SessionError::io(&path, "remove stale temporary file", e))?;
        removed.push(path);
    }
    if !removed.is_empty() {
        sync_dir(dir)?;
    }
    Ok(removed)
}

/// Temporary files (see [`is_temp_name`]) directly inside `dir`.
pub fn orphan_temps(dir: &Path) -> Result<Vec<PathBuf>> {
    let entries = match fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(SessionError::io(dir, "list directory", e)),
    };
    let mut found = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| SessionError::io(dir, "list directory", e))?;
        if entry.file_name().to_str().is_some_and(is_temp_name) {
            found.push(entry.path());
        }
    }
    found.sort();
    Ok(found)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_and_leaves_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.json");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two-two").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"two-two");
        assert!(orphan_temps(dir.path()).unwrap().is_empty());
    }

    #[test]
    fn enospc_midway_keeps_previous_version_and_names_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("manifest.json");
        write_atomic(&p, b"previous").unwrap();
        let err = write_atomic_with(&p, |f| {
            f.write_all(b"half of the new vers")?;
            Err(io::Error::from_raw_os_error(libc::ENOSPC))
        })
        .unwrap_err();
        assert!(
            matches!(&err, SessionError::NoSpace { path } if path == &p),
            "{err:?}"
        );
        assert!(err.to_string().contains("manifest.json"), "{err}");
        assert_eq!(fs::read(&p).unwrap(), b"previous");
        assert!(orphan_temps(dir.path()).unwrap().is_empty());
    }

    #[test]
    fn other_errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("no-such-dir").join("x.exr");
        let err = write_atomic(&p, b"x").unwrap_err();
        assert!(matches!(err, SessionError::Io { .. }), "{err:?}");
        assert!(err.to_string().contains("x.exr"), "{err}");
    }

    #[test]
    fn orphans_are_found_and_removed() {
        let dir = tempfile::tempdir().unwrap();
        fs::write(dir.path().join(".f.exr.tmp-1-2"), b"torn").unwrap();
        fs::write(dir.path().join("f.exr"), b"whole").unwrap();
        let removed = remove_orphan_temps(dir.path()).unwrap();
        assert_eq!(removed.len(), 1);
        assert!(dir.path().join("f.exr").exists());
        assert!(!dir.path().join(".f.exr.tmp-1-2").exists());
    }
}
