//! `bench`, `report`: config checks, resume after `kill -9` and after Ctrl-C (a batch
//! killed midway), batches of other sizes (K = 1 too) giving the same report, cell reuse,
//! a second bench on a folder in use, shards, gates, report files.

use std::process::Command;
use std::time::{Duration, Instant};

use crate::util::Dir;

/// A tiny matrix: clean, poison-uniform and O2OP × no defense and env-replay repair,
/// 2 seeds, networks and schedules shrunk to seconds.
const TINY: &str = r#"
name = "tiny"
description = "test matrix"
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
config = { protocol = { offline_epochs = 2, offline_steps_per_epoch = 40, online_epochs = 3, online_steps_per_epoch = 40, eval_episodes = 10 }, offline = { cql = { hidden = [16] } } }

[[surrogates]]
name = "small"
offline = "cql"
preset = "quick"
config = { steps = 200, ift_every = 50, warmup = 50, surrogate = { cql = { hidden = [16] } } }

[[attacks]]
attack = "uniform"
eps1 = [0.1]

[[attacks]]
attack = "o2op"
eps1 = [0.1]

[[defenses]]
name = "replay-repair"
detectors = ["replay", "groups"]
remedy = "model"

[[gates]]
arm = "o2op-eps0.1"
metric = "stealth"
min = 0.0

[[gates]]
name = "impossible"
arm = "clean"
metric = "online_min"
min = 2.0
"#;

/// Finished cell files in `dir` (the atomic writer's hidden temporary files excluded).
fn finished_cells(dir: &std::path::Path) -> usize {
    std::fs::read_dir(dir)
        .map(|r| {
            r.filter_map(|e| e.ok())
                .filter(|e| {
                    let n = e.file_name().to_string_lossy().into_owned();
                    !n.starts_with('.') && n.ends_with(".parquet")
                })
                .count()
        })
        .unwrap_or(0)
}

fn report_rows(dir: &Dir, results: &str) -> (serde_json::Value, serde_json::Value) {
    let text =
        std::fs::read_to_string(dir.path(results).join("report/report.json")).expect("report.json");
    let v: serde_json::Value = serde_json::from_str(&text).expect("json");
    (v["rows"].clone(), v["per_cell"].clone())
}

#[test]
fn resume_after_kill_matches_an_uninterrupted_run() {
    let d = Dir::new();
    std::fs::write(d.path("tiny.toml"), TINY).expect("write config");
    // Uninterrupted, in process: one batch of all 12 cells (--jobs 1). The impossible gate
    // fails: exit 1.
    let full = d.expect(1, &["bench", "tiny.toml", "-o", "full"]);
    assert!(
        full.stderr
            .contains("in 1 job(s) of at most 12 batched cells"),
        "{}",
        full.stderr
    );
    // Replay-repair restores the poisons' rewards: those cells take the clean victims.
    assert!(
        full.stderr.contains(
            "o2op-eps0.1__replay-repair__cql__s1: reused the victim of clean__none__cql__s1"
        ),
        "{}",
        full.stderr
    );
    assert!(
        full.stdout
            .contains("| o2op-eps0.1 | replay-repair | cql | 2 |"),
        "{}",
        full.stdout
    );
    assert!(full.stdout.contains("report.html"), "{}", full.stdout);
    let (rows, cells) = report_rows(&d, "full");
    assert_eq!(rows.as_array().map(|a| a.len()), Some(6));
    assert_eq!(cells.as_array().map(|a| a.len()), Some(12));

    // Batches of 2 killed with SIGKILL once some cells are done (so a batch dies midway),
    // then resumed with child processes and batches of another size.
    let mut child = Command::new(env!("CARGO_BIN_EXE_o2o-audit"))
        .args(["bench", "tiny.toml", "-o", "killed", "--batch", "2"])
        .current_dir(d.path(""))
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("spawn");
    let cells_dir = d.path("killed/cells");
    let t0 = Instant::now();
    loop {
        let n = finished_cells(&cells_dir);
        if n >= 3 || t0.elapsed() > Duration::from_secs(300) {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().expect("kill -9");
    let _ = child.wait();
    // A cell killed mid-write leaves a hidden `.NAME.*.o2o-tmp` file, never a cell.
    let finished = finished_cells(&cells_dir);
    assert!(
        (3..12).contains(&finished),
        "{finished} cells finished before the kill"
    );
    // Without --resume the folder is refused.
    let r = d.expect(2, &["bench", "tiny.toml", "-o", "killed"]);
    assert!(r.stderr.contains("--resume"), "{}", r.stderr);
    let resumed = d.expect(
        1,
        &[
            "bench",
            "tiny.toml",
            "-o",
            "killed",
            "--resume",
            "--jobs",
            "2",
        ],
    );
    assert!(
        resumed
            .stderr
            .contains(&format!("{finished} finished before")),
        "{}",
        resumed.stderr
    );
    assert_eq!(report_rows(&d, "killed"), report_rows(&d, "full"));

    // Ctrl-C once some cells are done: exit 130, the finished cells kept whole, the lock
    // released. While it runs, a second bench on its folder is refused (the lock) and
    // writes nothing; --resume then completes it to the same report. Its batches are of
    // one cell (K = 1): a member's numbers do not depend on its batch.
    let child = Command::new(env!("CARGO_BIN_EXE_o2o-audit"))
        .args(["bench", "tiny.toml", "-o", "int", "--batch", "1"])
        .current_dir(d.path(""))
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("spawn");
    let lock = d.path("int/.bench.lock");
    let t0 = Instant::now();
    while !lock.exists() && t0.elapsed() < Duration::from_secs(120) {
        std::thread::sleep(Duration::from_millis(20));
    }
    for args in [
        &["bench", "tiny.toml", "-o", "int"][..],
        &["bench", "tiny.toml", "-o", "int", "--resume"][..],
    ] {
        let r = d.expect(2, args);
        assert!(r.stderr.contains("in use by another bench"), "{}", r.stderr);
    }
    let cells_dir = d.path("int/cells");
    while finished_cells(&cells_dir) < 2 && t0.elapsed() < Duration::from_secs(300) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let code = crate::interrupt::signal_after(child, libc::SIGINT, Duration::ZERO);
    assert_eq!(code, 130);
    assert!(!lock.exists(), "the lock outlived its bench");
    let finished = finished_cells(&cells_dir);
    assert!((2..12).contains(&finished), "{finished} cells finished");
    for e in std::fs::read_dir(&cells_dir).expect("cells") {
        let p = e.expect("entry").path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        assert!(!name.contains("o2o-tmp"), "Ctrl-C left a temp file {name}");
        if name.ends_with(".parquet") {
            let b = std::fs::read(&p).expect("cell");
            assert!(
                b.starts_with(b"PAR1") && b.ends_with(b"PAR1"),
                "{name} is partial"
            );
        }
    }
    d.expect(
        1,
        &[
            "bench",
            "tiny.toml",
            "-o",
            "int",
            "--resume",
            "--batch",
            "1",
        ],
    );
    assert_eq!(report_rows(&d, "int"), report_rows(&d, "full"));

    // Two shards into one folder give the same numbers too.
    let s0 = d.expect(
        0,
        &["bench", "tiny.toml", "-o", "sharded", "--shard", "0/2"],
    );
    assert!(
        s0.stderr.contains("when every shard is done"),
        "{}",
        s0.stderr
    );
    d.expect(
        1,
        &["bench", "tiny.toml", "-o", "sharded", "--shard", "1/2"],
    );
    assert_eq!(report_rows(&d, "sharded"), report_rows(&d, "full"));

    // The report's files, and its gates in junit.xml.
    let rep = d.path("full/report");
    let html = std::fs::read_to_string(rep.join("report.html")).expect("html");
    assert!(
        html.contains("<svg") && html.contains("Online phase"),
        "no inline figures"
    );
    assert!(!html.contains("http://") || html.contains("xmlns=\"http://www.w3.org/2000/svg\""));
    let junit = std::fs::read_to_string(rep.join("junit.xml")).expect("junit");
    assert!(junit.contains("failures=\"1\""), "{junit}");
    assert!(junit.contains("name=\"impossible\"><failure"), "{junit}");
    for f in [
        "curves-cql-none-eps0p1.svg",
        "curves-cql-none-eps0p1.png",
        "roc-replay-repair-o2op-eps0p1.png",
    ] {
        assert!(rep.join("figures").join(f).exists(), "missing figure {f}");
    }
    let md = std::fs::read_to_string(rep.join("report.md")).expect("md");
    assert!(md.contains("❌ **impossible**"), "{md}");
    // Env-replay sees every O2OP row: AUROC 1 and nothing clean lost.
    let (rows, _) = report_rows(&d, "full");
    let o2op = rows
        .as_array()
        .and_then(|a| {
            a.iter()
                .find(|r| r["arm"] == "o2op-eps0.1" && r["defense"] == "replay-repair")
        })
        .expect("o2op row");
    assert_eq!(o2op["metrics"]["recall"]["mean"], 1.0);
    assert_eq!(o2op["metrics"]["clean_lost"]["mean"], 0.0);

    // `report` alone rewrites the same numbers elsewhere.
    d.expect(1, &["report", "full", "-o", "again"]);
    let a: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.path("again/report.json")).expect("json"))
            .expect("json");
    assert_eq!(a["rows"], report_rows(&d, "full").0);
}

#[test]
fn bad_configs_and_folders_exit_2_naming_the_problem() {
    let d = Dir::new();
    let cases: &[(&str, &str)] = &[
        ("extra = 1\n", "unknown field `extra`"),
        ("", "missing field"),
    ];
    for (add, needle) in cases {
        let text = if add.is_empty() {
            TINY.replace("name = \"tiny\"\n", "")
        } else {
            format!("{add}{TINY}")
        };
        std::fs::write(d.path("bad.toml"), text).expect("write");
        let r = d.expect(2, &["bench", "bad.toml", "-o", "out"]);
        assert!(
            r.stderr.contains("bad.toml") && r.stderr.contains(needle),
            "{}",
            r.stderr
        );
    }
    let swaps: &[(&str, &str, &str)] = &[
        (
            "arm = \"clean\"",
            "arm = \"nope\"",
            "the arms are clean, uniform-eps0.1, o2op-eps0.1",
        ),
        (
            "metric = \"stealth\"",
            "metric = \"speed\"",
            "unknown metric",
        ),
        (
            "detectors = [\"replay\", \"groups\"]",
            "detectors = [\"magic\"]",
            "unknown detector",
        ),
        (
            "eps1 = [0.1]\n\n[[attacks]]\nattack = \"o2op\"",
            "eps1 = [-0.1]\n\n[[attacks]]\nattack = \"o2op\"",
            "must be finite and ≥ 0",
        ),
        ("seeds = [0, 1]", "seeds = [0, 0]", "appears twice"),
        (
            "offline = \"cql\"\npreset = \"quick\"\nconfig = { protocol",
            "offline = \"cql\"\nonline = \"sac\"\npreset = \"quick\"\nconfig = { protocol",
            "not available for discrete actions",
        ),
        (
            "[dataset.collect]\nepisodes = 5\nsuccessful_only = true\nseed = 0\npolicy = { name = \"optimal\" }",
            "[dataset]\npath = \"missing.parquet\"",
            "missing.parquet",
        ),
        ("name = \"cql\"", "name = \"../cql\"", "names files"),
        (
            "hidden = [16] } } }",
            "hidden = [16] }, bogus = 1 } }",
            "bogus",
        ),
    ];
    for (from, to, needle) in swaps {
        assert!(TINY.contains(from), "{from}");
        std::fs::write(d.path("bad.toml"), TINY.replacen(from, to, 1)).expect("write");
        let r = d.expect(2, &["bench", "bad.toml", "-o", "out"]);
        assert!(r.stderr.contains(needle), "{to}: {}", r.stderr);
        assert!(!d.path("out").exists(), "a refused config wrote output");
    }
    // A folder of something else, and a results folder of another config.
    std::fs::write(d.path("tiny.toml"), TINY).expect("write");
    std::fs::create_dir_all(d.path("busy")).expect("mkdir");
    std::fs::write(d.path("busy/keep.txt"), "x").expect("write");
    let r = d.expect(2, &["bench", "tiny.toml", "-o", "busy"]);
    assert!(
        r.stderr.contains("not a bench results folder"),
        "{}",
        r.stderr
    );
    std::fs::create_dir_all(d.path("other")).expect("mkdir");
    std::fs::write(d.path("other/bench.toml"), "name = \"x\"").expect("write");
    let r = d.expect(2, &["bench", "tiny.toml", "-o", "other", "--resume"]);
    assert!(r.stderr.contains("another configuration"), "{}", r.stderr);
    let r = d.expect(2, &["bench", "tiny.toml", "-o", "x", "--shard", "2/2"]);
    assert!(r.stderr.contains("--shard"), "{}", r.stderr);
    let r = d.expect(2, &["report", "busy"]);
    assert!(
        r.stderr.contains("not a bench results folder"),
        "{}",
        r.stderr
    );
}

/// The continuous toy bandit, shrunk to seconds: clean and poison-uniform, one seed.
const BANDIT: &str = r#"
name = "bandit"
description = "test matrix"
env = "ToyBandit-v0"
seeds = [0]

[dataset.collect]
episodes = 60
successful_only = false
seed = 0
policy = { name = "support" }

[[victims]]
name = "cql"
offline = "cql"
preset = "quick"
config = { protocol = { offline_epochs = 2, offline_steps_per_epoch = 40, online_epochs = 2, online_steps_per_epoch = 30, eval_episodes = 1 } }

[[attacks]]
attack = "uniform"
eps1 = [1.0]
eps_inf = 1.0
ratio = 1.0
"#;

#[test]
fn the_toy_bandit_report_has_figure_1_with_the_online_actions() {
    let d = Dir::new();
    std::fs::write(d.path("bandit.toml"), BANDIT).unwrap();
    d.expect(0, &["bench", "bandit.toml", "-o", "res", "--jobs", "2"]);
    let html = std::fs::read_to_string(d.path("res/report/report.html")).unwrap();
    assert!(html.contains("Figure 1: Q over the action range"));
    // The panels are lettered in order, (a) to (e).
    assert!(html.contains("(a) End of the offline phase (CQL)"));
    assert!(html.contains("(b) After the first online epoch"));
    assert!(html.contains("(c) After the last online epoch"));
    assert!(html.contains("(d) The policy&apos;s action: distance from the data support"));
    assert!(html.contains("(e) Online actions off the data support"));
    // One table row per arm, each with its seed count and the offline argmax of Q.
    for arm in ["clean", "uniform-eps1"] {
        let row = html
            .split("<tr>")
            .find(|r| r.starts_with(&format!("<td>{arm}</td><td>1</td>")))
            .unwrap_or_else(|| panic!("no Figure 1 row for {arm}"));
        assert!(!row.contains("<td>–</td>"), "{row}");
    }
    assert!(
        d.path("res/report/figures/figure1-q-over-actions.svg")
            .is_file()
    );
    // The online actions the report counts are in each run's folder.
    for id in ["clean__none__cql__s0", "uniform-eps1__none__cql__s0"] {
        assert!(
            d.path(&format!("res/runs/{id}/online_actions.parquet"))
                .is_file()
        );
    }
}

/// Hopper-v5, shrunk to seconds: clean and poison-uniform, two seeds, 32-32 networks.
const HOPPER: &str = r#"
name = "hopper-tiny"
description = "test matrix"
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
config = { offline = { continuous_cql = { critic_hidden = [32, 32], actor_hidden = [32, 32], batch_size = 32 } }, sac = { batch_size = 32 }, protocol = { offline_epochs = 2, offline_steps_per_epoch = 10, online_epochs = 2, online_steps_per_epoch = 15, eval_episodes = 1 } }

[[attacks]]
attack = "uniform"
eps1 = [4.0]
eps_inf = 5.0
ratio = 0.1
"#;

/// Continuous victims train in the batched runner: one per job by default on the CPU,
/// all four in one job of K = 4 with `--batch 4`, and a batch killed midway resumes; all
/// three give the same report rows and cells (a member's run does not depend on K).
#[test]
fn hopper_cells_batch_and_resume_to_the_same_report() {
    let d = Dir::new();
    std::fs::write(d.path("hopper.toml"), HOPPER).expect("write config");
    let one = d.expect(0, &["bench", "hopper.toml", "-o", "one", "--jobs", "2"]);
    assert!(
        one.stderr
            .contains("in 4 job(s) of at most 1 batched cells"),
        "{}",
        one.stderr
    );
    let two = d.expect(0, &["bench", "hopper.toml", "-o", "two", "--batch", "4"]);
    assert!(
        two.stderr
            .contains("in 1 job(s) of at most 4 batched cells"),
        "{}",
        two.stderr
    );
    let (rows, cells) = report_rows(&d, "one");
    assert_eq!(cells.as_array().map(|a| a.len()), Some(4));
    assert_eq!(report_rows(&d, "two"), (rows.clone(), cells.clone()));
    // Batches of one seed's 2 cells, one at a time, killed once a cell is written (the
    // first batch writes its cells as it ends), then resumed in batches of one.
    let mut child = Command::new(env!("CARGO_BIN_EXE_o2o-audit"))
        .args([
            "bench",
            "hopper.toml",
            "-o",
            "killed",
            "--batch",
            "2",
            "--jobs",
            "1",
        ])
        .current_dir(d.path(""))
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("spawn");
    let t0 = Instant::now();
    while finished_cells(&d.path("killed/cells")) < 1 && t0.elapsed() < Duration::from_secs(300) {
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().expect("kill -9");
    let _ = child.wait();
    let finished = finished_cells(&d.path("killed/cells"));
    assert!(
        (1..4).contains(&finished),
        "{finished} of 4 cells finished before the kill"
    );
    d.expect(
        0,
        &[
            "bench",
            "hopper.toml",
            "-o",
            "killed",
            "--resume",
            "--batch",
            "1",
        ],
    );
    assert_eq!(report_rows(&d, "killed"), (rows, cells));
}
