//! The domain layer: what the CLI (`commands/`) and the benchmark (`bench/`) both stand
//! on. It knows attacks, detectors, remedies, presets and provenance, and nothing of
//! clap: the CLI maps its value enums onto [`vocab`] with `From` (`args.rs`), and
//! `bench/` builds the same types from `bench.toml`.
//!
//! - [`vocab`]: the attack, detector and remedy vocabularies;
//! - [`poisoning`]: a poison's specification, its generation and its files (dataset,
//!   truth sidecar, poison-wb's attacked victim);
//! - [`adaptive`]: adaptive O2OP's shape, cap and measured recall (issue #17);
//! - [`defense`]: detectors → combined p-values → −log10 p suspicion ([`score_defense`]),
//!   and the remedies;
//! - [`config`]: the presets' configurations, TOML overlays and the provenance stub.
//!
//! [`score_defense`]: defense::score_defense

#[cfg(feature = "train")]
pub mod adaptive;
pub mod config;
pub mod defense;
#[cfg(feature = "train")]
pub mod poisoning;
pub mod vocab;

pub use vocab::{AttackKind, DetectorKind, RemedyKind};

/// A progress bar of `len` steps drawn with `template`, or a hidden one unless `visible`
/// (indicatif also hides it when stderr is not a terminal, as in CI).
pub fn progress_bar(visible: bool, len: u64, template: &str) -> indicatif::ProgressBar {
    let bar = if visible {
        indicatif::ProgressBar::new(len)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.with_style(
        indicatif::ProgressStyle::with_template(template)
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    )
}
