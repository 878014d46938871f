//! Training configuration: which offline algorithm, the online algorithm, the O2O schedule,
//! and the two presets.

use serde::{Deserialize, Serialize};
use tch::Device;

use crate::agents::continuous::{ContinuousCqlConfig, SacConfig};
use crate::agents::{
    Brac, BracConfig, Cql, CqlConfig, DiscreteAgent, DoubleDqnConfig, Pbrl, PbrlConfig,
};
use crate::nets::Hidden;
use crate::{Result, RlError};

/// The offline algorithms.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OfflineAlgo {
    /// Discrete CQL (paper eq. 4).
    Cql,
    /// BRAC (paper eq. 11–12).
    Brac,
    /// PBRL (paper eq. 13–14).
    Pbrl,
}

impl std::fmt::Display for OfflineAlgo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            OfflineAlgo::Cql => "cql",
            OfflineAlgo::Brac => "brac",
            OfflineAlgo::Pbrl => "pbrl",
        })
    }
}

/// The offline phase: the chosen algorithm and every algorithm's settings (so that a
/// config file can tune any of them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OfflineConfig {
    /// Which algorithm trains offline.
    pub algo: OfflineAlgo,
    /// CQL settings.
    #[serde(default)]
    pub cql: CqlConfig,
    /// BRAC settings.
    #[serde(default)]
    pub brac: BracConfig,
    /// PBRL settings.
    #[serde(default)]
    pub pbrl: PbrlConfig,
    /// Continuous CQL(H) settings (Box action spaces; `algo = "cql"`).
    #[serde(default)]
    pub continuous_cql: ContinuousCqlConfig,
}

impl OfflineConfig {
    /// Builds the chosen agent.
    pub fn build(
        &self,
        input: i64,
        n_actions: i64,
        device: Device,
    ) -> Result<Box<dyn DiscreteAgent>> {
        Ok(match self.algo {
            OfflineAlgo::Cql => Box::new(Cql::new(&self.cql, input, n_actions, device)?),
            OfflineAlgo::Brac => Box::new(Brac::new(&self.brac, input, n_actions, device)?),
            OfflineAlgo::Pbrl => Box::new(Pbrl::new(&self.pbrl, input, n_actions, device)?),
        })
    }

    /// Mini-batch size of the chosen discrete algorithm.
    pub fn batch_size(&self) -> usize {
        match self.algo {
            OfflineAlgo::Cql => self.cql.batch_size,
            OfflineAlgo::Brac => self.brac.batch_size,
            OfflineAlgo::Pbrl => self.pbrl.batch_size,
        }
    }

    fn set_hidden(&mut self, h: Hidden) {
        self.cql.hidden = h.clone();
        self.brac.hidden = h.clone();
        self.pbrl.hidden = h;
    }
}

/// The O2O schedule (paper, Algorithm 1 and section 5.1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProtocolConfig {
    /// Offline epochs: 100 (paper 5.1, FrozenLake).
    pub offline_epochs: u32,
    /// Gradient steps per offline epoch: 500 (paper 5.1).
    pub offline_steps_per_epoch: u32,
    /// Online epochs: 50 (paper 5.1).
    pub online_epochs: u32,
    /// Environment steps per online epoch: 500, the offline epoch's size (DESIGN.md; the
    /// paper does not say).
    pub online_steps_per_epoch: u32,
    /// Evaluation episodes after each epoch: 100 (DESIGN.md: 10 would give a standard
    /// error near 0.15 on FrozenLake, larger than the effects measured).
    pub eval_episodes: u32,
}

impl ProtocolConfig {
    /// Range checks.
    pub fn check(&self) -> Result<()> {
        if self.offline_steps_per_epoch == 0 && self.offline_epochs > 0 {
            return Err(RlError::Config(
                "offline_steps_per_epoch must be ≥ 1".into(),
            ));
        }
        if self.online_steps_per_epoch == 0 && self.online_epochs > 0 {
            return Err(RlError::Config("online_steps_per_epoch must be ≥ 1".into()));
        }
        if self.eval_episodes == 0 {
            return Err(RlError::Config("eval_episodes must be ≥ 1".into()));
        }
        Ok(())
    }
}

/// Everything a training run needs besides the data, the environment and the seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Offline phase.
    pub offline: OfflineConfig,
    /// Online phase for discrete actions (DoubleDQN).
    pub online: DoubleDqnConfig,
    /// Online phase for Box actions (SAC-v2).
    #[serde(default)]
    pub sac: SacConfig,
    /// Schedule.
    pub protocol: ProtocolConfig,
    /// libtorch threads: 1 (toolchain-facts: small networks are fastest on one thread, and
    /// results are bit-identical per thread count).
    pub threads: i32,
}

/// The named presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// The paper's schedule (section 5.1) and networks.
    Paper,
    /// Small enough that a clean FrozenLake run takes seconds on 2 cores (tests, demo).
    Quick,
}

impl TrainConfig {
    /// The preset's configuration for `algo`.
    pub fn preset(preset: Preset, algo: OfflineAlgo) -> Self {
        let mut cfg = TrainConfig {
            offline: OfflineConfig {
                algo,
                cql: CqlConfig::default(),
                brac: BracConfig::default(),
                pbrl: PbrlConfig::default(),
                continuous_cql: ContinuousCqlConfig::default(),
            },
            online: DoubleDqnConfig::default(),
            sac: SacConfig::default(),
            protocol: ProtocolConfig {
                offline_epochs: 100,
                offline_steps_per_epoch: 500,
                online_epochs: 50,
                online_steps_per_epoch: 500,
                eval_episodes: 100,
            },
            threads: 1,
        };
        if preset == Preset::Quick {
            cfg.protocol = ProtocolConfig {
                offline_epochs: 10,
                offline_steps_per_epoch: 300,
                online_epochs: 5,
                online_steps_per_epoch: 300,
                eval_episodes: 100,
            };
            cfg.offline.set_hidden(Hidden(vec![64, 64]));
            cfg.offline.cql.learning_rate = 1e-3;
            cfg.offline.brac.learning_rate = 1e-3;
            cfg.offline.brac.actor_learning_rate = 1e-3;
            cfg.offline.brac.bc_steps = 500;
            cfg.offline.pbrl.learning_rate = 1e-3;
            cfg.offline.pbrl.members = 5;
            cfg.online.epsilon.decay_steps = 1000;
        }
        cfg
    }

    /// The preset's configuration for an environment with Box actions (`continuous`) or
    /// discrete ones ([`TrainConfig::preset`]).
    pub fn preset_for(preset: Preset, algo: OfflineAlgo, continuous: bool) -> Self {
        if continuous {
            Self::preset_continuous(preset, algo)
        } else {
            Self::preset(preset, algo)
        }
    }

    /// The continuous presets (CQL(H) → SAC). `paper`: 600 offline epochs × 500 steps and
    /// 100 online epochs (paper 5.2) of 500 environment steps (DESIGN.md, "Online
    /// phase"), d3rlpy's networks and rates, 10 evaluation episodes (d3rlpy's
    /// `evaluate_qlearning_with_environment` default). `quick`: 64-64 networks, batch 64,
    /// 4 action samples, 10 × 200 offline steps and 5 × 200 online steps, 3 evaluation
    /// episodes, so that a Hopper run takes well under a minute on 2 CPU cores.
    pub fn preset_continuous(preset: Preset, algo: OfflineAlgo) -> Self {
        let mut cfg = Self::preset(Preset::Paper, algo);
        cfg.protocol = ProtocolConfig {
            offline_epochs: 600,
            offline_steps_per_epoch: 500,
            online_epochs: 100,
            online_steps_per_epoch: 500,
            eval_episodes: 10,
        };
        if preset == Preset::Quick {
            cfg.protocol = ProtocolConfig {
                offline_epochs: 10,
                offline_steps_per_epoch: 200,
                online_epochs: 5,
                online_steps_per_epoch: 200,
                eval_episodes: 3,
            };
            let c = &mut cfg.offline.continuous_cql;
            c.critic_hidden = Hidden(vec![64, 64]);
            c.actor_hidden = Hidden(vec![64, 64]);
            c.batch_size = 64;
            c.action_samples = 4;
            c.critic_learning_rate = 1e-3;
            c.actor_learning_rate = 3e-4;
            cfg.sac.batch_size = 64;
        }
        cfg
    }

    /// Range checks of every part in use.
    pub fn check(&self) -> Result<()> {
        match self.offline.algo {
            OfflineAlgo::Cql => self.offline.cql.check()?,
            OfflineAlgo::Brac => self.offline.brac.check()?,
            OfflineAlgo::Pbrl => self.offline.pbrl.check()?,
        }
        self.offline.continuous_cql.check()?;
        self.sac.check()?;
        self.online.check()?;
        self.protocol.check()?;
        if !(1..=256).contains(&self.threads) {
            return Err(RlError::Config(format!(
                "threads {} must be in 1..=256",
                self.threads
            )));
        }
        Ok(())
    }
}
