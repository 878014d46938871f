//! Behaviour policies for collecting offline datasets.

use o2o_datasets::{Space, Value};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::env::Env;
use crate::medium::MediumConfig;
use crate::tabular::{ValueIterationConfig, value_iteration};
use crate::{Result, RlError};

/// A behaviour policy: observation in, action out, randomness from the caller's RNG.
pub trait Policy: Send {
    /// The action for `obs`.
    fn act(&mut self, obs: &Value, rng: &mut ChaCha8Rng) -> Result<Value>;
}

/// Which behaviour policy collects a dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "name", rename_all = "lowercase", deny_unknown_fields)]
pub enum PolicySpec {
    /// Greedy in Q* from value iteration on the known model (tabular environments only).
    /// The paper's FrozenLake data come from "a near-optimal policy" (appendix,
    /// "Offline Dataset Collection").
    Optimal {
        /// Value iteration settings.
        #[serde(default)]
        value_iteration: ValueIterationConfig,
    },
    /// Uniformly random actions (bounded Box spaces or Discrete).
    Random,
    /// Uniformly random among the few actions the paper's data cover in this environment
    /// ([`Env::data_support`]): the toy bandit's {−1, 0, 1} (Figure 1a).
    Support,
    /// `optimal` with probability 1 − ε, a uniformly random action with probability ε:
    /// medium-quality data.
    Epsilon {
        /// ε in [0, 1].
        epsilon: f64,
        /// Value iteration settings.
        #[serde(default)]
        value_iteration: ValueIterationConfig,
    },
    /// SAC-v2 trained online from scratch until its stochastic policy reaches a target
    /// return, then sampled (D4RL's "medium" data; Box actions only). Trained by
    /// [`crate::collect::collect`], see [`crate::medium`].
    Medium(MediumConfig),
}

impl PolicySpec {
    /// Checks ranges (ε in [0, 1], value iteration settings).
    pub fn check(&self) -> Result<()> {
        match self {
            PolicySpec::Optimal { value_iteration } => value_iteration.check(),
            PolicySpec::Random | PolicySpec::Support => Ok(()),
            PolicySpec::Medium(m) => m.check(),
            PolicySpec::Epsilon {
                epsilon,
                value_iteration,
            } => {
                if !(0.0..=1.0).contains(epsilon) {
                    return Err(RlError::Config(format!(
                        "epsilon {epsilon} must be in [0, 1]"
                    )));
                }
                value_iteration.check()
            }
        }
    }

    /// Builds the policy for `env`; `medium` needs training and a seed, so
    /// [`crate::collect::collect`] builds it through [`crate::medium::train`] instead.
    pub fn build(&self, env: &dyn Env) -> Result<Box<dyn Policy>> {
        self.check()?;
        Ok(match self {
            PolicySpec::Medium(_) => {
                return Err(RlError::Config(
                    "policy `medium` is trained, not built: use collect() or medium::train()"
                        .into(),
                ));
            }
            PolicySpec::Optimal { value_iteration } => Box::new(optimal(env, value_iteration)?),
            PolicySpec::Random => Box::new(Uniform::new(env.action_space())?),
            PolicySpec::Support => Box::new(Support::new(env)?),
            PolicySpec::Epsilon {
                epsilon,
                value_iteration,
            } => Box::new(EpsilonGreedy {
                inner: Box::new(optimal(env, value_iteration)?),
                epsilon: *epsilon,
                random: Uniform::new(env.action_space())?,
            }),
        })
    }
}

fn optimal(env: &dyn Env, cfg: &ValueIterationConfig) -> Result<TabularGreedy> {
    let model = env.tabular().ok_or_else(|| {
        RlError::Config(format!(
            "policy `optimal` plans on the environment's known transition table; {} has none (use `random`)",
            env.id()
        ))
    })?;
    let sol = value_iteration(model, cfg)?;
    Ok(TabularGreedy {
        actions: sol.policy,
    })
}

/// A fixed action per discrete state.
#[derive(Debug, Clone)]
pub struct TabularGreedy {
    /// The action of each state.
    pub actions: Vec<usize>,
}

impl Policy for TabularGreedy {
    fn act(&mut self, obs: &Value, _rng: &mut ChaCha8Rng) -> Result<Value> {
        match obs {
            Value::Discrete(s) => usize::try_from(*s)
                .ok()
                .and_then(|s| self.actions.get(s))
                .map(|a| Value::Discrete(*a as i64))
                .ok_or_else(|| RlError::Config(format!("state {s} outside the tabular policy"))),
            Value::Box(_) => Err(RlError::Config(
                "a tabular policy needs discrete observations".into(),
            )),
        }
    }
}

/// Uniformly random actions.
#[derive(Debug, Clone)]
pub struct Uniform {
    space: Space,
}

impl Uniform {
    /// For `space`; Box spaces need finite bounds.
    pub fn new(space: &Space) -> Result<Self> {
        if let Space::Box { low, high, .. } = space {
            if low.iter().chain(high).any(|x| !x.is_finite()) {
                return Err(RlError::Config(format!(
                    "cannot sample uniformly from the unbounded space {space}"
                )));
            }
        }
        Ok(Uniform {
            space: space.clone(),
        })
    }
}

impl Policy for Uniform {
    fn act(&mut self, _obs: &Value, rng: &mut ChaCha8Rng) -> Result<Value> {
        Ok(match &self.space {
            Space::Discrete { n, start } => Value::Discrete(start + rng.random_range(0..*n) as i64),
            Space::Box { low, high, .. } => Value::Box(
                low.iter()
                    .zip(high)
                    .map(|(l, h)| l + (h - l) * rng.random::<f32>())
                    .collect(),
            ),
        })
    }
}

/// Uniformly random among a fixed set of actions.
#[derive(Debug, Clone)]
pub struct Support {
    actions: Vec<Value>,
}

impl Support {
    /// The environment's data support ([`Env::data_support`]); an error where it has none.
    pub fn new(env: &dyn Env) -> Result<Self> {
        match env.data_support() {
            Some(actions) if !actions.is_empty() => Ok(Support { actions }),
            _ => Err(RlError::Config(format!(
                "policy `support` draws from the few actions the paper's data of an \
                 environment cover; {} defines none (use `random`)",
                env.id()
            ))),
        }
    }
}

impl Policy for Support {
    fn act(&mut self, _obs: &Value, rng: &mut ChaCha8Rng) -> Result<Value> {
        Ok(self.actions[rng.random_range(0..self.actions.len())].clone())
    }
}

/// ε-greedy around another policy.
pub struct EpsilonGreedy {
    inner: Box<dyn Policy>,
    epsilon: f64,
    random: Uniform,
}

impl Policy for EpsilonGreedy {
    fn act(&mut self, obs: &Value, rng: &mut ChaCha8Rng) -> Result<Value> {
        // Always draw, so that the stream does not depend on which branch was taken.
        let explore = rng.random::<f64>() < self.epsilon;
        let greedy = self.inner.act(obs, rng)?;
        if explore {
            self.random.act(obs, rng)
        } else {
            Ok(greedy)
        }
    }
}
