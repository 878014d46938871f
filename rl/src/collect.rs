//! Offline data collection: run a behaviour policy in an environment, record transitions.
//!
//! The paper's FrozenLake dataset is 5 trajectories, 195 transitions, average return 1,
//! from a near-optimal policy (appendix, "Offline Dataset Collection"): `--policy optimal
//! --episodes 5 --successful-only` reproduces that recipe.

use o2o_datasets::{Columns, Dataset, Metadata, Provenance, SimState, Value};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::env::{Env, EnvSpec};
use crate::medium::{MediumProgress, MediumReport};
use crate::policy::{Policy, PolicySpec};
use crate::seed::derive;
use crate::{Result, RlError};

/// What to collect.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CollectConfig {
    /// Episodes to keep (at least 1).
    pub episodes: u32,
    /// Keep only successful episodes: those that terminate with a positive return (on
    /// FrozenLake, reaching the goal). Others are run and discarded.
    pub successful_only: bool,
    /// Episodes to run at most before giving up; `None` = 1000 × `episodes` with
    /// `successful_only`, else exactly `episodes`.
    pub max_attempts: Option<u64>,
    /// The run's seed; the environment and policy streams are derived from it by name.
    pub seed: u64,
    /// The behaviour policy.
    pub policy: PolicySpec,
}

impl CollectConfig {
    /// Checks ranges.
    pub fn check(&self) -> Result<()> {
        if self.episodes == 0 {
            return Err(RlError::Config("episodes must be at least 1".into()));
        }
        if let Some(m) = self.max_attempts {
            if m < self.episodes as u64 {
                return Err(RlError::Config(format!(
                    "max_attempts {m} is below episodes {}",
                    self.episodes
                )));
            }
        }
        self.policy.check()
    }

    fn attempts(&self) -> u64 {
        match (self.max_attempts, self.successful_only) {
            (Some(m), _) => m,
            (None, true) => 1000 * self.episodes as u64,
            (None, false) => self.episodes as u64,
        }
    }
}

/// Where a collection stands, reported after each episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Progress {
    /// Episodes kept so far.
    pub kept: u32,
    /// Episodes run so far.
    pub attempts: u64,
    /// Episodes wanted.
    pub target: u32,
}

/// A finished collection.
#[derive(Debug, Clone)]
pub struct Collected {
    /// The dataset.
    pub dataset: Dataset,
    /// Episodes run (more than kept with `successful_only`).
    pub attempts: u64,
    /// What training the `medium` policy did (`None` for the other policies).
    pub medium: Option<MediumReport>,
}

/// Runs `cfg.policy` in `env` until `cfg.episodes` episodes are kept.
///
/// Rows record Gymnasium's flags: `terminal` = terminated; `timeout` = truncated and not
/// terminated (a step that both reaches the goal and hits the time limit is a true
/// termination, never both flags). `observer` is called after every episode; returning
/// `false` stops the run with [`RlError::Interrupted`]. The `medium` policy is trained
/// first ([`crate::medium::train`], silently; see [`collect_observed`]).
pub fn collect(
    env: &mut dyn Env,
    cfg: &CollectConfig,
    provenance: Provenance,
    observer: &mut dyn FnMut(Progress) -> bool,
) -> Result<Collected> {
    collect_observed(env, cfg, provenance, observer, &mut |_| true)
}

/// [`collect`], reporting the `medium` policy's training to `training` (returning `false`
/// stops it with [`RlError::Interrupted`]). The provenance of a `medium` dataset records
/// the effective configuration (the target in effect), the training report and the mean
/// return of the recorded episodes under `medium`.
pub fn collect_observed(
    env: &mut dyn Env,
    cfg: &CollectConfig,
    mut provenance: Provenance,
    observer: &mut dyn FnMut(Progress) -> bool,
    training: &mut dyn FnMut(&MediumProgress) -> bool,
) -> Result<Collected> {
    cfg.check()?;
    let mut effective = cfg.clone();
    let (mut policy, medium): (Box<dyn Policy>, Option<MediumReport>) = match &mut effective.policy
    {
        PolicySpec::Medium(m) => {
            let spec = EnvSpec::parse(env.id())?;
            let (policy, report) = crate::medium::train(&spec, m, cfg.seed, training)?;
            m.target_return = Some(report.target_return);
            (Box::new(policy), Some(report))
        }
        other => (other.build(env)?, None),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(derive(cfg.seed, "collect/policy"));
    let obs_space = env.observation_space().clone();
    let act_space = env.action_space().clone();
    let mut cols = Columns::with_capacity(&obs_space, &act_space, 0);
    // Simulated tasks record the full state before each step (columns `qpos`, `qvel`).
    let mut state: Option<SimState> = None;
    let max_attempts = cfg.attempts();
    let (mut kept, mut attempts) = (0u32, 0u64);
    let mut env_seed = Some(derive(cfg.seed, "collect/env"));
    while kept < cfg.episodes {
        if attempts >= max_attempts {
            return Err(RlError::Collection(format!(
                "only {kept} of {} episodes were successful in {attempts} attempts; \
                 raise max_attempts or use a better policy",
                cfg.episodes
            )));
        }
        attempts += 1;
        let (episode, states) = run_episode(env, policy.as_mut(), &mut rng, env_seed.take(), kept)?;
        let success = episode.terminal.last() == Some(&true)
            && episode.reward.iter().map(|&r| r as f64).sum::<f64>() > 0.0;
        if !cfg.successful_only || success {
            if let Some(ep) = states {
                let all = state.get_or_insert_with(|| SimState::with_capacity(ep.nq(), ep.nv(), 0));
                for i in 0..ep.len() {
                    if let Some((p, v)) = ep.get(i) {
                        all.push(p, v);
                    }
                }
            }
            append(&mut cols, episode);
            kept += 1;
        }
        if !observer(Progress {
            kept,
            attempts,
            target: cfg.episodes,
        }) {
            return Err(RlError::Interrupted);
        }
    }
    provenance.seed = Some(cfg.seed);
    provenance.config = serde_json::json!({
        "collect": effective,
        "attempts": attempts,
    });
    let meta = Metadata {
        env: env.id().to_string(),
        observation_space: obs_space,
        action_space: act_space,
        provenance: Some(provenance),
        extra: Default::default(),
    };
    let mut dataset = Dataset::from_columns(cols, meta)?.with_state(state)?;
    if let Some(report) = &medium {
        let returns = dataset.episode_returns();
        let mean = returns.iter().sum::<f64>() / returns.len().max(1) as f64;
        if let Some(p) = dataset.meta_mut().provenance.as_mut() {
            p.config["medium"] = serde_json::json!({
                "training": report,
                "recorded_return_mean": mean,
            });
        }
    }
    Ok(Collected {
        dataset,
        attempts,
        medium,
    })
}

fn run_episode(
    env: &mut dyn Env,
    policy: &mut dyn Policy,
    rng: &mut ChaCha8Rng,
    seed: Option<u64>,
    id: u32,
) -> Result<(Columns, Option<SimState>)> {
    let mut c = Columns::with_capacity(env.observation_space(), env.action_space(), 64);
    let mut obs = env.reset(seed);
    let mut states: Option<SimState> = None;
    for t in 0u32.. {
        if let Some((qpos, qvel)) = env.sim_state() {
            let st =
                states.get_or_insert_with(|| SimState::with_capacity(qpos.len(), qvel.len(), 64));
            if !st.push(&qpos, &qvel) {
                return Err(RlError::Collection(
                    "the simulator state changed size".into(),
                ));
            }
        }
        let action = policy.act(&obs, rng)?;
        let step = env.step(&action)?;
        c.episode.push(id);
        c.step.push(t);
        push(&mut c.observation, &obs)?;
        push(&mut c.action, &action)?;
        c.reward.push(step.reward as f32);
        push(&mut c.next_observation, &step.observation)?;
        c.terminal.push(step.terminated);
        c.timeout.push(step.truncated && !step.terminated);
        obs = step.observation;
        if step.terminated || step.truncated {
            break;
        }
    }
    Ok((c, states))
}

fn push(col: &mut o2o_datasets::Column, v: &Value) -> Result<()> {
    if col.push(v.as_ref()) {
        Ok(())
    } else {
        Err(RlError::Collection(format!(
            "value {v:?} does not fit its declared space"
        )))
    }
}

fn append(into: &mut Columns, from: Columns) {
    into.episode.extend(from.episode);
    into.step.extend(from.step);
    for (dst, src) in [
        (&mut into.observation, &from.observation),
        (&mut into.action, &from.action),
        (&mut into.next_observation, &from.next_observation),
    ] {
        for i in 0..src.len() {
            if let Some(v) = src.get(i) {
                dst.push(v);
            }
        }
    }
    into.reward.extend(from.reward);
    into.terminal.extend(from.terminal);
    into.timeout.extend(from.timeout);
}

/// The paper's FrozenLake dataset recipe (appendix, "Offline Dataset Collection"): 5
/// successful episodes of the value-iteration policy on `FrozenLake-v1:4x4:slippery`,
/// with `seed`. The same as `dataset collect --policy optimal --episodes 5
/// --successful-only --seed SEED`, minus the command line in the provenance.
pub fn paper_frozenlake(seed: u64) -> Result<Dataset> {
    let mut env = crate::env::make("FrozenLake-v1:4x4:slippery")?;
    let cfg = CollectConfig {
        episodes: 5,
        successful_only: true,
        max_attempts: None,
        seed,
        policy: PolicySpec::Optimal {
            value_iteration: Default::default(),
        },
    };
    Ok(collect(env.as_mut(), &cfg, Provenance::default(), &mut |_| true)?.dataset)
}
