//! Importing the datasets the field uses: D4RL HDF5 files, Minari dataset folders and
//! NumPy `.npz` archives with D4RL's key names.
//!
//! Every source is untrusted: parsed by memory-safe code (`hdf5-pure`, `zip` and our own
//! `.npy` reader), declared shapes checked against the file's size before allocating,
//! dtypes checked per key, and every problem an error naming the file, the key and what
//! was expected. What each import kept, ignored and derived is returned as [`Notes`] and
//! stored in the dataset's metadata (`o2o.import`).
//!
//! ```no_run
//! use o2o_datasets::import::{Format, ImportOptions, import};
//! # fn main() -> Result<(), o2o_datasets::DatasetError> {
//! let imported = import(Format::D4rl, "hopper-medium-v2.hdf5".as_ref(), ImportOptions::default())?;
//! println!("{} rows, env {}", imported.dataset.len(), imported.dataset.meta().env);
//! for key in &imported.notes.ignored {
//!     println!("ignored {key}");
//! }
//! o2o_datasets::write_parquet(&imported.dataset, "hopper-medium-v2.parquet".as_ref())?;
//! # Ok(()) }
//! ```

mod d4rl;
pub mod family;
pub(crate) mod flat;
pub(crate) mod h5;
mod minari;
mod minari_state;
mod notes;
mod npy;
mod npz;

use std::path::Path;

pub use family::{EnvFamily, recognise};
pub use notes::{KEY_IMPORT, Notes};
pub(crate) use npy::{Kind as NpyKind, NpyArray, parse_npy};

use crate::validate::validate;
use crate::{Columns, Dataset, Metadata, Provenance, Report, Result, Source, Space};

/// The source formats of `dataset import`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// One D4RL HDF5 file (`hopper-medium-v2.hdf5`).
    D4rl,
    /// A Minari dataset folder (`data/main_data.hdf5` + `metadata.json`).
    Minari,
    /// A NumPy `.npz` with D4RL's key names.
    Npz,
}

impl Format {
    /// The name recorded in the provenance (`Source::format`).
    pub fn name(self) -> &'static str {
        match self {
            Format::D4rl => "d4rl",
            Format::Minari => "minari",
            Format::Npz => "npz",
        }
    }
}

/// What the caller adds to an import.
#[derive(Debug, Clone, Default)]
pub struct ImportOptions {
    /// The env id to record (e.g. `hopper-medium-v2`); overrides what the file says, and
    /// is needed where the file and its name say nothing.
    pub env: Option<String>,
    /// The provenance stub (tool, version, command line); the source is filled in.
    pub provenance: Provenance,
}

/// An imported dataset.
#[derive(Debug, Clone)]
pub struct Imported {
    /// The dataset, validated (no hard errors).
    pub dataset: Dataset,
    /// What was kept, ignored and derived.
    pub notes: Notes,
    /// The validation warnings.
    pub report: Report,
}

/// Reads `source` as `format` into a validated dataset.
pub fn import(format: Format, source: &Path, opts: ImportOptions) -> Result<Imported> {
    let (dataset, notes) = import_unvalidated(format, source, opts)?;
    let report = validate(&dataset).into_result(source)?;
    Ok(Imported {
        dataset,
        notes,
        report,
    })
}

/// [`import`] without the content rules (what `dataset validate` checks and lists): the
/// source's structure is checked, the dataset's rules are not.
pub fn import_unvalidated(
    format: Format,
    source: &Path,
    opts: ImportOptions,
) -> Result<(Dataset, Notes)> {
    let raw = match format {
        Format::D4rl => d4rl::read(source, opts.env.as_deref())?,
        Format::Minari => minari::read(source, opts.env.as_deref())?,
        Format::Npz => npz::read(source, opts.env.as_deref())?,
    };
    finish(raw, format, source, opts.provenance)
}

/// What a format reader hands back before the shared finishing steps.
pub(crate) struct Raw {
    pub columns: Columns,
    pub observation_space: Space,
    pub action_space: Space,
    pub env: String,
    pub family: Option<&'static EnvFamily>,
    /// Reference scores stated by the source itself (Minari's metadata).
    pub ref_scores: Option<(f64, f64)>,
    pub notes: Notes,
    /// The file whose sha256 is recorded (the folder's `main_data.hdf5` for Minari).
    pub hashed: std::path::PathBuf,
    /// The simulator state before each row (D4RL's `infos/qpos`, `infos/qvel`; Minari's
    /// `episode_N/infos/qpos`, `infos/qvel`).
    pub state: Option<crate::SimState>,
}

/// D4RL's `infos/qpos` and `infos/qvel` as read: `(width, values)` of the source rows.
pub(crate) type FlatState = ((usize, Vec<f64>), (usize, Vec<f64>));

/// The [`Raw`] of a flat (D4RL-keyed) source: episodes assembled, observations an
/// unbounded Box, actions Box(−1, 1) for a recognised Gym family (Hopper, HalfCheetah
/// and Walker2d all have them), else unbounded (the file says nothing about bounds).
pub(crate) fn from_flat(
    flat: flat::Flat,
    env: String,
    family: Option<&'static EnvFamily>,
    path: &Path,
    mut notes: Notes,
    state: Option<FlatState>,
) -> Result<Raw> {
    let n = flat.observations.rows();
    let a = flat::assemble(flat, family.map(|f| f.max_episode_steps), path, &mut notes)?;
    let state = match state {
        None => None,
        Some(((nq, qpos), (nv, qvel))) => {
            for (key, len) in [
                ("infos/qpos", qpos.len() / nq),
                ("infos/qvel", qvel.len() / nv),
            ] {
                if len != n {
                    return Err(crate::DatasetError::source(
                        path,
                        key,
                        format!(
                            "has {len} rows but `observations` has {n}; every key needs one row per transition"
                        ),
                    ));
                }
            }
            let all = crate::SimState::new(nq, nv, qpos, qvel)
                .map_err(|e| crate::DatasetError::source(path, "infos/qpos", e.to_string()))?;
            notes.note("`infos/qpos` and `infos/qvel` kept as the columns `qpos`, `qvel` (the state before each step)".to_string());
            all.select(&a.source_rows)
        }
    };
    let action_space = match family {
        Some(_) => bounded_box(&a.act_shape, -1.0, 1.0),
        None => unbounded_box(&a.act_shape),
    };
    Ok(Raw {
        columns: a.columns,
        observation_space: unbounded_box(&a.obs_shape),
        action_space,
        env,
        family,
        ref_scores: None,
        notes,
        hashed: path.to_path_buf(),
        state,
    })
}

fn finish(
    mut raw: Raw,
    format: Format,
    source: &Path,
    mut prov: Provenance,
) -> Result<(Dataset, Notes)> {
    let mut extra = std::collections::BTreeMap::new();
    let refs = raw
        .ref_scores
        .or(raw.family.map(|f| (f.ref_min_score, f.ref_max_score)));
    if let Some((lo, hi)) = refs {
        extra.insert(family::KEY_REF_MIN_SCORE.to_string(), lo.to_string());
        extra.insert(family::KEY_REF_MAX_SCORE.to_string(), hi.to_string());
    }
    if let Some(f) = raw.family {
        extra.insert(family::KEY_ENV_FAMILY.to_string(), f.name.to_string());
        extra.insert(
            family::KEY_MAX_EPISODE_STEPS.to_string(),
            f.max_episode_steps.to_string(),
        );
        raw.notes.note(format!(
            "env {:?} recognised as the D4RL family `{}` (reference scores {} / {}, time limit {} steps)",
            raw.env,
            f.name,
            refs.map_or(f.ref_min_score, |r| r.0),
            refs.map_or(f.ref_max_score, |r| r.1),
            f.max_episode_steps
        ));
    } else {
        raw.notes.note(format!(
            "env {:?} is not a D4RL locomotion family: no reference scores or time limit recorded",
            raw.env
        ));
    }
    extra.insert(KEY_IMPORT.to_string(), raw.notes.to_json());
    prov.source = Some(Source {
        path: source.display().to_string(),
        sha256: crate::sha256_file(&raw.hashed)?,
        format: format.name().to_string(),
    });
    prov.config = serde_json::json!({"format": format.name(), "env": raw.env});
    let meta = Metadata {
        env: raw.env,
        observation_space: raw.observation_space,
        action_space: raw.action_space,
        provenance: Some(prov),
        extra,
    };
    let dataset = Dataset::from_columns(raw.columns, meta)
        .and_then(|ds| ds.with_state(raw.state))
        .map_err(|e| {
            crate::DatasetError::source(source, "", format!("inconsistent arrays: {e}"))
        })?;
    Ok((dataset, raw.notes))
}

/// `v`, or an error saying `key` of `path` is missing (`why` says what needs it).
pub(crate) fn need<T>(v: Option<T>, path: &Path, key: &str, why: &str) -> Result<T> {
    v.ok_or_else(|| crate::DatasetError::source(path, key, format!("missing{why}")))
}

/// An unbounded float32 Box of `shape` (observations of MuJoCo envs are unbounded).
pub(crate) fn unbounded_box(shape: &[usize]) -> Space {
    bounded_box(shape, f32::NEG_INFINITY, f32::INFINITY)
}

/// A float32 Box of `shape` with the same bounds everywhere.
pub(crate) fn bounded_box(shape: &[usize], low: f32, high: f32) -> Space {
    let width: usize = shape.iter().product();
    Space::Box {
        shape: shape.to_vec(),
        low: vec![low; width],
        high: vec![high; width],
        dtype: "float32".to_string(),
    }
}

/// The env to record and its family: `--env` first, else what the file says, else the
/// file name. A `--env` whose family contradicts the file's own env is an error.
pub(crate) fn choose_env(
    given: Option<&str>,
    in_file: Option<(&str, String)>,
    path: &Path,
    notes: &mut Notes,
) -> Result<(String, Option<&'static EnvFamily>)> {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let (env, how) = match (given, &in_file) {
        (Some(g), Some((key, f))) => {
            if let (Some(a), Some(b)) = (recognise(g), recognise(f))
                && a.name != b.name
            {
                return Err(crate::DatasetError::source(
                    path,
                    *key,
                    format!("says env {f:?} but the given env is {g:?}"),
                ));
            }
            (g.to_string(), "the given env".to_string())
        }
        (Some(g), None) => (g.to_string(), "the given env".to_string()),
        (None, Some((key, f))) => (f.clone(), format!("the file's `{key}`")),
        (None, None) => (stem.clone(), "the file name".to_string()),
    };
    notes.note(format!("env {env:?} taken from {how}"));
    Ok((env.clone(), recognise(&env)))
}
