//! The toy bandit's probes for the paper's Figure 1, one epoch observer: after every epoch
//! the critic's Q over the action range and the policy's own action
//! (`q_actions.parquet`), and every action the online agent took with its reward
//! (`online_actions.parquet`: where the online agent goes after the hand-over, Figure 1b).
//! Each epoch appends one row group to each file ([`TableAppender`]).

use o2o_datasets::Value;
use o2o_datasets::table::{Table, TableAppender, TableColumn};
use tch::{Device, Tensor};

use super::phases::{Chosen, RunPhases};
use super::{EpochObserver, OnlineStep, Phase, RunDir};
use crate::Result;
use crate::env::EnvSpec;
use crate::env::toy_bandit::discrete_action;
use crate::replay::Replay;

/// Points of the continuous toy bandit's action grid in `q_actions.parquet`.
const BANDIT_GRID: usize = 41;

/// The probes of a toy-bandit run.
pub(super) struct BanditProbe {
    discrete: bool,
    /// The bandit's one observation, encoded.
    obs: Tensor,
    /// The agent-scale action grid (Box actions).
    grid: Vec<f32>,
    q_file: TableAppender,
    actions_file: TableAppender,
    /// This online epoch's (action, reward) so far.
    actions: Vec<(f64, f64)>,
}

impl BanditProbe {
    /// The probes of a run in `spec` writing into `dir`; `None` unless `spec` is the toy
    /// bandit.
    pub(super) fn of(
        spec: &EnvSpec,
        replay: &Replay,
        dir: &RunDir,
        device: Device,
    ) -> Result<Option<Self>> {
        let EnvSpec::ToyBandit { discrete } = spec else {
            return Ok(None);
        };
        let o = spec.build()?.reset(Some(0));
        Ok(Some(BanditProbe {
            discrete: *discrete,
            obs: replay.encode_values(&[&o])?.to_device(device),
            grid: (0..BANDIT_GRID)
                .map(|i| -1.0 + 2.0 * i as f32 / (BANDIT_GRID - 1) as f32)
                .collect(),
            q_file: TableAppender::new(&dir.path().join("q_actions.parquet"), &[]),
            actions_file: TableAppender::new(&dir.path().join("online_actions.parquet"), &[]),
            actions: Vec::new(),
        }))
    }

    /// The action of Q's `i`-th entry.
    fn action(&self, i: usize) -> f64 {
        if self.discrete {
            discrete_action(i)
        } else {
            self.grid[i] as f64
        }
    }
}

impl EpochObserver for BanditProbe {
    fn online_step(&mut self, step: &OnlineStep<'_>) {
        let action = match (step.chosen, step.env_action) {
            (Chosen::Discrete(a), _) => discrete_action(*a as usize),
            (Chosen::Box(_), Value::Box(v)) => v.first().copied().unwrap_or(f32::NAN) as f64,
            (Chosen::Box(_), _) => f64::NAN,
        };
        self.actions.push((action, step.reward));
    }

    fn epoch_end(&mut self, proto: &dyn RunPhases, phase: Phase, epoch: u32) -> Result<()> {
        let q = proto.q_over_actions(&self.obs, &self.grid)?;
        // The policy's own action: its actor's mode, else greedy in Q (first maximum).
        let greedy = (0..q.len()).fold(0, |b, i| if q[i] > q[b] { i } else { b });
        let policy = proto
            .policy_action(&self.obs)?
            .unwrap_or_else(|| self.action(greedy));
        let n = q.len();
        let mut t = Table::default();
        t.push(
            "phase",
            TableColumn::Text(vec![format!("{phase:?}").to_lowercase(); n]),
        );
        t.push("epoch", TableColumn::U32(vec![epoch; n]));
        t.push(
            "action",
            TableColumn::F64((0..n).map(|i| self.action(i)).collect()),
        );
        t.push("q", TableColumn::F64(q));
        t.push("policy_action", TableColumn::F64(vec![policy; n]));
        self.q_file.append(&t)?;
        if phase == Phase::Online {
            let steps = std::mem::take(&mut self.actions);
            let mut t = Table::default();
            t.push("epoch", TableColumn::U32(vec![epoch; steps.len()]));
            t.push(
                "action",
                TableColumn::F64(steps.iter().map(|s| s.0).collect()),
            );
            t.push(
                "reward",
                TableColumn::F64(steps.iter().map(|s| s.1).collect()),
            );
            self.actions_file.append(&t)?;
        }
        Ok(())
    }

    fn finish(self: Box<Self>) -> Result<()> {
        let BanditProbe {
            q_file,
            actions_file,
            ..
        } = *self;
        q_file.finish()?;
        actions_file.finish()?;
        Ok(())
    }
}
