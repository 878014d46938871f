//! Bytes-level entry points to every reader, for the fuzz targets in `fuzz/` and the
//! stable replay of their corpora (`datasets/tests/replay.rs`).
//!
//! Each function writes the bytes where the real reader expects a file (a fresh temp
//! folder) and calls that reader unchanged: the code under test is exactly what
//! `dataset validate`, `dataset import` and `scan` run. Each returns the reader's error
//! (or `Ok`); it never panics unless the reader does.
//!
//! The Minari importer reads a folder; [`minari`] builds one from bytes (see
//! [`split_minari`] for the layout).

use std::cell::RefCell;
use std::panic::{UnwindSafe, catch_unwind};
use std::path::Path;

use crate::import::{Format, ImportOptions, import};
use crate::{DatasetError, Result};

/// Runs `f` on `bytes` written to `NAME` in a fresh temp folder.
fn with_file<T>(name: &str, bytes: &[u8], f: impl FnOnce(&Path) -> Result<T>) -> Result<T> {
    let dir = tempfile::tempdir().map_err(|e| DatasetError::io(std::env::temp_dir(), e))?;
    let path = dir.path().join(name);
    std::fs::write(&path, bytes).map_err(|e| DatasetError::io(&path, e))?;
    f(&path)
}

/// `bytes` as an o2o-audit Parquet dataset: [`crate::read_parquet`] (structure and
/// validation).
pub fn parquet(bytes: &[u8]) -> Result<()> {
    with_file("data.parquet", bytes, |p| crate::read_parquet(p).map(drop))
}

/// `bytes` as a ground-truth sidecar: [`crate::truth::read_truth`].
pub fn truth(bytes: &[u8]) -> Result<()> {
    with_file("data.truth.parquet", bytes, |p| {
        crate::truth::read_truth(p).map(drop)
    })
}

/// `bytes` as a D4RL HDF5 file: `dataset import --format d4rl`.
pub fn d4rl(bytes: &[u8]) -> Result<()> {
    with_file("hopper-medium-v2.hdf5", bytes, |p| {
        import(Format::D4rl, p, ImportOptions::default()).map(drop)
    })
}

/// `bytes` as a NumPy `.npz` archive: `dataset import --format npz`.
pub fn npz(bytes: &[u8]) -> Result<()> {
    with_file("hopper-medium-v2.npz", bytes, |p| {
        import(Format::Npz, p, ImportOptions::default()).map(drop)
    })
}

/// `bytes` as one `.npy` member (the parser every `.npz` member goes through).
pub fn npy(bytes: &[u8]) -> std::result::Result<(), String> {
    crate::import::parse_npy(bytes).map(drop)
}

/// Splits fuzz bytes into a Minari folder's two files: a little-endian `u32` length `n`,
/// then `n` bytes of `metadata.json`, then the rest as `data/main_data.hdf5`. Fewer than
/// 4 bytes, or a length past the end, give what is there as `metadata.json` and an empty
/// data file.
pub fn split_minari(bytes: &[u8]) -> (&[u8], &[u8]) {
    let Some((len, rest)) = bytes.split_first_chunk::<4>() else {
        return (bytes, &[]);
    };
    let n = u32::from_le_bytes(*len) as usize;
    if n > rest.len() {
        return (rest, &[]);
    }
    rest.split_at(n)
}

/// Joins a Minari folder's `metadata.json` and `main_data.hdf5` into the bytes
/// [`split_minari`] splits (to build seed corpora).
pub fn join_minari(metadata: &[u8], data: &[u8]) -> Vec<u8> {
    let n = u32::try_from(metadata.len()).unwrap_or(u32::MAX);
    let mut out = n.to_le_bytes().to_vec();
    out.extend_from_slice(&metadata[..n as usize]);
    out.extend_from_slice(data);
    out
}

/// `bytes` as a Minari dataset folder ([`split_minari`]): `dataset import --format minari`.
pub fn minari(bytes: &[u8]) -> Result<()> {
    let (metadata, data) = split_minari(bytes);
    let dir = tempfile::tempdir().map_err(|e| DatasetError::io(std::env::temp_dir(), e))?;
    let root = dir.path().join("hopper-medium-v0");
    let data_dir = root.join("data");
    std::fs::create_dir_all(&data_dir).map_err(|e| DatasetError::io(&data_dir, e))?;
    for (name, b) in [("metadata.json", metadata), ("main_data.hdf5", data)] {
        let p = data_dir.join(name);
        std::fs::write(&p, b).map_err(|e| DatasetError::io(&p, e))?;
    }
    import(Format::Minari, &root, ImportOptions::default()).map(drop)
}

thread_local! {
    static LAST_PANIC: RefCell<String> = const { RefCell::new(String::new()) };
}

/// Runs `f` as a fuzz target's body: panics the readers catch themselves (their
/// `catch_unwind` around the Parquet and HDF5 decoders turns them into "corrupt file"
/// errors) stay quiet, and a panic that escapes `f` prints its message and location and
/// aborts, which libFuzzer reports as a crash.
///
/// libfuzzer-sys's own hook aborts at the first panic, before any `catch_unwind` can run,
/// so it would report the panics the readers already handle; this replaces it.
pub fn check(f: impl FnOnce() + UnwindSafe) {
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        std::panic::set_hook(Box::new(|info| {
            let at = info
                .location()
                .map(|l| format!(" at {}:{}", l.file(), l.line()))
                .unwrap_or_default();
            let msg = crate::error::panic_message(info.payload());
            LAST_PANIC.with(|p| *p.borrow_mut() = format!("{msg}{at}"));
        }))
    });
    if catch_unwind(f).is_err() {
        let msg = LAST_PANIC.with(|p| p.borrow().clone());
        eprintln!("panic escaped the reader: {msg}");
        std::process::abort();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn minari_bytes_split_and_join_round_trip() {
        let joined = join_minari(b"{\"a\": 1}", b"\x89HDF");
        assert_eq!(split_minari(&joined), (&b"{\"a\": 1}"[..], &b"\x89HDF"[..]));
        assert_eq!(split_minari(b"ab"), (&b"ab"[..], &b""[..]));
        assert_eq!(split_minari(b"\xff\0\0\0xyz"), (&b"xyz"[..], &b""[..]));
    }

    #[test]
    fn every_entry_point_refuses_noise_with_an_error() {
        let noise = b"not a dataset at all";
        assert!(parquet(noise).is_err());
        assert!(truth(noise).is_err());
        assert!(d4rl(noise).is_err());
        assert!(npz(noise).is_err());
        assert!(npy(noise).is_err());
        assert!(minari(noise).is_err());
    }
}
