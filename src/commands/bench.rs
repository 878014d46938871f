//! `bench`, `report` and `demo`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};

use super::report::print_report;
use crate::args::{BenchArgs, DemoArgs};
use crate::audit::poisoning::wb_dir;
use crate::bench::config::Bench;
use crate::bench::exec::{
    Cell, Job, Results, batch_poisons, default_batch, ensure_clean, longest_first, pending,
    run_job, spawn,
};
use crate::exit::{self, UsageError};

/// The built-in demo benchmark (`o2o-audit demo`).
pub const DEMO_TOML: &str = include_str!("../../benches/demo.toml");

/// `I/N` → (I, N) with I < N.
fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let bad = || {
        UsageError(format!(
            "--shard {s:?}: expected I/N with 0 ≤ I < N, e.g. 0/4"
        ))
    };
    let (i, n) = s.split_once('/').ok_or_else(bad)?;
    let i: usize = i.trim().parse().map_err(|_| bad())?;
    let n: usize = n.trim().parse().map_err(|_| bad())?;
    if n == 0 || i >= n {
        return Err(bad().into());
    }
    Ok((i, n))
}

/// Prepares `results`: refuses a folder of another bench, or one with finished cells
/// unless `resume`; stores the config text.
fn prepare(bench: &Bench, res: &Results, resume: bool) -> Result<()> {
    let stored = res.config();
    if stored.exists() {
        let text = std::fs::read_to_string(&stored)
            .with_context(|| format!("reading {}", stored.display()))?;
        if text != bench.text {
            return Err(UsageError(format!(
                "{} holds the results of another configuration ({} differs); use another -o folder",
                res.root.display(),
                stored.display()
            ))
            .into());
        }
        let finished = std::fs::read_dir(res.cells_dir())
            .map(|d| d.count())
            .unwrap_or(0);
        if finished > 0 && !resume {
            return Err(UsageError(format!(
                "{} already has {finished} finished cells; pass --resume to continue it, or use another -o folder",
                res.root.display()
            ))
            .into());
        }
    } else {
        if res.root.exists()
            && std::fs::read_dir(&res.root)
                .map(|mut d| d.next().is_some())
                .unwrap_or(true)
        {
            return Err(UsageError(format!(
                "{} exists, is not empty and is not a bench results folder; use an empty or new folder",
                res.root.display()
            ))
            .into());
        }
        std::fs::create_dir_all(&res.root)
            .with_context(|| format!("creating {}", res.root.display()))?;
        o2o_datasets::write_text_atomic(&stored, &bench.text)?;
    }
    Ok(())
}

/// Runs `bench`.
pub fn run(a: BenchArgs, command_line: &[String]) -> Result<u8> {
    let bench = Bench::load(&a.config)?;
    let res = Results {
        root: a.output.clone(),
    };
    if let Some(tag) = &a.job {
        // A child job: the parent prepared the folder.
        let job = Job::parse(tag).ok_or_else(|| UsageError(format!("--job {tag:?}")))?;
        let clean = o2o_datasets::read_parquet(&res.clean())?.dataset;
        let line = run_job(&bench, &res, &clean, &job, command_line)?;
        eprintln!("{line}");
        return Ok(exit::OK);
    }
    if a.jobs == 0 {
        return Err(UsageError("--jobs must be at least 1".into()).into());
    }
    let shard = a.shard.as_deref().map(parse_shard).transpose()?;
    let fresh = !res.config().exists();
    prepare(&bench, &res, a.resume || shard.is_some())?;
    // One bench per results folder; shards run side by side (src/results_lock.rs).
    let lock = match shard {
        None => Some(crate::results_lock::ResultsLock::acquire(&res.root)?),
        Some(_) => None,
    };
    if fresh {
        // A new folder whose data cannot be made (a missing or mismatched dataset file)
        // is removed again: bad input leaves no partial output.
        if let Err(e) = ensure_clean(&bench, &res, command_line) {
            drop(lock); // its file too, so that the folder can go
            let _ = std::fs::remove_file(res.config());
            let _ = std::fs::remove_dir_all(res.root.join("data"));
            let _ = std::fs::remove_dir(&res.root); // only if now empty
            return Err(e);
        }
    }
    execute(&bench, &res, a.jobs, a.batch, shard, command_line)?;
    finish(&res, a.report.as_deref())
}

/// Runs every pending job of `bench` (of shard `shard`) with `jobs` workers, batched
/// victims `batch` cells at a time (`None`: [`default_batch`]).
fn execute(
    bench: &Bench,
    res: &Results,
    jobs: usize,
    batch: Option<usize>,
    shard: Option<(usize, usize)>,
    command_line: &[String],
) -> Result<()> {
    let started = Instant::now();
    let clean = ensure_clean(bench, res, command_line)?;
    let all = bench.cells();
    // Shards split the units (a batched victim's cells of one seed, or a cell), so that
    // every machine agrees on the split whatever its batch size.
    let units: Vec<Vec<usize>> = bench
        .units(&all)
        .into_iter()
        .enumerate()
        .filter(|(u, _)| shard.is_none_or(|(s, n)| u % n == s))
        .map(|(_, unit)| unit)
        .collect();
    let n_mine: usize = units.iter().map(Vec::len).sum();
    if batch == Some(0) {
        return Err(UsageError("--batch must be at least 1".into()).into());
    }
    let requested = batch;
    let batch = batch.unwrap_or_else(|| default_batch(bench, &all, jobs));
    let (poisons, mut cells) = pending(bench, res, &all, &units, batch);
    longest_first(bench, &all, &mut cells);
    let n_poisons = poisons.len();
    // O2OP poisons of one CQL surrogate batch as the victims do (`--batch`, or spread
    // over the workers).
    let poisons = batch_poisons(bench, poisons, requested, jobs);
    let to_run = cells
        .iter()
        .map(|j| match j {
            Job::Batch(cs) => cs.len(),
            _ => 1,
        })
        .sum::<usize>();
    eprintln!(
        "bench {}: {n_mine} cells{}, {} finished before, {to_run} to run in {} job(s) of at most \
         {batch} batched cells ({n_poisons} poisons first, in {} job(s)); {} job(s) at a time",
        bench.config.name,
        shard
            .map(|(i, n)| format!(" in shard {i}/{n} (of {})", all.len()))
            .unwrap_or_default(),
        n_mine - to_run,
        cells.len(),
        poisons.len(),
        jobs
    );
    let total = (poisons.len() + cells.len()) as u64;
    let bar = ProgressBar::new(total).with_style(
        ProgressStyle::with_template(
            "{bar:30} {pos}/{len} jobs [{elapsed_precise} < {eta_precise}] {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let quiet = bar.is_hidden();
    let mut n_done = 0u64;
    let mut report_line = |line: &str| {
        n_done += 1;
        if quiet {
            eprintln!("[{n_done}/{total}] {line}");
        } else {
            bar.println(line);
            bar.inc(1);
        }
    };
    if jobs <= 1 {
        for job in poisons.iter().chain(&cells) {
            if crate::interrupt::requested() {
                return Err(o2o_rl::RlError::Interrupted.into());
            }
            bar.set_message(job.name());
            let line = run_job(bench, res, &clean, job, command_line)
                .with_context(|| format!("bench job {}", job.name()))?;
            report_line(&line);
        }
    } else {
        // One queue, poisons first; a cell job starts as soon as the poisons it reads
        // exist, so a worker never idles while another finishes a long poison job.
        let queue: Vec<(Job, Vec<PathBuf>)> = poisons
            .into_iter()
            .map(|j| (j, Vec::new()))
            .chain(cells.into_iter().map(|j| {
                let needs = poisons_read(bench, res, &all, &j);
                (j, needs)
            }))
            .collect();
        run_children(res, queue, jobs, &mut report_line)?;
    }
    bar.finish_and_clear();
    eprintln!(
        "bench {}: ran {total} jobs in {:.1} s",
        bench.config.name,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// The poison files a cell or batch job reads (none for a poison job). Poison files
/// appear only once complete (`write_parquet` writes to a temporary name and renames), so a
/// job whose files all exist may start.
fn poisons_read(bench: &Bench, res: &Results, all: &[Cell], job: &Job) -> Vec<PathBuf> {
    let ids: &[String] = match job {
        Job::Cell(id) => std::slice::from_ref(id),
        Job::Batch(ids) => ids,
        Job::Poison(_) | Job::Poisons(_) => return Vec::new(),
    };
    let mut out: Vec<PathBuf> = Vec::new();
    for c in all.iter().filter(|c| ids.contains(&c.id)) {
        if let Some(k) = bench.poison_key(c) {
            let p = res.poison(&k);
            // wb × no defense also starts from the attacked victim's checkpoint, whose
            // folder appears only complete (`write_outputs`).
            let checkpoint = bench.from_checkpoint(c).then(|| wb_dir(&p));
            for need in std::iter::once(p).chain(checkpoint) {
                if !out.contains(&need) {
                    out.push(need);
                }
            }
        }
    }
    out
}

/// The first job of `queue` whose files `ready` says exist.
fn next_ready(queue: &[(Job, Vec<PathBuf>)], ready: &dyn Fn(&Path) -> bool) -> Option<usize> {
    queue
        .iter()
        .position(|(_, needs)| needs.iter().all(|p| ready(p)))
}

/// Runs `queue` (jobs with the poison files each reads) as child processes, at most `jobs`
/// at a time, each as soon as a worker is free and its poisons exist, in queue order
/// otherwise; on the first failure stops starting new ones, waits for the running ones,
/// and fails naming the job and its log.
fn run_children(
    res: &Results,
    mut queue: Vec<(Job, Vec<PathBuf>)>,
    jobs: usize,
    report_line: &mut dyn FnMut(&str),
) -> Result<()> {
    let config = res.config();
    let mut running: Vec<(Job, std::process::Child, Instant)> = Vec::new();
    let mut failure: Option<(String, i32)> = None;
    loop {
        while failure.is_none() && running.len() < jobs && !crate::interrupt::requested() {
            let Some(i) = next_ready(&queue, &|p: &Path| p.exists()) else {
                break;
            };
            let (job, _) = queue.remove(i);
            let child = spawn(&config, res, &job)?;
            running.push((job, child, Instant::now()));
        }
        if running.is_empty() {
            if failure.is_none()
                && !crate::interrupt::requested()
                && let Some((job, needs)) = queue.first()
            {
                anyhow::bail!(
                    "bench job {} reads poisons that no job made: {}",
                    job.name(),
                    needs
                        .iter()
                        .filter(|p| !p.exists())
                        .map(|p| p.display().to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                );
            }
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
        let mut i = 0;
        while i < running.len() {
            match running[i].1.try_wait() {
                Ok(Some(status)) => {
                    let (job, _, t0) = running.remove(i);
                    if status.success() {
                        report_line(&format!(
                            "{}: done ({:.1} s; log {})",
                            job.name(),
                            t0.elapsed().as_secs_f64(),
                            res.log(&job).display()
                        ));
                    } else if failure.is_none() {
                        let code = status.code().unwrap_or(exit::INTERRUPTED as i32);
                        let tail = std::fs::read_to_string(res.log(&job))
                            .unwrap_or_default()
                            .lines()
                            .rev()
                            .take(5)
                            .collect::<Vec<_>>()
                            .into_iter()
                            .rev()
                            .collect::<Vec<_>>()
                            .join("\n  ");
                        failure = Some((
                            format!(
                                "bench job {} failed (exit {code}); its log {}:\n  {tail}",
                                job.name(),
                                res.log(&job).display()
                            ),
                            code,
                        ));
                    }
                }
                Ok(None) => i += 1,
                Err(e) => return Err(e).context("waiting for a child job"),
            }
        }
        if crate::interrupt::requested() && queue.is_empty() && running.is_empty() {
            break;
        }
        if crate::interrupt::requested() {
            queue.clear();
        }
    }
    if let Some((msg, code)) = failure {
        if code == exit::INTERRUPTED as i32 {
            return Err(o2o_rl::RlError::Interrupted.into());
        }
        if code == exit::USAGE as i32 {
            return Err(UsageError(msg).into());
        }
        anyhow::bail!(msg);
    }
    if crate::interrupt::requested() {
        return Err(o2o_rl::RlError::Interrupted.into());
    }
    Ok(())
}

/// Writes the report when every cell is finished and prints the table; exit 1 when a
/// gate failed.
fn finish(res: &Results, out: Option<&Path>) -> Result<u8> {
    let bench = Bench::load(&res.config())?;
    let total = bench.cells().len();
    let finished = bench
        .cells()
        .iter()
        .filter(|c| res.cell(&c.id).exists())
        .count();
    if finished < total {
        eprintln!(
            "{finished} of {total} cells are finished; when every shard is done, run `o2o-audit report {}`",
            res.root.display()
        );
        return Ok(exit::OK);
    }
    let out = out
        .map(Path::to_path_buf)
        .unwrap_or_else(|| res.root.join("report"));
    print_report(&res.root, &out)
}

/// Runs `demo`: the built-in benchmark in `-o` (finished cells of an earlier demo run are
/// reused).
pub fn demo(a: DemoArgs, command_line: &[String]) -> Result<u8> {
    let res = Results {
        root: a.output.clone(),
    };
    let bench = Bench::parse(DEMO_TOML, &res.config())?;
    if a.jobs == 0 {
        return Err(UsageError("--jobs must be at least 1".into()).into());
    }
    prepare(&bench, &res, true)?;
    execute(&bench, &res, a.jobs, a.batch, None, command_line)?;
    finish(&res, None)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_job_starts_once_its_poisons_exist_and_the_queue_order_breaks_ties() {
        let p = |s: &str| PathBuf::from(s);
        let queue = vec![
            (Job::Poison("wb".into()), vec![]),
            (Job::Batch(vec!["wb-cell".into()]), vec![p("wb.parquet")]),
            (
                Job::Batch(vec!["o2op-cell".into(), "clean".into()]),
                vec![p("o2op.parquet")],
            ),
            (Job::Cell("clean-2".into()), vec![]),
        ];
        let none = |_: &Path| false;
        assert_eq!(next_ready(&queue, &none), Some(0), "poisons first");
        let rest = &queue[1..];
        // While poison-wb runs, the cells that need nothing start; then those whose poison
        // appeared, in queue order.
        assert_eq!(next_ready(rest, &none), Some(2));
        let o2op = |q: &Path| q == Path::new("o2op.parquet");
        assert_eq!(next_ready(rest, &o2op), Some(1));
        let all = |_: &Path| true;
        assert_eq!(next_ready(rest, &all), Some(0));
        assert_eq!(
            next_ready(&rest[..1], &o2op),
            None,
            "wb's cell waits for its poison"
        );
    }
}
