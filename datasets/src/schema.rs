//! The Arrow schema and Parquet key-value metadata of the dataset format.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use arrow_schema::{DataType, Field, Schema};

use crate::{DatasetError, Metadata, Provenance, Result, SCHEMA_VERSION, Space};

/// `o2o.schema_version`.
pub const KEY_SCHEMA_VERSION: &str = "o2o.schema_version";
/// `o2o.env`.
pub const KEY_ENV: &str = "o2o.env";
/// `o2o.observation_space`.
pub const KEY_OBSERVATION_SPACE: &str = "o2o.observation_space";
/// `o2o.action_space`.
pub const KEY_ACTION_SPACE: &str = "o2o.action_space";
/// `o2o.provenance`.
pub const KEY_PROVENANCE: &str = "o2o.provenance";

/// The eight columns, in file order.
pub const COLUMNS: [&str; 8] = [
    "episode",
    "step",
    "observation",
    "action",
    "reward",
    "next_observation",
    "terminal",
    "timeout",
];

/// The Arrow type of a value column for `space`: Int64 for Discrete, FixedSizeList<Float32>
/// for Box.
pub fn value_type(space: &Space) -> DataType {
    match space {
        Space::Discrete { .. } => DataType::Int64,
        Space::Box { .. } => DataType::FixedSizeList(
            Arc::new(Field::new("item", DataType::Float32, true)),
            space.width() as i32,
        ),
    }
}

/// The Arrow type each column must have, given the spaces.
pub fn expected_type(column: &str, meta: &Metadata) -> DataType {
    match column {
        "episode" | "step" => DataType::UInt32,
        "observation" | "next_observation" => value_type(&meta.observation_space),
        "action" => value_type(&meta.action_space),
        "reward" => DataType::Float32,
        _ => DataType::Boolean,
    }
}

/// The Arrow schema written for `meta`.
pub fn arrow_schema(meta: &Metadata) -> Schema {
    Schema::new(
        COLUMNS
            .iter()
            .map(|c| Field::new(*c, expected_type(c, meta), false))
            .collect::<Vec<_>>(),
    )
}

/// Whether `found` is acceptable where `expected` is required: equal, up to the list
/// item's name and nullability (pyarrow and polars name and null-flag it differently).
pub fn type_matches(found: &DataType, expected: &DataType) -> bool {
    match (found, expected) {
        (DataType::FixedSizeList(a, n), DataType::FixedSizeList(b, m)) => {
            n == m && a.data_type() == b.data_type()
        }
        _ => found == expected,
    }
}

/// The Arrow type of an optional state column (`qpos`, `qvel`) of `width` values:
/// FixedSizeList<Float64>.
pub fn state_type(width: usize) -> DataType {
    DataType::FixedSizeList(
        Arc::new(Field::new("item", DataType::Float64, true)),
        width as i32,
    )
}

/// The key-value pairs written for `meta`.
pub fn to_key_values(meta: &Metadata) -> Vec<(String, String)> {
    let mut kv = vec![
        (KEY_SCHEMA_VERSION.to_string(), SCHEMA_VERSION.to_string()),
        (KEY_ENV.to_string(), meta.env.clone()),
        (
            KEY_OBSERVATION_SPACE.to_string(),
            meta.observation_space.to_json(),
        ),
        (KEY_ACTION_SPACE.to_string(), meta.action_space.to_json()),
    ];
    if let Some(p) = &meta.provenance {
        kv.push((
            KEY_PROVENANCE.to_string(),
            serde_json::to_string(p).unwrap_or_default(),
        ));
    }
    kv.extend(meta.extra.iter().map(|(k, v)| (k.clone(), v.clone())));
    kv
}

/// Parses the key-value pairs of a file back into [`Metadata`].
pub fn from_key_values(kv: &BTreeMap<String, String>, path: &Path) -> Result<Metadata> {
    let err = |key: &str, message: String| DatasetError::Metadata {
        path: path.to_path_buf(),
        key: key.to_string(),
        message,
    };
    let get = |key: &str| {
        kv.get(key).ok_or_else(|| {
            err(key, "missing; this is not an o2o-audit dataset (import other formats with `o2o-audit dataset import`)".into())
        })
    };
    let version = get(KEY_SCHEMA_VERSION)?;
    if version != SCHEMA_VERSION {
        return Err(err(
            KEY_SCHEMA_VERSION,
            format!(
                "schema version {version:?} is not supported; this tool reads version {SCHEMA_VERSION:?}"
            ),
        ));
    }
    let env = get(KEY_ENV)?.clone();
    let observation_space =
        Space::from_metadata(get(KEY_OBSERVATION_SPACE)?, KEY_OBSERVATION_SPACE, path)?;
    let action_space = Space::from_metadata(get(KEY_ACTION_SPACE)?, KEY_ACTION_SPACE, path)?;
    let provenance = match kv.get(KEY_PROVENANCE) {
        None => None,
        Some(json) => Some(
            serde_json::from_str::<Provenance>(json)
                .map_err(|e| err(KEY_PROVENANCE, format!("not valid provenance JSON: {e}")))?,
        ),
    };
    let known = [
        KEY_SCHEMA_VERSION,
        KEY_ENV,
        KEY_OBSERVATION_SPACE,
        KEY_ACTION_SPACE,
        KEY_PROVENANCE,
    ];
    let extra = kv
        .iter()
        .filter(|(k, _)| k.starts_with("o2o.") && !known.contains(&k.as_str()))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    Ok(Metadata {
        env,
        observation_space,
        action_space,
        provenance,
        extra,
    })
}
