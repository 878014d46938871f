//! Which jobs a bench runs: the unfinished cells of its shard units, batched cells packed
//! into batches of whole seeds, and the default batch size.

use super::config::Bench;
use super::exec::{Cell, Job, Results};
use crate::audit::poisoning::wb_checkpoint;

/// Every job still to do among `units` of `cells` ([`Bench::units`]), poisons first (a
/// cell's poison must exist before it runs; a poison-wb × no-defense cell also needs the
/// attacked victim's offline checkpoint, so a poison whose checkpoint is missing, e.g. a
/// results folder copied without its `.wb-victim/` folders, runs again: the same seed
/// gives the same poison). The unfinished cells of batched units are
/// packed, whole units in order, into batches of at most `batch` cells of one victim (a
/// unit larger than that is split); other cells are jobs of their own.
pub fn pending(
    bench: &Bench,
    res: &Results,
    cells: &[Cell],
    units: &[Vec<usize>],
    batch: usize,
) -> (Vec<Job>, Vec<Job>) {
    let mut poisons: Vec<Job> = Vec::new();
    let mut todo = Vec::new();
    let mut open: Vec<String> = Vec::new();
    for unit in units {
        let left: Vec<&Cell> = unit
            .iter()
            .map(|&i| &cells[i])
            .filter(|c| !res.cell(&c.id).exists())
            .collect();
        for c in &left {
            if let Some(k) = bench.poison_key(c) {
                let j = Job::Poison(k.clone());
                let path = res.poison(&k);
                let missing =
                    !path.exists() || (bench.from_checkpoint(c) && !wb_checkpoint(&path).exists());
                if missing && !poisons.contains(&j) {
                    poisons.push(j);
                }
            }
        }
        let Some(first) = left.first() else { continue };
        if !bench.batched(first) {
            todo.extend(left.iter().map(|c| Job::Cell(c.id.clone())));
            continue;
        }
        // A batch holds one victim's cells (its members share one network).
        let other_victim = open
            .first()
            .and_then(|id| cells.iter().find(|c| &c.id == id))
            .is_some_and(|c| c.victim != first.victim);
        if !open.is_empty() && (other_victim || open.len() + left.len() > batch) {
            todo.push(Job::Batch(std::mem::take(&mut open)));
        }
        for c in left {
            if open.len() == batch.max(1) {
                todo.push(Job::Batch(std::mem::take(&mut open)));
            }
            open.push(c.id.clone());
        }
    }
    if !open.is_empty() {
        todo.push(Job::Batch(open));
    }
    (poisons, todo)
}

/// Orders `jobs` longest first by [`job_cost`] (a stable sort: equal costs keep the plan's
/// order). With `--jobs N` the long batches (PBRL's ensembles) then start first and the
/// short ones fill the workers at the end, instead of one worker finishing a long batch
/// alone while the others idle (longest-processing-time-first scheduling). One exception
/// goes before them all: the poison-wb × no-defense jobs, which fine-tune the attacked
/// victims from their checkpoints. They are short (online steps only) and each waits for
/// its poison, so a worker takes them as soon as the checkpoints exist; once they are done
/// no cell needs the checkpoints any more, and a results folder copied without them (the
/// largest files in it) resumes without making any poison-wb again. The order changes
/// when a job runs, never what it computes.
pub fn longest_first(bench: &Bench, cells: &[Cell], jobs: &mut [Job]) {
    jobs.sort_by_key(|j| {
        (
            !from_checkpoint(bench, cells, j),
            std::cmp::Reverse(job_cost(bench, cells, j)),
        )
    });
}

/// Whether a cell job starts from a poison-wb victim's checkpoint (a batch holds one
/// victim's cells of one kind, so its first cell says).
fn from_checkpoint(bench: &Bench, cells: &[Cell], job: &Job) -> bool {
    let first = match job {
        Job::Cell(id) => Some(id),
        Job::Batch(ids) => ids.first(),
        Job::Poison(_) | Job::Poisons(_) => None,
    };
    first
        .and_then(|id| cells.iter().find(|c| &c.id == id))
        .is_some_and(|c| bench.from_checkpoint(c))
}

/// The networks an offline learner trains, as a cost weight: PBRL's M ensemble members,
/// BRAC's critic, actor and behaviour policy (3), else 1.
pub fn networks(offline: &o2o_rl::train::OfflineConfig) -> u64 {
    use o2o_rl::train::OfflineAlgo;
    match offline.algo {
        OfflineAlgo::Pbrl => offline.pbrl.members as u64,
        OfflineAlgo::Brac => 3,
        _ => 1,
    }
}

/// A cell or batch job's work estimate: over its cells, the networks each victim trains
/// (PBRL's M ensemble members; BRAC's critic, actor and behaviour policy: 3; else 1)
/// times its gradient steps (the online ones only for a cell that starts from the
/// attacked victim's checkpoint). Poison jobs cost 0 here (they are queued first).
pub fn job_cost(bench: &Bench, cells: &[Cell], job: &Job) -> u64 {
    let ids: Vec<&String> = match job {
        Job::Cell(id) => vec![id],
        Job::Batch(ids) => ids.iter().collect(),
        Job::Poison(_) | Job::Poisons(_) => return 0,
    };
    ids.into_iter()
        .filter_map(|id| cells.iter().find(|c| &c.id == id))
        .map(|c| {
            let v = &bench.victims[c.victim];
            let nets = networks(&v.offline);
            let p = &v.protocol;
            let online = p.online_epochs as u64
                * p.online_steps_per_epoch as u64
                * v.online.gradient_steps_per_env_step as u64;
            let offline = if bench.from_checkpoint(c) {
                0
            } else {
                p.offline_epochs as u64 * p.offline_steps_per_epoch as u64
            };
            nets * (offline + online)
        })
        .sum()
}

/// The default cells per batch: the batched cells spread over `jobs` workers, at most
/// [`MAX_BATCH`], and no more members than memory holds at [`MEMBER_BYTES`] each in half
/// of the available memory. Continuous victims on the CPU run one per batch: their
/// Hopper-size step is compute-bound, and `bench-speed` measured K = 4 at 15.9 effective
/// CQL(H) steps/s against 18.0 at K = 1 (2 threads, session 18); on a GPU they batch as
/// the discrete ones do.
pub fn default_batch(bench: &Bench, cells: &[Cell], jobs: usize) -> usize {
    if continuous_on_cpu(bench) {
        return 1;
    }
    let batched = cells.iter().filter(|c| bench.batched(c)).count();
    let spread = batched.div_ceil(jobs.max(1)).clamp(1, MAX_BATCH);
    let by_memory = available_memory()
        .map(|b| (b / 2 / MEMBER_BYTES).max(1) as usize)
        .unwrap_or(MAX_BATCH);
    spread.min(by_memory)
}

/// Whether the bench's environment has Box actions and libtorch runs on the CPU: then a
/// batch (of victims, and of O2OP surrogates) holds one member by default
/// ([`default_batch`]).
pub(super) fn continuous_on_cpu(bench: &Bench) -> bool {
    let continuous = o2o_rl::env::EnvSpec::parse(&bench.config.env)
        .and_then(|s| s.build())
        .is_ok_and(|e| !matches!(e.action_space(), o2o_datasets::Space::Discrete { .. }));
    continuous && o2o_rl::device::default_device() == tch::Device::Cpu
}

/// The most cells in one batch by default: past 16 members a FrozenLake-size batched step
/// stops gaining per member on one thread (`bench-speed`), and a batch runs its members'
/// evaluations one after another.
pub const MAX_BATCH: usize = 16;
/// Memory one batched member may need: its dataset and buffer, a 256-256 critic with
/// target and Adam state, and evaluation (FrozenLake: a few MB; a MuJoCo dataset of 10⁶
/// rows ≈ 200 MB).
pub const MEMBER_BYTES: u64 = 256 << 20;

/// `MemAvailable` of /proc/meminfo, in bytes (`None` where there is none).
pub(super) fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}
