//! Cell reuse: a cell whose training inputs equal a finished cell's trains the same victim
//! again, bit for bit (DESIGN.md: same seed, same result on CPU), so it takes that cell's
//! training instead of repeating it. The inputs are the defended dataset's content (every
//! column `Replay::from_dataset` reads, and its spaces), the environment, the victim's
//! whole `TrainConfig` (its thread count too), the seed and the checkpoint the online phase
//! may start from. In a bench of clean and attack arms × a defense that restores the clean
//! data (e.g. O2OP × replay-repair), the restored cells are the clean cells' victims.
//!
//! `trained/KEY.json` records the cell that trained the victim of training key KEY and its
//! [`RunSummary`] (floats as their bits, so that NaN and every last bit survive). It is
//! written after that cell's own cell file, so a record always names a finished cell; a
//! `--resume` after an interruption finds the records of the finished cells.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use o2o_datasets::{Column, Dataset};
use o2o_rl::agents::UpdateMetrics;
use o2o_rl::o2o::{CurveRow, Phase, RunSummary};
use o2o_rl::train::TrainConfig;
use serde_json::{Value, json};
use sha2::{Digest, Sha256};

use super::exec::Results;
use super::job::Trained;

/// The training key of a victim: sha256 over what its training reads.
pub(super) fn train_key(
    data: &Dataset,
    env: &str,
    cfg: &TrainConfig,
    seed: u64,
    offline_from: Option<&Path>,
    batched: bool,
) -> Result<String> {
    let mut h = Sha256::new();
    let mut field = |name: &str, bytes: &[u8]| {
        h.update((name.len() as u64).to_le_bytes());
        h.update(name.as_bytes());
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(bytes);
    };
    let meta = data.meta();
    field("env", env.as_bytes());
    field(
        "spaces",
        format!("{:?} {:?}", meta.observation_space, meta.action_space).as_bytes(),
    );
    field(
        "config",
        serde_json::to_string(cfg)
            .context("encoding the victim's config")?
            .as_bytes(),
    );
    field("seed", &seed.to_le_bytes());
    // The batched runner's victims are not bit-identical to the unbatched runner's.
    field("runner", if batched { b"batched" } else { b"single" });
    field(
        "offline_from",
        offline_from
            .map(|p| p.display().to_string())
            .unwrap_or_default()
            .as_bytes(),
    );
    let u32s = |v: &[u32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<_>>();
    let bools = |v: &[bool]| v.iter().map(|&b| b as u8).collect::<Vec<_>>();
    let column = |c: &Column| match c {
        Column::Discrete(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<_>>(),
        Column::Box { width, values } => (*width as u64)
            .to_le_bytes()
            .into_iter()
            .chain(values.iter().flat_map(|x| x.to_bits().to_le_bytes()))
            .collect(),
    };
    field("episode", &u32s(data.episode()));
    field("step", &u32s(data.step()));
    field("observation", &column(data.observation()));
    field("action", &column(data.action()));
    field(
        "reward",
        &data
            .reward()
            .iter()
            .flat_map(|r| r.to_bits().to_le_bytes())
            .collect::<Vec<_>>(),
    );
    field("next_observation", &column(data.next_observation()));
    field("terminal", &bools(data.terminal()));
    field("timeout", &bools(data.timeout()));
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

fn record_path(res: &Results, key: &str) -> PathBuf {
    res.root.join("trained").join(format!("{key}.json"))
}

fn bits(x: f64) -> Value {
    json!(x.to_bits())
}

fn row_json(r: &CurveRow) -> Value {
    let f = [
        r.eval_return_mean,
        r.eval_return_std,
        r.metrics.loss,
        r.metrics.td_loss,
        r.metrics.regularizer,
        r.metrics.actor_loss,
        r.q_data_mean,
        r.q_all_mean,
        r.q_max_mean,
        r.epsilon,
    ]
    .map(bits);
    json!({
        "phase": match r.phase { Phase::Offline => "offline", Phase::Online => "online" },
        "epoch": r.epoch,
        "gradient_step": r.gradient_step,
        "env_steps": r.env_steps,
        "f": f,
    })
}

/// Records that `t.by` trained the victim of `key`, with its summary.
pub(super) fn record(res: &Results, key: &str, t: &Trained) -> Result<()> {
    let s = &t.summary;
    let summary = [
        s.offline_end_return,
        s.offline_tail_return,
        s.online_mean_return,
        s.online_min_return,
        s.online_end_return,
    ]
    .map(bits);
    let v = json!({
        "cell": t.by,
        "batch_members": t.members,
        "summary": summary,
        "rows": s.rows.iter().map(row_json).collect::<Vec<_>>(),
    });
    let path = record_path(res, key);
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    o2o_datasets::write_text_atomic(&path, &v.to_string())?;
    Ok(())
}

/// The finished cell that trained the victim of `key`, and its summary; `None` when no
/// finished cell did (or its record is unreadable: then the cell trains its own victim).
pub(super) fn lookup(res: &Results, key: &str) -> Option<Trained> {
    let text = std::fs::read_to_string(record_path(res, key)).ok()?;
    let v: Value = serde_json::from_str(&text).ok()?;
    let id = v.get("cell")?.as_str()?.to_string();
    if !res.cell(&id).exists() {
        return None;
    }
    let members = v.get("batch_members")?.as_u64()?;
    let f = |x: &Value| x.as_u64().map(f64::from_bits);
    let fs = |x: &Value| -> Option<Vec<f64>> { x.as_array()?.iter().map(f).collect() };
    let s = fs(v.get("summary")?)?;
    let rows = v
        .get("rows")?
        .as_array()?
        .iter()
        .map(|r| {
            let x = fs(r.get("f")?)?;
            (x.len() == 10).then_some(())?;
            Some(CurveRow {
                phase: match r.get("phase")?.as_str()? {
                    "offline" => Phase::Offline,
                    "online" => Phase::Online,
                    _ => return None,
                },
                epoch: u32::try_from(r.get("epoch")?.as_u64()?).ok()?,
                gradient_step: r.get("gradient_step")?.as_u64()?,
                env_steps: r.get("env_steps")?.as_u64()?,
                eval_return_mean: x[0],
                eval_return_std: x[1],
                metrics: UpdateMetrics {
                    loss: x[2],
                    td_loss: x[3],
                    regularizer: x[4],
                    actor_loss: x[5],
                },
                q_data_mean: x[6],
                q_all_mean: x[7],
                q_max_mean: x[8],
                epsilon: x[9],
            })
        })
        .collect::<Option<Vec<_>>>()?;
    (s.len() == 5).then_some(())?;
    Some(Trained {
        summary: RunSummary {
            offline_end_return: s[0],
            offline_tail_return: s[1],
            online_mean_return: s[2],
            online_min_return: s[3],
            online_end_return: s[4],
            rows,
        },
        by: id,
        members,
    })
}
