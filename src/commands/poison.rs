//! `poison`: write a poisoned dataset and its truth sidecar.

use anyhow::{Context, Result};
use o2o_attacks::adaptive::InClassShape;
use o2o_attacks::budget::Budget;
use o2o_attacks::o2op::O2opConfig;
use o2o_datasets::read_parquet;
use o2o_datasets::truth::truth_path;
use o2o_rl::env::EnvSpec;
use o2o_rl::train::{OfflineAlgo, Preset, TrainConfig};

use crate::args::{AttackName, PoisonArgs, RegionName, feature_set};
use crate::audit::adaptive::AdaptiveSpec;
use crate::audit::config::{o2op_preset, overlay, parquet_source, recorded_env};
use crate::audit::poisoning::{PoisonSpec, generate, write_outputs};
use crate::commands::NameFlags;
use crate::exit::{self, UsageError};

/// The flags of the budget's and the baselines' fields.
const BUDGET_FLAGS: &[(&str, &str)] = &[
    ("ratio", "--ratio"),
    ("eps1", "--eps1"),
    ("eps_inf", "--eps-inf"),
    ("scale", "--scale"),
];

/// The preset's O2OP configuration for surrogate `algo`, with `file`'s overrides
/// (`--config`) applied and checked.
pub fn effective_o2op(
    preset: Preset,
    algo: OfflineAlgo,
    file: Option<&std::path::Path>,
) -> Result<O2opConfig> {
    let mut cfg = o2op_preset(preset);
    cfg.surrogate.algo = algo;
    if let Some(path) = file {
        cfg = overlay(&cfg, path)?.0;
    }
    cfg.check()?;
    Ok(cfg)
}

/// Runs `poison`.
pub fn run(a: PoisonArgs, command_line: &[String]) -> Result<u8> {
    let budget = Budget {
        ratio: a.ratio,
        eps1: a.eps1,
        eps_inf: a.eps_inf,
    };
    budget.check().name_flags(BUDGET_FLAGS)?;
    let preset = Preset::from(a.preset);
    let algo = OfflineAlgo::from(a.surrogate);
    let o2op_cfg = effective_o2op(preset, algo, a.config.as_deref())?;
    if a.print_config {
        print!(
            "{}",
            toml::to_string_pretty(&o2op_cfg).context("serialising the configuration")?
        );
        return Ok(exit::OK);
    }
    let output = a
        .output
        .clone()
        .ok_or_else(|| UsageError("--output is required".into()))?;
    let truth_out = truth_path(&output);
    if output == a.input || truth_out == a.input {
        return Err(
            UsageError(format!("-o {} would overwrite the input", output.display())).into(),
        );
    }
    let loaded = read_parquet(&a.input)?;
    let ds = loaded.dataset;
    if let Some(id) = &a.env {
        let given = EnvSpec::parse(id)?.canonical_id();
        let recorded = recorded_env(&ds);
        if given != recorded {
            return Err(UsageError(format!(
                "--env {id} does not match the dataset's environment {recorded:?} ({})",
                a.input.display()
            ))
            .into());
        }
    }
    let wb_victim = (a.attack == AttackName::Wb).then(|| {
        // The victim's own CQL and schedule (`train --preset`), attacked while it trains.
        TrainConfig::preset_for(preset, algo, !ds.meta().action_space.is_discrete())
    });
    let in_class_flags = !a.in_class_features.is_empty() || a.in_class_region != RegionName::All;
    if in_class_flags && (a.attack != AttackName::O2opAdaptive || a.under_limit) {
        return Err(UsageError(
            "--in-class-features and --in-class-region are for the in-class --attack o2op-adaptive (without --under-limit)".into(),
        )
        .into());
    }
    let adaptive = match (a.attack, a.evade.is_empty() && !a.under_limit) {
        (AttackName::O2opAdaptive, _) => {
            let spec = AdaptiveSpec {
                evade: a.evade.iter().map(|&d| d.into()).collect(),
                under_limit: a.under_limit,
                mode: a.budget_mode.into(),
                in_class: InClassShape {
                    features: feature_set(&a.in_class_features),
                    region: a.in_class_region.into(),
                    smooth: None,
                },
                target_recall: 0.1,
                compare: true,
            };
            spec.check()?;
            Some(spec)
        }
        (_, false) => {
            return Err(UsageError(
                "--evade and --under-limit are for --attack o2op-adaptive".into(),
            )
            .into());
        }
        (_, true) => None,
    };
    if a.f_reference
        && !matches!(
            a.attack,
            AttackName::O2op | AttackName::Wb | AttackName::O2opAdaptive
        )
    {
        return Err(UsageError(
            "--f-reference is for the attacks that train a surrogate (o2op, wb, o2op-adaptive)"
                .into(),
        )
        .into());
    }
    let spec = PoisonSpec {
        attack: a.attack.into(),
        budget,
        scale: a.scale,
        o2op: o2op_cfg,
        wb_victim,
        preset: format!("{:?}", a.preset).to_lowercase(),
        seed: a.seed,
        adaptive,
        f_reference: a.f_reference,
    };
    let started = std::time::Instant::now();
    let out = generate(&ds, &spec, true).name_flags(BUDGET_FLAGS)?;
    let objective = out.objective.clone();
    let n_candidates = out.perturbed.candidates.len();
    for note in &out.perturbed.notes {
        eprintln!("note: {note}");
    }
    let source = parquet_source(&a.input)?;
    let truth = write_outputs(&ds, source, out, &output, command_line, a.seed)?;
    let delta = truth.delta();
    let c = n_candidates.max(1) as f64;
    let l1 = delta.iter().map(|d| d.abs() as f64).sum::<f64>() / c;
    let linf = delta.iter().fold(0.0f64, |m, d| m.max(d.abs() as f64));
    let f = objective
        .map(|o| {
            let gain = o.gain.map_or(String::new(), |g| {
                format!(
                    "; F gain over δ = 0 {:+.4} (F {:.4} vs {:.4} of the same surrogate on the clean rewards at step {})",
                    g.gain, g.f, g.f_clean, g.step
                )
            });
            format!(
                ", surrogate F {:.4} → {:.4} over the run{gain}",
                o.first, o.last
            )
        })
        .unwrap_or_default();
    eprintln!(
        "wrote {} and {}: {} candidates, ‖δ‖₁/|C| {l1:.6}, ‖δ‖∞ {linf:.6}{f} ({:.1} s)",
        output.display(),
        truth_out.display(),
        n_candidates,
        started.elapsed().as_secs_f64()
    );
    Ok(exit::OK)
}
