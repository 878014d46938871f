//! The scan-only build's view of the training side of `bench.toml`. Its only bench
//! command is `report`, which reads the matrix (names, arms, defenses, victims, seeds,
//! gates) and never the training settings: those are kept as the TOML they were written
//! in, uninterpreted (the full build's `bench` checked them when it ran the folder). The
//! types live in o2o-rl and o2o-attacks, beside the libtorch code that uses them
//! (ARCHITECTURE.md, "`report` without libtorch").

use serde::Serialize;

/// `dataset.collect` (o2o_rl::collect::CollectConfig in the full build), as TOML.
pub type CollectConfig = toml::Value;
/// A victim's or surrogate's `offline` (o2o_rl::train::OfflineAlgo), as TOML.
pub type OfflineAlgo = toml::Value;
/// A victim's or surrogate's `preset` (o2o_rl::train::Preset), as TOML.
pub type Preset = toml::Value;
/// An attack's `budget_mode` (o2o_attacks::adaptive::BudgetMode), as TOML.
pub type BudgetMode = toml::Value;

/// An arm's budget: the fields of o2o_attacks::budget::Budget (paper eq. 7), which the
/// report shows (ε1) but never projects onto.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Budget {
    /// Fraction of rows that are candidates.
    pub ratio: f64,
    /// ℓ1 radius ε1.
    pub eps1: f64,
    /// ℓ∞ cap ε∞.
    pub eps_inf: f64,
}
