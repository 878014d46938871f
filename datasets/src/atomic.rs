//! Atomic file creation: write to a temporary file in the target's folder, then rename.

use std::fs::File;
use std::io::Write;
use std::path::Path;

use crate::{DatasetError, Result};

/// Creates `path` by running `fill` on a temporary file beside it and renaming that file
/// into place once `fill` succeeded and the bytes are on disk.
///
/// If `fill` fails (or panics), the temporary file is removed and `path` is untouched: a
/// reader never sees a partial file. Only a process killed outright (SIGKILL, power loss)
/// can leave a hidden `.NAME.*.o2o-tmp` file behind; the target itself is never partial.
pub fn write_atomic<T>(path: &Path, fill: impl FnOnce(&mut File) -> Result<T>) -> Result<T> {
    let mut tmp = temp_beside(path)?;
    let out = fill(tmp.as_file_mut())?;
    tmp.as_file_mut()
        .flush()
        .map_err(|e| DatasetError::io(path, e))?;
    tmp.as_file()
        .sync_all()
        .map_err(|e| DatasetError::io(path, e))?;
    tmp.persist(path)
        .map_err(|e| DatasetError::io(path, e.error))?;
    Ok(out)
}

/// Writes `text` to `path` atomically (see [`write_atomic`]): JSON, Markdown, HTML reports.
pub fn write_text_atomic(path: &Path, text: &str) -> Result<()> {
    write_atomic(path, |f| {
        f.write_all(text.as_bytes())
            .map_err(|e| DatasetError::io(path, e))
    })
}

/// A temporary file in `path`'s folder, named `.NAME.*.o2o-tmp`, with the usual
/// permissions (0666 & !umask), to be renamed to `path` once complete.
pub(crate) fn temp_beside(path: &Path) -> Result<tempfile::NamedTempFile> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let name = path
        .file_name()
        .ok_or_else(|| DatasetError::io(path, std::io::Error::other("not a file name")))?
        .to_string_lossy()
        .into_owned();
    let prefix = format!(".{name}.");
    let mut builder = tempfile::Builder::new();
    builder.prefix(&prefix).suffix(".o2o-tmp");
    // tempfile creates 0600 files; a dataset should get the usual 0666 & !umask.
    #[cfg(unix)]
    builder.permissions(std::os::unix::fs::PermissionsExt::from_mode(0o666));
    builder.tempfile_in(dir).map_err(|e| {
        // tempfile's own message names the hidden temporary file; name the folder instead.
        let why = match e.kind() {
            std::io::ErrorKind::NotFound => "no such folder".to_string(),
            std::io::ErrorKind::PermissionDenied => "permission denied".to_string(),
            kind => kind.to_string(),
        };
        let msg = format!("cannot create a file in {}: {why}", dir.display());
        DatasetError::io(path, std::io::Error::new(e.kind(), msg))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn entries(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn failure_midway_leaves_nothing_behind_and_keeps_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out.parquet");
        std::fs::write(&target, b"old").unwrap();
        let err = write_atomic(&target, |f| {
            f.write_all(&[7u8; 100_000]).unwrap();
            Err::<(), _>(DatasetError::Shape("injected failure".into()))
        });
        assert!(err.is_err());
        assert_eq!(entries(dir.path()), vec!["out.parquet".to_string()]);
        assert_eq!(std::fs::read(&target).unwrap(), b"old");
    }

    #[test]
    fn panic_midway_leaves_nothing_behind() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("new.parquet");
        let t = target.clone();
        let result = std::panic::catch_unwind(move || {
            write_atomic(&t, |f| -> Result<()> {
                f.write_all(b"partial").unwrap();
                panic!("interrupted");
            })
        });
        assert!(result.is_err());
        assert!(entries(dir.path()).is_empty(), "{:?}", entries(dir.path()));
    }

    #[test]
    fn success_replaces_the_target() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("x.bin");
        write_atomic(&target, |f| {
            f.write_all(b"new").map_err(|e| DatasetError::io("x", e))
        })
        .unwrap();
        assert_eq!(std::fs::read(&target).unwrap(), b"new");
        assert_eq!(entries(dir.path()), vec!["x.bin".to_string()]);
    }
}
