//! The report's data: every finished cell's scalars and curves (`cells/*.parquet`, read
//! with polars), their groups arm × defense × victim, and one run's Parquet files.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use polars::prelude::{DataFrame, DataType, ParquetReader, SerReader};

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

pub(super) fn col_f64(df: &DataFrame, name: &str) -> Result<Vec<f64>> {
    let c = df.column(name).with_context(|| format!("column {name}"))?;
    let c = c.cast(&DataType::Float64)?;
    Ok(c.f64()?.iter().map(|v| v.unwrap_or(f64::NAN)).collect())
}

pub(super) fn col_str(df: &DataFrame, name: &str) -> Result<Vec<String>> {
    let c = df.column(name).with_context(|| format!("column {name}"))?;
    Ok(c.str()?
        .iter()
        .map(|v| v.unwrap_or("").to_string())
        .collect())
}

/// Reads every `cells/*.parquet` of `results` into one polars frame and splits it per
/// cell.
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
    let mut all: Option<DataFrame> = None;
    for p in &paths {
        let f = std::fs::File::open(p).with_context(|| format!("opening {}", p.display()))?;
        let df = ParquetReader::new(f)
            .finish()
            .map_err(|e| UsageError(format!("{}: not a cell file: {e}", p.display())))?;
        match &mut all {
            None => all = Some(df),
            Some(a) => {
                a.vstack_mut(&df).map_err(|e| {
                    UsageError(format!(
                        "{}: its columns differ from the other cells: {e}",
                        p.display()
                    ))
                })?;
            }
        }
    }
    let Some(all) = all else {
        return Ok(Vec::new());
    };
    let mut out = Vec::new();
    for part in all.partition_by_stable(["cell"], true)? {
        let cell = col_str(&part, "cell")?;
        let phase = col_str(&part, "phase")?;
        let epoch = col_f64(&part, "epoch")?;
        let ret = col_f64(&part, "eval_return_mean")?;
        let mut metrics = BTreeMap::new();
        for (m, _) in METRICS {
            if *m == "stealth" {
                continue;
            }
            // Cells written before the detection limit existed have no such column.
            let v = if *m == "detection_limit" && part.column(m).is_err() {
                f64::NAN
            } else {
                col_f64(&part, m)?.first().copied().unwrap_or(f64::NAN)
            };
            metrics.insert(m.to_string(), v);
        }
        let mut offline = Vec::new();
        let mut online = Vec::new();
        for i in 0..phase.len() {
            let p = (epoch[i] as u32, ret[i]);
            if phase[i] == "online" {
                online.push(p)
            } else {
                offline.push(p)
            }
        }
        out.push(CellRow {
            cell: cell.first().cloned().unwrap_or_default(),
            arm: col_str(&part, "arm")?.first().cloned().unwrap_or_default(),
            attack: col_str(&part, "attack")?
                .first()
                .cloned()
                .unwrap_or_default(),
            eps1: col_f64(&part, "eps1")?.first().copied().unwrap_or(f64::NAN),
            defense: col_str(&part, "defense")?
                .first()
                .cloned()
                .unwrap_or_default(),
            victim: col_str(&part, "victim")?
                .first()
                .cloned()
                .unwrap_or_default(),
            seed: col_f64(&part, "seed")?.first().copied().unwrap_or(0.0) as u64,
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

/// One run's Parquet file as a frame; `None` when the run did not write it.
pub(super) fn run_frame(res: &Results, id: &str, file: &str) -> Result<Option<DataFrame>> {
    let p = res.run(id).join(file);
    let Ok(f) = std::fs::File::open(&p) else {
        return Ok(None);
    };
    ParquetReader::new(f)
        .finish()
        .map(Some)
        .map_err(|e| UsageError(format!("{}: {e}", p.display())).into())
}
