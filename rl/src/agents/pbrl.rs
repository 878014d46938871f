//! PBRL (Bai et al., 2022; paper eq. 13–14), adapted to discrete actions:
//!
//! - an ensemble of K Q-networks, each with its own target; the uncertainty is
//!   E(s,a) = std_i Q̄_i(s,a) over the target members;
//! - the policy is greedy in the ensemble-mean Q (as discrete CQL's is, paper 3.1), so
//!   "a′ ∼ π_θ(s′)" is a* = argmax_a′ mean_i Q_i(s′,a′) and "a ∼ π_θ(s)" in the OOD term
//!   is the greedy action at a data state;
//! - member i regresses on y_i = r + γ(1 − d)·[Q̄_i(s′,a*) − β_in·E(s′,a*)] (eq. 13, first
//!   line), and on the OOD pseudo-target Q̄_i(s,a_π) − β_ood·E(s,a_π) at the greedy action
//!   (eq. 13, second line).

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn};

use super::{
    Critic, CriticLoss, CriticShape, DiscreteAgent, IftExtra, IftTerms, Reduce, TargetUpdate,
    UpdateMetrics, check_common,
};
use crate::nets::Hidden;
use crate::replay::Batch;
use crate::{Result, RlError};

/// PBRL settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PbrlConfig {
    /// Hidden layers of each member: 256-256 (paper, section 6.4).
    pub hidden: Hidden,
    /// Ensemble members K: 10 (Bai et al., 2022).
    pub members: usize,
    /// Adam learning rate: 3e-4 (CORL).
    pub learning_rate: f64,
    /// Mini-batch size: 32 (as CQL).
    pub batch_size: usize,
    /// Discount γ: 0.99.
    pub gamma: f64,
    /// Uncertainty weight in the TD target, β_in: 0.01 (Bai et al., 2022).
    pub beta_in: f64,
    /// Uncertainty weight of the OOD pseudo-target, β_ood: 1.0; Bai et al. anneal it from
    /// 5.0 to 0.2 on D4RL, a constant in that range is this tool's simplification.
    pub beta_ood: f64,
    /// Target rule: Polyak τ = 0.005.
    pub target: TargetUpdate,
}

impl Default for PbrlConfig {
    fn default() -> Self {
        PbrlConfig {
            hidden: Hidden::default(),
            members: 10,
            learning_rate: 3e-4,
            batch_size: 32,
            gamma: 0.99,
            beta_in: 0.01,
            beta_ood: 1.0,
            target: TargetUpdate::default(),
        }
    }
}

impl PbrlConfig {
    /// Range checks.
    pub fn check(&self) -> Result<()> {
        check_common(self.learning_rate, self.batch_size, self.gamma)?;
        self.hidden.check()?;
        self.target.check()?;
        if !(2..=64).contains(&self.members) {
            return Err(RlError::Config(format!(
                "PBRL needs 2..=64 ensemble members, got {}",
                self.members
            )));
        }
        for (name, b) in [("beta_in", self.beta_in), ("beta_ood", self.beta_ood)] {
            if !(b >= 0.0 && b.is_finite()) {
                return Err(RlError::Config(format!("PBRL {name} {b} must be ≥ 0")));
            }
        }
        Ok(())
    }
}

/// A discrete PBRL agent.
pub struct Pbrl {
    cfg: PbrlConfig,
    critic: Critic,
}

impl Pbrl {
    /// A fresh agent.
    pub fn new(cfg: &PbrlConfig, input: i64, n_actions: i64, device: Device) -> Result<Self> {
        cfg.check()?;
        let shape = CriticShape {
            input,
            n_actions,
            hidden: cfg.hidden.clone(),
            members: cfg.members,
        };
        Ok(Pbrl {
            cfg: cfg.clone(),
            critic: Critic::new(&shape, cfg.learning_rate, cfg.target, device)?,
        })
    }
}

/// Population standard deviation over the ensemble axis −3 of `[.., M, N, A]`: `[.., N, A]`.
fn ensemble_std(q: &Tensor) -> Tensor {
    let mean = q.mean_dim(-3, true, Kind::Float);
    (q - mean).square().mean_dim(-3, false, Kind::Float).sqrt()
}

/// Values at `action` `[.., N]` of every member of `q` `[.., M, N, A]`: `[.., M, N]`.
fn at(q: &Tensor, action: &Tensor) -> Tensor {
    let mut shape = q.size();
    if let Some(last) = shape.last_mut() {
        *last = 1;
    }
    q.gather(
        -1,
        &action
            .unsqueeze(-2)
            .unsqueeze(-1)
            .expand(shape.as_slice(), false),
        false,
    )
    .squeeze_dim(-1)
}

/// Values of `u` `[.., N, A]` at `action` `[.., N]`, with a unit ensemble axis: `[.., 1, N]`.
fn at_one(u: &Tensor, action: &Tensor) -> Tensor {
    u.gather(-1, &action.unsqueeze(-1), false)
        .squeeze_dim(-1)
        .unsqueeze(-2)
}

/// PBRL's constant critic terms (eq. 13) of one learner or of K learners at once (any
/// leading axes `..`), the one text [`Pbrl`] and the batched
/// [`super::batched_pbrl::PbrlBatch`] share:
///
/// - `next_mean` `[.., N, A]`: the ensemble-mean online Q at s′ (a* is its argmax);
/// - `target_next`, `target_obs` `[.., M, N, A]`: every target member at s′ and at s;
/// - `q_mean` `[.., N, A]`: the ensemble-mean online Q at s (the greedy a_π);
/// - `terminal` `[.., N]`.
///
/// Returns the uncertainty-penalised bootstrap γ(1 − d)·[Q̄_i(s′,a*) − β_in·E(s′,a*)]
/// `[.., M, N]`, the greedy actions `[.., N]` and the OOD pseudo-targets
/// Q̄_i(s,a_π) − β_ood·E(s,a_π) `[.., M, N]`; no gradient.
pub(super) fn pbrl_terms(
    cfg: &PbrlConfig,
    next_mean: &Tensor,
    target_next: &Tensor,
    q_mean: &Tensor,
    target_obs: &Tensor,
    terminal: &Tensor,
) -> (Tensor, Tensor, Tensor) {
    tch::no_grad(|| {
        let a_next = next_mean.argmax(-1, false);
        let u_next = at_one(&ensemble_std(target_next), &a_next);
        let boot = (1.0 - terminal.unsqueeze(-2))
            * cfg.gamma
            * (at(target_next, &a_next) - u_next * cfg.beta_in);
        let actions = q_mean.argmax(-1, false);
        let u = at_one(&ensemble_std(target_obs), &actions);
        let targets = at(target_obs, &actions) - u * cfg.beta_ood;
        (boot, actions, targets)
    })
}

impl Pbrl {
    /// PBRL's critic terms (eq. 13, [`pbrl_terms`]) on rows `obs` whose ensemble-mean
    /// online Q is `q_mean` `[N, A]`.
    fn terms(
        &self,
        q_mean: &Tensor,
        obs: &Tensor,
        next_obs: &Tensor,
        terminal: &Tensor,
    ) -> IftTerms {
        let c = &self.critic;
        let (boot, actions, targets) = tch::no_grad(|| {
            pbrl_terms(
                &self.cfg,
                &c.net.mean(next_obs),
                &c.target.all(next_obs),
                q_mean,
                &c.target.all(obs),
                terminal,
            )
        });
        IftTerms {
            boot,
            extra: IftExtra::Ood { actions, targets },
        }
    }
}

impl DiscreteAgent for Pbrl {
    fn name(&self) -> &'static str {
        "pbrl"
    }

    fn update(&mut self, b: &Batch) -> Result<UpdateMetrics> {
        let loss = self.critic_loss(b);
        let m = loss.metrics();
        self.critic.step(&loss.total);
        Ok(m)
    }

    fn critic_loss(&self, b: &Batch) -> CriticLoss {
        let q_all = self.critic.net.all(&b.obs);
        let q_mean = tch::no_grad(|| q_all.detach().mean_dim(0, false, Kind::Float));
        let terms = self.terms(&q_mean, &b.obs, &b.next_obs, &b.terminal);
        terms.parts_of(&q_all, &b.action, &b.reward, Reduce::All)
    }

    fn critic(&self) -> &Critic {
        &self.critic
    }

    fn ift_terms(&self, obs: &Tensor, next_obs: &Tensor, terminal: &Tensor) -> Option<IftTerms> {
        let q_mean = tch::no_grad(|| self.critic.net.mean(obs));
        Some(self.terms(&q_mean, obs, next_obs, terminal))
    }

    fn stores(&self) -> Vec<(&'static str, &nn::VarStore)> {
        self.critic.stores()
    }

    fn stores_mut(&mut self) -> Vec<(&'static str, &mut nn::VarStore)> {
        self.critic.stores_mut()
    }
}
