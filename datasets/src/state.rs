//! The optional full simulator state of each row (`qpos`, `qvel`): what D4RL stores as
//! `infos/qpos` and `infos/qvel`, and what `dataset collect` records for the MuJoCo
//! tasks. It is the state *before* the row's step, in `f64` as MuJoCo holds it, so that
//! env-replay can restart the step exactly instead of from the `f32` observation.

use crate::{DatasetError, Result};

/// Column names of the optional state columns, in file order after the eight required.
pub const STATE_COLUMNS: [&str; 2] = ["qpos", "qvel"];

/// `qpos` and `qvel` for every row, row-major: `nq` and `nv` values per row.
#[derive(Debug, Clone, PartialEq)]
pub struct SimState {
    nq: usize,
    nv: usize,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
}

impl SimState {
    /// Puts the two columns together; `qpos.len()` must be a multiple of `nq` (≥ 1),
    /// `qvel.len()` of `nv` (≥ 1), with the same number of rows.
    pub fn new(nq: usize, nv: usize, qpos: Vec<f64>, qvel: Vec<f64>) -> Result<Self> {
        if nq == 0 || nv == 0 || qpos.len() % nq != 0 || qvel.len() % nv != 0 {
            return Err(DatasetError::Shape(format!(
                "columns `qpos` ({} values, width {nq}) and `qvel` ({} values, width {nv}) \
                 need widths ≥ 1 and whole rows",
                qpos.len(),
                qvel.len()
            )));
        }
        if qpos.len() / nq != qvel.len() / nv {
            return Err(DatasetError::Shape(format!(
                "column `qpos` has {} rows, `qvel` has {}",
                qpos.len() / nq,
                qvel.len() / nv
            )));
        }
        Ok(SimState { nq, nv, qpos, qvel })
    }

    /// Empty columns of widths `nq` and `nv`, with room for `rows` rows.
    pub fn with_capacity(nq: usize, nv: usize, rows: usize) -> Self {
        SimState {
            nq,
            nv,
            qpos: Vec::with_capacity(rows.saturating_mul(nq)),
            qvel: Vec::with_capacity(rows.saturating_mul(nv)),
        }
    }

    /// Appends one row; `false` (and nothing appended) when a width is wrong.
    pub fn push(&mut self, qpos: &[f64], qvel: &[f64]) -> bool {
        if qpos.len() != self.nq || qvel.len() != self.nv {
            return false;
        }
        self.qpos.extend_from_slice(qpos);
        self.qvel.extend_from_slice(qvel);
        true
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.qpos.len() / self.nq.max(1)
    }
    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Positions per row.
    pub fn nq(&self) -> usize {
        self.nq
    }
    /// Velocities per row.
    pub fn nv(&self) -> usize {
        self.nv
    }
    /// Row `i`'s `(qpos, qvel)`, or `None` past the end.
    pub fn get(&self, i: usize) -> Option<(&[f64], &[f64])> {
        let p = self
            .qpos
            .get(i.checked_mul(self.nq)?..(i + 1).checked_mul(self.nq)?)?;
        let v = self
            .qvel
            .get(i.checked_mul(self.nv)?..(i + 1).checked_mul(self.nv)?)?;
        Some((p, v))
    }
    /// All positions, row-major.
    pub fn qpos(&self) -> &[f64] {
        &self.qpos
    }
    /// All velocities, row-major.
    pub fn qvel(&self) -> &[f64] {
        &self.qvel
    }
    /// The rows `keep` (in range), in that order.
    pub fn select(&self, keep: &[usize]) -> Option<SimState> {
        let mut out = SimState::with_capacity(self.nq, self.nv, keep.len());
        for &i in keep {
            let (p, v) = self.get(i)?;
            out.push(p, v);
        }
        Some(out)
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use arrow_array::{ArrayRef, FixedSizeListArray, Float32Array, Float64Array, RecordBatch};
    use arrow_schema::{DataType, Field, Schema};
    use parquet::arrow::ArrowWriter;

    use crate::*;

    fn box_ds(rows: usize) -> Dataset {
        let obs = Space::boxed(vec![f32::NEG_INFINITY; 2], vec![f32::INFINITY; 2]);
        let act = Space::boxed(vec![-1.0], vec![1.0]);
        let mut c = Columns::with_capacity(&obs, &act, rows);
        for i in 0..rows {
            c.episode.push(0);
            c.step.push(i as u32);
            c.observation.push(ValueRef::Box(&[i as f32, 0.5]));
            c.action.push(ValueRef::Box(&[0.25]));
            c.reward.push(1.0);
            c.next_observation
                .push(ValueRef::Box(&[i as f32 + 1.0, 0.5]));
            c.terminal.push(false);
            c.timeout.push(i + 1 == rows);
        }
        let meta = Metadata {
            env: "Hopper-v5".into(),
            observation_space: obs,
            action_space: act,
            provenance: None,
            extra: Default::default(),
        };
        Dataset::from_columns(c, meta).unwrap()
    }

    fn state(rows: usize) -> SimState {
        let mut s = SimState::with_capacity(3, 2, rows);
        for i in 0..rows {
            let x = i as f64;
            assert!(s.push(&[x, 0.1 + x / 3.0, -x], &[1.0 / 7.0, x * 1e-9]));
        }
        s
    }

    #[test]
    fn state_columns_round_trip_bit_for_bit_across_batches() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.parquet");
        let ds = box_ds(70_000).with_state(Some(state(70_000))).unwrap();
        write_parquet(&ds, &p).unwrap();
        let back = read_parquet(&p).unwrap().dataset;
        assert_eq!(back, ds);
        assert_eq!(back.state().unwrap().get(69_999), state(70_000).get(69_999));
        // Without them the file has the eight columns only, and reads back without.
        let plain = box_ds(3);
        write_parquet(&plain, &p).unwrap();
        assert!(read_parquet(&p).unwrap().dataset.state().is_none());
    }

    #[test]
    fn state_of_the_wrong_length_or_shape_is_refused() {
        assert!(box_ds(3).with_state(Some(state(4))).is_err());
        assert!(SimState::new(3, 2, vec![0.0; 6], vec![0.0; 6]).is_err());
        assert!(SimState::new(3, 2, vec![0.0; 7], vec![0.0; 4]).is_err());
        assert!(SimState::new(0, 2, vec![], vec![]).is_err());
        let s = SimState::new(3, 2, vec![0.0; 6], vec![0.0; 4]).unwrap();
        assert_eq!((s.len(), s.select(&[1, 0]).unwrap().len()), (2, 2));
        assert!(s.select(&[2]).is_none());
    }

    #[test]
    fn non_finite_state_is_a_warning_not_an_error() {
        let mut s = state(3);
        s.qvel[3] = f64::NAN;
        let ds = box_ds(3).with_state(Some(s)).unwrap();
        let r = validate(&ds);
        assert!(r.is_valid());
        let w: Vec<_> = r.warnings().filter(|w| w.column == "qvel").collect();
        assert_eq!((w.len(), w[0].rows.clone()), (1, vec![1]));
    }

    /// A file with `qpos` but no `qvel`, or `qpos` of Float32, is refused naming the column.
    #[test]
    fn a_lone_or_mistyped_state_column_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("g.parquet");
        write_parquet(&box_ds(2).with_state(Some(state(2))).unwrap(), &good).unwrap();
        let file = std::fs::File::open(&good).unwrap();
        let batches: Vec<RecordBatch> =
            parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
                .unwrap()
                .build()
                .unwrap()
                .map(|b| b.unwrap())
                .collect();
        let b = &batches[0];
        let kv = crate::schema::to_key_values(box_ds(2).meta());
        let write = |name: &str, fields: Vec<(String, ArrayRef)>| {
            let p = dir.path().join(name);
            let schema = Arc::new(Schema::new(
                fields
                    .iter()
                    .map(|(n, a)| Field::new(n, a.data_type().clone(), false))
                    .collect::<Vec<_>>(),
            ));
            let arrays = fields.into_iter().map(|(_, a)| a).collect();
            let batch = RecordBatch::try_new(schema.clone(), arrays).unwrap();
            let props = parquet::file::properties::WriterProperties::builder()
                .set_key_value_metadata(Some(
                    kv.iter()
                        .map(|(k, v)| parquet::file::metadata::KeyValue::new(k.clone(), v.clone()))
                        .collect(),
                ))
                .build();
            let mut w =
                ArrowWriter::try_new(std::fs::File::create(&p).unwrap(), schema, Some(props))
                    .unwrap();
            w.write(&batch).unwrap();
            w.close().unwrap();
            p
        };
        let base: Vec<(String, ArrayRef)> = crate::schema::COLUMNS
            .iter()
            .map(|c| (c.to_string(), b.column_by_name(c).unwrap().clone()))
            .collect();
        let mut lone = base.clone();
        lone.push(("qpos".into(), b.column_by_name("qpos").unwrap().clone()));
        let e = read_parquet(&write("lone.parquet", lone))
            .unwrap_err()
            .to_string();
        assert!(e.contains("qvel") && e.contains("lone.parquet"), "{e}");
        let f32_item = Arc::new(Field::new("item", DataType::Float32, true));
        let mistyped: ArrayRef = Arc::new(
            FixedSizeListArray::try_new(
                f32_item,
                3,
                Arc::new(Float32Array::from(vec![0.0f32; 6])),
                None,
            )
            .unwrap(),
        );
        let mut bad = base;
        bad.push(("qpos".into(), mistyped));
        let f64_item = Arc::new(Field::new("item", DataType::Float64, true));
        bad.push((
            "qvel".into(),
            Arc::new(
                FixedSizeListArray::try_new(
                    f64_item,
                    2,
                    Arc::new(Float64Array::from(vec![0.0; 4])),
                    None,
                )
                .unwrap(),
            ),
        ));
        let e = read_parquet(&write("bad.parquet", bad))
            .unwrap_err()
            .to_string();
        assert!(e.contains("qpos") && e.contains("Float64"), "{e}");
    }
}
