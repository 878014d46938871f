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
