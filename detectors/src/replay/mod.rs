//! Env-replay: recompute r(s, a, s′) with the environment's own reward and compare.
//!
//! For environments the tool can build with a known tabular model (FrozenLake), the reward
//! of a transition is a fact: Gymnasium's table gives it for every (s, a, s′) it allows.
//! Null model of a clean row: its reward equals the environment's (up to f32 rounding), so
//! a differing reward has p-value 0 under the model; it is reported as 1e-300 so that the
//! combination stays finite. Transitions the dynamics cannot produce are flagged the same
//! way. No peer tool (PyOD, Deepchecks) has this check.

use o2o_datasets::{Column, Dataset};
use o2o_rl::env::EnvSpec;

use crate::{Detector, Progress, Result, Scores};

/// The env-replay detector. Applies when the dataset's `o2o.env` is an id the tool can
/// build and the environment has a tabular model; skipped otherwise.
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
        let env = match spec.build() {
            Ok(env) => env,
            Err(e) => return Ok(Scores::skipped(self.name(), n, e.to_string())),
        };
        let Some(model) = env.tabular() else {
            return Ok(Scores::skipped(
                self.name(),
                n,
                "the environment has no tabular model to replay",
            ));
        };
        let (Column::Discrete(s), Column::Discrete(a), Column::Discrete(s2)) =
            (ds.observation(), ds.action(), ds.next_observation())
        else {
            return Ok(Scores::skipped(
                self.name(),
                n,
                "needs discrete observations and actions",
            ));
        };
        if env.observation_space() != &ds.meta().observation_space
            || env.action_space() != &ds.meta().action_space
        {
            return Ok(Scores::skipped(
                self.name(),
                n,
                "the dataset's spaces differ from the environment's",
            ));
        }
        let r = ds.reward();
        let mut out = Scores::new(self.name(), n);
        for i in 0..n {
            let (si, ai, ni) = (s[i] as usize, a[i] as usize, s2[i] as usize);
            let outcome = model.outcomes(si, ai).iter().find(|o| o.next == ni);
            let reason = match outcome {
                None => Some(format!(
                    "transition (s={si}, a={ai}) → s′={ni} is impossible under {}",
                    spec.canonical_id()
                )),
                Some(o) if (o.reward as f32).to_bits() != r[i].to_bits() => Some(format!(
                    "reward {} where {} gives {} for (s={si}, a={ai}, s′={ni})",
                    r[i],
                    spec.canonical_id(),
                    o.reward
                )),
                Some(_) => None,
            };
            if reason.is_some() {
                out.p_value[i] = CONTRADICTION_P;
                out.score[i] = 300.0;
                out.reason[i] = reason;
            }
        }
        Ok(out)
    }
}
