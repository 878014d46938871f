//! The implicit-function-theorem hypergradient of O2OP (paper, Algorithm 2; Lorraine et
//! al., 2020) for a discrete surrogate and for a continuous CQL(H) one, through one
//! generic routine ([`hypergradient_of`]).
//!
//! Inner problem: ψ*(δ) = argmin_ψ L_Q(ψ, δ), with L_Q the surrogate's critic loss on D^t
//! — for CQL (eq. 4) the squared TD error with the target network's values and the
//! target's argmax held fixed (constants, DESIGN.md "IFT inner problem") plus λ·R_CQL; for
//! BRAC (eq. 11) the TD error to its value-penalised target with the actor fixed; for PBRL
//! (eq. 13) the TD error plus the OOD term with its pseudo-targets fixed (see
//! [`o2o_rl::agents::IftTerms`]). Outer objective
//! (eq. 9): F(ψ) = mean_{s∈D} mean_{a∈A} Q_ψ(s,a) − β·R_CQL(Q_ψ, D^t), exact over the
//! discrete actions, whatever the surrogate (DESIGN.md: the same R everywhere).
//!
//! At a stationary point ∂L/∂ψ = 0, the IFT gives
//! dF/dδ = −(∂²L/∂δ∂ψ)·H⁻¹·∂F/∂ψ, with H = ∂²L/∂ψ². Algorithm 2's quantities are
//! v1 = ∂F/∂ψ, v2 ≈ H⁻¹v1 (Neumann: v = p = v1; K times v ← v − αHv, p ← p + v; v2 = αp)
//! and v3 = (∂²L/∂δ∂ψ)·v2, so dF/dδ = −v3: **ascent on F is δ ← δ − η·v3**. The paper's
//! listing writes δ ← δ + η·v3, which descends F; it needs the minus sign (or v3 defined
//! with it). The finite-difference test in this module is the judge.
//!
//! The Neumann series converges only for α < 2/λ_max(H): λ_max is estimated by power
//! iteration and α capped at 1/λ_max; `damping` μ replaces H by H + μI (for an
//! indefinite H); a growing ‖p‖ is reported.

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use o2o_rl::agents::continuous::{ActorCritic, ContinuousIftTerms, ContinuousQ};
use o2o_rl::agents::{Critic, IftTerms, cql_regularizer};

use crate::{AttackError, Result};

/// Neumann inverse-HVP settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NeumannConfig {
    /// Neumann terms K: 20 (Lorraine et al.'s experiments use 5–20 terms).
    pub terms: u32,
    /// Step α of the series, capped at 1/λ_max(H): 0.1 (Lorraine et al. use the inner
    /// learning rate; our inner optimiser is Adam, whose rate is not a curvature step).
    pub alpha: f64,
    /// Damping μ added to H: 1e-3 (keeps H + μI positive where the loss is flat).
    pub damping: f64,
    /// Power iterations for λ_max: 10.
    pub power_iterations: u32,
}

impl Default for NeumannConfig {
    fn default() -> Self {
        NeumannConfig {
            terms: 20,
            alpha: 0.1,
            damping: 1e-3,
            power_iterations: 10,
        }
    }
}

impl NeumannConfig {
    /// Range checks.
    pub fn check(&self) -> Result<()> {
        if !(self.alpha > 0.0 && self.alpha.is_finite())
            || !(self.damping >= 0.0 && self.damping.is_finite())
        {
            return Err(AttackError::Config(format!(
                "neumann alpha {} must be > 0 and damping {} ≥ 0",
                self.alpha, self.damping
            )));
        }
        Ok(())
    }
}

/// The data of the inner problem: all of D^t, as full-batch tensors on the critic's device
/// and in its floating kind.
pub struct InnerData {
    /// Encoded observations `[N, in]`.
    pub obs: Tensor,
    /// Actions `[N]`.
    pub action: Tensor,
    /// Clean rewards `[N]`.
    pub reward: Tensor,
    /// Terminal flags `[N]` (1 = terminal).
    pub terminal: Tensor,
    /// Encoded next observations `[N, in]`.
    pub next_obs: Tensor,
    /// Candidate rows `[C]` (i64): δ_j is added to the reward of row `candidates[j]`.
    pub candidates: Tensor,
}

/// The outer objective's constants.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Objective {
    /// Label smoothing of R_CQL in F (the victim's: 0.1, paper section 7).
    pub smoothing: f64,
    /// Weight β of R_CQL in F.
    pub beta: f64,
}

/// One hypergradient.
#[derive(Debug, Clone, PartialEq)]
pub struct Hypergradient {
    /// dF/dδ, one entry per candidate.
    pub grad: Vec<f64>,
    /// F at the current ψ.
    pub f: f64,
    /// The estimated λ_max(H + μI).
    pub lambda_max: f64,
    /// The α used.
    pub alpha: f64,
    /// ‖p‖ grew over the last Neumann terms: the series may not have converged.
    pub diverging: bool,
}

pub(crate) fn grads(
    loss: &Tensor,
    inputs: &[Tensor],
    keep: bool,
    create: bool,
) -> Result<Vec<Tensor>> {
    Ok(Tensor::f_run_backward(&[loss], inputs, keep, create)?)
}

pub(crate) fn dot(a: &[Tensor], b: &[Tensor]) -> Tensor {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x * y).sum(x.kind()))
        .fold(Tensor::zeros([], (a[0].kind(), a[0].device())), |s, t| {
            s + t
        })
}

fn norm(a: &[Tensor]) -> f64 {
    a.iter()
        .map(|x| x.square().sum(Kind::Double).double_value(&[]))
        .sum::<f64>()
        .sqrt()
}

/// L_Q(ψ, δ): the surrogate's critic loss with its constant parts `terms` (see
/// [`IftTerms`]) and rewards r + δ on the candidates.
pub fn inner_loss(critic: &Critic, data: &InnerData, terms: &IftTerms, delta: &Tensor) -> Tensor {
    let reward = data.reward.index_add(0, &data.candidates, delta);
    terms.loss(critic, &data.obs, &data.action, &reward)
}

/// F(ψ) = mean_{s,a} Q_ψ(s,a) − β·R_CQL(Q_ψ, D^t).
pub fn outer(critic: &Critic, data: &InnerData, obj: &Objective) -> Tensor {
    let q_all = critic.net.all(&data.obs);
    let kind = q_all.kind();
    let q_sa = critic.q_data(&q_all, &data.action);
    q_all.mean(kind) - cql_regularizer(&q_all, &q_sa, obj.smoothing).mean(kind) * obj.beta
}

/// dF/dδ at the critic's current ψ by the IFT with a Neumann inverse-HVP.
///
/// `lambda_max`: a known estimate of λ_max(H + μI) to reuse (H changes slowly between
/// IFT steps); `None` runs the power iteration.
pub fn hypergradient(
    critic: &Critic,
    data: &InnerData,
    terms: &IftTerms,
    delta: &[f64],
    obj: &Objective,
    cfg: &NeumannConfig,
    lambda_max: Option<f64>,
) -> Result<Hypergradient> {
    let params = critic.vs.trainable_variables();
    let f = outer(critic, data, obj);
    hypergradient_of(
        &params,
        &f,
        &|d| inner_loss(critic, data, terms, d),
        delta,
        cfg,
        lambda_max,
    )
}

/// The IFT hypergradient for any inner loss: `params` are ψ, `f` is F(ψ) built from them,
/// and `loss_of(δ)` builds L(ψ, δ) for a δ tensor (in ψ's kind and device). Discrete and
/// continuous O2OP both go through here, so one finite-difference-tested code path
/// computes every hypergradient.
pub fn hypergradient_of(
    params: &[Tensor],
    f: &Tensor,
    loss_of: &dyn Fn(&Tensor) -> Tensor,
    delta: &[f64],
    cfg: &NeumannConfig,
    lambda_max: Option<f64>,
) -> Result<Hypergradient> {
    cfg.check()?;
    let params: Vec<Tensor> = params.iter().map(|t| t.shallow_clone()).collect();
    let kind = params[0].kind();
    let device = params[0].device();
    let f_value = f.to_kind(Kind::Double).double_value(&[]);
    let v1 = grads(f, &params, false, false)?;

    let d = Tensor::from_slice(delta)
        .to_kind(kind)
        .to_device(device)
        .set_requires_grad(true);
    // The Hessian-vector products differentiate this graph's backward: BLAS products.
    let loss = o2o_rl::nets::twice_differentiable(|| loss_of(&d));
    let g = grads(&loss, &params, true, true)?;
    let hvp = |v: &[Tensor]| -> Result<Vec<Tensor>> {
        let hv = grads(&dot(&g, v), &params, true, false)?;
        Ok(hv
            .into_iter()
            .zip(v)
            .map(|(h, x)| h + x * cfg.damping)
            .collect())
    };

    // λ_max by power iteration, from v1's direction.
    let mut lambda = lambda_max.unwrap_or(0.0);
    if lambda_max.is_none() {
        let mut x: Vec<Tensor> = v1.iter().map(|t| t.shallow_clone()).collect();
        for _ in 0..cfg.power_iterations {
            let n = norm(&x);
            if n == 0.0 {
                break;
            }
            let unit: Vec<Tensor> = x.iter().map(|t| t / n).collect();
            let hx = hvp(&unit)?;
            lambda = dot(&unit, &hx).to_kind(Kind::Double).double_value(&[]);
            x = hx;
        }
    }
    let alpha = if lambda > 0.0 {
        cfg.alpha.min(1.0 / lambda)
    } else {
        cfg.alpha
    };

    let mut v: Vec<Tensor> = v1.iter().map(|t| t.shallow_clone()).collect();
    let mut p: Vec<Tensor> = v1.iter().map(|t| t.shallow_clone()).collect();
    let mut last_norms = Vec::new();
    for _ in 0..cfg.terms {
        let hv = hvp(&v)?;
        v = v.iter().zip(&hv).map(|(a, b)| a - b * alpha).collect();
        p = p.iter().zip(&v).map(|(a, b)| a + b).collect();
        last_norms.push(norm(&v));
    }
    let diverging = last_norms.len() >= 2
        && last_norms[last_norms.len() - 1] > last_norms[last_norms.len() - 2] * 1.01;
    let v2: Vec<Tensor> = p.iter().map(|t| t * alpha).collect();
    let v3 = grads(&dot(&g, &v2), std::slice::from_ref(&d), false, false)?;
    let grad = Vec::<f64>::try_from(-v3[0].to_kind(Kind::Double).to_device(tch::Device::Cpu))
        .map_err(AttackError::from)?;
    Ok(Hypergradient {
        grad,
        f: f_value,
        lambda_max: lambda,
        alpha,
        diverging,
    })
}

/// The continuous inner problem's rows (all of D^t, or a uniform sample of it), as
/// tensors on the critic's device and in its floating kind; actions in the agents'
/// [−1, 1] scale.
pub struct ContinuousInner {
    /// Observations `[N, o]`.
    pub obs: Tensor,
    /// Actions `[N, d]`.
    pub action: Tensor,
    /// Clean rewards `[N]`.
    pub reward: Tensor,
    /// Candidate positions `[C]` (i64) among these rows: δ_j is added to row
    /// `candidates[j]`.
    pub candidates: Tensor,
    /// Uniform actions `[N, m, d]` on [−1, 1]^d for F's E_{a∼U(A)} (paper 4.2: "the
    /// expectation over a can be efficiently approximated with samples").
    pub uniform: Tensor,
}

/// Continuous F(ψ) = mean_{s, a∼U} mean_j Q_ψ,j(s, a) − β·mean_j R_j(Q_ψ) with R the
/// continuous CQL gap at the fixed importance samples of `terms` (eq. 9; the same R as
/// the surrogate's loss, DESIGN.md).
pub fn continuous_outer(
    critic: &ContinuousQ,
    data: &ContinuousInner,
    terms: &ContinuousIftTerms,
    beta: f64,
) -> Tensor {
    let kind = data.obs.kind();
    critic.many(&data.obs, &data.uniform).mean(kind)
        - terms
            .samples
            .gap(critic, &data.obs, &data.action)
            .mean(kind)
            * beta
}

/// Continuous L_Q(ψ, δ): [`ContinuousIftTerms::loss`] with rewards r + δ on the candidates.
pub fn continuous_inner_loss(
    critic: &ContinuousQ,
    data: &ContinuousInner,
    terms: &ContinuousIftTerms,
    delta: &Tensor,
) -> Tensor {
    let reward = data.reward.index_add(0, &data.candidates, delta);
    terms.loss(critic, &data.obs, &data.action, &reward)
}

/// dF/dδ for a continuous CQL(H) surrogate at its current ψ (the twin critics' weights;
/// the actor, the target and the samples held fixed), through [`hypergradient_of`].
pub fn continuous_hypergradient(
    ac: &ActorCritic,
    data: &ContinuousInner,
    terms: &ContinuousIftTerms,
    delta: &[f64],
    beta: f64,
    cfg: &NeumannConfig,
    lambda_max: Option<f64>,
) -> Result<Hypergradient> {
    let params = ac.critic_vs.trainable_variables();
    let f = continuous_outer(&ac.critic, data, terms, beta);
    hypergradient_of(
        &params,
        &f,
        &|d| continuous_inner_loss(&ac.critic, data, terms, d),
        delta,
        cfg,
        lambda_max,
    )
}
