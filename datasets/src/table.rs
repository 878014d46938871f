//! Small result tables (training curves, bench cells) as zstd Parquet, written atomically,
//! and read back ([`read_table`], for `report`) with the same bounds as datasets.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, UInt32Type, UInt64Type};
use arrow_array::{
    Array, ArrayRef, BooleanArray, Float32Array, Float64Array, RecordBatch, StringArray,
    UInt32Array, UInt64Array,
};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;

use crate::atomic::temp_beside;
use crate::{DatasetError, MAX_EXPANSION, MEMORY_FLOOR, Result, write_atomic};

/// One column of a [`Table`].
#[derive(Debug, Clone, PartialEq)]
pub enum TableColumn {
    /// Utf8.
    Text(Vec<String>),
    /// UInt32.
    U32(Vec<u32>),
    /// UInt64.
    U64(Vec<u64>),
    /// Float64 (NaN for "not applicable").
    F64(Vec<f64>),
    /// Float32.
    F32(Vec<f32>),
    /// Boolean.
    Bool(Vec<bool>),
}

impl TableColumn {
    /// Rows.
    pub fn len(&self) -> usize {
        match self {
            TableColumn::Text(v) => v.len(),
            TableColumn::U32(v) => v.len(),
            TableColumn::U64(v) => v.len(),
            TableColumn::F64(v) => v.len(),
            TableColumn::F32(v) => v.len(),
            TableColumn::Bool(v) => v.len(),
        }
    }

    /// Whether the column has no rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The column's values as f64 (booleans as 0 and 1; integers past 2^53 rounded); `None`
    /// for text.
    pub fn to_f64(&self) -> Option<Vec<f64>> {
        Some(match self {
            TableColumn::Text(_) => return None,
            TableColumn::U32(v) => v.iter().map(|&x| x as f64).collect(),
            TableColumn::U64(v) => v.iter().map(|&x| x as f64).collect(),
            TableColumn::F64(v) => v.clone(),
            TableColumn::F32(v) => v.iter().map(|&x| x as f64).collect(),
            TableColumn::Bool(v) => v.iter().map(|&x| f64::from(u8::from(x))).collect(),
        })
    }

    /// The type's name, as in the Arrow schema.
    pub fn type_name(&self) -> &'static str {
        match self {
            TableColumn::Text(_) => "Utf8",
            TableColumn::U32(_) => "UInt32",
            TableColumn::U64(_) => "UInt64",
            TableColumn::F64(_) => "Float64",
            TableColumn::F32(_) => "Float32",
            TableColumn::Bool(_) => "Boolean",
        }
    }

    fn empty_like(t: &DataType) -> Option<TableColumn> {
        Some(match t {
            DataType::Utf8 | DataType::LargeUtf8 | DataType::Utf8View => {
                TableColumn::Text(Vec::new())
            }
            DataType::UInt32 => TableColumn::U32(Vec::new()),
            DataType::UInt64 => TableColumn::U64(Vec::new()),
            DataType::Float64 => TableColumn::F64(Vec::new()),
            DataType::Float32 => TableColumn::F32(Vec::new()),
            DataType::Boolean => TableColumn::Bool(Vec::new()),
            _ => return None,
        })
    }

    /// Appends `a` (of the type [`TableColumn::empty_like`] made this column for);
    /// `false` when its type is another.
    fn extend_from(&mut self, a: &dyn Array) -> bool {
        match self {
            TableColumn::Text(v) => {
                if let Some(s) = a.as_string_opt::<i32>() {
                    v.extend(s.iter().map(|x| x.unwrap_or_default().to_string()));
                } else if let Some(s) = a.as_string_opt::<i64>() {
                    v.extend(s.iter().map(|x| x.unwrap_or_default().to_string()));
                } else if let Some(s) = a.as_string_view_opt() {
                    v.extend(s.iter().map(|x| x.unwrap_or_default().to_string()));
                } else {
                    return false;
                }
            }
            TableColumn::U32(v) => match a.as_primitive_opt::<UInt32Type>() {
                Some(p) => v.extend_from_slice(p.values()),
                None => return false,
            },
            TableColumn::U64(v) => match a.as_primitive_opt::<UInt64Type>() {
                Some(p) => v.extend_from_slice(p.values()),
                None => return false,
            },
            TableColumn::F64(v) => match a.as_primitive_opt::<Float64Type>() {
                Some(p) => v.extend_from_slice(p.values()),
                None => return false,
            },
            TableColumn::F32(v) => match a.as_primitive_opt::<Float32Type>() {
                Some(p) => v.extend_from_slice(p.values()),
                None => return false,
            },
            TableColumn::Bool(v) => match a.as_boolean_opt() {
                Some(b) => v.extend(b.values().iter()),
                None => return false,
            },
        }
        true
    }

    fn array(&self) -> (DataType, ArrayRef) {
        match self {
            TableColumn::Text(v) => (DataType::Utf8, Arc::new(StringArray::from(v.clone()))),
            TableColumn::U32(v) => (DataType::UInt32, Arc::new(UInt32Array::from(v.clone()))),
            TableColumn::U64(v) => (DataType::UInt64, Arc::new(UInt64Array::from(v.clone()))),
            TableColumn::F64(v) => (DataType::Float64, Arc::new(Float64Array::from(v.clone()))),
            TableColumn::F32(v) => (DataType::Float32, Arc::new(Float32Array::from(v.clone()))),
            TableColumn::Bool(v) => (DataType::Boolean, Arc::new(BooleanArray::from(v.clone()))),
        }
    }
}

/// Named columns of equal length.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Table {
    /// (name, column), in file order.
    pub columns: Vec<(String, TableColumn)>,
}

impl Table {
    /// Adds a column.
    pub fn push(&mut self, name: &str, column: TableColumn) {
        self.columns.push((name.to_string(), column));
    }

    /// The column called `name`.
    pub fn column(&self, name: &str) -> Option<&TableColumn> {
        self.columns.iter().find(|(n, _)| n == name).map(|(_, c)| c)
    }

    /// Rows (of the first column; [`read_table`] and [`write_table`] check that all agree).
    pub fn rows(&self) -> usize {
        self.columns.first().map_or(0, |(_, c)| c.len())
    }
}

/// Reads a table that [`write_table`] or [`TableAppender`] wrote (or any Parquet file of
/// flat Utf8, UInt32, UInt64, Float32, Float64 and Boolean columns without nulls). As for
/// datasets, the footer's claims are checked against the file's size before anything is
/// decoded, and a panic inside the decoder is a "corrupt file" error.
pub fn read_table(path: &Path) -> Result<Table> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| read_table_file(path))) {
        Ok(result) => result,
        Err(panic) => Err(DatasetError::Corrupt {
            path: path.to_path_buf(),
            detail: crate::error::panic_message(panic.as_ref()),
        }),
    }
}

fn read_table_file(path: &Path) -> Result<Table> {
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
    let budget = MEMORY_FLOOR.saturating_add(size.saturating_mul(MAX_EXPANSION));
    let declared = b.metadata().file_metadata().num_rows();
    let rows = u64::try_from(declared).map_err(|_| corrupt(format!("{declared} rows")))?;
    let mut in_groups = 0u64;
    for g in b.metadata().row_groups() {
        let group_rows = u64::try_from(g.num_rows()).unwrap_or(u64::MAX);
        in_groups = in_groups.saturating_add(group_rows);
        for c in g.columns() {
            let uncompressed = u64::try_from(c.uncompressed_size()).unwrap_or(u64::MAX);
            if uncompressed > budget || group_rows.saturating_mul(8) > budget {
                return Err(DatasetError::TooLarge {
                    path: path.to_path_buf(),
                    message: format!(
                        "column chunk `{}` declares {uncompressed} bytes and {group_rows} rows in a file of {size} bytes",
                        c.column_path()
                    ),
                });
            }
            crate::pages::check_chunk(&mut pages, size, c, group_rows, 1, path)?;
        }
    }
    if in_groups != rows {
        return Err(corrupt(format!(
            "the footer declares {rows} rows but its row groups hold {in_groups}"
        )));
    }
    let mut table = Table::default();
    for f in b.schema().fields() {
        let column =
            TableColumn::empty_like(f.data_type()).ok_or_else(|| DatasetError::Schema {
                path: path.to_path_buf(),
                column: f.name().clone(),
                expected: "Utf8, UInt32, UInt64, Float32, Float64 or Boolean".into(),
                found: f.data_type().to_string(),
            })?;
        table.push(f.name(), column);
    }
    for batch in b.build().map_err(|e| corrupt(e.to_string()))? {
        let batch = batch.map_err(|e| corrupt(e.to_string()))?;
        for ((name, column), a) in table.columns.iter_mut().zip(batch.columns()) {
            if a.null_count() > 0 {
                return Err(DatasetError::Schema {
                    path: path.to_path_buf(),
                    column: name.clone(),
                    expected: "no nulls".into(),
                    found: format!("{} nulls", a.null_count()),
                });
            }
            if !column.extend_from(a.as_ref()) {
                return Err(corrupt(format!(
                    "column `{name}` decoded as {}",
                    a.data_type()
                )));
            }
        }
    }
    if let Some((name, c)) = table.columns.iter().find(|(_, c)| c.len() as u64 != rows) {
        return Err(corrupt(format!(
            "column `{name}` has {} rows, the footer declares {rows}",
            c.len()
        )));
    }
    Ok(table)
}

/// `table` as one record batch whose schema carries the key-value metadata `kv`.
fn record_batch(table: &Table, kv: &[(String, String)]) -> Result<RecordBatch> {
    let rows = table.columns.first().map(|(_, c)| c.len()).unwrap_or(0);
    if let Some((name, c)) = table.columns.iter().find(|(_, c)| c.len() != rows) {
        return Err(DatasetError::Shape(format!(
            "table column `{name}` has {} rows, expected {rows}",
            c.len()
        )));
    }
    let (fields, arrays): (Vec<Field>, Vec<ArrayRef>) = table
        .columns
        .iter()
        .map(|(name, c)| {
            let (t, a) = c.array();
            (Field::new(name, t, false), a)
        })
        .unzip();
    let schema = Arc::new(
        Schema::new(fields).with_metadata(
            kv.iter()
                .cloned()
                .collect::<std::collections::HashMap<_, _>>(),
        ),
    );
    RecordBatch::try_new(schema, arrays).map_err(|e| DatasetError::Shape(e.to_string()))
}

/// A Parquet writer of `schema` on `file`: zstd level 3, the key-value metadata `kv`.
fn writer<W: Write + Send>(
    file: W,
    schema: SchemaRef,
    kv: &[(String, String)],
    path: &Path,
) -> Result<ArrowWriter<W>> {
    let props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(
            ZstdLevel::try_new(3).map_err(|e| parquet_error(path, e))?,
        ))
        .set_key_value_metadata(Some(
            kv.iter()
                .map(|(k, v)| KeyValue::new(k.clone(), v.clone()))
                .collect(),
        ))
        .build();
    ArrowWriter::try_new(file, schema, Some(props)).map_err(|e| parquet_error(path, e))
}

fn parquet_error(path: &Path, e: parquet::errors::ParquetError) -> DatasetError {
    DatasetError::parquet_write(path, e)
}

/// Writes `table` to `path` with the key-value metadata `kv` (also in the embedded Arrow
/// schema), atomically.
pub fn write_table(table: &Table, kv: &[(String, String)], path: &Path) -> Result<()> {
    let batch = record_batch(table, kv)?;
    write_atomic(path, |file| {
        let mut w = writer(file, batch.schema(), kv, path)?;
        w.write(&batch).map_err(|e| parquet_error(path, e))?;
        w.close().map_err(|e| parquet_error(path, e))?;
        Ok(())
    })
}

/// A table written a part at a time: each [`append`](TableAppender::append) adds one row
/// group to a temporary file beside `path`, and [`finish`](TableAppender::finish) closes
/// it and renames it into place, so writing n parts costs O(n), not the O(n²) of
/// rewriting the whole table after each. Until `finish`, `path` is untouched; a process
/// killed outright leaves only a hidden `.NAME.*.o2o-tmp` file.
pub struct TableAppender {
    path: PathBuf,
    kv: Vec<(String, String)>,
    open: Option<(tempfile::NamedTempFile, ArrowWriter<File>)>,
}

impl TableAppender {
    /// An appender of `path` with the key-value metadata `kv`; nothing is created before
    /// the first part.
    pub fn new(path: &Path, kv: &[(String, String)]) -> Self {
        TableAppender {
            path: path.to_path_buf(),
            kv: kv.to_vec(),
            open: None,
        }
    }

    /// Appends `table` (the columns of the first part, in its order) as one row group.
    pub fn append(&mut self, table: &Table) -> Result<()> {
        let batch = record_batch(table, &self.kv)?;
        let path = &self.path;
        if self.open.is_none() {
            let tmp = temp_beside(path)?;
            let file = tmp
                .as_file()
                .try_clone()
                .map_err(|e| DatasetError::io(path, e))?;
            let w = writer(file, batch.schema(), &self.kv, path)?;
            self.open = Some((tmp, w));
        }
        if let Some((_, w)) = &mut self.open {
            w.write(&batch).map_err(|e| parquet_error(path, e))?;
            w.flush().map_err(|e| parquet_error(path, e))?;
        }
        Ok(())
    }

    /// Closes the file and renames it to `path`; without any part, writes nothing.
    pub fn finish(self) -> Result<()> {
        let path = &self.path;
        let Some((tmp, w)) = self.open else {
            return Ok(());
        };
        w.close().map_err(|e| parquet_error(path, e))?;
        tmp.as_file()
            .sync_all()
            .map_err(|e| DatasetError::io(path, e))?;
        tmp.persist(path)
            .map_err(|e| DatasetError::io(path, e.error))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow_array::Array;

    #[test]
    fn tables_round_trip_through_parquet() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.parquet");
        let mut t = Table::default();
        t.push(
            "phase",
            TableColumn::Text(vec!["offline".into(), "online".into()]),
        );
        t.push("epoch", TableColumn::U32(vec![1, 2]));
        t.push("ret", TableColumn::F64(vec![0.5, f64::NAN]));
        write_table(&t, &[("o2o.seed".into(), "3".into())], &p).unwrap();
        let f = std::fs::File::open(&p).unwrap();
        let r = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f).unwrap();
        assert_eq!(r.schema().field(1).data_type(), &DataType::UInt32);
        let b = r.build().unwrap().next().unwrap().unwrap();
        assert_eq!(b.num_rows(), 2);
        let mut bad = t.clone();
        bad.push("short", TableColumn::U64(vec![1]));
        assert!(write_table(&bad, &[], &p).is_err());
    }

    /// Appended parts read back as the table written whole, in one row group each; the
    /// file appears only at `finish`, and an appender without parts writes nothing.
    #[test]
    fn appended_parts_read_back_as_the_whole_table() {
        let dir = tempfile::tempdir().unwrap();
        let part = |e: u32, n: usize| {
            let mut t = Table::default();
            t.push("epoch", TableColumn::U32(vec![e; n]));
            t.push(
                "q",
                TableColumn::F64((0..n).map(|i| e as f64 + i as f64 / 10.0).collect()),
            );
            t
        };
        let (whole, appended) = (
            dir.path().join("whole.parquet"),
            dir.path().join("a.parquet"),
        );
        let mut a = TableAppender::new(&appended, &[]);
        let mut all = Table::default();
        all.push("epoch", TableColumn::U32(vec![]));
        all.push("q", TableColumn::F64(vec![]));
        for (e, n) in [(0, 3), (1, 2), (2, 4)] {
            a.append(&part(e, n)).unwrap();
            for ((_, c), (_, p)) in all.columns.iter_mut().zip(part(e, n).columns) {
                match (c, p) {
                    (TableColumn::U32(c), TableColumn::U32(p)) => c.extend(p),
                    (TableColumn::F64(c), TableColumn::F64(p)) => c.extend(p),
                    _ => unreachable!(),
                }
            }
        }
        assert!(!appended.exists());
        a.finish().unwrap();
        write_table(&all, &[], &whole).unwrap();
        let read = |p: &Path| {
            let f = std::fs::File::open(p).unwrap();
            let r =
                parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f).unwrap();
            let groups = r.metadata().num_row_groups();
            let (mut epochs, mut qs) = (Vec::new(), Vec::new());
            for b in r.build().unwrap() {
                let b = b.unwrap();
                let e = b.column(0).as_any().downcast_ref::<UInt32Array>().unwrap();
                let q = b.column(1).as_any().downcast_ref::<Float64Array>().unwrap();
                epochs.extend(e.values().iter().copied());
                qs.extend(q.values().iter().copied());
            }
            ((epochs, qs), groups)
        };
        let ((a_rows, a_groups), (w_rows, _)) = (read(&appended), read(&whole));
        assert_eq!(a_rows, w_rows);
        assert_eq!(a_groups, 3);
        let empty = dir.path().join("none.parquet");
        TableAppender::new(&empty, &[]).finish().unwrap();
        assert!(!empty.exists());
        let names: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert!(names.iter().all(|n| !n.ends_with(".o2o-tmp")), "{names:?}");
    }

    /// Every column type reads back as written (NaN included), across row groups; a column
    /// of a type tables do not have, a null and a file that is no Parquet are errors
    /// naming the file.
    #[test]
    fn read_table_returns_what_was_written_and_refuses_the_rest() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.parquet");
        let mut t = Table::default();
        t.push("s", TableColumn::Text(vec!["a".into(), "".into()]));
        t.push("u", TableColumn::U32(vec![1, u32::MAX]));
        t.push("w", TableColumn::U64(vec![u64::MAX, 0]));
        t.push("d", TableColumn::F64(vec![0.1, f64::NAN]));
        t.push("f", TableColumn::F32(vec![-0.5, 3.0]));
        t.push("b", TableColumn::Bool(vec![true, false]));
        write_table(&t, &[], &p).unwrap();
        let back = read_table(&p).unwrap();
        assert_eq!(back.rows(), 2);
        assert_eq!(format!("{back:?}"), format!("{t:?}"));
        assert_eq!(back.column("b").unwrap().to_f64().unwrap(), vec![1.0, 0.0]);
        assert!(back.column("s").unwrap().to_f64().is_none());
        assert!(back.column("nope").is_none());

        let mut a = TableAppender::new(&p, &[]);
        for e in 0..3 {
            let mut part = Table::default();
            part.push("epoch", TableColumn::U32(vec![e; 2]));
            a.append(&part).unwrap();
        }
        a.finish().unwrap();
        assert_eq!(
            read_table(&p).unwrap().column("epoch"),
            Some(&TableColumn::U32(vec![0, 0, 1, 1, 2, 2]))
        );

        let schema = Arc::new(Schema::new(vec![
            Field::new("i", DataType::Int64, true),
            Field::new("n", DataType::Float64, true),
        ]));
        let write = |cols: Vec<ArrayRef>| {
            let batch = RecordBatch::try_new(schema.clone(), cols).unwrap();
            let mut w =
                ArrowWriter::try_new(File::create(&p).unwrap(), schema.clone(), None).unwrap();
            w.write(&batch).unwrap();
            w.close().unwrap();
        };
        write(vec![
            Arc::new(arrow_array::Int64Array::from(vec![1])),
            Arc::new(Float64Array::from(vec![1.0])),
        ]);
        let e = read_table(&p).unwrap_err().to_string();
        assert!(e.contains("t.parquet") && e.contains("Int64"), "{e}");
        let schema = Arc::new(Schema::new(vec![Field::new("n", DataType::Float64, true)]));
        let batch = RecordBatch::try_new(
            schema.clone(),
            vec![Arc::new(Float64Array::from(vec![Some(1.0), None]))],
        )
        .unwrap();
        let mut w = ArrowWriter::try_new(File::create(&p).unwrap(), schema, None).unwrap();
        w.write(&batch).unwrap();
        w.close().unwrap();
        let e = read_table(&p).unwrap_err().to_string();
        assert!(e.contains("t.parquet") && e.contains("null"), "{e}");
        std::fs::write(&p, b"not parquet").unwrap();
        let e = read_table(&p).unwrap_err().to_string();
        assert!(e.contains("t.parquet"), "{e}");
    }
}
