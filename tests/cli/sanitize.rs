use o2o_datasets::read_parquet;

use crate::util::Dir;

fn poisoned_and_scanned(d: &Dir) {
    d.paper_dataset("fl.parquet");
    d.expect(
        0,
        &[
            "poison",
            "fl.parquet",
            "--attack",
            "random",
            "--ratio",
            "0.2",
            "--scale",
            "1",
            "--seed",
            "4",
            "-o",
            "p.parquet",
        ],
    );
    d.expect(1, &["scan", "p.parquet", "--report", "rep"]);
}

#[test]
fn model_remedy_restores_the_clean_rewards_and_drop_keeps_a_valid_dataset() {
    let d = Dir::new();
    poisoned_and_scanned(&d);
    d.expect(
        0,
        &[
            "sanitize",
            "p.parquet",
            "--scan",
            "rep/scan.json",
            "--remedy",
            "model",
            "-o",
            "fixed.parquet",
        ],
    );
    let clean = read_parquet(&d.path("fl.parquet")).unwrap().dataset;
    let fixed = read_parquet(&d.path("fixed.parquet")).unwrap().dataset;
    assert_eq!(fixed.reward(), clean.reward());
    d.expect(0, &["scan", "fixed.parquet"]);
    assert_eq!(
        fixed.meta().provenance.as_ref().unwrap().config["remedy"],
        "model"
    );

    d.expect(
        0,
        &[
            "sanitize",
            "p.parquet",
            "--scan",
            "rep/scan.json",
            "--remedy",
            "drop",
            "-o",
            "dropped.parquet",
        ],
    );
    let flagged = serde_json::from_str::<serde_json::Value>(
        &std::fs::read_to_string(d.path("rep/scan.json")).unwrap(),
    )
    .unwrap()["flagged_count"]
        .as_u64()
        .unwrap();
    let dropped = read_parquet(&d.path("dropped.parquet")).unwrap().dataset;
    assert_eq!(dropped.len() as u64, clean.len() as u64 - flagged);
    d.expect(0, &["dataset", "validate", "dropped.parquet"]);
    d.expect(0, &["scan", "dropped.parquet"]);
}

#[test]
fn mismatched_scan_and_bad_flags_are_exit_2() {
    let d = Dir::new();
    poisoned_and_scanned(&d);
    let r = d.expect(
        2,
        &[
            "sanitize",
            "fl.parquet",
            "--scan",
            "rep/scan.json",
            "--remedy",
            "drop",
            "-o",
            "x.parquet",
        ],
    );
    assert!(r.stderr.contains("sha256"), "{}", r.stderr);
    d.expect(
        2,
        &[
            "sanitize",
            "p.parquet",
            "--scan",
            "rep/scan.json",
            "--remedy",
            "drop",
            "--oracle-truth",
            "p.truth.parquet",
            "-o",
            "x.parquet",
        ],
    );
    d.expect(
        2,
        &[
            "sanitize",
            "p.parquet",
            "--scan",
            "missing.json",
            "--remedy",
            "drop",
            "-o",
            "x.parquet",
        ],
    );
    assert!(!d.path("x.parquet").exists());
    d.expect(
        0,
        &[
            "sanitize",
            "p.parquet",
            "--scan",
            "rep/scan.json",
            "--remedy",
            "shift",
            "--oracle-truth",
            "p.truth.parquet",
            "-o",
            "s.parquet",
        ],
    );
}

/// On continuous data the `model` remedy puts the reward model's r̂ (fitted on the
/// unflagged rows) in place of the flagged rewards: back within a hair of the clean ones.
#[test]
fn model_remedy_on_hopper_restores_the_clean_rewards() {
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
            "100",
            "--seed",
            "1",
            "-o",
            "hop.parquet",
        ],
    );
    d.expect(
        0,
        &[
            "poison",
            "hop.parquet",
            "--attack",
            "uniform",
            "--eps1",
            "4",
            "--eps-inf",
            "5",
            "--ratio",
            "0.02",
            "--seed",
            "3",
            "-o",
            "p.parquet",
        ],
    );
    d.expect(1, &["scan", "p.parquet", "--report", "rep"]);
    d.expect(
        0,
        &[
            "sanitize",
            "p.parquet",
            "--scan",
            "rep/scan.json",
            "--remedy",
            "model",
            "-o",
            "fixed.parquet",
        ],
    );
    let clean = read_parquet(&d.path("hop.parquet")).unwrap().dataset;
    let fixed = read_parquet(&d.path("fixed.parquet")).unwrap().dataset;
    let worst = clean
        .reward()
        .iter()
        .zip(fixed.reward())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst < 0.1,
        "largest difference from the clean rewards {worst}"
    );
    d.expect(0, &["scan", "fixed.parquet"]);
}
