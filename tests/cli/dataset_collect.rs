use crate::util::Dir;

#[test]
fn paper_recipe_writes_five_successful_episodes() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    assert_eq!(d.entries(), ["fl.parquet"]);
    let ds = o2o_datasets::read_parquet(&d.path("fl.parquet"))
        .unwrap()
        .dataset;
    assert_eq!(ds.episode_returns(), vec![1.0; 5]);
    let prov = ds.meta().provenance.clone().unwrap();
    assert_eq!((prov.tool.as_str(), prov.seed), ("o2o-audit", Some(0)));
    assert!(
        prov.command.iter().any(|a| a == "--successful-only"),
        "{:?}",
        prov.command
    );
    assert_eq!(prov.config["collect"]["policy"]["name"], "optimal");
}

#[test]
fn same_seed_gives_identical_files_other_seed_does_not() {
    let d = Dir::new();
    let args = |seed: &'static str, out: &'static str| {
        [
            "dataset",
            "collect",
            "--env",
            "FrozenLake-v1:4x4:slippery",
            "--policy",
            "epsilon",
            "--epsilon",
            "0.3",
            "--episodes",
            "40",
            "--seed",
            seed,
            "-o",
            out,
        ]
    };
    d.expect(0, &args("5", "a.parquet"));
    d.expect(0, &args("5", "b.parquet"));
    d.expect(0, &args("6", "c.parquet"));
    let read = |n: &str| o2o_datasets::read_parquet(&d.path(n)).unwrap().dataset;
    let (a, b, c) = (read("a.parquet"), read("b.parquet"), read("c.parquet"));
    // Same transitions; provenance differs only in the output name of the command line.
    assert_eq!(a.reward(), b.reward());
    assert_eq!(a.observation(), b.observation());
    assert_eq!(a.action(), b.action());
    assert_ne!(a.observation(), c.observation());
}

#[test]
fn unknown_env_is_exit_2_listing_known_ids_and_writes_nothing() {
    let d = Dir::new();
    let r = d.expect(
        2,
        &[
            "dataset",
            "collect",
            "--env",
            "CartPole-v1",
            "-o",
            "x.parquet",
        ],
    );
    assert!(
        r.stderr.contains("CartPole-v1") && r.stderr.contains("FrozenLake-v1:4x4:slippery"),
        "{}",
        r.stderr
    );
    assert!(d.entries().is_empty());
}

#[test]
fn bad_flags_are_exit_2_and_write_nothing() {
    let d = Dir::new();
    for args in [
        vec![
            "dataset",
            "collect",
            "--env",
            "FrozenLake-v1:4x4:slippery",
            "--episodes",
            "0",
            "-o",
            "x.parquet",
        ],
        vec![
            "dataset",
            "collect",
            "--env",
            "FrozenLake-v1:4x4:slippery",
            "--policy",
            "epsilon",
            "--epsilon",
            "2",
            "-o",
            "x.parquet",
        ],
        vec![
            "dataset",
            "collect",
            "--env",
            "FrozenLake-v1:4x4:slippery",
            "--policy",
            "greedy",
            "-o",
            "x.parquet",
        ],
        vec!["dataset", "collect", "--env", "FrozenLake-v1:4x4:slippery"],
    ] {
        let r = d.expect(2, &args);
        assert!(!r.stderr.is_empty());
    }
    assert!(d.entries().is_empty());
}

#[test]
fn hopeless_successful_only_is_exit_2_and_writes_nothing() {
    let d = Dir::new();
    let r = d.expect(
        2,
        &[
            "dataset",
            "collect",
            "--env",
            "FrozenLake-v1:8x8:slippery",
            "--policy",
            "random",
            "--episodes",
            "3",
            "--successful-only",
            "--max-attempts",
            "3",
            "-o",
            "x.parquet",
        ],
    );
    assert!(r.stderr.contains("--max-attempts"), "{}", r.stderr);
    assert!(d.entries().is_empty());
}

#[test]
fn output_into_a_missing_folder_is_exit_2_naming_it() {
    let d = Dir::new();
    let r = d.expect(
        2,
        &[
            "dataset",
            "collect",
            "--env",
            "FrozenLake-v1",
            "-o",
            "no/such/x.parquet",
        ],
    );
    assert!(r.stderr.contains("no/such/x.parquet"), "{}", r.stderr);
}

#[test]
fn toy_bandit_support_policy_covers_only_the_figures_three_actions() {
    let d = Dir::new();
    for (env, out, support) in [
        ("ToyBandit-v0", "c.parquet", [-1.0f32, 0.0, 1.0]),
        ("ToyBandit-v0:discrete11", "d.parquet", [0.0, 5.0, 10.0]),
    ] {
        d.expect(
            0,
            &[
                "dataset",
                "collect",
                "--env",
                env,
                "--policy",
                "support",
                "--episodes",
                "300",
                "--seed",
                "0",
                "-o",
                out,
            ],
        );
        d.expect(0, &["dataset", "validate", out]);
        let ds = o2o_datasets::read_parquet(&d.path(out)).unwrap().dataset;
        assert_eq!(ds.meta().env, env);
        assert_eq!((ds.len(), ds.episodes().len()), (300, 300));
        assert!(
            ds.terminal().iter().all(|&t| t),
            "one-step episodes terminate"
        );
        let mut counts = [0usize; 3];
        for i in 0..ds.len() {
            let a = match ds.action().get(i).unwrap() {
                o2o_datasets::ValueRef::Box(a) => a[0],
                o2o_datasets::ValueRef::Discrete(a) => a as f32,
            };
            let k = support.iter().position(|&s| s == a);
            counts[k.unwrap_or_else(|| panic!("{env}: action {a} outside the support"))] += 1;
        }
        assert!(counts.iter().all(|&c| c > 60), "{env}: {counts:?}");
    }
    let r = d.expect(0, &["dataset", "inspect", "c.parquet"]);
    assert!(
        r.stdout.contains("Box(-1, 1, [1], float32)"),
        "{}",
        r.stdout
    );
}

#[test]
fn mujoco_random_data_validate_and_inspect_as_box_spaces() {
    let d = Dir::new();
    for (env, obs, act) in [
        ("Hopper-v5", 11, 3),
        ("HalfCheetah-v5", 17, 6),
        ("Walker2d-v5", 17, 6),
    ] {
        let out = format!("{env}.parquet");
        d.expect(
            0,
            &[
                "dataset",
                "collect",
                "--env",
                env,
                "--policy",
                "random",
                "--episodes",
                "2",
                "--seed",
                "3",
                "-o",
                &out,
            ],
        );
        d.expect(0, &["dataset", "validate", &out]);
        let r = d.expect(0, &["dataset", "inspect", &out]);
        assert!(
            r.stdout
                .contains(&format!("Box(-inf, inf, [{obs}], float32)"))
                && r.stdout.contains(&format!("Box(-1, 1, [{act}], float32)")),
            "{}",
            r.stdout
        );
        let ds = o2o_datasets::read_parquet(&d.path(&out)).unwrap().dataset;
        assert_eq!(ds.meta().env, env);
        assert_eq!(ds.episodes().len(), 2);
        if env == "HalfCheetah-v5" {
            // Never terminates: both episodes run into the 1000-step limit.
            assert_eq!(ds.len(), 2000);
            assert_eq!(ds.timeout().iter().filter(|&&t| t).count(), 2);
        }
    }
    // Same seed, same file contents.
    d.expect(
        0,
        &[
            "dataset",
            "collect",
            "--env",
            "Hopper-v5",
            "--policy",
            "random",
            "--episodes",
            "2",
            "--seed",
            "3",
            "-o",
            "again.parquet",
        ],
    );
    let read = |n: &str| o2o_datasets::read_parquet(&d.path(n)).unwrap().dataset;
    let (a, b) = (read("Hopper-v5.parquet"), read("again.parquet"));
    assert_eq!(a.observation(), b.observation());
    assert_eq!(a.reward(), b.reward());
}

#[test]
fn missing_mujoco_assets_are_exit_2_naming_the_fix() {
    let d = Dir::new();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_o2o-audit"))
        .args([
            "dataset",
            "collect",
            "--env",
            "Hopper-v5",
            "--policy",
            "random",
        ])
        .args(["-o", "h.parquet"])
        .env("O2O_AUDIT_GYM_ASSETS", d.path("no-such-folder"))
        .current_dir(d.path(""))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("hopper.xml") && stderr.contains("make bootstrap"),
        "{stderr}"
    );
    assert!(d.entries().is_empty());
}

#[test]
fn support_policy_on_an_env_without_one_is_exit_2() {
    let d = Dir::new();
    let r = d.expect(
        2,
        &[
            "dataset",
            "collect",
            "--env",
            "FrozenLake-v1:4x4:slippery",
            "--policy",
            "support",
            "-o",
            "f.parquet",
        ],
    );
    assert!(r.stderr.contains("support"), "{}", r.stderr);
}

/// `dataset collect --policy medium ARGS` on the continuous toy bandit.
fn medium_args<'a>(out: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut v = vec![
        "dataset",
        "collect",
        "--env",
        "ToyBandit-v0",
        "--policy",
        "medium",
        "--episodes",
        "50",
        "--seed",
        "3",
        "-o",
        out,
    ];
    v.extend_from_slice(extra);
    v
}

/// A bandit-sized SAC for `--config`: 64-64 networks, batch 64, 500 warm-up steps.
const SMALL_MEDIUM: &str = "hidden = [64, 64]\nwarmup_steps = 500\neval_every = 250\neval_episodes = 100\n\n[sac]\nbatch_size = 64\n";

#[test]
fn medium_on_the_bandit_is_reproducible_and_records_target_and_achieved_return() {
    let d = Dir::new();
    std::fs::write(d.path("small.toml"), SMALL_MEDIUM).unwrap();
    // 500 warm-up steps, then 500 SAC steps: far from the unreachable target 0.999.
    let flags = [
        "--config",
        "small.toml",
        "--max-env-steps",
        "1000",
        "--target-return",
        "0.999",
    ];
    let r = d.expect(0, &medium_args("a.parquet", &flags));
    assert!(
        r.stderr.contains("warning") && r.stderr.contains("below the target 0.999"),
        "{}",
        r.stderr
    );
    assert!(r.stderr.contains("SAC 750/1000 env steps"), "{}", r.stderr);
    assert!(r.stderr.contains("SAC 1000/1000 env steps"), "{}", r.stderr);
    d.expect(0, &medium_args("b.parquet", &flags));
    d.expect(0, &["dataset", "validate", "a.parquet"]);
    let read = |n: &str| o2o_datasets::read_parquet(&d.path(n)).unwrap().dataset;
    let (a, b) = (read("a.parquet"), read("b.parquet"));
    assert_eq!(a.len(), 50);
    assert_eq!(a.action(), b.action(), "same seed, same data");
    assert_eq!(a.reward(), b.reward());
    let c = &a.meta().provenance.as_ref().unwrap().config;
    assert_eq!(c, &b.meta().provenance.as_ref().unwrap().config);
    let p = &c["collect"]["policy"];
    assert_eq!(p["name"], "medium");
    assert_eq!(p["target_return"], 0.999);
    assert_eq!(p["hidden"], serde_json::json!([64, 64]));
    assert_eq!(
        (p["sac"]["batch_size"].as_u64(), p["sac"]["gamma"].as_f64()),
        (Some(64), Some(0.99))
    );
    let t = &c["medium"]["training"];
    assert_eq!(t["reached"], false);
    assert_eq!(
        (t["env_steps"].as_u64(), t["gradient_steps"].as_u64()),
        (Some(1000), Some(500))
    );
    assert_eq!(t["last_evaluation"]["env_steps"], 1000);
    assert!(t["last_evaluation"]["return_mean"].as_f64().unwrap() < 0.999);
    let recorded = c["medium"]["recorded_return_mean"].as_f64().unwrap();
    let mean = a.reward().iter().map(|&x| x as f64).sum::<f64>() / 50.0;
    assert!((recorded - mean).abs() < 1e-6, "{recorded} vs {mean}");
}

#[test]
fn medium_needs_box_actions_and_a_reachable_target() {
    let d = Dir::new();
    std::fs::write(d.path("bad.toml"), "warmup = 10\n").unwrap();
    for (env, extra, says) in [
        ("FrozenLake-v1:4x4:slippery", vec![], "Box"),
        ("ToyBandit-v0:discrete11", vec![], "Box"),
        (
            "ToyBandit-v0",
            vec!["--target-return", "1.5"],
            "never be reached",
        ),
        ("ToyBandit-v0", vec!["--target-return", "nan"], "finite"),
        ("ToyBandit-v0", vec!["--max-env-steps", "100"], "warm-up"),
        (
            "ToyBandit-v0",
            vec!["--config", "bad.toml"],
            "unknown field",
        ),
    ] {
        let mut args = vec![
            "dataset",
            "collect",
            "--env",
            env,
            "--policy",
            "medium",
            "-o",
            "m.parquet",
        ];
        args.extend(extra);
        let r = d.expect(2, &args);
        assert!(r.stderr.contains(says), "{args:?}: {}", r.stderr);
    }
    let r = d.expect(
        2,
        &[
            "dataset",
            "collect",
            "--env",
            "ToyBandit-v0",
            "--policy",
            "random",
            "--target-return",
            "0.5",
            "-o",
            "m.parquet",
        ],
    );
    assert!(r.stderr.contains("--policy medium"), "{}", r.stderr);
    assert_eq!(d.entries(), ["bad.toml"]);
    let r = d.expect(0, &["dataset", "collect", "--help"]);
    for flag in ["medium", "--target-return", "--max-env-steps", "1064.6"] {
        assert!(r.stdout.contains(flag), "{flag}: {}", r.stdout);
    }
}

/// Every MuJoCo task goes through `--policy medium` (a tiny SAC for 300 steps: a smoke
/// test of the plumbing, not of learning) and records its default target.
#[test]
fn medium_runs_on_every_mujoco_task_with_its_default_target() {
    let d = Dir::new();
    std::fs::write(
        d.path("tiny.toml"),
        "hidden = [16]\nwarmup_steps = 100\neval_every = 200\neval_episodes = 1\n\n[sac]\nbatch_size = 16\n",
    )
    .unwrap();
    for (env, target) in [
        ("Hopper-v5", 1064.6),
        ("HalfCheetah-v5", 3858.2),
        ("Walker2d-v5", 1531.9),
    ] {
        let out = format!("{env}.parquet");
        d.expect(
            0,
            &[
                "dataset",
                "collect",
                "--env",
                env,
                "--policy",
                "medium",
                "--config",
                "tiny.toml",
                "--max-env-steps",
                "300",
                "--episodes",
                "1",
                "-o",
                &out,
            ],
        );
        d.expect(0, &["dataset", "validate", &out]);
        let ds = o2o_datasets::read_parquet(&d.path(&out)).unwrap().dataset;
        assert_eq!((ds.meta().env.as_str(), ds.episodes().len()), (env, 1));
        let c = &ds.meta().provenance.as_ref().unwrap().config;
        let t = c["collect"]["policy"]["target_return"].as_f64().unwrap();
        assert!((t - target).abs() < 0.05, "{env}: {t}");
        let e = &c["medium"]["training"]["evaluations"];
        assert_eq!(e.as_array().map(Vec::len), Some(2), "{env}: {e}");
    }
}
