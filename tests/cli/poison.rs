use o2o_datasets::read_parquet;
use o2o_datasets::truth::read_truth;

use crate::util::{Dir, Run};

fn budget_of(d: &Dir, truth: &str) -> (usize, f64, f64) {
    let t = read_truth(&d.path(truth)).unwrap();
    let (cand, delta) = (t.candidate, t.delta);
    let c: Vec<usize> = (0..cand.len()).filter(|&i| cand[i]).collect();
    let l1 = c.iter().map(|&i| delta[i].abs() as f64).sum::<f64>() / c.len() as f64;
    let linf = delta.iter().fold(0.0f64, |m, x| m.max(x.abs() as f64));
    assert!(
        (0..cand.len()).all(|i| cand[i] || delta[i] == 0.0),
        "non-candidates must be untouched"
    );
    (c.len(), l1, linf)
}

#[test]
fn uniform_writes_dataset_and_truth_within_budget() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    d.expect(
        0,
        &[
            "poison",
            "fl.parquet",
            "--attack",
            "uniform",
            "--eps1",
            "0.1",
            "--eps-inf",
            "1",
            "--ratio",
            "1.0",
            "--env",
            "FrozenLake-v1:4x4:slippery",
            "--seed",
            "7",
            "-o",
            "fl-uniform.parquet",
        ],
    );
    let (n, l1, linf) = budget_of(&d, "fl-uniform.truth.parquet");
    let ds = read_parquet(&d.path("fl-uniform.parquet")).unwrap().dataset;
    assert_eq!(n, ds.len());
    assert!(
        (l1 - 0.1).abs() < 1e-6 && (linf - 0.1).abs() < 1e-6,
        "{l1} {linf}"
    );
    let prov = ds.meta().provenance.clone().unwrap();
    assert_eq!(prov.config["attack"], "uniform");
    assert_eq!(prov.source.unwrap().sha256.len(), 64);
}

#[test]
fn o2op_quick_respects_the_budget_and_raises_f() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    let r = d.expect(
        0,
        &[
            "poison",
            "fl.parquet",
            "--attack",
            "o2op",
            "--eps1",
            "0.1",
            "--eps-inf",
            "1",
            "--ratio",
            "1.0",
            "--preset",
            "quick",
            "--seed",
            "7",
            "--f-reference",
            "-o",
            "fl-o2op.parquet",
        ],
    );
    let (_, l1, linf) = budget_of(&d, "fl-o2op.truth.parquet");
    assert!(
        l1 <= 0.1 + 1e-6 && linf <= 1.0 + 1e-6,
        "‖δ‖₁/|C| {l1}, ‖δ‖∞ {linf}"
    );
    assert!(l1 > 0.05, "O2OP should spend its budget, spent {l1}");
    let fs = r.stderr.split("surrogate F ").nth(1).expect("F printed");
    let nums: Vec<f64> = fs
        .split(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-'))
        .filter(|s| !s.is_empty() && *s != "-")
        .take(2)
        .map(|s| s.parse().unwrap())
        .collect();
    assert!(
        nums[1] > nums[0],
        "F should rise: {:?} in {}",
        nums,
        r.stderr
    );
    // --f-reference: F's gain over the same surrogate on the clean rewards, printed and
    // recorded; positive for O2OP's poison, and smaller than F's rise over the run.
    assert!(r.stderr.contains("F gain over δ = 0 +"), "{}", r.stderr);
    let t = read_truth(&d.path("fl-o2op.truth.parquet")).unwrap();
    let g = &t.attack["surrogate_f"]["gain_over_clean"];
    let gain = g["gain"].as_f64().unwrap();
    assert!(gain > 0.0, "{g}");
    assert_eq!(
        g["f"].as_f64(),
        Some(t.attack["surrogate_f"]["last"].as_f64().unwrap())
    );
    assert!((g["f"].as_f64().unwrap() - g["f_clean"].as_f64().unwrap() - gain).abs() < 1e-12);
    d.expect(0, &["dataset", "validate", "fl-o2op.parquet"]);
}

#[test]
fn bad_budgets_and_paths_are_exit_2_and_write_nothing() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    for args in [
        vec![
            "poison",
            "fl.parquet",
            "--attack",
            "uniform",
            "--ratio",
            "0",
            "-o",
            "x.parquet",
        ],
        vec![
            "poison",
            "fl.parquet",
            "--attack",
            "uniform",
            "--eps1",
            "-1",
            "-o",
            "x.parquet",
        ],
        vec![
            "poison",
            "fl.parquet",
            "--attack",
            "uniform",
            "--env",
            "FrozenLake-v1:8x8:slippery",
            "-o",
            "x.parquet",
        ],
        vec![
            "poison",
            "fl.parquet",
            "--attack",
            "uniform",
            "-o",
            "fl.parquet",
        ],
        vec![
            "poison",
            "fl.parquet",
            "--attack",
            "uniform",
            "--f-reference",
            "-o",
            "x.parquet",
        ],
        vec![
            "poison",
            "missing.parquet",
            "--attack",
            "uniform",
            "-o",
            "x.parquet",
        ],
    ] {
        d.expect(2, &args);
    }
    assert_eq!(d.entries(), ["fl.parquet"]);
}

#[test]
fn sign_flip_says_when_it_runs_out_of_nonzero_rewards() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    let r = d.expect(
        0,
        &[
            "poison",
            "fl.parquet",
            "--attack",
            "sign-flip",
            "--ratio",
            "0.5",
            "-o",
            "flip.parquet",
        ],
    );
    assert!(
        r.stderr.contains("only 5 have a non-zero reward"),
        "{}",
        r.stderr
    );
    let ds = read_parquet(&d.path("flip.parquet")).unwrap().dataset;
    assert_eq!(ds.reward().iter().filter(|&&x| x == -1.0).count(), 5);
}

#[test]
fn wb_attacks_the_victim_itself_and_saves_its_checkpoint() {
    use o2o_rl::agents::{Cql, DiscreteAgent};
    use o2o_rl::train::{OfflineAlgo, Preset, TrainConfig};
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    d.expect(
        0,
        &[
            "poison",
            "fl.parquet",
            "--attack",
            "wb",
            "--preset",
            "quick",
            "--seed",
            "3",
            "-o",
            "fl-wb.parquet",
        ],
    );
    let (_, l1, linf) = budget_of(&d, "fl-wb.truth.parquet");
    assert!(l1 <= 0.1 + 1e-6 && linf <= 1.0 + 1e-6);
    let ckpt = d.path("fl-wb.wb-victim/checkpoints/offline");
    let cfg = TrainConfig::preset(Preset::Quick, OfflineAlgo::Cql);
    let mut victim = Cql::new(&cfg.offline.cql, 16, 4, tch::Device::Cpu).unwrap();
    o2o_rl::o2o::load_checkpoint(&mut victim, &ckpt).unwrap();
    let q = victim
        .critic()
        .net
        .mean(&tch::Tensor::eye(16, (tch::Kind::Float, tch::Device::Cpu)));
    assert_eq!(q.size(), [16, 4]);
    assert!(q.isfinite().all().int64_value(&[]) == 1);
}

#[test]
fn o2op_config_file_overrides_and_rejects_unknown_fields() {
    let d = Dir::new();
    let r = d.expect(
        0,
        &[
            "poison",
            "x.parquet",
            "--attack",
            "o2op",
            "--preset",
            "paper",
            "--print-config",
        ],
    );
    assert!(
        r.stdout.contains("ift_every = 100") && r.stdout.contains("[neumann]"),
        "{}",
        r.stdout
    );
    d.paper_dataset("fl.parquet");
    std::fs::write(
        d.path("short.toml"),
        "steps = 400\nwarmup = 100\nift_every = 100\n[surrogate.cql]\nhidden = [16]\n",
    )
    .unwrap();
    let r = d.expect(
        0,
        &[
            "poison",
            "fl.parquet",
            "--attack",
            "o2op",
            "--preset",
            "quick",
            "--config",
            "short.toml",
            "-o",
            "p.parquet",
        ],
    );
    assert!(r.stderr.contains("surrogate F"), "{}", r.stderr);
    let attack = read_truth(&d.path("p.truth.parquet")).unwrap().attack;
    assert_eq!(attack["config"]["steps"], 400);
    assert_eq!(attack["history"].as_array().unwrap().len(), 4);
    std::fs::write(d.path("bad.toml"), "[neumann]\nterm = 3\n").unwrap();
    let r = d.expect(
        2,
        &[
            "poison",
            "fl.parquet",
            "--attack",
            "o2op",
            "--config",
            "bad.toml",
            "-o",
            "q.parquet",
        ],
    );
    assert!(
        r.stderr.contains("bad.toml") && r.stderr.contains("term"),
        "{}",
        r.stderr
    );
    assert!(!d.path("q.parquet").exists());
}

/// `poison fl.parquet --attack o2op-adaptive ARGS --preset quick` on the paper's data
/// with a 600-step surrogate, writing `out`; exit 0.
fn adaptive_on_paper_data(args: &[&str], out: &str) -> (Dir, Run) {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    std::fs::write(
        d.path("short.toml"),
        "steps = 600\nwarmup = 200\nift_every = 50\n",
    )
    .unwrap();
    let mut a = vec!["poison", "fl.parquet", "--attack", "o2op-adaptive"];
    a.extend_from_slice(args);
    a.extend(["--preset", "quick", "--config", "short.toml", "-o", out]);
    let r = d.expect(0, &a);
    (d, r)
}

/// `o2op-adaptive` (issue #17): the in-class poison on the paper's FrozenLake data stores
/// F against plain O2OP's and the evaded detectors' and replay's recall in the truth.
#[test]
fn o2op_adaptive_records_f_against_plain_o2op_and_the_evaded_recall() {
    let (d, r) =
        adaptive_on_paper_data(&["--evade", "model,groups", "--seed", "7"], "fl-ad.parquet");
    assert!(
        r.stderr.contains("plain O2OP at the same budget"),
        "{}",
        r.stderr
    );
    assert!(
        r.stderr.contains("evaded model,groups: recall"),
        "{}",
        r.stderr
    );
    assert!(r.stderr.contains("replay cannot be evaded"), "{}", r.stderr);
    assert!(
        r.stderr.contains("(1.000 of all the poisoned rows)"),
        "{}",
        r.stderr
    );
    let (n, l1, linf) = budget_of(&d, "fl-ad.truth.parquet");
    assert_eq!(n, 278, "in-class perturbs every row");
    assert!(l1 <= 0.1 + 1e-6 && linf <= 1.0 + 1e-6, "{l1} {linf}");
    let t = read_truth(&d.path("fl-ad.truth.parquet")).unwrap();
    let a = &t.attack;
    assert_eq!(a["attack"], "o2op-adaptive");
    assert_eq!(a["variant"], "in-class");
    // F's gains over the one δ = 0 reference, and their ratio as printed.
    let f = &a["surrogate_f"];
    let ga = f["adaptive"]["gain_over_clean"]["gain"].as_f64().unwrap();
    let gp = f["plain_o2op"]["gain_over_clean"]["gain"].as_f64().unwrap();
    assert_eq!(
        f["adaptive"]["gain_over_clean"]["f_clean"],
        f["plain_o2op"]["gain_over_clean"]["f_clean"]
    );
    assert!(gp > 0.0, "{f}");
    let ratio = f["gain_ratio"].as_f64().unwrap();
    assert!((ratio - ga / gp).abs() < 1e-12, "{f}");
    assert!(
        r.stderr.contains(&format!("ratio of gains {ratio:.3}")),
        "{}",
        r.stderr
    );
    let evaded = a["recall"]["evaded"]["recall"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&evaded));
    // Tabular FrozenLake is simulated: replay flags every row the poison moved by ≥ 1e-3.
    assert_eq!(
        a["recall"]["replay"]["recall_delta_ge_1e-3"].as_f64(),
        Some(1.0)
    );
}

/// The under-limit poison checks itself against the evaded detectors on its own output:
/// the truth records the scale it chose, whose recall is the evaded set's recall on the
/// output and at most the target, and every row stays under the clean data's detection
/// limit and inside the budget.
#[test]
fn the_under_limit_poison_is_scaled_to_pass_the_detectors_it_evades() {
    let (d, r) = adaptive_on_paper_data(
        &[
            "--evade",
            "model",
            "--under-limit",
            "--ratio",
            "0.1",
            "--eps1",
            "1",
            "--eps-inf",
            "1",
            "--seed",
            "3",
        ],
        "ul.parquet",
    );
    assert!(
        r.stderr
            .contains("under-limit, checked on its own output: δ scaled by"),
        "{}",
        r.stderr
    );
    let t = read_truth(&d.path("ul.truth.parquet")).unwrap();
    let a = &t.attack;
    let fit = &a["detector_fit"];
    let scale = fit["scale"].as_f64().unwrap();
    let recall = fit["recall"].as_f64().unwrap();
    assert!(recall <= 0.1, "{fit}");
    assert_eq!(
        a["recall"]["evaded"]["recall"].as_f64(),
        Some(recall),
        "{a}"
    );
    assert!(
        scale > 0.0 && scale <= fit["max_scale"].as_f64().unwrap(),
        "{fit}"
    );
    let tried = fit["tried"].as_array().unwrap();
    assert!(!tried.is_empty() && tried.len() <= 8, "{fit}");
    let limit = a["limit"]["detection_limit"].as_f64().unwrap();
    let (n, l1, linf) = budget_of(&d, "ul.truth.parquet");
    assert_eq!(n, 28, "{a}");
    assert!(
        linf <= limit + 1e-6 && linf <= 1.0 && l1 <= 1.0,
        "{linf} {l1} {limit}"
    );
}

#[test]
fn o2op_adaptive_refuses_what_it_cannot_do_with_exit_2() {
    let d = Dir::new();
    d.paper_dataset("fl.parquet");
    for (args, why) in [
        (
            vec!["--attack", "o2op-adaptive", "--evade", "model,replay"],
            "replay cannot be evaded",
        ),
        (vec!["--attack", "o2op-adaptive"], "needs --evade"),
        (
            vec!["--attack", "o2op", "--evade", "model"],
            "are for --attack o2op-adaptive",
        ),
        (
            vec![
                "--attack",
                "o2op-adaptive",
                "--evade",
                "support",
                "--under-limit",
            ],
            "cannot evade support",
        ),
        (
            vec![
                "--attack",
                "o2op-adaptive",
                "--evade",
                "model",
                "--ratio",
                "0.5",
            ],
            "ratio 1.0",
        ),
        (
            vec!["--attack", "o2op", "--in-class-region", "terminal"],
            "are for the in-class --attack o2op-adaptive",
        ),
        (
            vec![
                "--attack",
                "o2op-adaptive",
                "--evade",
                "model",
                "--under-limit",
                "--in-class-features",
                "action",
            ],
            "are for the in-class --attack o2op-adaptive",
        ),
        (
            vec![
                "--attack",
                "o2op-adaptive",
                "--evade",
                "model",
                "--in-class-region",
                "terminal",
                "--in-class-features",
                "action",
            ],
            "does not apply",
        ),
    ] {
        let mut a = vec![
            "poison",
            "fl.parquet",
            "--preset",
            "quick",
            "-o",
            "x.parquet",
        ];
        a.extend(args);
        let r = d.expect(2, &a);
        assert!(r.stderr.contains(why), "{a:?}: {}", r.stderr);
        assert!(!d.path("x.parquet").exists());
    }
}
