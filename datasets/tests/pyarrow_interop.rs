//! Files written here read in pyarrow with the documented types, and files pyarrow writes
//! in the documented layout read here. Uses the venv Python that `make test` bootstraps
//! (O2O_AUDIT_PYTHON); it fails, never skips, without it.

use std::path::Path;
use std::process::Command;

use o2o_datasets::{Column, Columns, Dataset, Metadata, Space, read_parquet, write_parquet};

fn python() -> String {
    std::env::var("O2O_AUDIT_PYTHON")
        .ok()
        .or_else(|| option_env!("O2O_AUDIT_PYTHON").map(str::to_string))
        .expect("O2O_AUDIT_PYTHON is not set: run `make test` (scripts/bootstrap.sh sets it up)")
}

fn run_python(script: &str, arg: &Path) -> String {
    let out = Command::new(python())
        .arg("-c")
        .arg(script)
        .arg(arg)
        .output()
        .expect("run python");
    assert!(
        out.status.success(),
        "python failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn box_dataset() -> Dataset {
    let obs = Space::boxed(vec![f32::NEG_INFINITY; 3], vec![f32::INFINITY; 3]);
    let act = Space::boxed(vec![-1.0; 2], vec![1.0; 2]);
    let c = Columns {
        episode: vec![0, 0, 1],
        step: vec![0, 1, 0],
        observation: Column::Box {
            width: 3,
            values: vec![0.5, 1.0, 1.5, 2.0, 2.5, 3.0, -1.0, -2.0, -3.0],
        },
        action: Column::Box {
            width: 2,
            values: vec![0.25, -0.5, 1.0, -1.0, 0.0, 0.75],
        },
        reward: vec![1.25, -0.5, 3.0],
        next_observation: Column::Box {
            width: 3,
            values: vec![2.0, 2.5, 3.0, 4.0, 4.5, 5.0, -4.0, -5.0, -6.0],
        },
        terminal: vec![false, true, false],
        timeout: vec![false, false, true],
    };
    let meta = Metadata {
        env: "Hopper-v5".into(),
        observation_space: obs,
        action_space: act,
        provenance: None,
        extra: Default::default(),
    };
    Dataset::from_columns(c, meta).unwrap()
}

#[test]
fn pyarrow_reads_our_files_with_the_documented_types() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("box.parquet");
    write_parquet(&box_dataset(), &p).unwrap();
    let script = r#"
import json, sys, pyarrow.parquet as pq
t = pq.read_table(sys.argv[1])
kv = {k.decode(): v.decode() for k, v in (t.schema.metadata or {}).items() if k.decode().startswith("o2o.")}
print(json.dumps({
    "types": {f.name: str(f.type) for f in t.schema},
    "keys": sorted(kv),
    "obs_space": json.loads(kv["o2o.observation_space"]),
    "observation": t.column("observation").to_pylist(),
    "reward": t.column("reward").to_pylist(),
    "timeout": t.column("timeout").to_pylist(),
}))
"#;
    let v: serde_json::Value = serde_json::from_str(&run_python(script, &p)).unwrap();
    assert_eq!(v["types"]["episode"], "uint32");
    assert_eq!(v["types"]["reward"], "float");
    assert_eq!(v["types"]["terminal"], "bool");
    let obs_type = v["types"]["observation"].as_str().unwrap();
    assert!(
        obs_type.starts_with("fixed_size_list<") && obs_type.ends_with("[3]"),
        "{obs_type}"
    );
    assert_eq!(
        v["keys"],
        serde_json::json!([
            "o2o.action_space",
            "o2o.env",
            "o2o.observation_space",
            "o2o.schema_version"
        ])
    );
    assert_eq!(v["obs_space"]["type"], "Box");
    assert_eq!(v["obs_space"]["low"][0], "-inf");
    assert_eq!(v["observation"][1], serde_json::json!([2.0, 2.5, 3.0]));
    assert_eq!(v["reward"], serde_json::json!([1.25, -0.5, 3.0]));
    assert_eq!(v["timeout"], serde_json::json!([false, false, true]));
}

#[test]
fn files_pyarrow_writes_in_the_documented_layout_read_here() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("from-pyarrow.parquet");
    // pyarrow's defaults differ from ours: nullable fields, snappy compression.
    let script = r#"
import json, sys, pyarrow as pa, pyarrow.parquet as pq
vec3 = pa.list_(pa.float32(), 3)
t = pa.table({
    "episode": pa.array([0, 0], pa.uint32()),
    "step": pa.array([0, 1], pa.uint32()),
    "observation": pa.array([[0, 1, 2], [3, 4, 5]], vec3),
    "action": pa.array([1, 0], pa.int64()),
    "reward": pa.array([0.5, 1.0], pa.float32()),
    "next_observation": pa.array([[3, 4, 5], [6, 7, 8]], vec3),
    "terminal": [False, True],
    "timeout": [False, False],
    "extra_info": ["ignored", "column"],
})
meta = {
    "o2o.schema_version": "1",
    "o2o.env": "custom",
    "o2o.observation_space": json.dumps({"type": "Box", "shape": [3], "low": ["-inf"] * 3, "high": ["inf"] * 3}),
    "o2o.action_space": json.dumps({"type": "Discrete", "n": 2}),
}
pq.write_table(t.replace_schema_metadata(meta), sys.argv[1])
"#;
    run_python(script, &p);
    let loaded = read_parquet(&p).unwrap();
    let ds = loaded.dataset;
    assert_eq!(ds.len(), 2);
    assert_eq!(ds.meta().env, "custom");
    assert_eq!(
        ds.observation().get(1),
        Some(o2o_datasets::ValueRef::Box(&[3.0, 4.0, 5.0]))
    );
    assert_eq!(ds.action(), &Column::Discrete(vec![1, 0]));
    assert_eq!(ds.reward(), &[0.5, 1.0]);
    assert!(loaded.report.issues.is_empty(), "{:?}", loaded.report);
}
