//! K victims in one batched network (DESIGN.md, "Batched victims"): discrete CQL and
//! DoubleDQN whose critic is a [`BatchedMlp`] of K members, each with its own seed, its
//! own mini-batches (from its own dataset) and its own Adam state.
//!
//! - **Ensembles.** A learner may own M ensemble members (PBRL's M = 10, and the DoubleDQN
//!   that takes its critic over): the network then holds K·M members, learner k's at rows
//!   k·M … (k + 1)·M − 1, every one of them fed learner k's rows ([`BatchedCritic::rows`]);
//!   learner k acts and bootstraps by the mean over its own M, as the unbatched
//!   [`crate::nets::QEnsemble`] does. M = 1 (CQL, BRAC) runs the ops it ran before.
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

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor, nn};

use super::batched_adam::{Follow, FusedAdam};
use super::{
    CqlConfig, CriticLoss, CriticShape, DoubleDqnConfig, IftExtra, IftTerms, Reduce, TargetUpdate,
    UpdateMetrics,
};
use crate::nets::{BatchedMlp, Hidden};
use crate::replay::{Batch, Replay};
use crate::seed::derive;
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
    /// Ensemble members M per learner.
    ensemble: i64,
    /// Whether every input is a one-hot row ([`BatchedCritic::with_one_hot_inputs`]).
    one_hot: bool,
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
        let shape = CriticShape {
            input,
            n_actions,
            hidden: hidden.clone(),
            members: 1,
        };
        Self::of_shape(&shape, seeds, lr, update, device)
    }

    /// One learner per seed of `seeds`, each an ensemble of `shape.members` (M) members
    /// initialised as the K = 1 [`super::Critic`] of that shape after
    /// `tch::manual_seed(seed)` (its `q0 … q{M−1}` drawn in turn from that one stream),
    /// Adam(`lr`), targets equal to the online weights.
    pub fn of_shape(
        shape: &CriticShape,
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
        if !(1..=64).contains(&shape.members) {
            return Err(RlError::Config(format!(
                "ensemble members {} must be in 1..=64",
                shape.members
            )));
        }
        let (input, n_actions, hidden) = (shape.input, shape.n_actions, &shape.hidden);
        let m = shape.members as i64;
        let km = seeds.len() as i64 * m;
        let vs = nn::VarStore::new(device);
        let net = BatchedMlp::new(&(vs.root() / "critic"), km, input, hidden, n_actions);
        for (i, &s) in seeds.iter().enumerate() {
            net.init_members(i as i64 * m, m, s);
        }
        let mut target_vs = nn::VarStore::new(device);
        let target = BatchedMlp::new(&(target_vs.root() / "critic"), km, input, hidden, n_actions);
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
            ensemble: m,
            one_hot: false,
        })
    }

    /// Declares that every input this critic sees is a one-hot row (a Discrete observation
    /// space, [`crate::nets::Encoder::is_one_hot`]; FrozenLake's 16 states). A batch of B
    /// rows over `in` < B states is then evaluated as its rows times the network's values
    /// at the `in` basis vectors ([`BatchedMlp::basis_table`]): the same function, on `in`
    /// rows instead of B (16 instead of 32 at the paper's batch, half the products of every
    /// forward and of the backward). Values and gradients differ from the row-wise forward
    /// by float rounding only (the backward sums a state's rows before the product instead
    /// of after): `tests.rs` bounds it. A member's results still do not depend on K.
    pub fn with_one_hot_inputs(mut self, one_hot: bool) -> Self {
        self.one_hot = one_hot;
        self
    }

    /// Whether inputs are taken as one-hot rows.
    pub fn one_hot_inputs(&self) -> bool {
        self.one_hot
    }

    /// The online and target networks' values for one loss on mini-batches of `rows` rows
    /// per learner: with one-hot inputs over fewer states than rows, each network's
    /// [`BatchedMlp::basis_table`] computed once here (the online one with its gradient)
    /// and read by every term of the loss; otherwise the row-wise forward per call. The
    /// values are the same bits either way a term reads them.
    pub fn values_for(&self, rows: i64) -> Values<'_> {
        let table = self.one_hot && rows > self.input;
        Values {
            critic: self,
            online: table.then(|| self.net.basis_table()),
            target: table.then(|| tch::no_grad(|| self.target.basis_table())),
        }
    }

    /// [`BatchedCritic::values_for`] the rows of `obs` `[K, B, in]`.
    pub fn values_of(&self, obs: &Tensor) -> Values<'_> {
        self.values_for(obs.size().get(1).copied().unwrap_or(0))
    }

    /// The same weights (online and target), a fresh optimiser and its own target rule:
    /// the O2O hand-over (Algorithm 1, line 10) of every member at once.
    pub fn handed_over(from: &BatchedCritic, lr: f64, update: TargetUpdate) -> Result<Self> {
        let k = from.net.members();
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
            ensemble: from.ensemble,
            one_hot: from.one_hot,
        };
        c.vs.copy(&from.vs)?;
        target_vs.copy(&from.target_vs)?;
        target_vs.freeze();
        c.target_vs = target_vs;
        Ok(c)
    }

    /// Learners K.
    pub fn members(&self) -> i64 {
        self.net.members() / self.ensemble
    }

    /// Ensemble members M per learner (1 but for PBRL's).
    pub fn ensemble(&self) -> i64 {
        self.ensemble
    }

    /// Every learner's tensor `[K, …]` once per ensemble member, `[K·M, …]` (learner k's
    /// rows for its members k·M … (k + 1)·M − 1); the tensor itself when M = 1.
    pub fn rows(&self, t: &Tensor) -> Tensor {
        let m = self.ensemble;
        if m == 1 {
            return t.shallow_clone();
        }
        let mut size = t.size();
        size.insert(1, m);
        let mut flat = t.size();
        flat[0] *= m;
        t.unsqueeze(1)
            .expand(size.as_slice(), false)
            .reshape(flat.as_slice())
    }

    /// Every learner's ensemble mean of member values `q` `[K·M, B, A]`: `[K, B, A]`.
    pub fn mean_of(&self, q: &Tensor) -> Tensor {
        let m = self.ensemble;
        if m == 1 {
            return q.shallow_clone();
        }
        let s = q.size();
        q.reshape([-1, m, s[1], s[2]]).mean_dim(1, false, q.kind())
    }

    /// How a loss of every member `[K·M, N]` averages into one per learner:
    /// [`Reduce::PerMember`] for M = 1, [`Reduce::PerLearner`] otherwise.
    pub fn reduce(&self) -> Reduce {
        match self.ensemble {
            1 => Reduce::PerMember,
            m => Reduce::PerLearner { members: m },
        }
    }

    /// Q-values of every member on its learner's observations: `[K, B, in]` →
    /// `[K·M, B, A]`.
    pub fn q(&self, obs: &Tensor) -> Tensor {
        self.values_of(obs).q(obs)
    }

    /// Every learner's ensemble-mean Q-values (what it acts by): `[K, B, in]` → `[K, B, A]`.
    pub fn q_mean(&self, obs: &Tensor) -> Tensor {
        self.values_of(obs).q_mean(obs)
    }

    /// Target Q-values of every member on its learner's observations: `[K·M, B, A]`.
    pub fn target_q(&self, obs: &Tensor) -> Tensor {
        self.values_of(obs).target_q(obs)
    }

    /// Learner `k` alone on its inputs `[B, in]` → `[B, A]`: its ensemble-mean Q (as
    /// [`crate::nets::QEnsemble::mean`] stacks and averages it), reading only its own members'
    /// weights, so the same for any K.
    pub fn q_learner(&self, k: i64, xs: &Tensor) -> Tensor {
        let m = self.ensemble;
        if m == 1 {
            return self.net.forward_member(k, xs);
        }
        let qs: Vec<Tensor> = (0..m)
            .map(|i| self.net.forward_member(k * m + i, xs))
            .collect();
        Tensor::stack(&qs, 0).mean_dim(0, false, Kind::Float)
    }

    /// The double-Q bootstrap γ(1 − d)·Q̄_i(s′, argmax_a′ mean_j Q_j(s′, a′)) of every member
    /// on its learner's rows (the argmax over its learner's ensemble mean), `[K·M, B]`,
    /// without gradient (paper eq. 5).
    pub fn double_q_boot(&self, next_obs: &Tensor, terminal: &Tensor, gamma: f64) -> Tensor {
        tch::no_grad(|| {
            self.values_of(next_obs)
                .double_q_boot(next_obs, terminal, gamma)
        })
    }

    /// Every learner's loss on its own rows of `b` (stacked, see [`stack`]): the double-Q
    /// bootstrap to this critic's target and `extra` (CQL's regulariser or none), through
    /// the one [`IftTerms::parts_of`] text per learner ([`BatchedCritic::reduce`]).
    pub fn member_losses(&self, b: &Batch, gamma: f64, extra: IftExtra) -> CriticLoss {
        let v = self.values_of(&b.obs);
        let terms = IftTerms {
            boot: v.double_q_boot(&b.next_obs, &b.terminal, gamma),
            extra,
        };
        terms.parts_of(
            &v.q(&b.obs),
            &self.rows(&b.action),
            &self.rows(&b.reward),
            self.reduce(),
        )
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

/// One loss's view of a [`BatchedCritic`]'s networks ([`BatchedCritic::values_for`]).
pub struct Values<'a> {
    critic: &'a BatchedCritic,
    online: Option<Tensor>,
    target: Option<Tensor>,
}

impl Values<'_> {
    fn of(&self, net: &BatchedMlp, table: &Option<Tensor>, obs: &Tensor) -> Tensor {
        let x = self.critic.rows(obs);
        match table {
            Some(t) => x.matmul(t),
            None => net.forward(&x),
        }
    }

    /// Every member's Q-values on its learner's observations `[K, B, in]`: `[K·M, B, A]`.
    pub fn q(&self, obs: &Tensor) -> Tensor {
        self.of(&self.critic.net, &self.online, obs)
    }

    /// Every learner's ensemble-mean Q-values: `[K, B, A]`.
    pub fn q_mean(&self, obs: &Tensor) -> Tensor {
        self.critic.mean_of(&self.q(obs))
    }

    /// Every member's target Q-values: `[K·M, B, A]`.
    pub fn target_q(&self, obs: &Tensor) -> Tensor {
        self.of(&self.critic.target, &self.target, obs)
    }

    /// [`BatchedCritic::double_q_boot`] from these values.
    pub fn double_q_boot(&self, next_obs: &Tensor, terminal: &Tensor, gamma: f64) -> Tensor {
        let c = self.critic;
        tch::no_grad(|| {
            let best = c.rows(&self.q_mean(next_obs).argmax(-1, false));
            let v = self
                .target_q(next_obs)
                .gather(2, &best.unsqueeze(-1), false)
                .squeeze_dim(-1);
            (1.0 - c.rows(terminal)) * gamma * v
        })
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

/// One mini-batch per member, each drawn from that member's own replay with its own stream
/// (as its K = 1 run draws it), stacked by [`stack`].
pub fn sample_stacked<'a>(
    draws: impl IntoIterator<Item = (&'a Replay, &'a mut ChaCha8Rng)>,
    batch: usize,
    device: Device,
) -> Result<Batch> {
    let b: Vec<Batch> = draws
        .into_iter()
        .map(|(replay, rng)| replay.sample(batch, rng, device))
        .collect();
    stack(&b)
}

/// A sampler of stacked mini-batches whose member k draws from `replays[k]` with its own
/// stream `derive(seeds[k], stream)` (the streams a batched BRAC's `prepare` reads, one
/// per member, as the K = 1 run's `prepare` reads its own).
pub fn stream_sampler<'a>(
    replays: Vec<&'a Replay>,
    seeds: &[u64],
    stream: &str,
    batch: usize,
    device: Device,
) -> impl FnMut() -> Result<Batch> + 'a {
    let mut rngs: Vec<ChaCha8Rng> = seeds
        .iter()
        .map(|&s| ChaCha8Rng::seed_from_u64(derive(s, stream)))
        .collect();
    move || sample_stacked(replays.iter().copied().zip(rngs.iter_mut()), batch, device)
}

/// A `[K]` tensor as one f64 per member (read on the CPU, outside the graph).
pub(super) fn per_member(t: &Tensor) -> Result<Vec<f64>> {
    Ok(Vec::<f64>::try_from(
        t.detach().to_kind(Kind::Double).to_device(Device::Cpu),
    )?)
}

/// Per-member metrics of one batched step.
pub(super) fn metrics(loss: &CriticLoss) -> Result<Vec<UpdateMetrics>> {
    let v = per_member;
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

    /// Declares one-hot inputs ([`BatchedCritic::with_one_hot_inputs`]).
    pub fn with_one_hot_inputs(mut self, one_hot: bool) -> Self {
        self.critic = self.critic.with_one_hot_inputs(one_hot);
        self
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
