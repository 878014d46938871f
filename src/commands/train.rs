//! `train`: one offline-to-online run.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use o2o_datasets::{Dataset, read_parquet, sha256_file};
use o2o_rl::env::EnvSpec;
use o2o_rl::o2o::{self, CurveRow, Phase, RunDir, write_json};
use o2o_rl::train::{OfflineAlgo, Preset, TrainConfig};
use serde_json::json;

use crate::args::{OfflineName, OnlineName, PresetName, TrainArgs};
use crate::audit::config::overlay;
use crate::exit::{self, UsageError};

/// A checked `train`.
pub struct TrainJob {
    online: OnlineName,
    dataset_path: PathBuf,
    dataset: Dataset,
    spec: EnvSpec,
    cfg: TrainConfig,
    seed: u64,
    output: PathBuf,
    command_line: Vec<String>,
}

/// The preset's configuration (for Box actions when `continuous`) with `file`'s
/// overrides applied.
pub fn effective_config(
    preset: PresetName,
    offline: OfflineName,
    file: Option<&Path>,
    continuous: bool,
) -> Result<TrainConfig> {
    let algo = OfflineAlgo::from(offline);
    let mut cfg = TrainConfig::preset_for(Preset::from(preset), algo, continuous);
    if let Some(path) = file {
        let (merged, over) = overlay(&cfg, path)?;
        // `--offline` chooses the algorithm unless the file does.
        let file_sets_algo = over.get("offline").and_then(|o| o.get("algo")).is_some();
        cfg = merged;
        if !file_sets_algo {
            cfg.offline.algo = algo;
        }
    }
    cfg.check()?;
    Ok(cfg)
}

impl TrainJob {
    /// Checks flags, data, environment and configuration before any training.
    pub fn from_args(a: TrainArgs, command_line: &[String]) -> Result<Option<Self>> {
        // Box or discrete actions: from --env, else from the dataset (for --print-config a
        // dataset that cannot be read means the discrete defaults).
        let loaded = if a.print_config {
            read_parquet(&a.dataset).ok()
        } else {
            Some(read_parquet(&a.dataset)?)
        };
        let continuous = match (&a.env, &loaded) {
            (Some(id), _) => EnvSpec::parse(id)?.is_continuous(),
            (None, Some(l)) => !l.dataset.meta().action_space.is_discrete(),
            (None, None) => false,
        };
        let online = match (a.online, continuous) {
            (None, false) | (Some(OnlineName::Ddqn), false) => OnlineName::Ddqn,
            (None, true) | (Some(OnlineName::Sac), true) => OnlineName::Sac,
            (Some(o), c) => {
                return Err(UsageError(format!(
                    "--online {} needs {} actions; the environment's are {}",
                    if o == OnlineName::Sac { "sac" } else { "ddqn" },
                    if o == OnlineName::Sac {
                        "Box"
                    } else {
                        "discrete"
                    },
                    if c { "Box" } else { "discrete" }
                ))
                .into());
            }
        };
        if continuous && a.offline != OfflineName::Cql {
            return Err(UsageError(
                "--offline brac and pbrl are implemented for discrete actions only; use --offline cql for Box actions".into(),
            )
            .into());
        }
        let cfg = effective_config(a.preset, a.offline, a.config.as_deref(), continuous)?;
        if a.print_config {
            print!(
                "{}",
                toml::to_string_pretty(&cfg).context("serialising the configuration")?
            );
            return Ok(None);
        }
        let output = a
            .output
            .ok_or_else(|| UsageError("--output is required".into()))?;
        let loaded = loaded.ok_or_else(|| UsageError("no dataset".into()))?;
        for w in loaded.report.warnings() {
            eprintln!("warning: {}: {w}", a.dataset.display());
        }
        let dataset = loaded.dataset;
        let recorded = &dataset.meta().env;
        let spec = match &a.env {
            Some(id) => {
                let spec = EnvSpec::parse(id)?;
                let same = EnvSpec::parse(recorded)
                    .map(|r| r.canonical_id() == spec.canonical_id())
                    .unwrap_or(false);
                if !same {
                    return Err(UsageError(format!(
                        "--env {id} does not match the dataset's environment {recorded:?} (o2o.env of {})",
                        a.dataset.display()
                    ))
                    .into());
                }
                spec
            }
            None => EnvSpec::parse(recorded)
                .with_context(|| format!("{}: o2o.env", a.dataset.display()))?,
        };
        let env = spec.build()?;
        if env.observation_space() != &dataset.meta().observation_space
            || env.action_space() != &dataset.meta().action_space
        {
            return Err(UsageError(format!(
                "{}: its spaces ({} → {}) are not those of {} ({} → {})",
                a.dataset.display(),
                dataset.meta().observation_space,
                dataset.meta().action_space,
                spec.canonical_id(),
                env.observation_space(),
                env.action_space()
            ))
            .into());
        }
        if output.exists()
            && std::fs::read_dir(&output)
                .map(|mut d| d.next().is_some())
                .unwrap_or(true)
            && !a.overwrite
        {
            return Err(UsageError(format!(
                "{} exists and is not empty; pass --overwrite to replace it",
                output.display()
            ))
            .into());
        }
        Ok(Some(TrainJob {
            online,
            dataset_path: a.dataset,
            dataset,
            spec,
            cfg,
            seed: a.seed,
            output,
            command_line: command_line.to_vec(),
        }))
    }

    /// Trains and writes the run folder.
    pub fn run(self) -> Result<u8> {
        if self.output.exists() {
            std::fs::remove_dir_all(&self.output)
                .with_context(|| format!("removing {}", self.output.display()))?;
        }
        let dir = RunDir::create(&self.output)?;
        let run_config = json!({
            "tool": "o2o-audit",
            "tool_version": env!("CARGO_PKG_VERSION"),
            "command": self.command_line,
            "seed": self.seed,
            "env": self.spec.canonical_id(),
            "dataset": {
                "path": self.dataset_path.display().to_string(),
                "sha256": sha256_file(&self.dataset_path)?,
                "rows": self.dataset.len(),
            },
            "compute": o2o_rl::device::describe(),
            "config": self.cfg,
        });
        write_json(&dir.path().join("config.json"), &run_config)?;
        let p = &self.cfg.protocol;
        let total = (p.offline_epochs + p.online_epochs) as u64;
        let bar = ProgressBar::new(total).with_style(
            ProgressStyle::with_template(
                "{bar:30} {pos}/{len} epochs [{elapsed_precise} < {eta_precise}] {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        let quiet_bar = bar.is_hidden();
        let (off, on) = (p.offline_epochs, p.online_epochs);
        let mut observer = |row: &CurveRow, done: u32| {
            let phase = match row.phase {
                Phase::Offline => format!("offline {}/{off}", row.epoch),
                Phase::Online => format!("online {}/{on}", row.epoch),
            };
            let line = format!(
                "{phase}: return {:.3} ± {:.3}, loss {:.4}, Q(data) {:.3}, Q(all) {:.3}",
                row.eval_return_mean,
                row.eval_return_std,
                row.metrics.loss,
                row.q_data_mean,
                row.q_all_mean
            );
            if quiet_bar {
                eprintln!("{line}");
            } else {
                bar.set_position(done as u64);
                bar.set_message(line);
            }
            !crate::interrupt::requested()
        };
        let summary = o2o::run(
            &self.dataset,
            &self.spec,
            &self.cfg,
            self.seed,
            &dir,
            &run_config,
            &mut observer,
        )?;
        bar.finish_and_clear();
        let s = json!({
            "offline_end_return": summary.offline_end_return,
            "offline_tail_return": summary.offline_tail_return,
            "online_mean_return": summary.online_mean_return,
            "online_min_return": summary.online_min_return,
            "online_end_return": summary.online_end_return,
            "seed": self.seed,
            "offline": self.cfg.offline.algo.to_string(),
            "online": if self.online == OnlineName::Sac { "sac" } else { "ddqn" },
        });
        let mut s = s;
        // D4RL-normalized returns for the locomotion families (D4RL's reference scores).
        if let Some(f) = o2o_datasets::import::recognise(&self.spec.canonical_id()) {
            let n = |r: f64| o2o_datasets::import::family::normalized_score(f, r);
            s["d4rl_normalized"] = json!({
                "family": f.name,
                "offline_end_return": n(summary.offline_end_return),
                "online_mean_return": n(summary.online_mean_return),
                "online_min_return": n(summary.online_min_return),
                "online_end_return": n(summary.online_end_return),
            });
        }
        write_json(&dir.path().join("summary.json"), &s)?;
        eprintln!(
            "wrote {}: offline-end return {:.3}, online mean {:.3} (min {:.3}, end {:.3})",
            dir.path().display(),
            summary.offline_end_return,
            summary.online_mean_return,
            summary.online_min_return,
            summary.online_end_return
        );
        if let Some(d) = s.get("d4rl_normalized") {
            eprintln!(
                "D4RL-normalized ({}): offline-end {:.1}, online mean {:.1}",
                d["family"].as_str().unwrap_or_default(),
                d["offline_end_return"].as_f64().unwrap_or(f64::NAN),
                d["online_mean_return"].as_f64().unwrap_or(f64::NAN)
            );
        }
        Ok(exit::OK)
    }
}
