//! The hostile corpus (tests/fixtures/hostile/, made by make_hostile.py): every file gets
//! the error class its manifest names, from the reader of its format, with a message that
//! names it; the valid files they were made from (control/) load.

use std::path::{Path, PathBuf};

use o2o_datasets::DatasetError;
use o2o_datasets::import::{Format, ImportOptions, import};

fn hostile() -> PathBuf {
    // The manifest folder as cargo passes it when it runs the test (a test binary reused
    // from a build in another checkout would otherwise look in that checkout), else the
    // one it was compiled in.
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")))
        .join("../tests/fixtures/hostile")
}

fn class(e: &DatasetError) -> &'static str {
    match e {
        DatasetError::Io { .. } => "Io",
        DatasetError::Corrupt { .. } => "Corrupt",
        DatasetError::Schema { .. } => "Schema",
        DatasetError::Metadata { .. } => "Metadata",
        DatasetError::TooLarge { .. } => "TooLarge",
        DatasetError::Invalid { .. } => "Invalid",
        DatasetError::Source { .. } => "Source",
        DatasetError::Shape(_) => "Shape",
    }
}

/// Reads `path` as `format` (the manifest's names) the way `dataset validate` and
/// `dataset import` do.
fn read(format: &str, path: &Path) -> Result<(), DatasetError> {
    let fmt = match format {
        "parquet" => return o2o_datasets::read_parquet(path).map(drop),
        "d4rl" => Format::D4rl,
        "minari" => Format::Minari,
        "npz" => Format::Npz,
        other => panic!("manifest names an unknown format {other:?}"),
    };
    import(fmt, path, ImportOptions::default()).map(drop)
}

#[derive(serde::Deserialize)]
struct Entry {
    file: String,
    format: String,
    class: String,
    why: String,
}

fn manifest() -> Vec<Entry> {
    let text = std::fs::read_to_string(hostile().join("manifest.json")).expect("manifest.json");
    serde_json::from_str(&text).expect("manifest.json is a list of entries")
}

#[test]
fn every_hostile_file_gets_its_error_class_naming_the_file() {
    // The TOML files are the binary's (tests/cli/hostile.rs).
    let entries: Vec<Entry> = manifest()
        .into_iter()
        .filter(|e| e.format != "toml")
        .collect();
    assert!(
        entries.len() >= 40,
        "only {} hostile dataset files",
        entries.len()
    );
    let mut wrong = Vec::new();
    for e in &entries {
        let path = hostile().join(&e.file);
        assert!(
            path.exists(),
            "{} is in the manifest but not on disk",
            e.file
        );
        match read(&e.format, &path) {
            Ok(()) => wrong.push(format!(
                "{} ({}): loaded; expected {}",
                e.file, e.why, e.class
            )),
            Err(err) => {
                let msg = err.to_string();
                let named = path.file_name().unwrap().to_string_lossy().into_owned();
                if class(&err) != e.class || !msg.contains(&named) {
                    wrong.push(format!(
                        "{} ({}): expected {}, got {}: {msg}",
                        e.file,
                        e.why,
                        e.class,
                        class(&err)
                    ));
                }
            }
        }
    }
    assert!(
        wrong.is_empty(),
        "{} of {}:\n{}",
        wrong.len(),
        entries.len(),
        wrong.join("\n")
    );
}

#[test]
fn the_files_the_hostile_ones_were_made_from_load() {
    for (format, file) in [
        ("parquet", "control/frozenlake.parquet"),
        ("parquet", "control/frozenlake-dictionary.parquet"),
        ("parquet", "control/hopper.parquet"),
        ("d4rl", "control/hopper-medium-v2.hdf5"),
        ("d4rl", "control/hopper-v1-btree.hdf5"),
        ("minari", "control/minari-hopper"),
        ("npz", "control/hopper-medium-v2.npz"),
        ("npz", "control/hopper-medium-v2-compressed.npz"),
    ] {
        if let Err(e) = read(format, &hostile().join(file)) {
            panic!("{file}: {e}");
        }
    }
}

#[test]
fn a_page_header_claiming_2_gib_is_refused_naming_the_page() {
    // The chunk metadata is honest; only the first page header of `reward` lies.
    let path = hostile().join("parquet/page-claims-2gib.parquet");
    let err = o2o_datasets::read_parquet(&path).unwrap_err();
    let msg = err.to_string();
    assert_eq!(class(&err), "TooLarge", "{msg}");
    assert!(
        msg.contains("column chunk `reward`") && msg.contains("2147483647 bytes uncompressed"),
        "{msg}"
    );
    let path = hostile().join("parquet/page-claims-1e9-values.parquet");
    let msg = o2o_datasets::read_parquet(&path).unwrap_err().to_string();
    assert!(msg.contains("1000000000 values"), "{msg}");
}
