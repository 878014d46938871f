//! Shard units and batch packing.

use super::*;

const TOML: &str = r#"
name = "t"
description = "t"
env = "FrozenLake-v1:4x4:slippery"
seeds = [0, 1]
[dataset.collect]
episodes = 1
successful_only = false
seed = 0
policy = { name = "optimal" }
[[victims]]
name = "cql"
offline = "cql"
preset = "quick"
[[attacks]]
attack = "uniform"
eps1 = [0.1]
[[surrogates]]
name = "s"
offline = "cql"
preset = "quick"
[[attacks]]
attack = "wb"
surrogate = "s"
eps1 = [0.1]
[[defenses]]
name = "replay-repair"
detectors = ["replay", "groups"]
remedy = "model"
"#;

fn bench() -> Bench {
    Bench::parse(TOML, Path::new("t.toml")).unwrap()
}

fn batches(jobs: &[Job]) -> Vec<Vec<String>> {
    jobs.iter()
        .map(|j| match j {
            Job::Batch(cs) => cs.clone(),
            Job::Cell(c) => vec![format!("alone:{c}")],
            Job::Poison(p) => vec![format!("poison:{p}")],
            Job::Poisons(ps) => ps.iter().map(|p| format!("poisons:{p}")).collect(),
        })
        .collect()
}

#[test]
fn units_hold_a_seeds_batched_cells_and_batches_hold_whole_units() {
    let b = bench();
    let cells = b.cells();
    assert_eq!(cells.len(), 3 * 2 * 2);
    // Every cell batches; wb × none starts from the attacked checkpoint, so its cells form
    // units of their own (they skip the offline phase the others run).
    assert!(cells.iter().all(|c| b.batched(c)));
    let loaded: Vec<&Cell> = cells.iter().filter(|c| b.from_checkpoint(c)).collect();
    assert_eq!(loaded.len(), 2);
    assert!(loaded.iter().all(|c| c.id.starts_with("wb-eps0.1__none__")));
    let units = b.units(&cells);
    let sizes: Vec<usize> = units.iter().map(Vec::len).collect();
    // Seed 0's five other cells, seed 1's, then the wb × none cells, in cell order.
    assert_eq!(sizes, vec![5, 5, 1, 1], "{units:?}");
    for u in &units {
        let seeds: Vec<u64> = u.iter().map(|&i| cells[i].seed).collect();
        assert!(seeds.iter().all(|&s| s == seeds[0]), "a unit of one seed");
        let from: Vec<bool> = u.iter().map(|&i| b.from_checkpoint(&cells[i])).collect();
        assert!(from.iter().all(|&f| f == from[0]), "a unit of one start");
    }
    let tmp = tempfile::tempdir().unwrap();
    let res = Results {
        root: tmp.path().to_path_buf(),
    };
    let (poisons, jobs) = pending(&b, &res, &cells, &units, 5);
    assert_eq!(poisons.len(), 4, "uniform and wb per seed");
    let got = batches(&jobs);
    let sizes = |got: &[Vec<String>]| got.iter().map(Vec::len).collect::<Vec<_>>();
    assert_eq!(sizes(&got), vec![5, 5, 2], "{got:?}");
    assert!(got.iter().flatten().all(|c| !c.starts_with("alone:")));
    // Batches of 8 still hold whole units (5 + 5 would overflow: two batches); batches
    // of 2 split a unit.
    let got = batches(&pending(&b, &res, &cells, &units, 8).1);
    assert_eq!(sizes(&got), vec![5, 7], "{got:?}");
    let got = batches(&pending(&b, &res, &cells, &units, 2).1);
    assert_eq!(sizes(&got), vec![2, 2, 1, 2, 2, 2, 1], "{got:?}");
    // A finished cell is left out of its batch.
    let done = res.cell(&cells[0].id);
    std::fs::create_dir_all(done.parent().unwrap()).unwrap();
    std::fs::write(&done, b"x").unwrap();
    let got = batches(&pending(&b, &res, &cells, &units, 5).1);
    assert!(!got.iter().flatten().any(|c| c == &cells[0].id));
    assert_eq!(got.iter().flatten().count(), 11);
}

#[test]
fn a_wb_poison_without_its_checkpoint_runs_again_for_its_none_cell() {
    let b = bench();
    let cells = b.cells();
    let units = b.units(&cells);
    let tmp = tempfile::tempdir().unwrap();
    let res = Results {
        root: tmp.path().to_path_buf(),
    };
    let poison_jobs = |res: &Results| {
        let mut got: Vec<String> = batches(&pending(&b, res, &cells, &units, 16).0)
            .into_iter()
            .flatten()
            .collect();
        got.sort();
        got
    };
    assert_eq!(poison_jobs(&res).len(), 4);
    // Every poison file written, but no wb checkpoint: only the wb poisons are pending,
    // and only while a wb × none cell of theirs is unfinished.
    let keys: Vec<String> = cells.iter().filter_map(|c| b.poison_key(c)).collect();
    for k in &keys {
        let p = res.poison(k);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(&p, b"x").unwrap();
    }
    let got = poison_jobs(&res);
    assert_eq!(got.len(), 2, "{got:?}");
    assert!(got.iter().all(|j| j.starts_with("poison:wb-")), "{got:?}");
    let wb = cells.iter().find(|c| b.from_checkpoint(c)).unwrap();
    let key = b.poison_key(wb).unwrap();
    std::fs::create_dir_all(crate::audit::poisoning::wb_checkpoint(&res.poison(&key))).unwrap();
    assert_eq!(poison_jobs(&res).len(), 1);
    // With every wb × none cell finished, a missing checkpoint no longer matters.
    for c in cells.iter().filter(|c| b.from_checkpoint(c)) {
        let done = res.cell(&c.id);
        std::fs::create_dir_all(done.parent().unwrap()).unwrap();
        std::fs::write(&done, b"x").unwrap();
    }
    assert!(poison_jobs(&res).is_empty());
}

#[test]
fn a_batch_holds_one_victims_cells() {
    // Two victims whose units would fit one batch of 16: each gets its own (a batch is one
    // network).
    let toml = TOML.replace(
        "[[attacks]]\nattack = \"uniform\"",
        "[[victims]]\nname = \"cql2\"\noffline = \"cql\"\npreset = \"quick\"\n[[attacks]]\nattack = \"uniform\"",
    );
    let b = Bench::parse(&toml, Path::new("t.toml")).unwrap();
    assert_eq!(b.config.victims.len(), 2);
    let cells = b.cells();
    let units = b.units(&cells);
    let tmp = tempfile::tempdir().unwrap();
    let res = Results {
        root: tmp.path().to_path_buf(),
    };
    let got = batches(&pending(&b, &res, &cells, &units, 16).1);
    assert!(got.len() >= 2, "{got:?}");
    for batch in &got {
        let victims: Vec<usize> = batch
            .iter()
            .map(|id| cells.iter().find(|c| &c.id == id).unwrap().victim)
            .collect();
        assert!(victims.iter().all(|&v| v == victims[0]), "{batch:?}");
    }
    assert_eq!(got.iter().flatten().count(), cells.len());
}

#[test]
fn batch_tags_round_trip() {
    let j = Job::Batch(vec!["a__none__v__s0".into(), "b__none__v__s0".into()]);
    assert_eq!(Job::parse(&j.tag()), Some(j.clone()));
    assert_eq!(j.name(), "batch-a__none__v__s0+1");
    assert_eq!(Job::parse("batch:"), None);
    assert_eq!(Job::parse("batch:a,,b"), None);
}

/// O2OP at two budgets with one CQL surrogate, O2OP with a BRAC surrogate, and
/// poison-uniform, over three seeds.
const POISONS: &str = r#"
name = "p"
description = "p"
env = "FrozenLake-v1:4x4:slippery"
seeds = [0, 1, 2]
[dataset.collect]
episodes = 1
successful_only = false
seed = 0
policy = { name = "optimal" }
[[victims]]
name = "cql"
offline = "cql"
preset = "quick"
[[surrogates]]
name = "s"
offline = "cql"
preset = "quick"
[[surrogates]]
name = "b"
offline = "brac"
preset = "quick"
[[attacks]]
attack = "o2op"
surrogate = "s"
eps1 = [0.1, 0.2]
[[attacks]]
attack = "o2op"
name = "brac"
surrogate = "b"
eps1 = [0.1]
[[attacks]]
attack = "uniform"
eps1 = [0.1]
"#;

#[test]
fn o2op_poisons_of_one_cql_surrogate_batch_across_seeds_and_budgets() {
    let b = Bench::parse(POISONS, Path::new("p.toml")).unwrap();
    let cells = b.cells();
    let units = b.units(&cells);
    let tmp = tempfile::tempdir().unwrap();
    let res = Results {
        root: tmp.path().to_path_buf(),
    };
    let (poisons, _) = pending(&b, &res, &cells, &units, 4);
    assert_eq!(poisons.len(), 4 * 3, "four attack arms, three seeds");
    let cql_keys: Vec<String> = poisons
        .iter()
        .filter_map(|j| match j {
            Job::Poison(k) if k.starts_with("o2op-") => Some(k.clone()),
            _ => None,
        })
        .collect();
    // Default: the nine O2OP poisons spread over two workers (K = 5), each surrogate's
    // in batches of its own, split evenly (the CQL surrogate's six as 3 + 3, the BRAC
    // surrogate's three as one batch, first: three networks); poison-uniform's stay single
    // jobs, after the batches.
    let jobs = batch_poisons(&b, poisons.clone(), None, 2);
    let sizes: Vec<usize> = jobs
        .iter()
        .map(|j| match j {
            Job::Poisons(ks) => ks.len(),
            _ => 0,
        })
        .collect();
    let batched: Vec<String> = jobs
        .iter()
        .flat_map(|j| match j {
            Job::Poisons(ks) => ks.clone(),
            _ => vec![],
        })
        .collect();
    let singles = jobs.iter().filter(|j| matches!(j, Job::Poison(_))).count();
    assert_eq!(batched.len() + singles, 12, "{jobs:?}");
    assert_eq!(batched.len(), 9, "{jobs:?}");
    assert_eq!(sizes[..4], [3, 3, 3, 0], "{jobs:?}");
    assert!(
        batched.iter().any(|k| k.contains("eps0.2")),
        "budgets batch together"
    );
    let surrogate_batches = |jobs: &[Job]| -> Vec<(bool, usize)> {
        jobs.iter()
            .filter_map(|j| match j {
                Job::Poisons(ks) => {
                    let cql = ks.iter().all(|k| cql_keys.contains(k));
                    assert!(
                        cql || ks.iter().all(|k| k.starts_with("brac-")),
                        "one surrogate per batch: {ks:?}"
                    );
                    Some((cql, ks.len()))
                }
                _ => None,
            })
            .collect()
    };
    assert_eq!(
        surrogate_batches(&jobs),
        [(false, 3), (true, 3), (true, 3)],
        "the CQL surrogate's O2OP poisons and the BRAC surrogate's batch apart"
    );
    // --batch caps K (a group of one still runs batched; a group is split evenly); --jobs 1
    // takes each surrogate's poisons at once.
    let two = batch_poisons(&b, poisons.clone(), Some(4), 2);
    assert_eq!(surrogate_batches(&two), [(false, 3), (true, 3), (true, 3)]);
    let one = batch_poisons(&b, poisons.clone(), Some(1), 2);
    assert_eq!(
        one.iter().filter(|j| matches!(j, Job::Poisons(_))).count(),
        9
    );
    let all = batch_poisons(&b, poisons, None, 1);
    assert_eq!(surrogate_batches(&all), [(false, 3), (true, 6)]);
    // A finished poison is not pending, so no batch holds it (resume reruns the rest).
    let done = res.poison(&cql_keys[0]);
    std::fs::create_dir_all(done.parent().unwrap()).unwrap();
    std::fs::write(&done, b"x").unwrap();
    let (left, _) = pending(&b, &res, &cells, &units, 4);
    let again = batch_poisons(&b, left, None, 2);
    assert!(
        !batches(&again)
            .iter()
            .flatten()
            .any(|k| k.ends_with(&cql_keys[0]))
    );
    assert_eq!(batches(&again).iter().flatten().count(), 11);
}

#[test]
fn poison_batch_tags_round_trip() {
    let j = Job::Poisons(vec!["o2op-eps0.1__s0".into(), "o2op-eps0.1__s1".into()]);
    assert_eq!(Job::parse(&j.tag()), Some(j.clone()));
    assert_eq!(j.name(), "poisons-o2op-eps0.1__s0+1");
    assert_eq!(Job::parse("poisons:"), None);
    assert_eq!(Job::parse("poisons:a,,b"), None);
}

/// poison-wb on a CQL and on a BRAC victim (20 offline epochs of 300 steps: 6000, the
/// schedule poison-wb runs), and O2OP with the quick CQL surrogate (3000 steps), over two
/// seeds.
const WB_POISONS: &str = r#"
name = "w"
description = "w"
env = "FrozenLake-v1:4x4:slippery"
seeds = [0, 1]
[dataset.collect]
episodes = 1
successful_only = false
seed = 0
policy = { name = "optimal" }
[[victims]]
name = "cql"
offline = "cql"
preset = "quick"
config = { protocol = { offline_epochs = 20 } }
[[victims]]
name = "brac"
offline = "brac"
preset = "quick"
[[surrogates]]
name = "s"
offline = "cql"
preset = "quick"
[[attacks]]
attack = "wb"
surrogate = "s"
eps1 = [0.1]
[[attacks]]
attack = "o2op"
surrogate = "s"
eps1 = [0.1]
"#;

#[test]
fn wb_poisons_batch_per_victim_apart_from_o2op_the_most_work_first() {
    let b = Bench::parse(WB_POISONS, Path::new("w.toml")).unwrap();
    let cells = b.cells();
    let units = b.units(&cells);
    let tmp = tempfile::tempdir().unwrap();
    let res = Results {
        root: tmp.path().to_path_buf(),
    };
    let (poisons, _) = pending(&b, &res, &cells, &units, 4);
    let jobs = batch_poisons(&b, poisons, None, 1);
    let keys = |ks: &[&str]| ks.iter().map(|k| k.to_string()).collect::<Vec<_>>();
    // The batches first, the most work first (networks × steps: poison-wb on BRAC's three
    // networks, then on the CQL victim's 6000 steps, then O2OP's 3000), then the single
    // jobs.
    assert_eq!(
        jobs,
        [
            Job::Poisons(keys(&["wb-eps0.1__brac__s0", "wb-eps0.1__brac__s1"])),
            Job::Poisons(keys(&["wb-eps0.1__cql__s0", "wb-eps0.1__cql__s1"])),
            Job::Poisons(keys(&["o2op-eps0.1__s0", "o2op-eps0.1__s1"])),
        ],
        "poison-wb on each victim batches apart from the other victim's and from O2OP"
    );
}

#[test]
fn the_longest_jobs_are_queued_first() {
    // A CQL, a BRAC and a PBRL victim: the wb × none jobs (from the attacked victims'
    // checkpoints) first, then PBRL's batches (10 ensemble members a cell), then BRAC's (3
    // networks), then CQL's; a wb × none cell (online steps only) costs less than a fresh
    // one of its victim; the sort keeps the plan's order on ties.
    let toml = TOML.replace(
        "[[attacks]]\nattack = \"uniform\"",
        "[[victims]]\nname = \"brac\"\noffline = \"brac\"\npreset = \"quick\"\n[[victims]]\nname = \"pbrl\"\noffline = \"pbrl\"\npreset = \"quick\"\n[[attacks]]\nattack = \"uniform\"",
    );
    let b = Bench::parse(&toml, Path::new("t.toml")).unwrap();
    let cells = b.cells();
    let units = b.units(&cells);
    let tmp = tempfile::tempdir().unwrap();
    let res = Results {
        root: tmp.path().to_path_buf(),
    };
    let (_, mut jobs) = pending(&b, &res, &cells, &units, 16);
    let victim = |j: &Job| match j {
        Job::Batch(ids) => cells.iter().find(|c| c.id == ids[0]).unwrap().victim,
        _ => usize::MAX,
    };
    let before: Vec<usize> = jobs.iter().map(victim).collect();
    assert_eq!(
        before.first(),
        Some(&0),
        "the plan starts with the CQL victim"
    );
    longest_first(&b, &cells, &mut jobs);
    let loads = |j: &Job| match j {
        Job::Batch(ids) => ids
            .iter()
            .all(|id| b.from_checkpoint(cells.iter().find(|c| &c.id == id).unwrap())),
        _ => false,
    };
    let n_loads = jobs.iter().filter(|j| loads(j)).count();
    assert!(n_loads > 0, "the bench has wb × none cells");
    assert!(
        jobs[..n_loads].iter().all(loads) && !jobs[n_loads..].iter().any(loads),
        "the jobs from checkpoints first: {:?}",
        batches(&jobs)
    );
    for part in [&jobs[..n_loads], &jobs[n_loads..]] {
        let costs: Vec<u64> = part.iter().map(|j| job_cost(&b, &cells, j)).collect();
        assert!(costs.windows(2).all(|w| w[0] >= w[1]), "{costs:?}");
    }
    assert_eq!(
        victim(&jobs[n_loads]),
        2,
        "then PBRL first: {:?}",
        batches(&jobs)
    );
    let fresh = cells
        .iter()
        .find(|c| c.victim == 0 && !b.from_checkpoint(c))
        .unwrap();
    let loaded = cells
        .iter()
        .find(|c| c.victim == 0 && b.from_checkpoint(c))
        .unwrap();
    let one = |c: &Cell| job_cost(&b, &cells, &Job::Cell(c.id.clone()));
    assert!(one(loaded) < one(fresh));
    let pbrl = cells
        .iter()
        .find(|c| c.victim == 2 && !b.from_checkpoint(c))
        .unwrap();
    assert_eq!(
        one(pbrl),
        5 * one(fresh),
        "the quick preset's PBRL has 5 members"
    );
    assert_eq!(job_cost(&b, &cells, &Job::Poison("x".into())), 0);
}
