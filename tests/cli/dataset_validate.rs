use o2o_datasets::{Dataset, read_parquet, write_without_validation};

use crate::util::Dir;

#[test]
fn clean_dataset_is_exit_0() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    let r = d.expect(0, &["dataset", "validate", "fl.parquet"]);
    assert!(
        r.stdout.contains("valid") && r.stdout.contains("0 errors"),
        "{}",
        r.stdout
    );
    let r = d.expect(0, &["dataset", "validate", "fl.parquet", "--json"]);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["valid"], true);
}

#[test]
fn truncated_file_is_exit_2_and_says_so() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    let bytes = std::fs::read(d.path("fl.parquet")).unwrap();
    std::fs::write(d.path("cut.parquet"), &bytes[..bytes.len().min(3000) - 100]).unwrap();
    let r = d.expect(2, &["dataset", "validate", "cut.parquet"]);
    assert!(
        r.stderr.contains("cut.parquet") && r.stderr.contains("truncated or corrupt"),
        "{}",
        r.stderr
    );
    let r = d.expect(2, &["dataset", "validate", "cut.parquet", "--json"]);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["valid"], false);
}

fn broken(d: &Dir, name: &str, edit: impl FnOnce(&Dataset) -> Dataset) {
    d.paper_dataset("clean.parquet");
    let ds = read_parquet(&d.path("clean.parquet")).unwrap().dataset;
    write_without_validation(&edit(&ds), &d.path(name)).unwrap();
}

#[test]
fn nan_reward_is_exit_2_naming_column_and_row() {
    let d = Dir::new();
    broken(&d, "nan.parquet", |ds| {
        let mut r = ds.reward().to_vec();
        r[7] = f32::NAN;
        ds.with_rewards(r).unwrap()
    });
    let r = d.expect(2, &["dataset", "validate", "nan.parquet"]);
    assert!(
        r.stdout.contains("nan.parquet")
            && r.stdout.contains("`reward`")
            && r.stdout.contains("first: 7"),
        "{}",
        r.stdout
    );
    let r = d.expect(0, &["dataset", "validate", "clean.parquet", "--json"]);
    assert!(r.stdout.contains("\"valid\": true"));
    let r = d.expect(2, &["dataset", "validate", "nan.parquet", "--json"]);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["issues"][0]["column"], "reward");
    assert_eq!(v["issues"][0]["rows"][0], 7);
    // Other commands refuse it too.
    d.expect(2, &["dataset", "inspect", "nan.parquet"]);
}
