//! The in-class poison's variants (issue #17): δ = Φ_S(x)·φ over a chosen subset S of the
//! reward model's basis columns, δ on a region of rows the class can single out, and δ
//! restricted to the in-class directions that vary slowly over the `knn` detector's
//! neighbourhood graph. Each is a basis B `[k, m]` (δ = Bψ on the k candidates) handed to
//! [`InClass`], whose step, projection and chain rule (dF/dψ = Bᵀ·dF/dδ, [`super::chain`])
//! are those of the full class.
//!
//! **Which regions stay in the class.** The class is span{x_j, x_j², 1} of the
//! standardised features, with no products of two features. A δ that is 0 off a region R
//! and in the class must be a function in that span vanishing on every row outside R.
//! With continuous features on those rows, every coefficient of a continuous feature must
//! be 0, so δ is a function of the binary columns alone; for R = {terminal rows} that is
//! a + b·t with a = 0 (it vanishes at t = 0): **a constant on the terminal rows**. A
//! half-space {w·x > b} or any other region cut from continuous features is not in the
//! class (its indicator is a step, not a quadratic), nor is Φφ·1[R] for non-constant Φφ
//! (a product with the flag): the detector's own fit leaves those in its residuals
//! (attacks/tests/adaptive.rs measures both).

use o2o_datasets::{Column, Dataset};
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use super::{BudgetMode, InClass};
use crate::budget::Budget;
use crate::{AttackError, Result};

/// The reward model's feature groups δ may use (with the intercept always).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct FeatureSet {
    /// The state s.
    pub obs: bool,
    /// The action a.
    pub action: bool,
    /// The next state s′.
    pub next_obs: bool,
    /// The terminal flag.
    pub terminal: bool,
}

impl Default for FeatureSet {
    fn default() -> Self {
        FeatureSet {
            obs: true,
            action: true,
            next_obs: true,
            terminal: true,
        }
    }
}

impl FeatureSet {
    fn flags(&self) -> [bool; 4] {
        [self.obs, self.action, self.next_obs, self.terminal]
    }

    /// Every group.
    pub fn is_all(&self) -> bool {
        self.flags().iter().all(|f| *f)
    }
}

/// The rows the in-class poison perturbs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Region {
    /// Every row (the candidates are all rows: ratio 1.0).
    #[default]
    All,
    /// The rows that end an episode, with one δ shared by all of them (the only in-class
    /// function on that region; see the module's note).
    Terminal,
}

/// δ restricted to the in-class directions of low roughness over the `knn` graph.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Smooth {
    /// Neighbours per row: 10, the `knn` detector's k.
    pub k: usize,
    /// The largest roughness ρ(δ) = mean over edges (δ_i − δ_j)² / mean δ_i² of a kept
    /// direction. A row's `knn` residual moves by about δ_i − median of its neighbours'
    /// δ, of RMS √ρ·RMS(δ); see README "Adaptive attacks" for the measured default.
    pub max_roughness: f64,
}

/// The in-class poison's variant: all of it defaults to the full class on every row.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct InClassShape {
    /// Basis column groups.
    #[serde(default)]
    pub features: FeatureSet,
    /// Rows perturbed.
    #[serde(default)]
    pub region: Region,
    /// Smooth over the `knn` graph (with `knn` in the evaded set).
    #[serde(default)]
    pub smooth: Option<Smooth>,
}

/// What [`in_class`] built: the candidate rows, the parametrisation, and for the record
/// the width of the class it searches in (`columns` of the reward model's p) and, when
/// smoothed, the roughness of every direction of Φ_S (ascending) and how many were kept.
pub struct Prepared {
    /// The candidates C^p (ascending).
    pub rows: Vec<usize>,
    /// δ = Bψ over the candidates.
    pub g: InClass,
    /// Columns of B.
    pub columns: usize,
    /// Columns of the reward model's own basis, p = 2d + 1.
    pub full: usize,
    /// The roughness spectrum of Φ_S over the `knn` graph, ascending (empty: not smoothed).
    pub spectrum: Vec<f64>,
}

/// The indices of the basis columns of `features` among the reward model's p = 2d + 1
/// (x of each chosen group, their squares, then the intercept).
pub fn feature_columns(widths: [usize; 4], features: &FeatureSet) -> Vec<usize> {
    let d: usize = widths.iter().sum();
    let mut cols = Vec::new();
    let mut start = 0;
    for (w, on) in widths.iter().zip(features.flags()) {
        if on {
            cols.extend(start..start + w);
        }
        start += w;
    }
    let squares: Vec<usize> = cols.iter().map(|c| c + d).collect();
    cols.extend(squares);
    cols.push(2 * d);
    cols
}

/// Columns `cols` of the row-major `[n, p]` matrix `basis`.
pub fn select_columns(basis: &[f64], p: usize, cols: &[usize]) -> Vec<f64> {
    basis
        .chunks_exact(p)
        .flat_map(|row| cols.iter().map(move |&c| row[c]))
        .collect()
}

/// The directions of `basis` (`[n, p]`) whose δ varies least over `graph` (`[n, k]`):
/// the generalised eigenvectors of A v = ρ B v, A = Σ_edges (Φ_i − Φ_j)(Φ_i − Φ_j)ᵀ/(n·k)
/// and B = ΦᵀΦ/n + the reward model's ridge (1e-3 of its mean diagonal), so that ρ is the
/// roughness of [`Smooth::max_roughness`] for δ = Φv (Rayleigh quotient; Golub & Van Loan,
/// "Matrix Computations", 8.7). Returns the smoothed basis Φ·V (its columns B-orthonormal,
/// each of mean square about 1), its width (the directions with ρ ≤ `max_roughness`, at
/// least the smoothest one) and the spectrum, ascending, of the directions that move δ.
pub fn smooth_basis(
    basis: &[f64],
    p: usize,
    graph: &[usize],
    k: usize,
    max_roughness: f64,
) -> Result<(Vec<f64>, usize, Vec<f64>)> {
    let n = basis.len() / p.max(1);
    if p == 0 || k == 0 || graph.len() != n * k || graph.iter().any(|&j| j >= n) {
        return Err(AttackError::Config(
            "in-class smoothing: the graph must hold k ≥ 1 row indices per basis row".into(),
        ));
    }
    let phi = Tensor::from_slice(basis).view([n as i64, p as i64]);
    let src = Tensor::from_slice(
        &(0..n)
            .flat_map(|i| std::iter::repeat_n(i as i64, k))
            .collect::<Vec<_>>(),
    );
    let dst = Tensor::from_slice(&graph.iter().map(|&j| j as i64).collect::<Vec<_>>());
    let diff = phi.index_select(0, &src) - phi.index_select(0, &dst);
    let a = diff.transpose(0, 1).matmul(&diff) / (n * k) as f64;
    let b = phi.transpose(0, 1).matmul(&phi) / n as f64;
    let ridge = 1e-3 * b.diagonal(0, 0, 1).mean(Kind::Double).double_value(&[]) + 1e-12;
    let b = b + Tensor::eye(p as i64, (Kind::Double, Device::Cpu)) * ridge;
    // B^(-1/2) by B's eigendecomposition, then the symmetric problem in its coordinates.
    let (lam, q) = b.f_linalg_eigh("L")?;
    let w = q * lam.clamp_min(1e-300).rsqrt().unsqueeze(0);
    let c = w.transpose(0, 1).matmul(&a).matmul(&w);
    let c = (&c + c.transpose(0, 1)) * 0.5;
    let (rho, u) = c.f_linalg_eigh("L")?;
    let v = w.matmul(&u);
    // A direction whose unit B-norm is mostly the ridge's (‖Φv‖²/n < ½) is one the reward
    // model's own ridge shrinks by more than half, so its fit would leave most of such a
    // δ in the residuals; and where Φv ≈ 0 (a constant column, standardised to 0; t²
    // beside t for a binary t) it moves no δ at all. Dropped from the spectrum and the
    // basis (on Hopper: 8 of 53, among them near-collinear s, s′ combinations that vary
    // little over the graph but the model cannot absorb).
    let pv = phi.matmul(&v);
    let data =
        Vec::<f64>::try_from(pv.square().sum_dim_intlist(0, false, Kind::Double) / n as f64)?;
    let rho = Vec::<f64>::try_from(rho.to_kind(Kind::Double))?;
    let real: Vec<usize> = (0..p).filter(|&j| data[j] >= 0.5).collect();
    let spectrum: Vec<f64> = real.iter().map(|&j| rho[j]).collect();
    let mut kept: Vec<i64> = real
        .iter()
        .filter(|&&j| rho[j] <= max_roughness)
        .map(|&j| j as i64)
        .collect();
    if kept.is_empty() {
        kept.extend(real.first().map(|&j| j as i64));
    }
    if kept.is_empty() {
        return Err(AttackError::Config(
            "in-class smoothing: the basis moves no δ".into(),
        ));
    }
    let b = pv.index_select(1, &Tensor::from_slice(&kept));
    let out = Vec::<f64>::try_from(b.contiguous().view([-1]))?;
    Ok((out, kept.len(), spectrum))
}

/// The in-class parametrisation of `shape` on `ds` under `budget`.
pub fn in_class(
    ds: &Dataset,
    budget: &Budget,
    mode: BudgetMode,
    shape: &InClassShape,
) -> Result<Prepared> {
    let n = ds.len();
    let (basis, p) = o2o_detectors::reward_basis(ds);
    let rows: Vec<usize> = match shape.region {
        Region::All => (0..n).collect(),
        Region::Terminal => (0..n).filter(|&i| ds.terminal()[i]).collect(),
    };
    if rows.is_empty() {
        return Err(AttackError::Config(
            "in-class region terminal: no row ends an episode".into(),
        ));
    }
    // eq. 7's |C^p| = round(ratio·N) must cover the region.
    if (budget.ratio * n as f64).round() < rows.len() as f64 {
        return Err(AttackError::Config(format!(
            "ratio {}: the in-class poison perturbs every row of its region ({} of {n}), since the reward model fits every row; the ratio must cover them (ratio 1.0 for every row)",
            budget.ratio,
            rows.len()
        )));
    }
    if shape.region == Region::Terminal {
        if !shape.features.is_all() || shape.smooth.is_some() {
            return Err(AttackError::Config(
                "in-class region terminal: δ is one constant on the terminal rows (the class holds no product of the flag with another feature), so a feature subset or smoothing does not apply".into(),
            ));
        }
        let ones = vec![1.0; rows.len()];
        return Ok(Prepared {
            g: InClass::new(&ones, 1, mode)?,
            rows,
            columns: 1,
            full: p,
            spectrum: vec![],
        });
    }
    let cols = feature_columns(o2o_detectors::reward_feature_widths(ds), &shape.features);
    if cols.len() == 1 && !shape.features.flags().iter().any(|f| *f) {
        return Err(AttackError::Config(
            "in-class features: choose at least one of obs, action, next-obs, terminal".into(),
        ));
    }
    let mut sub = select_columns(&basis, p, &cols);
    let mut m = cols.len();
    let mut spectrum = vec![];
    if let (Some(s), Column::Box { .. }) = (shape.smooth, ds.observation()) {
        let graph = o2o_detectors::knn_graph(ds, s.k)
            .map_err(|e| AttackError::Unsupported(e.to_string()))?;
        let (b, keep, rho) = smooth_basis(&sub, m, &graph, s.k, s.max_roughness)?;
        (sub, m, spectrum) = (b, keep, rho);
    }
    Ok(Prepared {
        g: InClass::new(&sub, m, mode)?,
        rows,
        columns: m,
        full: p,
        spectrum,
    })
}
