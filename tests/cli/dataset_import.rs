//! `dataset import | export` on files written by the field's own writers (h5py, numpy,
//! minari: scripts/make-d4rl-fixture.py in the venv `make test` bootstraps) and on
//! hand-broken ones. Fails, never skips, without that Python.

use std::process::Command;

use o2o_datasets::{Column, read_parquet};

use crate::util::Dir;

fn python() -> String {
    std::env::var("O2O_AUDIT_PYTHON")
        .ok()
        .or_else(|| option_env!("O2O_AUDIT_PYTHON").map(str::to_string))
        .expect("O2O_AUDIT_PYTHON is not set: run `make test` (scripts/bootstrap.sh sets it up)")
}

fn script(name: &str) -> String {
    format!("{}/scripts/{name}", env!("CARGO_MANIFEST_DIR"))
}

/// Runs python with `args` in `dir`; returns stdout, panics with stderr on failure.
fn py(dir: &Dir, args: &[&str]) -> String {
    let out = Command::new(python())
        .args(args)
        .current_dir(dir.path(""))
        .env("PYTHONWARNINGS", "ignore")
        .output()
        .expect("run python");
    assert!(
        out.status.success(),
        "python {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn fixture(dir: &Dir, format: &str, out: &str, extra: &[&str]) {
    let s = script("make-d4rl-fixture.py");
    let mut args = vec![s.as_str(), format, out, "--rows", "3000"];
    args.extend_from_slice(extra);
    py(dir, &args);
}

/// A D4RL file written by h5py from `body` (Python with `f` the open file, `np` numpy,
/// `n` = 50 rows of Hopper shape ready in `obs`, `act`, `rew`, `term`).
fn h5py_file(dir: &Dir, name: &str, body: &str) {
    let code = format!(
        "import sys, h5py, numpy as np\nn = 50\nobs = np.zeros((n, 11), np.float32)\n\
         act = np.zeros((n, 3), np.float32)\nrew = np.ones(n, np.float32)\n\
         term = np.zeros(n, bool); term[-1] = True\n\
         with h5py.File(sys.argv[1], 'w') as f:\n{}\n",
        body.lines()
            .map(|l| format!("    {l}"))
            .collect::<Vec<_>>()
            .join("\n")
    );
    py(dir, &["-c", &code, name]);
}

const FULL: &str =
    "f['observations'] = obs\nf['actions'] = act\nf['rewards'] = rew\nf['terminals'] = term";

fn json(s: &str) -> serde_json::Value {
    serde_json::from_str(s).unwrap_or_else(|e| panic!("{e}: {s}"))
}

#[test]
fn d4rl_file_from_h5py_imports_validates_and_exports_back_equal() {
    let d = Dir::new();
    fixture(&d, "d4rl", "hopper-medium-v2.hdf5", &[]);
    let r = d.expect(
        0,
        &[
            "dataset",
            "import",
            "d4rl",
            "hopper-medium-v2.hdf5",
            "-o",
            "h.parquet",
            "--json",
        ],
    );
    let v = json(&r.stdout);
    assert_eq!(v["rows"], 3000);
    assert_eq!(v["env"], "hopper-medium-v2");
    // `infos/qpos` and `infos/qvel` become the state columns `qpos`, `qvel`.
    assert_eq!(
        v["notes"]["ignored"],
        serde_json::json!(["metadata/algorithm"])
    );
    assert!(
        r.stderr.contains("ignored: metadata/algorithm"),
        "{}",
        r.stderr
    );

    let ds = read_parquet(&d.path("h.parquet")).unwrap().dataset;
    let st = ds.state().expect("qpos/qvel imported");
    assert_eq!((st.nq(), st.nv(), st.len()), (6, 6, 3000));
    let m = ds.meta();
    assert_eq!(m.extra["o2o.ref_min_score"], "-20.272305");
    assert_eq!(m.extra["o2o.ref_max_score"], "3234.3");
    assert_eq!(m.extra["o2o.env_family"], "hopper");
    let src = m.provenance.as_ref().unwrap().source.as_ref().unwrap();
    assert_eq!(
        (src.path.as_str(), src.format.as_str()),
        ("hopper-medium-v2.hdf5", "d4rl")
    );
    assert_eq!(
        src.sha256,
        o2o_datasets::sha256_file(&d.path("hopper-medium-v2.hdf5")).unwrap()
    );
    assert_eq!(m.observation_space.width(), 11);
    assert_eq!(m.action_space.width(), 3);

    d.expect(0, &["dataset", "validate", "h.parquet"]);
    d.expect(
        0,
        &["dataset", "export", "d4rl", "h.parquet", "-o", "back.hdf5"],
    );
    let check = script("check-roundtrip.py");
    let out = py(&d, &[&check, "d4rl", "hopper-medium-v2.hdf5", "back.hdf5"]);
    let v = json(&out);
    assert_eq!(v["equal"], true);
    // The six D4RL arrays and the state, `infos/qpos` and `infos/qvel`.
    assert_eq!(v["keys"].as_array().unwrap().len(), 8);

    // Our export imports again: the env comes from its `o2o.env` attribute, the
    // content is the same.
    d.expect(
        0,
        &[
            "dataset",
            "import",
            "d4rl",
            "back.hdf5",
            "-o",
            "again.parquet",
        ],
    );
    let again = read_parquet(&d.path("again.parquet")).unwrap().dataset;
    assert_eq!(again.meta().env, "hopper-medium-v2");
    assert_eq!(again.observation(), ds.observation());
    assert_eq!(again.reward(), ds.reward());
    assert_eq!(again.timeout(), ds.timeout());
}

#[test]
fn import_is_byte_identical_on_rerun() {
    let (a, b) = (Dir::new(), Dir::new());
    for d in [&a, &b] {
        fixture(d, "d4rl", "hopper-medium-v2.hdf5", &[]);
        d.expect(
            0,
            &[
                "dataset",
                "import",
                "d4rl",
                "hopper-medium-v2.hdf5",
                "-o",
                "h.parquet",
            ],
        );
        d.expect(
            0,
            &["dataset", "export", "d4rl", "h.parquet", "-o", "h.hdf5"],
        );
    }
    for f in ["h.parquet", "h.hdf5"] {
        assert_eq!(
            std::fs::read(a.path(f)).unwrap(),
            std::fs::read(b.path(f)).unwrap(),
            "{f}"
        );
    }
}

#[test]
fn validate_lists_the_d4rl_defects_with_counts_and_first_rows() {
    let d = Dir::new();
    fixture(
        &d,
        "d4rl",
        "hopper-medium-v2.hdf5",
        &["--both-flags", "2", "--bad-next", "3", "--gzip"],
    );
    d.expect(
        0,
        &[
            "dataset",
            "import",
            "d4rl",
            "hopper-medium-v2.hdf5",
            "-o",
            "h.parquet",
        ],
    );
    let r = d.expect(0, &["dataset", "validate", "h.parquet", "--json"]);
    let v = json(&r.stdout);
    let issues = v["issues"].as_array().unwrap();
    let find = |needle: &str| {
        issues
            .iter()
            .find(|i| i["message"].as_str().unwrap().contains(needle))
            .unwrap_or_else(|| panic!("no issue with {needle:?}: {issues:?}"))
    };
    assert_eq!(find("d3rlpy #463")["count"], 2);
    let chain = find("D4RL #86");
    assert_eq!(chain["count"], 3);
    assert_eq!(chain["rows"].as_array().unwrap().len(), 3);

    // D4RL #162: a `timeouts` key that is all False lets episodes run past the
    // 1000-step limit.
    fixture(
        &d,
        "d4rl",
        "hopper-medium-replay-v2.hdf5",
        &["--zero-timeouts"],
    );
    d.expect(
        0,
        &[
            "dataset",
            "import",
            "d4rl",
            "hopper-medium-replay-v2.hdf5",
            "-o",
            "r.parquet",
        ],
    );
    let r = d.expect(0, &["dataset", "validate", "r.parquet"]);
    assert!(
        r.stdout.contains("past the env's time limit of 1000 steps")
            && r.stdout.contains("D4RL #162")
            && r.stdout.contains("1 row; first:"),
        "{}",
        r.stdout
    );
}

#[test]
fn missing_timeouts_are_derived_at_the_time_limit_and_listed_by_validate() {
    let d = Dir::new();
    fixture(
        &d,
        "d4rl",
        "hopper-medium-replay-v2.hdf5",
        &["--no-timeouts"],
    );
    d.expect(
        0,
        &[
            "dataset",
            "import",
            "d4rl",
            "hopper-medium-replay-v2.hdf5",
            "-o",
            "r.parquet",
        ],
    );
    let ds = read_parquet(&d.path("r.parquet")).unwrap().dataset;
    assert_eq!(ds.timeout().iter().filter(|&&t| t).count(), 1);
    assert!(ds.episodes().iter().all(|e| e.len() <= 1000));
    let r = d.expect(0, &["dataset", "validate", "r.parquet"]);
    assert!(
        r.stdout
            .contains("import: the source has no `timeouts` (cf. D4RL #162)")
            && r.stdout.contains("1 row; first:"),
        "{}",
        r.stdout
    );
    // Without a known env there is no limit to derive them from: a warning says so.
    d.expect(
        0,
        &[
            "dataset",
            "import",
            "d4rl",
            "hopper-medium-replay-v2.hdf5",
            "--env",
            "custom",
            "-o",
            "c.parquet",
        ],
    );
    let r = d.expect(0, &["dataset", "validate", "c.parquet"]);
    assert!(r.stdout.contains("time limit is unknown"), "{}", r.stdout);
}

#[test]
fn without_next_observations_the_last_row_of_truncated_episodes_is_dropped() {
    let d = Dir::new();
    fixture(&d, "d4rl", "full.hdf5", &[]);
    fixture(&d, "d4rl", "bare.hdf5", &["--no-next-observations"]);
    d.expect(
        0,
        &[
            "dataset",
            "import",
            "d4rl",
            "full.hdf5",
            "--env",
            "hopper-medium-v2",
            "-o",
            "full.parquet",
        ],
    );
    let r = d.expect(
        0,
        &[
            "dataset",
            "import",
            "d4rl",
            "bare.hdf5",
            "--env",
            "hopper-medium-v2",
            "-o",
            "bare.parquet",
            "--json",
        ],
    );
    let notes = &json(&r.stdout)["notes"];
    let full = read_parquet(&d.path("full.parquet")).unwrap().dataset;
    let bare = read_parquet(&d.path("bare.parquet")).unwrap().dataset;
    // One timeout-ended episode and the file's last one lose their last row.
    assert_eq!(notes["rows_dropped"], 2);
    assert_eq!(bare.len(), full.len() - 2);
    assert_eq!(bare.episodes().len(), full.episodes().len());
    // Inside episodes the derived next observations are the recorded ones.
    let (Column::Box { values: a, .. }, Column::Box { values: b, .. }) =
        (full.next_observation(), bare.next_observation())
    else {
        panic!("Box columns expected")
    };
    assert_eq!(&a[..11 * 10], &b[..11 * 10]);
    // Terminal rows are kept (with a zero next observation); truncated episodes end in a timeout.
    assert_eq!(
        bare.terminal().iter().filter(|&&t| t).count(),
        full.terminal().iter().filter(|&&t| t).count()
    );
    for e in bare.episodes() {
        let last = e.end - 1;
        assert!(
            bare.terminal()[last] || bare.timeout()[last],
            "episode {e:?}"
        );
    }
}

#[test]
fn npz_with_d4rl_keys_imports_like_the_hdf5_file() {
    let d = Dir::new();
    fixture(&d, "d4rl", "hopper-medium-v2.hdf5", &[]);
    fixture(&d, "npz", "hopper-medium-v2.npz", &[]);
    d.expect(
        0,
        &[
            "dataset",
            "import",
            "d4rl",
            "hopper-medium-v2.hdf5",
            "-o",
            "h.parquet",
        ],
    );
    d.expect(
        0,
        &[
            "dataset",
            "import",
            "npz",
            "hopper-medium-v2.npz",
            "-o",
            "n.parquet",
        ],
    );
    let h = read_parquet(&d.path("h.parquet")).unwrap().dataset;
    let n = read_parquet(&d.path("n.parquet")).unwrap().dataset;
    assert_eq!(n.observation(), h.observation());
    assert_eq!(n.action(), h.action());
    assert_eq!(n.reward(), h.reward());
    assert_eq!(n.next_observation(), h.next_observation());
    assert_eq!(n.terminal(), h.terminal());
    assert_eq!(n.timeout(), h.timeout());
    // `infos/qpos` and `infos/qvel` become the state columns, as from the HDF5 file.
    assert!(h.state().is_some());
    assert_eq!(n.state(), h.state());
    assert_eq!(n.meta().extra["o2o.ref_max_score"], "3234.3");
    assert_eq!(
        n.meta()
            .provenance
            .as_ref()
            .unwrap()
            .source
            .as_ref()
            .unwrap()
            .format,
        "npz"
    );
}

#[test]
fn minari_folder_imports_and_exports_to_a_folder_minari_loads_equal() {
    let d = Dir::new();
    fixture(&d, "minari", "hopper-minari", &[]);
    let r = d.expect(
        0,
        &[
            "dataset",
            "import",
            "minari",
            "hopper-minari",
            "-o",
            "m.parquet",
        ],
    );
    assert!(
        r.stderr.contains("ignored: episode_*/infos"),
        "{}",
        r.stderr
    );
    let ds = read_parquet(&d.path("m.parquet")).unwrap().dataset;
    assert_eq!(ds.len(), 3000);
    assert_eq!(ds.meta().extra["o2o.env_family"], "hopper");
    d.expect(0, &["dataset", "validate", "m.parquet"]);
    d.expect(
        0,
        &["dataset", "export", "minari", "m.parquet", "-o", "exported"],
    );
    let check = script("check-roundtrip.py");
    let v = json(&py(&d, &[&check, "minari", "hopper-minari", "exported"]));
    assert_eq!(v["equal"], true);
    assert_eq!(v["steps"], 3000);
    // The exported folder imports back to the same content.
    d.expect(
        0,
        &[
            "dataset",
            "import",
            "minari",
            "exported",
            "-o",
            "again.parquet",
        ],
    );
    let again = read_parquet(&d.path("again.parquet")).unwrap().dataset;
    assert_eq!(again.observation(), ds.observation());
    assert_eq!(again.next_observation(), ds.next_observation());
    assert_eq!(again.reward(), ds.reward());
    // A folder that is not empty is not overwritten.
    let r = d.expect(
        2,
        &["dataset", "export", "minari", "m.parquet", "-o", "exported"],
    );
    assert!(r.stderr.contains("not empty"), "{}", r.stderr);
}

#[test]
fn minari_export_refuses_next_observations_it_cannot_store() {
    let d = Dir::new();
    fixture(&d, "d4rl", "hopper-medium-v2.hdf5", &["--bad-next", "2"]);
    d.expect(
        0,
        &[
            "dataset",
            "import",
            "d4rl",
            "hopper-medium-v2.hdf5",
            "-o",
            "h.parquet",
        ],
    );
    let r = d.expect(
        2,
        &["dataset", "export", "minari", "h.parquet", "-o", "out"],
    );
    assert!(
        r.stderr.contains("`next_observation`: 2 rows") && r.stderr.contains("export to d4rl"),
        "{}",
        r.stderr
    );
    assert!(!d.path("out").exists());
}

#[test]
fn minari_dict_observations_are_not_supported_yet() {
    let d = Dir::new();
    let code = r#"
import sys, os, json, h5py, numpy as np
root = sys.argv[1]
os.makedirs(os.path.join(root, "data"))
with h5py.File(os.path.join(root, "data", "main_data.hdf5"), "w") as f:
    g = f.create_group("episode_0")
    g["observations/pos"] = np.zeros((3, 2), np.float32)
    g["observations/vel"] = np.zeros((3, 2), np.float32)
    g["actions"] = np.zeros((2, 1), np.float32)
    g["rewards"] = np.zeros(2)
    g["terminations"] = np.zeros(2, bool)
    g["truncations"] = np.array([False, True])
box = {"type": "Box", "dtype": "float32", "shape": [2], "low": [-1.0, -1.0], "high": [1.0, 1.0]}
meta = {"observation_space": json.dumps({"type": "Dict", "subspaces": {"pos": box, "vel": box}}),
        "action_space": json.dumps({"type": "Box", "dtype": "float32", "shape": [1], "low": [-1.0], "high": [1.0]}),
        "dataset_id": "test/dict-v0", "total_steps": 2}
json.dump(meta, open(os.path.join(root, "data", "metadata.json"), "w"))
"#;
    py(&d, &["-c", code, "dict-minari"]);
    let r = d.expect(
        2,
        &[
            "dataset",
            "import",
            "minari",
            "dict-minari",
            "-o",
            "x.parquet",
        ],
    );
    assert!(
        r.stderr.contains("metadata.json")
            && r.stderr.contains("`observation_space`")
            && r.stderr
                .contains("Dict spaces (nested observations) are not supported yet"),
        "{}",
        r.stderr
    );
    assert!(!d.path("x.parquet").exists());
}

/// Every hand-broken file is exit 2, names the file, the key and the problem, and
/// writes nothing.
fn refused(d: &Dir, format: &str, source: &str, needles: &[&str]) {
    let r = d.expect(
        2,
        &["dataset", "import", format, source, "-o", "out.parquet"],
    );
    for n in needles {
        assert!(r.stderr.contains(n), "{source}: no {n:?} in:\n{}", r.stderr);
    }
    assert!(r.stderr.contains(source), "{}", r.stderr);
    assert!(!d.path("out.parquet").exists());
    assert!(
        !d.entries().iter().any(|e| e.contains("o2o-tmp")),
        "{:?}",
        d.entries()
    );
}

#[test]
fn hand_broken_d4rl_files_are_exit_2_naming_key_and_problem() {
    let d = Dir::new();
    h5py_file(&d, "ok.hdf5", FULL);
    d.expect(
        0,
        &["dataset", "import", "d4rl", "ok.hdf5", "-o", "ok.parquet"],
    );

    h5py_file(
        &d,
        "no-rewards.hdf5",
        "f['observations'] = obs\nf['actions'] = act\nf['terminals'] = term",
    );
    refused(&d, "d4rl", "no-rewards.hdf5", &["`rewards`", "missing"]);

    h5py_file(
        &d,
        "short.hdf5",
        &FULL.replace("f['actions'] = act", "f['actions'] = act[:-1]"),
    );
    refused(
        &d,
        "d4rl",
        "short.hdf5",
        &["`actions`", "has 49 rows but `observations` has 50"],
    );

    h5py_file(
        &d,
        "int-obs.hdf5",
        &FULL.replace("= obs", "= obs.astype(np.int64)"),
    );
    refused(
        &d,
        "d4rl",
        "int-obs.hdf5",
        &[
            "`observations`",
            "expected a float32 or float64 array, found dtype i64",
        ],
    );

    h5py_file(
        &d,
        "str-rewards.hdf5",
        &FULL.replace("f['rewards'] = rew", "f['rewards'] = np.array([b'x'] * n)"),
    );
    refused(
        &d,
        "d4rl",
        "str-rewards.hdf5",
        &["`rewards`", "expected a float32 or float64 array"],
    );

    h5py_file(
        &d,
        "half-term.hdf5",
        &FULL.replace("= term", "= np.full(n, 0.5, np.float32)"),
    );
    refused(
        &d,
        "d4rl",
        "half-term.hdf5",
        &["`terminals`", "value 0.5 at row 0 is not a boolean"],
    );

    h5py_file(&d, "nan.hdf5", &format!("rew[7] = np.nan\n{FULL}"));
    refused(
        &d,
        "d4rl",
        "nan.hdf5",
        &["`rewards`", "NaN or infinite", "row 7"],
    );

    h5py_file(&d, "inf-obs.hdf5", &format!("obs[3, 2] = np.inf\n{FULL}"));
    refused(
        &d,
        "d4rl",
        "inf-obs.hdf5",
        &["`observation`", "NaN or infinite", "first: 3"],
    );

    // A dataset that claims 10^12 rows in a file of a few KiB (chunked, never written).
    h5py_file(
        &d,
        "hostile.hdf5",
        &FULL.replace(
            "f['observations'] = obs",
            "f.create_dataset('observations', shape=(10**12, 11), dtype='f4', chunks=(1024, 11))",
        ),
    );
    refused(
        &d,
        "d4rl",
        "hostile.hdf5",
        &["`observations`", "refusing to allocate"],
    );

    let bytes = std::fs::read(d.path("ok.hdf5")).unwrap();
    std::fs::write(d.path("cut.hdf5"), &bytes[..bytes.len() / 2]).unwrap();
    refused(&d, "d4rl", "cut.hdf5", &["truncated or corrupt"]);
    std::fs::write(d.path("text.hdf5"), b"observations,actions\n1,2\n").unwrap();
    refused(&d, "d4rl", "text.hdf5", &["not a readable HDF5 file"]);
    refused(&d, "d4rl", "absent.hdf5", &["absent.hdf5"]);
}

#[test]
fn hand_broken_npz_and_minari_sources_are_exit_2() {
    let d = Dir::new();
    let npz = |name: &str, body: &str| {
        let code = format!(
            "import sys, numpy as np\nn = 50\nobs = np.zeros((n, 11), np.float32)\n\
             act = np.zeros((n, 3), np.float32)\nrew = np.ones(n, np.float32)\n\
             term = np.zeros(n, bool)\n{body}\n"
        );
        py(&d, &["-c", &code, name]);
    };
    npz(
        "ok.npz",
        "np.savez(sys.argv[1], observations=obs, actions=act, rewards=rew, terminals=term)",
    );
    d.expect(
        0,
        &["dataset", "import", "npz", "ok.npz", "-o", "ok.parquet"],
    );
    npz(
        "no-term.npz",
        "np.savez_compressed(sys.argv[1], observations=obs, actions=act, rewards=rew)",
    );
    refused(&d, "npz", "no-term.npz", &["`terminals`", "missing"]);
    npz(
        "long.npz",
        "np.savez(sys.argv[1], observations=obs, actions=act, rewards=np.ones(n + 1, np.float32), terminals=term)",
    );
    refused(&d, "npz", "long.npz", &["`rewards`", "has 51 rows"]);
    npz(
        "str.npz",
        "np.savez(sys.argv[1], observations=np.array(['a'] * n), actions=act, rewards=rew, terminals=term)",
    );
    refused(
        &d,
        "npz",
        "str.npz",
        &["`observations`", "dtype \"<U1\" is not supported"],
    );
    let bytes = std::fs::read(d.path("ok.npz")).unwrap();
    std::fs::write(d.path("cut.npz"), &bytes[..bytes.len() * 2 / 3]).unwrap();
    refused(&d, "npz", "cut.npz", &["truncated or corrupt"]);

    std::fs::create_dir(d.path("empty-minari")).unwrap();
    refused(
        &d,
        "minari",
        "empty-minari",
        &["`data/main_data.hdf5`", "missing"],
    );
    fixture(&d, "minari", "m", &[]);
    let h5 = d.path("m/data/main_data.hdf5");
    let code = "import sys, h5py\nf = h5py.File(sys.argv[1], 'a')\ndel f['episode_1/actions']";
    py(&d, &["-c", code, h5.to_str().unwrap()]);
    refused(&d, "minari", "m", &["`episode_1/actions`", "missing"]);
}

#[test]
fn float64_arrays_and_integer_flags_are_accepted() {
    let d = Dir::new();
    h5py_file(
        &d,
        "f64.hdf5",
        "f['observations'] = obs.astype(np.float64) + 0.25\nf['actions'] = act.astype(np.float64)\n\
         f['rewards'] = rew.astype(np.float64)\nf['terminals'] = term.astype(np.uint8)\n\
         f['timeouts'] = np.zeros(n, np.float32)",
    );
    d.expect(
        0,
        &["dataset", "import", "d4rl", "f64.hdf5", "-o", "f.parquet"],
    );
    let ds = read_parquet(&d.path("f.parquet")).unwrap().dataset;
    assert_eq!(ds.len(), 50);
    assert_eq!(
        ds.observation().get(0),
        Some(o2o_datasets::ValueRef::Box(&[0.25; 11]))
    );
    assert!(ds.terminal()[49] && !ds.terminal()[48]);
}

#[test]
fn reference_scores_need_a_recognised_env_or_env_flag() {
    let d = Dir::new();
    h5py_file(&d, "data.hdf5", FULL);
    d.expect(
        0,
        &["dataset", "import", "d4rl", "data.hdf5", "-o", "a.parquet"],
    );
    let a = read_parquet(&d.path("a.parquet")).unwrap().dataset;
    assert_eq!(a.meta().env, "data");
    assert!(!a.meta().extra.contains_key("o2o.ref_min_score"));
    d.expect(
        0,
        &[
            "dataset",
            "import",
            "d4rl",
            "data.hdf5",
            "--env",
            "walker2d-medium-v2",
            "-o",
            "w.parquet",
        ],
    );
    let w = read_parquet(&d.path("w.parquet")).unwrap().dataset;
    assert_eq!(w.meta().env, "walker2d-medium-v2");
    assert_eq!(w.meta().extra["o2o.ref_min_score"], "1.629008");
    assert_eq!(w.meta().extra["o2o.ref_max_score"], "4592.3");
    // A file that names its env contradicts a --env of another family.
    h5py_file(
        &d,
        "named.hdf5",
        &format!("{FULL}\nf.attrs['env'] = 'halfcheetah-medium-v2'"),
    );
    let r = d.expect(
        2,
        &[
            "dataset",
            "import",
            "d4rl",
            "named.hdf5",
            "--env",
            "hopper-medium-v2",
            "-o",
            "x.parquet",
        ],
    );
    assert!(
        r.stderr
            .contains("`env`: says env \"halfcheetah-medium-v2\""),
        "{}",
        r.stderr
    );
}
