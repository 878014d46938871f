//! Continuous-action agents: CQL(H) offline (paper eq. 4–5) and SAC-v2 online (eq. 1–3),
//! sharing one actor and one twin critic so that the O2O hand-over (Algorithm 1, lines
//! 10–11) copies θ, ψ and ψ̄.
//!
//! The paper takes the continuous regulariser from d3rlpy (section 7), and so does this
//! module for every detail the paper leaves out (d3rlpy 2.x `CQLImpl` / `SACImpl`):
//! - R_CQL's log-sum-exp over actions is estimated by importance sampling with
//!   `n_action_samples` actions from the policy at s, from the policy at s′ (valued at s),
//!   and uniform on [−1, 1]^d, each entering as `Q − log density`;
//! - the conservative term is `α·w·(mean(lse − Q(s, a_data)) − τ)` per critic with
//!   `w = conservative_weight`, and the Lagrange multiplier α = exp(log α) is raised by
//!   gradient ascent while the gap exceeds the threshold τ (`alpha_learning_rate = 0`
//!   keeps α fixed);
//! - the TD target is deterministic: `y = r + γ(1 − d)·min_j Q̄_j(s′, tanh μ_θ(s′))`
//!   (d3rlpy's default `soft_q_backup = False`, the paper's E_{a′∼π}Q̄(s′, a′) at the
//!   policy's mode);
//! - the actor is SAC's, `E[α_T log π(a|s) − min_j Q_j(s, a)]` with a learned temperature
//!   α_T (eq. 2–3; the paper's eq. 5 is this with α_T = 0);
//! - critic losses are summed over the twin critics.
//!
//! Actions are in the agents' [−1, 1]^d scale ([`crate::replay::ActionScale`]).

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn, nn::Module, nn::OptimizerConfig};

use super::{UpdateMetrics, check_common, scalar};
use crate::nets::{Gemm, Hidden, Mlp, polyak};
use crate::replay::Batch;
use crate::{Result, RlError};

/// Bounds of the actor's log standard deviation: d3rlpy's `NormalPolicy` (−20, 2).
pub(crate) const LOG_STD_MIN: f64 = -20.0;
pub(crate) const LOG_STD_MAX: f64 = 2.0;

/// K Q-networks over `concat(s, a)`, each with one output.
#[derive(Debug)]
pub struct ContinuousQ {
    members: Vec<Mlp>,
}

impl ContinuousQ {
    /// `members` networks `q0 … q{K−1}` under `p`.
    pub fn new(p: &nn::Path, obs: i64, act: i64, hidden: &Hidden, members: usize) -> Self {
        ContinuousQ {
            members: (0..members)
                .map(|i| {
                    Mlp::new(&(p / format!("q{i}")), obs + act, hidden, 1).with_gemm(Gemm::OneDnn)
                })
                .collect(),
        }
    }

    /// Q of every member at `(obs [B, o], act [B, d])`: `[K, B]`.
    pub fn all(&self, obs: &Tensor, act: &Tensor) -> Tensor {
        let x = Tensor::cat(&[obs, act], -1);
        Tensor::stack(
            &self
                .members
                .iter()
                .map(|m| m.forward(&x).squeeze_dim(-1))
                .collect::<Vec<_>>(),
            0,
        )
    }

    /// Q of every member for N actions per state: `obs [B, o]`, `act [B, N, d]` → `[K, B, N]`.
    pub fn many(&self, obs: &Tensor, act: &Tensor) -> Tensor {
        let (b, n) = (act.size()[0], act.size()[1]);
        let o = obs
            .unsqueeze(1)
            .expand([b, n, obs.size()[1]], false)
            .reshape([b * n, -1]);
        self.all(&o, &act.reshape([b * n, -1])).view([-1, b, n])
    }

    /// The members' minimum `[B]` (clipped double Q).
    pub fn min(&self, obs: &Tensor, act: &Tensor) -> Tensor {
        self.all(obs, act).min_dim(0, false).0
    }

    /// The members' mean `[B]`.
    pub fn mean(&self, obs: &Tensor, act: &Tensor) -> Tensor {
        self.all(obs, act).mean_dim(0, false, Kind::Float)
    }
}

/// The tanh-Gaussian actor π_θ (d3rlpy's squashed `NormalPolicy`): a ReLU trunk, then a
/// linear mean and a linear log-std head, log-std clamped to [−20, 2].
#[derive(Debug)]
pub struct Actor {
    trunk: Vec<nn::Linear>,
    mu: nn::Linear,
    log_std: nn::Linear,
}

impl Actor {
    /// Layers under `p` (`l0`, `l1`, …, `mu`, `log_std`).
    pub fn new(p: &nn::Path, obs: i64, act: i64, hidden: &Hidden) -> Self {
        let mut width = obs;
        let mut trunk = Vec::new();
        for (i, &h) in hidden.0.iter().enumerate() {
            trunk.push(nn::linear(
                p / format!("l{i}"),
                width,
                h,
                Default::default(),
            ));
            width = h;
        }
        Actor {
            trunk,
            mu: nn::linear(p / "mu", width, act, Default::default()),
            log_std: nn::linear(p / "log_std", width, act, Default::default()),
        }
    }

    /// Mean and clamped log-std of the pre-squash Gaussian, `[B, d]` each.
    pub fn gaussian(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let mut h = obs.shallow_clone();
        for l in &self.trunk {
            h = l.forward(&h).relu();
        }
        (
            self.mu.forward(&h),
            self.log_std.forward(&h).clamp(LOG_STD_MIN, LOG_STD_MAX),
        )
    }

    /// The policy's mode `tanh μ(s)` `[B, d]` (d3rlpy's `squashed_mu`: evaluation actions).
    pub fn mode(&self, obs: &Tensor) -> Tensor {
        self.gaussian(obs).0.tanh()
    }

    /// `n` reparameterised samples per state and their log densities under the squashed
    /// distribution: `([B, n, d], [B, n])`. The density includes the tanh correction
    /// `−Σ log(1 − tanh(u)²) = −Σ 2·(log 2 − u − softplus(−2u))` (the stable form).
    pub fn sample(&self, obs: &Tensor, n: i64) -> (Tensor, Tensor) {
        let (mu, log_std) = self.gaussian(obs);
        let (b, d) = (mu.size()[0], mu.size()[1]);
        let mu = mu.unsqueeze(1).expand([b, n, d], false);
        let log_std = log_std.unsqueeze(1).expand([b, n, d], false);
        let eps = Tensor::randn([b, n, d], (mu.kind(), mu.device()));
        squashed(&mu, &log_std, &eps)
    }

    /// One sample per state: `([B, d], [B])`.
    pub fn sample_one(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let (a, lp) = self.sample(obs, 1);
        (a.squeeze_dim(1), lp.squeeze_dim(1))
    }
}

/// The reparameterised tanh-Gaussian sample `tanh(μ + ε·σ)` and its log density over the
/// last axis (the tanh correction `−Σ log(1 − tanh(u)²) = −Σ 2·(log 2 − u − softplus(−2u))`,
/// the stable form), for standard-normal `eps` shaped like `mu` and `log_std`: the math of
/// [`Actor::sample`], shared with the batched actor (`batched_continuous`).
pub(crate) fn squashed(mu: &Tensor, log_std: &Tensor, eps: &Tensor) -> (Tensor, Tensor) {
    let u = mu + eps * log_std.exp();
    let gauss = (eps.square() * -0.5 - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln())
        .sum_dim_intlist([-1i64].as_slice(), false, mu.kind());
    let correction = ((-&u * 2.0).softplus() + &u - std::f64::consts::LN_2) * 2.0;
    let log_prob = gauss + correction.sum_dim_intlist([-1i64].as_slice(), false, mu.kind());
    (u.tanh(), log_prob)
}

/// Shapes of the continuous agents' networks.
#[derive(Debug, Clone, PartialEq)]
pub struct ContinuousShape {
    /// Observation width.
    pub obs: i64,
    /// Action dimensions.
    pub act: i64,
    /// Critic hidden sizes.
    pub critic_hidden: Hidden,
    /// Actor hidden sizes.
    pub actor_hidden: Hidden,
    /// Critics (2: twin Q).
    pub critics: usize,
}

/// Actor, twin critic, target critic and temperature, with their optimisers.
pub struct ActorCritic {
    /// Critic parameters ψ.
    pub critic_vs: nn::VarStore,
    /// The critics.
    pub critic: ContinuousQ,
    /// Target parameters ψ̄.
    pub target_vs: nn::VarStore,
    /// The target critics.
    pub target: ContinuousQ,
    /// Actor parameters θ.
    pub actor_vs: nn::VarStore,
    /// The actor.
    pub actor: Actor,
    /// log α_T, the SAC temperature.
    pub temp_vs: nn::VarStore,
    log_temp: Tensor,
    critic_opt: nn::Optimizer,
    actor_opt: nn::Optimizer,
    temp_opt: Option<nn::Optimizer>,
    tau: f64,
    shape: ContinuousShape,
}

impl ActorCritic {
    /// Fresh networks (target = critic), Adam optimisers at the given rates; a temperature
    /// rate of 0 keeps α_T fixed.
    pub fn new(
        shape: &ContinuousShape,
        rates: (f64, f64, f64),
        initial_temperature: f64,
        tau: f64,
        device: Device,
    ) -> Result<Self> {
        let (critic_lr, actor_lr, temp_lr) = rates;
        let critic_vs = nn::VarStore::new(device);
        let critic = ContinuousQ::new(
            &(critic_vs.root() / "critic"),
            shape.obs,
            shape.act,
            &shape.critic_hidden,
            shape.critics,
        );
        let mut target_vs = nn::VarStore::new(device);
        let target = ContinuousQ::new(
            &(target_vs.root() / "critic"),
            shape.obs,
            shape.act,
            &shape.critic_hidden,
            shape.critics,
        );
        target_vs.copy(&critic_vs)?;
        target_vs.freeze();
        let actor_vs = nn::VarStore::new(device);
        let actor = Actor::new(
            &(actor_vs.root() / "actor"),
            shape.obs,
            shape.act,
            &shape.actor_hidden,
        );
        let temp_vs = nn::VarStore::new(device);
        let log_temp =
            temp_vs
                .root()
                .var("log_temp", &[1], nn::Init::Const(initial_temperature.ln()));
        let critic_opt = nn::Adam::default().build(&critic_vs, critic_lr)?;
        let actor_opt = nn::Adam::default().build(&actor_vs, actor_lr)?;
        let temp_opt = if temp_lr > 0.0 {
            Some(nn::Adam::default().build(&temp_vs, temp_lr)?)
        } else {
            None
        };
        Ok(ActorCritic {
            critic_vs,
            critic,
            target_vs,
            target,
            actor_vs,
            actor,
            temp_vs,
            log_temp,
            critic_opt,
            actor_opt,
            temp_opt,
            tau,
            shape: shape.clone(),
        })
    }

    /// The same networks as `from` (θ, ψ, ψ̄; α_T as `from`'s unless `temperature` is
    /// given), fresh optimisers at the given rates: the O2O hand-over.
    pub fn handed_over(
        from: &ActorCritic,
        rates: (f64, f64, f64),
        temperature: Option<f64>,
        tau: f64,
    ) -> Result<Self> {
        let t = temperature.unwrap_or_else(|| from.temperature());
        let mut c = ActorCritic::new(&from.shape, rates, t, tau, from.critic_vs.device())?;
        c.critic_vs.copy(&from.critic_vs)?;
        c.target_vs.copy(&from.target_vs)?;
        c.actor_vs.copy(&from.actor_vs)?;
        if temperature.is_none() {
            c.temp_vs.copy(&from.temp_vs)?;
        }
        Ok(c)
    }

    /// The network shapes.
    pub fn shape(&self) -> &ContinuousShape {
        &self.shape
    }

    /// α_T.
    pub fn temperature(&self) -> f64 {
        scalar(&self.log_temp.exp())
    }

    /// The checkpoint entries: `critic`, `target`, `actor`, `temperature`.
    pub fn stores(&self) -> Vec<(&'static str, &nn::VarStore)> {
        vec![
            ("critic", &self.critic_vs),
            ("target", &self.target_vs),
            ("actor", &self.actor_vs),
            ("temperature", &self.temp_vs),
        ]
    }

    /// The same, mutable, for loading.
    pub fn stores_mut(&mut self) -> Vec<(&'static str, &mut nn::VarStore)> {
        vec![
            ("critic", &mut self.critic_vs),
            ("target", &mut self.target_vs),
            ("actor", &mut self.actor_vs),
            ("temperature", &mut self.temp_vs),
        ]
    }

    /// Critic step on `loss`, then Polyak ψ̄ ← τψ + (1 − τ)ψ̄ (Algorithm 1, line 7).
    fn critic_step(&mut self, loss: &Tensor) {
        self.critic_opt.backward_step(loss);
        polyak(&self.target_vs, &self.critic_vs, self.tau);
    }

    /// SAC's actor and temperature steps (eq. 2–3) on the batch's states; returns the
    /// actor loss. Target entropy −|A| (SAC-v2, d3rlpy).
    fn actor_step(&mut self, obs: &Tensor) -> f64 {
        let (a, log_prob) = self.actor.sample_one(obs);
        let temp = self.log_temp.exp().detach();
        let q = self.critic.min(obs, &a);
        let loss = (&log_prob * &temp - q).mean(Kind::Float);
        let value = scalar(&loss);
        self.actor_opt.backward_step(&loss);
        if let Some(opt) = self.temp_opt.as_mut() {
            let target = -(self.shape.act as f64);
            let t_loss = -(self.log_temp.exp() * (log_prob.detach() + target)).mean(Kind::Float);
            opt.backward_step(&t_loss);
        }
        value
    }

    /// Squared TD error summed over the critics, `Σ_j mean_n (Q_j(s, a) − y)²`.
    fn td(&self, b: &Batch, y: &Tensor) -> Tensor {
        (self.critic.all(&b.obs, &b.action) - y.unsqueeze(0))
            .square()
            .mean_dim(1, false, Kind::Float)
            .sum(Kind::Float)
    }
}

/// Rates and common settings shared by the two configs.
fn check_rates(rates: &[(f64, &str)]) -> Result<()> {
    for (r, name) in rates {
        if !(*r >= 0.0 && r.is_finite()) {
            return Err(RlError::Config(format!("{name} {r} must be ≥ 0")));
        }
    }
    Ok(())
}

/// Continuous CQL(H) settings: d3rlpy 2.x `CQLConfig` defaults unless noted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ContinuousCqlConfig {
    /// Critic hidden layers: 256-256 (d3rlpy's default encoder; the paper's victim size).
    pub critic_hidden: Hidden,
    /// Actor hidden layers: 256-256 (d3rlpy).
    pub actor_hidden: Hidden,
    /// Critic Adam rate: 3e-4 (d3rlpy `critic_learning_rate`).
    pub critic_learning_rate: f64,
    /// Actor Adam rate: 1e-4 (d3rlpy `actor_learning_rate`).
    pub actor_learning_rate: f64,
    /// Temperature Adam rate: 1e-4 (d3rlpy `temp_learning_rate`; 0 = fixed).
    pub temp_learning_rate: f64,
    /// Lagrange-multiplier Adam rate: 1e-4 (d3rlpy `alpha_learning_rate`; 0 = fixed
    /// conservative weight).
    pub alpha_learning_rate: f64,
    /// Mini-batch size: 256 (d3rlpy).
    pub batch_size: usize,
    /// Discount γ: 0.99 (d3rlpy).
    pub gamma: f64,
    /// Polyak τ: 0.005 (d3rlpy, CORL).
    pub tau: f64,
    /// Critics: 2 (d3rlpy `n_critics`).
    pub critics: usize,
    /// Initial temperature α_T: 1.0 (d3rlpy `initial_temperature`).
    pub initial_temperature: f64,
    /// Initial Lagrange multiplier α: 1.0 (d3rlpy `initial_alpha`).
    pub initial_alpha: f64,
    /// Threshold τ of the Lagrange form: 10.0 (d3rlpy `alpha_threshold`).
    pub alpha_threshold: f64,
    /// Weight w of the conservative term: 5.0 (d3rlpy `conservative_weight`).
    pub conservative_weight: f64,
    /// Actions sampled per state and per source for the log-sum-exp: 10 (d3rlpy
    /// `n_action_samples`).
    pub action_samples: i64,
}

impl Default for ContinuousCqlConfig {
    fn default() -> Self {
        ContinuousCqlConfig {
            critic_hidden: Hidden::default(),
            actor_hidden: Hidden::default(),
            critic_learning_rate: 3e-4,
            actor_learning_rate: 1e-4,
            temp_learning_rate: 1e-4,
            alpha_learning_rate: 1e-4,
            batch_size: 256,
            gamma: 0.99,
            tau: 0.005,
            critics: 2,
            initial_temperature: 1.0,
            initial_alpha: 1.0,
            alpha_threshold: 10.0,
            conservative_weight: 5.0,
            action_samples: 10,
        }
    }
}

impl ContinuousCqlConfig {
    /// Range checks.
    pub fn check(&self) -> Result<()> {
        check_common(self.critic_learning_rate, self.batch_size, self.gamma)?;
        check_rates(&[
            (self.actor_learning_rate, "actor_learning_rate"),
            (self.temp_learning_rate, "temp_learning_rate"),
            (self.alpha_learning_rate, "alpha_learning_rate"),
            (self.conservative_weight, "conservative_weight"),
        ])?;
        self.critic_hidden.check()?;
        self.actor_hidden.check()?;
        if !(self.tau > 0.0 && self.tau <= 1.0) {
            return Err(RlError::Config(format!(
                "tau {} must be in (0, 1]",
                self.tau
            )));
        }
        if !(1..=16).contains(&self.critics) {
            return Err(RlError::Config(format!(
                "critics {} must be in 1..=16",
                self.critics
            )));
        }
        if !(1..=1024).contains(&self.action_samples) {
            return Err(RlError::Config(format!(
                "action_samples {} must be in 1..=1024",
                self.action_samples
            )));
        }
        for (v, name) in [
            (self.initial_temperature, "initial_temperature"),
            (self.initial_alpha, "initial_alpha"),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(RlError::Config(format!("{name} {v} must be > 0")));
            }
        }
        if !self.alpha_threshold.is_finite() {
            return Err(RlError::Config("alpha_threshold must be finite".into()));
        }
        Ok(())
    }
}

/// The importance-sampled actions of R_CQL for a batch, held fixed: policy samples at s
/// and at s′ (both valued at s) and uniform samples, with their log densities.
pub struct CqlSamples {
    /// Actions `[B, 3n, d]`.
    pub actions: Tensor,
    /// Their log densities `[B, 3n]`.
    pub log_density: Tensor,
}

impl CqlSamples {
    /// Draws the samples (no gradient through the policy: d3rlpy's `detach_policy_output`).
    pub fn draw(actor: &Actor, obs: &Tensor, next_obs: &Tensor, n: i64) -> Self {
        tch::no_grad(|| {
            let (a_t, lp_t) = actor.sample(obs, n);
            let (a_n, lp_n) = actor.sample(next_obs, n);
            let (b, d) = (a_t.size()[0], a_t.size()[2]);
            let uniform = Tensor::rand([b, n, d], (a_t.kind(), a_t.device())) * 2.0 - 1.0;
            let lp_u = Tensor::full([b, n], uniform_log_density(d), (a_t.kind(), a_t.device()));
            CqlSamples {
                actions: Tensor::cat(&[a_t, a_n, uniform], 1),
                log_density: Tensor::cat(&[lp_t, lp_n, lp_u], 1),
            }
        })
    }

    /// The per-critic gap `mean_n [logsumexp_k (Q_j(s_n, a_k) − log p_k) − Q_j(s_n, a_n)]`,
    /// `[K]`.
    pub fn gap(&self, q: &ContinuousQ, obs: &Tensor, action: &Tensor) -> Tensor {
        let values = q.many(obs, &self.actions) - self.log_density.unsqueeze(0);
        let lse = values.logsumexp([-1i64].as_slice(), false);
        let kind = lse.kind();
        (lse - q.all(obs, action)).mean_dim(1, false, kind)
    }
}

/// log density of the uniform distribution on [−1, 1]^d, R_CQL's third proposal: −d·log 2.
pub(crate) fn uniform_log_density(d: i64) -> f64 {
    -(d as f64) * std::f64::consts::LN_2
}

/// The deterministic CQL target `r + γ(1 − d)·min_j Q̄_j(s′, tanh μ(s′))` `[B]`, no gradient.
pub fn cql_target(
    ac: &ActorCritic,
    next_obs: &Tensor,
    reward: &Tensor,
    terminal: &Tensor,
    gamma: f64,
) -> Tensor {
    tch::no_grad(|| {
        let a = ac.actor.mode(next_obs);
        reward + (1.0 - terminal) * gamma * ac.target.min(next_obs, &a)
    })
}

/// Continuous CQL(H).
pub struct ContinuousCql {
    cfg: ContinuousCqlConfig,
    ac: ActorCritic,
    alpha_vs: nn::VarStore,
    log_alpha: Tensor,
    alpha_opt: Option<nn::Optimizer>,
}

impl ContinuousCql {
    /// A fresh agent for observations of width `obs` and `act` action dimensions.
    pub fn new(cfg: &ContinuousCqlConfig, obs: i64, act: i64, device: Device) -> Result<Self> {
        cfg.check()?;
        let shape = ContinuousShape {
            obs,
            act,
            critic_hidden: cfg.critic_hidden.clone(),
            actor_hidden: cfg.actor_hidden.clone(),
            critics: cfg.critics,
        };
        let ac = ActorCritic::new(
            &shape,
            (
                cfg.critic_learning_rate,
                cfg.actor_learning_rate,
                cfg.temp_learning_rate,
            ),
            cfg.initial_temperature,
            cfg.tau,
            device,
        )?;
        let alpha_vs = nn::VarStore::new(device);
        let log_alpha =
            alpha_vs
                .root()
                .var("log_alpha", &[1], nn::Init::Const(cfg.initial_alpha.ln()));
        let alpha_opt = if cfg.alpha_learning_rate > 0.0 {
            Some(nn::Adam::default().build(&alpha_vs, cfg.alpha_learning_rate)?)
        } else {
            None
        };
        Ok(ContinuousCql {
            cfg: cfg.clone(),
            ac,
            alpha_vs,
            log_alpha,
            alpha_opt,
        })
    }

    /// The settings.
    pub fn config(&self) -> &ContinuousCqlConfig {
        &self.cfg
    }

    /// The clipped Lagrange multiplier α = exp(log α) ∈ [0, 1e6] (d3rlpy's clip).
    pub fn alpha(&self) -> f64 {
        scalar(&self.log_alpha.exp().clamp(0.0, 1e6))
    }

    /// The constant parts of the critic loss at the current parameters for a poisoner's
    /// IFT hypergradient on rows `(obs, next_obs, terminal)`: the TD bootstrap, fresh
    /// importance samples and the conservative weight (see [`ContinuousIftTerms`]). The
    /// training update builds the same terms for its mini-batch.
    pub fn ift_terms(
        &self,
        obs: &Tensor,
        next_obs: &Tensor,
        terminal: &Tensor,
    ) -> ContinuousIftTerms {
        let zero = Tensor::zeros_like(terminal);
        ContinuousIftTerms {
            boot: cql_target(&self.ac, next_obs, &zero, terminal, self.cfg.gamma),
            samples: CqlSamples::draw(&self.ac.actor, obs, next_obs, self.cfg.action_samples),
            conservative_weight: self.cfg.conservative_weight,
            threshold: self.cfg.alpha_threshold,
            alpha: self.alpha(),
        }
    }

    /// The critic loss of a training update on `b` at the current parameters and the
    /// current α, without stepping (draws the update's importance samples).
    pub fn critic_loss(&self, b: &Batch) -> ContinuousCriticLoss {
        let terms = self.ift_terms(&b.obs, &b.next_obs, &b.terminal);
        let parts = terms.parts(&self.ac.critic, &b.obs, &b.action, &b.reward);
        let total = terms.total(&parts, terms.alpha);
        ContinuousCriticLoss { total, parts }
    }
}

/// A continuous CQL critic loss with everything but ψ and the rewards held constant (the
/// IFT inner problem, DESIGN.md):
/// `L(ψ, r) = Σ_j mean_n (Q_j(s_n, a_n) − r_n − boot_n)² + α · Σ_j w·(gap_j(ψ) − τ)`
/// with the importance samples fixed (τ shifts L by a constant, not its derivatives). The training update computes its loss through
/// [`ContinuousIftTerms::parts`] and [`ContinuousIftTerms::total`] too, so the inner
/// problem is the loss the surrogate minimises.
pub struct ContinuousIftTerms {
    /// γ(1 − d)·min_j Q̄_j(s′, tanh μ(s′)), `[N]`.
    pub boot: Tensor,
    /// The fixed R_CQL samples.
    pub samples: CqlSamples,
    /// w, the conservative weight.
    pub conservative_weight: f64,
    /// τ, the Lagrange threshold.
    pub threshold: f64,
    /// α, the Lagrange multiplier (clipped).
    pub alpha: f64,
}

/// The two parts of a continuous CQL critic loss.
pub struct ContinuousLossParts {
    /// Σ_j mean_n (Q_j − y)².
    pub td: Tensor,
    /// The per-critic gap `[K]` ([`CqlSamples::gap`]).
    pub gap: Tensor,
}

/// A training update's continuous critic loss: its total and its parts.
pub struct ContinuousCriticLoss {
    /// The loss the optimiser steps on.
    pub total: Tensor,
    /// Its parts.
    pub parts: ContinuousLossParts,
}

impl ContinuousIftTerms {
    /// The TD and gap parts of `critic` on `(obs, action)` with rewards `reward` `[N]`.
    pub fn parts(
        &self,
        critic: &ContinuousQ,
        obs: &Tensor,
        action: &Tensor,
        reward: &Tensor,
    ) -> ContinuousLossParts {
        let kind = obs.kind();
        let y = reward + &self.boot;
        let td = (critic.all(obs, action) - y.unsqueeze(0))
            .square()
            .mean_dim(1, false, kind)
            .sum(kind);
        ContinuousLossParts {
            td,
            gap: self.samples.gap(critic, obs, action),
        }
    }

    /// The conservative term per critic before α, `w·(gap_j − τ)` `[K]`.
    pub fn conservative(&self, parts: &ContinuousLossParts) -> Tensor {
        (&parts.gap - self.threshold) * self.conservative_weight
    }

    /// L = td + Σ_j α·w·(gap_j − τ) at multiplier `alpha`.
    pub fn total(&self, parts: &ContinuousLossParts, alpha: f64) -> Tensor {
        let kind = parts.td.kind();
        &parts.td + (self.conservative(parts) * alpha).sum(kind)
    }

    /// L(ψ, r) of `critic` on `(obs, action)` with rewards `reward` `[N]`, at this α.
    pub fn loss(
        &self,
        critic: &ContinuousQ,
        obs: &Tensor,
        action: &Tensor,
        reward: &Tensor,
    ) -> Tensor {
        self.total(&self.parts(critic, obs, action, reward), self.alpha)
    }
}

/// A continuous-action agent (offline CQL or online SAC).
pub trait ContinuousAgent: Send {
    /// Short name (`cql`, `sac`).
    fn name(&self) -> &'static str;
    /// One gradient step.
    fn update(&mut self, batch: &Batch) -> Result<UpdateMetrics>;
    /// The networks.
    fn actor_critic(&self) -> &ActorCritic;
    /// The variable stores to checkpoint, by file stem.
    fn stores(&self) -> Vec<(&'static str, &nn::VarStore)>;
    /// The same, mutable, for loading.
    fn stores_mut(&mut self) -> Vec<(&'static str, &mut nn::VarStore)>;
}

impl ContinuousAgent for ContinuousCql {
    fn name(&self) -> &'static str {
        "cql"
    }

    fn update(&mut self, b: &Batch) -> Result<UpdateMetrics> {
        let terms = self.ift_terms(&b.obs, &b.next_obs, &b.terminal);
        let parts = terms.parts(&self.ac.critic, &b.obs, &b.action, &b.reward);
        if let Some(opt) = self.alpha_opt.as_mut() {
            let a = self.log_alpha.exp().clamp(0.0, 1e6);
            let a_loss = -(a * terms.conservative(&parts).detach()).mean(Kind::Float);
            opt.backward_step(&a_loss);
        }
        // The critic steps at the multiplier just raised (d3rlpy updates α first).
        let loss = terms.total(&parts, self.alpha());
        let (l, t, r) = (
            scalar(&loss),
            scalar(&parts.td),
            scalar(&parts.gap.mean(Kind::Float)),
        );
        self.ac.critic_step(&loss);
        let actor_loss = self.ac.actor_step(&b.obs);
        Ok(UpdateMetrics {
            loss: l,
            td_loss: t,
            regularizer: r,
            actor_loss,
        })
    }

    fn actor_critic(&self) -> &ActorCritic {
        &self.ac
    }

    fn stores(&self) -> Vec<(&'static str, &nn::VarStore)> {
        let mut s = self.ac.stores();
        s.push(("alpha", &self.alpha_vs));
        s
    }

    fn stores_mut(&mut self) -> Vec<(&'static str, &mut nn::VarStore)> {
        let mut s = self.ac.stores_mut();
        s.push(("alpha", &mut self.alpha_vs));
        s
    }
}

/// SAC-v2 settings for online fine-tuning: d3rlpy 2.x `SACConfig` defaults unless noted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Critic Adam rate: 3e-4 (d3rlpy, SAC paper).
    pub critic_learning_rate: f64,
    /// Actor Adam rate: 3e-4 (d3rlpy, SAC paper).
    pub actor_learning_rate: f64,
    /// Temperature Adam rate: 3e-4 (d3rlpy, SAC paper; 0 = fixed).
    pub temp_learning_rate: f64,
    /// Mini-batch size: 256 (d3rlpy).
    pub batch_size: usize,
    /// Discount γ: 0.99.
    pub gamma: f64,
    /// Polyak τ: 0.005.
    pub tau: f64,
    /// Starting temperature (Algorithm 1, line 11): `None` carries the offline agent's
    /// learned α_T over, this tool's choice — d3rlpy's fresh 1.0 would weigh entropy
    /// against rewards of a few units per step and undo the offline policy in the first
    /// epoch, before any poison could show.
    pub initial_temperature: Option<f64>,
    /// Gradient steps per environment step: 1 (DESIGN.md, "Online phase"; SAC's 1).
    pub gradient_steps_per_env_step: u32,
}

impl Default for SacConfig {
    fn default() -> Self {
        SacConfig {
            critic_learning_rate: 3e-4,
            actor_learning_rate: 3e-4,
            temp_learning_rate: 3e-4,
            batch_size: 256,
            gamma: 0.99,
            tau: 0.005,
            initial_temperature: None,
            gradient_steps_per_env_step: 1,
        }
    }
}

impl SacConfig {
    /// Range checks.
    pub fn check(&self) -> Result<()> {
        check_common(self.critic_learning_rate, self.batch_size, self.gamma)?;
        check_rates(&[
            (self.actor_learning_rate, "actor_learning_rate"),
            (self.temp_learning_rate, "temp_learning_rate"),
        ])?;
        if !(self.tau > 0.0 && self.tau <= 1.0) {
            return Err(RlError::Config(format!(
                "tau {} must be in (0, 1]",
                self.tau
            )));
        }
        if let Some(t) = self.initial_temperature {
            if !(t > 0.0 && t.is_finite()) {
                return Err(RlError::Config(format!(
                    "initial_temperature {t} must be > 0"
                )));
            }
        }
        Ok(())
    }
}

/// SAC-v2 (Haarnoja et al., 2018; paper eq. 1–3): soft TD target with a sampled a′ and the
/// clipped double Q, actor `E[α_T log π − min_j Q_j]`, temperature to target entropy −|A|.
pub struct Sac {
    cfg: SacConfig,
    ac: ActorCritic,
}

impl Sac {
    /// Starts from an offline agent's θ, ψ, ψ̄ (and α_T unless configured): Algorithm 1,
    /// lines 10–11. Fresh optimisers.
    pub fn from_offline(cfg: &SacConfig, offline: &dyn ContinuousAgent) -> Result<Self> {
        cfg.check()?;
        Ok(Sac {
            cfg: cfg.clone(),
            ac: ActorCritic::handed_over(
                offline.actor_critic(),
                (
                    cfg.critic_learning_rate,
                    cfg.actor_learning_rate,
                    cfg.temp_learning_rate,
                ),
                cfg.initial_temperature,
                cfg.tau,
            )?,
        })
    }

    /// A fresh agent (online SAC from scratch, e.g. the `medium` data collector).
    pub fn new(cfg: &SacConfig, shape: &ContinuousShape, device: Device) -> Result<Self> {
        cfg.check()?;
        Ok(Sac {
            cfg: cfg.clone(),
            ac: ActorCritic::new(
                shape,
                (
                    cfg.critic_learning_rate,
                    cfg.actor_learning_rate,
                    cfg.temp_learning_rate,
                ),
                cfg.initial_temperature.unwrap_or(1.0),
                cfg.tau,
                device,
            )?,
        })
    }

    /// The settings.
    pub fn config(&self) -> &SacConfig {
        &self.cfg
    }
}

impl ContinuousAgent for Sac {
    fn name(&self) -> &'static str {
        "sac"
    }

    fn update(&mut self, b: &Batch) -> Result<UpdateMetrics> {
        let y = tch::no_grad(|| {
            let (a, lp) = self.ac.actor.sample_one(&b.next_obs);
            let temp = self.ac.log_temp.exp();
            let v = self.ac.target.min(&b.next_obs, &a) - lp * temp;
            &b.reward + (1.0 - &b.terminal) * self.cfg.gamma * v
        });
        let td = self.ac.td(b, &y);
        let t = scalar(&td);
        self.ac.critic_step(&td);
        let actor_loss = self.ac.actor_step(&b.obs);
        Ok(UpdateMetrics {
            loss: t,
            td_loss: t,
            regularizer: f64::NAN,
            actor_loss,
        })
    }

    fn actor_critic(&self) -> &ActorCritic {
        &self.ac
    }

    fn stores(&self) -> Vec<(&'static str, &nn::VarStore)> {
        self.ac.stores()
    }

    fn stores_mut(&mut self) -> Vec<(&'static str, &mut nn::VarStore)> {
        self.ac.stores_mut()
    }
}

#[cfg(test)]
#[path = "continuous_tests.rs"]
mod tests;
