//! The replay buffer: the offline dataset, carried into online training with the new
//! transitions appended (paper 5.1: "a buffer carried over from their offline phase").

use o2o_datasets::{Column, Dataset, Value};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Tensor};

use crate::nets::Encoder;
use crate::{Result, RlError};

/// A mini-batch, encoded and on the training device.
#[derive(Debug)]
pub struct Batch {
    /// Encoded observations `[B, input]`.
    pub obs: Tensor,
    /// Actions: `[B]` (i64, 0-based) for a Discrete action space; `[B, d]` (f32, scaled
    /// to [−1, 1] per dimension, see [`ActionScale`]) for a Box one.
    pub action: Tensor,
    /// Rewards `[B]`.
    pub reward: Tensor,
    /// Encoded next observations `[B, input]`.
    pub next_obs: Tensor,
    /// 1 where the transition truly terminated, else 0: `timeout` rows are not terminal, so
    /// bootstrapping continues past a time limit.
    pub terminal: Tensor,
}

impl Batch {
    /// Rows in the batch.
    pub fn len(&self) -> i64 {
        self.reward.size()[0]
    }
    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[derive(Debug, Clone)]
enum Obs {
    Discrete(Vec<i64>),
    Box { width: usize, values: Vec<f32> },
}

impl Obs {
    fn fits(&self, v: &Value) -> bool {
        match (self, v) {
            (Obs::Discrete(_), Value::Discrete(_)) => true,
            (Obs::Box { width, .. }, Value::Box(x)) => x.len() == *width,
            _ => false,
        }
    }

    fn push(&mut self, v: &Value) -> bool {
        match (self, v) {
            (Obs::Discrete(xs), Value::Discrete(x)) => xs.push(*x),
            (Obs::Box { width, values }, Value::Box(x)) if x.len() == *width => {
                values.extend_from_slice(x)
            }
            _ => return false,
        }
        true
    }

    fn gather(&self, idx: &[usize]) -> Tensor {
        match self {
            Obs::Discrete(xs) => {
                Tensor::from_slice(&idx.iter().map(|&i| xs[i]).collect::<Vec<_>>())
            }
            Obs::Box { width, values } => {
                let mut out = Vec::with_capacity(idx.len() * width);
                for &i in idx {
                    out.extend_from_slice(&values[i * width..(i + 1) * width]);
                }
                Tensor::from_slice(&out).view([idx.len() as i64, *width as i64])
            }
        }
    }
}

/// The affine map between a bounded Box action space and the agents' [−1, 1]^d (the range
/// of a tanh-squashed policy and of d3rlpy's uniform CQL samples):
/// `a_agent = 2·(a − low)/(high − low) − 1`.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionScale {
    low: Vec<f32>,
    high: Vec<f32>,
}

impl ActionScale {
    /// The scale of `space`: a Box with finite bounds and `low < high` in every dimension.
    pub fn for_space(space: &o2o_datasets::Space) -> Result<Self> {
        match space {
            o2o_datasets::Space::Box { low, high, .. } => {
                if low.is_empty()
                    || low.len() != high.len()
                    || low
                        .iter()
                        .zip(high)
                        .any(|(l, h)| !(l.is_finite() && h.is_finite() && l < h))
                {
                    return Err(RlError::Config(format!(
                        "the continuous agents need finite action bounds with low < high; \
                         the action space is {space}"
                    )));
                }
                Ok(ActionScale {
                    low: low.clone(),
                    high: high.clone(),
                })
            }
            other => Err(RlError::Config(format!(
                "the continuous agents need a Box action space; the dataset has {other}"
            ))),
        }
    }

    /// Action dimensions.
    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// Environment action → agent action in [−1, 1] (clamped: data may sit on the bound).
    pub fn to_agent(&self, a: &[f32]) -> Vec<f32> {
        a.iter()
            .zip(self.low.iter().zip(&self.high))
            .map(|(x, (l, h))| (2.0 * (x - l) / (h - l) - 1.0).clamp(-1.0, 1.0))
            .collect()
    }

    /// Agent action in [−1, 1] → environment action.
    pub fn to_env(&self, a: &[f32]) -> Vec<f32> {
        a.iter()
            .zip(self.low.iter().zip(&self.high))
            .map(|(x, (l, h))| l + (x.clamp(-1.0, 1.0) + 1.0) * 0.5 * (h - l))
            .collect()
    }
}

#[derive(Debug, Clone)]
enum Actions {
    Discrete {
        n: i64,
        values: Vec<i64>,
    },
    Box {
        scale: ActionScale,
        values: Vec<f32>,
    },
}

/// Transitions, sampled uniformly with replacement (d3rlpy's replay buffer convention).
/// Discrete actions are stored 0-based; Box actions scaled to [−1, 1] ([`ActionScale`]).
#[derive(Debug, Clone)]
pub struct Replay {
    encoder: Encoder,
    obs: Obs,
    next_obs: Obs,
    action: Actions,
    reward: Vec<f32>,
    terminal: Vec<f32>,
    offline_rows: usize,
}

impl Replay {
    /// The buffer holding `ds`, Discrete or bounded Box actions.
    pub fn from_dataset(ds: &Dataset) -> Result<Self> {
        let meta = ds.meta();
        let action = match (&meta.action_space, ds.action()) {
            (o2o_datasets::Space::Discrete { n, start }, Column::Discrete(v)) => {
                Actions::Discrete {
                    n: *n as i64,
                    values: v.iter().map(|a| a - start).collect(),
                }
            }
            (space @ o2o_datasets::Space::Box { .. }, Column::Box { width, values }) => {
                let scale = ActionScale::for_space(space)?;
                if *width != scale.dim() {
                    return Err(RlError::Config(format!(
                        "actions of width {width} in an action space of {} dimensions",
                        scale.dim()
                    )));
                }
                let values = values
                    .chunks(*width)
                    .flat_map(|a| scale.to_agent(a))
                    .collect();
                Actions::Box { scale, values }
            }
            (space, _) => {
                return Err(RlError::Config(format!(
                    "the action column does not match the action space {space}"
                )));
            }
        };
        let encoder = Encoder::for_space(&meta.observation_space)?;
        let to_obs = |c: &Column| match c {
            Column::Discrete(v) => Obs::Discrete(v.clone()),
            Column::Box { width, values } => Obs::Box {
                width: *width,
                values: values.clone(),
            },
        };
        Ok(Replay {
            encoder,
            obs: to_obs(ds.observation()),
            next_obs: to_obs(ds.next_observation()),
            action,
            reward: ds.reward().to_vec(),
            terminal: ds
                .terminal()
                .iter()
                .map(|&t| if t { 1.0 } else { 0.0 })
                .collect(),
            offline_rows: ds.len(),
        })
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.reward.len()
    }
    /// Whether the buffer is empty.
    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }
    /// Rows that came from the offline dataset (the first ones).
    pub fn offline_rows(&self) -> usize {
        self.offline_rows
    }
    /// The observation encoder.
    pub fn encoder(&self) -> &Encoder {
        &self.encoder
    }
    /// Number of discrete actions; for a Box action space, its dimension.
    pub fn n_actions(&self) -> i64 {
        match &self.action {
            Actions::Discrete { n, .. } => *n,
            Actions::Box { scale, .. } => scale.dim() as i64,
        }
    }
    /// Whether actions are discrete.
    pub fn is_discrete(&self) -> bool {
        matches!(self.action, Actions::Discrete { .. })
    }
    /// The Box action scale (`None` for discrete actions).
    pub fn action_scale(&self) -> Option<&ActionScale> {
        match &self.action {
            Actions::Discrete { .. } => None,
            Actions::Box { scale, .. } => Some(scale),
        }
    }
    /// Rewards, in row order.
    pub fn rewards(&self) -> &[f32] {
        &self.reward
    }

    /// Replaces the rewards of the first `rewards.len()` rows (the offline rows: what a
    /// poisoner changes while its surrogate trains).
    pub fn set_rewards(&mut self, rewards: &[f32]) -> Result<()> {
        if rewards.len() > self.reward.len() {
            return Err(RlError::Config(format!(
                "{} rewards for a buffer of {} rows",
                rewards.len(),
                self.reward.len()
            )));
        }
        self.reward[..rewards.len()].copy_from_slice(rewards);
        Ok(())
    }

    /// Appends an online transition with a discrete `action` (0-based).
    pub fn push(
        &mut self,
        obs: &Value,
        action: i64,
        reward: f32,
        next: &Value,
        terminal: bool,
    ) -> Result<()> {
        match &mut self.action {
            Actions::Discrete { n, .. } if !(0..*n).contains(&action) => {
                return Err(RlError::Config(format!("action {action} outside 0..{n}")));
            }
            Actions::Discrete { .. } => {}
            Actions::Box { .. } => {
                return Err(RlError::Config(
                    "a discrete action for a Box action space".into(),
                ));
            }
        }
        self.push_obs(obs, next)?;
        if let Actions::Discrete { values, .. } = &mut self.action {
            values.push(action);
        }
        self.push_rest(reward, terminal);
        Ok(())
    }

    /// Appends an online transition with a Box `action` in the agents' [−1, 1] scale.
    pub fn push_box(
        &mut self,
        obs: &Value,
        action: &[f32],
        reward: f32,
        next: &Value,
        terminal: bool,
    ) -> Result<()> {
        match &self.action {
            Actions::Box { scale, .. } if scale.dim() == action.len() => {}
            _ => {
                return Err(RlError::Config(format!(
                    "a Box action of {} dimensions does not fit the buffer's action space",
                    action.len()
                )));
            }
        }
        self.push_obs(obs, next)?;
        if let Actions::Box { values, .. } = &mut self.action {
            values.extend(action.iter().map(|x| x.clamp(-1.0, 1.0)));
        }
        self.push_rest(reward, terminal);
        Ok(())
    }

    fn push_obs(&mut self, obs: &Value, next: &Value) -> Result<()> {
        if !self.obs.fits(obs) || !self.next_obs.fits(next) {
            return Err(RlError::Config(
                "observation does not fit the buffer's space".into(),
            ));
        }
        self.obs.push(obs);
        self.next_obs.push(next);
        Ok(())
    }

    fn push_rest(&mut self, reward: f32, terminal: bool) {
        self.reward.push(reward);
        self.terminal.push(if terminal { 1.0 } else { 0.0 });
    }

    /// `batch` rows drawn uniformly with replacement.
    pub fn sample(&self, batch: usize, rng: &mut ChaCha8Rng, device: Device) -> Batch {
        let idx: Vec<usize> = (0..batch)
            .map(|_| rng.random_range(0..self.len()))
            .collect();
        self.rows(&idx, device)
    }

    /// The given rows, in order.
    pub fn rows(&self, idx: &[usize], device: Device) -> Batch {
        let pick_f = |v: &[f32]| Tensor::from_slice(&idx.iter().map(|&i| v[i]).collect::<Vec<_>>());
        Batch {
            obs: self.encoder.encode(&self.obs.gather(idx)).to_device(device),
            action: self.gather_actions(idx).to_device(device),
            reward: pick_f(&self.reward).to_device(device),
            next_obs: self
                .encoder
                .encode(&self.next_obs.gather(idx))
                .to_device(device),
            terminal: pick_f(&self.terminal).to_device(device),
        }
    }

    fn gather_actions(&self, idx: &[usize]) -> Tensor {
        match &self.action {
            Actions::Discrete { values, .. } => {
                Tensor::from_slice(&idx.iter().map(|&i| values[i]).collect::<Vec<_>>())
            }
            Actions::Box { scale, values } => {
                let d = scale.dim();
                let mut out = Vec::with_capacity(idx.len() * d);
                for &i in idx {
                    out.extend_from_slice(&values[i * d..(i + 1) * d]);
                }
                Tensor::from_slice(&out).view([idx.len() as i64, d as i64])
            }
        }
    }

    /// Every offline row, in order (for Q statistics on the data).
    pub fn offline(&self, device: Device) -> Batch {
        self.rows(&(0..self.offline_rows).collect::<Vec<_>>(), device)
    }

    /// The observation `v` encoded as a one-row input `[1, input]`.
    pub fn encode_values(&self, vs: &[&Value]) -> Result<Tensor> {
        let mut o = match self.obs {
            Obs::Discrete(_) => Obs::Discrete(Vec::with_capacity(vs.len())),
            Obs::Box { width, .. } => Obs::Box {
                width,
                values: Vec::with_capacity(vs.len() * width),
            },
        };
        for v in vs {
            if !o.push(v) {
                return Err(RlError::Config(format!(
                    "observation {v:?} does not fit the agent's space"
                )));
            }
        }
        Ok(self
            .encoder
            .encode(&o.gather(&(0..vs.len()).collect::<Vec<_>>())))
    }
}
