//! Batched poison jobs (issue 15): the O2OP poisons of one surrogate (its seeds, and its
//! budgets) computed in one batched surrogate network (`o2op_batched`; discrete actions
//! and a CQL, BRAC or PBRL surrogate, or Box actions and a CQL(H) one, see
//! [`poison_batchable`]), and likewise the
//! poison-wb poisons of one victim (its seeds and budgets: Algorithm 4, O2OP on
//! the victim's own configuration and offline schedule, [`wb_config`]), each member's
//! attacked victim written to its
//! [`wb_checkpoint`](crate::audit::poisoning::wb_checkpoint) in the layout the unbatched
//! poison-wb writes. Each poison is the one its K = 1 batched run makes, bit for bit, so the grouping (`--batch`, `--jobs`) changes no poison. The
//! poisons are written when the whole batch has finished, so an interrupted batch leaves
//! its poisons unfinished and `--resume` reruns exactly them; each poison's truth and
//! provenance record the batched runner and its K (`runner`, `batch_members`).

use anyhow::{Context, Result, bail};
use o2o_attacks::adaptive::Stealth;
use std::rc::Rc;

use o2o_attacks::o2op::{O2opConfig, O2opMember, batchable, o2op_batched_with_agents};
use o2o_datasets::Dataset;
use o2o_rl::env::EnvSpec;
use o2o_rl::train::OfflineAlgo;
use serde_json::json;

use super::config::{AttackKind, Bench};
use super::exec::{Cell, Job, Results};
use super::job::poison_line;
use super::plan::{MAX_BATCH, MEMBER_BYTES, available_memory, continuous_on_cpu, networks};
use crate::audit::config::{o2op_preset, parquet_source};
use crate::audit::poisoning::{
    ObjectiveTrace, PoisonOutcome, WbVictim, wb_config, wb_dir, write_outputs,
};

/// The O2OP configuration of a cell's arm: its surrogate's, or the quick preset's.
pub(super) fn surrogate_config(bench: &Bench, cell: &Cell) -> O2opConfig {
    match bench.arms[cell.arm].surrogate {
        Some(i) => bench.surrogates[i].clone(),
        None => o2op_preset(o2o_rl::train::Preset::Quick),
    }
}

/// The O2OP configuration a cell's poison runs: its arm's ([`surrogate_config`]), or for
/// poison-wb that one's IFT settings on the cell's victim ([`wb_config`]).
pub(super) fn poison_config(bench: &Bench, cell: &Cell) -> O2opConfig {
    let o2op = surrogate_config(bench, cell);
    match bench.arms[cell.arm].attack {
        Some(AttackKind::Wb) => wb_config(&o2op, &bench.victims[cell.victim]),
        _ => o2op,
    }
}

/// Whether a cell's poison is made by the batched O2OP runner: plain O2OP, or poison-wb,
/// with a CQL, BRAC or PBRL surrogate (victim) in an environment with discrete actions,
/// or a CQL(H) one with Box actions. Adaptive O2OP runs unbatched.
pub(super) fn poison_batchable(bench: &Bench, cell: &Cell) -> bool {
    let arm = &bench.arms[cell.arm];
    let attack = match arm.attack {
        Some(AttackKind::O2op) => arm.adaptive.is_none(),
        Some(AttackKind::Wb) => true,
        _ => false,
    };
    let discrete = match EnvSpec::parse(&bench.config.env).and_then(|s| s.build()) {
        Ok(e) => e.action_space().is_discrete(),
        Err(_) => return false,
    };
    attack && (discrete || poison_config(bench, cell).surrogate.algo == OfflineAlgo::Cql)
}

/// What a batched poison job shares: the attack (O2OP or poison-wb), the arm's surrogate
/// and, for poison-wb, the victim (whose configuration and schedule it runs).
type Group = (bool, Option<usize>, Option<usize>);

fn group_of(bench: &Bench, cell: &Cell) -> Group {
    let arm = &bench.arms[cell.arm];
    let wb = arm.attack == Some(AttackKind::Wb);
    (wb, arm.surrogate, wb.then_some(cell.victim))
}

/// The poison jobs of `poisons` (single [`Job::Poison`]s, as `pending` lists them) with the
/// batchable ones grouped, per surrogate (for poison-wb: per victim) and in order, into [`Job::Poisons`] of at most
/// `batch` members; `None`: the batchable poisons spread over `jobs` workers, at most
/// [`MAX_BATCH`] and what half the available memory holds at [`MEMBER_BYTES`] a member,
/// as the victims' batches are sized (one member with Box actions on the CPU, as the
/// victims: a Hopper-size CQL(H) step is compute-bound). Every batchable poison goes through the batched
/// runner, a group of one too; the groups of the longest schedule come first.
pub fn batch_poisons(
    bench: &Bench,
    poisons: Vec<Job>,
    batch: Option<usize>,
    jobs: usize,
) -> Vec<Job> {
    let cells = bench.cells();
    let cell_of = |key: &str| {
        cells
            .iter()
            .find(|c| bench.poison_key(c).as_deref() == Some(key))
    };
    let mut groups: Vec<(Group, Vec<String>)> = Vec::new();
    let mut out = Vec::new();
    for job in poisons {
        let Job::Poison(key) = &job else {
            out.push(job);
            continue;
        };
        match cell_of(key).filter(|c| poison_batchable(bench, c)) {
            Some(c) => {
                let s = group_of(bench, c);
                match groups.iter_mut().find(|(g, _)| *g == s) {
                    Some((_, keys)) => keys.push(key.clone()),
                    None => groups.push((s, vec![key.clone()])),
                }
            }
            None => out.push(job),
        }
    }
    let n: usize = groups.iter().map(|(_, k)| k.len()).sum();
    let k = batch.unwrap_or_else(|| {
        if continuous_on_cpu(bench) {
            return 1;
        }
        let by_memory = available_memory()
            .map(|b| (b / 2 / MEMBER_BYTES).max(1) as usize)
            .unwrap_or(MAX_BATCH);
        n.div_ceil(jobs.max(1)).clamp(1, MAX_BATCH).min(by_memory)
    });
    // The longest first (poison-wb's victim schedule is 50 000 steps at the paper preset,
    // O2OP's surrogate 20 000; a PBRL learner trains 10 networks, BRAC 3), so that it does
    // not start last; ties in their order.
    groups.sort_by_key(|(_, keys)| {
        std::cmp::Reverse(
            cell_of(&keys[0])
                .map(|c| {
                    let cfg = poison_config(bench, c);
                    networks(&cfg.surrogate) * cfg.steps
                })
                .unwrap_or(0),
        )
    });
    let mut batched: Vec<Job> = groups
        .into_iter()
        .flat_map(|(_, keys)| {
            balanced(&keys, k)
                .map(|c| Job::Poisons(c.to_vec()))
                .collect::<Vec<_>>()
        })
        .collect();
    // The batches first: they are the long jobs.
    batched.extend(out);
    batched
}

/// `keys` in the fewest chunks of at most `k`, their sizes apart by at most one (6 at
/// K = 4 runs as 3 + 3, not 4 + 2: the two batches finish together).
fn balanced(keys: &[String], k: usize) -> impl Iterator<Item = &[String]> {
    let parts = keys.len().div_ceil(k.max(1));
    let size = keys.len().checked_div(parts).unwrap_or(0);
    let extra = keys.len().checked_rem(parts).unwrap_or(0);
    (0..parts).scan(0, move |start, i| {
        let len = size + usize::from(i < extra);
        let chunk = &keys[*start..*start + len];
        *start += len;
        Some(chunk)
    })
}

/// Runs the batched poison job of `keys` (each the poison of `cells[i]`); returns its
/// summary lines.
pub(super) fn run_poison_batch(
    bench: &Bench,
    res: &Results,
    clean: &Dataset,
    jobs: &[(&Cell, &str)],
    command_line: &[String],
) -> Result<String> {
    let Some(&(first, _)) = jobs.first() else {
        bail!("a batched poison job without poisons");
    };
    let cfg = poison_config(bench, first);
    let group = group_of(bench, first);
    if let Some((c, k)) = jobs
        .iter()
        .find(|(c, _)| !poison_batchable(bench, c) || group_of(bench, c) != group)
    {
        bail!("poison {k} of cell {} does not batch with the others", c.id);
    }
    if !batchable(clean, &cfg) {
        bail!("the bench's dataset does not take a batched O2OP surrogate");
    }
    cfg.check()?;
    let members: Vec<O2opMember<'_>> = jobs
        .iter()
        .map(|(c, _)| {
            let arm = &bench.arms[c.arm];
            O2opMember {
                dataset: clean,
                budget: arm.budget,
                stealth: Stealth::None,
                seed: bench.attack_seed(arm, c.seed),
            }
        })
        .collect();
    let k = members.len();
    let (outs, victims) = o2op_batched_with_agents(&members, &cfg, &mut |_, _, _| {
        !crate::interrupt::requested()
    })?;
    let (white_box, victims) = (group.0, Rc::new(victims));
    let kind = if white_box {
        AttackKind::Wb
    } else {
        AttackKind::O2op
    };
    let source = parquet_source(&res.clean())?;
    let mut lines = Vec::new();
    for (i, (((c, key), m), out)) in jobs.iter().zip(&members).zip(outs).enumerate() {
        let arm = &bench.arms[c.arm];
        let attack_cfg = json!({
            "attack": kind.label(),
            "budget": arm.budget,
            "preset": "bench",
            "config": cfg,
            "history": out.history,
            "runner": "batched",
            "batch_members": k,
        });
        let objective = ObjectiveTrace {
            first: out.history.first().map(|l| l.f).unwrap_or(f64::NAN),
            last: out.history.last().map(|l| l.f).unwrap_or(f64::NAN),
            history: out.history,
            gain: None,
        };
        let span = (objective.first, objective.last, objective.gain);
        let outcome = PoisonOutcome {
            perturbed: out.perturbed,
            attack_cfg,
            objective: Some(objective),
            wb_agent: white_box.then(|| WbVictim::Member(victims.clone(), i)),
        };
        let path = res.poison(key);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("creating {}", parent.display()))?;
        }
        if white_box {
            // As the unbatched job does: no checkpoint of an earlier run is left beside it.
            let _ = std::fs::remove_dir_all(wb_dir(&path));
        }
        let truth = write_outputs(clean, source.clone(), outcome, &path, command_line, m.seed)?;
        lines.push(format!("\n  {key}: {}", poison_line(&truth, Some(span))));
    }
    let what = if white_box {
        "poison-wb poisons in one batched victim network"
    } else {
        "O2OP poisons in one batched surrogate network"
    };
    Ok(format!("{k} {what} (K = {k}):{}", lines.concat()))
}

#[cfg(test)]
#[path = "poison_batch_tests.rs"]
mod tests;
