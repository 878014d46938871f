use crate::util::Dir;

#[test]
fn json_summary_of_the_paper_dataset() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    let r = d.expect(0, &["dataset", "inspect", "fl.parquet", "--json"]);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).expect("inspect --json prints JSON");
    assert_eq!(v["episodes"], 5);
    assert_eq!(v["episode_return"]["mean"], 1.0);
    let rows = v["rows"].as_u64().unwrap();
    assert!((100..=400).contains(&rows), "{rows} rows");
    assert_eq!(v["env"], "FrozenLake-v1:4x4:slippery");
    assert_eq!(v["observation_space"]["n"], 16);
    assert_eq!(v["rewards"]["kind"], "values");
    assert_eq!(v["terminals"], 5);
    assert_eq!(v["provenance"]["seed"], 0);
    assert_eq!(v["warnings"].as_array().unwrap().len(), 0);
}

#[test]
fn text_summary_names_the_essentials() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    let r = d.expect(0, &["dataset", "inspect", "fl.parquet"]);
    for needle in [
        "FrozenLake-v1:4x4:slippery",
        "Discrete(16)",
        "Discrete(4)",
        "mean 1.0000",
        "seed 0",
        "warnings           none",
    ] {
        assert!(
            r.stdout.contains(needle),
            "{needle:?} missing from\n{}",
            r.stdout
        );
    }
}

#[test]
fn invalid_dataset_is_exit_2() {
    let d = Dir::new();
    std::fs::write(d.path("junk.parquet"), b"PAR1 not really").unwrap();
    let r = d.expect(2, &["dataset", "inspect", "junk.parquet"]);
    assert!(
        r.stderr.contains("junk.parquet") && r.stderr.contains("truncated or corrupt"),
        "{}",
        r.stderr
    );
    let r = d.expect(2, &["dataset", "inspect", "missing.parquet"]);
    assert!(r.stderr.contains("missing.parquet"), "{}", r.stderr);
}
