//! The `medium` behaviour policy: SAC-v2 trained online from scratch until its
//! *stochastic* policy reaches a target return, then recorded as it is (D4RL's "medium"
//! datasets: a policy stopped partway to expert, sampled, not played at its mode).
//!
//! Training (Haarnoja et al., 2018, as in CleanRL's `sac_continuous_action.py`): uniformly
//! random actions and no gradient steps for the first `warmup_steps` environment steps,
//! then actions a ∼ π_θ(·|s) and `gradient_steps_per_env_step` SAC updates after every
//! environment step, on a buffer of every transition so far (time limits are not
//! terminals). Every `eval_every` steps the stochastic policy plays `eval_episodes`
//! episodes (fixed seeds, common random numbers across evaluations); training stops at the
//! first evaluation whose mean return reaches the target, or after `max_env_steps`, in
//! which case the policy is recorded anyway and [`MediumReport::reached`] says so.
//!
//! Randomness: `tch::manual_seed(derive(seed, "medium/torch"))` once (initialisation and
//! the sampling inside SAC's updates); owned ChaCha streams named `medium/explore`,
//! `medium/batches`, `medium/env` and `medium/eval` for everything else. On the CPU with a
//! fixed thread count a collection is reproducible bit for bit.

use std::cell::RefCell;

use o2o_datasets::import::family::recognise;
use o2o_datasets::{Columns, Dataset, Metadata, Value};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::agents::continuous::{Actor, ContinuousAgent, ContinuousShape, Sac, SacConfig};
use crate::env::{EnvSpec, ToyBanditConfig};
use crate::nets::{Encoder, Hidden};
use crate::policy::Policy;
use crate::replay::{ActionScale, Replay};
use crate::seed::derive;
use crate::{Result, RlError};

/// Settings of the `medium` policy: SAC-v2 with d3rlpy's defaults, CleanRL's warm-up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MediumConfig {
    /// Mean stochastic evaluation return at which training stops; `None` = the
    /// environment's [`default_target`] (a D4RL-normalised score of 33⅓).
    pub target_return: Option<f64>,
    /// Environment steps of training at most, warm-up included: 1 000 000 (the budget of
    /// the SAC paper's Hopper runs, Haarnoja et al., 2018, "Soft Actor-Critic Algorithms
    /// and Applications", Figure 1).
    pub max_env_steps: u64,
    /// Uniformly random actions, without gradient steps, for the first 5000 environment
    /// steps (CleanRL's `learning_starts = 5e3`; SpinningUp uses 10 000).
    pub warmup_steps: u64,
    /// Environment steps between evaluations: 5000.
    pub eval_every: u64,
    /// Episodes per evaluation: 10 (d3rlpy's `evaluate_qlearning_with_environment`
    /// default `n_trials`).
    pub eval_episodes: u32,
    /// Actor and critic hidden layers: 256-256 (d3rlpy's default encoder; the SAC paper's).
    pub hidden: Hidden,
    /// SAC-v2 settings (d3rlpy `SACConfig` defaults). `initial_temperature = None` means
    /// d3rlpy's fresh α_T = 1.0 here: there is no offline agent to carry one over from.
    pub sac: SacConfig,
    /// libtorch threads: 1 (results are bit-identical per thread count).
    pub threads: i32,
}

impl Default for MediumConfig {
    fn default() -> Self {
        MediumConfig {
            target_return: None,
            max_env_steps: 1_000_000,
            warmup_steps: 5000,
            eval_every: 5000,
            eval_episodes: 10,
            hidden: Hidden::default(),
            sac: SacConfig::default(),
            threads: 1,
        }
    }
}

impl MediumConfig {
    /// Range checks that need no environment.
    pub fn check(&self) -> Result<()> {
        if let Some(t) = self.target_return {
            if !t.is_finite() {
                return Err(RlError::Config(format!(
                    "target_return {t} must be a finite number"
                )));
            }
        }
        if self.max_env_steps <= self.warmup_steps {
            return Err(RlError::Config(format!(
                "max_env_steps {} must exceed the {} warm-up steps of random actions",
                self.max_env_steps, self.warmup_steps
            )));
        }
        if self.eval_every == 0 || self.eval_episodes == 0 {
            return Err(RlError::Config(
                "medium: eval_every and eval_episodes must be at least 1".into(),
            ));
        }
        if !(1..=256).contains(&self.threads) {
            return Err(RlError::Config(format!(
                "threads {} must be in 1..=256",
                self.threads
            )));
        }
        self.hidden.check()?;
        self.sac.check()
    }
}

/// The returns of a random and of an expert policy in `spec`, where known: D4RL's
/// `REF_MIN_SCORE` / `REF_MAX_SCORE` for the MuJoCo tasks (`o2o_datasets`'s
/// [`recognise`]), and for the continuous toy bandit the mean reward of uniform actions
/// (≈ 0.495) and its peak reward 1.
pub fn reference_returns(spec: &EnvSpec) -> Option<(f64, f64)> {
    match spec {
        EnvSpec::ToyBandit { discrete: false } => {
            Some((ToyBanditConfig::default().uniform_mean(), 1.0))
        }
        EnvSpec::Locomotion(task) => {
            recognise(task.id()).map(|f| (f.ref_min_score, f.ref_max_score))
        }
        _ => None,
    }
}

/// The default target of `spec`: a third of the way from the random to the expert
/// reference return, i.e. a D4RL-normalised score of 33⅓ (D4RL's medium policies reach
/// about a third of expert). Hopper-v5 ≈ 1064.6, HalfCheetah-v5 ≈ 3858.2, Walker2d-v5 ≈
/// 1531.9 (within 5 % of a third of the expert score, as the random returns are near 0);
/// ToyBandit-v0 ≈ 0.663, where uniform play already earns half the peak.
pub fn default_target(spec: &EnvSpec) -> Option<f64> {
    reference_returns(spec).map(|(lo, hi)| lo + (hi - lo) / 3.0)
}

/// One evaluation of the stochastic policy during training.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Evaluation {
    /// Environment steps of training when it ran.
    pub env_steps: u64,
    /// Mean episode return.
    pub return_mean: f64,
    /// Standard deviation of the episode returns.
    pub return_std: f64,
}

/// Where training stands, reported every 100 environment steps and after each evaluation;
/// the observer returns `false` to stop (Ctrl-C).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MediumProgress {
    /// Environment steps so far.
    pub env_steps: u64,
    /// The budget.
    pub max_env_steps: u64,
    /// The target return.
    pub target_return: f64,
    /// The evaluation that just ran, if one did.
    pub evaluation: Option<Evaluation>,
}

/// What training did, for the dataset's provenance.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MediumReport {
    /// The target return in effect.
    pub target_return: f64,
    /// Whether an evaluation reached it (else training stopped at `max_env_steps`).
    pub reached: bool,
    /// Environment steps of training, warm-up included.
    pub env_steps: u64,
    /// SAC gradient steps.
    pub gradient_steps: u64,
    /// The last evaluation (the one that reached the target, or the one at the budget).
    pub last_evaluation: Evaluation,
    /// Every evaluation, in order.
    pub evaluations: Vec<Evaluation>,
    /// SAC's temperature α_T at the end.
    pub temperature: f64,
}

/// The trained SAC actor as a behaviour policy: a ∼ π_θ(·|s), the tanh-squashed Gaussian
/// sampled with the collector's RNG.
pub struct MediumPolicy {
    sac: Sac,
    encoder: Encoder,
    scale: ActionScale,
    device: Device,
}

impl Policy for MediumPolicy {
    fn act(&mut self, obs: &Value, rng: &mut ChaCha8Rng) -> Result<Value> {
        let x = encode(&self.encoder, &[obs])?.to_device(self.device);
        let a = sample(&self.sac.actor_critic().actor, &x, rng)?;
        Ok(Value::Box(self.scale.to_env(&a[0])))
    }
}

/// The observations `vs` as a network input `[B, o]`.
fn encode(encoder: &Encoder, vs: &[&Value]) -> Result<Tensor> {
    let mut flat = Vec::new();
    for v in vs {
        match v {
            Value::Box(x) if x.len() as i64 == encoder.width() => flat.extend_from_slice(x),
            other => {
                return Err(RlError::Config(format!(
                    "observation {other:?} does not fit the medium policy's input of width {}",
                    encoder.width()
                )));
            }
        }
    }
    Ok(encoder.encode(&Tensor::from_slice(&flat).view([vs.len() as i64, encoder.width()])))
}

/// One standard normal draw (Box–Muller on two uniforms from `rng`).
fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1 = 1.0 - rng.random::<f64>();
    let u2 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// a = tanh(μ(s) + σ(s)·ε), ε ∼ N(0, I) from `rng`, for every row of `x`: actions in the
/// agent's [−1, 1] scale. The same draw as [`Actor::sample_one`], with the noise taken
/// from an owned stream so that exploration and recording never move libtorch's RNG.
fn sample(actor: &Actor, x: &Tensor, rng: &mut ChaCha8Rng) -> Result<Vec<Vec<f32>>> {
    let (mu, log_std) = tch::no_grad(|| actor.gaussian(x));
    let d = mu.size()[1] as usize;
    let to_vec = |t: &Tensor| -> Result<Vec<f64>> {
        Vec::<f64>::try_from(t.to_kind(Kind::Double).to_device(Device::Cpu).reshape([-1]))
            .map_err(RlError::from)
    };
    let (mu, log_std) = (to_vec(&mu)?, to_vec(&log_std)?);
    Ok(mu
        .chunks(d)
        .zip(log_std.chunks(d))
        .map(|(m, l)| {
            m.iter()
                .zip(l)
                .map(|(m, l)| (m + l.exp() * normal(rng)).tanh() as f32)
                .collect()
        })
        .collect())
}

/// Trains SAC in `spec` as `cfg` says, with run seed `seed`; returns the policy and what
/// training did. Errors before any work for environments without Box actions and for a
/// target the environment can never pay (the toy bandit's rewards are at most 1).
pub fn train(
    spec: &EnvSpec,
    cfg: &MediumConfig,
    seed: u64,
    observer: &mut dyn FnMut(&MediumProgress) -> bool,
) -> Result<(MediumPolicy, MediumReport)> {
    cfg.check()?;
    let id = spec.canonical_id();
    let mut env = spec.build()?;
    let (obs_space, act_space) = (env.observation_space().clone(), env.action_space().clone());
    if !spec.is_continuous() || act_space.is_discrete() || obs_space.is_discrete() {
        return Err(RlError::Config(format!(
            "policy `medium` trains SAC, which needs Box observations and actions; {id} has \
             {obs_space} → {act_space} (use optimal, epsilon or random)"
        )));
    }
    let target = match (cfg.target_return, default_target(spec)) {
        (Some(t), _) | (None, Some(t)) => t,
        (None, None) => {
            return Err(RlError::Config(format!(
                "{id} has no default target return for policy `medium`; set target_return"
            )));
        }
    };
    if matches!(spec, EnvSpec::ToyBandit { .. }) && target > 1.0 {
        return Err(RlError::Config(format!(
            "target_return {target} can never be reached: {id} pays at most 1 per episode"
        )));
    }
    tch::set_num_threads(cfg.threads);
    tch::manual_seed(derive(seed, "medium/torch") as i64);
    let device = crate::device::default_device();
    let scale = ActionScale::for_space(&act_space)?;
    let empty = Dataset::from_columns(
        Columns::with_capacity(&obs_space, &act_space, 0),
        Metadata {
            env: id.clone(),
            observation_space: obs_space.clone(),
            action_space: act_space.clone(),
            provenance: None,
            extra: Default::default(),
        },
    )?;
    let mut replay = Replay::from_dataset(&empty)?;
    let encoder = replay.encoder().clone();
    let shape = ContinuousShape {
        obs: encoder.width(),
        act: scale.dim() as i64,
        critic_hidden: cfg.hidden.clone(),
        actor_hidden: cfg.hidden.clone(),
        critics: 2,
    };
    let mut sac = Sac::new(&cfg.sac, &shape, device)?;
    let mut explore = ChaCha8Rng::seed_from_u64(derive(seed, "medium/explore"));
    let mut batches = ChaCha8Rng::seed_from_u64(derive(seed, "medium/batches"));
    let eval_seed = derive(seed, "medium/eval");
    let mut obs = env.reset(Some(derive(seed, "medium/env")));
    let (mut gradient_steps, mut env_steps) = (0u64, 0u64);
    let mut evaluations: Vec<Evaluation> = Vec::new();
    let mut reached = false;
    while env_steps < cfg.max_env_steps && !reached {
        let a: Vec<f32> = if env_steps < cfg.warmup_steps {
            (0..scale.dim())
                .map(|_| explore.random_range(-1.0f32..=1.0))
                .collect()
        } else {
            let x = encode(&encoder, &[&obs])?.to_device(device);
            sample(&sac.actor_critic().actor, &x, &mut explore)?.remove(0)
        };
        let step = env.step(&Value::Box(scale.to_env(&a)))?;
        replay.push_box(
            &obs,
            &a,
            step.reward as f32,
            &step.observation,
            step.terminated,
        )?;
        env_steps += 1;
        obs = if step.terminated || step.truncated {
            env.reset(None)
        } else {
            step.observation
        };
        if env_steps <= cfg.warmup_steps {
            if env_steps % 100 == 0 {
                report(observer, env_steps, cfg, target, None)?;
            }
            continue;
        }
        for _ in 0..cfg.sac.gradient_steps_per_env_step {
            sac.update(&replay.sample(cfg.sac.batch_size, &mut batches, device))?;
            gradient_steps += 1;
        }
        let mut evaluation = None;
        if env_steps % cfg.eval_every == 0 || env_steps == cfg.max_env_steps {
            let e = evaluate(
                &sac, &replay, spec, cfg, eval_seed, env_steps, &scale, device,
            )?;
            reached = e.return_mean >= target;
            evaluations.push(e);
            evaluation = Some(e);
        }
        if evaluation.is_some() || env_steps % 100 == 0 {
            report(observer, env_steps, cfg, target, evaluation)?;
        }
    }
    // `check` keeps max_env_steps > warmup_steps, so the budget's last step evaluated.
    let last_evaluation = *evaluations.last().ok_or_else(|| {
        RlError::Config("medium: the SAC budget ended before its first evaluation".into())
    })?;
    let temperature = sac.actor_critic().temperature();
    Ok((
        MediumPolicy {
            sac,
            encoder,
            scale,
            device,
        },
        MediumReport {
            target_return: target,
            reached,
            env_steps,
            gradient_steps,
            last_evaluation,
            evaluations,
            temperature,
        },
    ))
}

fn report(
    observer: &mut dyn FnMut(&MediumProgress) -> bool,
    env_steps: u64,
    cfg: &MediumConfig,
    target_return: f64,
    evaluation: Option<Evaluation>,
) -> Result<()> {
    let p = MediumProgress {
        env_steps,
        max_env_steps: cfg.max_env_steps,
        target_return,
        evaluation,
    };
    if observer(&p) {
        Ok(())
    } else {
        Err(RlError::Interrupted)
    }
}

/// The stochastic policy's return over `cfg.eval_episodes` episodes with fixed seeds
/// (episodes side by side; the action noise restarts from the same stream every time).
#[allow(clippy::too_many_arguments)]
fn evaluate(
    sac: &Sac,
    replay: &Replay,
    spec: &EnvSpec,
    cfg: &MediumConfig,
    eval_seed: u64,
    env_steps: u64,
    scale: &ActionScale,
    device: Device,
) -> Result<Evaluation> {
    let rng = RefCell::new(ChaCha8Rng::seed_from_u64(derive(eval_seed, "actions")));
    let actor = &sac.actor_critic().actor;
    let (mean, std) =
        crate::o2o::evaluate_with(replay, spec, cfg.eval_episodes, eval_seed, device, &|x| {
            Ok(sample(actor, x, &mut rng.borrow_mut())?
                .iter()
                .map(|a| Value::Box(scale.to_env(a)))
                .collect())
        })?;
    Ok(Evaluation {
        env_steps,
        return_mean: mean,
        return_std: std,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::collect::{CollectConfig, collect};
    use crate::policy::PolicySpec;

    /// A bandit-sized SAC: 64-64 networks, batch 64, 500 warm-up steps, an evaluation of
    /// 100 one-step episodes every 250 steps; d3rlpy's rates and fresh temperature 1.0.
    fn bandit_cfg(max_env_steps: u64) -> MediumConfig {
        MediumConfig {
            max_env_steps,
            warmup_steps: 500,
            eval_every: 250,
            eval_episodes: 100,
            hidden: Hidden(vec![64, 64]),
            sac: SacConfig {
                batch_size: 64,
                ..SacConfig::default()
            },
            ..MediumConfig::default()
        }
    }

    fn bandit_collect(cfg: MediumConfig, seed: u64) -> crate::collect::Collected {
        let mut env = spec("ToyBandit-v0").build().unwrap();
        let cc = CollectConfig {
            episodes: 1000,
            successful_only: false,
            max_attempts: None,
            seed,
            policy: PolicySpec::Medium(cfg),
        };
        collect(env.as_mut(), &cc, Default::default(), &mut |_| true).unwrap()
    }

    /// On 3 of 3 seeds SAC reaches the bandit's default target (≈ 0.663) within 6000
    /// steps, and the 1000 recorded one-step episodes earn well above uniform play's
    /// ≈ 0.495 and below the peak 1: medium data. The provenance carries the target, the
    /// training report and the recorded return.
    #[test]
    fn bandit_medium_data_beat_random_and_record_the_training() {
        let _tch = crate::tch_lock();
        let random = ToyBanditConfig::default().uniform_mean();
        for seed in 0..3u64 {
            let out = bandit_collect(bandit_cfg(6000), seed);
            let r = out.medium.as_ref().unwrap();
            assert!(r.reached, "seed {seed}: {r:?}");
            assert!(r.last_evaluation.return_mean >= r.target_return);
            assert_eq!(r.gradient_steps, r.env_steps - 500);
            let ds = &out.dataset;
            assert_eq!(ds.len(), 1000);
            let mean = ds.reward().iter().map(|&x| x as f64).sum::<f64>() / 1000.0;
            assert!(
                mean > random + 0.08 && mean < 0.97,
                "seed {seed}: recorded mean reward {mean:.3}, random {random:.3}"
            );
            let actions: Vec<f32> = (0..ds.len())
                .map(|i| match ds.action().get(i).unwrap() {
                    o2o_datasets::ValueRef::Box(a) => a[0],
                    o2o_datasets::ValueRef::Discrete(_) => unreachable!(),
                })
                .collect();
            let distinct = actions
                .iter()
                .map(|a| a.to_bits())
                .collect::<std::collections::BTreeSet<_>>();
            assert!(
                distinct.len() > 900,
                "seed {seed}: a stochastic policy's actions"
            );
            let c = &ds.meta().provenance.as_ref().unwrap().config;
            assert_eq!(c["collect"]["policy"]["name"], "medium");
            let t = c["collect"]["policy"]["target_return"].as_f64().unwrap();
            assert_eq!(t, default_target(&spec("ToyBandit-v0")).unwrap());
            assert_eq!(c["medium"]["training"]["target_return"].as_f64(), Some(t));
            assert_eq!(c["medium"]["training"]["reached"], true);
            let recorded = c["medium"]["recorded_return_mean"].as_f64().unwrap();
            assert!((recorded - mean).abs() < 1e-6);
        }
    }

    /// A target out of reach stops at the budget with `reached = false`, evaluates at
    /// the budget's last step, and records anyway. (Bit-for-bit reproducibility is checked
    /// through the CLI, one process per run: libtorch's RNG is process-global and the
    /// tests of this binary run in parallel.)
    #[test]
    fn unreached_targets_stop_at_the_budget_and_still_record() {
        let _tch = crate::tch_lock();
        let cfg = MediumConfig {
            target_return: Some(0.999),
            ..bandit_cfg(1000)
        };
        let out = bandit_collect(cfg, 7);
        let r = out.medium.unwrap();
        assert!(!r.reached);
        assert_eq!((r.env_steps, r.gradient_steps), (1000, 500));
        assert_eq!(
            r.evaluations
                .iter()
                .map(|e| e.env_steps)
                .collect::<Vec<_>>(),
            [750, 1000]
        );
        assert_eq!(r.last_evaluation, r.evaluations[1]);
        assert_eq!(out.dataset.len(), 1000);
    }

    fn spec(id: &str) -> EnvSpec {
        EnvSpec::parse(id).unwrap()
    }

    #[test]
    fn default_targets_are_a_third_of_the_way_from_random_to_expert() {
        let _tch = crate::tch_lock();
        let hopper = default_target(&spec("Hopper-v5")).unwrap();
        assert!((hopper - (-20.272305 + (3234.3 + 20.272305) / 3.0)).abs() < 1e-9);
        for (id, expert) in [
            ("Hopper-v5", 3234.3),
            ("HalfCheetah-v5", 12135.0),
            ("Walker2d-v5", 4592.3),
        ] {
            let t = default_target(&spec(id)).unwrap();
            assert!((t / (expert / 3.0) - 1.0).abs() < 0.05, "{id}: {t}");
        }
        let bandit = default_target(&spec("ToyBandit-v0")).unwrap();
        assert!((0.66..0.67).contains(&bandit), "{bandit}");
        assert_eq!(default_target(&spec("FrozenLake-v1")), None);
    }

    #[test]
    fn unknown_fields_and_bad_ranges_are_errors() {
        let _tch = crate::tch_lock();
        let ok: MediumConfig = serde_json::from_str(r#"{"target_return": 0.7}"#).unwrap();
        assert_eq!(ok.target_return, Some(0.7));
        assert_eq!(ok.max_env_steps, 1_000_000);
        assert!(serde_json::from_str::<MediumConfig>(r#"{"target": 0.7}"#).is_err());
        // As a policy of a collect config (bench TOML): tagged by name, fields flattened.
        let p: PolicySpec =
            serde_json::from_str(r#"{"name": "medium", "max_env_steps": 9000}"#).unwrap();
        assert_eq!(
            p,
            PolicySpec::Medium(MediumConfig {
                max_env_steps: 9000,
                ..Default::default()
            })
        );
        let back = serde_json::to_value(&p).unwrap();
        assert_eq!(
            (back["name"].as_str(), back["max_env_steps"].as_u64()),
            (Some("medium"), Some(9000))
        );
        assert!(serde_json::from_str::<PolicySpec>(r#"{"name": "medium", "target": 1}"#).is_err());
        for bad in [
            MediumConfig {
                target_return: Some(f64::NAN),
                ..Default::default()
            },
            MediumConfig {
                max_env_steps: 5000,
                ..Default::default()
            },
            MediumConfig {
                eval_every: 0,
                ..Default::default()
            },
        ] {
            assert!(bad.check().is_err(), "{bad:?}");
        }
    }

    #[test]
    fn discrete_envs_and_unreachable_bandit_targets_fail_before_training() {
        let _tch = crate::tch_lock();
        let mut never = |_: &MediumProgress| -> bool { panic!("no training expected") };
        let cfg = MediumConfig::default();
        let e = train(&spec("FrozenLake-v1"), &cfg, 0, &mut never)
            .err()
            .unwrap();
        assert!(e.to_string().contains("Box"), "{e}");
        let high = MediumConfig {
            target_return: Some(1.5),
            ..cfg
        };
        let e = train(&spec("ToyBandit-v0"), &high, 0, &mut never)
            .err()
            .unwrap();
        assert!(e.to_string().contains("never be reached"), "{e}");
    }
}
