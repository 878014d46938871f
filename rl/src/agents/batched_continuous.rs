//! K continuous victims in one batched network (DESIGN.md, "Batched victims"): CQL(H)
//! offline and SAC online, member k being the [`super::continuous`] agent of its own seed.
//!
//! - **Networks.** The twin critic is one [`BatchedMlp`] of K·C members over `concat(s, a)`
//!   (learner k's C critics at rows k·C … (k + 1)·C − 1, each fed learner k's rows, as the
//!   discrete ensembles of [`super::batched`]); the target likewise; the actor one
//!   [`BatchedMlp`] of K members whose last layer holds the mean and the log-std heads side
//!   by side (`[μ | log σ]`, 2d outputs), so that one `baddbmm` per layer serves both; log α_T
//!   and CQL's log α are `[K]` parameters. R_CQL's 3n importance samples of all K learners run
//!   in one forward.
//! - **Loss.** Per member the unbatched loss (eq. 4–5 and SAC's eq. 1–3, with d3rlpy's
//!   details as `continuous.rs` lists them): TD summed over the critics, the conservative
//!   term `α·w·(gap_j − τ)`, the Lagrange step on α before the critic step, SAC's actor and
//!   temperature steps after it. The optimiser steps on Σ_k L_k, whose gradient for member
//!   k's weights is ∂L_k/∂ψ_k (no term reads another member's weights).
//! - **Adam.** [`FusedAdam`] per network (element-wise, so member k's own Adam); the critic's
//!   pass also moves the target (Polyak, Algorithm 1 line 7).
//! - **Noise.** The unbatched agents draw their actor noise and uniform samples from
//!   libtorch's global generator, which K members cannot share without each member's draws
//!   depending on the others. Here member k draws from its own ChaCha8 stream
//!   ([`MemberStreams`]; normals by Box–Muller), so its run is the same alone and among K,
//!   bit for bit on CPU (tested). A K = 1 batch fed libtorch's generator instead
//!   ([`Noise`] is a parameter of the step) follows the unbatched agent to rounding
//!   (tested): the math is the same, the products' blocking and Adam's rounding are not.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor, nn};

use super::UpdateMetrics;
use super::batched::per_member;
use super::batched_adam::{Follow, FusedAdam};
use super::continuous::{
    ActorCritic, ContinuousAgent, ContinuousCql, ContinuousCqlConfig, ContinuousShape, LOG_STD_MAX,
    LOG_STD_MIN, SacConfig, squashed, uniform_log_density,
};
use crate::nets::{BatchedMlp, Gemm};
use crate::replay::Batch;
use crate::{Result, RlError};

/// The random numbers a batched continuous step draws: blocks `[K, …]`, member k's block
/// from member k's source.
pub trait Noise {
    /// Standard-normal draws of `shape` (`shape[0]` = K).
    fn normal(&mut self, shape: &[i64], device: Device) -> Tensor;
    /// Uniform draws on [0, 1) of `shape`.
    fn uniform(&mut self, shape: &[i64], device: Device) -> Tensor;
}

/// Each member's own ChaCha8 stream: member k's numbers depend on its seed alone, never on
/// K or on the other members.
#[derive(Default, Clone)]
pub struct MemberStreams {
    rngs: Vec<ChaCha8Rng>,
}

impl MemberStreams {
    /// One stream per seed.
    pub fn new(seeds: &[u64]) -> Self {
        MemberStreams {
            rngs: seeds
                .iter()
                .map(|&s| ChaCha8Rng::seed_from_u64(s))
                .collect(),
        }
    }

    /// Members.
    pub fn len(&self) -> usize {
        self.rngs.len()
    }

    /// No members.
    pub fn is_empty(&self) -> bool {
        self.rngs.is_empty()
    }

    fn fill(
        &mut self,
        shape: &[i64],
        device: Device,
        draw: impl Fn(&mut ChaCha8Rng, &mut [f32]),
    ) -> Tensor {
        let per = shape[1..].iter().product::<i64>().max(0) as usize;
        let mut v = vec![0f32; per * self.rngs.len()];
        if per > 0 {
            for (rng, block) in self.rngs.iter_mut().zip(v.chunks_mut(per)) {
                draw(rng, block);
            }
        }
        let mut shape = shape.to_vec();
        if let Some(k) = shape.first_mut() {
            *k = self.rngs.len() as i64;
        }
        Tensor::from_slice(&v)
            .view(shape.as_slice())
            .to_device(device)
    }
}

impl Noise for MemberStreams {
    /// Box & Muller (1958): `√(−2 ln u₁)·(cos 2πu₂, sin 2πu₂)` for u₁ ∈ (0, 1], u₂ ∈ [0, 1),
    /// both values of a pair used in turn, in f64 then rounded to f32.
    fn normal(&mut self, shape: &[i64], device: Device) -> Tensor {
        self.fill(shape, device, |rng, block| {
            for pair in block.chunks_mut(2) {
                let u1 = 1.0 - rng.random::<f64>();
                let u2 = rng.random::<f64>();
                let r = (-2.0 * u1.ln()).sqrt();
                let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
                pair[0] = (r * c) as f32;
                if let Some(second) = pair.get_mut(1) {
                    *second = (r * s) as f32;
                }
            }
        })
    }

    fn uniform(&mut self, shape: &[i64], device: Device) -> Tensor {
        self.fill(shape, device, |rng, block| {
            for x in block {
                *x = rng.random::<f32>();
            }
        })
    }
}

/// libtorch's global generator, as the unbatched agents draw (the K = 1 comparison with
/// them in the tests).
pub struct TorchGlobal;

impl Noise for TorchGlobal {
    fn normal(&mut self, shape: &[i64], device: Device) -> Tensor {
        Tensor::randn(shape, (Kind::Float, device))
    }

    fn uniform(&mut self, shape: &[i64], device: Device) -> Tensor {
        Tensor::rand(shape, (Kind::Float, device))
    }
}

/// Σ over the last axis of `t` `[K, n]`, `[K]`, as one product per member with a ones
/// vector (`bmm`, whose CPU kernel runs each member alone): libtorch's reductions take
/// another accumulation order when their output is a single element, so a `sum_dim` at
/// K = 1 rounds otherwise than the same row among K (seen: an actor loss one ulp apart).
/// The gradient, the ones vector times the upstream gradient, is exact.
fn row_sum(t: &Tensor) -> Tensor {
    let (k, n) = (t.size()[0], t.size()[1]);
    t.unsqueeze(1)
        .bmm(&Tensor::ones([k, n, 1], (t.kind(), t.device())))
        .view([k])
}

/// The mean over the last axis of `t` `[K, n]` ([`row_sum`] / n).
fn row_mean(t: &Tensor) -> Tensor {
    let n = t.size()[1];
    row_sum(t) / n as f64
}

/// Per-member TD loss summed over the critics, `Σ_j mean_n (Q_j − y)²` `[K]`, of critic
/// values `q` `[K, C, B]` against targets `y` `[K, B]`.
fn td(q: &Tensor, y: &Tensor) -> Tensor {
    let (k, c, b) = (q.size()[0], q.size()[1], q.size()[2]);
    let per_critic = row_mean(&(q - y.unsqueeze(1)).square().reshape([k * c, b]));
    row_sum(&per_critic.view([k, c]))
}

/// `f(agent, streams)` with the agent's own streams (`noise(agent)`), taken out for the
/// call and put back; a member with `keep[k] == true` gets its stream back as it was
/// before the call (its blocks of the draws are made and thrown away). An empty `keep`
/// keeps none.
fn own_noise<A, R>(
    agent: &mut A,
    noise: fn(&mut A) -> &mut MemberStreams,
    keep: &[bool],
    f: impl FnOnce(&mut A, &mut dyn Noise) -> R,
) -> R {
    let mut streams = std::mem::take(noise(agent));
    let before = keep.contains(&true).then(|| streams.clone());
    let out = f(agent, &mut streams);
    if let Some(before) = before {
        for ((rng, old), &k) in streams.rngs.iter_mut().zip(before.rngs).zip(keep) {
            if k {
                *rng = old;
            }
        }
    }
    *noise(agent) = streams;
    out
}

/// K members' actors, twin critics, targets and temperatures, with their optimisers (the
/// batched [`ActorCritic`]).
pub struct BatchedActorCritic {
    shape: ContinuousShape,
    k: i64,
    critic_vs: nn::VarStore,
    critic: BatchedMlp,
    target_vs: nn::VarStore,
    target: BatchedMlp,
    actor_vs: nn::VarStore,
    actor: BatchedMlp,
    temp_vs: nn::VarStore,
    log_temp: Tensor,
    critic_opt: FusedAdam,
    actor_opt: FusedAdam,
    temp_opt: Option<FusedAdam>,
    tau: f64,
}

impl BatchedActorCritic {
    /// Zero networks for `k` members, optimisers at `(critic, actor, temperature)` rates
    /// (a temperature rate of 0 keeps α_T fixed); [`BatchedActorCritic::set_member`] fills
    /// them.
    fn zeros(
        shape: &ContinuousShape,
        k: i64,
        rates: (f64, f64, f64),
        tau: f64,
        device: Device,
    ) -> Self {
        let c = shape.critics as i64;
        let critic_net = |vs: &nn::VarStore| {
            BatchedMlp::new(
                &(vs.root() / "critic"),
                k * c,
                shape.obs + shape.act,
                &shape.critic_hidden,
                1,
            )
            .with_gemm(Gemm::OneDnn)
        };
        let critic_vs = nn::VarStore::new(device);
        let critic = critic_net(&critic_vs);
        let mut target_vs = nn::VarStore::new(device);
        let target = critic_net(&target_vs);
        target_vs.freeze();
        let actor_vs = nn::VarStore::new(device);
        let actor = BatchedMlp::new(
            &(actor_vs.root() / "actor"),
            k,
            shape.obs,
            &shape.actor_hidden,
            2 * shape.act,
        )
        .with_gemm(Gemm::OneDnn);
        let temp_vs = nn::VarStore::new(device);
        let log_temp = temp_vs.root().zeros("log_temp", &[k]);
        let (critic_lr, actor_lr, temp_lr) = rates;
        BatchedActorCritic {
            critic_opt: FusedAdam::new(&critic.params(), critic_lr),
            actor_opt: FusedAdam::new(&actor.params(), actor_lr),
            temp_opt: (temp_lr > 0.0).then(|| FusedAdam::new(&[&log_temp], temp_lr)),
            shape: shape.clone(),
            k,
            critic_vs,
            critic,
            target_vs,
            target,
            actor_vs,
            actor,
            temp_vs,
            log_temp,
            tau,
        }
    }

    /// Pairs (member `k`'s slice of a batched variable in nn::Linear's layout, the
    /// unbatched agent's variable) over every network: critics, targets, actor (its last
    /// layer split into the `mu` and `log_std` heads) and log α_T.
    fn pairs(&self, k: i64, ac: &ActorCritic) -> Result<Vec<(Tensor, Tensor)>> {
        let c = self.shape.critics as i64;
        let d = self.shape.act;
        let mut out = Vec::new();
        let var = |vs: &nn::VarStore, name: &str| -> Result<Tensor> {
            vs.variables().remove(name).ok_or_else(|| {
                RlError::Config(format!("the unbatched agent has no variable {name}"))
            })
        };
        let as_linear =
            |w: &Tensor, b: &Tensor, row: i64| (w.get(row).tr(), b.get(row).squeeze_dim(0));
        for (net, vs) in [(&self.critic, &ac.critic_vs), (&self.target, &ac.target_vs)] {
            let params = net.params();
            for j in 0..c {
                for (i, wb) in params.chunks(2).enumerate() {
                    let (w, b) = as_linear(wb[0], wb[1], k * c + j);
                    out.push((w, var(vs, &format!("critic.q{j}.l{i}.weight"))?));
                    out.push((b, var(vs, &format!("critic.q{j}.l{i}.bias"))?));
                }
            }
        }
        let params = self.actor.params();
        let last = params.len() / 2 - 1;
        for (i, wb) in params.chunks(2).enumerate() {
            let (w, b) = as_linear(wb[0], wb[1], k);
            if i < last {
                out.push((w, var(&ac.actor_vs, &format!("actor.l{i}.weight"))?));
                out.push((b, var(&ac.actor_vs, &format!("actor.l{i}.bias"))?));
            } else {
                for (head, at) in [("mu", 0), ("log_std", d)] {
                    out.push((
                        w.narrow(0, at, d),
                        var(&ac.actor_vs, &format!("actor.{head}.weight"))?,
                    ));
                    out.push((
                        b.narrow(0, at, d),
                        var(&ac.actor_vs, &format!("actor.{head}.bias"))?,
                    ));
                }
            }
        }
        out.push((self.log_temp.narrow(0, k, 1), var(&ac.temp_vs, "log_temp")?));
        Ok(out)
    }

    /// Member `k` ← the unbatched `ac`'s θ, ψ, ψ̄ and α_T.
    fn set_member(&self, k: i64, ac: &ActorCritic) -> Result<()> {
        tch::no_grad(|| -> Result<()> {
            for (mut mine, theirs) in self.pairs(k, ac)? {
                mine.copy_(&theirs.to_device(mine.device()));
            }
            Ok(())
        })
    }

    /// The unbatched `ac` ← member `k`'s networks and α_T (checkpoints, tests).
    fn member_into(&self, k: i64, ac: &ActorCritic) -> Result<()> {
        tch::no_grad(|| -> Result<()> {
            for (mine, mut theirs) in self.pairs(k, ac)? {
                theirs.copy_(&mine.to_device(theirs.device()));
            }
            Ok(())
        })
    }

    /// Copies θ, ψ, ψ̄ and α_T from `from`, all members.
    fn copy_from(&mut self, from: &BatchedActorCritic) -> Result<()> {
        self.critic_vs.copy(&from.critic_vs)?;
        self.target_vs.copy(&from.target_vs)?;
        self.actor_vs.copy(&from.actor_vs)?;
        self.temp_vs.copy(&from.temp_vs)?;
        Ok(())
    }

    /// Members K.
    pub fn members(&self) -> i64 {
        self.k
    }

    /// The network shapes (one member's).
    pub fn shape(&self) -> &ContinuousShape {
        &self.shape
    }

    /// The variable stores in the batched layout (`[K·C, …]` critics, `[K, …]` actor and
    /// α_T), by file stem, as [`ActorCritic::stores`] names them.
    pub fn stores(&self) -> Vec<(&'static str, &nn::VarStore)> {
        vec![
            ("critic", &self.critic_vs),
            ("target", &self.target_vs),
            ("actor", &self.actor_vs),
            ("temperature", &self.temp_vs),
        ]
    }

    /// Every member's α_T.
    pub fn temperatures(&self) -> Result<Vec<f64>> {
        per_member(&self.log_temp.exp())
    }

    /// Q of each member's C critics of `net` at `(obs [K, B, o], act [K, B, d])`: `[K, C, B]`.
    fn q(&self, net: &BatchedMlp, obs: &Tensor, act: &Tensor) -> Tensor {
        let x = Tensor::cat(&[obs, act], -1);
        let (k, b, w) = (self.k, x.size()[1], x.size()[2]);
        let c = self.shape.critics as i64;
        let x = x
            .unsqueeze(1)
            .expand([k, c, b, w], false)
            .reshape([k * c, b, w]);
        net.forward(&x).view([k, c, b])
    }

    /// Q for N actions per state: `obs [K, B, o]`, `act [K, B, N, d]` → `[K, C, B, N]`.
    fn q_many(&self, net: &BatchedMlp, obs: &Tensor, act: &Tensor) -> Tensor {
        let (k, b, n) = (self.k, act.size()[1], act.size()[2]);
        let o = obs
            .unsqueeze(2)
            .expand([k, b, n, self.shape.obs], false)
            .reshape([k, b * n, self.shape.obs]);
        let a = act.reshape([k, b * n, self.shape.act]);
        self.q(net, &o, &a).view([k, -1, b, n])
    }

    /// Mean and clamped log-std of each member's pre-squash Gaussian, `[K, B, d]` each.
    fn gaussian(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let h = self.actor.forward(obs);
        let d = self.shape.act;
        (
            h.narrow(-1, 0, d),
            h.narrow(-1, d, d).clamp(LOG_STD_MIN, LOG_STD_MAX),
        )
    }

    /// Each member's policy mode `tanh μ(s)`, `obs [K, B, o]` → `[K, B, d]` (evaluation).
    pub fn mode(&self, obs: &Tensor) -> Tensor {
        self.gaussian(obs).0.tanh()
    }

    /// `n` reparameterised samples per state and their log densities:
    /// `([K, B, n, d], [K, B, n])` ([`squashed`], as [`super::continuous::Actor::sample`]).
    pub fn sample(&self, obs: &Tensor, n: i64, noise: &mut dyn Noise) -> (Tensor, Tensor) {
        let (mu, log_std) = self.gaussian(obs);
        let (k, b, d) = (self.k, mu.size()[1], self.shape.act);
        let mu = mu.unsqueeze(2).expand([k, b, n, d], false);
        let log_std = log_std.unsqueeze(2).expand([k, b, n, d], false);
        let eps = noise.normal(&[k, b, n, d], mu.device());
        squashed(&mu, &log_std, &eps)
    }

    /// Critic step on Σ_k L_k, then Polyak ψ̄ ← ψ̄ + τ(ψ − ψ̄) in the same pass.
    fn critic_step(&mut self, loss: &Tensor) -> Result<()> {
        let params = self.critic.params();
        let grads = Tensor::run_backward(&[loss], &params, false, false);
        self.critic_opt.step(
            &params,
            &grads,
            &self.target.params(),
            Follow::Polyak(self.tau as f32),
        )
    }

    /// SAC's actor and temperature steps (eq. 2–3) on each member's states; returns the
    /// members' actor losses. Target entropy −|A| (SAC-v2, d3rlpy).
    fn actor_step(&mut self, obs: &Tensor, noise: &mut dyn Noise) -> Result<Vec<f64>> {
        let (a, log_prob) = self.sample(obs, 1, noise);
        let (a, log_prob) = (a.squeeze_dim(2), log_prob.squeeze_dim(2));
        let kind = log_prob.kind();
        let temp = self.log_temp.exp().detach().unsqueeze(1);
        let q = self.q(&self.critic, obs, &a).min_dim(1, false).0;
        let loss = row_mean(&(&log_prob * &temp - q));
        let values = per_member(&loss)?;
        let params = self.actor.params();
        let grads = Tensor::run_backward(&[loss.sum(kind)], &params, false, false);
        self.actor_opt.step_alone(&params, &grads)?;
        if let Some(opt) = self.temp_opt.as_mut() {
            let target = -(self.shape.act as f64);
            // −mean_n α_T(log π + target) with its gradient −α_T·mean_n(log π + target).
            let t_loss = -(self.log_temp.exp() * row_mean(&(log_prob.detach() + target))).sum(kind);
            let g = Tensor::run_backward(&[t_loss], &[&self.log_temp], false, false);
            opt.step_alone(&[&self.log_temp], &g)?;
        }
        Ok(values)
    }

    /// Checks that `b` holds K members' batches.
    fn check(&self, b: &Batch) -> Result<()> {
        let s = b.obs.size();
        if s.len() != 3 || s[0] != self.k || s[2] != self.shape.obs {
            return Err(RlError::Config(format!(
                "a batched continuous step of {} members over {} observation columns got a batch shaped {s:?}",
                self.k, self.shape.obs
            )));
        }
        Ok(())
    }
}

/// K continuous CQL(H) victims (the [`ContinuousCql`] of each member, batched).
pub struct CqlHBatch {
    cfg: ContinuousCqlConfig,
    ac: BatchedActorCritic,
    alpha_vs: nn::VarStore,
    log_alpha: Tensor,
    alpha_opt: Option<FusedAdam>,
    noise: MemberStreams,
}

impl CqlHBatch {
    /// Member k starts as the [`ContinuousCql`] built after `tch::manual_seed(seeds[k])`
    /// (reseeds tch's global generator) and draws its noise from the stream
    /// `noise_seeds[k]`.
    pub fn new(
        cfg: &ContinuousCqlConfig,
        obs: i64,
        act: i64,
        seeds: &[i64],
        noise_seeds: &[u64],
        device: Device,
    ) -> Result<Self> {
        cfg.check()?;
        if seeds.is_empty() || seeds.len() != noise_seeds.len() {
            return Err(RlError::Config(format!(
                "a batch needs one seed and one noise stream per member (got {} and {})",
                seeds.len(),
                noise_seeds.len()
            )));
        }
        let k = seeds.len() as i64;
        let shape = ContinuousShape {
            obs,
            act,
            critic_hidden: cfg.critic_hidden.clone(),
            actor_hidden: cfg.actor_hidden.clone(),
            critics: cfg.critics,
        };
        let ac = BatchedActorCritic::zeros(
            &shape,
            k,
            (
                cfg.critic_learning_rate,
                cfg.actor_learning_rate,
                cfg.temp_learning_rate,
            ),
            cfg.tau,
            device,
        );
        for (i, &seed) in seeds.iter().enumerate() {
            tch::manual_seed(seed);
            let single = ContinuousCql::new(cfg, obs, act, device)?;
            ac.set_member(i as i64, single.actor_critic())?;
        }
        let alpha_vs = nn::VarStore::new(device);
        let log_alpha =
            alpha_vs
                .root()
                .var("log_alpha", &[k], nn::Init::Const(cfg.initial_alpha.ln()));
        let alpha_opt = (cfg.alpha_learning_rate > 0.0)
            .then(|| FusedAdam::new(&[&log_alpha], cfg.alpha_learning_rate));
        Ok(CqlHBatch {
            cfg: cfg.clone(),
            ac,
            alpha_vs,
            log_alpha,
            alpha_opt,
            noise: MemberStreams::new(noise_seeds),
        })
    }

    /// The networks.
    pub fn actor_critic(&self) -> &BatchedActorCritic {
        &self.ac
    }

    /// The batched variable stores ([`BatchedActorCritic::stores`] and `alpha`).
    pub fn stores(&self) -> Vec<(&'static str, &nn::VarStore)> {
        let mut s = self.ac.stores();
        s.push(("alpha", &self.alpha_vs));
        s
    }

    /// The clipped Lagrange multipliers α_k = exp(log α_k) ∈ [0, 1e6] (d3rlpy's clip), `[K]`.
    fn alpha(&self) -> Tensor {
        self.log_alpha.exp().clamp(0.0, 1e6).detach()
    }

    /// Every member's α.
    pub fn alphas(&self) -> Result<Vec<f64>> {
        per_member(&self.alpha())
    }

    /// The unbatched agent `into` ← member `k` (its networks, α_T and α).
    pub fn member_into(&self, k: i64, into: &ContinuousCql) -> Result<()> {
        self.ac.member_into(k, into.actor_critic())?;
        let mut alpha = log_alpha_of(into)?;
        tch::no_grad(|| alpha.copy_(&self.log_alpha.narrow(0, k, 1).to_device(alpha.device())));
        Ok(())
    }

    /// Member `k` ← the unbatched agent `from` (a K = 1 checkpoint loaded into it).
    pub fn set_member(&self, k: i64, from: &ContinuousCql) -> Result<()> {
        self.ac.set_member(k, from.actor_critic())?;
        let alpha = log_alpha_of(from)?;
        let mut mine = self.log_alpha.narrow(0, k, 1);
        tch::no_grad(|| mine.copy_(&alpha.to_device(mine.device())));
        Ok(())
    }

    /// One gradient step of every member on its own rows `b` (`[K, B, …]`, [`super::batched::stack`]),
    /// with the members' own noise streams.
    pub fn update(&mut self, b: &Batch) -> Result<Vec<UpdateMetrics>> {
        own_noise(self, |a| &mut a.noise, &[], |a, n| a.update_with(b, n))
    }

    /// [`CqlHBatch::update`] drawing from `noise` (the draws in the unbatched update's
    /// order: policy samples at s, at s′, the uniform samples, then the actor's).
    pub fn update_with(&mut self, b: &Batch, noise: &mut dyn Noise) -> Result<Vec<UpdateMetrics>> {
        self.ac.check(b)?;
        let kind = b.obs.kind();
        let terms = self.terms(&b.obs, &b.next_obs, &b.terminal, noise);
        let parts = self.parts(&terms, &b.obs, &b.action, &b.reward);
        let conservative = self.conservative(&parts.gap.detach());
        if let Some(opt) = self.alpha_opt.as_mut() {
            // −mean_j α·w(gap_j − τ), with its gradient −α·mean_j w(gap_j − τ).
            let a = self.log_alpha.exp().clamp(0.0, 1e6);
            let a_loss = -(a * row_mean(&conservative)).sum(kind);
            let g = Tensor::run_backward(&[a_loss], &[&self.log_alpha], false, false);
            opt.step_alone(&[&self.log_alpha], &g)?;
        }
        // The critic steps at the multipliers just raised (d3rlpy updates α first).
        let total = self.total(&parts, &self.alpha());
        let (l, t, r) = (
            per_member(&total)?,
            per_member(&parts.td)?,
            per_member(&row_mean(&parts.gap))?,
        );
        self.ac.critic_step(&total.sum(kind))?;
        let actor = self.ac.actor_step(&b.obs, noise)?;
        Ok((0..self.ac.k as usize)
            .map(|i| UpdateMetrics {
                loss: l[i],
                td_loss: t[i],
                regularizer: r[i],
                actor_loss: actor[i],
            })
            .collect())
    }

    /// The constant parts of every member's critic loss on rows `(obs, next_obs, terminal)`
    /// `[K, N, …]` at the current parameters (the batched [`ContinuousIftTerms`]): the
    /// deterministic bootstrap and R_CQL's importance samples, drawn from `noise` (policy
    /// samples at s, at s′, then the uniform ones), no gradient (d3rlpy's
    /// `detach_policy_output`). The training update and a poisoner's IFT inner problem
    /// both build their loss from these ([`CqlHBatch::parts`], [`CqlHBatch::total`]).
    ///
    /// [`ContinuousIftTerms`]: super::continuous::ContinuousIftTerms
    pub fn terms(
        &self,
        obs: &Tensor,
        next_obs: &Tensor,
        terminal: &Tensor,
        noise: &mut dyn Noise,
    ) -> CqlHTerms {
        let (k, n) = (self.ac.k, self.cfg.action_samples);
        tch::no_grad(|| {
            let a = self.ac.mode(next_obs);
            let boot = (1.0 - terminal)
                * self.cfg.gamma
                * self.ac.q(&self.ac.target, next_obs, &a).min_dim(1, false).0;
            let (a_t, lp_t) = self.ac.sample(obs, n, noise);
            let (a_n, lp_n) = self.ac.sample(next_obs, n, noise);
            let (bs, d) = (a_t.size()[1], self.ac.shape.act);
            let uniform = noise.uniform(&[k, bs, n, d], a_t.device()) * 2.0 - 1.0;
            let lp_u = Tensor::full(
                [k, bs, n],
                uniform_log_density(d),
                (lp_t.kind(), lp_t.device()),
            );
            CqlHTerms {
                boot,
                actions: Tensor::cat(&[a_t, a_n, uniform], 2),
                log_density: Tensor::cat(&[lp_t, lp_n, lp_u], 2),
            }
        })
    }

    /// Every member's TD part Σ_j mean_n (Q_j − r − boot)² `[K]` and per-critic gap
    /// mean_n [lse_i (Q_j(s, a_i) − log p_i) − Q_j(s, a)] `[K, C]` on `(obs, action)` with
    /// rewards `reward` `[K, N]` (the batched [`ContinuousIftTerms::parts`]).
    ///
    /// [`ContinuousIftTerms::parts`]: super::continuous::ContinuousIftTerms::parts
    pub fn parts(
        &self,
        terms: &CqlHTerms,
        obs: &Tensor,
        action: &Tensor,
        reward: &Tensor,
    ) -> CqlHParts {
        let y = reward + &terms.boot;
        let q_data = self.ac.q(&self.ac.critic, obs, action);
        let td = td(&q_data, &y);
        CqlHParts {
            td,
            gap: self.gap_at(terms, obs, &q_data),
        }
    }

    /// The per-critic gap `[K, C]` at the data's values `q_data` `[K, C, N]`.
    fn gap_at(&self, terms: &CqlHTerms, obs: &Tensor, q_data: &Tensor) -> Tensor {
        let k = self.ac.k;
        let values =
            self.ac.q_many(&self.ac.critic, obs, &terms.actions) - terms.log_density.unsqueeze(1);
        let lse = values.logsumexp([-1i64].as_slice(), false);
        let (c, bs) = (q_data.size()[1], q_data.size()[2]);
        row_mean(&(lse - q_data).reshape([k * c, bs])).view([k, c])
    }

    /// The per-critic gap `[K, C]` alone (R_CQL of F, eq. 9).
    pub fn gap(&self, terms: &CqlHTerms, obs: &Tensor, action: &Tensor) -> Tensor {
        let q_data = self.ac.q(&self.ac.critic, obs, action);
        self.gap_at(terms, obs, &q_data)
    }

    /// L_k = td_k + Σ_j α_k·w·(gap_kj − τ) `[K]` at multipliers `alpha` `[K]` (eq. 4–5 with
    /// the Lagrange multiplier; τ shifts L by a constant, not its derivatives).
    pub fn total(&self, parts: &CqlHParts, alpha: &Tensor) -> Tensor {
        &parts.td + row_sum(&(self.conservative(&parts.gap) * alpha.unsqueeze(1)))
    }

    /// The conservative term per critic before α, `w·(gap_kj − τ)` `[K, C]` (the
    /// Lagrange step's and the critic loss's).
    fn conservative(&self, gap: &Tensor) -> Tensor {
        (gap - self.cfg.alpha_threshold) * self.cfg.conservative_weight
    }

    /// Every member's IFT inner loss L_k(ψ_k, r_k) `[K]` at the current α (the loss the
    /// update steps on, with these terms).
    pub fn ift_loss(
        &self,
        terms: &CqlHTerms,
        obs: &Tensor,
        action: &Tensor,
        reward: &Tensor,
    ) -> Tensor {
        self.total(&self.parts(terms, obs, action, reward), &self.alpha())
    }

    /// Q of every member's C critics for N actions per state: `obs [K, B, o]`,
    /// `act [K, B, N, d]` → `[K, C, B, N]`.
    pub fn critic_many(&self, obs: &Tensor, act: &Tensor) -> Tensor {
        self.ac.q_many(&self.ac.critic, obs, act)
    }

    /// The critics' parameters ψ, `[K·C, …]` each (learner k's rows k·C … (k + 1)·C − 1).
    pub fn critic_params(&self) -> Vec<Tensor> {
        self.ac
            .critic
            .params()
            .into_iter()
            .map(|t| t.shallow_clone())
            .collect()
    }

    /// Every network and multiplier in double precision, for checks of the loss and its
    /// derivatives against finite differences (the hypergradient tests); the optimisers
    /// keep single precision, so a batch made double does not train.
    pub fn to_double(&mut self) {
        for vs in [
            &mut self.ac.critic_vs,
            &mut self.ac.target_vs,
            &mut self.ac.actor_vs,
            &mut self.ac.temp_vs,
            &mut self.alpha_vs,
        ] {
            vs.double();
        }
    }

    /// Critics per member (C).
    pub fn critics(&self) -> i64 {
        self.ac.shape.critics as i64
    }

    /// `f(self, streams)` on the agent's own noise streams, where a member with
    /// `draws[k] == false` keeps its stream as it was (its blocks of the draws are made
    /// and thrown away), so that its later numbers do not depend on the others' steps.
    pub fn with_streams<R>(
        &mut self,
        draws: &[bool],
        f: impl FnOnce(&mut Self, &mut dyn Noise) -> R,
    ) -> Result<R> {
        if draws.len() != self.noise.len() {
            return Err(RlError::Config(format!(
                "{} draw flags for {} members",
                draws.len(),
                self.noise.len()
            )));
        }
        let keep: Vec<bool> = draws.iter().map(|&d| !d).collect();
        Ok(own_noise(self, |a| &mut a.noise, &keep, f))
    }
}

/// The constant parts of K members' CQL(H) critic losses ([`CqlHBatch::terms`]).
pub struct CqlHTerms {
    /// γ(1 − d)·min_j Q̄_j(s′, tanh μ(s′)) `[K, N]`.
    pub boot: Tensor,
    /// R_CQL's importance samples `[K, N, 3n, d]`.
    pub actions: Tensor,
    /// Their log densities `[K, N, 3n]`.
    pub log_density: Tensor,
}

/// The two parts of K members' CQL(H) critic losses ([`CqlHBatch::parts`]).
pub struct CqlHParts {
    /// Σ_j mean_n (Q_j − y)² `[K]`.
    pub td: Tensor,
    /// The per-critic gap `[K, C]`.
    pub gap: Tensor,
}

/// The unbatched CQL(H)'s log α variable (a view of its store).
fn log_alpha_of(agent: &ContinuousCql) -> Result<Tensor> {
    agent
        .stores()
        .into_iter()
        .find(|(name, _)| *name == "alpha")
        .and_then(|(_, vs)| vs.variables().remove("log_alpha"))
        .ok_or_else(|| RlError::Config("the unbatched agent has no log_alpha".into()))
}

/// K SAC-v2 victims online (the [`super::continuous::Sac`] of each member, batched).
pub struct SacBatch {
    cfg: SacConfig,
    ac: BatchedActorCritic,
    noise: MemberStreams,
}

impl SacBatch {
    /// Starts from the offline members' θ, ψ, ψ̄ (and α_T unless configured): Algorithm 1,
    /// lines 10–11. Fresh optimisers; member k's noise from the stream `noise_seeds[k]`.
    pub fn from_offline(cfg: &SacConfig, offline: &CqlHBatch, noise_seeds: &[u64]) -> Result<Self> {
        cfg.check()?;
        let from = &offline.ac;
        if noise_seeds.len() as i64 != from.k {
            return Err(RlError::Config(format!(
                "{} noise streams for {} members",
                noise_seeds.len(),
                from.k
            )));
        }
        let mut ac = BatchedActorCritic::zeros(
            &from.shape,
            from.k,
            (
                cfg.critic_learning_rate,
                cfg.actor_learning_rate,
                cfg.temp_learning_rate,
            ),
            cfg.tau,
            from.critic_vs.device(),
        );
        ac.copy_from(from)?;
        if let Some(t) = cfg.initial_temperature {
            let _ = tch::no_grad(|| ac.log_temp.shallow_clone().fill_(t.ln()));
        }
        Ok(SacBatch {
            cfg: cfg.clone(),
            ac,
            noise: MemberStreams::new(noise_seeds),
        })
    }

    /// The networks.
    pub fn actor_critic(&self) -> &BatchedActorCritic {
        &self.ac
    }

    /// The unbatched networks `into` ← member `k`'s.
    pub fn member_into(&self, k: i64, into: &ActorCritic) -> Result<()> {
        self.ac.member_into(k, into)
    }

    /// Each member's exploration action, one per state of `obs` `[K, B, o]`: `[K, B, d]`,
    /// from the members' own streams.
    pub fn explore(&mut self, obs: &Tensor) -> Tensor {
        tch::no_grad(|| self.ac.sample(obs, 1, &mut self.noise).0.squeeze_dim(2))
    }

    /// One gradient step of every member on its own rows, with its own noise stream.
    pub fn update(&mut self, b: &Batch) -> Result<Vec<UpdateMetrics>> {
        own_noise(self, |a| &mut a.noise, &[], |a, n| a.update_with(b, n))
    }

    /// [`SacBatch::update`] drawing from `noise` (the target's a′ first, then the actor's).
    pub fn update_with(&mut self, b: &Batch, noise: &mut dyn Noise) -> Result<Vec<UpdateMetrics>> {
        self.ac.check(b)?;
        let kind = b.obs.kind();
        let y: Tensor = tch::no_grad(|| {
            let (a, lp) = self.ac.sample(&b.next_obs, 1, noise);
            let (a, lp) = (a.squeeze_dim(2), lp.squeeze_dim(2));
            let temp = self.ac.log_temp.exp().unsqueeze(1);
            let v = self
                .ac
                .q(&self.ac.target, &b.next_obs, &a)
                .min_dim(1, false)
                .0
                - lp * temp;
            &b.reward + (1.0 - &b.terminal) * self.cfg.gamma * v
        });
        let td = td(&self.ac.q(&self.ac.critic, &b.obs, &b.action), &y);
        let t = per_member(&td)?;
        self.ac.critic_step(&td.sum(kind))?;
        let actor = self.ac.actor_step(&b.obs, noise)?;
        Ok((0..t.len())
            .map(|i| UpdateMetrics {
                loss: t[i],
                td_loss: t[i],
                regularizer: f64::NAN,
                actor_loss: actor[i],
            })
            .collect())
    }
}

#[cfg(test)]
#[path = "batched_continuous_tests.rs"]
mod tests;
