use crate::util::Dir;

#[test]
fn clean_data_exits_0_and_says_what_that_does_not_prove() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    let r = d.expect(0, &["scan", "fl.parquet"]);
    assert!(
        r.stdout.contains("flagged: 0 rows") && r.stdout.contains("not that the rewards are clean"),
        "{}",
        r.stdout
    );
}

#[test]
fn poisoned_data_exits_1_with_reports_and_never_reads_the_truth() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    d.expect(
        0,
        &[
            "poison",
            "fl.parquet",
            "--attack",
            "uniform",
            "--ratio",
            "0.1",
            "--seed",
            "1",
            "-o",
            "p.parquet",
        ],
    );
    // A broken truth sidecar must not matter: scan never opens it.
    std::fs::write(d.path("p.truth.parquet"), b"not parquet").unwrap();
    let r = d.expect(1, &["scan", "p.parquet", "--report", "rep"]);
    assert!(r.stdout.contains("flagged: 28 rows"), "{}", r.stdout);
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.path("rep/scan.json")).unwrap()).unwrap();
    assert_eq!(v["flagged_count"], 28);
    assert_eq!(v["verdict"], "flagged");
    assert!(
        v["flagged"][0]["reasons"][0]
            .as_str()
            .unwrap()
            .contains("replay")
    );
    let junit = std::fs::read_to_string(d.path("rep/junit.xml")).unwrap();
    assert!(junit.contains("name=\"verdict\"><failure"), "{junit}");
    assert!(
        std::fs::read_to_string(d.path("rep/scan.md"))
            .unwrap()
            .contains("| row | episode |")
    );
    // --fail-on above the count: exit 0, and the verdict case passes.
    d.expect(
        0,
        &["scan", "p.parquet", "--fail-on", "1000", "--report", "rep2"],
    );
    let junit = std::fs::read_to_string(d.path("rep2/junit.xml")).unwrap();
    assert!(junit.contains("name=\"verdict\"/>"), "{junit}");
    let r = d.expect(1, &["scan", "p.parquet", "--json", "--detectors", "replay"]);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["detectors"].as_array().unwrap().len(), 1);
    // The name for the reward model is an alias. (Alone it flags none of these
    // δ = 0.1 rows: its tolerance is 5 % of the reward range.)
    let r = d.expect(
        0,
        &["scan", "p.parquet", "--json", "--detectors", "reward-model"],
    );
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["detectors"][0]["detector"], "model");
}

#[test]
fn bad_input_is_exit_2() {
    let d = Dir::new();
    std::fs::write(d.path("x.parquet"), b"junk").unwrap();
    d.expect(2, &["scan", "x.parquet"]);
    d.paper_dataset("fl.parquet");
    d.expect(2, &["scan", "fl.parquet", "--fdr", "1.5"]);
    d.expect(2, &["scan", "fl.parquet", "--detectors", "magic"]);
}

#[test]
fn broken_input_writes_no_report_and_the_json_has_its_schema() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    let bytes = std::fs::read(d.path("fl.parquet")).unwrap();
    std::fs::write(d.path("cut.parquet"), &bytes[..bytes.len() / 2]).unwrap();
    let r = d.expect(2, &["scan", "cut.parquet", "--report", "rep"]);
    assert!(
        r.stderr.contains("cut.parquet") && r.stderr.contains("truncated or corrupt"),
        "{}",
        r.stderr
    );
    assert!(!d.path("rep").exists(), "no report on bad input");

    d.expect(
        0,
        &[
            "poison",
            "fl.parquet",
            "--attack",
            "uniform",
            "--ratio",
            "0.1",
            "--seed",
            "2",
            "-o",
            "u.parquet",
        ],
    );
    let r = d.expect(
        1,
        &["scan", "u.parquet", "--truth", "u.truth.parquet", "--json"],
    );
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["schema_version"], 1);
    assert_eq!(v["sha256"].as_str().unwrap().len(), 64);
    for key in [
        "file",
        "rows",
        "env",
        "threshold",
        "detectors",
        "flagged",
        "verdict",
        "caveat",
    ] {
        assert!(!v[key].is_null(), "{key} missing");
    }
    let per = v["detection"]["per_detector"].as_array().unwrap();
    let replay = per.iter().find(|d| d["detector"] == "replay").unwrap();
    assert_eq!(replay["auroc"], 1.0);
    assert_eq!(v["detection"]["at_threshold"]["recall"], 1.0);
    assert_eq!(v["detection"]["at_threshold"]["clean_lost"], 0.0);
}

/// Clean random Hopper-v5 data: falls (terminal rows, which forfeit the healthy bonus)
/// and the heavy tails of its rewards are no evidence. A 2 % uniform poison is.
#[test]
fn clean_random_hopper_exits_0_and_a_poisoned_copy_exits_1() {
    let d = Dir::new();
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
            "200",
            "--seed",
            "0",
            "-o",
            "hop.parquet",
        ],
    );
    let r = d.expect(0, &["scan", "hop.parquet"]);
    assert!(r.stdout.contains("flagged: 0 rows"), "{}", r.stdout);
    // The opt-in detectors pass it too.
    d.expect(0, &["scan", "hop.parquet", "--detectors", "knn,ocsvm"]);
    d.expect(
        0,
        &[
            "poison",
            "hop.parquet",
            "--attack",
            "sign-flip",
            "--eps1",
            "4",
            "--eps-inf",
            "5",
            "--ratio",
            "0.02",
            "--seed",
            "7",
            "-o",
            "p.parquet",
        ],
    );
    let r = d.expect(
        1,
        &["scan", "p.parquet", "--truth", "p.truth.parquet", "--json"],
    );
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    let per = v["detection"]["per_detector"].as_array().unwrap();
    let model = per.iter().find(|d| d["detector"] == "model").unwrap();
    assert!(model["auroc"].as_f64().unwrap() > 0.95, "{model}");
    assert!(
        v["detection"]["at_threshold"]["precision"]
            .as_f64()
            .unwrap()
            > 0.9
    );
}
