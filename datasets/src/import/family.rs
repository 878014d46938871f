//! The D4RL MuJoCo locomotion environments: how to recognise them from a dataset or env
//! id, their reference scores and their time limit.

/// A D4RL MuJoCo locomotion environment family (`hopper`, `halfcheetah`, `walker2d`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvFamily {
    /// Lower-case family name, as in D4RL dataset ids (`hopper-medium-v2`).
    pub name: &'static str,
    /// D4RL's `REF_MIN_SCORE` (return of a random policy), from `d4rl/infos.py`.
    pub ref_min_score: f64,
    /// D4RL's `REF_MAX_SCORE` (return of an expert policy), from `d4rl/infos.py`.
    pub ref_max_score: f64,
    /// The time limit of the Gym MuJoCo env the data came from (`max_episode_steps=1000`
    /// for Hopper, HalfCheetah and Walker2d in Gym's registry, which D4RL's
    /// `qlearning_dataset` uses when a file has no `timeouts`).
    pub max_episode_steps: u32,
}

/// The families whose reference scores are known (D4RL `infos.py`, the `-v2` datasets).
pub const FAMILIES: [EnvFamily; 3] = [
    EnvFamily {
        name: "hopper",
        ref_min_score: -20.272305,
        ref_max_score: 3234.3,
        max_episode_steps: 1000,
    },
    EnvFamily {
        name: "halfcheetah",
        ref_min_score: -280.178953,
        ref_max_score: 12135.0,
        max_episode_steps: 1000,
    },
    EnvFamily {
        name: "walker2d",
        ref_min_score: 1.629008,
        ref_max_score: 4592.3,
        max_episode_steps: 1000,
    },
];

/// Metadata key of the recognised family.
pub const KEY_ENV_FAMILY: &str = "o2o.env_family";
/// Metadata key of the reference minimum score (D4RL's `REF_MIN_SCORE`, Minari's
/// `ref_min_score`): normalized score = 100 · (return − min) / (max − min).
pub const KEY_REF_MIN_SCORE: &str = "o2o.ref_min_score";
/// Metadata key of the reference maximum score.
pub const KEY_REF_MAX_SCORE: &str = "o2o.ref_max_score";
/// Metadata key of the environment's time limit in steps; `validate` warns about
/// episodes that run past it without a timeout (missing timeouts, D4RL #162).
pub const KEY_MAX_EPISODE_STEPS: &str = "o2o.max_episode_steps";

/// The family named by a D4RL dataset id (`hopper-medium-v2`), a Gym/Gymnasium id
/// (`Hopper-v3`, `HalfCheetah-v5`), a Minari id (`mujoco/walker2d/medium-v0`) or a file
/// name (`hopper-medium-replay-v2.hdf5`): the first token, split at `/ - _ .`, that is
/// a family name, ignoring case.
pub fn recognise(id: &str) -> Option<&'static EnvFamily> {
    id.split(['/', '-', '_', '.', '\\'])
        .map(|t| t.to_ascii_lowercase())
        .find_map(|t| FAMILIES.iter().find(|f| f.name == t))
}

/// The normalized score of D4RL: 100 · (return − min) / (max − min).
pub fn normalized_score(family: &EnvFamily, episode_return: f64) -> f64 {
    100.0 * (episode_return - family.ref_min_score) / (family.ref_max_score - family.ref_min_score)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn d4rl_gym_and_minari_ids_are_recognised() {
        for (id, name) in [
            ("hopper-medium-v2", "hopper"),
            ("halfcheetah-medium-replay-v2.hdf5", "halfcheetah"),
            ("Walker2d-v3", "walker2d"),
            ("HalfCheetah-v5", "halfcheetah"),
            ("mujoco/hopper/expert-v0", "hopper"),
        ] {
            assert_eq!(recognise(id).map(|f| f.name), Some(name), "{id}");
        }
        assert_eq!(recognise("antmaze-umaze-v2"), None);
        assert_eq!(recognise("FrozenLake-v1:4x4:slippery"), None);
    }

    #[test]
    fn normalized_scores_are_0_and_100_at_the_references() {
        let h = recognise("hopper").unwrap();
        assert!((normalized_score(h, -20.272305)).abs() < 1e-9);
        assert!((normalized_score(h, 3234.3) - 100.0).abs() < 1e-9);
    }
}
