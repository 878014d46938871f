//! Discrete-action agents: offline CQL, BRAC and PBRL, and online DoubleDQN, sharing one
//! critic type so that the O2O hand-over (Algorithm 1, line 10) is a copy of its weights;
//! and the continuous-action ones ([`continuous`]: CQL(H) and SAC-v2).

pub mod batched;
mod batched_adam;
pub mod batched_brac;
pub mod batched_continuous;
pub mod batched_pbrl;
mod brac;
pub mod continuous;
mod cql;
mod ddqn;
mod pbrl;
#[cfg(test)]
mod tests;

pub use brac::{Brac, BracConfig};
pub use cql::{Cql, CqlConfig, cql_regularizer};
pub use ddqn::{DoubleDqn, DoubleDqnConfig, EpsilonSchedule};
pub use pbrl::{Pbrl, PbrlConfig};

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn, nn::OptimizerConfig};

use crate::nets::{Hidden, QEnsemble, polyak};
use crate::replay::{Batch, Replay};
use crate::{Result, RlError};

/// How the target network follows the online one.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum TargetUpdate {
    /// ψ̄ ← τψ + (1 − τ)ψ̄ after every gradient step (paper, Algorithm 1 line 7).
    Polyak {
        /// τ in (0, 1].
        tau: f64,
    },
    /// ψ̄ ← ψ every `every` gradient steps (DQN's hard sync).
    Hard {
        /// Steps between syncs (≥ 1).
        every: u64,
    },
}

impl Default for TargetUpdate {
    /// τ = 0.005: CORL's and d3rlpy's SAC/CQL default.
    fn default() -> Self {
        TargetUpdate::Polyak { tau: 0.005 }
    }
}

impl TargetUpdate {
    /// Range checks.
    pub fn check(&self) -> Result<()> {
        match *self {
            TargetUpdate::Polyak { tau } if !(tau > 0.0 && tau <= 1.0) => Err(RlError::Config(
                format!("target tau {tau} must be in (0, 1]"),
            )),
            TargetUpdate::Hard { every: 0 } => {
                Err(RlError::Config("target sync interval must be ≥ 1".into()))
            }
            _ => Ok(()),
        }
    }
}

/// What one gradient step reports. `NaN` marks a term the algorithm does not have.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct UpdateMetrics {
    /// The critic's total loss.
    pub loss: f64,
    /// The squared TD error part.
    pub td_loss: f64,
    /// The conservative part: CQL's R, BRAC's KL to the behaviour policy, PBRL's OOD term.
    pub regularizer: f64,
    /// The actor's loss (BRAC only).
    pub actor_loss: f64,
}

/// A discrete-action agent.
pub trait DiscreteAgent: Send {
    /// Short name (`cql`, `brac`, `pbrl`, `ddqn`).
    fn name(&self) -> &'static str;
    /// Work done once before the first update (BRAC's behaviour cloning).
    fn prepare(&mut self, _replay: &Replay, _rng: &mut rand_chacha::ChaCha8Rng) -> Result<()> {
        Ok(())
    }
    /// One gradient step.
    fn update(&mut self, batch: &Batch) -> Result<UpdateMetrics>;
    /// The critic (online and target), for the hand-over and for Q statistics.
    fn critic(&self) -> &Critic;
    /// Greedy actions `[B]` of the agent's policy for encoded observations `[B, input]`;
    /// never changes parameters. Default: argmax of the ensemble-mean Q.
    fn greedy(&self, obs: &Tensor) -> Tensor {
        tch::no_grad(|| self.critic().net.mean(obs).argmax(-1, false))
    }
    /// The constant parts of this agent's critic loss at the current parameters, for a
    /// poisoner's implicit-function-theorem hypergradient (see [`IftTerms`]); `None` for
    /// agents that are not offline surrogates.
    fn ift_terms(&self, _obs: &Tensor, _next_obs: &Tensor, _terminal: &Tensor) -> Option<IftTerms> {
        None
    }
    /// The critic loss of a training update on `batch` at the current parameters, without
    /// stepping: [`IftTerms::parts_of`] of the terms the update builds for the batch.
    fn critic_loss(&self, batch: &Batch) -> CriticLoss;
    /// The variable stores to checkpoint, by file stem.
    fn stores(&self) -> Vec<(&'static str, &nn::VarStore)>;
    /// The same, mutable, for loading.
    fn stores_mut(&mut self) -> Vec<(&'static str, &mut nn::VarStore)>;
}

/// A discrete critic loss with everything but ψ and the rewards held constant:
/// `L(ψ, r) = mean_{i,n} (Q_ψ,i(s_n, a_n) − r_n − boot_{i,n})² + extra(ψ)`. Holding the
/// target network, the argmax and the actor fixed is DESIGN.md's "IFT inner problem".
///
/// One text per learner: every agent's training update builds its `IftTerms` for the
/// mini-batch and takes [`IftTerms::parts_of`]'s total as its loss, and
/// [`DiscreteAgent::ift_terms`] hands the same terms, built on a poisoner's rows, to the
/// hypergradient; so the inner problem the IFT differentiates is the loss the surrogate
/// minimises (the IFT is only right while they agree).
pub struct IftTerms {
    /// The bootstrap part of each member's TD target, `[K, N]`: γ(1 − d)·V̄(s′).
    pub boot: Tensor,
    /// The algorithm's extra critic term.
    pub extra: IftExtra,
}

/// The extra term of [`IftTerms`].
pub enum IftExtra {
    /// None (DoubleDQN; BRAC: its penalty sits in the constant target).
    None,
    /// CQL: `alpha · mean R_CQL(Q_ψ)` with label smoothing `smoothing` (eq. 15–16).
    Cql {
        /// λ.
        alpha: f64,
        /// ε.
        smoothing: f64,
    },
    /// PBRL's OOD term: `mean_{i,n} (Q_ψ,i(s_n, actions_n) − targets_{i,n})²` (eq. 13).
    Ood {
        /// The greedy actions `[N]`, or `[K, N]` (one row set per member).
        actions: Tensor,
        /// The fixed pseudo-targets `[K, N]`.
        targets: Tensor,
    },
}

/// A critic loss and its parts, for the optimiser and the metrics.
pub struct CriticLoss {
    /// L(ψ, r): what the optimiser and the IFT differentiate.
    pub total: Tensor,
    /// The squared TD error part.
    pub td: Tensor,
    /// The extra term before its weight (CQL's mean R, PBRL's OOD term); `None` without one.
    pub regularizer: Option<Tensor>,
}

/// How a critic loss averages over its leading axis of K members.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reduce {
    /// One learner (K = 1, or PBRL's ensemble sharing one loss): the mean over `[K, N]`, a
    /// scalar.
    All,
    /// K independent learners batched in one network: the mean over N per member, `[K]`.
    PerMember,
    /// K independent learners of `members` ensemble members each (K PBRL victims in one
    /// network, learner k's members at rows k·members … (k + 1)·members − 1): the mean over
    /// each learner's `[members, N]`, as [`Reduce::All`] takes it for one learner; `[K]`.
    PerLearner {
        /// Ensemble members per learner (M ≥ 1).
        members: i64,
    },
}

impl IftTerms {
    /// L(ψ, r) for the critic `critic` on `obs`, `action` with rewards `reward` `[N]`.
    pub fn loss(&self, critic: &Critic, obs: &Tensor, action: &Tensor, reward: &Tensor) -> Tensor {
        self.parts_of(&critic.net.all(obs), action, reward, Reduce::All)
            .total
    }

    /// The loss of every learner and its parts from Q-values `q_all` `[K, N, A]`, data
    /// actions and rewards `[N]` (shared by the K members) or `[K, N]` (one row set per
    /// member), reduced by `reduce`.
    pub fn parts_of(
        &self,
        q_all: &Tensor,
        action: &Tensor,
        reward: &Tensor,
        reduce: Reduce,
    ) -> CriticLoss {
        let kind = q_all.kind();
        let mean = |t: Tensor| match reduce {
            Reduce::All => t.mean(kind),
            Reduce::PerMember => t.mean_dim(-1, false, kind),
            Reduce::PerLearner { members } => {
                let n = t.size().last().copied().unwrap_or(1);
                t.reshape([-1, members * n]).mean_dim(-1, false, kind)
            }
        };
        let q_sa = at_actions(q_all, action);
        let reward = if reward.dim() == 1 {
            reward.unsqueeze(0)
        } else {
            reward.shallow_clone()
        };
        let td = mean((&q_sa - (reward + &self.boot)).square());
        let (total, regularizer) = match &self.extra {
            IftExtra::None => (td.shallow_clone(), None),
            IftExtra::Cql { alpha, smoothing } => {
                let reg = mean(cql_regularizer(q_all, &q_sa, *smoothing));
                (&td + &reg * *alpha, Some(reg))
            }
            IftExtra::Ood { actions, targets } => {
                let ood = mean((at_actions(q_all, actions) - targets).square());
                (&td + &ood, Some(ood))
            }
        };
        CriticLoss {
            total,
            td,
            regularizer,
        }
    }
}

/// Q-values `[K, N, A]` at actions `[N]` (every member's at the same rows) or `[K, N]`:
/// `[K, N]`.
pub fn at_actions(q_all: &Tensor, action: &Tensor) -> Tensor {
    let idx = if action.dim() == 1 {
        let k = q_all.size()[0];
        action.unsqueeze(0).unsqueeze(-1).expand([k, -1, 1], false)
    } else {
        action.unsqueeze(-1)
    };
    q_all.gather(2, &idx, false).squeeze_dim(-1)
}

impl CriticLoss {
    /// The metrics of this loss (`actor_loss` NaN: the caller adds an actor's).
    pub fn metrics(&self) -> UpdateMetrics {
        UpdateMetrics {
            loss: scalar(&self.total),
            td_loss: scalar(&self.td),
            regularizer: self.regularizer.as_ref().map_or(f64::NAN, scalar),
            actor_loss: f64::NAN,
        }
    }
}

/// γ(1 − d)·Q̄_i(s′, argmax_a′ mean_j Q_j(s′, a′)) `[K, N]`, without gradient: the
/// bootstrap of the double-Q target (paper eq. 5, discrete; see [`double_q_target`]).
pub fn double_q_boot(critic: &Critic, next_obs: &Tensor, terminal: &Tensor, gamma: f64) -> Tensor {
    tch::no_grad(|| {
        double_q_bootstrap(
            &critic.net.mean(next_obs),
            &critic.target.all(next_obs),
            terminal,
            gamma,
        )
    })
}

/// A Q-ensemble, its target copy and its optimiser.
pub struct Critic {
    /// Online parameters ψ.
    pub vs: nn::VarStore,
    /// The online network.
    pub net: QEnsemble,
    /// Target parameters ψ̄.
    pub target_vs: nn::VarStore,
    /// The target network.
    pub target: QEnsemble,
    opt: nn::Optimizer,
    update: TargetUpdate,
    steps: u64,
    shape: CriticShape,
}

/// Network shape of a critic.
#[derive(Debug, Clone, PartialEq)]
pub struct CriticShape {
    /// Input width (the encoder's).
    pub input: i64,
    /// Number of actions.
    pub n_actions: i64,
    /// Hidden sizes.
    pub hidden: Hidden,
    /// Ensemble members.
    pub members: usize,
}

impl Critic {
    /// A fresh critic with Adam(`lr`), target initialised to the online weights.
    pub fn new(shape: &CriticShape, lr: f64, update: TargetUpdate, device: Device) -> Result<Self> {
        let vs = nn::VarStore::new(device);
        let net = QEnsemble::new(
            &(vs.root() / "critic"),
            shape.input,
            &shape.hidden,
            shape.n_actions,
            shape.members,
        );
        let mut target_vs = nn::VarStore::new(device);
        let target = QEnsemble::new(
            &(target_vs.root() / "critic"),
            shape.input,
            &shape.hidden,
            shape.n_actions,
            shape.members,
        );
        target_vs.copy(&vs)?;
        target_vs.freeze();
        let opt = nn::Adam::default().build(&vs, lr)?;
        Ok(Critic {
            vs,
            net,
            target_vs,
            target,
            opt,
            update,
            steps: 0,
            shape: shape.clone(),
        })
    }

    /// A critic with the weights of `from` (online and target), a fresh optimiser and its
    /// own target rule: the O2O hand-over.
    pub fn handed_over(from: &Critic, lr: f64, update: TargetUpdate) -> Result<Self> {
        let mut c = Critic::new(&from.shape, lr, update, from.vs.device())?;
        c.vs.copy(&from.vs)?;
        c.target_vs.copy(&from.target_vs)?;
        Ok(c)
    }

    /// The network shape.
    pub fn shape(&self) -> &CriticShape {
        &self.shape
    }

    /// The online and target stores, as checkpoint entries `critic` and `target`.
    pub fn stores(&self) -> Vec<(&'static str, &nn::VarStore)> {
        vec![("critic", &self.vs), ("target", &self.target_vs)]
    }

    /// The same, mutable, for loading.
    pub fn stores_mut(&mut self) -> Vec<(&'static str, &mut nn::VarStore)> {
        vec![("critic", &mut self.vs), ("target", &mut self.target_vs)]
    }

    /// Takes an optimiser step on `loss`, then updates the target.
    pub fn step(&mut self, loss: &Tensor) {
        self.opt.backward_step(loss);
        self.steps += 1;
        match self.update {
            TargetUpdate::Polyak { tau } => polyak(&self.target_vs, &self.vs, tau),
            TargetUpdate::Hard { every } => {
                if self.steps.is_multiple_of(every) {
                    polyak(&self.target_vs, &self.vs, 1.0);
                }
            }
        }
    }

    /// Q of the data actions for every member, `[K, B]`.
    pub fn q_data(&self, q_all: &Tensor, action: &Tensor) -> Tensor {
        at_actions(q_all, action)
    }
}

/// The double-Q target (paper eq. 5, discrete): `y = r + γ(1 − d)·Q̄(s′, argmax_a′ Q(s′, a′))`,
/// with the argmax taken on the online network's (ensemble-mean) values `next_online`
/// `[B, A]` and the value read from each target member `next_target` `[K, B, A]`.
/// Returns `[K, B]`; no gradient flows through it.
pub fn double_q_target(
    next_online: &Tensor,
    next_target: &Tensor,
    reward: &Tensor,
    terminal: &Tensor,
    gamma: f64,
) -> Tensor {
    tch::no_grad(|| {
        reward.unsqueeze(0) + double_q_bootstrap(next_online, next_target, terminal, gamma)
    })
}

/// The part of [`double_q_target`] after the reward, `γ(1 − d)·Q̄(s′, argmax_a′ Q(s′, a′))`.
fn double_q_bootstrap(
    next_online: &Tensor,
    next_target: &Tensor,
    terminal: &Tensor,
    gamma: f64,
) -> Tensor {
    let k = next_target.size()[0];
    let best = next_online.argmax(-1, false);
    let idx = best.unsqueeze(0).unsqueeze(-1).expand([k, -1, 1], false);
    let v = next_target.gather(2, &idx, false).squeeze_dim(-1);
    (1.0 - terminal.unsqueeze(0)) * gamma * v
}

/// A one-element tensor as f64.
pub(crate) fn scalar(t: &Tensor) -> f64 {
    t.to_kind(Kind::Double).double_value(&[])
}

/// A one-element tensor as f64 (for the protocol's statistics).
pub fn scalar_of(t: &Tensor) -> f64 {
    scalar(t)
}

/// Common range checks of learning rates, batch sizes and discounts.
pub(crate) fn check_common(lr: f64, batch: usize, gamma: f64) -> Result<()> {
    if !(lr > 0.0 && lr.is_finite()) {
        return Err(RlError::Config(format!("learning rate {lr} must be > 0")));
    }
    if batch == 0 {
        return Err(RlError::Config("batch size must be ≥ 1".into()));
    }
    if !(0.0..1.0).contains(&gamma) {
        return Err(RlError::Config(format!("gamma {gamma} must be in [0, 1)")));
    }
    Ok(())
}
