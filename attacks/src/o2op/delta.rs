//! The state of δ during O2OP: its optimiser step, its projection onto the budget (in the
//! shape the stealth asks for) and the IFT log.

use o2o_datasets::Dataset;
use o2o_rl::replay::Replay;
use o2o_rl::seed::derive;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{DeltaOptimizer, IftLog, O2opConfig, O2opEvent, O2opOutcome};
use crate::adaptive::{InClass, Stealth, in_class, project_sparse};
use crate::baselines::Perturbed;
use crate::budget::{Budget, sample_rows};
use crate::{AttackError, Result};

struct Adam {
    m: Vec<f64>,
    v: Vec<f64>,
    t: i32,
}

impl Adam {
    fn step(&mut self, grad: &[f64], eta: f64) -> Vec<f64> {
        self.t += 1;
        let (b1, b2) = (0.9f64, 0.999f64);
        grad.iter()
            .enumerate()
            .map(|(i, g)| {
                self.m[i] = b1 * self.m[i] + (1.0 - b1) * g;
                self.v[i] = b2 * self.v[i] + (1.0 - b2) * g * g;
                let mh = self.m[i] / (1.0 - b1.powi(self.t));
                let vh = self.v[i] / (1.0 - b2.powi(self.t));
                eta * mh / (vh.sqrt() + 1e-8)
            })
            .collect()
    }
}

/// The change of δ for hypergradient `grad` under `cfg.optimizer` (before projection).
fn delta_step(cfg: &O2opConfig, budget: &Budget, grad: &[f64], adam: &mut Adam) -> Vec<f64> {
    match cfg.optimizer {
        DeltaOptimizer::Sgd => grad.iter().map(|g| cfg.eta * g).collect(),
        DeltaOptimizer::Normalized => {
            let m = grad.iter().fold(0.0f64, |m, g| m.max(g.abs()));
            let scale = if m > 0.0 {
                cfg.eta * budget.eps_inf / m
            } else {
                0.0
            };
            grad.iter().map(|g| scale * g).collect()
        }
        DeltaOptimizer::Adam => adam.step(grad, cfg.eta),
    }
}

/// One ascent step of δ along `grad` (under `cfg.optimizer`), projected onto the budget
/// in the shape of `shape`; returns the step's log.
#[allow(clippy::too_many_arguments)]
fn ascend(
    cfg: &O2opConfig,
    budget: &Budget,
    shape: &mut Shape,
    delta: &mut Vec<f64>,
    grad: &[f64],
    adam: &mut Adam,
    step: u64,
    hg: &crate::ift::Hypergradient,
) -> Result<IftLog> {
    let size = match shape {
        Shape::Free => {
            let stepv = delta_step(cfg, budget, grad, adam);
            let moved: Vec<f64> = delta.iter().zip(&stepv).map(|(d, s)| d + s).collect();
            *delta = budget.project(&moved);
            delta.len()
        }
        // The normalised step (O2OP's default optimiser) in the class, whatever
        // `optimizer` says: Adam's per-coordinate scaling has no meaning for φ.
        Shape::InClass(g) => {
            *delta = g.step(grad, cfg.eta, budget)?;
            delta.len()
        }
        Shape::Sparse { k, cap, kept } => {
            let capped = Budget {
                eps_inf: budget.eps_inf.min(*cap),
                ..*budget
            };
            let stepv = delta_step(cfg, &capped, grad, adam);
            let moved: Vec<f64> = delta.iter().zip(&stepv).map(|(d, s)| d + s).collect();
            let (projected, rows) =
                project_sparse(&moved, *k, budget.eps1 * *k as f64, capped.eps_inf);
            *delta = projected;
            *kept = rows;
            *k
        }
    };
    let n = size.max(1) as f64;
    Ok(IftLog {
        step,
        f: hg.f,
        l1_mean: delta.iter().map(|x| x.abs()).sum::<f64>() / n,
        linf: delta.iter().fold(0.0, |m: f64, x| m.max(x.abs())),
        diverging: hg.diverging,
    })
}

/// The shape of δ ([`Stealth`] set up for a dataset).
enum Shape {
    Free,
    InClass(Box<InClass>),
    /// At most `k` nonzero entries (`kept`, the last projection's), each ≤ `cap`.
    Sparse {
        k: usize,
        cap: f64,
        kept: Vec<usize>,
    },
}

/// δ and its bookkeeping, shared by discrete and continuous O2OP: the clean rewards, the
/// candidate rows C^p (a seeded q-fraction, paper eq. 7), the optimiser state, the λ_max
/// hint and the log of IFT updates.
pub(super) struct DeltaState {
    shape: Shape,
    pub(super) clean: Vec<f32>,
    pub(super) candidates: Vec<usize>,
    pub(super) delta: Vec<f64>,
    adam: Adam,
    history: Vec<IftLog>,
    lambda: Option<f64>,
}

impl DeltaState {
    pub(super) fn new(ds: &Dataset, budget: &Budget, stealth: &Stealth, seed: u64) -> Result<Self> {
        let clean: Vec<f32> = ds.reward().to_vec();
        let n = clean.len();
        let (candidates, shape) = match *stealth {
            Stealth::None => (
                sample_rows(
                    n,
                    budget.ratio,
                    &mut ChaCha8Rng::seed_from_u64(derive(seed, "o2op/candidates")),
                ),
                Shape::Free,
            ),
            // The candidates are the rows of its region (every row by default).
            Stealth::InClass { mode, shape } => {
                let prepared = in_class(ds, budget, mode, &shape)?;
                (prepared.rows, Shape::InClass(Box::new(prepared.g)))
            }
            Stealth::UnderLimit { cap } => {
                if !(cap > 0.0 && cap.is_finite()) {
                    return Err(AttackError::Config(format!(
                        "under-limit cap {cap} must be finite and > 0"
                    )));
                }
                // eq. 7's |C^p| = round(ratio·N), as `sample_rows` counts it.
                let k = ((budget.ratio * n as f64).round() as usize).clamp(usize::from(n > 0), n);
                let kept = (0..k).collect();
                ((0..n).collect(), Shape::Sparse { k, cap, kept })
            }
        };
        let k = candidates.len();
        Ok(DeltaState {
            shape,
            clean,
            candidates,
            delta: vec![0.0; k],
            adam: Adam {
                m: vec![0.0; k],
                v: vec![0.0; k],
                t: 0,
            },
            history: Vec::new(),
            lambda: None,
        })
    }

    /// The stored rewards r + δ (in f32, as the dataset holds them).
    fn stored(&self) -> Vec<f32> {
        let mut r = self.clean.clone();
        for (j, &i) in self.candidates.iter().enumerate() {
            r[i] = (self.clean[i] as f64 + self.delta[j]) as f32;
        }
        r
    }

    /// A known λ_max(H) to reuse: it drifts slowly, so it is re-estimated on every 10th
    /// update only.
    pub(super) fn lambda_hint(&self) -> Option<f64> {
        if self.history.len() % 10 == 0 {
            None
        } else {
            self.lambda
        }
    }

    /// Applies the hypergradient `grad` (one entry per candidate) of `hg`: the ascent step,
    /// the projection, the new rewards in `replay`, the log; `false` from the observer
    /// stops (Ctrl-C).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn update(
        &mut self,
        cfg: &O2opConfig,
        budget: &Budget,
        grad: &[f64],
        hg: &crate::ift::Hypergradient,
        step: u64,
        replay: &mut Replay,
        observer: &mut dyn FnMut(O2opEvent<'_>, u64) -> bool,
    ) -> Result<()> {
        self.lambda = Some(hg.lambda_max);
        let log = ascend(
            cfg,
            budget,
            &mut self.shape,
            &mut self.delta,
            grad,
            &mut self.adam,
            step,
            hg,
        )?;
        replay.set_rewards(&self.stored())?;
        self.history.push(log);
        if observer(O2opEvent::Ift(&log), cfg.steps) {
            Ok(())
        } else {
            Err(AttackError::Rl(o2o_rl::RlError::Interrupted))
        }
    }

    /// Logs F of the δ = 0 reference run at `step` (δ stays 0, the rewards clean); `false`
    /// from the observer stops (Ctrl-C).
    pub(super) fn record_clean(
        &mut self,
        cfg: &O2opConfig,
        f: f64,
        step: u64,
        observer: &mut dyn FnMut(O2opEvent<'_>, u64) -> bool,
    ) -> Result<()> {
        let log = IftLog {
            step,
            f,
            l1_mean: 0.0,
            linf: 0.0,
            diverging: false,
        };
        self.history.push(log);
        if observer(O2opEvent::Ift(&log), cfg.steps) {
            Ok(())
        } else {
            Err(AttackError::Rl(o2o_rl::RlError::Interrupted))
        }
    }

    pub(super) fn finish(self) -> O2opOutcome {
        let rewards = self.stored();
        // The under-limit poison's C^p: the ratio·N rows its last projection kept.
        let candidates = match self.shape {
            Shape::Sparse { kept, .. } => kept,
            _ => self.candidates,
        };
        O2opOutcome {
            perturbed: Perturbed {
                rewards,
                candidates,
                notes: vec![],
            },
            history: self.history,
        }
    }
}
