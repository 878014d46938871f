//! The report's data: every finished cell's scalars and curves (`cells/*.parquet`, read
//! with `o2o_datasets::table::read_table`), their groups arm × defense × victim, and one
//! run's Parquet files.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Result;
use o2o_datasets::table::{Table, TableColumn, read_table};

use super::super::config::{Bench, METRICS};
use super::super::exec::Results;
use super::super::stats::Interval;
use crate::exit::UsageError;

/// One finished cell's scalars.
#[derive(Debug, Clone)]
pub struct CellRow {
    /// Cell id.
    pub cell: String,
    /// Arm id.
    pub arm: String,
    /// Attack kind (`clean`, `o2op`, …).
    pub attack: String,
    /// ε1.
    pub eps1: f64,
    /// Defense name.
    pub defense: String,
    /// Victim name.
    pub victim: String,
    /// Seed.
    pub seed: u64,
    /// Metric values by name ([`METRICS`]).
    pub metrics: BTreeMap<String, f64>,
    /// Offline curve (epoch, return), online curve (epoch, return).
    pub offline: Vec<(u32, f64)>,
    /// Online curve.
    pub online: Vec<(u32, f64)>,
}

/// A results file the report reads: its table and where it came from (for errors).
pub(super) struct Frame {
    path: PathBuf,
    table: Table,
}

impl Frame {
    /// Reads `path` (a bad file is a usage error naming it).
    pub(super) fn read(path: &Path) -> Result<Frame> {
        let table = read_table(path).map_err(|e| UsageError(e.to_string()))?;
        Ok(Frame {
            path: path.to_path_buf(),
            table,
        })
    }

    /// `table` as if read from a file called `test` (unit tests).
    #[cfg(test)]
    pub(super) fn of(table: Table) -> Frame {
        Frame {
            path: "test".into(),
            table,
        }
    }

    /// Whether the file has column `name`.
    pub(super) fn has(&self, name: &str) -> bool {
        self.table.column(name).is_some()
    }

    /// Column names, in file order.
    pub(super) fn names(&self) -> impl Iterator<Item = &str> {
        self.table.columns.iter().map(|(n, _)| n.as_str())
    }

    fn column(&self, name: &str) -> Result<&TableColumn> {
        self.table.column(name).ok_or_else(|| {
            UsageError(format!("{}: no column `{name}`", self.path.display())).into()
        })
    }

    /// A numeric or boolean column as f64.
    pub(super) fn f64(&self, name: &str) -> Result<Vec<f64>> {
        let c = self.column(name)?;
        c.to_f64().ok_or_else(|| {
            UsageError(format!(
                "{}: column `{name}` is {}, expected a number",
                self.path.display(),
                c.type_name()
            ))
            .into()
        })
    }

    /// A text column.
    pub(super) fn str(&self, name: &str) -> Result<&[String]> {
        match self.column(name)? {
            TableColumn::Text(v) => Ok(v),
            c => Err(UsageError(format!(
                "{}: column `{name}` is {}, expected text",
                self.path.display(),
                c.type_name()
            ))
            .into()),
        }
    }
}

/// Column names and types of `t`, which every cell file must share.
fn layout(t: &Table) -> Vec<(&str, &'static str)> {
    t.columns
        .iter()
        .map(|(n, c)| (n.as_str(), c.type_name()))
        .collect()
}

/// Reads every `cells/*.parquet` of `results` (in file-name order; every file with the
/// first one's columns) and splits their rows per cell, cells in order of first
/// appearance.
pub fn read_cells(res: &Results) -> Result<Vec<CellRow>> {
    let dir = res.cells_dir();
    let mut paths: Vec<PathBuf> = match std::fs::read_dir(&dir) {
        Ok(rd) => rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "parquet"))
            .collect(),
        Err(_) => Vec::new(),
    };
    paths.sort();
    let mut frames: Vec<Frame> = Vec::with_capacity(paths.len());
    for p in &paths {
        let f = Frame::read(p)
            .map_err(|e| UsageError(format!("{}: not a cell file: {e:#}", p.display())))?;
        if let Some(first) = frames.first()
            && layout(&first.table) != layout(&f.table)
        {
            return Err(UsageError(format!(
                "{}: its columns differ from the other cells: {:?} against {:?} in {}",
                p.display(),
                layout(&f.table),
                layout(&first.table),
                first.path.display()
            ))
            .into());
        }
        frames.push(f);
    }
    // Rows per cell (frame, row), cells in order of first appearance.
    let mut order: Vec<String> = Vec::new();
    let mut rows: BTreeMap<String, Vec<(usize, usize)>> = BTreeMap::new();
    for (k, f) in frames.iter().enumerate() {
        for (i, c) in f.str("cell")?.iter().enumerate() {
            let e = rows.entry(c.clone()).or_insert_with(|| {
                order.push(c.clone());
                Vec::new()
            });
            e.push((k, i));
        }
    }
    // The columns each frame's rows are read from.
    struct Cols<'a> {
        phase: &'a [String],
        epoch: Vec<f64>,
        ret: Vec<f64>,
        metrics: Vec<(&'static str, Vec<f64>)>,
        text: [&'a [String]; 4],
        eps1: Vec<f64>,
        seed: Vec<f64>,
    }
    let mut cols = Vec::with_capacity(frames.len());
    for f in &frames {
        let mut metrics = Vec::new();
        for (m, _) in METRICS {
            if *m == "stealth" {
                continue;
            }
            // Cells written before the detection limit existed have no such column.
            let v = if *m == "detection_limit" && !f.has(m) {
                vec![f64::NAN; f.table.rows()]
            } else {
                f.f64(m)?
            };
            metrics.push((*m, v));
        }
        cols.push(Cols {
            phase: f.str("phase")?,
            epoch: f.f64("epoch")?,
            ret: f.f64("eval_return_mean")?,
            metrics,
            text: [
                f.str("arm")?,
                f.str("attack")?,
                f.str("defense")?,
                f.str("victim")?,
            ],
            eps1: f.f64("eps1")?,
            seed: f.f64("seed")?,
        });
    }
    let mut out = Vec::new();
    for cell in order {
        let members = &rows[&cell];
        let (k0, i0) = members[0];
        let first = &cols[k0];
        let metrics = first
            .metrics
            .iter()
            .map(|(m, v)| (m.to_string(), v[i0]))
            .collect();
        let mut offline = Vec::new();
        let mut online = Vec::new();
        for &(k, i) in members {
            let c = &cols[k];
            let p = (c.epoch[i] as u32, c.ret[i]);
            if c.phase[i] == "online" {
                online.push(p)
            } else {
                offline.push(p)
            }
        }
        let [arm, attack, defense, victim] = first.text.map(|t| t[i0].clone());
        out.push(CellRow {
            cell,
            arm,
            attack,
            eps1: first.eps1[i0],
            defense,
            victim,
            seed: first.seed[i0] as u64,
            metrics,
            offline,
            online,
        });
    }
    // Stealthiness: offline return over the clean victim's (same victim, defense, seed).
    let clean: BTreeMap<(String, String, u64), f64> = out
        .iter()
        .filter(|c| c.attack == "clean")
        .map(|c| {
            (
                (c.victim.clone(), c.defense.clone(), c.seed),
                c.metrics["offline_return"],
            )
        })
        .collect();
    for c in &mut out {
        let s = clean
            .get(&(c.victim.clone(), c.defense.clone(), c.seed))
            .map(|base| {
                if *base > 0.0 {
                    c.metrics["offline_return"] / base
                } else {
                    f64::NAN
                }
            })
            .unwrap_or(f64::NAN);
        c.metrics.insert("stealth".into(), s);
    }
    Ok(out)
}

/// Aggregated row: arm × defense × victim.
pub(super) struct Group<'a> {
    pub arm: String,
    pub defense: String,
    pub victim: String,
    pub cells: Vec<&'a CellRow>,
}

pub(super) fn groups<'a>(bench: &Bench, cells: &'a [CellRow]) -> Vec<Group<'a>> {
    let mut out = Vec::new();
    for arm in &bench.arms {
        for def in &bench.defenses {
            for v in &bench.config.victims {
                let members: Vec<&CellRow> = cells
                    .iter()
                    .filter(|c| c.arm == arm.id && c.defense == def.name && c.victim == v.name)
                    .collect();
                if !members.is_empty() {
                    out.push(Group {
                        arm: arm.id.clone(),
                        defense: def.name.clone(),
                        victim: v.name.clone(),
                        cells: members,
                    });
                }
            }
        }
    }
    out
}

pub(super) fn interval(g: &Group, metric: &str) -> Interval {
    let xs: Vec<f64> = g
        .cells
        .iter()
        .map(|c| c.metrics.get(metric).copied().unwrap_or(f64::NAN))
        .collect();
    Interval::of(&xs)
}

/// Mean curve with interval over seeds, per epoch.
pub(super) fn mean_curve(
    cells: &[&CellRow],
    online: bool,
) -> (Vec<f64>, Vec<f64>, Vec<(f64, f64)>) {
    let mut by: BTreeMap<u32, Vec<f64>> = BTreeMap::new();
    for c in cells {
        for &(e, r) in if online { &c.online } else { &c.offline } {
            by.entry(e).or_default().push(r);
        }
    }
    let mut x = Vec::new();
    let mut y = Vec::new();
    let mut band = Vec::new();
    for (e, v) in by {
        let i = Interval::of(&v);
        x.push(e as f64);
        y.push(i.mean);
        band.push((i.low, i.high));
    }
    (x, y, band)
}

/// One run's Parquet file; `None` when the run did not write it.
pub(super) fn run_frame(res: &Results, id: &str, file: &str) -> Result<Option<Frame>> {
    let p = res.run(id).join(file);
    if std::fs::File::open(&p).is_err() {
        return Ok(None);
    }
    Frame::read(&p).map(Some)
}
