//! What a run writes: its folder, JSON, checkpoints (safetensors) and `curves.parquet`.

use std::path::{Path, PathBuf};

use o2o_datasets::table::{Table, TableColumn, write_table};
use serde::Serialize;
use tch::nn;

use super::CurveRow;
use crate::agents::DiscreteAgent;
use crate::agents::continuous::ContinuousAgent;
use crate::{Result, RlError};

/// Where a run writes.
#[derive(Debug, Clone)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    /// Creates `root` (and its parents).
    pub fn create(root: &Path) -> Result<Self> {
        std::fs::create_dir_all(root.join("checkpoints")).map_err(|e| RlError::Output {
            path: root.to_path_buf(),
            message: e.to_string(),
        })?;
        Ok(RunDir {
            root: root.to_path_buf(),
        })
    }
    /// The folder.
    pub fn path(&self) -> &Path {
        &self.root
    }
}

/// Writes `value` as pretty JSON to `path`, atomically.
pub fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| RlError::Output {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    o2o_datasets::write_text_atomic(path, &text)?;
    Ok(())
}

/// Saves every variable store of `agent` into `dir` as `NAME.safetensors` (each written
/// to a temporary name, then renamed), with `config.json` beside them.
pub fn save_checkpoint(
    agent: &dyn DiscreteAgent,
    dir: &Path,
    config: &impl Serialize,
) -> Result<()> {
    save_stores(&agent.stores(), dir, config)
}

/// [`save_checkpoint`] for a continuous agent.
pub fn save_continuous_checkpoint(
    agent: &dyn ContinuousAgent,
    dir: &Path,
    config: &impl Serialize,
) -> Result<()> {
    save_stores(&agent.stores(), dir, config)
}

fn save_stores(
    stores: &[(&'static str, &nn::VarStore)],
    dir: &Path,
    config: &impl Serialize,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| RlError::Output {
        path: dir.to_path_buf(),
        message: e.to_string(),
    })?;
    for (name, vs) in stores {
        let tmp = dir.join(format!(".{name}.tmp.safetensors"));
        let dst = dir.join(format!("{name}.safetensors"));
        vs.save(&tmp)?;
        std::fs::rename(&tmp, &dst).map_err(|e| RlError::Output {
            path: dst.clone(),
            message: e.to_string(),
        })?;
    }
    write_json(&dir.join("config.json"), config)
}

/// Loads the stores of `agent` from a folder written by [`save_checkpoint`].
pub fn load_checkpoint(agent: &mut dyn DiscreteAgent, dir: &Path) -> Result<()> {
    load_stores(agent.stores_mut(), dir)
}

/// Loads the stores of a continuous `agent` from a folder written by
/// [`save_continuous_checkpoint`].
pub fn load_continuous_checkpoint(agent: &mut dyn ContinuousAgent, dir: &Path) -> Result<()> {
    load_stores(agent.stores_mut(), dir)
}

fn load_stores(stores: Vec<(&'static str, &mut nn::VarStore)>, dir: &Path) -> Result<()> {
    for (name, vs) in stores {
        let p = dir.join(format!("{name}.safetensors"));
        vs.load(&p).map_err(|e| RlError::Checkpoint {
            path: p.clone(),
            message: e.to_string(),
        })?;
    }
    Ok(())
}

/// The columns of `curves.parquet`, one row per [`CurveRow`] (also the curve part of a
/// bench cell file).
pub fn curve_table(rows: &[CurveRow]) -> Table {
    let f = |g: &dyn Fn(&CurveRow) -> f64| TableColumn::F64(rows.iter().map(g).collect());
    let mut t = Table::default();
    t.push(
        "phase",
        TableColumn::Text(
            rows.iter()
                .map(|r| format!("{:?}", r.phase).to_lowercase())
                .collect(),
        ),
    );
    t.push(
        "epoch",
        TableColumn::U32(rows.iter().map(|r| r.epoch).collect()),
    );
    t.push(
        "gradient_step",
        TableColumn::U64(rows.iter().map(|r| r.gradient_step).collect()),
    );
    t.push(
        "env_steps",
        TableColumn::U64(rows.iter().map(|r| r.env_steps).collect()),
    );
    t.push("eval_return_mean", f(&|r| r.eval_return_mean));
    t.push("eval_return_std", f(&|r| r.eval_return_std));
    t.push("loss", f(&|r| r.metrics.loss));
    t.push("td_loss", f(&|r| r.metrics.td_loss));
    t.push("regularizer", f(&|r| r.metrics.regularizer));
    t.push("actor_loss", f(&|r| r.metrics.actor_loss));
    t.push("q_data_mean", f(&|r| r.q_data_mean));
    t.push("q_all_mean", f(&|r| r.q_all_mean));
    t.push("q_max_mean", f(&|r| r.q_max_mean));
    t.push("epsilon", f(&|r| r.epsilon));
    t
}

pub(super) fn write_curves(rows: &[CurveRow], kv: &[(String, String)], path: &Path) -> Result<()> {
    write_table(&curve_table(rows), kv, path)?;
    Ok(())
}
