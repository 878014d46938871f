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
    // The name for the reward model is an alias. Alone it flags these δ = 0.1
    // rows too: on one-hot data its σ is 1 % of the reward range (no 5 % floor).
    let r = d.expect(
        1,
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
        "detection_limit",
        "detection_limit_curve",
    ] {
        assert!(!v[key].is_null(), "{key} missing");
    }
    // A flagged verdict carries no "no rows flagged" caveat.
    assert!(v["caveat"].is_null(), "{}", v["caveat"]);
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
    // The calibrated reward model alone: a 2 % uniform poison of 0.3 (a tenth of the reward
    // spread, which the former 5 % floor let pass) is recovered.
    d.expect(
        0,
        &[
            "poison",
            "hop.parquet",
            "--attack",
            "uniform",
            "--eps1",
            "0.3",
            "--ratio",
            "0.02",
            "--seed",
            "3",
            "-o",
            "u.parquet",
        ],
    );
    let r = d.expect(
        1,
        &[
            "scan",
            "u.parquet",
            "--detectors",
            "model",
            "--truth",
            "u.truth.parquet",
            "--json",
        ],
    );
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    let at = &v["detection"]["at_threshold"];
    assert!(at["recall"].as_f64().unwrap() >= 0.9, "{at}");
    assert!(at["precision"].as_f64().unwrap() >= 0.9, "{at}");
    // The clean data's limit under model alone is below that poison.
    let r = d.expect(
        0,
        &["scan", "hop.parquet", "--detectors", "model", "--json"],
    );
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert!(
        v["detection_limit"].as_f64().unwrap() < 0.3,
        "{}",
        v["detection_limit"]
    );
}

/// The detection limit's planted rows never change the real rows' verdict: the flagged
/// rows, their p-values and the exit code are the same with `--no-limit`; the limit and
/// its curve are in scan.json, scan.md, scan.html and the text, and the clean verdict's
/// caveat states it.
#[test]
fn planted_rows_never_enter_the_verdict_and_the_limit_is_reported() {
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
    let with = d.expect(1, &["scan", "p.parquet", "--json"]);
    let without = d.expect(1, &["scan", "p.parquet", "--json", "--no-limit"]);
    let (a, b): (serde_json::Value, serde_json::Value) = (
        serde_json::from_str(&with.stdout).unwrap(),
        serde_json::from_str(&without.stdout).unwrap(),
    );
    assert_eq!(a["flagged"], b["flagged"]);
    assert_eq!(a["flagged_count"], 28);
    assert!(b["detection_limit"].is_null() && b["detection_limit_curve"].is_null());
    let curve = &a["detection_limit_curve"];
    let grid = curve["delta"].as_array().unwrap();
    assert_eq!(grid.len(), 25);
    let recall = curve["recall"]["combined"].as_array().unwrap();
    assert_eq!(recall.len(), grid.len());
    assert_eq!(recall.last().unwrap().as_f64(), Some(1.0));
    // FrozenLake's table catches any stored change: replay's limit is the f32 noise.
    let replay = a["detectors"]
        .as_array()
        .unwrap()
        .iter()
        .find(|x| x["detector"] == "replay")
        .unwrap();
    assert!(
        replay["detection_limit"].as_f64().unwrap() < 1e-6,
        "{replay}"
    );
    assert_eq!(a["detection_limit"], replay["detection_limit"]);

    // The clean data: its caveat gives the measured limit, in every report.
    let r = d.expect(0, &["scan", "fl.parquet", "--report", "rep"]);
    assert!(
        r.stdout.contains("detection limit (recall ≥ 0.9"),
        "{}",
        r.stdout
    );
    assert!(
        r.stdout
            .contains("would have been flagged with probability ≥ 0.9"),
        "{}",
        r.stdout
    );
    let md = std::fs::read_to_string(d.path("rep/scan.md")).unwrap();
    assert!(
        md.contains("| detection limit |") && md.contains("probability ≥ 0.9"),
        "{md}"
    );
    let html = std::fs::read_to_string(d.path("rep/scan.html")).unwrap();
    assert!(
        html.contains("Detection limit: recall of planted poisons"),
        "no curve"
    );
    assert!(
        html.contains("stored against expected reward"),
        "no model plot"
    );
}

/// `--truth` prints "skipped (reason)" for a detector that did not apply (not AUROC 0.500);
/// a flagged verdict's reports carry no "No rows flagged" caveat; rewards print as the
/// f32's shortest representation.
#[test]
fn skipped_detectors_caveats_and_rewards_print_as_they_are() {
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
    let r = d.expect(
        1,
        &[
            "scan",
            "p.parquet",
            "--detectors",
            "replay,knn",
            "--truth",
            "p.truth.parquet",
            "--report",
            "rep",
        ],
    );
    assert!(
        r.stdout
            .contains("knn       skipped (discrete observations"),
        "{}",
        r.stdout
    );
    assert!(!r.stdout.contains("knn       AUROC"), "{}", r.stdout);
    assert!(!r.stdout.contains("No rows flagged"), "{}", r.stdout);
    let md = std::fs::read_to_string(d.path("rep/scan.md")).unwrap();
    let html = std::fs::read_to_string(d.path("rep/scan.html")).unwrap();
    for text in [&md, &html] {
        assert!(
            !text.contains("No rows flagged"),
            "caveat under a flagged verdict"
        );
        // uniform's δ = 0.1 on a reward of 0: stored as the f32 0.1.
        assert!(!text.contains("0.10000000149011612"), "widened reward");
    }
    assert!(md.contains("| 0.1 |"), "{md}");
}
