//! NumPy `.npz` archives (`np.savez` / `np.savez_compressed`) with D4RL's key names.

use std::collections::BTreeMap;
use std::io::Read;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

use crate::import::d4rl::KEYS;
use crate::import::flat::{Flat, Matrix};
use crate::import::{Notes, NpyArray, NpyKind, Raw, choose_env, from_flat, need, parse_npy};
use crate::{DatasetError, MAX_EXPANSION, MEMORY_FLOOR, Result};

pub(crate) fn read(path: &Path, env: Option<&str>) -> Result<Raw> {
    let arrays = match catch_unwind(AssertUnwindSafe(|| members(path))) {
        Ok(r) => r?,
        Err(_) => {
            return Err(DatasetError::source(
                path,
                "",
                "not a readable .npz archive (truncated or corrupt)",
            ));
        }
    };
    let mut notes = Notes::new("npz");
    let (env, family) = choose_env(env, None, path, &mut notes)?;
    for key in arrays.keys() {
        if !KEYS.contains(&key.as_str()) {
            notes.ignore(key.clone());
        }
    }
    let err = |key: &str, m: String| DatasetError::source(path, key, m);
    // A float array with one row per transition: the array, its row shape and width.
    let float_rows = |key: &str| -> Result<Option<(&NpyArray, Vec<usize>, usize)>> {
        let Some(a) = arrays.get(key) else {
            return Ok(None);
        };
        if a.kind != NpyKind::Float {
            return Err(err(
                key,
                format!(
                    "expected a float32 or float64 array, found dtype {}",
                    a.descr
                ),
            ));
        }
        let row_shape: Vec<usize> = match a.shape.split_first() {
            None => {
                return Err(err(
                    key,
                    "is a scalar; expected one row per transition".into(),
                ));
            }
            Some((_, [])) => vec![1],
            Some((_, rest)) => rest.to_vec(),
        };
        let width = row_shape.iter().product();
        if width == 0 {
            return Err(err(key, format!("shape {:?} has empty rows", a.shape)));
        }
        Ok(Some((a, row_shape, width)))
    };
    let matrix = |key: &str| -> Result<Option<Matrix>> {
        Ok(float_rows(key)?.map(|(a, row_shape, width)| Matrix {
            width,
            row_shape,
            // `float_rows` checked the kind, for which `floats` is always `Some`.
            values: a.floats().unwrap_or_default(),
        }))
    };
    let bools = |key: &str| -> Result<Option<Vec<bool>>> {
        let Some(a) = arrays.get(key) else {
            return Ok(None);
        };
        if a.shape.len() != 1 && !(a.shape.len() == 2 && a.shape[1] == 1) {
            return Err(err(
                key,
                format!("shape {:?}; expected one boolean per transition", a.shape),
            ));
        }
        crate::import::h5::to_bools(&a.as_f64())
            .map(Some)
            .map_err(|(i, v)| {
                err(
                    key,
                    format!("value {v} at row {i} is not a boolean (expected 0 or 1)"),
                )
            })
    };
    let why = "; an .npz needs `observations`, `actions`, `rewards` and `terminals`";
    let observations = need(matrix("observations")?, path, "observations", why)?;
    let actions = need(matrix("actions")?, path, "actions", why)?;
    let rewards = need(matrix("rewards")?, path, "rewards", why)?;
    if rewards.width != 1 {
        return Err(err(
            "rewards",
            format!(
                "rows of shape {:?}; expected one value per transition",
                rewards.row_shape
            ),
        ));
    }
    let terminals = need(bools("terminals")?, path, "terminals", why)?;
    let timeouts = bools("timeouts")?;
    let next_observations = matrix("next_observations")?;
    // The MuJoCo state before each step (D4RL's `infos/qpos`, `infos/qvel`), kept in
    // f64 when both halves are there, as the D4RL reader keeps it.
    let state_half = |key: &str| -> Result<Option<(usize, Vec<f64>)>> {
        Ok(float_rows(key)?.map(|(a, _, width)| (width, a.as_f64())))
    };
    let state = match (state_half("infos/qpos")?, state_half("infos/qvel")?) {
        (Some(p), Some(v)) => Some((p, v)),
        (Some(_), None) | (None, Some(_)) => {
            notes.note("only one of `infos/qpos`, `infos/qvel`: no state columns".to_string());
            None
        }
        (None, None) => None,
    };
    notes.rows_in_source = observations.rows() as u64;
    let flat = Flat {
        observations,
        actions,
        rewards: rewards.values,
        terminals,
        timeouts,
        next_observations,
    };
    from_flat(flat, env, family, path, notes, state)
}

/// Every `NAME.npy` member, parsed; the declared sizes are checked against the archive's
/// size before anything is decompressed.
fn members(path: &Path) -> Result<BTreeMap<String, NpyArray>> {
    let file = std::fs::File::open(path).map_err(|e| DatasetError::io(path, e))?;
    let size = file
        .metadata()
        .map_err(|e| DatasetError::io(path, e))?
        .len();
    let budget = MEMORY_FLOOR.saturating_add(size.saturating_mul(MAX_EXPANSION));
    let mut zip = zip::ZipArchive::new(file).map_err(|e| {
        DatasetError::source(
            path,
            "",
            format!("not a readable .npz archive (truncated or corrupt): {e}"),
        )
    })?;
    let mut out = BTreeMap::new();
    let mut claimed = 0u64;
    for i in 0..zip.len() {
        let mut member = zip.by_index(i).map_err(|e| {
            DatasetError::source(path, "", format!("not a readable .npz archive: {e}"))
        })?;
        let name = member.name().to_string();
        let Some(key) = name.strip_suffix(".npy").map(str::to_string) else {
            continue;
        };
        let declared = member.size();
        claimed = claimed.saturating_add(declared);
        if claimed > budget {
            return Err(DatasetError::source(
                path,
                &key,
                format!(
                    "declares {declared} bytes uncompressed in an archive of {size} bytes; refusing to \
                     allocate more than {budget} bytes for it"
                ),
            ));
        }
        let mut bytes = Vec::with_capacity(declared as usize);
        member
            .by_ref()
            .take(declared.saturating_add(1))
            .read_to_end(&mut bytes)
            .map_err(|e| {
                DatasetError::source(
                    path,
                    &key,
                    format!("cannot be decompressed (truncated or corrupt): {e}"),
                )
            })?;
        if bytes.len() as u64 != declared {
            return Err(DatasetError::source(
                path,
                &key,
                format!(
                    "decompresses to {} bytes, the archive declares {declared}",
                    bytes.len()
                ),
            ));
        }
        let array = parse_npy(&bytes).map_err(|m| DatasetError::source(path, &key, m))?;
        out.insert(key, array);
    }
    Ok(out)
}
