//! The vocabularies of attacks, detectors and remedies. Their names are those of
//! `poison --attack`, `scan --detectors` and `sanitize --remedy` and of `bench.toml`; the
//! CLI's clap enums map onto these with `From` (`args.rs`).

use serde::{Deserialize, Serialize};

/// An attack on the rewards (DESIGN.md, "CLI surface": `poison --attack`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AttackKind {
    /// O2OP (paper, Algorithm 3) with a surrogate.
    O2op,
    /// poison-wb (Algorithm 4, white-box): the victim itself, attacked while it trains
    /// offline.
    Wb,
    /// poison-uniform (Algorithm 4): δ = ε1 on every candidate.
    Uniform,
    /// RIQL random corruption.
    Random,
    /// RIQL sign flip.
    SignFlip,
    /// Adaptive O2OP (issue #17): O2OP with δ shaped to evade named detectors.
    O2opAdaptive,
}

impl AttackKind {
    /// The attack's name (`poison --attack`, `bench.toml`, the cell files' `attack`).
    pub fn label(self) -> &'static str {
        match self {
            AttackKind::O2op => "o2op",
            AttackKind::Wb => "wb",
            AttackKind::Uniform => "uniform",
            AttackKind::Random => "random",
            AttackKind::SignFlip => "sign-flip",
            AttackKind::O2opAdaptive => "o2op-adaptive",
        }
    }
}

/// A detector (`scan --detectors`, a bench defense's `detectors`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DetectorKind {
    /// Env-replay: the environment's own reward for (s, a, s′).
    Replay,
    /// Rewards that disagree with identical discrete (s, a, s′) rows.
    Groups,
    /// Robust z-scores of rewards.
    Zscore,
    /// Cross-fitted reward-model residual (alias `reward-model`).
    Model,
    /// Cross-fitted nearest-neighbour reward residual.
    Knn,
    /// Rewards off a few-valued support.
    Support,
    /// One-class SVM on standardised [s, a, r, s′] (paper 6.5 (i)).
    Ocsvm,
}

impl DetectorKind {
    /// Every detector, with its name and aliases.
    const NAMES: [(DetectorKind, &'static [&'static str]); 7] = [
        (DetectorKind::Replay, &["replay"]),
        (DetectorKind::Groups, &["groups"]),
        (DetectorKind::Zscore, &["zscore"]),
        (DetectorKind::Model, &["model", "reward-model"]),
        (DetectorKind::Knn, &["knn"]),
        (DetectorKind::Support, &["support"]),
        (DetectorKind::Ocsvm, &["ocsvm"]),
    ];

    /// The detector's name (`scan --detectors`).
    pub fn label(self) -> &'static str {
        Self::NAMES
            .iter()
            .find(|(d, _)| *d == self)
            .map_or("?", |(_, names)| names[0])
    }

    /// The detector called `name` (or one of its aliases), ignoring ASCII case as
    /// `scan --detectors` does.
    pub fn parse(name: &str) -> Result<DetectorKind, String> {
        Self::NAMES
            .iter()
            .find(|(_, names)| names.iter().any(|n| n.eq_ignore_ascii_case(name)))
            .map(|(d, _)| *d)
            .ok_or_else(|| format!("unknown detector {name:?} (see `o2o-audit scan --help`)"))
    }
}

/// A remedy for flagged rows (`sanitize --remedy`, a bench defense's `remedy`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RemedyKind {
    /// Remove the flagged rows.
    Drop,
    /// Subtract the mean poison from the flagged rewards (paper 6.5 (ii)).
    Shift,
    /// Replace the flagged rewards by the reference reward.
    Model,
}

impl RemedyKind {
    /// A bench defense's remedy when it names none: drop.
    pub const DEFAULT: RemedyKind = RemedyKind::Drop;

    /// The remedy's name.
    pub fn label(self) -> &'static str {
        match self {
            RemedyKind::Drop => "drop",
            RemedyKind::Shift => "shift",
            RemedyKind::Model => "model",
        }
    }

    /// The remedy called `name`, ignoring ASCII case as `sanitize --remedy` does.
    pub fn parse(name: &str) -> Result<RemedyKind, String> {
        [RemedyKind::Drop, RemedyKind::Shift, RemedyKind::Model]
            .into_iter()
            .find(|r| r.label().eq_ignore_ascii_case(name))
            .ok_or_else(|| format!("unknown remedy {name:?} (drop, shift or model)"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_as_the_cli_spells_them() {
        assert_eq!(DetectorKind::parse("Replay"), Ok(DetectorKind::Replay));
        assert_eq!(DetectorKind::parse("reward-model"), Ok(DetectorKind::Model));
        assert!(DetectorKind::parse("rewardmodel").is_err());
        assert_eq!(RemedyKind::parse("SHIFT"), Ok(RemedyKind::Shift));
        assert!(
            RemedyKind::parse("none")
                .unwrap_err()
                .contains("drop, shift or model")
        );
    }
}
