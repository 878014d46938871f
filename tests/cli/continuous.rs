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
        let t = read_truth(&d.path(&truth)).unwrap();
        let (cand, delta) = (t.candidate, t.delta);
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

/// The rows of a Parquet file's `epoch` (u32) and two f64 columns, by row.
fn epoch_pairs(path: &std::path::Path, a: &str, b: &str) -> Vec<(u32, f64, f64)> {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    use parquet::record::RowAccessor;
    let r = SerializedFileReader::new(std::fs::File::open(path).unwrap()).unwrap();
    let names: Vec<String> = r
        .metadata()
        .file_metadata()
        .schema_descr()
        .columns()
        .iter()
        .map(|c| c.name().to_string())
        .collect();
    let at = |n: &str| names.iter().position(|x| x == n).unwrap();
    let (e, ia, ib) = (at("epoch"), at(a), at(b));
    r.get_row_iter(None)
        .unwrap()
        .map(|row| {
            let row = row.unwrap();
            (
                row.get_uint(e).unwrap(),
                row.get_double(ia).unwrap(),
                row.get_double(ib).unwrap(),
            )
        })
        .collect()
}

#[test]
fn toy_bandit_runs_record_q_over_actions_and_every_online_action() {
    let d = Dir::new();
    d.expect(
        0,
        &[
            "dataset",
            "collect",
            "--env",
            "ToyBandit-v0",
            "--policy",
            "support",
            "--episodes",
            "60",
            "--seed",
            "0",
            "-o",
            "bandit.parquet",
        ],
    );
    std::fs::write(
        d.path("short.toml"),
        "[protocol]\noffline_epochs = 2\noffline_steps_per_epoch = 50\nonline_epochs = 3\nonline_steps_per_epoch = 40\neval_episodes = 1\n",
    )
    .unwrap();
    d.expect(
        0,
        &[
            "train",
            "bandit.parquet",
            "--preset",
            "quick",
            "--config",
            "short.toml",
            "--seed",
            "3",
            "-o",
            "run",
        ],
    );
    // Every online step, in order, with the environment's own reward
    // r(a) = exp(−a² / (2·0.4²)) of the action actually played.
    let acts = epoch_pairs(&d.path("run/online_actions.parquet"), "action", "reward");
    assert_eq!(acts.len(), 3 * 40);
    for (i, (epoch, a, r)) in acts.iter().enumerate() {
        assert_eq!(*epoch as usize, 1 + i / 40);
        assert!((-1.0..=1.0).contains(a), "action {a}");
        let want = (-0.5 * (a / 0.4).powi(2)).exp();
        assert!(
            (r - want).abs() < 1e-6,
            "reward {r} for action {a}, want {want}"
        );
    }
    // Not one repeated action: SAC samples a continuous policy.
    let mut xs: Vec<f64> = acts.iter().map(|x| x.1).collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    assert!(xs.len() > 100, "{} distinct actions of 120", xs.len());
    // Q on the 41-point grid after offline epochs 0..=2 and online epochs 1..=3.
    let q = epoch_pairs(&d.path("run/q_actions.parquet"), "action", "q");
    assert_eq!(q.len(), (3 + 3) * 41);
    assert!(q.iter().all(|x| x.2.is_finite()));
    assert_eq!(q[0].1, -1.0);
    assert_eq!(q[40].1, 1.0);
    // The actor's mode at each of those epochs, one value per epoch, inside the range.
    let modes = epoch_pairs(&d.path("run/q_actions.parquet"), "q", "policy_action");
    for epoch in modes.chunks(41) {
        assert!(epoch.iter().all(|x| x.2 == epoch[0].2));
        assert!((-1.0..=1.0).contains(&epoch[0].2), "mode {}", epoch[0].2);
    }
    // The evaluation plays the mode: the online curve's return is r(mode) (one episode of
    // a deterministic one-step bandit; the rows for online epochs 1..=3 are the last 3).
    let curve = epoch_pairs(
        &d.path("run/curves.parquet"),
        "eval_return_mean",
        "eval_return_mean",
    );
    for (k, epoch) in modes.chunks(41).skip(3).enumerate() {
        let a = epoch[0].2;
        let want = (-0.5 * (a / 0.4).powi(2)).exp();
        let got = curve[curve.len() - 3 + k].1;
        assert!(
            (got - want).abs() < 1e-5,
            "return {got}, r(mode {a}) = {want}"
        );
    }
}
