//! o2o-audit's reward poisoning: the budget of the paper's eq. 7 and its exact projection,
//! O2OP (Algorithms 2–3: surrogate CQL, IFT hypergradient, Neumann inverse-HVP),
//! poison-uniform (Algorithm 4), RIQL's random and sign-flip corruption, and adaptive
//! O2OP against the detectors ([`adaptive`]).
//!
//! ```no_run
//! # fn main() -> Result<(), o2o_attacks::AttackError> {
//! use o2o_attacks::{budget::Budget, o2op::{O2opConfig, o2op}};
//! let ds = o2o_datasets::read_parquet("fl.parquet".as_ref())?.dataset;
//! let budget = Budget { ratio: 1.0, eps1: 0.1, eps_inf: 1.0 };
//! let out = o2op(&ds, &budget, &O2opConfig::quick(), 7, &mut |_, _| true)?;
//! let poisoned = ds.with_rewards(out.perturbed.rewards)?;
//! # Ok(()) }
//! ```
#![warn(missing_docs)]

pub mod adaptive;
pub mod baselines;
pub mod budget;
mod error;
pub mod ift;
pub mod ift_batched;
pub mod o2op;

pub use error::{AttackError, Result};
