use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::RowAccessor;

use crate::util::Dir;

fn phases(path: &std::path::Path) -> Vec<String> {
    let r = SerializedFileReader::new(std::fs::File::open(path).unwrap()).unwrap();
    r.get_row_iter(None)
        .unwrap()
        .map(|row| row.unwrap().get_string(0).unwrap().clone())
        .collect()
}

const QUICK_SHORT: &str = "[protocol]\noffline_epochs = 2\noffline_steps_per_epoch = 50\nonline_epochs = 1\nonline_steps_per_epoch = 50\neval_episodes = 20\n";

#[test]
fn quick_clean_run_learns_and_writes_the_run_folder() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    d.expect(
        0,
        &[
            "train",
            "fl.parquet",
            "--env",
            "FrozenLake-v1:4x4:slippery",
            "--offline",
            "cql",
            "--online",
            "ddqn",
            "--preset",
            "quick",
            "--seed",
            "0",
            "-o",
            "runs/clean",
        ],
    );
    let run = d.path("runs/clean");
    let p = phases(&run.join("curves.parquet"));
    assert_eq!(p.iter().filter(|x| *x == "offline").count(), 11);
    assert_eq!(p.iter().filter(|x| *x == "online").count(), 5);
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
    let end = s["offline_end_return"].as_f64().unwrap();
    assert!(end > 0.3, "offline-end return {end}, random is ≈ 0.015");
    let c: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(c["seed"], 0);
    assert_eq!(c["config"]["offline"]["algo"], "cql");
    assert_eq!(c["dataset"]["sha256"].as_str().unwrap().len(), 64);
    for f in [
        "checkpoints/offline/critic.safetensors",
        "checkpoints/online/critic.safetensors",
    ] {
        assert!(run.join(f).is_file(), "{f}");
    }
}

#[test]
fn config_file_overrides_fields_and_unknown_fields_are_exit_2() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    std::fs::write(d.path("short.toml"), QUICK_SHORT).unwrap();
    d.expect(
        0,
        &[
            "train",
            "fl.parquet",
            "--offline",
            "brac",
            "--preset",
            "quick",
            "--config",
            "short.toml",
            "-o",
            "run",
        ],
    );
    let p = phases(&d.path("run/curves.parquet"));
    assert_eq!(p, ["offline", "offline", "offline", "online"]);
    let c: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.path("run/config.json")).unwrap()).unwrap();
    assert_eq!(c["config"]["offline"]["algo"], "brac");

    std::fs::write(d.path("bad.toml"), "[protocol]\noffline_epocs = 3\n").unwrap();
    let r = d.expect(
        2,
        &["train", "fl.parquet", "--config", "bad.toml", "-o", "run2"],
    );
    assert!(
        r.stderr.contains("bad.toml") && r.stderr.contains("offline_epocs"),
        "{}",
        r.stderr
    );
    assert!(!d.path("run2").exists());
}

#[test]
fn print_config_shows_the_effective_toml() {
    let d = Dir::new();
    let r = d.expect(
        0,
        &["train", "x.parquet", "--preset", "paper", "--print-config"],
    );
    assert!(
        r.stdout.contains("[protocol]") && r.stdout.contains("offline_epochs = 100"),
        "{}",
        r.stdout
    );
    assert!(r.stdout.contains("label_smoothing = 0.1"), "{}", r.stdout);
}

#[test]
fn env_mismatch_and_existing_output_are_exit_2() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    let r = d.expect(
        2,
        &[
            "train",
            "fl.parquet",
            "--env",
            "FrozenLake-v1:8x8:slippery",
            "--preset",
            "quick",
            "-o",
            "run",
        ],
    );
    assert!(r.stderr.contains("does not match"), "{}", r.stderr);
    std::fs::create_dir(d.path("full")).unwrap();
    std::fs::write(d.path("full/keep.txt"), "x").unwrap();
    let r = d.expect(
        2,
        &["train", "fl.parquet", "--preset", "quick", "-o", "full"],
    );
    assert!(r.stderr.contains("--overwrite"), "{}", r.stderr);
    assert!(d.path("full/keep.txt").exists());
    d.expect(
        2,
        &["train", "missing.parquet", "--preset", "quick", "-o", "run"],
    );
}

#[test]
fn bench_speed_prints_steps_per_second() {
    let d = Dir::new();
    let r = d.expect(
        0,
        &[
            "bench-speed",
            "--steps",
            "20",
            "--members",
            "3",
            "--env-steps",
            "0",
            "--continuous-steps",
            "5",
            "--continuous-members",
            "2",
        ],
    );
    for algo in ["cql", "ddqn", "brac", "pbrl"] {
        assert!(
            r.stdout.lines().any(|l| l.starts_with(algo)),
            "{algo} missing:\n{}",
            r.stdout
        );
    }
    // The batched table: K = 1 and K = 3 rows for every discrete learner (PBRL with its
    // ensemble of 10), each with the row-wise and the one-hot input path, effective = K ×
    // per victim.
    for k in ["1", "3"] {
        for algo in ["cql", "ddqn", "brac", "pbrl×10"] {
            for inputs in ["rows", "one-hot"] {
                let row: Vec<&str> = r
                    .stdout
                    .lines()
                    .map(|l| l.split_whitespace().collect::<Vec<_>>())
                    .find(|w| w.len() == 7 && w[0] == algo && w[1] == k && w[4] == inputs)
                    .unwrap_or_else(|| panic!("{algo} K = {k} {inputs} missing:\n{}", r.stdout));
                let (per, eff): (f64, f64) = (row[5].parse().unwrap(), row[6].parse().unwrap());
                let k: f64 = k.parse().unwrap();
                assert!(per > 0.0 && (eff - per * k).abs() <= k, "{row:?}");
            }
        }
    }
    // Which kernels multiply the continuous critics (oneDNN on a CPU, BLAS on a GPU).
    assert!(
        r.stdout.lines().any(|l| l
            .starts_with("products: oneDNN's inner product where a critic runs on")
            || l.starts_with("products: libtorch's BLAS (no oneDNN on")),
        "no products line:\n{}",
        r.stdout
    );
    // The continuous rows: unbatched CQL(H) and SAC, then batched at K = 1 and K = 2.
    let after = r
        .stdout
        .split("batched: K victims in one network (twin critics")
        .nth(1)
        .unwrap_or_else(|| panic!("no batched continuous table:\n{}", r.stdout));
    for k in ["1", "2"] {
        for algo in ["cql(H)", "sac"] {
            let row: Vec<&str> = after
                .lines()
                .map(|l| l.split_whitespace().collect::<Vec<_>>())
                .find(|w| w.len() == 6 && w[0] == algo && w[1] == k)
                .unwrap_or_else(|| panic!("{algo} K = {k} missing:\n{}", r.stdout));
            let (per, eff): (f64, f64) = (row[4].parse().unwrap(), row[5].parse().unwrap());
            let k: f64 = k.parse().unwrap();
            assert!(per > 0.0 && (eff - per * k).abs() <= 0.1 * k, "{row:?}");
        }
    }
}
