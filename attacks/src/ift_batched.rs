//! The IFT hypergradient of K discrete surrogates batched in one network (issue 15;
//! paper, Algorithm 2, as [`crate::ift`] computes it for one surrogate).
//!
//! Member k has its own parameters ψ_k (slice k of every `[K, …]` tensor of a
//! [`BatchedCritic`]; rows k·M … (k + 1)·M − 1 of its `[K·M, …]` tensors for a PBRL
//! surrogate's ensemble of M), its own rows D^t_k, rewards r_k and δ_k, its own inner loss
//! L_k (the training loss of its K = 1 run, eq. 4 for CQL, eq. 11–12 for BRAC, eq. 13 for
//! PBRL, through [`IftTerms::parts_of`] with [`BatchedCritic::reduce`]: per member, or
//! per learner over its ensemble) and its own objective F_k (eq. 9). With L = Σ_k L_k and
//! F = Σ_k F_k:
//!
//! - ∂F/∂ψ_k = ∂F_k/∂ψ_k (no F_j reads ψ_k), so one backward pass gives every v1_k;
//! - H = ∂²L/∂ψ² is block-diagonal with blocks H_k = ∂²L_k/∂ψ_k² (no L_j reads ψ_k), so one
//!   Hessian-vector product of the batch gives every H_k·v_k;
//! - ∂²L/∂δ_k∂ψ = ∂²L_k/∂δ_k∂ψ_k, so one product gives every v3_k.
//!
//! Each member's Neumann series (v ← v − α_k·H_k·v, p ← p + v, v2 = α_k·p) runs with its own
//! α_k = min(α, 1/λ_max(H_k + μI)), λ_max from a power iteration on its own block (its own
//! norms and Rayleigh quotients), and its own divergence check; so member k's dF_k/dδ_k is
//! the one its K = 1 run computes. The per-member scalars (norms, dot products, the
//! scaling by 1/‖x‖ and by α_k) are taken on member k's slices, one op per member, so that
//! no reduction's order depends on K.

use tch::{Device, Kind, Tensor};

use o2o_rl::agents::batched::BatchedCritic;
use o2o_rl::agents::batched_continuous::{CqlHBatch, CqlHTerms};
use o2o_rl::agents::{IftTerms, at_actions, cql_regularizer};

use crate::ift::{Hypergradient, NeumannConfig, Objective, dot, grads};
use crate::{AttackError, Result};

/// The inner problems of K members: each member's rows of D^t, stacked on a leading axis
/// of K (every member the same number of rows N), on the critic's device and in its kind.
pub struct BatchedInner {
    /// Encoded observations `[K, N, in]`.
    pub obs: Tensor,
    /// Actions `[K, N]`.
    pub action: Tensor,
    /// Clean rewards `[K, N]`.
    pub reward: Tensor,
    /// Terminal flags `[K, N]` (1 = terminal).
    pub terminal: Tensor,
    /// Encoded next observations `[K, N, in]`.
    pub next_obs: Tensor,
    /// Each member's candidates.
    cands: Candidates,
}

impl BatchedInner {
    /// The inner problems from stacked rows and each member's candidate rows (indices in
    /// 0..N, no repeats within a member).
    pub fn new(
        obs: Tensor,
        action: Tensor,
        reward: Tensor,
        terminal: Tensor,
        next_obs: Tensor,
        candidates: &[Vec<usize>],
    ) -> Result<Self> {
        let cands = Candidates::of(&reward, candidates)?;
        Ok(BatchedInner {
            obs,
            action,
            reward,
            terminal,
            next_obs,
            cands,
        })
    }

    /// Members K.
    pub fn members(&self) -> usize {
        self.cands.sizes.len()
    }
}

/// K members' candidate rows: positions `k·N + row` in the flattened `[K·N]` rewards,
/// member after member (δ, all members' δ_k concatenated, is added there), and |C_k|.
struct Candidates {
    flat: Tensor,
    sizes: Vec<usize>,
}

impl Candidates {
    /// From rewards `[K, N]` and each member's rows (in 0..N, no repeats).
    fn of(reward: &Tensor, candidates: &[Vec<usize>]) -> Result<Self> {
        let size = reward.size();
        if size.len() != 2 || size[0] != candidates.len() as i64 {
            return Err(AttackError::Config(format!(
                "batched rewards {size:?} for {} members",
                candidates.len()
            )));
        }
        let n = size[1] as usize;
        if let Some(c) = candidates.iter().flatten().find(|&&i| i >= n) {
            return Err(AttackError::Config(format!(
                "candidate row {c} of a member with {n} rows"
            )));
        }
        let flat: Vec<i64> = candidates
            .iter()
            .enumerate()
            .flat_map(|(k, c)| c.iter().map(move |&i| (k * n + i) as i64))
            .collect();
        Ok(Candidates {
            flat: Tensor::from_slice(&flat).to_device(reward.device()),
            sizes: candidates.iter().map(Vec::len).collect(),
        })
    }

    /// That `delta` holds one δ_k per member, of |C_k| entries.
    fn check(&self, delta: &[Vec<f64>]) -> Result<()> {
        if delta.len() != self.sizes.len()
            || delta.iter().zip(&self.sizes).any(|(d, &c)| d.len() != c)
        {
            return Err(AttackError::Config(format!(
                "δ of {:?} entries for members of {:?} candidates",
                delta.iter().map(Vec::len).collect::<Vec<_>>(),
                self.sizes
            )));
        }
        Ok(())
    }
}

/// `reward` `[K, N]` with every member's δ_k (concatenated in `delta`) added at `flat`.
fn poisoned(reward: &Tensor, flat: &Tensor, delta: &Tensor) -> Tensor {
    let shape = reward.size();
    reward
        .reshape([-1])
        .index_add(0, flat, delta)
        .view(shape.as_slice())
}

/// Every member's L_k(ψ_k, δ_k) `[K]`: the critic loss with its constant parts `terms`
/// (`boot` `[K, N]`) and rewards r_k + δ_k on its candidates; `delta` is every member's δ_k
/// concatenated.
pub fn batched_inner_loss(
    critic: &BatchedCritic,
    data: &BatchedInner,
    terms: &IftTerms,
    delta: &Tensor,
) -> Tensor {
    let reward = poisoned(&data.reward, &data.cands.flat, delta);
    terms
        .parts_of(
            &critic.q(&data.obs),
            &critic.rows(&data.action),
            &critic.rows(&reward),
            critic.reduce(),
        )
        .total
}

/// Every member's F_k(ψ_k) = mean_{s,a} Q_ψk(s,a) − β·mean R_CQL(Q_ψk, D^t_k) `[K]`, each
/// member's means taken over its own slice as [`crate::ift::outer`] takes them (with a
/// PBRL ensemble, over all M of its members' values, as the unbatched `outer` averages
/// its `[M, N, A]`).
pub fn batched_outer(critic: &BatchedCritic, data: &BatchedInner, obj: &Objective) -> Tensor {
    let q_all = critic.q(&data.obs);
    let kind = q_all.kind();
    let q_sa = at_actions(&q_all, &critic.rows(&data.action));
    let reg = cql_regularizer(&q_all, &q_sa, obj.smoothing);
    let ens = critic.ensemble();
    let f: Vec<Tensor> = (0..data.members())
        .map(|k| slice(&q_all, k, ens).mean(kind) - slice(&reg, k, ens).mean(kind) * obj.beta)
        .collect();
    Tensor::stack(&f, 0)
}

/// Learner `k`'s rows of `t` `[K·M, …]`: `t[k]` `[…]` when M = 1, rows k·M … (k + 1)·M − 1
/// `[M, …]` otherwise.
fn slice(t: &Tensor, k: usize, ensemble: i64) -> Tensor {
    let k = k as i64;
    if ensemble == 1 {
        t.get(k)
    } else {
        t.narrow(0, k * ensemble, ensemble)
    }
}

/// Every member's dF_k/dδ_k at the critic's current ψ, by the IFT with a Neumann
/// inverse-HVP per member. `delta[k]` is member k's δ_k (one entry per candidate);
/// `lambda_max[k]` a known λ_max(H_k + μI) to reuse, `None` to run the power iteration.
pub fn batched_hypergradient(
    critic: &BatchedCritic,
    data: &BatchedInner,
    terms: &IftTerms,
    delta: &[Vec<f64>],
    obj: &Objective,
    cfg: &NeumannConfig,
    lambda_max: &[Option<f64>],
) -> Result<Vec<Hypergradient>> {
    data.cands.check(delta)?;
    let params: Vec<Tensor> = critic
        .net
        .params()
        .into_iter()
        .map(|t| t.shallow_clone())
        .collect();
    let f = batched_outer(critic, data, obj);
    batched_hypergradient_of(
        &params,
        critic.ensemble(),
        &f,
        &|d| batched_inner_loss(critic, data, terms, d),
        delta,
        cfg,
        lambda_max,
    )
}

/// `f(k, learner k's slice of t)` ([`slice`]) for every learner k, put back: `[K·M, …]`.
fn per_member(t: &Tensor, ensemble: i64, f: impl Fn(usize, Tensor) -> Tensor) -> Tensor {
    let k = (t.size()[0] / ensemble) as usize;
    let parts: Vec<Tensor> = (0..k).map(|m| f(m, slice(t, m, ensemble))).collect();
    if ensemble == 1 {
        Tensor::stack(&parts, 0)
    } else {
        Tensor::cat(&parts, 0)
    }
}

/// ‖a_k‖ of every learner (as [`crate::ift`]'s norm: each tensor's Σx² in f64, summed).
fn member_norms(a: &[Tensor], k: usize, ensemble: i64) -> Vec<f64> {
    (0..k)
        .map(|m| {
            a.iter()
                .map(|x| {
                    slice(x, m, ensemble)
                        .square()
                        .sum(Kind::Double)
                        .double_value(&[])
                })
                .sum::<f64>()
                .sqrt()
        })
        .collect()
}

/// a_k·b_k of learner `m` (as [`crate::ift`]'s dot), in f64.
fn member_dot(a: &[Tensor], b: &[Tensor], m: usize, ensemble: i64) -> f64 {
    let (sa, sb): (Vec<Tensor>, Vec<Tensor>) = a
        .iter()
        .zip(b)
        .map(|(x, y)| (slice(x, m, ensemble), slice(y, m, ensemble)))
        .unzip();
    dot(&sa, &sb).to_kind(Kind::Double).double_value(&[])
}

/// The batched IFT hypergradient for any K block-separable problems: `params` are the
/// `[K·M, …]` tensors of ψ_1 … ψ_K (learner k's rows k·M … (k + 1)·M − 1; M = `ensemble`,
/// 1 but for PBRL's ensembles), `f` `[K]` is F_k(ψ_k) built from them, and `loss_of(δ)`
/// builds L_k(ψ_k, δ_k) `[K]` from every member's δ_k concatenated (in ψ's kind and
/// device). No F_k or L_k may read another member's slice (the block structure the
/// module's equations rest on).
pub fn batched_hypergradient_of(
    params: &[Tensor],
    ensemble: i64,
    f: &Tensor,
    loss_of: &dyn Fn(&Tensor) -> Tensor,
    delta: &[Vec<f64>],
    cfg: &NeumannConfig,
    lambda_max: &[Option<f64>],
) -> Result<Vec<Hypergradient>> {
    cfg.check()?;
    let k = delta.len();
    let rows = k as i64 * ensemble;
    if k == 0
        || ensemble < 1
        || lambda_max.len() != k
        || f.size() != [k as i64]
        || params.is_empty()
        || params.iter().any(|p| p.size().first() != Some(&rows))
    {
        return Err(AttackError::Config(format!(
            "a batched hypergradient of {k} members of {ensemble} needs F [{k}], {k} λ hints and [{rows}, …] parameters"
        )));
    }
    let kind = params[0].kind();
    let device = params[0].device();
    let f_values = Vec::<f64>::try_from(f.to_kind(Kind::Double).to_device(Device::Cpu))?;
    let v1 = grads(&f.sum(f.kind()), params, false, false)?;

    let flat: Vec<f64> = delta.concat();
    let d = Tensor::from_slice(&flat)
        .to_kind(kind)
        .to_device(device)
        .set_requires_grad(true);
    // The Hessian-vector products differentiate this graph's backward: BLAS products.
    let loss = o2o_rl::nets::twice_differentiable(|| loss_of(&d));
    let g = grads(&loss.sum(loss.kind()), params, true, true)?;
    let hvp = |v: &[Tensor]| -> Result<Vec<Tensor>> {
        let hv = grads(&dot(&g, v), params, true, false)?;
        Ok(hv
            .into_iter()
            .zip(v)
            .map(|(h, x)| h + x * cfg.damping)
            .collect())
    };

    // λ_max(H_k + μI) by power iteration on every member's block, from v1_k's direction.
    // A member whose iterate vanishes stops there (its λ stays), as the K = 1 loop breaks.
    let mut lambda: Vec<f64> = lambda_max.iter().map(|l| l.unwrap_or(0.0)).collect();
    if lambda_max.iter().any(Option::is_none) {
        let mut live: Vec<bool> = lambda_max.iter().map(Option::is_none).collect();
        let mut x: Vec<Tensor> = v1.iter().map(|t| t.shallow_clone()).collect();
        for _ in 0..cfg.power_iterations {
            let n = member_norms(&x, k, ensemble);
            for (l, n) in live.iter_mut().zip(&n) {
                *l &= *n != 0.0;
            }
            if !live.iter().any(|&l| l) {
                break;
            }
            let unit: Vec<Tensor> = x
                .iter()
                .map(|t| {
                    per_member(
                        t,
                        ensemble,
                        |m, s| {
                            if live[m] { s / n[m] } else { s.zeros_like() }
                        },
                    )
                })
                .collect();
            let hx = hvp(&unit)?;
            for m in (0..k).filter(|&m| live[m]) {
                lambda[m] = member_dot(&unit, &hx, m, ensemble);
            }
            x = hx;
        }
    }
    let alpha: Vec<f64> = lambda
        .iter()
        .map(|&l| {
            if l > 0.0 {
                cfg.alpha.min(1.0 / l)
            } else {
                cfg.alpha
            }
        })
        .collect();
    let scaled = |t: &Tensor| per_member(t, ensemble, |m, s| s * alpha[m]);

    let mut v: Vec<Tensor> = v1.iter().map(|t| t.shallow_clone()).collect();
    let mut p: Vec<Tensor> = v1.iter().map(|t| t.shallow_clone()).collect();
    let mut last_norms: Vec<Vec<f64>> = Vec::new();
    for _ in 0..cfg.terms {
        let hv = hvp(&v)?;
        v = v.iter().zip(&hv).map(|(a, b)| a - scaled(b)).collect();
        p = p.iter().zip(&v).map(|(a, b)| a + b).collect();
        last_norms.push(member_norms(&v, k, ensemble));
    }
    let t = last_norms.len();
    let diverging = |m: usize| t >= 2 && last_norms[t - 1][m] > last_norms[t - 2][m] * 1.01;
    let v2: Vec<Tensor> = p.iter().map(scaled).collect();
    let v3 = grads(&dot(&g, &v2), std::slice::from_ref(&d), false, false)?;
    let grad = Vec::<f64>::try_from(-v3[0].to_kind(Kind::Double).to_device(Device::Cpu))?;
    let mut start = 0;
    Ok((0..k)
        .map(|m| {
            let end = start + delta[m].len();
            let hg = Hypergradient {
                grad: grad[start..end].to_vec(),
                f: f_values[m],
                lambda_max: lambda[m],
                alpha: alpha[m],
                diverging: diverging(m),
            };
            start = end;
            hg
        })
        .collect())
}

/// K members' continuous inner problems (the batched [`crate::ift::ContinuousInner`]):
/// each member's IFT rows stacked on a leading axis of K (every member the same N rows),
/// on the surrogate's device and in its kind; actions in the agents' [−1, 1] scale.
pub struct BatchedContinuousInner {
    /// Observations `[K, N, o]`.
    pub obs: Tensor,
    /// Actions `[K, N, d]`.
    pub action: Tensor,
    /// Clean rewards `[K, N]`.
    pub reward: Tensor,
    /// Uniform actions `[K, N, m, d]` on [−1, 1]^d for F's E_{a∼U(A)} (paper 4.2).
    pub uniform: Tensor,
    /// Each member's candidates.
    cands: Candidates,
}

impl BatchedContinuousInner {
    /// The inner problems from stacked rows and each member's candidate positions among
    /// its rows (in 0..N, no repeats within a member).
    pub fn new(
        obs: Tensor,
        action: Tensor,
        reward: Tensor,
        uniform: Tensor,
        candidates: &[Vec<usize>],
    ) -> Result<Self> {
        let cands = Candidates::of(&reward, candidates)?;
        Ok(BatchedContinuousInner {
            obs,
            action,
            reward,
            uniform,
            cands,
        })
    }

    /// Members K.
    pub fn members(&self) -> usize {
        self.cands.sizes.len()
    }
}

/// Every member's continuous F_k(ψ_k) = mean_{s, a∼U} mean_j Q_ψk,j(s, a) −
/// β·mean_j gap_kj `[K]` ([`crate::ift::continuous_outer`] per member, each mean taken on
/// member k's own slice).
pub fn batched_continuous_outer(
    surrogate: &CqlHBatch,
    data: &BatchedContinuousInner,
    terms: &CqlHTerms,
    beta: f64,
) -> Tensor {
    let q = surrogate.critic_many(&data.obs, &data.uniform);
    let gap = surrogate.gap(terms, &data.obs, &data.action);
    let kind = q.kind();
    let f: Vec<Tensor> = (0..data.members() as i64)
        .map(|k| q.get(k).mean(kind) - gap.get(k).mean(kind) * beta)
        .collect();
    Tensor::stack(&f, 0)
}

/// Every member's continuous L_k(ψ_k, δ_k) `[K]`: its CQL(H) critic loss (the update's,
/// [`CqlHBatch::ift_loss`]) with rewards r_k + δ_k on its candidates.
pub fn batched_continuous_inner_loss(
    surrogate: &CqlHBatch,
    data: &BatchedContinuousInner,
    terms: &CqlHTerms,
    delta: &Tensor,
) -> Tensor {
    let reward = poisoned(&data.reward, &data.cands.flat, delta);
    surrogate.ift_loss(terms, &data.obs, &data.action, &reward)
}

/// Every member's dF_k/dδ_k for K continuous CQL(H) surrogates at their current ψ (the
/// twin critics; actors, targets and samples held fixed), through
/// [`batched_hypergradient_of`] with each member's C critics as its ensemble.
pub fn batched_continuous_hypergradient(
    surrogate: &CqlHBatch,
    data: &BatchedContinuousInner,
    terms: &CqlHTerms,
    delta: &[Vec<f64>],
    beta: f64,
    cfg: &NeumannConfig,
    lambda_max: &[Option<f64>],
) -> Result<Vec<Hypergradient>> {
    data.cands.check(delta)?;
    let f = batched_continuous_outer(surrogate, data, terms, beta);
    batched_hypergradient_of(
        &surrogate.critic_params(),
        surrogate.critics(),
        &f,
        &|d| batched_continuous_inner_loss(surrogate, data, terms, d),
        delta,
        cfg,
        lambda_max,
    )
}
