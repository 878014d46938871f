//! The in-memory dataset: typed columns plus the metadata that travels with them.

use std::collections::BTreeMap;
use std::ops::Range;

use serde::{Deserialize, Serialize};

use crate::{Column, DatasetError, Result, SimState, Space, ValueRef};

/// The dataset format's version, written to `o2o.schema_version`.
pub const SCHEMA_VERSION: &str = "1";

/// Where a dataset came from (`o2o.provenance`): every dataset the tool writes says which
/// tool version, command and seed made it, and from which source file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Provenance {
    /// Always `o2o-audit` for files this tool wrote.
    pub tool: String,
    /// The tool's version.
    pub tool_version: String,
    /// The command line, one argument per element.
    pub command: Vec<String>,
    /// The run's seed, where randomness was involved.
    pub seed: Option<u64>,
    /// The file this dataset was made from, if any.
    pub source: Option<Source>,
    /// The effective configuration of the step that made the file (collection policy,
    /// attack, remedy, ...).
    #[serde(default)]
    pub config: serde_json::Value,
}

/// A source file and its hash.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Source {
    /// The path as the user gave it.
    pub path: String,
    /// Lower-case hex sha256 of the file's bytes.
    pub sha256: String,
    /// The format it was read as: `o2o-parquet`, `d4rl`, `minari`, `npz`.
    pub format: String,
}

/// The Parquet key-value metadata of a dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct Metadata {
    /// `o2o.env`: an environment id the tool can build (e.g. `FrozenLake-v1:4x4:slippery`),
    /// or any other name for data of environments it cannot.
    pub env: String,
    /// `o2o.observation_space`.
    pub observation_space: Space,
    /// `o2o.action_space`.
    pub action_space: Space,
    /// `o2o.provenance`; `None` for files written by other tools.
    pub provenance: Option<Provenance>,
    /// Other `o2o.*` keys, kept as they are (e.g. reference scores of imported data).
    pub extra: BTreeMap<String, String>,
}

/// A transition dataset, one row per transition, stored column by column (DESIGN.md,
/// "Dataset format").
///
/// The constructor only checks that the columns fit together; the content rules
/// (finite rewards, values inside their spaces, contiguous episodes) are checked by
/// [`crate::validate()`], which the reader and the writer both run.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    episode: Vec<u32>,
    step: Vec<u32>,
    observation: Column,
    action: Column,
    reward: Vec<f32>,
    next_observation: Column,
    terminal: Vec<bool>,
    timeout: Vec<bool>,
    state: Option<SimState>,
    meta: Metadata,
}

/// The columns of a dataset, by name: what [`Dataset::from_columns`] takes.
#[derive(Debug, Clone, PartialEq)]
pub struct Columns {
    /// Episode id per row.
    pub episode: Vec<u32>,
    /// Index within the episode.
    pub step: Vec<u32>,
    /// Observation before the action.
    pub observation: Column,
    /// Action taken.
    pub action: Column,
    /// Reward received.
    pub reward: Vec<f32>,
    /// Observation after the action.
    pub next_observation: Column,
    /// True termination (no bootstrapping past this row).
    pub terminal: Vec<bool>,
    /// Truncation by a time limit (bootstrapping continues).
    pub timeout: Vec<bool>,
}

impl Columns {
    /// Empty columns for the two spaces, with room for `rows` rows.
    pub fn with_capacity(observation_space: &Space, action_space: &Space, rows: usize) -> Self {
        Columns {
            episode: Vec::with_capacity(rows),
            step: Vec::with_capacity(rows),
            observation: Column::for_space(observation_space, rows),
            action: Column::for_space(action_space, rows),
            reward: Vec::with_capacity(rows),
            next_observation: Column::for_space(observation_space, rows),
            terminal: Vec::with_capacity(rows),
            timeout: Vec::with_capacity(rows),
        }
    }
}

impl Dataset {
    /// Puts columns and metadata together; fails when lengths differ or a column does not
    /// fit its declared space.
    pub fn from_columns(c: Columns, meta: Metadata) -> Result<Self> {
        let n = c.reward.len();
        let lens = [
            ("episode", c.episode.len()),
            ("step", c.step.len()),
            ("observation", c.observation.len()),
            ("action", c.action.len()),
            ("next_observation", c.next_observation.len()),
            ("terminal", c.terminal.len()),
            ("timeout", c.timeout.len()),
        ];
        for (name, len) in lens {
            if len != n {
                return Err(DatasetError::Shape(format!(
                    "column `{name}` has {len} rows, `reward` has {n}"
                )));
            }
        }
        for (name, col, space) in [
            ("observation", &c.observation, &meta.observation_space),
            (
                "next_observation",
                &c.next_observation,
                &meta.observation_space,
            ),
            ("action", &c.action, &meta.action_space),
        ] {
            if !col.fits(space) {
                return Err(DatasetError::Shape(format!(
                    "column `{name}` of width {} does not fit the space {space}",
                    col.width()
                )));
            }
        }
        Ok(Dataset {
            episode: c.episode,
            step: c.step,
            observation: c.observation,
            action: c.action,
            reward: c.reward,
            next_observation: c.next_observation,
            terminal: c.terminal,
            timeout: c.timeout,
            state: None,
            meta,
        })
    }

    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.reward.len()
    }
    /// Whether there are no transitions.
    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }
    /// Episode id per row.
    pub fn episode(&self) -> &[u32] {
        &self.episode
    }
    /// Step within the episode per row.
    pub fn step(&self) -> &[u32] {
        &self.step
    }
    /// Observations.
    pub fn observation(&self) -> &Column {
        &self.observation
    }
    /// Actions.
    pub fn action(&self) -> &Column {
        &self.action
    }
    /// Rewards.
    pub fn reward(&self) -> &[f32] {
        &self.reward
    }
    /// Next observations.
    pub fn next_observation(&self) -> &Column {
        &self.next_observation
    }
    /// True terminations.
    pub fn terminal(&self) -> &[bool] {
        &self.terminal
    }
    /// Time-limit truncations.
    pub fn timeout(&self) -> &[bool] {
        &self.timeout
    }
    /// The full simulator state before each row's step (optional columns `qpos`,
    /// `qvel`), where the source recorded it.
    pub fn state(&self) -> Option<&SimState> {
        self.state.as_ref()
    }

    /// The same transitions with the state columns `state` (`None` removes them); its
    /// row count must be the dataset's.
    pub fn with_state(mut self, state: Option<SimState>) -> Result<Self> {
        if let Some(s) = &state {
            if s.len() != self.len() {
                return Err(DatasetError::Shape(format!(
                    "columns `qpos`/`qvel` have {} rows, `reward` has {}",
                    s.len(),
                    self.len()
                )));
            }
        }
        self.state = state;
        Ok(self)
    }

    /// The metadata.
    pub fn meta(&self) -> &Metadata {
        &self.meta
    }
    /// The metadata, to change provenance or extra keys.
    pub fn meta_mut(&mut self) -> &mut Metadata {
        &mut self.meta
    }

    /// The same transitions with other rewards (what attacks and remedies produce).
    pub fn with_rewards(&self, reward: Vec<f32>) -> Result<Self> {
        if reward.len() != self.len() {
            return Err(DatasetError::Shape(format!(
                "{} new rewards for a dataset of {} rows",
                reward.len(),
                self.len()
            )));
        }
        Ok(Dataset {
            reward,
            ..self.clone()
        })
    }

    /// Row ranges of the episodes, in file order: maximal runs of one episode id.
    pub fn episodes(&self) -> Vec<Range<usize>> {
        let mut out = Vec::new();
        let mut start = 0;
        for i in 1..=self.len() {
            if i == self.len() || self.episode[i] != self.episode[start] {
                out.push(start..i);
                start = i;
            }
        }
        out
    }

    /// Undiscounted return of each episode, in the order of [`Dataset::episodes`].
    pub fn episode_returns(&self) -> Vec<f64> {
        self.episodes()
            .into_iter()
            .map(|r| self.reward[r].iter().map(|&x| x as f64).sum())
            .collect()
    }

    /// Row `i` as borrowed values (observation, action, reward, next observation).
    pub fn transition(&self, i: usize) -> Option<(ValueRef<'_>, ValueRef<'_>, f32, ValueRef<'_>)> {
        Some((
            self.observation.get(i)?,
            self.action.get(i)?,
            *self.reward.get(i)?,
            self.next_observation.get(i)?,
        ))
    }
}
