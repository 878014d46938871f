//! K victims in one batched network (DESIGN.md, "Batched victims"): discrete CQL and
//! DoubleDQN whose critic is a [`BatchedMlp`] of K members, each with its own seed, its
//! own mini-batches (from its own dataset) and its own Adam state.
//!
//! - **Loss.** Member k's loss is the one its K = 1 run has, through the same
//!   [`IftTerms::parts_of`] text with [`Reduce::PerMember`]; the optimiser steps on
//!   Σ_k L_k, whose gradient for member k's weights is ∂L_k/∂ψ_k exactly (the sum's
//!   derivative is 1 per term, and no term reads another member's weights).
//! - **Adam.** tch 0.26 reaches libtorch's C++ `torch::optim::Adam` only (no `_foreach_`
//!   or `_fused_adam_` bindings), whose ~7 passes per tensor and temporaries cost ~45 % of
//!   a K = 16 step; [`FusedAdam`] does Adam and the target update in one pass per
//!   `[K, …]` tensor. Adam's update is element-wise with one step count, so it is member
//!   k's own Adam: the same math as K separate optimisers.
//! - **Targets.** Polyak averaging is element-wise too, in the same pass.
//!
//! The test in `tests.rs` checks that a member's loss curve and weights are bit-identical
//! at K = 1 and among K = 3 on CPU.

use tch::{Device, Kind, Tensor, nn};

use super::batched_adam::{Follow, FusedAdam};
use super::{
    CqlConfig, CriticLoss, DoubleDqnConfig, IftExtra, IftTerms, Reduce, TargetUpdate, UpdateMetrics,
};
use crate::nets::{BatchedMlp, Hidden};
use crate::replay::Batch;
use crate::{Result, RlError};

/// K members' discrete critics (online and target) in one batched network, with one Adam.
pub struct BatchedCritic {
    /// Online parameters ψ_1 … ψ_K.
    pub vs: nn::VarStore,
    /// The online network.
    pub net: BatchedMlp,
    /// Target parameters.
    pub target_vs: nn::VarStore,
    /// The target network.
    pub target: BatchedMlp,
    opt: FusedAdam,
    update: TargetUpdate,
    steps: u64,
    input: i64,
    n_actions: i64,
    hidden: Hidden,
}

impl BatchedCritic {
    /// One member per seed of `seeds` (each member initialised as a K = 1 critic after
    /// `tch::manual_seed(seed)`), Adam(`lr`), targets equal to the online weights.
    pub fn new(
        input: i64,
        n_actions: i64,
        hidden: &Hidden,
        seeds: &[i64],
        lr: f64,
        update: TargetUpdate,
        device: Device,
    ) -> Result<Self> {
        if seeds.is_empty() || seeds.len() > 4096 {
            return Err(RlError::Config(format!(
                "batched members {} must be in 1..=4096",
                seeds.len()
            )));
        }
        let k = seeds.len() as i64;
        let vs = nn::VarStore::new(device);
        let net = BatchedMlp::new(&(vs.root() / "critic"), k, input, hidden, n_actions);
        for (i, &s) in seeds.iter().enumerate() {
            net.init_member(i as i64, s);
        }
        let mut target_vs = nn::VarStore::new(device);
        let target = BatchedMlp::new(&(target_vs.root() / "critic"), k, input, hidden, n_actions);
        target_vs.copy(&vs)?;
        target_vs.freeze();
        let opt = FusedAdam::new(&net.params(), lr);
        Ok(BatchedCritic {
            vs,
            net,
            target_vs,
            target,
            opt,
            update,
            steps: 0,
            input,
            n_actions,
            hidden: hidden.clone(),
        })
    }

    /// The same weights (online and target), a fresh optimiser and its own target rule:
    /// the O2O hand-over (Algorithm 1, line 10) of every member at once.
    pub fn handed_over(from: &BatchedCritic, lr: f64, update: TargetUpdate) -> Result<Self> {
        let k = from.members();
        let device = from.vs.device();
        let vs = nn::VarStore::new(device);
        let net = BatchedMlp::new(
            &(vs.root() / "critic"),
            k,
            from.input,
            &from.hidden,
            from.n_actions,
        );
        let mut target_vs = nn::VarStore::new(device);
        let target = BatchedMlp::new(
            &(target_vs.root() / "critic"),
            k,
            from.input,
            &from.hidden,
            from.n_actions,
        );
        let mut c = BatchedCritic {
            opt: FusedAdam::new(&net.params(), lr),
            vs,
            net,
            target_vs: nn::VarStore::new(device),
            target,
            update,
            steps: 0,
            input: from.input,
            n_actions: from.n_actions,
            hidden: from.hidden.clone(),
        };
        c.vs.copy(&from.vs)?;
        target_vs.copy(&from.target_vs)?;
        target_vs.freeze();
        c.target_vs = target_vs;
        Ok(c)
    }

    /// Members K.
    pub fn members(&self) -> i64 {
        self.net.members()
    }

    /// Q-values of every member on its own observations: `[K, B, in]` → `[K, B, A]`.
    pub fn q(&self, obs: &Tensor) -> Tensor {
        self.net.forward(obs)
    }

    /// The double-Q bootstrap γ(1 − d)·Q̄_k(s′, argmax_a′ Q_k(s′, a′)) of every member on its
    /// own rows, `[K, B]`, without gradient (paper eq. 5).
    pub fn double_q_boot(&self, next_obs: &Tensor, terminal: &Tensor, gamma: f64) -> Tensor {
        tch::no_grad(|| {
            let best = self.net.forward(next_obs).argmax(-1, false);
            let v = self
                .target
                .forward(next_obs)
                .gather(2, &best.unsqueeze(-1), false)
                .squeeze_dim(-1);
            (1.0 - terminal) * gamma * v
        })
    }

    /// Every member's loss on its own rows of `b` (stacked, see [`stack`]): the double-Q
    /// bootstrap to this critic's target and `extra` (CQL's regulariser or none), through
    /// the one [`IftTerms::parts_of`] text per member ([`Reduce::PerMember`]).
    pub fn member_losses(&self, b: &Batch, gamma: f64, extra: IftExtra) -> CriticLoss {
        let terms = IftTerms {
            boot: self.double_q_boot(&b.next_obs, &b.terminal, gamma),
            extra,
        };
        terms.parts_of(&self.q(&b.obs), &b.action, &b.reward, Reduce::PerMember)
    }

    /// One gradient step of every member on [`BatchedCritic::member_losses`]; metrics
    /// per member.
    pub fn update(&mut self, b: &Batch, gamma: f64, extra: IftExtra) -> Result<Vec<UpdateMetrics>> {
        let loss = self.member_losses(b, gamma, extra);
        let m = metrics(&loss)?;
        self.step(&loss.total)?;
        Ok(m)
    }

    /// Steps Adam on Σ_k L_k (`losses` `[K]`), then the targets, in one pass per tensor
    /// ([`FusedAdam`]).
    pub fn step(&mut self, losses: &Tensor) -> Result<()> {
        let params = self.net.params();
        let grads = Tensor::f_run_backward(&[losses.sum(losses.kind())], &params, false, false)?;
        self.steps += 1;
        let follow = match self.update {
            TargetUpdate::Polyak { tau } if tau >= 1.0 => Follow::Copy,
            TargetUpdate::Polyak { tau } => Follow::Polyak(tau as f32),
            TargetUpdate::Hard { every } if self.steps.is_multiple_of(every) => Follow::Copy,
            TargetUpdate::Hard { .. } => Follow::Keep,
        };
        self.opt
            .step(&params, &grads, &self.target.params(), follow)
    }
}

/// Per-batch tensors of K members stacked on a new leading axis: `obs` `[K, B, in]`,
/// `action`, `reward`, `terminal` `[K, B]`. Every member's batch must have the same size.
pub fn stack(batches: &[Batch]) -> Result<Batch> {
    let b0 = batches
        .first()
        .ok_or_else(|| RlError::Config("no member batches to stack".into()))?;
    if batches.iter().any(|b| b.len() != b0.len()) {
        return Err(RlError::Config(
            "member batches must have the same number of rows".into(),
        ));
    }
    let cat = |f: &dyn Fn(&Batch) -> &Tensor| {
        Tensor::stack(&batches.iter().map(f).collect::<Vec<_>>(), 0)
    };
    Ok(Batch {
        obs: cat(&|b| &b.obs),
        action: cat(&|b| &b.action),
        reward: cat(&|b| &b.reward),
        next_obs: cat(&|b| &b.next_obs),
        terminal: cat(&|b| &b.terminal),
    })
}

/// Per-member metrics of one batched step.
pub(super) fn metrics(loss: &CriticLoss) -> Result<Vec<UpdateMetrics>> {
    let v = |t: &Tensor| -> Result<Vec<f64>> {
        Ok(Vec::<f64>::try_from(
            t.to_kind(Kind::Double).to_device(Device::Cpu),
        )?)
    };
    let total = v(&loss.total)?;
    let td = v(&loss.td)?;
    let reg = match &loss.regularizer {
        Some(r) => v(r)?,
        None => vec![f64::NAN; total.len()],
    };
    Ok((0..total.len())
        .map(|k| UpdateMetrics {
            loss: total[k],
            td_loss: td[k],
            regularizer: reg[k],
            actor_loss: f64::NAN,
        })
        .collect())
}

/// K discrete CQL victims (the [`super::Cql`] of each member, batched).
pub struct CqlBatch {
    cfg: CqlConfig,
    critic: BatchedCritic,
}

impl CqlBatch {
    /// One member per torch seed in `seeds`.
    pub fn new(
        cfg: &CqlConfig,
        input: i64,
        n_actions: i64,
        seeds: &[i64],
        device: Device,
    ) -> Result<Self> {
        cfg.check()?;
        Ok(CqlBatch {
            cfg: cfg.clone(),
            critic: BatchedCritic::new(
                input,
                n_actions,
                &cfg.hidden,
                seeds,
                cfg.learning_rate,
                cfg.target,
                device,
            )?,
        })
    }

    fn extra(&self) -> IftExtra {
        IftExtra::Cql {
            alpha: self.cfg.alpha,
            smoothing: self.cfg.label_smoothing,
        }
    }

    /// Every member's CQL loss (eq. 4) on its own rows of `b` (stacked, see [`stack`]).
    pub fn critic_loss(&self, b: &Batch) -> CriticLoss {
        self.critic.member_losses(b, self.cfg.gamma, self.extra())
    }

    /// One gradient step of every member; metrics per member.
    pub fn update(&mut self, b: &Batch) -> Result<Vec<UpdateMetrics>> {
        let extra = self.extra();
        self.critic.update(b, self.cfg.gamma, extra)
    }

    /// The batched critic.
    pub fn critic(&self) -> &BatchedCritic {
        &self.critic
    }

    /// Every member's constant loss terms on its own rows (`next_obs` `[K, N, in]`,
    /// `terminal` `[K, N]`) for a poisoner's batched hypergradient: the double-Q bootstrap
    /// and λ·R that [`CqlBatch::critic_loss`] builds for a mini-batch (one text: the
    /// inner problem is the training loss).
    pub fn ift_terms(&self, next_obs: &Tensor, terminal: &Tensor) -> IftTerms {
        IftTerms {
            boot: self
                .critic
                .double_q_boot(next_obs, terminal, self.cfg.gamma),
            extra: self.extra(),
        }
    }
}

/// K online DoubleDQN learners (the [`super::DoubleDqn`] of each member, batched).
pub struct DoubleDqnBatch {
    cfg: DoubleDqnConfig,
    critic: BatchedCritic,
}

impl DoubleDqnBatch {
    /// Starts every member from its offline critic and target (Algorithm 1, line 10).
    pub fn from_offline(cfg: &DoubleDqnConfig, offline: &CqlBatch) -> Result<Self> {
        Self::from_critic(cfg, &offline.critic)
    }

    /// Starts every member from an offline learner's critic and target (CQL's or BRAC's;
    /// Algorithm 1, line 10).
    pub fn from_critic(cfg: &DoubleDqnConfig, critic: &BatchedCritic) -> Result<Self> {
        cfg.check()?;
        Ok(DoubleDqnBatch {
            cfg: cfg.clone(),
            critic: BatchedCritic::handed_over(critic, cfg.learning_rate, cfg.target)?,
        })
    }

    /// Every member's squared TD error to its double-Q target.
    pub fn critic_loss(&self, b: &Batch) -> CriticLoss {
        self.critic.member_losses(b, self.cfg.gamma, IftExtra::None)
    }

    /// One gradient step of every member; metrics per member.
    pub fn update(&mut self, b: &Batch) -> Result<Vec<UpdateMetrics>> {
        self.critic.update(b, self.cfg.gamma, IftExtra::None)
    }

    /// The batched critic.
    pub fn critic(&self) -> &BatchedCritic {
        &self.critic
    }
}

#[cfg(test)]
#[path = "batched_tests.rs"]
mod tests;
