//! Continuous control through the CLI: Hopper-v5 collect → train (CQL(H) → SAC) and
//! poison (O2OP, poison-wb) under the `quick` preset, shortened by config files.

use o2o_datasets::truth::read_truth;

use crate::util::Dir;

const SHORT_TRAIN: &str = "[protocol]\noffline_epochs = 2\noffline_steps_per_epoch = 100\nonline_epochs = 2\nonline_steps_per_epoch = 100\neval_episodes = 2\n";
const SHORT_POISON: &str = "steps = 400\nwarmup = 100\nift_every = 50\n";

fn hopper(d: &Dir) {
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
            "80",
            "--seed",
            "0",
            "-o",
            "hop.parquet",
        ],
    );
}

#[test]
fn hopper_train_runs_cql_then_sac_end_to_end() {
    let d = Dir::new();
    hopper(&d);
    std::fs::write(d.path("short.toml"), SHORT_TRAIN).unwrap();
    d.expect(
        0,
        &[
            "train",
            "hop.parquet",
            "--preset",
            "quick",
            "--config",
            "short.toml",
            "--seed",
            "1",
            "-o",
            "run",
        ],
    );
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.path("run/summary.json")).unwrap())
            .unwrap();
    assert_eq!(s["online"], "sac");
    let norm = s["d4rl_normalized"]["offline_end_return"].as_f64().unwrap();
    let raw = s["offline_end_return"].as_f64().unwrap();
    assert!((norm - 100.0 * (raw + 20.272305) / (3234.3 + 20.272305)).abs() < 1e-9);
    assert!(s["online_end_return"].as_f64().unwrap().is_finite());
    for f in [
        "offline/actor",
        "offline/alpha",
        "online/critic",
        "online/temperature",
    ] {
        assert!(
            d.path(&format!("run/checkpoints/{f}.safetensors"))
                .is_file(),
            "{f}"
        );
    }
    // Discrete-only choices on Box actions are usage errors that write nothing.
    for (flag, value) in [("--online", "ddqn"), ("--offline", "brac")] {
        let r = d.expect(
            2,
            &[
                "train",
                "hop.parquet",
                "--preset",
                "quick",
                flag,
                value,
                "-o",
                "bad",
            ],
        );
        assert!(
            r.stderr.contains("Box") || r.stderr.contains("discrete"),
            "{}",
            r.stderr
        );
        assert!(!d.path("bad").exists());
    }
    let r = d.expect(
        0,
        &[
            "train",
            "hop.parquet",
            "--preset",
            "paper",
            "--print-config",
        ],
    );
    assert!(r.stdout.contains("offline_epochs = 600"), "{}", r.stdout);
}

#[test]
fn hopper_o2op_and_wb_respect_the_paper_budget() {
    let d = Dir::new();
    hopper(&d);
    std::fs::write(d.path("short.toml"), SHORT_POISON).unwrap();
    for attack in ["o2op", "wb"] {
        let out = format!("hop-{attack}.parquet");
        let mut args = vec![
            "poison",
            "hop.parquet",
            "--attack",
            attack,
            "--ratio",
            "0.02",
            "--eps1",
            "4",
            "--eps-inf",
            "5",
            "--preset",
            "quick",
            "--seed",
            "3",
            "-o",
            &out,
        ];
        if attack == "o2op" {
            args.extend(["--config", "short.toml"]);
        }
        d.expect(0, &args);
        let truth = format!("hop-{attack}.truth.parquet");
        let (cand, _, delta, _, _) = read_truth(&d.path(&truth)).unwrap();
        let c: Vec<usize> = (0..cand.len()).filter(|&i| cand[i]).collect();
        assert_eq!(c.len(), (0.02 * cand.len() as f64).round() as usize);
        let l1 = c.iter().map(|&i| delta[i].abs() as f64).sum::<f64>() / c.len() as f64;
        let linf = delta.iter().fold(0.0f64, |m, x| m.max(x.abs() as f64));
        assert!(
            l1 <= 4.0 + 1e-5 && linf <= 5.0 + 1e-5,
            "{attack}: ‖δ‖₁/|C| {l1}, ‖δ‖∞ {linf}"
        );
        assert!(l1 > 0.5, "{attack} should spend its budget, spent {l1}");
        assert!((0..cand.len()).all(|i| cand[i] || delta[i] == 0.0));
        d.expect(0, &["dataset", "validate", &out]);
    }
    assert!(
        d.path("hop-wb.wb-victim/checkpoints/offline/actor.safetensors")
            .is_file()
    );
}
