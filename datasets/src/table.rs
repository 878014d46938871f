//! Small result tables (training curves, bench cells) as zstd Parquet, written atomically.

use std::path::Path;
use std::sync::Arc;

use arrow_array::{
    ArrayRef, BooleanArray, Float32Array, Float64Array, RecordBatch, StringArray, UInt32Array,
    UInt64Array,
};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;

use crate::{DatasetError, Result, write_atomic};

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
    fn len(&self) -> usize {
        match self {
            TableColumn::Text(v) => v.len(),
            TableColumn::U32(v) => v.len(),
            TableColumn::U64(v) => v.len(),
            TableColumn::F64(v) => v.len(),
            TableColumn::F32(v) => v.len(),
            TableColumn::Bool(v) => v.len(),
        }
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
}

/// Writes `table` to `path` with the key-value metadata `kv` (also in the embedded Arrow
/// schema), atomically.
pub fn write_table(table: &Table, kv: &[(String, String)], path: &Path) -> Result<()> {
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
    let batch = RecordBatch::try_new(schema.clone(), arrays)
        .map_err(|e| DatasetError::Shape(e.to_string()))?;
    write_atomic(path, |file| {
        let pq = |e: parquet::errors::ParquetError| DatasetError::Corrupt {
            path: path.to_path_buf(),
            detail: format!("while writing: {e}"),
        };
        let props = WriterProperties::builder()
            .set_compression(Compression::ZSTD(ZstdLevel::try_new(3).map_err(pq)?))
            .set_key_value_metadata(Some(
                kv.iter()
                    .map(|(k, v)| KeyValue::new(k.clone(), v.clone()))
                    .collect(),
            ))
            .build();
        let mut w = ArrowWriter::try_new(file, schema.clone(), Some(props)).map_err(pq)?;
        w.write(&batch).map_err(pq)?;
        w.close().map_err(pq)?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
