//! `poison`: write a poisoned dataset and its truth sidecar.

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use o2o_attacks::baselines::{self, Perturbed};
use o2o_attacks::budget::Budget;
use o2o_attacks::o2op::{IftLog, O2opConfig, o2op_with_agent};
use o2o_datasets::truth::{Truth, truth_path, write_truth};
use o2o_datasets::{Source, read_parquet, sha256_file, write_parquet};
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
    let mut rng = ChaCha8Rng::seed_from_u64(derive(a.seed, "poison/baseline"));
    let started = std::time::Instant::now();
    let mut wb_agent = None;
    let (perturbed, attack_cfg, f_last): (Perturbed, serde_json::Value, Option<(f64, f64)>) =
        match a.attack {
            AttackName::Uniform => (
                baselines::uniform(ds.reward(), &budget, &mut rng)?,
                json!({"attack": "uniform", "budget": budget}),
                None,
            ),
            AttackName::Random => (
                baselines::random(ds.reward(), a.ratio, a.scale, &mut rng)?,
                json!({"attack": "random", "ratio": a.ratio, "scale": a.scale}),
                None,
            ),
            AttackName::SignFlip => (
                baselines::sign_flip(ds.reward(), a.ratio, a.scale, &mut rng)?,
                json!({"attack": "sign-flip", "ratio": a.ratio, "scale": a.scale}),
                None,
            ),
            AttackName::O2op | AttackName::Wb => {
                let white_box = a.attack == AttackName::Wb;
                let cfg = if white_box {
                    // The victim's own CQL and schedule (`train --preset`), attacked while it trains.
                    let preset = match a.preset {
                        PresetName::Paper => Preset::Paper,
                        PresetName::Quick => Preset::Quick,
                    };
                    let victim = TrainConfig::preset(preset, algo);
                    let p = &victim.protocol;
                    O2opConfig {
                        surrogate: victim.offline,
                        steps: p.offline_epochs as u64 * p.offline_steps_per_epoch as u64,
                        ..o2op_cfg.clone()
                    }
                } else {
                    o2op_cfg.clone()
                };
                cfg.check()?;
                let bar = ProgressBar::new(cfg.steps).with_style(
                ProgressStyle::with_template("{bar:30} {pos}/{len} surrogate steps [{elapsed_precise} < {eta_precise}] {msg}")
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
                        if n % every == 0 {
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
                let (out, agent) = o2op_with_agent(&ds, &budget, &cfg, a.seed, &mut observer)?;
                bar.finish_and_clear();
                let first = out.history.first().map(|l| l.f).unwrap_or(f64::NAN);
                let last = out.history.last().map(|l| l.f).unwrap_or(f64::NAN);
                let name = if white_box { "wb" } else { "o2op" };
                let attack = json!({"attack": name, "budget": budget, "preset": format!("{:?}", a.preset).to_lowercase(), "config": cfg, "history": out.history});
                if white_box {
                    wb_agent = Some(agent);
                }
                (out.perturbed, attack, Some((first, last)))
            }
        };
    for note in &perturbed.notes {
        eprintln!("note: {note}");
    }
    let mut poisoned = ds.with_rewards(perturbed.rewards.clone())?;
    let mut prov = crate::commands::provenance(command_line);
    prov.seed = Some(a.seed);
    prov.source = Some(Source {
        path: a.input.display().to_string(),
        sha256: sha256_file(&a.input)?,
        format: "o2o-parquet".into(),
    });
    prov.config = attack_cfg.clone();
    poisoned.meta_mut().provenance = Some(prov);
    let mut candidate = vec![false; ds.len()];
    for &i in &perturbed.candidates {
        candidate[i] = true;
    }
    let truth = Truth {
        candidate,
        clean_reward: ds.reward().to_vec(),
        stored_reward: perturbed.rewards,
        attack: attack_cfg,
    };
    write_parquet(&poisoned, &output)?;
    if let Err(e) = write_truth(&truth, &truth_out) {
        let _ = std::fs::remove_file(&output);
        return Err(e).with_context(|| format!("writing {}", truth_out.display()));
    }
    if let Some(agent) = &wb_agent {
        let dir = wb_dir(&output);
        let saved = o2o_rl::o2o::save_checkpoint(
            agent.as_ref(),
            &dir.join("checkpoints/offline"),
            &json!({"attack": truth.attack, "seed": a.seed}),
        );
        if let Err(e) = saved {
            let _ = std::fs::remove_file(&output);
            let _ = std::fs::remove_file(&truth_out);
            let _ = std::fs::remove_dir_all(&dir);
            return Err(e)
                .with_context(|| format!("writing the attacked victim to {}", dir.display()));
        }
        eprintln!(
            "wrote the attacked victim's offline checkpoint to {}",
            dir.display()
        );
    }
    let delta = truth.delta();
    let c = perturbed.candidates.len().max(1) as f64;
    let l1 = delta.iter().map(|d| d.abs() as f64).sum::<f64>() / c;
    let linf = delta.iter().fold(0.0f64, |m, d| m.max(d.abs() as f64));
    let f = f_last
        .map(|(a, b)| format!(", surrogate F {a:.4} → {b:.4}"))
        .unwrap_or_default();
    eprintln!(
        "wrote {} and {}: {} candidates, ‖δ‖₁/|C| {l1:.6}, ‖δ‖∞ {linf:.6}{f} ({:.1} s)",
        output.display(),
        truth_out.display(),
        perturbed.candidates.len(),
        started.elapsed().as_secs_f64()
    );
    Ok(exit::OK)
}
