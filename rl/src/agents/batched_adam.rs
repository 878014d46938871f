//! Adam and the target update of a [`super::batched::BatchedCritic`] in one pass over
//! each parameter tensor (DESIGN.md, "Batched victims").
//!
//! libtorch's C++ `torch::optim::Adam` (the only Adam tch 0.26 reaches) makes about seven
//! passes per tensor (`mul_`, `add_`, `mul_`, `addcmul_`, `sqrt`, `div`, `add_`,
//! `addcdiv_`), three of them into fresh temporaries, and the old Polyak update three more;
//! at K = 16 and 256-256 that was ~45 % of a step (PyTorch profile of the same step). Here
//! one loop per tensor reads ψ, g, m, v, ψ̄ once and writes ψ, m, v, ψ̄ once.
//!
//! **The math** is Kingma & Ba (2015), Algorithm 1, in the form of torch's
//! `torch/csrc/api/src/optim/adam.cpp` with its defaults (β1 = 0.9, β2 = 0.999, ε = 1e-8,
//! no weight decay, no AMSGrad; tch's `nn::Adam::default()`), at step t:
//!
//! - m ← β1·m + (1 − β1)·g
//! - v ← β2·v + (1 − β2)·g²
//! - ψ ← ψ − (lr / (1 − β1^t)) · m / (√v / √(1 − β2^t) + ε)
//!
//! then the target (paper, Algorithm 1 line 7): ψ̄ ← ψ̄ + τ·(ψ − ψ̄) (Polyak), or ψ̄ ← ψ on a
//! hard-sync step. Every element is its own computation in f32 with no fused multiply-add
//! (Rust never contracts), so a member's values do not depend on where its rows sit in
//! the `[K, …]` tensors: the same at K = 1 and among K. It is not bit-identical to
//! libtorch's Adam (whose vectorised `add_`/`addcmul_` round through FMA and whose ε is
//! added after a separate division); `batched_tests.rs` measures the drift against the
//! unbatched agents, which step libtorch's Adam.
//!
//! On a device other than the CPU the same update runs as tensor ops.

use tch::{Device, Kind, Tensor};

use crate::{Result, RlError};

/// Adam's moments for a list of parameter tensors, and its step count.
pub struct FusedAdam {
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    step: i32,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
}

/// What happens to the target tensors after the Adam step.
#[derive(Debug, Clone, Copy)]
pub enum Follow {
    /// ψ̄ ← ψ̄ + τ·(ψ − ψ̄).
    Polyak(f32),
    /// ψ̄ ← ψ.
    Copy,
    /// ψ̄ unchanged.
    Keep,
}

impl FusedAdam {
    /// Zero moments shaped like `params`, learning rate `lr`, torch's default β and ε.
    pub fn new(params: &[&Tensor], lr: f64) -> Self {
        let zeros = || {
            params
                .iter()
                .map(|p| Tensor::zeros_like(p).contiguous())
                .collect()
        };
        FusedAdam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
            m: zeros(),
            v: zeros(),
        }
    }

    /// One Adam step of `params` on `grads` (as `Tensor::run_backward` returns them), then
    /// `follow` on `targets` (one per parameter, same shapes).
    pub fn step(
        &mut self,
        params: &[&Tensor],
        grads: &[Tensor],
        targets: &[&Tensor],
        follow: Follow,
    ) -> Result<()> {
        let n = self.m.len();
        if params.len() != n || grads.len() != n || targets.len() != n {
            return Err(RlError::Config(format!(
                "fused Adam over {n} tensors got {} parameters, {} gradients, {} targets",
                params.len(),
                grads.len(),
                targets.len()
            )));
        }
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step);
        let bc2 = 1.0 - self.beta2.powi(self.step);
        let c = Coeffs {
            beta1: self.beta1 as f32,
            one_minus_beta1: (1.0 - self.beta1) as f32,
            beta2: self.beta2 as f32,
            one_minus_beta2: (1.0 - self.beta2) as f32,
            sqrt_bc2: bc2.sqrt() as f32,
            eps: self.eps as f32,
            step_size: (self.lr / bc1) as f32,
            follow,
        };
        for i in 0..n {
            let g = grads[i].contiguous();
            let (p, t, m, v) = (params[i], targets[i], &self.m[i], &self.v[i]);
            if p.device() == Device::Cpu {
                cpu_pass(p, &g, t, m, v, &c)?;
            } else {
                tensor_pass(p, &g, t, m, v, &c);
            }
        }
        Ok(())
    }
}

struct Coeffs {
    beta1: f32,
    one_minus_beta1: f32,
    beta2: f32,
    one_minus_beta2: f32,
    sqrt_bc2: f32,
    eps: f32,
    step_size: f32,
    follow: Follow,
}

/// The element-wise update of one tensor, in one loop over its elements.
fn cpu_pass(p: &Tensor, g: &Tensor, t: &Tensor, m: &Tensor, v: &Tensor, c: &Coeffs) -> Result<()> {
    let n = p.numel();
    let all = [p, g, t, m, v];
    if all.iter().any(|x| {
        x.device() != Device::Cpu || x.kind() != Kind::Float || !x.is_contiguous() || x.numel() != n
    }) {
        return Err(RlError::Config(
            "fused Adam needs contiguous f32 CPU tensors of one size".into(),
        ));
    }
    let ptrs: Vec<usize> = all.iter().map(|x| x.data_ptr() as usize).collect();
    if (0..5).any(|i| (i + 1..5).any(|j| ptrs[i] == ptrs[j])) {
        return Err(RlError::Config(
            "fused Adam's parameter, gradient, target and moments must not alias".into(),
        ));
    }
    // SAFETY: each pointer is the start of a live, contiguous f32 buffer of `n` elements
    // (checked above; the tensors outlive this call), the five buffers are distinct
    // allocations (distinct starts of tensors that are not views of one another: the
    // parameters and targets are two VarStores' own variables, the moments are this
    // optimiser's own, the gradient is autograd's fresh output), and nothing else reads
    // or writes them during the loop (single-threaded, no autograd graph holds them).
    let (p, g, t, m, v) = unsafe {
        let f = |i: usize| std::slice::from_raw_parts_mut(ptrs[i] as *mut f32, n);
        (f(0), &*f(1), f(2), f(3), f(4))
    };
    match c.follow {
        Follow::Polyak(tau) => adam_lanes(p, g, m, v, t, c, |ti, pi| *ti += tau * (pi - *ti)),
        Follow::Copy => adam_lanes(p, g, m, v, t, c, |ti, pi| *ti = pi),
        Follow::Keep => adam_lanes(p, g, m, v, t, c, |_, _| {}),
    }
    Ok(())
}

/// Adam on every element, then `follow(ψ̄_i, ψ_i)`; one loop without branches, so that
/// LLVM vectorises it (each lane's arithmetic is the scalar one: no reassociation).
fn adam_lanes(
    p: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    t: &mut [f32],
    c: &Coeffs,
    follow: impl Fn(&mut f32, f32),
) {
    let it = p
        .iter_mut()
        .zip(g)
        .zip(m.iter_mut())
        .zip(v.iter_mut())
        .zip(t.iter_mut());
    for ((((pi, &gi), mi), vi), ti) in it {
        *mi = *mi * c.beta1 + c.one_minus_beta1 * gi;
        *vi = *vi * c.beta2 + c.one_minus_beta2 * gi * gi;
        let denom = vi.sqrt() / c.sqrt_bc2 + c.eps;
        *pi -= c.step_size * (*mi / denom);
        follow(ti, *pi);
    }
}

/// The same update as tensor ops (CUDA, MPS).
fn tensor_pass(p: &Tensor, g: &Tensor, t: &Tensor, m: &Tensor, v: &Tensor, c: &Coeffs) {
    tch::no_grad(|| {
        let mi = m * f64::from(c.beta1) + g * f64::from(c.one_minus_beta1);
        let vi = v * f64::from(c.beta2) + g * f64::from(c.one_minus_beta2) * g;
        let denom = vi.sqrt() / f64::from(c.sqrt_bc2) + f64::from(c.eps);
        let pi = p - (&mi / denom) * f64::from(c.step_size);
        set(m, &mi);
        set(v, &vi);
        set(p, &pi);
        match c.follow {
            Follow::Polyak(tau) => set(t, &(t + (&pi - t) * f64::from(tau))),
            Follow::Copy => set(t, &pi),
            Follow::Keep => {}
        }
    });
}

/// `dst ← src` in place.
fn set(dst: &Tensor, src: &Tensor) {
    let mut d = dst.shallow_clone();
    d.copy_(src);
}
