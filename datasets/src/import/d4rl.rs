//! D4RL HDF5 files: top-level `observations`, `actions`, `rewards`, `terminals`, and
//! when present `timeouts` and `next_observations` (D4RL's `get_dataset` keys).

use std::path::Path;

use crate::Result;
use crate::import::flat::Flat;
use crate::import::h5::H5;
use crate::import::{Notes, Raw, choose_env, from_flat, need};

/// The keys this importer maps to the schema.
pub(crate) const KEYS: [&str; 8] = [
    "observations",
    "actions",
    "rewards",
    "terminals",
    "timeouts",
    "next_observations",
    "infos/qpos",
    "infos/qvel",
];

/// Root attributes that name the env, in the order they are looked for (`o2o.env` is
/// what our own D4RL export writes).
const ENV_ATTRS: [&str; 4] = ["o2o.env", "env", "env_name", "env_id"];

pub(crate) fn read(path: &Path, env: Option<&str>) -> Result<Raw> {
    let h5 = H5::open(path)?;
    let mut notes = Notes::new("d4rl");
    let attrs = h5.root_attrs();
    let in_file = ENV_ATTRS
        .iter()
        .find_map(|k| attrs.get(*k).map(|v| (*k, v.clone())));
    let (env, family) = choose_env(env, in_file, path, &mut notes)?;

    let why = "; a D4RL file needs `observations`, `actions`, `rewards` and `terminals`";
    let observations = need(h5.matrix("observations")?, path, "observations", why)?;
    let actions = need(h5.matrix("actions")?, path, "actions", why)?;
    let rewards = need(h5.vector("rewards")?, path, "rewards", why)?;
    let terminals = need(h5.bools("terminals")?, path, "terminals", why)?;
    let timeouts = h5.bools("timeouts")?;
    let next_observations = h5.matrix("next_observations")?;
    for key in h5.all_datasets("")? {
        if !KEYS.contains(&key.as_str()) {
            notes.ignore(key);
        }
    }
    // The MuJoCo state before each step, kept when both halves are there.
    let state = match (h5.matrix_f64("infos/qpos")?, h5.matrix_f64("infos/qvel")?) {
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
        rewards,
        terminals,
        timeouts,
        next_observations,
    };
    from_flat(flat, env, family, path, notes, state)
}
