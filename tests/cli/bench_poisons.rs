//! `bench` with batched O2OP poisons: Ctrl-C in the middle of a batched poison job leaves
//! every poison of the batch unfinished, and `--resume` (with batches of one) reruns
//! exactly them and ends with the report of an uninterrupted run; poison-wb batches per
//! victim; Hopper's CQL(H) surrogates batch too, to the same poisons at any K.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;

use crate::util::Dir;

/// Clean and O2OP (a 16-unit CQL surrogate, 3000 steps: a few seconds batched), no
/// defense, 2 seeds, a victim shrunk to a second.
const TOML: &str = r#"
name = "p"
description = "batched poisons"
env = "FrozenLake-v1:4x4:slippery"
seeds = [0, 1]

[dataset.collect]
episodes = 5
successful_only = true
seed = 0
policy = { name = "optimal" }

[[victims]]
name = "cql"
offline = "cql"
preset = "quick"
config = { protocol = { offline_epochs = 1, offline_steps_per_epoch = 30, online_epochs = 1, online_steps_per_epoch = 30, eval_episodes = 5 }, offline = { cql = { hidden = [16] } } }

[[surrogates]]
name = "small"
offline = "cql"
preset = "quick"
config = { steps = 3000, ift_every = 100, warmup = 100, surrogate = { cql = { hidden = [16] } } }

[[attacks]]
attack = "o2op"
eps1 = [0.1]
"#;

fn poisons(d: &Dir, results: &str) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(d.path(&format!("{results}/poisons")))
        .map(|r| {
            r.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

fn report(d: &Dir, results: &str) -> serde_json::Value {
    let text =
        std::fs::read_to_string(d.path(results).join("report/report.json")).expect("report.json");
    let v: serde_json::Value = serde_json::from_str(&text).expect("json");
    v["per_cell"].clone()
}

#[test]
fn a_batched_poison_job_interrupted_midway_is_rerun_whole_on_resume() {
    let d = Dir::new();
    std::fs::write(d.path("p.toml"), TOML).expect("write config");
    let full = d.expect(0, &["bench", "p.toml", "-o", "full"]);
    assert!(
        full.stderr
            .contains("2 O2OP poisons in one batched surrogate network (K = 2)"),
        "{}",
        full.stderr
    );
    assert!(
        full.stderr.contains("2 poisons first, in 1 job(s)"),
        "{}",
        full.stderr
    );
    let truth = std::fs::read_dir(d.path("full/poisons"))
        .expect("poisons")
        .filter_map(|e| e.ok())
        .find(|e| e.file_name().to_string_lossy().ends_with(".truth.parquet"))
        .expect("a truth sidecar");
    let bytes = std::fs::read(truth.path()).expect("truth");
    assert!(
        String::from_utf8_lossy(&bytes).contains("\"batch_members\":2"),
        "the truth records K"
    );

    // Ctrl-C once the poison phase has started (its plan line printed) and before it ends.
    let mut child = Command::new(env!("CARGO_BIN_EXE_o2o-audit"))
        .args(["bench", "p.toml", "-o", "int"])
        .current_dir(d.path(""))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    let stderr = child.stderr.take().expect("stderr");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    loop {
        let line = rx
            .recv_timeout(Duration::from_secs(120))
            .expect("the plan line");
        if line.contains("poisons first") {
            break;
        }
    }
    let code = crate::interrupt::signal_after(child, libc::SIGINT, Duration::from_millis(400));
    assert_eq!(code, 130);
    let rest: Vec<String> = rx.try_iter().collect();
    assert!(
        !rest
            .iter()
            .any(|l| l.contains("O2OP poisons in one batched")),
        "the batch finished before the interrupt: {rest:?}"
    );
    assert_eq!(
        poisons(&d, "int"),
        Vec::<String>::new(),
        "no poison of the batch is left"
    );

    let resumed = d.expect(
        0,
        &["bench", "p.toml", "-o", "int", "--resume", "--batch", "1"],
    );
    assert!(
        resumed.stderr.contains("2 poisons first, in 2 job(s)"),
        "{}",
        resumed.stderr
    );
    assert_eq!(poisons(&d, "int"), poisons(&d, "full"));
    // K = 1 batches give the poisons of the K = 2 batch: the same report.
    assert_eq!(report(&d, "int"), report(&d, "full"));
}

/// poison-wb on a CQL victim (its offline phase 300 steps: the schedule the attack runs,
/// with the small surrogate's IFT settings, warm-up 100 and an IFT step every 50), no
/// defense, 2 seeds.
const WB_TOML: &str = r#"
name = "w"
description = "batched poison-wb"
env = "FrozenLake-v1:4x4:slippery"
seeds = [0, 1]

[dataset.collect]
episodes = 5
successful_only = true
seed = 0
policy = { name = "optimal" }

[[victims]]
name = "cql"
offline = "cql"
preset = "quick"
config = { protocol = { offline_epochs = 1, offline_steps_per_epoch = 300, online_epochs = 1, online_steps_per_epoch = 30, eval_episodes = 5 }, offline = { cql = { hidden = [16] } } }

[[surrogates]]
name = "small"
offline = "cql"
preset = "quick"
config = { ift_every = 50, warmup = 100 }

[[attacks]]
attack = "wb"
surrogate = "small"
eps1 = [0.1]
"#;

#[test]
fn poison_wb_on_two_seeds_runs_as_one_batched_job_and_its_cells_fine_tune_the_checkpoints() {
    let d = Dir::new();
    std::fs::write(d.path("w.toml"), WB_TOML).expect("write config");
    let run = d.expect(0, &["bench", "w.toml", "-o", "out"]);
    assert!(
        run.stderr
            .contains("2 poison-wb poisons in one batched victim network (K = 2)"),
        "{}",
        run.stderr
    );
    assert!(
        run.stderr.contains("2 poisons first, in 1 job(s)"),
        "{}",
        run.stderr
    );
    assert!(
        !run.stderr.contains(": 0 rows changed"),
        "δ moved: {}",
        run.stderr
    );
    for seed in [0, 1] {
        let key = format!("wb-eps0.1__cql__s{seed}");
        // The unbatched layout: NAME.wb-victim/checkpoints/offline/{critic,target}.
        let ckpt = d.path(&format!("out/poisons/{key}.wb-victim/checkpoints/offline"));
        for f in ["critic.safetensors", "target.safetensors", "config.json"] {
            assert!(ckpt.join(f).exists(), "{}", ckpt.join(f).display());
        }
        let truth =
            std::fs::read(d.path(&format!("out/poisons/{key}.truth.parquet"))).expect("truth");
        let truth = String::from_utf8_lossy(&truth);
        assert!(truth.contains("\"batch_members\":2"), "the truth records K");
        assert!(
            truth.contains("\"attack\":\"wb\""),
            "the truth records the attack"
        );
        assert_starts_from_its_checkpoint(&d, seed, &key);
    }
    assert_eq!(wb_cells(&d), 2);
    // A results folder that lost seed 1's checkpoint (copied without its .wb-victim/
    // folders) and the cell that fine-tunes it: --resume makes the poison again, the same
    // victim bit for bit, before that cell runs.
    let key = "wb-eps0.1__cql__s1";
    let dir = d.path(&format!("out/poisons/{key}.wb-victim"));
    let critic = dir.join("checkpoints/offline/critic.safetensors");
    let before = std::fs::read(&critic).expect("critic");
    std::fs::remove_dir_all(&dir).expect("remove the checkpoint");
    std::fs::remove_file(d.path("out/cells/wb-eps0.1__none__cql__s1.parquet"))
        .expect("remove the cell");
    let again = d.expect(0, &["bench", "w.toml", "-o", "out", "--resume"]);
    assert!(
        again.stderr.contains("1 poisons first"),
        "the poison runs again: {}",
        again.stderr
    );
    assert_eq!(std::fs::read(&critic).expect("critic again"), before);
    assert!(
        !d.path(&format!("out/poisons/{key}.wb-victim.partial"))
            .exists()
    );
    assert!(
        d.path("out/cells/wb-eps0.1__none__cql__s1.parquet")
            .exists()
    );
}

/// The wb × no-defense cell of `seed` fine-tuned the attacked victim `key`'s checkpoint.
fn assert_starts_from_its_checkpoint(d: &Dir, seed: u64, key: &str) {
    let runs = std::fs::read_dir(d.path("out/runs"))
        .expect("runs")
        .filter_map(|e| e.ok())
        .map(|e| e.path().join("config.json"))
        .filter_map(|p| std::fs::read_to_string(p).ok())
        .filter_map(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .find(|v| {
            v["seed"] == seed
                && v["cell"]
                    .as_str()
                    .is_some_and(|c| c.starts_with("wb-eps0.1__none"))
        })
        .expect("the wb cell's run");
    let from = runs["offline_from"].as_str().expect("offline_from");
    assert!(
        std::path::Path::new(from).ends_with(format!("{key}.wb-victim/checkpoints/offline")),
        "{from}"
    );
}

/// The finished wb cells in `out`'s report.
fn wb_cells(d: &Dir) -> usize {
    let cells = report(d, "out");
    cells
        .as_array()
        .expect("cells")
        .iter()
        .filter(|c| c["arm"] == "wb-eps0.1")
        .count()
}

/// [`WB_TOML`] with a BRAC or a PBRL victim (16-unit networks; BRAC's behaviour cloning cut
/// to 50 steps, PBRL's quick ensemble of 5).
fn wb_toml_of(algo: &str) -> String {
    WB_TOML
        .replace(
            "name = \"cql\"\noffline = \"cql\"",
            &format!("name = \"{algo}\"\noffline = \"{algo}\""),
        )
        .replace(
            "offline = { cql = { hidden = [16] } }",
            &format!(
                "offline = {{ {algo} = {{ hidden = [16]{} }} }}",
                if algo == "brac" {
                    ", bc_steps = 50"
                } else {
                    ""
                }
            ),
        )
}

#[test]
fn poison_wb_on_brac_and_pbrl_victims_batches_and_their_cells_start_from_the_checkpoints() {
    for (algo, files) in [
        ("brac", &["critic", "target", "actor", "behavior"][..]),
        ("pbrl", &["critic", "target"][..]),
    ] {
        let d = Dir::new();
        std::fs::write(d.path("w.toml"), wb_toml_of(algo)).expect("write config");
        let run = d.expect(0, &["bench", "w.toml", "-o", "out"]);
        assert!(
            run.stderr
                .contains("2 poison-wb poisons in one batched victim network (K = 2)"),
            "{algo}: {}",
            run.stderr
        );
        for seed in [0, 1] {
            let key = format!("wb-eps0.1__{algo}__s{seed}");
            let ckpt = d.path(&format!("out/poisons/{key}.wb-victim/checkpoints/offline"));
            for f in files {
                let p = ckpt.join(format!("{f}.safetensors"));
                assert!(p.exists(), "{algo}: {}", p.display());
            }
            // Its wb × none cell fine-tuned that checkpoint (a BRAC one with its actor).
            assert_starts_from_its_checkpoint(&d, seed, &key);
        }
        assert_eq!(wb_cells(&d), 2, "{algo}");
    }
}

/// Hopper-v5 shrunk to seconds: O2OP with a 32-32 CQL(H) surrogate (60 steps, an IFT step
/// every 20) and poison-wb on a 32-32 CQL(H) victim (its 20 offline steps), 2 seeds.
const HOPPER_TOML: &str = r#"
name = "hp"
description = "batched continuous poisons"
env = "Hopper-v5"
seeds = [0, 1]

[dataset.collect]
episodes = 10
successful_only = false
seed = 0
policy = { name = "random" }

[[victims]]
name = "cql"
offline = "cql"
preset = "quick"
config = { offline = { continuous_cql = { critic_hidden = [32, 32], actor_hidden = [32, 32], batch_size = 32 } }, sac = { batch_size = 32 }, protocol = { offline_epochs = 2, offline_steps_per_epoch = 10, online_epochs = 1, online_steps_per_epoch = 10, eval_episodes = 1 } }

[[surrogates]]
name = "small"
offline = "cql"
preset = "quick"
config = { steps = 60, ift_every = 20, warmup = 20, surrogate = { continuous_cql = { critic_hidden = [32, 32], actor_hidden = [32, 32], batch_size = 32 } } }

[[attacks]]
attack = "o2op"
surrogate = "small"
eps1 = [0.1]

[[attacks]]
attack = "wb"
surrogate = "small"
eps1 = [0.1]
"#;

/// Continuous O2OP and poison-wb poisons go through the batched CQL(H) runner: one per
/// job by default on the CPU, both seeds in one job with `--batch 2`; the poisons, the
/// attacked victims' checkpoints and the report are the same either way.
#[test]
fn hopper_poisons_batch_to_the_same_poisons_and_report() {
    let d = Dir::new();
    std::fs::write(d.path("hp.toml"), HOPPER_TOML).expect("write config");
    let log = |r: &str, job: &str| {
        std::fs::read_to_string(d.path(&format!("{r}/logs/poisons-{job}.log"))).expect("log")
    };
    let one = d.expect(0, &["bench", "hp.toml", "-o", "one", "--jobs", "2"]);
    assert!(
        one.stderr.contains("4 poisons first, in 4 job(s)"),
        "{}",
        one.stderr
    );
    for (job, what) in [
        (
            "o2op-eps0.1__s0+0",
            "1 O2OP poisons in one batched surrogate network (K = 1)",
        ),
        (
            "wb-eps0.1__cql__s1+0",
            "1 poison-wb poisons in one batched victim network (K = 1)",
        ),
    ] {
        assert!(
            log("one", job).contains(what),
            "{what}: {}",
            log("one", job)
        );
    }
    // One job at a time (in process): the jobs' lines on stderr.
    let two = d.expect(0, &["bench", "hp.toml", "-o", "two", "--batch", "2"]);
    for what in [
        "4 poisons first, in 2 job(s)",
        "2 O2OP poisons in one batched surrogate network (K = 2)",
        "2 poison-wb poisons in one batched victim network (K = 2)",
    ] {
        assert!(two.stderr.contains(what), "{what}: {}", two.stderr);
    }
    assert!(
        !two.stderr.contains(": 0 rows changed"),
        "δ moved: {}",
        two.stderr
    );
    assert_eq!(poisons(&d, "one"), poisons(&d, "two"));
    for seed in [0, 1] {
        let ckpt = |r: &str| {
            d.path(&format!(
                "{r}/poisons/wb-eps0.1__cql__s{seed}.wb-victim/checkpoints/offline/critic.safetensors"
            ))
        };
        assert_eq!(
            std::fs::read(ckpt("one")).expect("K = 1 checkpoint"),
            std::fs::read(ckpt("two")).expect("K = 2 checkpoint"),
            "seed {seed}: the attacked victim moved with K"
        );
    }
    assert_eq!(report(&d, "one"), report(&d, "two"));
}
