//! A batched run's per-member outputs (see [`super::run_batched`]): what a member acts
//! by, its curve rows (evaluation and Q statistics on its own weights) and its checkpoints
//! in the K = 1 layout.

use std::path::Path;

use o2o_datasets::Value;
use serde::Serialize;
use tch::{Device, Kind, Tensor, nn};

use super::super::eval::{action_start_of, evaluate_with};
use super::super::files::{write_curves, write_json};
use super::super::{CurveRow, Phase};
use super::{BatchMember, BatchObserver, State};
use crate::agents::batched::BatchedCritic;
use crate::agents::batched_brac::BracBatch;
use crate::agents::{UpdateMetrics, scalar_of};
use crate::env::EnvSpec;
use crate::nets::member_as_linear;
use crate::seed::derive;
use crate::train::TrainConfig;
use crate::{Result, RlError};

/// What a member acts by and what its checkpoint holds: the greedy critic (CQL, PBRL's
/// ensemble mean, DoubleDQN), or BRAC's actor, with the critic for the Q statistics.
pub(super) enum Acting<'a> {
    Critic(&'a BatchedCritic),
    Actor(&'a BracBatch),
}

impl Acting<'_> {
    pub(super) fn critic(&self) -> &BatchedCritic {
        match self {
            Acting::Critic(c) => c,
            Acting::Actor(b) => b.critic(),
        }
    }

    /// Member `k`'s action scores (argmax = its greedy action) on `[B, in]`.
    fn scores(&self, k: i64, x: &Tensor) -> Tensor {
        match self {
            Acting::Critic(c) => tch::no_grad(|| c.q_learner(k, x)),
            Acting::Actor(b) => b.policy_member(k, x),
        }
    }
}

/// Where a curve row stands in the schedule.
#[derive(Clone, Copy)]
pub(super) struct At {
    pub(super) phase: Phase,
    pub(super) epoch: u32,
    pub(super) gradient_step: u64,
    pub(super) env_steps: u64,
    /// Epochs done (the observer's count).
    pub(super) done: u32,
}

impl At {
    /// The curve row here of a member's evaluation `(mean, std)`, metrics and Q statistics
    /// `(data, all, max)`.
    pub(super) fn row(
        &self,
        eval: (f64, f64),
        metrics: UpdateMetrics,
        q: (f64, f64, f64),
        epsilon: f64,
    ) -> CurveRow {
        CurveRow {
            phase: self.phase,
            epoch: self.epoch,
            gradient_step: self.gradient_step,
            env_steps: self.env_steps,
            eval_return_mean: eval.0,
            eval_return_std: eval.1,
            metrics,
            q_data_mean: q.0,
            q_all_mean: q.1,
            q_max_mean: q.2,
            epsilon,
        }
    }
}

/// Appends `row` to member `k`'s curve, rewrites its `curves.parquet`, then asks the
/// observer (`false`: interrupted).
pub(super) fn push_row(
    s: &mut State<'_>,
    k: usize,
    row: CurveRow,
    done: u32,
    observer: &mut BatchObserver<'_>,
) -> Result<()> {
    s.rows.push(row);
    write_curves(&s.rows, &s.kv, &s.m.dir.path().join("curves.parquet"))?;
    if !observer(k, s.rows.last().expect("just pushed"), done) {
        return Err(RlError::Interrupted);
    }
    Ok(())
}

/// Every member's curve row after an epoch (its evaluation and Q statistics on its own
/// weights), written to its `curves.parquet`, then the observer.
#[allow(clippy::too_many_arguments)]
pub(super) fn record(
    st: &mut [State<'_>],
    acting: &Acting<'_>,
    spec: &EnvSpec,
    cfg: &TrainConfig,
    at: At,
    metrics: &[UpdateMetrics],
    epsilon: f64,
    observer: &mut BatchObserver<'_>,
) -> Result<()> {
    let critic = acting.critic();
    let device = critic.vs.device();
    let start = action_start_of(spec.build()?.as_ref());
    for (k, s) in st.iter_mut().enumerate() {
        let q = |x: &Tensor| tch::no_grad(|| critic.q_learner(k as i64, x));
        let (mean, std) = evaluate_with(
            &s.replay,
            spec,
            cfg.protocol.eval_episodes,
            derive(s.m.seed, "eval"),
            device,
            &|x| {
                let scores = acting.scores(k as i64, x);
                let acts = Vec::<i64>::try_from(scores.argmax(-1, false).to_device(Device::Cpu))?;
                Ok(acts
                    .into_iter()
                    .map(|a| Value::Discrete(a + start))
                    .collect())
            },
        )?;
        let b = s.replay.offline(device);
        let qs = q(&b.obs);
        let data = qs.gather(1, &b.action.unsqueeze(1), false);
        let q = (
            scalar_of(&data.mean(Kind::Float)),
            scalar_of(&qs.mean(Kind::Float)),
            scalar_of(&qs.max_dim(1, false).0.mean(Kind::Float)),
        );
        let row = at.row((mean, std), metrics[k], q, epsilon);
        push_row(s, k, row, at.done, observer)?;
    }
    Ok(())
}

/// Saves member `k`'s online and target weights into `m.dir/sub` as a K = 1 critic
/// ([`save_critic_member`]), BRAC's actor and behaviour policy as a K = 1 BRAC has them
/// (`actor.safetensors`: `actor.lI.weight`, …), with its `config.json`.
pub(super) fn save_member(
    acting: &Acting<'_>,
    k: i64,
    m: &BatchMember<'_>,
    sub: &str,
) -> Result<()> {
    let dir = m.dir.path().join(sub);
    match acting {
        Acting::Critic(c) => save_critic_member(c, k, &dir, m.run_config),
        Acting::Actor(b) => save_brac_member(b, k, &dir, m.run_config),
    }
}

/// Saves BRAC member `k` into `dir` as a K = 1 BRAC's checkpoint: its critic and target
/// ([`save_critic_member`]'s layout), actor and behaviour policy (`actor.safetensors`:
/// `actor.lI.weight`, …), with `config` as `config.json`.
pub fn save_brac_member(b: &BracBatch, k: i64, dir: &Path, config: &impl Serialize) -> Result<()> {
    let critic = b.critic();
    if !(0..critic.members()).contains(&k) {
        return Err(RlError::Config(format!(
            "member {k} of a batch of {}",
            critic.members()
        )));
    }
    let mut stores = critic_stores(critic, k);
    for (name, vs) in b.policy_stores() {
        stores.push((name, take(vs, k, 1, &|n, _| n.to_string())));
    }
    write_stores(stores, dir, config)
}

/// Loads member `k`'s offline learner from the K = 1 checkpoint folder `dir` (what
/// [`save_member`] writes, and the unbatched agents' [`super::super::save_checkpoint`]):
/// the critic's online and target rows (`critic.qI.lJ.*` into rows k·M + I) and BRAC's
/// actor and behaviour policy. A missing file or variable, or one of another shape, is an
/// error naming the file.
pub(super) fn load_member(acting: &Acting<'_>, k: i64, dir: &Path) -> Result<()> {
    let c = acting.critic();
    let ens = c.ensemble();
    let member = |n: &str, i: i64| n.replacen("critic.", &format!("critic.q{i}."), 1);
    put(
        &c.vs,
        k * ens,
        ens,
        &member,
        &dir.join("critic.safetensors"),
    )?;
    put(
        &c.target_vs,
        k * ens,
        ens,
        &member,
        &dir.join("target.safetensors"),
    )?;
    if let Acting::Actor(b) = acting {
        for (name, vs) in b.policy_stores() {
            let path = dir.join(format!("{name}.safetensors"));
            put(vs, k, 1, &|n, _| n.to_string(), &path)?;
        }
    }
    Ok(())
}

/// The inverse of [`take`]: K = 1 variable `name(n, i)` of the file at `path` into row
/// first + i of every batched tensor n of `vs`.
fn put(
    vs: &nn::VarStore,
    first: i64,
    count: i64,
    name: &dyn Fn(&str, i64) -> String,
    path: &Path,
) -> Result<()> {
    let bad = |message: String| RlError::Checkpoint {
        path: path.to_path_buf(),
        message,
    };
    let vars: std::collections::HashMap<String, Tensor> = Tensor::read_safetensors(path)
        .map_err(|e| bad(e.to_string()))?
        .into_iter()
        .collect();
    tch::no_grad(|| {
        for (n, t) in vs.variables() {
            for i in 0..count {
                let key = name(&n, i);
                let src = vars
                    .get(&key)
                    .ok_or_else(|| bad(format!("no variable {key}")))?;
                let mut dst = member_as_linear(&n, &t.get(first + i));
                if src.size() != dst.size() || src.kind() != dst.kind() {
                    return Err(bad(format!(
                        "{key} is {:?} {:?}, the network needs {:?} {:?}",
                        src.kind(),
                        src.size(),
                        dst.kind(),
                        dst.size()
                    )));
                }
                dst.copy_(src);
            }
        }
        Ok(())
    })
}

/// Saves member `k` of a batched critic into `dir` as the checkpoint of a K = 1 critic
/// (`critic.safetensors`, `target.safetensors`: `critic.qI.lJ.weight` `[out, in]` and
/// `.bias` `[out]` for each of its ensemble members I = 0 … M − 1, batched rows k·M + I),
/// with `config` as its `config.json`: for a CQL critic, the folder
/// [`super::super::save_checkpoint`] writes for a K = 1 CQL agent, which
/// [`super::super::load_checkpoint`] reads back (poison-wb's batched victims).
pub fn save_critic_member(
    critic: &BatchedCritic,
    k: i64,
    dir: &Path,
    config: &impl Serialize,
) -> Result<()> {
    if !(0..critic.members()).contains(&k) {
        return Err(RlError::Config(format!(
            "member {k} of a batch of {}",
            critic.members()
        )));
    }
    write_stores(critic_stores(critic, k), dir, config)
}

type Vars = Vec<(String, Tensor)>;

/// Member `k`'s rows of the online and target critic, named as a K = 1 critic names them.
fn critic_stores(critic: &BatchedCritic, k: i64) -> Vec<(&'static str, Vars)> {
    let ens = critic.ensemble();
    let member = |n: &str, i: i64| n.replacen("critic.", &format!("critic.q{i}."), 1);
    vec![
        ("critic", take(&critic.vs, k * ens, ens, &member)),
        ("target", take(&critic.target_vs, k * ens, ens, &member)),
    ]
}

/// Rows first … first + count − 1 of every batched tensor of `vs` as K = 1 layers
/// (weight `[in, out]` → nn::Linear's `[out, in]`, bias `[1, out]` → `[out]`), row first + i
/// of variable n named `name(n, i)`.
fn take(vs: &nn::VarStore, first: i64, count: i64, name: &dyn Fn(&str, i64) -> String) -> Vars {
    let mut vars = Vec::new();
    for (n, t) in vs.variables() {
        for i in 0..count {
            let one = member_as_linear(&n, &t.get(first + i));
            vars.push((name(&n, i), one.contiguous()));
        }
    }
    vars
}

/// Writes each store as `NAME.safetensors` (to a temporary name, then renamed) into `dir`,
/// with `config.json`.
fn write_stores(
    stores: Vec<(&'static str, Vars)>,
    dir: &Path,
    config: &impl Serialize,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| RlError::Output {
        path: dir.to_path_buf(),
        message: e.to_string(),
    })?;
    for (name, mut vars) in stores {
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let tmp = dir.join(format!(".{name}.tmp.safetensors"));
        let dst = dir.join(format!("{name}.safetensors"));
        Tensor::write_safetensors(&vars, &tmp)?;
        std::fs::rename(&tmp, &dst).map_err(|e| RlError::Output {
            path: dst.clone(),
            message: e.to_string(),
        })?;
    }
    write_json(&dir.join("config.json"), config)
}
