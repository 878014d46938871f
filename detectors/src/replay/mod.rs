//! Env-replay: recompute r(s, a, s′) with the environment's own reward and compare.
//!
//! - **Tabular** ([`table`], FrozenLake): the reward of a transition is a fact of
//!   Gymnasium's table. A differing reward, or a transition the dynamics cannot produce,
//!   has p-value 0 under the model; it is reported as 1e-300 so that the combination
//!   stays finite.
//! - **Simulated** ([`mujoco`], Hopper / HalfCheetah / Walker2d v5, and D4RL ids of those
//!   families replayed with the v5 model): each row is stepped again from its recorded
//!   state (the `qpos`/`qvel` columns) or from its observation, and the stored reward and
//!   next observation are compared with the simulator's. The null model of the replay
//!   residual is fitted on the dataset itself ([`null`]).
//!
//! No peer tool (PyOD, Deepchecks) has this check.

use o2o_datasets::Dataset;
use o2o_envs::EnvSpec;

use crate::limit::Plant;
use crate::{Detector, Progress, Result, Scores};

#[cfg(feature = "mujoco")]
mod mujoco;
#[cfg(feature = "mujoco")]
mod mujoco_scores;
#[cfg(feature = "mujoco")]
mod null;
mod table;

#[cfg(feature = "mujoco")]
pub use mujoco::{ReplayModel, Unreplayable, replayed_rewards};

/// The env-replay detector. Applies when the dataset's `o2o.env` is an id the tool can
/// build with a tabular model, or a MuJoCo locomotion task (or D4RL family) it can
/// simulate; skipped otherwise.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EnvReplay;

/// The p-value reported for a row that contradicts the environment.
pub const CONTRADICTION_P: f64 = 1e-300;

impl Detector for EnvReplay {
    fn name(&self) -> &'static str {
        "replay"
    }

    fn score_with_progress(&self, ds: &Dataset, _progress: Progress<'_>) -> Result<Scores> {
        let n = ds.len();
        #[cfg(feature = "mujoco")]
        if let Some(model) = ReplayModel::for_env(&ds.meta().env) {
            return mujoco_scores::score(self.name(), ds, model);
        }
        #[cfg(not(feature = "mujoco"))]
        if let Some(task) = simulated_task(&ds.meta().env) {
            return Ok(Scores::skipped(
                self.name(),
                n,
                format!(
                    "o2o.env {:?} replays in MuJoCo ({task}), and this o2o-audit was built \
                     without the `mujoco` feature",
                    ds.meta().env
                ),
            ));
        }
        let Ok(spec) = EnvSpec::parse(&ds.meta().env) else {
            return Ok(Scores::skipped(
                self.name(),
                n,
                format!(
                    "o2o.env {:?} is not an environment this tool can build",
                    ds.meta().env
                ),
            ));
        };
        table::score(self.name(), ds, &spec)
    }

    /// MuJoCo rows score their plants with the row's own replay and the fitted nulls
    /// ([`mujoco_scores::score_with_plants`]); the tabular replay, which costs a table lookup,
    /// rescores substituted copies (the trait's default).
    fn score_with_plants(
        &self,
        ds: &Dataset,
        plants: &[Plant],
        progress: Progress<'_>,
    ) -> Result<(Scores, Option<Vec<f64>>)> {
        #[cfg(feature = "mujoco")]
        if let Some(model) = ReplayModel::for_env(&ds.meta().env) {
            let (real, p) = mujoco_scores::score_with_plants(self.name(), ds, model, plants)?;
            return Ok((real, Some(p)));
        }
        crate::scores::score_with_substituted_plants(self, ds, plants, progress)
    }
}

/// The v5 task whose simulator would replay `id` (the task's own id or a D4RL id of its
/// family, as `ReplayModel::for_env` maps them), in a build without MuJoCo.
#[cfg(not(feature = "mujoco"))]
fn simulated_task(id: &str) -> Option<&'static str> {
    if let Some(task) = o2o_envs::Task::from_id(id) {
        return Some(task.id());
    }
    match o2o_datasets::import::recognise(id)?.name {
        "hopper" => Some("Hopper-v5"),
        "halfcheetah" => Some("HalfCheetah-v5"),
        "walker2d" => Some("Walker2d-v5"),
        _ => None,
    }
}
