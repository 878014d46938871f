//! Reading datasets: Parquet in, a validated [`Dataset`] out, no panic and no unbounded
//! allocation on any input.

use std::collections::BTreeMap;
use std::fs::File;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int64Type, UInt32Type};
use arrow_array::{Array, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::schema::{COLUMNS, expected_type, from_key_values, type_matches};
use crate::validate::{Issue, Report, Severity, validate};
use crate::{Column, Columns, Dataset, DatasetError, Metadata, Result, STATE_COLUMNS, SimState};

/// A file may hold at most this many bytes of decoded columns per byte on disk
/// (plus [`MEMORY_FLOOR`]). Real datasets compress 1–20× (FrozenLake's constant columns
/// the most); a footer that claims far more rows than the bytes can encode is refused
/// before anything is allocated for them.
pub const MAX_EXPANSION: u64 = 256;

/// Decoded bytes any file may claim regardless of its size (64 MiB).
pub const MEMORY_FLOOR: u64 = 64 << 20;

/// Rows decoded per Arrow batch.
const BATCH_ROWS: usize = 8192;

/// A dataset read from disk, with the warnings its validation raised.
#[derive(Debug, Clone)]
pub struct Loaded {
    /// The dataset.
    pub dataset: Dataset,
    /// Warnings only: a dataset with hard errors is not returned.
    pub report: Report,
}

/// Reads and validates the dataset at `path`; hard validation errors are an
/// [`DatasetError::Invalid`] naming the file, the column and the first rows.
pub fn read_parquet(path: &Path) -> Result<Loaded> {
    let dataset = read_parquet_unvalidated(path)?;
    let report = validate(&dataset).into_result(path)?;
    Ok(Loaded { dataset, report })
}

/// Reads the dataset at `path`, checking its structure (Parquet integrity, metadata,
/// column types and widths, no nulls, declared sizes) but not its content rules; run
/// [`validate`] on the result for those.
pub fn read_parquet_unvalidated(path: &Path) -> Result<Dataset> {
    let file = File::open(path).map_err(|e| DatasetError::io(path, e))?;
    let size = file
        .metadata()
        .map_err(|e| DatasetError::io(path, e))?
        .len();
    // The Parquet decoder is written for trusted input; a panic inside it on a hostile
    // file becomes a "corrupt file" error instead of a crash.
    match catch_unwind(AssertUnwindSafe(|| read_file(file, size, path))) {
        Ok(result) => result,
        Err(panic) => {
            let what = crate::error::panic_message(panic.as_ref());
            Err(DatasetError::Corrupt {
                path: path.to_path_buf(),
                detail: what,
            })
        }
    }
}

fn read_file(file: File, size: u64, path: &Path) -> Result<Dataset> {
    let corrupt = |e: parquet::errors::ParquetError| DatasetError::Corrupt {
        path: path.to_path_buf(),
        detail: e.to_string(),
    };
    let mut pages = file.try_clone().map_err(|e| DatasetError::io(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(corrupt)?;
    let pq_meta = builder.metadata().clone();
    let kv: BTreeMap<String, String> = pq_meta
        .file_metadata()
        .key_value_metadata()
        .map(|kv| {
            kv.iter()
                .map(|e| (e.key.clone(), e.value.clone().unwrap_or_default()))
                .collect()
        })
        .unwrap_or_default();
    let meta = from_key_values(&kv, path)?;

    // Column presence and types.
    let schema = builder.schema().clone();
    let mut roots = Vec::with_capacity(COLUMNS.len());
    for name in COLUMNS {
        let expected = expected_type(name, &meta);
        let (idx, field) = schema
            .column_with_name(name)
            .ok_or_else(|| DatasetError::Schema {
                path: path.to_path_buf(),
                column: name.to_string(),
                expected: format!("a column of type {expected}"),
                found: "no such column".to_string(),
            })?;
        if !type_matches(field.data_type(), &expected) {
            return Err(DatasetError::Schema {
                path: path.to_path_buf(),
                column: name.to_string(),
                expected: format!("{expected} (from the declared spaces)"),
                found: field.data_type().to_string(),
            });
        }
        roots.push(idx);
    }
    let state_widths = state_columns(&schema, path, &mut roots)?;

    // Declared sizes against the bytes that are really there.
    let declared = pq_meta.file_metadata().num_rows();
    let in_groups: i64 = pq_meta
        .row_groups()
        .iter()
        .map(|g| g.num_rows().max(0))
        .sum();
    if declared < 0 || declared != in_groups {
        return Err(DatasetError::Corrupt {
            path: path.to_path_buf(),
            detail: format!("footer declares {declared} rows but its row groups hold {in_groups}"),
        });
    }
    let rows = declared as u64;
    let row_bytes = row_bytes(&meta) + state_widths.map_or(0, |(p, v)| 8 * (p + v) as u64);
    let budget = MEMORY_FLOOR.saturating_add(size.saturating_mul(MAX_EXPANSION));
    let claimed = rows.saturating_mul(row_bytes);
    if claimed > budget {
        return Err(DatasetError::TooLarge {
            path: path.to_path_buf(),
            message: format!(
                "the footer declares {rows} rows ({} of columns in memory) but the file is only {size} bytes; \
                 refusing to allocate more than {} for it",
                human_bytes(claimed),
                human_bytes(budget)
            ),
        });
    }
    for g in pq_meta.row_groups() {
        for c in g.columns() {
            let uncompressed = u64::try_from(c.uncompressed_size()).unwrap_or(u64::MAX);
            if uncompressed > budget {
                return Err(DatasetError::TooLarge {
                    path: path.to_path_buf(),
                    message: format!(
                        "column chunk `{}` declares {} uncompressed in a file of {size} bytes",
                        c.column_path(),
                        human_bytes(uncompressed)
                    ),
                });
            }
        }
    }

    // Every page of the columns to be decoded, against its chunk and row group.
    for g in pq_meta.row_groups() {
        let group_rows = g.num_rows().max(0) as u64;
        for c in g.columns() {
            let per_row = match c.column_path().parts().first().map(String::as_str) {
                Some(name @ ("observation" | "next_observation" | "action")) => {
                    let space = if name == "action" {
                        &meta.action_space
                    } else {
                        &meta.observation_space
                    };
                    if space.is_discrete() {
                        1
                    } else {
                        space.width() as u64
                    }
                }
                Some(name) if COLUMNS.contains(&name) => 1,
                _ => continue,
            };
            crate::pages::check_chunk(&mut pages, size, c, group_rows, per_row, path)?;
        }
    }

    let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
    let reader = builder
        .with_projection(mask)
        .with_batch_size(BATCH_ROWS)
        .build()
        .map_err(corrupt)?;
    let mut cols =
        Columns::with_capacity(&meta.observation_space, &meta.action_space, rows as usize);
    let mut state = state_widths.map(|(p, v)| SimState::with_capacity(p, v, rows as usize));
    let mut seen: u64 = 0;
    for batch in reader {
        let batch = batch.map_err(|e| DatasetError::Corrupt {
            path: path.to_path_buf(),
            detail: e.to_string(),
        })?;
        seen += batch.num_rows() as u64;
        if seen > rows {
            return Err(DatasetError::Corrupt {
                path: path.to_path_buf(),
                detail: format!("more rows decoded than the {rows} the footer declares"),
            });
        }
        append_batch(&mut cols, &batch, seen - batch.num_rows() as u64, path)?;
        if let Some(st) = state.as_mut() {
            append_state(st, &batch, seen - batch.num_rows() as u64, path)?;
        }
    }
    if seen != rows {
        return Err(DatasetError::Corrupt {
            path: path.to_path_buf(),
            detail: format!("the footer declares {rows} rows but {seen} were decoded"),
        });
    }
    Dataset::from_columns(cols, meta)
        .and_then(|ds| ds.with_state(state))
        .map_err(|e| DatasetError::Corrupt {
            path: path.to_path_buf(),
            detail: e.to_string(),
        })
}

/// The widths of the optional `qpos` and `qvel` columns (both or neither, each a
/// FixedSizeList<Float64> of width ≥ 1), their roots added to `roots`.
fn state_columns(
    schema: &arrow_schema::Schema,
    path: &Path,
    roots: &mut Vec<usize>,
) -> Result<Option<(usize, usize)>> {
    let found: Vec<Option<(usize, &DataType)>> = STATE_COLUMNS
        .iter()
        .map(|c| schema.column_with_name(c).map(|(i, f)| (i, f.data_type())))
        .collect();
    let expected = "FixedSizeList<Float64> of width ≥ 1 (the MuJoCo state before the step)";
    let mut widths = [0usize; 2];
    match (found[0], found[1]) {
        (None, None) => return Ok(None),
        (Some(_), None) | (None, Some(_)) => {
            let (have, miss) = if found[0].is_some() {
                ("qpos", "qvel")
            } else {
                ("qvel", "qpos")
            };
            return Err(DatasetError::Schema {
                path: path.to_path_buf(),
                column: miss.to_string(),
                expected: format!("a column of type {expected}, since `{have}` is present"),
                found: "no such column".to_string(),
            });
        }
        (Some(_), Some(_)) => {}
    }
    for (k, f) in found.into_iter().enumerate() {
        let Some((idx, ty)) = f else { continue };
        match ty {
            DataType::FixedSizeList(item, w)
                if *item.data_type() == DataType::Float64 && *w >= 1 =>
            {
                widths[k] = *w as usize;
                roots.push(idx);
            }
            other => {
                return Err(DatasetError::Schema {
                    path: path.to_path_buf(),
                    column: STATE_COLUMNS[k].to_string(),
                    expected: expected.to_string(),
                    found: other.to_string(),
                });
            }
        }
    }
    Ok(Some((widths[0], widths[1])))
}

fn append_state(st: &mut SimState, batch: &RecordBatch, offset: u64, path: &Path) -> Result<()> {
    let mut parts: Vec<&[f64]> = Vec::with_capacity(2);
    for (name, width) in [("qpos", st.nq()), ("qvel", st.nv())] {
        let wrong = || DatasetError::Corrupt {
            path: path.to_path_buf(),
            detail: format!("column `{name}` decoded to an unexpected type"),
        };
        let a = batch.column_by_name(name).ok_or_else(wrong)?;
        if a.null_count() > 0 {
            return Err(null_error(path, name, a.as_ref(), offset));
        }
        let list = a.as_fixed_size_list_opt().ok_or_else(wrong)?;
        let child = list.values();
        if child.null_count() > 0 {
            return Err(null_error(path, name, child.as_ref(), offset));
        }
        let floats = child
            .as_primitive_opt::<Float64Type>()
            .ok_or_else(wrong)?
            .values();
        let start = if list.is_empty() {
            0
        } else {
            list.value_offset_at(0) as usize
        };
        let end = start + list.len() * width;
        parts.push(floats.get(start..end).ok_or_else(wrong)?);
    }
    let (p, v) = (parts[0], parts[1]);
    for i in 0..p.len() / st.nq().max(1) {
        st.push(
            &p[i * st.nq()..(i + 1) * st.nq()],
            &v[i * st.nv()..(i + 1) * st.nv()],
        );
    }
    Ok(())
}

/// Decoded bytes per row.
fn row_bytes(meta: &Metadata) -> u64 {
    let value = |s: &crate::Space| {
        if s.is_discrete() {
            8
        } else {
            4 * s.width() as u64
        }
    };
    4 + 4 + 2 * value(&meta.observation_space) + value(&meta.action_space) + 4 + 1 + 1
}

fn human_bytes(b: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut x = b as f64;
    let mut u = 0;
    while x >= 1024.0 && u + 1 < UNITS.len() {
        x /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{b} B")
    } else {
        format!("{x:.1} {}", UNITS[u])
    }
}

fn null_error(path: &Path, column: &str, array: &dyn Array, offset: u64) -> DatasetError {
    let count = array.null_count() as u64;
    let rows = (0..array.len())
        .filter(|&i| array.is_null(i))
        .take(crate::validate::FIRST_ROWS)
        .map(|i| offset + i as u64)
        .collect();
    DatasetError::Invalid {
        path: path.to_path_buf(),
        issues: vec![Issue {
            severity: Severity::Error,
            column: column.to_string(),
            count,
            rows,
            message: "null value; the dataset format has no nulls".into(),
        }],
    }
}

fn append_batch(cols: &mut Columns, batch: &RecordBatch, offset: u64, path: &Path) -> Result<()> {
    let get = |name: &str| {
        batch
            .column_by_name(name)
            .ok_or_else(|| DatasetError::Corrupt {
                path: path.to_path_buf(),
                detail: format!("column `{name}` missing from a decoded batch"),
            })
    };
    let wrong = |name: &str| DatasetError::Corrupt {
        path: path.to_path_buf(),
        detail: format!("column `{name}` decoded to an unexpected type"),
    };
    for name in COLUMNS {
        let a = get(name)?;
        if a.null_count() > 0 {
            return Err(null_error(path, name, a.as_ref(), offset));
        }
    }
    for (name, out) in [("episode", &mut cols.episode), ("step", &mut cols.step)] {
        let a = get(name)?;
        out.extend_from_slice(
            a.as_primitive_opt::<UInt32Type>()
                .ok_or_else(|| wrong(name))?
                .values(),
        );
    }
    let r = get("reward")?;
    cols.reward.extend_from_slice(
        r.as_primitive_opt::<Float32Type>()
            .ok_or_else(|| wrong("reward"))?
            .values(),
    );
    for (name, out) in [
        ("terminal", &mut cols.terminal),
        ("timeout", &mut cols.timeout),
    ] {
        let a = get(name)?;
        out.extend(
            a.as_boolean_opt()
                .ok_or_else(|| wrong(name))?
                .values()
                .iter(),
        );
    }
    for (name, out) in [
        ("observation", &mut cols.observation),
        ("action", &mut cols.action),
        ("next_observation", &mut cols.next_observation),
    ] {
        let a = get(name)?;
        match out {
            Column::Discrete(v) => v.extend_from_slice(
                a.as_primitive_opt::<Int64Type>()
                    .ok_or_else(|| wrong(name))?
                    .values(),
            ),
            Column::Box { width, values } => {
                let list = a.as_fixed_size_list_opt().ok_or_else(|| wrong(name))?;
                let child = list.values();
                if child.null_count() > 0 {
                    return Err(null_error(path, name, child.as_ref(), offset));
                }
                let floats = child
                    .as_primitive_opt::<Float32Type>()
                    .ok_or_else(|| wrong(name))?
                    .values();
                let start = if list.is_empty() {
                    0
                } else {
                    list.value_offset_at(0) as usize
                };
                let end = start + list.len() * *width;
                let slice = floats.get(start..end).ok_or_else(|| wrong(name))?;
                values.extend_from_slice(slice);
            }
        }
    }
    Ok(())
}
