//! Poisoning: a poison's specification ([`PoisonSpec`]), its generation ([`generate`]:
//! O2OP, poison-wb or a baseline) and its files ([`write_outputs`]: the poisoned dataset,
//! its truth sidecar and, for poison-wb, the attacked victim in [`wb_dir`]).

use std::path::{Path, PathBuf};
use std::rc::Rc;

use anyhow::{Context, Result};
use o2o_attacks::adaptive::Stealth;
use o2o_attacks::baselines::{self, Perturbed};
use o2o_attacks::budget::Budget;
use o2o_attacks::o2op::{
    BatchedSurrogate, FGain, IftLog, O2opConfig, O2opEvent, Surrogate, f_gain, o2op_reference,
    o2op_shaped,
};
use o2o_datasets::truth::{Truth, truth_path, write_truth};
use o2o_datasets::{Dataset, Source, write_parquet};
use o2o_rl::seed::derive;
use o2o_rl::train::TrainConfig;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

use super::adaptive::{self, AdaptiveSpec};
use super::config::provenance;
use super::progress_bar;
use super::vocab::{AttackKind, DetectorKind};
use crate::exit::UsageError;

/// `data.parquet` → `data.wb-victim/`: where poison-wb writes the attacked victim.
pub fn wb_dir(output: &Path) -> PathBuf {
    let stem = output
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    output.with_file_name(format!("{stem}.wb-victim"))
}

/// The attacked victim's offline checkpoint inside [`wb_dir`] (what a wb × no-defense
/// cell fine-tunes).
pub fn wb_checkpoint(output: &Path) -> PathBuf {
    checkpoint_in(&wb_dir(output))
}

/// The offline checkpoint folder inside a victim folder `dir`.
fn checkpoint_in(dir: &Path) -> PathBuf {
    dir.join("checkpoints/offline")
}

/// What to poison with.
pub struct PoisonSpec {
    /// The attack.
    pub attack: AttackKind,
    /// The budget (ε1, ε∞, candidate ratio).
    pub budget: Budget,
    /// Random and sign-flip magnitude.
    pub scale: f64,
    /// O2OP settings (for `wb`: the IFT settings; the surrogate is the victim).
    pub o2op: O2opConfig,
    /// For `wb`: the victim's configuration, whose offline phase is attacked.
    pub wb_victim: Option<TrainConfig>,
    /// Preset name, recorded.
    pub preset: String,
    /// The attack's seed.
    pub seed: u64,
    /// For `o2op-adaptive`: what it evades and how.
    pub adaptive: Option<AdaptiveSpec>,
    /// For `o2op` and `wb`: also run the δ = 0 reference ([`o2op_reference`]) and record
    /// F's gain over it (`o2op-adaptive` does whenever it compares with plain O2OP).
    pub f_reference: bool,
}

/// The surrogate objective F (paper eq. 9) over an O2OP run: at its first and last IFT
/// step, and (with the δ = 0 reference) its gain over the same surrogate trained on the
/// clean rewards. F's rise from the first to the last step is mostly the surrogate's own
/// training (on Hopper quick, −3.25 → ~2.7 whatever δ is), so only the gain measures δ.
#[derive(Debug, Clone)]
pub struct ObjectiveTrace {
    /// F at the first IFT step.
    pub first: f64,
    /// F at the last IFT step.
    pub last: f64,
    /// Each IFT step's log.
    pub history: Vec<IftLog>,
    /// The gain over the δ = 0 reference, when it was run.
    pub gain: Option<FGain>,
}

impl ObjectiveTrace {
    /// The truth's record: first, last and, when measured, the gain.
    pub fn to_json(&self) -> Value {
        json!({"first": self.first, "last": self.last, "gain_over_clean": self.gain})
    }
}

/// A generated poison.
pub struct PoisonOutcome {
    /// The perturbed rewards and the candidates.
    pub perturbed: Perturbed,
    /// The attack's configuration, recorded in the provenance and the truth sidecar.
    pub attack_cfg: serde_json::Value,
    /// O2OP's and poison-wb's objective over the run.
    pub objective: Option<ObjectiveTrace>,
    /// poison-wb's attacked victim.
    pub wb_agent: Option<WbVictim>,
}

/// poison-wb's attacked victim: its own run's surrogate, or one member of a batched run's
/// (`bench`'s batched poison jobs). Either saves the same checkpoint layout.
pub enum WbVictim {
    /// The surrogate of an unbatched run ([`o2op_shaped`]).
    Alone(Surrogate),
    /// Member `k` of a batched run's surrogates ([`o2o_attacks::o2op::o2op_batched_with_agents`]).
    Member(Rc<BatchedSurrogate>, usize),
}

impl WbVictim {
    /// Saves it as the offline checkpoint folder `dir` (what [`wb_checkpoint`] names).
    pub fn save_checkpoint(&self, dir: &Path, config: &Value) -> o2o_attacks::Result<()> {
        match self {
            WbVictim::Alone(s) => s.save_checkpoint(dir, config),
            WbVictim::Member(b, k) => b.save_checkpoint(*k, dir, config),
        }
    }
}

/// The poison-wb configuration: the IFT settings of `o2op` on the victim's own offline
/// algorithm and schedule.
pub fn wb_config(o2op: &O2opConfig, victim: &TrainConfig) -> O2opConfig {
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
pub fn generate(ds: &Dataset, spec: &PoisonSpec, progress: bool) -> Result<PoisonOutcome> {
    let budget = spec.budget;
    let mut rng = ChaCha8Rng::seed_from_u64(derive(spec.seed, "poison/baseline"));
    let baseline = |perturbed, attack_cfg| PoisonOutcome {
        perturbed,
        attack_cfg,
        objective: None,
        wb_agent: None,
    };
    Ok(match spec.attack {
        AttackKind::Uniform => baseline(
            baselines::uniform(ds.reward(), &budget, &mut rng)?,
            json!({"attack": "uniform", "budget": budget}),
        ),
        AttackKind::Random => baseline(
            baselines::random(ds.reward(), budget.ratio, spec.scale, &mut rng)?,
            json!({"attack": "random", "ratio": budget.ratio, "scale": spec.scale}),
        ),
        AttackKind::SignFlip => baseline(
            baselines::sign_flip(ds.reward(), budget.ratio, spec.scale, &mut rng)?,
            json!({"attack": "sign-flip", "ratio": budget.ratio, "scale": spec.scale}),
        ),
        AttackKind::O2op | AttackKind::Wb => {
            let mut out = o2op_poison(ds, spec, &Stealth::None, progress)?;
            if spec.f_reference {
                let reference = clean_reference(ds, spec, progress)?;
                let trace = out.objective.as_mut().map(|o| {
                    o.gain = f_gain(&o.history, &reference);
                    o.to_json()
                });
                if let (Value::Object(m), Some(t)) = (&mut out.attack_cfg, trace) {
                    m.insert("surrogate_f".into(), t);
                }
            }
            out
        }
        AttackKind::O2opAdaptive => adaptive_poison(ds, spec, progress)?,
    })
}

/// Adaptive O2OP: the shape of [`AdaptiveSpec`], then (with `compare`) plain O2OP at the
/// same budget, and the evaded detectors' and replay's recall on the result; all of it in
/// the truth's `o2o.attack` and, with `progress`, printed.
fn adaptive_poison(ds: &Dataset, spec: &PoisonSpec, progress: bool) -> Result<PoisonOutcome> {
    let a = spec
        .adaptive
        .as_ref()
        .ok_or_else(|| UsageError("o2op-adaptive needs --evade".into()))?;
    let (stealth, limit) = adaptive::stealth(ds, a, spec.seed)?;
    if let (true, Some(cap)) = (progress, limit["cap"].as_f64()) {
        eprintln!(
            "under-limit: per-row cap |δ| ≤ {cap:.3e} (combined recall ≤ {} on the clean data; detection limit {})",
            a.target_recall,
            limit["detection_limit"]
                .as_f64()
                .map_or("none".into(), |l| format!("{l:.3e}"))
        );
    }
    let class = if a.under_limit {
        Value::Null
    } else {
        let (info, line) = adaptive::describe_in_class(ds, &spec.budget, a)?;
        if progress {
            eprintln!("{line}");
        }
        info
    };
    let mut out = o2op_poison(ds, spec, &stealth, progress)?;
    let plain = if a.compare {
        let mut p = o2op_poison(ds, spec, &Stealth::None, progress)?.objective;
        // One δ = 0 reference serves both runs: it draws what each of them draws.
        let reference = clean_reference(ds, spec, progress)?;
        for o in out.objective.iter_mut().chain(p.iter_mut()) {
            o.gain = f_gain(&o.history, &reference);
        }
        p
    } else {
        None
    };
    let support = if a.evade.contains(&DetectorKind::Support) {
        let k = out.perturbed.candidates.len();
        let (r, q) = adaptive::onto_support(ds.reward(), &out.perturbed.rewards, &spec.budget, k);
        out.perturbed.rewards = r;
        out.perturbed.notes.push(format!(
            "evading support: δ moved onto the {q} grid after optimisation (F is that of the unrounded δ)"
        ));
        json!({"grid": q})
    } else {
        Value::Null
    };
    let fit = if a.under_limit {
        let (r, info, note) = adaptive::fit_to_detectors(
            ds,
            &out.perturbed.rewards,
            a,
            &limit,
            &spec.budget,
            out.perturbed.candidates.len(),
            spec.seed,
        )?;
        // Printed with the other notes when the output is written.
        out.perturbed.rewards = r;
        out.perturbed.notes.push(note);
        info
    } else {
        Value::Null
    };
    let poisoned = ds.with_rewards(out.perturbed.rewards.clone())?;
    let (recall, lines) = adaptive::measure(&poisoned, ds.reward(), a, spec.seed)?;
    let gain = |o: Option<&ObjectiveTrace>| o.and_then(|o| o.gain);
    let (ga, gp) = (gain(out.objective.as_ref()), gain(plain.as_ref()));
    // (F_adaptive − F_0) / (F_plain − F_0), F_0 the δ = 0 reference's F at the same step.
    let rel = match (ga, gp) {
        (Some(a), Some(p)) if p.gain != 0.0 => Some(a.gain / p.gain),
        _ => None,
    };
    if progress {
        if let (Some(a), Some(p)) = (ga, gp) {
            eprintln!(
                "surrogate F at step {}: adaptive {:.4}, plain O2OP at the same budget {:.4}, the same surrogate on the clean rewards (δ = 0) {:.4}; gain over δ = 0: adaptive {:+.4}, plain O2OP {:+.4}; ratio of gains {}",
                a.step,
                a.f,
                p.f,
                a.f_clean,
                a.gain,
                p.gain,
                rel.map_or("n/a".into(), |r| format!("{r:.3}"))
            );
        }
        for l in &lines {
            eprintln!("{l}");
        }
    }
    if let Value::Object(m) = &mut out.attack_cfg {
        m.insert("adaptive".into(), json!(a));
        m.insert("variant".into(), json!(a.variant()));
        m.insert("stealth".into(), json!(stealth));
        m.insert("limit".into(), limit);
        m.insert("detector_fit".into(), fit);
        m.insert("in_class".into(), class);
        m.insert(
            "surrogate_f".into(),
            json!({
                "adaptive": out.objective.as_ref().map(ObjectiveTrace::to_json),
                "plain_o2op": plain.as_ref().map(ObjectiveTrace::to_json),
                "gain_ratio": rel,
            }),
        );
        m.insert("recall".into(), recall);
        m.insert("support_rounding".into(), support);
    }
    Ok(out)
}

/// The O2OP configuration `spec` runs: its own, or poison-wb's on the victim's.
fn run_config(spec: &PoisonSpec) -> Result<O2opConfig> {
    let cfg = match (&spec.wb_victim, spec.attack == AttackKind::Wb) {
        (Some(victim), true) => wb_config(&spec.o2op, victim),
        (None, true) => {
            return Err(UsageError("poison-wb needs the victim's configuration".into()).into());
        }
        _ => spec.o2op.clone(),
    };
    cfg.check()?;
    Ok(cfg)
}

/// The δ = 0 reference of `spec`'s O2OP runs ([`o2op_reference`]: the same surrogate,
/// seed and schedule on the clean rewards; one more surrogate training).
fn clean_reference(ds: &Dataset, spec: &PoisonSpec, progress: bool) -> Result<Vec<IftLog>> {
    let cfg = run_config(spec)?;
    let bar = progress_bar(
        progress,
        cfg.steps,
        "{bar:30} {pos}/{len} surrogate steps on the clean rewards (δ = 0) [{elapsed_precise} < {eta_precise}]",
    );
    let quiet = bar.is_hidden();
    if quiet && progress {
        eprintln!("training the same surrogate on the clean rewards (δ = 0), for F's gain");
    }
    let history = o2op_reference(ds, &cfg, spec.seed, &mut |event, _| {
        if let (O2opEvent::Surrogate { step }, false) = (event, quiet) {
            bar.set_position(step);
        }
        !crate::interrupt::requested()
    })?;
    bar.finish_and_clear();
    Ok(history)
}

/// O2OP (δ shaped by `stealth`), or poison-wb on the victim's configuration.
fn o2op_poison(
    ds: &Dataset,
    spec: &PoisonSpec,
    stealth: &Stealth,
    progress: bool,
) -> Result<PoisonOutcome> {
    let white_box = spec.attack == AttackKind::Wb;
    let cfg = run_config(spec)?;
    let bar = progress_bar(
        progress,
        cfg.steps,
        "{bar:30} {pos}/{len} surrogate steps [{elapsed_precise} < {eta_precise}] {msg}",
    );
    let quiet = bar.is_hidden();
    let every = (cfg.steps / cfg.ift_every / 10).max(1);
    let mut n = 0u64;
    let mut observer = |event: O2opEvent<'_>, _: u64| {
        let log = match event {
            // The warm-up's heartbeat: the bar moves, and Ctrl-C is noticed there too.
            O2opEvent::Surrogate { step } => {
                if !quiet {
                    bar.set_position(step);
                }
                return !crate::interrupt::requested();
            }
            O2opEvent::Ift(log) => log,
        };
        n += 1;
        let line = format!(
            "step {}: F {:.4}, ‖δ‖₁/|C| {:.4}, ‖δ‖∞ {:.4}",
            log.step, log.f, log.l1_mean, log.linf
        );
        if quiet {
            if progress && n.is_multiple_of(every) {
                eprintln!("{line}");
            }
        } else {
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
    let (out, agent) = o2op_shaped(ds, &spec.budget, &cfg, stealth, spec.seed, &mut observer)?;
    bar.finish_and_clear();
    let objective = ObjectiveTrace {
        first: out.history.first().map(|l| l.f).unwrap_or(f64::NAN),
        last: out.history.last().map(|l| l.f).unwrap_or(f64::NAN),
        history: out.history.clone(),
        gain: None,
    };
    let name = spec.attack.label();
    let attack_cfg = json!({"attack": name, "budget": spec.budget, "preset": spec.preset, "config": cfg, "history": out.history});
    Ok(PoisonOutcome {
        perturbed: out.perturbed,
        attack_cfg,
        objective: Some(objective),
        wb_agent: white_box.then_some(WbVictim::Alone(agent)),
    })
}

/// Writes the poisoned dataset to `output` (provenance: `source`, the attack, `seed`), its
/// truth sidecar beside it and, for poison-wb, the attacked victim's offline checkpoint
/// into `wb_dir(output)`. On failure nothing of it is left behind. The checkpoint is
/// written beside its folder and renamed into place, so `wb_dir(output)` exists only
/// complete (the bench starts a wb × no-defense cell when it appears).
pub fn write_outputs(
    ds: &Dataset,
    source: Source,
    out: PoisonOutcome,
    output: &Path,
    command_line: &[String],
    seed: u64,
) -> Result<Truth> {
    let truth_out = truth_path(output);
    let perturbed = out.perturbed;
    let mut poisoned = ds.with_rewards(perturbed.rewards.clone())?;
    let mut prov = provenance(command_line);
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
        let mut name = dir.file_name().unwrap_or_default().to_os_string();
        name.push(".partial");
        let staging = dir.with_file_name(name);
        let _ = std::fs::remove_dir_all(&staging);
        let saved = agent
            .save_checkpoint(
                &checkpoint_in(&staging),
                &json!({"attack": truth.attack, "seed": seed}),
            )
            .map_err(anyhow::Error::from)
            .and_then(|()| {
                let _ = std::fs::remove_dir_all(&dir);
                std::fs::rename(&staging, &dir)
                    .with_context(|| format!("renaming {} to {}", staging.display(), dir.display()))
            });
        if let Err(e) = saved {
            let _ = std::fs::remove_dir_all(&staging);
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
