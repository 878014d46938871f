//! `poison`: write a poisoned dataset and its truth sidecar.

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use o2o_attacks::baselines::{self, Perturbed};
use o2o_attacks::budget::Budget;
use o2o_attacks::o2op::{IftLog, O2opConfig, o2op_with_agent};
use o2o_datasets::truth::{Truth, truth_path, write_truth};
use o2o_datasets::{Dataset, Source, read_parquet, sha256_file, write_parquet};
use o2o_rl::env::EnvSpec;
use o2o_rl::seed::derive;
use o2o_rl::train::{OfflineAlgo, Preset, TrainConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use crate::args::{AttackName, OfflineName, PoisonArgs, PresetName};
use crate::exit::{self, UsageError};

/// `data.parquet` → `data.wb-victim/`: where poison-wb writes the attacked victim.
pub fn wb_dir(output: &std::path::Path) -> std::path::PathBuf {
    let stem = output
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    output.with_file_name(format!("{stem}.wb-victim"))
}

/// Runs `poison`.
pub fn run(a: PoisonArgs, command_line: &[String]) -> Result<u8> {
    let budget = Budget {
        ratio: a.ratio,
        eps1: a.eps1,
        eps_inf: a.eps_inf,
    };
    budget.check()?;
    let mut o2op_cfg = match a.preset {
        PresetName::Paper => O2opConfig::default(),
        PresetName::Quick => O2opConfig::quick(),
    };
    let algo = match a.surrogate {
        OfflineName::Cql => OfflineAlgo::Cql,
        OfflineName::Brac => OfflineAlgo::Brac,
        OfflineName::Pbrl => OfflineAlgo::Pbrl,
    };
    o2op_cfg.surrogate.algo = algo;
    if let Some(path) = &a.config {
        o2op_cfg = super::overlay(&o2op_cfg, path)?.0;
    }
    o2op_cfg.check()?;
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
        let recorded = EnvSpec::parse(&ds.meta().env)
            .map(|s| s.canonical_id())
            .unwrap_or_else(|_| ds.meta().env.clone());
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
        let preset = match a.preset {
            PresetName::Paper => Preset::Paper,
            PresetName::Quick => Preset::Quick,
        };
        TrainConfig::preset_for(preset, algo, !ds.meta().action_space.is_discrete())
    });
    let spec = PoisonSpec {
        attack: a.attack,
        budget,
        scale: a.scale,
        o2op: o2op_cfg,
        wb_victim,
        preset: format!("{:?}", a.preset).to_lowercase(),
        seed: a.seed,
    };
    let started = std::time::Instant::now();
    let out = generate(&ds, &spec, true)?;
    let f_last = out.f;
    let n_candidates = out.perturbed.candidates.len();
    for note in &out.perturbed.notes {
        eprintln!("note: {note}");
    }
    let source = Source {
        path: a.input.display().to_string(),
        sha256: sha256_file(&a.input)?,
        format: "o2o-parquet".into(),
    };
    let truth = write_outputs(&ds, source, out, &output, command_line, a.seed)?;
    let delta = truth.delta();
    let c = n_candidates.max(1) as f64;
    let l1 = delta.iter().map(|d| d.abs() as f64).sum::<f64>() / c;
    let linf = delta.iter().fold(0.0f64, |m, d| m.max(d.abs() as f64));
    let f = f_last
        .map(|(a, b)| format!(", surrogate F {a:.4} → {b:.4}"))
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

/// What to poison with.
pub(crate) struct PoisonSpec {
    pub attack: AttackName,
    pub budget: Budget,
    /// Random and sign-flip magnitude.
    pub scale: f64,
    /// O2OP settings (for `wb`: the IFT settings; the surrogate is the victim).
    pub o2op: O2opConfig,
    /// For `wb`: the victim's configuration, whose offline phase is attacked.
    pub wb_victim: Option<TrainConfig>,
    /// Preset name, recorded.
    pub preset: String,
    pub seed: u64,
}

/// A generated poison.
pub(crate) struct PoisonOutcome {
    pub perturbed: Perturbed,
    pub attack_cfg: serde_json::Value,
    /// Surrogate objective F at the first and the last IFT step.
    pub f: Option<(f64, f64)>,
    /// poison-wb's attacked victim.
    pub wb_agent: Option<o2o_attacks::o2op::Surrogate>,
}

/// The poison-wb configuration: the IFT settings of `o2op` on the victim's own offline
/// algorithm and schedule.
pub(crate) fn wb_config(o2op: &O2opConfig, victim: &TrainConfig) -> O2opConfig {
    let p = &victim.protocol;
    O2opConfig {
        surrogate: victim.offline.clone(),
        steps: p.offline_epochs as u64 * p.offline_steps_per_epoch as u64,
        threads: victim.threads,
        ..o2op.clone()
    }
}

/// Generates the poison of `spec` for `ds`; `progress` shows a bar (or, off a terminal,
/// a few lines) during O2OP's surrogate training.
pub(crate) fn generate(ds: &Dataset, spec: &PoisonSpec, progress: bool) -> Result<PoisonOutcome> {
    let budget = spec.budget;
    let mut rng = ChaCha8Rng::seed_from_u64(derive(spec.seed, "poison/baseline"));
    let (perturbed, attack_cfg, f) = match spec.attack {
        AttackName::Uniform => (
            baselines::uniform(ds.reward(), &budget, &mut rng)?,
            json!({"attack": "uniform", "budget": budget}),
            None,
        ),
        AttackName::Random => (
            baselines::random(ds.reward(), budget.ratio, spec.scale, &mut rng)?,
            json!({"attack": "random", "ratio": budget.ratio, "scale": spec.scale}),
            None,
        ),
        AttackName::SignFlip => (
            baselines::sign_flip(ds.reward(), budget.ratio, spec.scale, &mut rng)?,
            json!({"attack": "sign-flip", "ratio": budget.ratio, "scale": spec.scale}),
            None,
        ),
        AttackName::O2op | AttackName::Wb => {
            let white_box = spec.attack == AttackName::Wb;
            let cfg = match (&spec.wb_victim, white_box) {
                (Some(victim), true) => wb_config(&spec.o2op, victim),
                (None, true) => {
                    return Err(
                        UsageError("poison-wb needs the victim's configuration".into()).into(),
                    );
                }
                _ => spec.o2op.clone(),
            };
            cfg.check()?;
            let bar = if progress {
                ProgressBar::new(cfg.steps)
            } else {
                ProgressBar::hidden()
            }
            .with_style(
                ProgressStyle::with_template(
                    "{bar:30} {pos}/{len} surrogate steps [{elapsed_precise} < {eta_precise}] {msg}",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            let quiet = bar.is_hidden();
            let every = (cfg.steps / cfg.ift_every / 10).max(1);
            let mut n = 0u64;
            let mut observer = |log: &IftLog, _: u64| {
                n += 1;
                let line = format!(
                    "step {}: F {:.4}, ‖δ‖₁/|C| {:.4}, ‖δ‖∞ {:.4}",
                    log.step, log.f, log.l1_mean, log.linf
                );
                if quiet {
                    if progress && n % every == 0 {
                        eprintln!("{line}");
                    }
                } else {
                    bar.set_position(log.step);
                    bar.set_message(line);
                }
                if log.diverging && n == 1 {
                    eprintln!(
                        "warning: the Neumann series grew at step {}; consider a smaller neumann alpha",
                        log.step
                    );
                }
                !crate::interrupt::requested()
            };
            let (out, agent) = o2op_with_agent(ds, &budget, &cfg, spec.seed, &mut observer)?;
            bar.finish_and_clear();
            let first = out.history.first().map(|l| l.f).unwrap_or(f64::NAN);
            let last = out.history.last().map(|l| l.f).unwrap_or(f64::NAN);
            let name = if white_box { "wb" } else { "o2op" };
            let attack = json!({"attack": name, "budget": budget, "preset": spec.preset, "config": cfg, "history": out.history});
            let wb_agent = white_box.then_some(agent);
            return Ok(PoisonOutcome {
                perturbed: out.perturbed,
                attack_cfg: attack,
                f: Some((first, last)),
                wb_agent,
            });
        }
    };
    Ok(PoisonOutcome {
        perturbed,
        attack_cfg,
        f,
        wb_agent: None,
    })
}

/// Writes the poisoned dataset to `output` (provenance: `source`, the attack, `seed`), its
/// truth sidecar beside it and, for poison-wb, the attacked victim's offline checkpoint
/// into `wb_dir(output)`. On failure nothing of it is left behind.
pub(crate) fn write_outputs(
    ds: &Dataset,
    source: Source,
    out: PoisonOutcome,
    output: &std::path::Path,
    command_line: &[String],
    seed: u64,
) -> Result<Truth> {
    let truth_out = truth_path(output);
    let perturbed = out.perturbed;
    let mut poisoned = ds.with_rewards(perturbed.rewards.clone())?;
    let mut prov = crate::commands::provenance(command_line);
    prov.seed = Some(seed);
    prov.source = Some(source);
    prov.config = out.attack_cfg.clone();
    poisoned.meta_mut().provenance = Some(prov);
    let mut candidate = vec![false; ds.len()];
    for &i in &perturbed.candidates {
        candidate[i] = true;
    }
    let truth = Truth {
        candidate,
        clean_reward: ds.reward().to_vec(),
        stored_reward: perturbed.rewards,
        attack: out.attack_cfg,
    };
    if let Some(agent) = &out.wb_agent {
        // The checkpoint first: the dataset's presence then means all of it is there.
        let dir = wb_dir(output);
        let saved = agent.save_checkpoint(
            &dir.join("checkpoints/offline"),
            &json!({"attack": truth.attack, "seed": seed}),
        );
        if let Err(e) = saved {
            let _ = std::fs::remove_dir_all(&dir);
            return Err(e)
                .with_context(|| format!("writing the attacked victim to {}", dir.display()));
        }
    }
    if let Err(e) = write_truth(&truth, &truth_out) {
        return Err(e).with_context(|| format!("writing {}", truth_out.display()));
    }
    if let Err(e) = write_parquet(&poisoned, output) {
        let _ = std::fs::remove_file(&truth_out);
        return Err(e.into());
    }
    if out.wb_agent.is_some() {
        eprintln!(
            "wrote the attacked victim's offline checkpoint to {}",
            wb_dir(output).display()
        );
    }
    Ok(truth)
}
