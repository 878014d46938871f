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
    /// Actions `[B]` (i64).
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

/// Transitions with discrete actions, sampled uniformly with replacement (d3rlpy's
/// replay buffer convention).
#[derive(Debug, Clone)]
pub struct Replay {
    encoder: Encoder,
    n_actions: i64,
    obs: Obs,
    next_obs: Obs,
    action: Vec<i64>,
    reward: Vec<f32>,
    terminal: Vec<f32>,
    offline_rows: usize,
}

impl Replay {
    /// The buffer holding `ds`; the action space must be Discrete.
    pub fn from_dataset(ds: &Dataset) -> Result<Self> {
        let meta = ds.meta();
        let (n_actions, start) = match meta.action_space {
            o2o_datasets::Space::Discrete { n, start } => (n as i64, start),
            ref other => {
                return Err(RlError::Config(format!(
                    "the discrete agents need a Discrete action space; the dataset has {other}"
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
        let action = match ds.action() {
            Column::Discrete(v) => v.iter().map(|a| a - start).collect(),
            Column::Box { .. } => {
                return Err(RlError::Config(
                    "Box actions in a Discrete action space".into(),
                ));
            }
        };
        Ok(Replay {
            encoder,
            n_actions,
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
    /// Number of discrete actions.
    pub fn n_actions(&self) -> i64 {
        self.n_actions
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

    /// Appends an online transition (`action` 0-based).
    pub fn push(
        &mut self,
        obs: &Value,
        action: i64,
        reward: f32,
        next: &Value,
        terminal: bool,
    ) -> Result<()> {
        if !(0..self.n_actions).contains(&action) {
            return Err(RlError::Config(format!(
                "action {action} outside 0..{}",
                self.n_actions
            )));
        }
        if !self.obs.fits(obs) || !self.next_obs.fits(next) {
            return Err(RlError::Config(
                "observation does not fit the buffer's space".into(),
            ));
        }
        self.obs.push(obs);
        self.next_obs.push(next);
        self.action.push(action);
        self.reward.push(reward);
        self.terminal.push(if terminal { 1.0 } else { 0.0 });
        Ok(())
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
            action: Tensor::from_slice(&idx.iter().map(|&i| self.action[i]).collect::<Vec<_>>())
                .to_device(device),
            reward: pick_f(&self.reward).to_device(device),
            next_obs: self
                .encoder
                .encode(&self.next_obs.gather(idx))
                .to_device(device),
            terminal: pick_f(&self.terminal).to_device(device),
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
