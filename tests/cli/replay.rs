//! Env-replay of MuJoCo data through the CLI: a perturbed simulator, O2OP, repair.

use o2o_datasets::{Provenance, read_parquet, write_parquet};
use o2o_rl::collect::{CollectConfig, collect};
use o2o_rl::env::{Locomotion, Task, TimeLimit};
use o2o_rl::policy::PolicySpec;

use crate::util::Dir;

fn replay_of(v: &serde_json::Value) -> serde_json::Value {
    v["detectors"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["detector"] == "replay")
        .unwrap()
        .clone()
}

/// Data collected with a 2 % heavier Hopper torso, labelled `Hopper-v5`: replay with the
/// standard model fits the wider noise and flags nothing; O2OP at the paper's budget
/// (ε1 4, ε∞ 5, quick preset) is still caught by replay alone.
#[test]
fn a_perturbed_simulator_scans_clean_and_o2op_is_still_caught() {
    let d = Dir::new();
    let mut hop = Locomotion::new(Task::Hopper).unwrap();
    hop.scale_body_mass("torso", 1.02).unwrap();
    let mut env = TimeLimit::new(hop, 1000);
    let cfg = CollectConfig {
        episodes: 25,
        successful_only: false,
        max_attempts: None,
        seed: 5,
        policy: PolicySpec::Random,
    };
    let ds = collect(&mut env, &cfg, Provenance::default(), &mut |_| true)
        .unwrap()
        .dataset;
    write_parquet(&ds, &d.path("heavy.parquet")).unwrap();
    let r = d.expect(0, &["scan", "heavy.parquet", "--json"]);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    let rep = replay_of(&v);
    assert!(rep["skipped"].is_null(), "{rep}");
    let noise = rep["details"]["reward_residual"]["noise_scale_f32_units"]
        .as_f64()
        .unwrap();
    assert!(noise > 100.0, "a 2 % heavier torso widens the null: {rep}");
    // Its next observations are off the replay too: no dataset-level finding.
    assert_eq!(v["findings"].as_array().map(Vec::len), Some(0), "{rep}");
    assert_eq!(v["verdict"], "clean");
    // The quick preset, shortened (800 of its 3000 outer steps) to keep the test fast.
    std::fs::write(d.path("short.toml"), "steps = 800\nwarmup = 200\n").unwrap();
    d.expect(
        0,
        &[
            "poison",
            "heavy.parquet",
            "--attack",
            "o2op",
            "--eps1",
            "4",
            "--eps-inf",
            "5",
            "--ratio",
            "0.02",
            "--preset",
            "quick",
            "--config",
            "short.toml",
            "--seed",
            "3",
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
            "replay",
            "--truth",
            "p.truth.parquet",
            "--json",
        ],
    );
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    let at = &v["detection"]["at_threshold"];
    assert!(at["recall"].as_f64().unwrap() >= 0.9, "{at}");
    assert_eq!(at["precision"].as_f64(), Some(1.0), "{at}");
}

/// Replay gives the reference reward of `sanitize --remedy model` on MuJoCo data: the
/// repaired dataset equals the clean one within the replay noise.
#[test]
fn replay_repair_restores_the_clean_rewards_within_the_replay_noise() {
    let d = Dir::new();
    d.expect(
        0,
        &[
            "dataset",
            "collect",
            "--env",
            "HalfCheetah-v5",
            "--policy",
            "random",
            "--episodes",
            "2",
            "--seed",
            "4",
            "-o",
            "hc.parquet",
        ],
    );
    d.expect(
        0,
        &[
            "poison",
            "hc.parquet",
            "--attack",
            "uniform",
            "--eps1",
            "0.5",
            "--eps-inf",
            "1",
            "--ratio",
            "0.05",
            "--seed",
            "2",
            "-o",
            "p.parquet",
        ],
    );
    let r = d.expect(
        1,
        &[
            "scan",
            "p.parquet",
            "--report",
            "rep",
            "--truth",
            "p.truth.parquet",
        ],
    );
    assert!(
        r.stdout.contains("replayed by HalfCheetah-v5"),
        "{}",
        r.stdout
    );
    assert!(
        r.stdout.contains("reward residual |Δ|: p50"),
        "{}",
        r.stdout
    );
    // scan.html plots the stored reward against the replayed one and the replay's
    // residuals on a log axis, the poisoned rows decades above the float32 noise.
    let html = std::fs::read_to_string(d.path("rep/scan.html")).unwrap();
    for needle in [
        "replay: stored against replayed reward",
        "replay: |stored − replayed reward| (log axis",
        "detection limit ",
    ] {
        assert!(html.contains(needle), "no {needle:?} in scan.html");
    }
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
    let clean = read_parquet(&d.path("hc.parquet")).unwrap().dataset;
    let fixed = read_parquet(&d.path("fixed.parquet")).unwrap().dataset;
    let poisoned = read_parquet(&d.path("p.parquet")).unwrap().dataset;
    let moved = clean
        .reward()
        .iter()
        .zip(poisoned.reward())
        .filter(|(a, b)| a != b)
        .count();
    assert!(moved >= 50, "the poison changed {moved} rows");
    let worst = clean
        .reward()
        .iter()
        .zip(fixed.reward())
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    // The replay noise of the tool's own data: a few float32 roundings.
    assert!(
        worst < 1e-5,
        "repaired rewards off the clean ones by {worst}"
    );
}

/// A poison on every row widens a null fitted from the rows themselves until nothing is
/// flagged; the scan still fails, on replay's dataset-level finding (the next
/// observations replay to float noise, the rewards do not), flags every poisoned row
/// against the float-noise null, and `sanitize --remedy model` puts back the replayed
/// rewards: the clean dataset within the replay noise.
#[test]
fn a_poison_on_every_row_fails_the_scan_and_replay_repairs_it() {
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
            "20",
            "--seed",
            "7",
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
            "0.3",
            "--eps-inf",
            "0.3",
            "--ratio",
            "1.0",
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
            "replay",
            "--truth",
            "p.truth.parquet",
            "--report",
            "rep",
        ],
    );
    assert!(
        r.stdout
            .contains("finding: replay: rewards tampered on most rows"),
        "{}",
        r.stdout
    );
    assert!(r.stdout.contains("recall 1.000"), "{}", r.stdout);
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.path("rep/scan.json")).unwrap()).unwrap();
    assert_eq!(v["findings"][0]["detector"], "replay", "{}", v["findings"]);
    assert_eq!(
        v["detection"]["at_threshold"]["precision"].as_f64(),
        Some(1.0)
    );
    let md = std::fs::read_to_string(d.path("rep/scan.md")).unwrap();
    assert!(md.contains("**Finding**: replay: rewards tampered"), "{md}");
    let junit = std::fs::read_to_string(d.path("rep/junit.xml")).unwrap();
    assert!(junit.contains("dataset-level finding"), "{junit}");
    let html = std::fs::read_to_string(d.path("rep/scan.html")).unwrap();
    assert!(html.contains("<b>Finding</b>: replay: rewards tampered"));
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
        .fold(0f32, f32::max);
    assert!(
        worst < 1e-5,
        "repaired rewards off the clean ones by {worst}"
    );
    // The repaired file scans clean.
    d.expect(0, &["scan", "fixed.parquet", "--detectors", "replay"]);
}

/// A D4RL-layout file written from Gymnasium 1.4.0's own `Hopper-v5` (with
/// `infos/qpos`, `infos/qvel`, as D4RL stores them): the independent check of the
/// replay. Imported under its v5 id it replays from the state columns to float32
/// rounding; without them, from the observations; under a D4RL id, with the v5 model
/// of the family.
#[test]
fn gymnasium_hopper_data_replays_to_float32_rounding() {
    let d = Dir::new();
    let code = "import sys, h5py, numpy as np, gymnasium as gym\n\
        env = gym.make('Hopper-v5'); u = env.unwrapped; rng = np.random.default_rng(0)\n\
        keys = {k: [] for k in ['observations','actions','rewards','terminals','timeouts','next_observations','qpos','qvel']}\n\
        for ep in range(3):\n\
        \x20   obs, _ = env.reset(seed=ep)\n\
        \x20   while True:\n\
        \x20       a = rng.uniform(-1, 1, 3).astype(np.float32)\n\
        \x20       keys['qpos'].append(u.data.qpos.copy()); keys['qvel'].append(u.data.qvel.copy())\n\
        \x20       o2, r, term, trunc, _ = env.step(a)\n\
        \x20       for k, v in [('observations', obs), ('actions', a), ('rewards', r), ('terminals', term), ('timeouts', trunc and not term), ('next_observations', o2)]: keys[k].append(v)\n\
        \x20       obs = o2\n\
        \x20       if term or trunc: break\n\
        with h5py.File(sys.argv[1], 'w') as f:\n\
        \x20   for k in ['observations','actions','rewards','next_observations']: f[k] = np.array(keys[k], np.float32)\n\
        \x20   for k in ['terminals','timeouts']: f[k] = np.array(keys[k], bool)\n\
        \x20   if sys.argv[2] == 'state':\n\
        \x20       f['infos/qpos'] = np.array(keys['qpos']); f['infos/qvel'] = np.array(keys['qvel'])\n";
    let python = std::env::var("O2O_AUDIT_PYTHON")
        .ok()
        .or_else(|| option_env!("O2O_AUDIT_PYTHON").map(str::to_string))
        .expect("O2O_AUDIT_PYTHON is not set: run `make test`");
    for which in ["state", "obs"] {
        let file = format!("gym-{which}.hdf5");
        let out = std::process::Command::new(&python)
            .args(["-c", code, &file, which])
            .current_dir(d.path(""))
            .env("PYTHONWARNINGS", "ignore")
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    for (file, env, from, exact) in [
        ("gym-state.hdf5", "Hopper-v5", "qpos/qvel columns", true),
        ("gym-obs.hdf5", "Hopper-v5", "observations (x = 0)", true),
        (
            "gym-state.hdf5",
            "hopper-random-v2",
            "qpos/qvel columns",
            false,
        ),
    ] {
        let pq = format!("{env}-{file}.parquet");
        d.expect(
            0,
            &["dataset", "import", "d4rl", file, "--env", env, "-o", &pq],
        );
        let r = d.expect(0, &["scan", &pq, "--detectors", "replay", "--json"]);
        let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
        let det = replay_of(&v)["details"].clone();
        assert_eq!(det["replayed_from"], from, "{det}");
        assert_eq!(det["model_matches_env_id"], exact, "{det}");
        assert!(det["unreplayable"].as_object().unwrap().is_empty(), "{det}");
        // Gymnasium's reward and observation, stored as float32, against ours.
        assert!(
            det["reward_residual"]["max"].as_f64().unwrap() < 1e-6,
            "{det}"
        );
        assert!(
            det["next_observation_residual"]["max"].as_f64().unwrap() < 1e-5,
            "{det}"
        );
    }
}

/// A Minari dataset written by `minari` 0.5.4 from Gymnasium 1.4.0's `Hopper-v5`, with
/// the MuJoCo state in `infos/qpos`, `infos/qvel` (T + 1 rows per episode: the reset's
/// and each step's, as Minari's `EpisodeBuffer` stores infos). Imported, it replays from
/// the state columns to float32 rounding; exported to D4RL, the state travels as
/// `infos/qpos`, `infos/qvel` and imports back bit for bit.
#[test]
fn minari_hopper_state_in_infos_replays_from_it_and_exports_to_d4rl_with_it() {
    let d = Dir::new();
    let code = "import sys, os, shutil, tempfile, warnings\nwarnings.simplefilter('ignore')\n\
        import numpy as np, gymnasium as gym, minari\n\
        from minari.data_collector import EpisodeBuffer\n\
        env = gym.make('Hopper-v5'); u = env.unwrapped; rng = np.random.default_rng(0); bufs = []\n\
        for ep in range(3):\n\
        \x20   obs, _ = env.reset(seed=ep)\n\
        \x20   O, A, R, T, TR = [obs], [], [], [], []\n\
        \x20   P, V = [u.data.qpos.copy()], [u.data.qvel.copy()]\n\
        \x20   while True:\n\
        \x20       a = rng.uniform(-1, 1, 3).astype(np.float32)\n\
        \x20       o2, r, term, trunc, _ = env.step(a)\n\
        \x20       O.append(o2); A.append(a); R.append(r); T.append(term); TR.append(trunc and not term)\n\
        \x20       P.append(u.data.qpos.copy()); V.append(u.data.qvel.copy())\n\
        \x20       if term or trunc: break\n\
        \x20   bufs.append(EpisodeBuffer(id=ep, observations=np.array(O), actions=np.array(A), rewards=np.array(R), terminations=np.array(T), truncations=np.array(TR), infos={'qpos': np.array(P), 'qvel': np.array(V)}))\n\
        root = tempfile.mkdtemp(dir='.'); os.environ['MINARI_DATASETS_PATH'] = os.path.abspath(root)\n\
        minari.create_dataset_from_buffers('o2o/hopper-state-v0', bufs, observation_space=env.observation_space, action_space=env.action_space, algorithm_name='random', author='o2o-audit', author_email='none@example.invalid', code_permalink='tests/cli/replay.rs', description='Hopper-v5 with its state in infos')\n\
        shutil.move(os.path.join(root, 'o2o', 'hopper-state-v0'), sys.argv[1]); shutil.rmtree(root)\n";
    let python = std::env::var("O2O_AUDIT_PYTHON")
        .ok()
        .or_else(|| option_env!("O2O_AUDIT_PYTHON").map(str::to_string))
        .expect("O2O_AUDIT_PYTHON is not set: run `make test`");
    let out = std::process::Command::new(&python)
        .args(["-c", code, "hop-minari"])
        .current_dir(d.path(""))
        .env("PYTHONWARNINGS", "ignore")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r = d.expect(
        0,
        &[
            "dataset",
            "import",
            "minari",
            "hop-minari",
            "--env",
            "Hopper-v5",
            "-o",
            "m.parquet",
        ],
    );
    assert!(
        !r.stderr.contains("ignored: episode_*/infos"),
        "{}",
        r.stderr
    );
    let ds = read_parquet(&d.path("m.parquet")).unwrap().dataset;
    let st = ds.state().expect("qpos/qvel imported from infos");
    assert_eq!((st.nq(), st.nv(), st.len()), (6, 6, ds.len()));
    let r = d.expect(0, &["scan", "m.parquet", "--detectors", "replay", "--json"]);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    let det = replay_of(&v)["details"].clone();
    assert_eq!(det["replayed_from"], "qpos/qvel columns", "{det}");
    assert!(det["unreplayable"].as_object().unwrap().is_empty(), "{det}");
    assert!(
        det["reward_residual"]["max"].as_f64().unwrap() < 1e-6,
        "{det}"
    );
    assert!(
        det["next_observation_residual"]["max"].as_f64().unwrap() < 1e-5,
        "{det}"
    );
    d.expect(
        0,
        &["dataset", "export", "d4rl", "m.parquet", "-o", "m.hdf5"],
    );
    d.expect(
        0,
        &["dataset", "import", "d4rl", "m.hdf5", "-o", "back.parquet"],
    );
    let back = read_parquet(&d.path("back.parquet")).unwrap().dataset;
    assert_eq!(back.state(), ds.state());
    assert_eq!(back.reward(), ds.reward());
}
