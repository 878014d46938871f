//! A batch job: cells of one victim whose victims train together in one batched network
//! (DESIGN.md, "Batched victims"; `o2o::run_batched`). Each cell's defense runs first;
//! then every training key (src/bench/reuse.rs) that no finished cell has trained becomes
//! one member, and the cells that share a key take that member's victim. One cell file
//! per cell as for unbatched cells; the cell files are written when the batch ends, so an
//! interrupted batch leaves its cells unfinished and `--resume` reruns exactly them.

use anyhow::{Result, bail};
use o2o_datasets::Dataset;
use o2o_rl::env::EnvSpec;
use o2o_rl::o2o::{BatchMember, run_batched};

use super::config::Bench;
use super::exec::{Cell, Results};
use super::job::{Defended, Trained, defend, finish_cell, reused, run_folder};

/// Runs `cells` (all of one victim, all batched: `Bench::batched`) as one batched job;
/// returns their summary lines.
pub(super) fn run_batch(
    bench: &Bench,
    res: &Results,
    clean: &Dataset,
    cells: &[&Cell],
) -> Result<String> {
    let Some(first) = cells.first() else {
        bail!("a batch job without cells");
    };
    if let Some(c) = cells
        .iter()
        .find(|c| c.victim != first.victim || !bench.batched(c))
    {
        bail!(
            "cell {} does not batch with {} (another victim, or one that trains alone)",
            c.id,
            first.id
        );
    }
    let defended: Vec<Defended> = cells
        .iter()
        .map(|c| defend(bench, res, clean, c))
        .collect::<Result<_>>()?;
    let mut trained: Vec<Option<Trained>> = cells
        .iter()
        .zip(&defended)
        .map(|(c, d)| reused(res, c, d))
        .collect::<Result<_>>()?;
    // One member per training key left.
    let mut members: Vec<usize> = Vec::new();
    for i in 0..cells.len() {
        if trained[i].is_none() && !members.iter().any(|&j| defended[j].key == defended[i].key) {
            members.push(i);
        }
    }
    // Members that start from an offline checkpoint (poison-wb × no defense) train in a
    // batched network of their own: they skip the offline phase the others run.
    let (loaded, fresh): (Vec<usize>, Vec<usize>) = members
        .iter()
        .partition(|&&i| defended[i].offline_from.is_some());
    let spec = EnvSpec::parse(&bench.config.env)?;
    for group in [fresh, loaded].iter().filter(|g| !g.is_empty()) {
        let k = group.len() as u64;
        let folders = group
            .iter()
            .map(|&i| run_folder(bench, res, cells[i], defended[i].offline_from.as_deref(), k))
            .collect::<Result<Vec<_>>>()?;
        let batch: Vec<BatchMember<'_>> = group
            .iter()
            .zip(&folders)
            .map(|(&i, (dir, run_config))| BatchMember {
                dataset: &defended[i].data,
                seed: cells[i].seed,
                dir,
                run_config,
                offline_from: defended[i].offline_from.as_deref(),
            })
            .collect();
        let summaries = run_batched(
            &batch,
            &spec,
            &bench.victims[first.victim],
            &mut |_, _, _| !crate::interrupt::requested(),
        )?;
        for (&i, summary) in group.iter().zip(summaries) {
            trained[i] = Some(Trained {
                summary,
                by: cells[i].id.clone(),
                members: k,
            });
        }
    }
    let k = members.len() as u64;
    // The cells that share a member's key take its victim (they have no run folder).
    for i in 0..cells.len() {
        if trained[i].is_some() {
            continue;
        }
        let Some(&j) = members
            .iter()
            .find(|&&j| defended[j].key == defended[i].key)
        else {
            bail!("cell {}: no victim for its training key", cells[i].id);
        };
        let source = trained[j]
            .as_ref()
            .map(|t| Trained {
                summary: t.summary.clone(),
                by: t.by.clone(),
                members: t.members,
            })
            .ok_or_else(|| anyhow::anyhow!("member {} has no summary", cells[j].id))?;
        let run = res.run(&cells[i].id);
        if run.exists() {
            std::fs::remove_dir_all(&run)?;
        }
        trained[i] = Some(source);
    }
    // The members' cell files first, so that a record never names an unfinished cell.
    let mut order: Vec<usize> = members.clone();
    order.extend((0..cells.len()).filter(|i| !members.contains(i)));
    let mut lines = Vec::new();
    for i in order {
        let t = trained[i]
            .as_ref()
            .ok_or_else(|| anyhow::anyhow!("cell {} has no victim", cells[i].id))?;
        let line = finish_cell(bench, res, cells[i], &defended[i], t)?;
        lines.push(format!("\n  {}: {line}", cells[i].id));
    }
    Ok(format!(
        "{} cells, {k} victims trained in one batched network (K = {k}):{}",
        cells.len(),
        lines.concat()
    ))
}
