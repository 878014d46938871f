//! K discrete BRAC victims in one batched network (the [`super::Brac`] of each member:
//! Wu et al., 2019, paper eq. 11–12): critic, actor π_θ and behaviour policy π_b are each
//! a [`BatchedMlp`] of K members with their own fused Adam ([`FusedAdam`]).
//!
//! Member k's critic loss is the one a K = 1 run has, through the same
//! [`IftTerms::parts_of`] text ([`Reduce::PerMember`]) with the value-penalised soft
//! bootstrap of eq. 12; its actor loss is eq. 12's second line on its own rows; its
//! behaviour cloning (cross-entropy on the data actions, BRAC's pre-training of π_b) runs
//! on its own mini-batches. Every loss is a per-member mean and the optimiser steps on
//! their sum, so member k's gradients are its own (see [`super::batched`]). A member
//! among K is bit-identical to its K = 1 batched run (`batched_tests.rs`); against the
//! unbatched [`super::Brac`] it differs by a `baddbmm` against an `nn::Linear` and the
//! fused Adam against libtorch's, measured in the same tests.

use tch::{Device, Kind, Tensor, nn};

use super::batched::{BatchedCritic, metrics};
use super::batched_adam::{Follow, FusedAdam};
use super::brac::BracConfig;
use super::{CriticLoss, IftExtra, IftTerms, Reduce, UpdateMetrics};
use crate::nets::BatchedMlp;
use crate::replay::Batch;
use crate::seed::derive;
use crate::{Result, RlError};

/// A batched softmax policy (actor or behaviour policy) with its Adam.
struct Policy {
    vs: nn::VarStore,
    net: BatchedMlp,
    opt: FusedAdam,
    /// Never written ([`Follow::Keep`]): the fused pass takes one target per parameter.
    no_target: Vec<Tensor>,
}

impl Policy {
    fn new(
        name: &str,
        (input, n_actions): (i64, i64),
        cfg: &BracConfig,
        seeds: &[i64],
        device: Device,
    ) -> Self {
        let vs = nn::VarStore::new(device);
        let k = seeds.len() as i64;
        let net = BatchedMlp::new(&(vs.root() / name), k, input, &cfg.hidden, n_actions);
        for (i, &s) in seeds.iter().enumerate() {
            // The member's own stream, named per network (the K = 1 agent draws its three
            // networks in turn from one seed; a batched member cannot, and need not).
            net.init_member(i as i64, derive(s as u64, name) as i64);
        }
        let opt = FusedAdam::new(&net.params(), cfg.actor_learning_rate);
        let no_target = net.params().iter().map(|p| p.zeros_like()).collect();
        Policy {
            vs,
            net,
            opt,
            no_target,
        }
    }

    /// One Adam step on Σ_k `losses[k]`.
    fn step(&mut self, losses: &Tensor) -> Result<()> {
        let params = self.net.params();
        let grads = Tensor::f_run_backward(&[losses.sum(losses.kind())], &params, false, false)?;
        let targets: Vec<&Tensor> = self.no_target.iter().collect();
        self.opt.step(&params, &grads, &targets, Follow::Keep)
    }
}

/// K discrete BRAC victims.
pub struct BracBatch {
    cfg: BracConfig,
    critic: BatchedCritic,
    actor: Policy,
    behavior: Policy,
}

impl BracBatch {
    /// One member per torch seed in `seeds` (critic from the seed itself, actor and
    /// behaviour policy from streams derived from it).
    pub fn new(
        cfg: &BracConfig,
        input: i64,
        n_actions: i64,
        seeds: &[i64],
        device: Device,
    ) -> Result<Self> {
        cfg.check()?;
        let critic = BatchedCritic::new(
            input,
            n_actions,
            &cfg.hidden,
            seeds,
            cfg.learning_rate,
            cfg.target,
            device,
        )?;
        Ok(BracBatch {
            actor: Policy::new("actor", (input, n_actions), cfg, seeds, device),
            behavior: Policy::new("behavior", (input, n_actions), cfg, seeds, device),
            cfg: cfg.clone(),
            critic,
        })
    }

    /// Declares one-hot inputs ([`BatchedCritic::with_one_hot_inputs`]), for the critic and
    /// both policies.
    pub fn with_one_hot_inputs(mut self, one_hot: bool) -> Self {
        self.critic = self.critic.with_one_hot_inputs(one_hot);
        self
    }

    /// Behaviour cloning of π_b before offline training (BRAC's pre-training; the K = 1
    /// agent's `prepare`): `cfg.bc_steps` steps, each on the stacked mini-batches
    /// `sample()` draws from every member's own stream.
    pub fn prepare(&mut self, sample: &mut dyn FnMut() -> Result<Batch>) -> Result<()> {
        for _ in 0..self.cfg.bc_steps {
            let b = sample()?;
            let log_b = self
                .behavior
                .net
                .forward_inputs(&b.obs, self.critic.one_hot_inputs())
                .log_softmax(-1, Kind::Float);
            let nll = -log_b
                .gather(2, &b.action.unsqueeze(-1), false)
                .squeeze_dim(-1);
            self.behavior.step(&nll.mean_dim(-1, false, Kind::Float))?;
        }
        Ok(())
    }

    /// KL(π_θ(·|s) ‖ π_b(·|s)) per member and row `[K, B]`, and log π_θ `[K, B, A]`.
    fn kl(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let one_hot = self.critic.one_hot_inputs();
        let log_p = self
            .actor
            .net
            .forward_inputs(obs, one_hot)
            .log_softmax(-1, Kind::Float);
        let log_b = tch::no_grad(|| {
            self.behavior
                .net
                .forward_inputs(obs, one_hot)
                .log_softmax(-1, Kind::Float)
        });
        let kl = (log_p.exp() * (&log_p - log_b)).sum_dim_intlist(
            [-1i64].as_slice(),
            false,
            Kind::Float,
        );
        (kl, log_p)
    }

    /// Eq. 12's bootstrap γ(1 − d)·V̄(s′), V̄(s′) = Σ_a′ π_θ(a′|s′)·Q̄(s′,a′) − α·D_s′, per
    /// member `[K, B]`, without gradient.
    fn terms(&self, next_obs: &Tensor, terminal: &Tensor) -> IftTerms {
        let boot = tch::no_grad(|| {
            let (kl_next, log_p_next) = self.kl(next_obs);
            let q_next = self.critic.target_q(next_obs);
            let v =
                (log_p_next.exp() * q_next).sum_dim_intlist([-1i64].as_slice(), false, Kind::Float)
                    - kl_next * self.cfg.alpha;
            (1.0 - terminal) * self.cfg.gamma * v
        });
        IftTerms {
            boot,
            extra: IftExtra::None,
        }
    }

    /// Every member's critic loss (eq. 11 with eq. 12's target) on its own rows of `b`
    /// (stacked, see [`super::batched::stack`]).
    pub fn critic_loss(&self, b: &Batch) -> CriticLoss {
        self.terms(&b.next_obs, &b.terminal).parts_of(
            &self.critic.q(&b.obs),
            &b.action,
            &b.reward,
            Reduce::PerMember,
        )
    }

    /// One step of every member: the critic, then the actor against the updated critic
    /// (eq. 12, second line), as the K = 1 agent's `update`.
    pub fn update(&mut self, b: &Batch) -> Result<Vec<UpdateMetrics>> {
        let loss = self.critic_loss(b);
        let mut m = metrics(&loss)?;
        self.critic.step(&loss.total)?;
        let q = tch::no_grad(|| self.critic.q(&b.obs));
        let (kl, log_p) = self.kl(&b.obs);
        let actor = (&kl * self.cfg.alpha
            - (log_p.exp() * q).sum_dim_intlist([-1i64].as_slice(), false, Kind::Float))
        .mean_dim(-1, false, Kind::Float);
        let per = |t: &Tensor| -> Result<Vec<f64>> {
            Ok(Vec::<f64>::try_from(
                t.detach().to_kind(Kind::Double).to_device(Device::Cpu),
            )?)
        };
        let (a, r) = (per(&actor)?, per(&kl.mean_dim(-1, false, Kind::Float))?);
        if a.len() != m.len() || r.len() != m.len() {
            return Err(RlError::Config("BRAC batch: member counts differ".into()));
        }
        for (k, mk) in m.iter_mut().enumerate() {
            mk.actor_loss = a[k];
            mk.regularizer = r[k];
        }
        self.actor.step(&actor)?;
        Ok(m)
    }

    /// Every member's constant loss terms on its own rows (`next_obs` `[K, N, in]`,
    /// `terminal` `[K, N]`), as [`BracBatch::critic_loss`] builds them for a mini-batch
    /// (one text: the inner problem is the training loss); pass them to
    /// [`IftTerms::parts_of`] with [`BatchedCritic::q`] and [`Reduce::PerMember`].
    pub fn ift_terms(&self, next_obs: &Tensor, terminal: &Tensor) -> IftTerms {
        tch::no_grad(|| self.terms(next_obs, terminal))
    }

    /// The batched critic (the online phase takes it over).
    pub fn critic(&self) -> &BatchedCritic {
        &self.critic
    }

    /// Member `k`'s greedy action scores on its observations `[B, in]` → `[B, A]`: the
    /// actor's logits (the agent acts by argmax_a π_θ(a|s)).
    pub fn policy_member(&self, k: i64, obs: &Tensor) -> Tensor {
        tch::no_grad(|| self.actor.net.forward_member(k, obs))
    }

    /// The actor's and the behaviour policy's variable stores, named as the K = 1 agent's
    /// checkpoint names them (`actor`, `behavior`).
    pub fn policy_stores(&self) -> [(&'static str, &nn::VarStore); 2] {
        [("actor", &self.actor.vs), ("behavior", &self.behavior.vs)]
    }
}

#[cfg(test)]
#[path = "batched_brac_tests.rs"]
mod tests;
