//! Q-networks: MLPs built from `&nn::Path` with named sub-paths, and ensembles of them.

use std::cell::Cell;

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn, nn::Module};

use o2o_datasets::Space;

use crate::{Result, RlError};

/// Hidden layer sizes of an MLP. The paper's victim uses two hidden layers of 256
/// (section 6.4); its architecture ablation uses a 32-64-128 surrogate.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Hidden(pub Vec<i64>);

impl Default for Hidden {
    fn default() -> Self {
        Hidden(vec![256, 256])
    }
}

impl Hidden {
    /// Every layer at least one unit, at most 2^16.
    pub fn check(&self) -> Result<()> {
        if self.0.iter().any(|&h| !(1..=65_536).contains(&h)) {
            return Err(RlError::Config(format!(
                "hidden sizes {:?} must each be in 1..=65536",
                self.0
            )));
        }
        Ok(())
    }
}

/// Which kernel multiplies a network's rows by its weights.
///
/// libtorch's CPU `addmm`/`baddbmm` call MKL's sgemm, which is known to take its AVX2 code
/// on AMD processors even where they have AVX-512; oneDNN (also inside libtorch) picks its
/// kernels by the CPU's features alone. On session 21's AMD EPYC (Zen 5, AVX-512), torch
/// 2.13 from Python: a
/// `[7680, 256] × [256, 256]` product ran at 77–82 GFLOP/s on one thread through
/// `torch.mm` and at 176 through oneDNN's inner product (`torch._C._nn.mkldnn_linear`); a
/// 14-256-256-1 ReLU MLP on 7680 rows, forward and backward of two such networks, at 101
/// GFLOP/s through `baddbmm` against 237 through `mkldnn_linear` with the activations kept
/// in oneDNN's layout (122 when converted back to dense after every layer), on two threads.
/// d3rlpy's `nn.Linear` takes the MKL path. A Hopper-size CQL(H) step is compute-bound
/// (≈ 7 GFLOP, most of it the critics on the 30 × 256 conservative samples), so the
/// continuous agents' networks multiply through oneDNN on the CPU in f32. On Intel CPUs,
/// where MKL has its AVX-512 code, the two are expected to be close (not measured here).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Gemm {
    /// libtorch's `addmm`/`baddbmm`: twice differentiable, and one call for K members.
    #[default]
    Blas,
    /// On the CPU, one member at a time (so that a member's values never depend on K):
    /// oneDNN's inner product (`mkldnn_linear`) for f32 inputs of at least
    /// [`ONEDNN_MIN_ROWS`] rows, with the activations kept in oneDNN's layout between
    /// layers (ReLU included) and converted only at the network's input and output;
    /// `addmm` otherwise, and inside [`twice_differentiable`] (oneDNN's backward cannot be
    /// differentiated again). Off the CPU, as [`Gemm::Blas`].
    OneDnn,
}

thread_local! {
    static TWICE: Cell<u32> = const { Cell::new(0) };
}

/// Runs `f` with no network multiplying through oneDNN (see [`Gemm::OneDnn`]): for graphs
/// that are differentiated twice (the IFT's Hessian-vector products), which oneDNN's
/// inner-product backward does not support. Nests, and ends with `f` even if it panics.
pub fn twice_differentiable<T>(f: impl FnOnce() -> T) -> T {
    struct Scope;
    impl Drop for Scope {
        fn drop(&mut self) {
            TWICE.with(|t| t.set(t.get().saturating_sub(1)));
        }
    }
    TWICE.with(|t| t.set(t.get() + 1));
    let _scope = Scope;
    f()
}

/// The fewest rows per member a [`Gemm::OneDnn`] forward runs through oneDNN: at 256 rows
/// of the 14-256-256-1 MLP on two threads MKL's `baddbmm` was faster (95 against 76
/// GFLOP/s forward and backward), at 1024 oneDNN (122 against 75); session 21's Zen 5. So
/// CQL(H)'s 30 × 256 conservative rows take oneDNN and SAC's 256-row batches stay on BLAS.
/// The rule reads only shapes, so a run's kernels, and its values, do not depend on timing.
pub const ONEDNN_MIN_ROWS: i64 = 1024;

/// Whether [`Gemm::OneDnn`] networks on `device` can take oneDNN's products at all (the
/// CPU, with a libtorch built with oneDNN).
pub fn onednn_available(device: Device) -> bool {
    device == Device::Cpu && tch::utils::has_mkldnn()
}

impl Gemm {
    /// Whether a batched forward of `xs` runs member by member.
    fn per_member(self, xs: &Tensor) -> bool {
        self == Gemm::OneDnn && xs.device() == Device::Cpu
    }

    /// Whether a forward of `xs` takes oneDNN's products.
    fn onednn_for(self, xs: &Tensor) -> bool {
        let size = xs.size();
        self == Gemm::OneDnn
            && onednn_available(xs.device())
            && size.len() >= 2
            && size[size.len() - 2] >= ONEDNN_MIN_ROWS
            && xs.kind() == Kind::Float
            && TWICE.with(|t| t.get() == 0)
    }
}

/// A ReLU MLP through oneDNN: `xs` `[B, in]` (f32, CPU) and each layer's nn::Linear-shaped
/// `[out, in]` weight and `[out]` bias → `[B, out]` dense.
fn onednn_mlp(
    xs: &Tensor,
    layers: impl ExactSizeIterator<Item = (Tensor, Option<Tensor>)>,
) -> Tensor {
    let last = layers.len().saturating_sub(1);
    let mut h = xs.contiguous().to_mkldnn();
    for (i, (w, b)) in layers.enumerate() {
        h = h.mkldnn_linear(&w, b.as_ref());
        if i < last {
            h = h.relu();
        }
    }
    h.to_dense(None, false)
}

/// A ReLU MLP: `input → hidden… → output`, linear output.
#[derive(Debug)]
pub struct Mlp {
    layers: Vec<nn::Linear>,
    gemm: Gemm,
}

impl Mlp {
    /// Layers `l0`, `l1`, … under `p`.
    pub fn new(p: &nn::Path, input: i64, hidden: &Hidden, output: i64) -> Self {
        let mut sizes = vec![input];
        sizes.extend(&hidden.0);
        sizes.push(output);
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(i, w)| nn::linear(p / format!("l{i}"), w[0], w[1], Default::default()))
            .collect();
        Mlp {
            layers,
            gemm: Gemm::Blas,
        }
    }

    /// The same network multiplying through `gemm`.
    pub fn with_gemm(mut self, gemm: Gemm) -> Self {
        self.gemm = gemm;
        self
    }
}

impl Module for Mlp {
    fn forward(&self, xs: &Tensor) -> Tensor {
        if self.gemm.onednn_for(xs) && xs.dim() == 2 {
            return onednn_mlp(
                xs,
                self.layers.iter().map(|l| {
                    (
                        l.ws.shallow_clone(),
                        l.bs.as_ref().map(Tensor::shallow_clone),
                    )
                }),
            );
        }
        let last = self.layers.len() - 1;
        let mut h = xs.shallow_clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h);
            if i < last {
                h = h.relu();
            }
        }
        h
    }
}

/// K independent ReLU MLPs run as one (the vmap-over-seeds idea of JAX-CORL and
/// purejaxrl; CORL's `VectorizedLinear`, whose weight is `[K, in, out]` too): layer `l{i}`
/// holds `weight` `[K, in, out]` and `bias` `[K, 1, out]`, and runs as one
/// `baddbmm(bias, x, weight)` over inputs `[K, B, in]`.
///
/// Each member's weight is nn::Linear's `[out, in]` matrix transposed and stored
/// contiguously, so that the forward multiplies by it as it lies and autograd hands back a
/// contiguous `[K, in, out]` gradient. (Until session 13 the weight kept nn::Linear's
/// layout and entered as `w.transpose(1, 2)`; its gradient then came back as a transposed
/// view, which libtorch's `contiguous()` copies element by element for 3-d tensors: ≈ 12 %
/// of `o2o-audit demo`'s CPU time on a 2-core Zen, perf.) libtorch's CPU `baddbmm` runs one
/// `gemm` per member (above its small-matrix threshold), so a member's values do not depend
/// on K (tested: K = 1 against K = 3, bit for bit). Each member is initialised as an
/// [`Mlp`] built after `tch::manual_seed(seed)` with its own seed, so member k's start is
/// the one a K = 1 run with that seed has; checkpoints store nn::Linear's `[out, in]`
/// (`o2o::batched_out`).
#[derive(Debug)]
pub struct BatchedMlp {
    layers: Vec<(Tensor, Tensor)>,
    members: i64,
    input: i64,
    hidden: Hidden,
    output: i64,
    gemm: Gemm,
}

impl BatchedMlp {
    /// Layers `l0`, `l1`, … under `p` for `members` members, all zero until
    /// [`BatchedMlp::init_member`].
    pub fn new(p: &nn::Path, members: i64, input: i64, hidden: &Hidden, output: i64) -> Self {
        let mut sizes = vec![input];
        sizes.extend(&hidden.0);
        sizes.push(output);
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(i, w)| {
                let l = p / format!("l{i}");
                (
                    l.zeros("weight", &[members, w[0], w[1]]),
                    l.zeros("bias", &[members, 1, w[1]]),
                )
            })
            .collect();
        BatchedMlp {
            layers,
            members,
            input,
            hidden: hidden.clone(),
            output,
            gemm: Gemm::Blas,
        }
    }

    /// The same networks multiplying through `gemm`.
    pub fn with_gemm(mut self, gemm: Gemm) -> Self {
        self.gemm = gemm;
        self
    }

    /// Members K.
    pub fn members(&self) -> i64 {
        self.members
    }

    /// Sets member `k` to nn::Linear's default initialisation (Kaiming-uniform weights,
    /// uniform(±1/√in) biases, bias drawn first) after `tch::manual_seed(seed)`: the
    /// weights an [`Mlp`] gets under the same seed. Reseeds tch's global generator.
    pub fn init_member(&self, k: i64, seed: i64) {
        self.init_members(k, 1, seed);
    }

    /// Sets members `first … first + count − 1` to the weights of a [`QEnsemble`] of
    /// `count` networks built after `tch::manual_seed(seed)` (its `q0`, `q1`, … drawn in
    /// turn from that one stream): PBRL's ensemble of one victim. `count = 1` is
    /// [`BatchedMlp::init_member`]. Reseeds tch's global generator.
    pub fn init_members(&self, first: i64, count: i64, seed: i64) {
        tch::manual_seed(seed);
        let vs = nn::VarStore::new(self.layers[0].0.device());
        for i in 0..count {
            let mlp = Mlp::new(
                &(vs.root() / format!("q{i}")),
                self.input,
                &self.hidden,
                self.output,
            );
            tch::no_grad(|| {
                for ((w, b), l) in self.layers.iter().zip(&mlp.layers) {
                    w.get(first + i).copy_(&l.ws.tr());
                    if let Some(bs) = &l.bs {
                        b.get(first + i).copy_(&bs.unsqueeze(0));
                    }
                }
            });
        }
    }

    /// The parameter tensors, `l0.weight`, `l0.bias`, `l1.weight`, … (shallow: they share
    /// the VarStore's storage).
    pub fn params(&self) -> Vec<&Tensor> {
        self.layers.iter().flat_map(|(w, b)| [w, b]).collect()
    }

    /// Member-wise forward: `[K, B, in]` → `[K, B, out]`.
    pub fn forward(&self, xs: &Tensor) -> Tensor {
        if self.gemm.per_member(xs) && xs.dim() == 3 {
            let outs: Vec<Tensor> = (0..self.members)
                .map(|k| {
                    let x = xs.get(k);
                    if self.gemm.onednn_for(&x) {
                        onednn_mlp(
                            &x,
                            self.layers
                                .iter()
                                .map(|(w, b)| (w.get(k).tr(), Some(b.get(k).squeeze_dim(0)))),
                        )
                    } else {
                        self.forward_member(k, &x)
                    }
                })
                .collect();
            return Tensor::stack(&outs, 0);
        }
        let last = self.layers.len() - 1;
        let mut h = xs.shallow_clone();
        for (i, (w, b)) in self.layers.iter().enumerate() {
            h = b.baddbmm(&h, w, 1, 1);
            if i < last {
                h = h.relu();
            }
        }
        h
    }

    /// Every member's outputs at the `in` basis vectors e₀ … e_{in−1}: `[K, in, out]`, row s
    /// being [`BatchedMlp::forward`] of the one-hot row e_s. Layer 0 at e_s is its weight's
    /// row s plus its bias, which is what `baddbmm` gives for a one-hot row (1·w rounds to w
    /// and the zeros add nothing), so that layer runs no product here. For one-hot inputs
    /// `x` `[K, B, in]`, `x.matmul(table)` is their forward (each output is 1·T_s plus
    /// zeros: exact), at the cost of `in` rows instead of B: the FrozenLake shortcut of
    /// [`crate::agents::batched::BatchedCritic`].
    pub fn basis_table(&self) -> Tensor {
        let last = self.layers.len() - 1;
        let mut h = Tensor::new();
        for (i, (w, b)) in self.layers.iter().enumerate() {
            h = if i == 0 {
                w + b
            } else {
                b.baddbmm(&h, w, 1, 1)
            };
            if i < last {
                h = h.relu();
            }
        }
        h
    }

    /// [`BatchedMlp::forward`] of `xs` `[K, B, in]`; when `one_hot` (every row of `xs` is a
    /// one-hot row) and the rows outnumber the inputs, as `xs` times the
    /// [`BatchedMlp::basis_table`]: the same values up to float rounding, from `in` rows of
    /// products instead of B.
    pub fn forward_inputs(&self, xs: &Tensor, one_hot: bool) -> Tensor {
        if one_hot && xs.size().get(1).is_some_and(|&b| b > self.input) {
            xs.matmul(&self.basis_table())
        } else {
            self.forward(xs)
        }
    }

    /// Member `k` alone on its inputs `[B, in]` → `[B, out]` (evaluation and statistics of
    /// one member; the same for any K, since it reads only member k's weights).
    pub fn forward_member(&self, k: i64, xs: &Tensor) -> Tensor {
        let last = self.layers.len() - 1;
        let mut h = xs.shallow_clone();
        for (i, (w, b)) in self.layers.iter().enumerate() {
            h = b.get(k).addmm(&h, &w.get(k));
            if i < last {
                h = h.relu();
            }
        }
        h
    }
}

/// Member `row` of the [`BatchedMlp`] variable `name` (`….weight` `[in, out]`, `….bias`
/// `[1, out]`) as the nn::Linear variable of a K = 1 network: `[out, in]` and `[out]`. A
/// view of `row`, so `copy_` into it writes the batched member.
pub fn member_as_linear(name: &str, row: &Tensor) -> Tensor {
    if name.ends_with(".weight") {
        row.tr()
    } else if name.ends_with(".bias") {
        row.squeeze_dim(0)
    } else {
        row.shallow_clone()
    }
}

/// K independent Q-networks `q0 … q{K−1}` over a discrete action space. K = 1 for CQL,
/// BRAC and DoubleDQN; K > 1 for PBRL's ensemble. (One batched matmul per layer over all
/// members was measured no faster at FrozenLake size: the 256-256 layers are compute
/// bound, not op-overhead bound.)
#[derive(Debug)]
pub struct QEnsemble {
    members: Vec<Mlp>,
    n_actions: i64,
}

impl QEnsemble {
    /// Builds `members` Q-networks under `p`.
    pub fn new(p: &nn::Path, input: i64, hidden: &Hidden, n_actions: i64, members: usize) -> Self {
        let members = (0..members)
            .map(|i| Mlp::new(&(p / format!("q{i}")), input, hidden, n_actions))
            .collect();
        QEnsemble { members, n_actions }
    }

    /// Number of members.
    pub fn len(&self) -> usize {
        self.members.len()
    }

    /// Whether there are no members (never, for a built ensemble).
    pub fn is_empty(&self) -> bool {
        self.members.is_empty()
    }

    /// Number of actions.
    pub fn n_actions(&self) -> i64 {
        self.n_actions
    }

    /// Q-values of every member: `[K, B, A]`.
    pub fn all(&self, obs: &Tensor) -> Tensor {
        Tensor::stack(
            &self
                .members
                .iter()
                .map(|m| m.forward(obs))
                .collect::<Vec<_>>(),
            0,
        )
    }

    /// Ensemble-mean Q-values: `[B, A]`.
    pub fn mean(&self, obs: &Tensor) -> Tensor {
        if self.members.len() == 1 {
            self.members[0].forward(obs)
        } else {
            self.all(obs).mean_dim(0, false, Kind::Float)
        }
    }
}

/// Turns observations of a space into network inputs: one-hot for Discrete (as in the
/// paper's FrozenLake victim), the raw floats for Box.
#[derive(Debug, Clone, PartialEq)]
pub enum Encoder {
    /// One-hot of `x − start` over `n` classes.
    OneHot {
        /// Classes.
        n: i64,
        /// Smallest element of the space.
        start: i64,
    },
    /// Floats as they are.
    Identity {
        /// Floats per observation.
        dim: i64,
    },
}

impl Encoder {
    /// The encoder for `space`.
    pub fn for_space(space: &Space) -> Result<Self> {
        match space {
            Space::Discrete { n, start } => {
                let n = i64::try_from(*n).ok().filter(|&n| n <= 1 << 20).ok_or_else(|| {
                    RlError::Config(format!("Discrete observation space of {n} states is too large to one-hot encode"))
                })?;
                Ok(Encoder::OneHot { n, start: *start })
            }
            Space::Box { .. } => Ok(Encoder::Identity {
                dim: space.width() as i64,
            }),
        }
    }

    /// Whether every network input is a one-hot row (a Discrete observation space).
    pub fn is_one_hot(&self) -> bool {
        matches!(self, Encoder::OneHot { .. })
    }

    /// Network input width.
    pub fn width(&self) -> i64 {
        match self {
            Encoder::OneHot { n, .. } => *n,
            Encoder::Identity { dim } => *dim,
        }
    }

    /// Encodes discrete observations `[B]` (i64) or Box observations `[B, d]` (f32).
    pub fn encode(&self, raw: &Tensor) -> Tensor {
        match self {
            Encoder::OneHot { n, start } => (raw - *start).one_hot(*n).to_kind(Kind::Float),
            Encoder::Identity { .. } => raw.to_kind(Kind::Float),
        }
    }
}

/// Polyak averaging `target ← τ·source + (1 − τ)·target` (paper, Algorithm 1 line 7), in
/// place and without gradient; τ = 1 is a hard copy.
pub fn polyak(target: &nn::VarStore, source: &nn::VarStore, tau: f64) {
    let src = source.variables();
    tch::no_grad(|| {
        for (name, mut t) in target.variables() {
            if let Some(s) = src.get(&name) {
                if tau >= 1.0 {
                    t.copy_(s);
                } else {
                    t.copy_(&(s * tau + &t * (1.0 - tau)));
                }
            }
        }
    });
}

#[cfg(test)]
#[path = "nets_tests.rs"]
mod tests;
