//! Replays every committed fuzz input (fuzz/corpus/TARGET/ and fuzz/artifacts/TARGET/)
//! through the entry point its target fuzzes (`o2o_datasets::fuzz`), on stable: each must
//! give an error or Ok, never a panic that escapes the reader.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::PathBuf;

use o2o_datasets::fuzz;

fn fuzz_dir() -> PathBuf {
    // The manifest folder as cargo passes it when it runs the test (a test binary reused
    // from a build in another checkout would otherwise look in that checkout), else the
    // one it was compiled in.
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")))
        .join("../fuzz")
}

/// The corpus and crasher files of `target`, sorted.
fn inputs(target: &str) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for sub in ["corpus", "artifacts"] {
        let Ok(dir) = std::fs::read_dir(fuzz_dir().join(sub).join(target)) else {
            continue;
        };
        for e in dir.flatten() {
            if e.path().is_file() {
                out.push(e.path());
            }
        }
    }
    out.sort();
    out
}

fn replay(target: &str, run: impl Fn(&[u8])) {
    let files = inputs(target);
    assert!(
        !files.is_empty(),
        "no committed corpus for fuzz target {target}"
    );
    let mut escaped = Vec::new();
    for f in &files {
        let bytes = std::fs::read(f).expect("read corpus file");
        if catch_unwind(AssertUnwindSafe(|| run(&bytes))).is_err() {
            escaped.push(f.display().to_string());
        }
    }
    assert!(
        escaped.is_empty(),
        "{target}: {} of {} inputs panicked:\n{}",
        escaped.len(),
        files.len(),
        escaped.join("\n")
    );
}

#[test]
fn parquet_corpus_replays_cleanly() {
    replay("parquet", |b| drop(fuzz::parquet(b)));
}

#[test]
fn truth_corpus_replays_cleanly() {
    replay("truth", |b| drop(fuzz::truth(b)));
}

#[test]
fn d4rl_corpus_replays_cleanly() {
    replay("d4rl", |b| drop(fuzz::d4rl(b)));
}

#[test]
fn minari_corpus_replays_cleanly() {
    replay("minari", |b| drop(fuzz::minari(b)));
}

#[test]
fn npz_corpus_replays_cleanly() {
    replay("npz", |b| drop(fuzz::npz(b)));
}

#[test]
fn npy_corpus_replays_cleanly() {
    replay("npy", |b| drop(fuzz::npy(b)));
}
