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
//! **Subnormals.** On x86-64 the CPU pass runs with the SSE control register's
//! flush-to-zero and denormals-are-zero bits set (what `torch.set_flush_denormal(True)`
//! sets), and restores the register after: an f32 operand or result below 2^−126
//! (≈ 1.2e−38) counts as zero. A moment that decays towards zero (m ← 0.9·m on a weight
//! with no gradient for a while, a last-layer gradient at an action whose softmax
//! probability is ~e^−100) otherwise lives in the subnormal range for ~150 steps, and
//! every subnormal operand costs a microcode assist: a 283,000-element pass (K = 4 at
//! 256-256) took 15–21 ms with subnormal moments against 0.36–0.58 ms with normal ones
//! (a microbenchmark of this loop, session 12), and in a K = 16 FrozenLake bench job this
//! pass had grown to 45 % of the time (perf, same session). The parameters do not move:
//! a subnormal m changes ψ by at most lr·2^−126/(ε·(1 − β1)) ≈ 1e−32 per step at
//! lr ≤ 1e−3, below the rounding of any weight above ~1e−25. The flush is element-wise, so a member's values
//! are still the same at K = 1 and among K. Other architectures run the pass with their
//! default floating-point mode.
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

    /// The first and second moments, one tensor per parameter (for the tests).
    #[cfg(test)]
    pub(crate) fn moments(&self) -> (&[Tensor], &[Tensor]) {
        (&self.m, &self.v)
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
        self.step_with(params, grads, Some(targets), follow)
    }

    /// One Adam step of `params` on `grads` with no target network (an actor, a
    /// temperature, a Lagrange multiplier).
    pub fn step_alone(&mut self, params: &[&Tensor], grads: &[Tensor]) -> Result<()> {
        self.step_with(params, grads, None, Follow::Keep)
    }

    fn step_with(
        &mut self,
        params: &[&Tensor],
        grads: &[Tensor],
        targets: Option<&[&Tensor]>,
        follow: Follow,
    ) -> Result<()> {
        let n = self.m.len();
        let targets_ok = targets.is_none_or(|t| t.len() == n);
        if params.len() != n || grads.len() != n || !targets_ok {
            return Err(RlError::Config(format!(
                "fused Adam over {n} tensors got {} parameters, {} gradients, {} targets",
                params.len(),
                grads.len(),
                targets.map_or(0, <[&Tensor]>::len)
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
            let (p, t, m, v) = (params[i], targets.map(|t| t[i]), &self.m[i], &self.v[i]);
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
fn cpu_pass(
    p: &Tensor,
    g: &Tensor,
    t: Option<&Tensor>,
    m: &Tensor,
    v: &Tensor,
    c: &Coeffs,
) -> Result<()> {
    let n = p.numel();
    let mut all = vec![p, g, m, v];
    all.extend(t);
    if all.iter().any(|x| {
        x.device() != Device::Cpu || x.kind() != Kind::Float || !x.is_contiguous() || x.numel() != n
    }) {
        return Err(RlError::Config(
            "fused Adam needs contiguous f32 CPU tensors of one size".into(),
        ));
    }
    let ptrs: Vec<usize> = all.iter().map(|x| x.data_ptr() as usize).collect();
    let k = ptrs.len();
    if (0..k).any(|i| (i + 1..k).any(|j| ptrs[i] == ptrs[j])) {
        return Err(RlError::Config(
            "fused Adam's parameter, gradient, target and moments must not alias".into(),
        ));
    }
    // SAFETY: each pointer is the start of a live, contiguous f32 buffer of `n` elements
    // (checked above; the tensors outlive this call), the four or five buffers are
    // distinct allocations (distinct starts of tensors that are not views of one another:
    // the parameters and targets are two VarStores' own variables, the moments are this
    // optimiser's own, the gradient is autograd's fresh output), and nothing else reads
    // or writes them during the loop (single-threaded, no autograd graph holds them).
    let f = |i: usize| unsafe { std::slice::from_raw_parts_mut(ptrs[i] as *mut f32, n) };
    let (p, g, m, v) = (f(0), &*f(1), f(2), f(3));
    match (k == 5).then(|| f(4)) {
        Some(t) => flushing_subnormals(|| match c.follow {
            Follow::Polyak(tau) => adam_lanes(p, g, m, v, t, c, |ti, pi| *ti += tau * (pi - *ti)),
            Follow::Copy => adam_lanes(p, g, m, v, t, c, |ti, pi| *ti = pi),
            Follow::Keep => adam_lanes(p, g, m, v, t, c, |_, _| {}),
        }),
        None => flushing_subnormals(|| adam_alone(p, g, m, v, c)),
    }
    Ok(())
}

/// MXCSR's flush-to-zero (bit 15) and denormals-are-zero (bit 6).
#[cfg(target_arch = "x86_64")]
const FTZ_DAZ: u32 = (1 << 15) | (1 << 6);

/// Runs `f` with subnormal f32 operands and results treated as zero (module docs), then
/// restores the caller's floating-point mode.
#[cfg(target_arch = "x86_64")]
fn flushing_subnormals(f: impl FnOnce()) {
    use std::arch::asm;
    let mut saved: u32 = 0;
    // SAFETY: `stmxcsr` stores the 32-bit MXCSR at the address of `saved`, a live u32.
    unsafe { asm!("stmxcsr [{}]", in(reg) &mut saved, options(nostack, preserves_flags)) };
    let flushing = saved | FTZ_DAZ;
    // SAFETY: `ldmxcsr` loads MXCSR from a live u32; the value is the current one with two
    // mode bits set (no reserved bit touched, so no #GP). The asm may read and write memory
    // and has side effects, so the compiler keeps `adam_lanes` (a call, never inlined) and
    // its loads and stores between this and the restore below.
    unsafe { asm!("ldmxcsr [{}]", in(reg) &flushing, options(nostack, preserves_flags)) };
    f();
    // SAFETY: as above, with the value `stmxcsr` read.
    unsafe { asm!("ldmxcsr [{}]", in(reg) &saved, options(nostack, preserves_flags)) };
}

#[cfg(not(target_arch = "x86_64"))]
fn flushing_subnormals(f: impl FnOnce()) {
    f();
}

/// Adam on every element, then `follow(ψ̄_i, ψ_i)`; one loop without branches, so that
/// LLVM vectorises it (each lane's arithmetic is the scalar one: no reassociation).
/// Never inlined, so that it runs inside [`flushing_subnormals`]'s mode switch.
#[inline(never)]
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
        adam_element(pi, gi, mi, vi, c);
        follow(ti, *pi);
    }
}

/// [`adam_lanes`] without a target.
#[inline(never)]
fn adam_alone(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: &Coeffs) {
    for (((pi, &gi), mi), vi) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
        adam_element(pi, gi, mi, vi, c);
    }
}

/// Adam's update of one element (the module docs' three lines), shared by both loops.
#[inline(always)]
fn adam_element(pi: &mut f32, gi: f32, mi: &mut f32, vi: &mut f32, c: &Coeffs) {
    *mi = *mi * c.beta1 + c.one_minus_beta1 * gi;
    *vi = *vi * c.beta2 + c.one_minus_beta2 * gi * gi;
    let denom = vi.sqrt() / c.sqrt_bc2 + c.eps;
    *pi -= c.step_size * (*mi / denom);
}

/// The same update as tensor ops (CUDA, MPS).
fn tensor_pass(p: &Tensor, g: &Tensor, t: Option<&Tensor>, m: &Tensor, v: &Tensor, c: &Coeffs) {
    tch::no_grad(|| {
        let mi = m * f64::from(c.beta1) + g * f64::from(c.one_minus_beta1);
        let vi = v * f64::from(c.beta2) + g * f64::from(c.one_minus_beta2) * g;
        let denom = vi.sqrt() / f64::from(c.sqrt_bc2) + f64::from(c.eps);
        let pi = p - (&mi / denom) * f64::from(c.step_size);
        set(m, &mi);
        set(v, &vi);
        set(p, &pi);
        match (t, &c.follow) {
            (Some(t), Follow::Polyak(tau)) => set(t, &(t + (&pi - t) * f64::from(*tau))),
            (Some(t), Follow::Copy) => set(t, &pi),
            _ => {}
        }
    });
}

/// `dst ← src` in place.
fn set(dst: &Tensor, src: &Tensor) {
    let mut d = dst.shallow_clone();
    d.copy_(src);
}
