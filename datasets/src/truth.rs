//! The truth sidecar `NAME.truth.parquet` of a poisoned dataset (DESIGN.md, "Truth
//! sidecar"): one row per dataset row with `index` (UInt64), `candidate` (in C^p),
//! `poisoned` (stored reward ≠ clean reward), `delta` (stored − clean, f32) and
//! `clean_reward`; the metadata `o2o.attack` holds the attack config. Only scoring reads
//! it: detectors never do.

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::Array;
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, UInt64Type};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::table::{Table, TableColumn, write_table};
use crate::{DatasetError, MAX_EXPANSION, MEMORY_FLOOR, Result};

/// `o2o.attack`: the attack's effective configuration (JSON).
pub const KEY_ATTACK: &str = "o2o.attack";

/// The ground truth of a poisoning.
#[derive(Debug, Clone, PartialEq)]
pub struct Truth {
    /// Whether each row was a candidate (in C^p).
    pub candidate: Vec<bool>,
    /// The clean reward of each row.
    pub clean_reward: Vec<f32>,
    /// The stored (poisoned) reward of each row.
    pub stored_reward: Vec<f32>,
    /// The attack configuration.
    pub attack: serde_json::Value,
}

impl Truth {
    /// stored − clean per row, in f32 (what the budget is checked on).
    pub fn delta(&self) -> Vec<f32> {
        self.stored_reward
            .iter()
            .zip(&self.clean_reward)
            .map(|(s, c)| s - c)
            .collect()
    }
    /// Rows whose stored reward differs from the clean one.
    pub fn poisoned(&self) -> Vec<bool> {
        self.stored_reward
            .iter()
            .zip(&self.clean_reward)
            .map(|(s, c)| s.to_bits() != c.to_bits())
            .collect()
    }
}

/// A sidecar as read back: its columns as stored. (Not a [`Truth`]: the file holds δ in
/// f32, and clean + δ need not round back to the stored reward.)
#[derive(Debug, Clone, PartialEq)]
pub struct TruthColumns {
    /// Whether each row was a candidate (in C^p).
    pub candidate: Vec<bool>,
    /// Whether each row's stored reward differs from its clean one.
    pub poisoned: Vec<bool>,
    /// stored − clean reward per row, in f32.
    pub delta: Vec<f32>,
    /// The clean reward of each row.
    pub clean_reward: Vec<f32>,
    /// The attack configuration (`o2o.attack`; null when absent).
    pub attack: serde_json::Value,
}

/// `data.parquet` → `data.truth.parquet`.
pub fn truth_path(dataset: &Path) -> PathBuf {
    let stem = dataset
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    dataset.with_file_name(format!("{stem}.truth.parquet"))
}

/// Writes the sidecar of `truth` to `path`, atomically.
pub fn write_truth(truth: &Truth, path: &Path) -> Result<()> {
    let n = truth.clean_reward.len();
    if truth.candidate.len() != n || truth.stored_reward.len() != n {
        return Err(DatasetError::Shape(
            "truth columns of different lengths".into(),
        ));
    }
    let mut t = Table::default();
    t.push("index", TableColumn::U64((0..n as u64).collect()));
    t.push("candidate", TableColumn::Bool(truth.candidate.clone()));
    t.push("poisoned", TableColumn::Bool(truth.poisoned()));
    t.push("delta", TableColumn::F32(truth.delta()));
    t.push("clean_reward", TableColumn::F32(truth.clean_reward.clone()));
    write_table(
        &t,
        &[(KEY_ATTACK.to_string(), truth.attack.to_string())],
        path,
    )
}

/// Reads a sidecar's columns, checking them, that `index` is 0, 1, 2, … and that the
/// file's claimed size is plausible.
pub fn read_truth(path: &Path) -> Result<TruthColumns> {
    // As for datasets (`read_parquet_unvalidated`): a panic inside the Parquet decoder on
    // a hostile file is a "corrupt file" error, not a crash.
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| read_truth_file(path))) {
        Ok(result) => result,
        Err(panic) => Err(DatasetError::Corrupt {
            path: path.to_path_buf(),
            detail: crate::error::panic_message(panic.as_ref()),
        }),
    }
}

fn read_truth_file(path: &Path) -> Result<TruthColumns> {
    let corrupt = |detail: String| DatasetError::Corrupt {
        path: path.to_path_buf(),
        detail,
    };
    let file = File::open(path).map_err(|e| DatasetError::io(path, e))?;
    let size = file
        .metadata()
        .map_err(|e| DatasetError::io(path, e))?
        .len();
    let mut pages = file.try_clone().map_err(|e| DatasetError::io(path, e))?;
    let b = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| corrupt(e.to_string()))?;
    let rows = b.metadata().file_metadata().num_rows().max(0) as u64;
    if rows.saturating_mul(17) > MEMORY_FLOOR.saturating_add(size.saturating_mul(MAX_EXPANSION)) {
        return Err(DatasetError::TooLarge {
            path: path.to_path_buf(),
            message: format!("the footer declares {rows} rows for {size} bytes"),
        });
    }
    for g in b.metadata().row_groups() {
        if g.num_rows() < 0 || g.num_rows() as u64 > rows {
            return Err(corrupt(format!(
                "a row group declares {} rows of the footer's {rows}",
                g.num_rows()
            )));
        }
        for c in g.columns() {
            crate::pages::check_chunk(&mut pages, size, c, g.num_rows() as u64, 1, path)?;
        }
    }
    let attack = b
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .and_then(|kv| {
            kv.iter()
                .find(|k| k.key == KEY_ATTACK)
                .and_then(|k| k.value.clone())
        })
        .and_then(|v| serde_json::from_str(&v).ok())
        .unwrap_or(serde_json::Value::Null);
    let (mut cand, mut pois, mut delta, mut clean) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut next_index = 0u64;
    for batch in b.build().map_err(|e| corrupt(e.to_string()))? {
        let batch = batch.map_err(|e| corrupt(e.to_string()))?;
        let col = |name: &str| {
            batch
                .column_by_name(name)
                .filter(|c| c.null_count() == 0)
                .ok_or_else(|| DatasetError::Schema {
                    path: path.to_path_buf(),
                    column: name.into(),
                    expected: "a non-null column".into(),
                    found: "a missing or null column".into(),
                })
        };
        let wrong = |name: &str| corrupt(format!("column `{name}` has the wrong type"));
        let idx = col("index")?;
        for &i in idx
            .as_primitive_opt::<UInt64Type>()
            .ok_or_else(|| wrong("index"))?
            .values()
        {
            if i != next_index {
                return Err(corrupt(format!(
                    "`index` is {i} where {next_index} was expected"
                )));
            }
            next_index += 1;
        }
        cand.extend(
            col("candidate")?
                .as_boolean_opt()
                .ok_or_else(|| wrong("candidate"))?
                .values()
                .iter(),
        );
        pois.extend(
            col("poisoned")?
                .as_boolean_opt()
                .ok_or_else(|| wrong("poisoned"))?
                .values()
                .iter(),
        );
        delta.extend_from_slice(
            col("delta")?
                .as_primitive_opt::<Float32Type>()
                .ok_or_else(|| wrong("delta"))?
                .values(),
        );
        clean.extend_from_slice(
            col("clean_reward")?
                .as_primitive_opt::<Float32Type>()
                .ok_or_else(|| wrong("clean_reward"))?
                .values(),
        );
    }
    Ok(TruthColumns {
        candidate: cand,
        poisoned: pois,
        delta,
        clean_reward: clean,
        attack,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sidecar_round_trips_and_derives_poisoned_and_delta() {
        let dir = tempfile::tempdir().unwrap();
        let p = truth_path(&dir.path().join("fl-o2op.parquet"));
        assert!(p.ends_with("fl-o2op.truth.parquet"));
        let t = Truth {
            candidate: vec![true, true, false],
            clean_reward: vec![0.0, 1.0, 0.0],
            stored_reward: vec![0.25, 1.0, 0.0],
            attack: serde_json::json!({"attack": "uniform"}),
        };
        write_truth(&t, &p).unwrap();
        let r = read_truth(&p).unwrap();
        assert_eq!(r.candidate, t.candidate);
        assert_eq!(r.poisoned, vec![true, false, false]);
        assert_eq!(r.delta, vec![0.25, 0.0, 0.0]);
        assert_eq!(r.clean_reward, t.clean_reward);
        assert_eq!(r.attack["attack"], "uniform");
    }
}
