//! K discrete PBRL victims in one batched network (the [`super::Pbrl`] of each member:
//! Bai et al., 2022, paper eq. 13–14): K victims × M ensemble members as one
//! [`BatchedCritic`] of K·M members (one `baddbmm` per layer), victim k's members at rows
//! k·M … (k + 1)·M − 1, initialised as the K = 1 agent's ensemble from victim k's own torch
//! seed, with one fused Adam ([`super::batched_adam::FusedAdam`]: element-wise, so each
//! victim's Adam state is its own).
//!
//! Victim k's loss is the one its K = 1 run has: the constant terms come from the same
//! [`super::pbrl::pbrl_terms`] text as the unbatched agent's (its own ensemble's mean,
//! uncertainty and greedy actions, nothing read across victims), and the loss from the same
//! [`IftTerms::parts_of`], averaged over the victim's `[M, N]` ([`Reduce::PerLearner`]) as
//! the unbatched agent's [`Reduce::All`] averages its one `[M, N]`. The optimiser steps on
//! Σ_k L_k, so victim k's gradients are its own (see [`super::batched`]). A victim among K
//! is bit-identical to its K = 1 batched run; against the unbatched [`super::Pbrl`] (same
//! seed, so the same initial weights bit for bit, and the same mini-batches) it differs by
//! a `baddbmm` against an `nn::Linear` and the fused Adam against libtorch's: measured in
//! `batched_pbrl_tests.rs` as at most 1.1e-6 relative on the loss, TD and OOD terms over
//! 40 steps (32-32, M = 10, one thread); the test holds it under 1e-5.

use tch::{Device, Tensor};

use super::batched::{BatchedCritic, Values, metrics};
use super::pbrl::pbrl_terms;
use super::{CriticLoss, CriticShape, IftExtra, IftTerms, PbrlConfig, UpdateMetrics};
use crate::Result;
use crate::replay::Batch;

/// K discrete PBRL victims, each an ensemble of `cfg.members` Q-networks.
pub struct PbrlBatch {
    cfg: PbrlConfig,
    critic: BatchedCritic,
}

impl PbrlBatch {
    /// One victim per torch seed in `seeds`, its M members drawn in turn from that seed's
    /// stream (as [`super::Pbrl::new`] after `tch::manual_seed(seed)`).
    pub fn new(
        cfg: &PbrlConfig,
        input: i64,
        n_actions: i64,
        seeds: &[i64],
        device: Device,
    ) -> Result<Self> {
        cfg.check()?;
        let shape = CriticShape {
            input,
            n_actions,
            hidden: cfg.hidden.clone(),
            members: cfg.members,
        };
        Ok(PbrlBatch {
            cfg: cfg.clone(),
            critic: BatchedCritic::of_shape(&shape, seeds, cfg.learning_rate, cfg.target, device)?,
        })
    }

    /// Declares one-hot inputs ([`BatchedCritic::with_one_hot_inputs`]).
    pub fn with_one_hot_inputs(mut self, one_hot: bool) -> Self {
        self.critic = self.critic.with_one_hot_inputs(one_hot);
        self
    }

    /// Eq. 13's constant terms of every victim on its own rows (`obs`, `next_obs`
    /// `[K, N, in]`, `terminal` `[K, N]`) whose ensemble-mean online Q is `q_mean`
    /// `[K, N, A]`, laid out per member (`[K·M, N]`) for [`IftTerms::parts_of`].
    fn terms(
        &self,
        v: &Values<'_>,
        q_mean: &Tensor,
        obs: &Tensor,
        next_obs: &Tensor,
        terminal: &Tensor,
    ) -> IftTerms {
        let c = &self.critic;
        let m = c.ensemble();
        let (boot, actions, targets) = tch::no_grad(|| {
            // [K·M, N, A] → [K, M, N, A]: each victim's ensemble on its own axis.
            let split = |t: Tensor| {
                let s = t.size();
                t.reshape([-1, m, s[1], s[2]])
            };
            pbrl_terms(
                &self.cfg,
                &v.q_mean(next_obs),
                &split(v.target_q(next_obs)),
                q_mean,
                &split(v.target_q(obs)),
                terminal,
            )
        });
        let flat = |t: Tensor| {
            let n = t.size()[2];
            t.reshape([-1, n])
        };
        IftTerms {
            boot: flat(boot),
            extra: IftExtra::Ood {
                actions: c.rows(&actions),
                targets: flat(targets),
            },
        }
    }

    /// Every victim's PBRL critic loss (eq. 13) on its own rows of `b` (stacked, see
    /// [`super::batched::stack`]), `[K]`: the unbatched agent's `critic_loss` per victim.
    pub fn critic_loss(&self, b: &Batch) -> CriticLoss {
        let c = &self.critic;
        let v = c.values_of(&b.obs);
        let q_all = v.q(&b.obs);
        let q_mean = tch::no_grad(|| c.mean_of(&q_all.detach()));
        let terms = self.terms(&v, &q_mean, &b.obs, &b.next_obs, &b.terminal);
        terms.parts_of(&q_all, &c.rows(&b.action), &c.rows(&b.reward), c.reduce())
    }

    /// One gradient step of every victim; metrics per victim.
    pub fn update(&mut self, b: &Batch) -> Result<Vec<UpdateMetrics>> {
        let loss = self.critic_loss(b);
        let m = metrics(&loss)?;
        self.critic.step(&loss.total)?;
        Ok(m)
    }

    /// The batched critic (the online phase takes it over, ensembles and all, as the
    /// unbatched DoubleDQN takes the PBRL critic).
    pub fn critic(&self) -> &BatchedCritic {
        &self.critic
    }

    /// Every victim's constant loss terms on its own rows (`obs`, `next_obs` `[K, N, in]`,
    /// `terminal` `[K, N]`), as [`PbrlBatch::critic_loss`] builds them for a mini-batch (one
    /// text: the inner problem is the training loss); pass them to [`IftTerms::parts_of`]
    /// with [`BatchedCritic::q`], [`BatchedCritic::rows`] of the actions and rewards and
    /// [`BatchedCritic::reduce`].
    pub fn ift_terms(&self, obs: &Tensor, next_obs: &Tensor, terminal: &Tensor) -> IftTerms {
        tch::no_grad(|| {
            let v = self.critic.values_of(obs);
            let q_mean = v.q_mean(obs);
            self.terms(&v, &q_mean, obs, next_obs, terminal)
        })
    }
}

#[cfg(test)]
#[path = "batched_pbrl_tests.rs"]
mod tests;
