//! One step replayed from a recorded state, for env-replay detection: the outcome
//! depends on the state, the action and the model only, never on earlier steps.
//!
//! These tasks are invariant under translation along x, the coordinate their
//! observations leave out: the floor is an infinite plane and the forward reward uses
//! only Δx over the step (`hopper_v5.py`, `half_cheetah_v5.py`, `walker2d_v5.py`,
//! `step`: `x_velocity = (x_position_after − x_position_before) / self.dt`). So a row
//! replays from `qpos = [0, observation positions]`, `qvel = observation velocities`.

use super::{Locomotion, RawStep};
use crate::{EnvError, Result};

impl Locomotion {
    /// Gymnasium's `set_state(qpos, qvel)` followed by `step(action)`, with the
    /// constraint solver's warm start (`qacc_warmstart`, the previous step's
    /// acceleration) zeroed first, so the result does not depend on what this
    /// environment stepped before. `action` is not checked against the control range
    /// (the caller decides what an out-of-box action means).
    pub fn replay_f64(&mut self, qpos: &[f64], qvel: &[f64], action: &[f64]) -> Result<RawStep> {
        let (nq, nv) = (self.init_qpos.len(), self.init_qvel.len());
        if qpos.len() != nq || qvel.len() != nv {
            return Err(EnvError::Config(format!(
                "{}: replay needs {nq} positions and {nv} velocities, got {} and {}",
                self.task.id(),
                qpos.len(),
                qvel.len()
            )));
        }
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.qacc_warmstart_mut().fill(0.0);
        // `mj_step` starts with `mj_forward` of the new state, so `set_state`'s own
        // `mj_forward` would change nothing but the time taken; so would
        // `mj_rnePostConstraint` (cacc, cfrc_int, cfrc_ext: no v5 default reward uses them).
        self.step_inner(action, false)
    }

    /// The state an observation stands for, with the omitted x-coordinate at 0:
    /// `(qpos, qvel)` = `([0, obs[..nq − 1]], obs[nq − 1..])`; `None` when `obs` is not
    /// one observation wide.
    pub fn state_from_observation(&self, obs: &[f32]) -> Option<(Vec<f64>, Vec<f64>)> {
        let (nq, nv) = (self.init_qpos.len(), self.init_qvel.len());
        if obs.len() != nq - 1 + nv {
            return None;
        }
        let qpos = std::iter::once(0.0)
            .chain(obs[..nq - 1].iter().map(|&x| x as f64))
            .collect();
        let qvel = obs[nq - 1..].iter().map(|&x| x as f64).collect();
        Some((qpos, qvel))
    }

    /// How far the current state is from flipping [`Locomotion::is_healthy`]: the
    /// smallest distance of a checked quantity (`state_vector()[2:]`, the torso height
    /// and angle) to an edge of its range; ∞ for a task without health ranges. A replay
    /// within rounding of an edge cannot tell healthy from unhealthy.
    pub fn health_margin(&self) -> f64 {
        let dist = |r: Option<(f64, f64)>, x: f64| {
            r.map_or(f64::INFINITY, |(lo, hi)| (x - lo).abs().min((hi - x).abs()))
        };
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        let state = match self.cfg.healthy_state_range {
            Some(r) => qpos[2..]
                .iter()
                .chain(qvel)
                .map(|&x| dist(Some(r), x))
                .fold(f64::INFINITY, f64::min),
            None => f64::INFINITY,
        };
        state
            .min(dist(self.cfg.healthy_z_range, qpos[1]))
            .min(dist(self.cfg.healthy_angle_range, qpos[2]))
    }

    /// The control range per actuator, `(low, high)` (`actuator_ctrlrange`).
    pub fn control_range(&self) -> (&[f64], &[f64]) {
        (&self.ctrl_low, &self.ctrl_high)
    }

    /// Multiplies the mass of body `body` (an MJCF body name, e.g. `torso`) by
    /// `factor` and recomputes the model's derived constants (`mj_setConst`): a
    /// perturbed simulator, for testing replay against data from another model.
    pub fn scale_body_mass(&mut self, body: &str, factor: f64) -> Result<()> {
        if !(factor.is_finite() && factor > 0.0) {
            return Err(EnvError::Config(format!(
                "{}: a mass factor must be finite and positive, got {factor}",
                self.task.id()
            )));
        }
        let id = self
            .data
            .model()
            .name_to_id(mujoco_rs::prelude::MjtObjBase::mjOBJ_BODY, body)
            .ok_or_else(|| {
                EnvError::Config(format!("{}: no body named {body:?}", self.task.id()))
            })?;
        // SAFETY: only a mass changes; every size, index and address table of the model
        // stays as it was, as `model_mut` requires.
        unsafe {
            self.data.model_mut().body_mass_mut()[id] *= factor;
        }
        self.data.set_const();
        Ok(())
    }

    /// Multiplies every geom's sliding friction (`geom_friction[:, 0]`; a contact takes
    /// the larger of its two geoms') by `factor`: a perturbed simulator, for testing
    /// replay against data from another model.
    pub fn scale_friction(&mut self, factor: f64) -> Result<()> {
        if !(factor.is_finite() && factor > 0.0) {
            return Err(EnvError::Config(format!(
                "{}: a friction factor must be finite and positive, got {factor}",
                self.task.id()
            )));
        }
        // SAFETY: only friction coefficients change; no size, index or address table.
        unsafe {
            for f in self.data.model_mut().geom_friction_mut() {
                f[0] *= factor;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Env;
    use crate::locomotion::Task;

    /// A step replayed from the recorded state is the step (the warm start is the only
    /// difference: a solver tolerance of 1e-8), and from the float32 observation it is
    /// the step up to that rounding.
    #[test]
    fn replay_from_the_state_before_a_step_repeats_the_step() {
        for task in Task::ALL {
            let mut env = Locomotion::new(task).unwrap();
            let mut sim = Locomotion::new(task).unwrap();
            let obs = env.reset_f64(Some(5));
            let nu = env.control_range().0.len();
            let mut obs32: Vec<f32> = obs.iter().map(|&x| x as f32).collect();
            for t in 0..30 {
                let a: Vec<f64> = (0..nu)
                    .map(|k| ((t * 7 + k * 3) % 11) as f64 / 5.0 - 1.0)
                    .collect();
                let (q, v) = (env.qpos().to_vec(), env.qvel().to_vec());
                let step = env.step_f64(&a).unwrap();
                let again = sim.replay_f64(&q, &v, &a).unwrap();
                assert!((again.reward - step.reward).abs() < 1e-9, "{task:?} {t}");
                for (x, y) in again.observation.iter().zip(&step.observation) {
                    assert!((x - y).abs() < 1e-7, "{task:?} {t}: {x} {y}");
                }
                // x is not observed: the replay from [0, obs] gives the same reward.
                let (q0, v0) = sim.state_from_observation(&obs32).unwrap();
                assert_eq!(q0[0], 0.0);
                // (A velocity at the observation's clip is not the state's.)
                if v0.iter().all(|x| x.abs() < 10.0) {
                    let from_obs = sim.replay_f64(&q0, &v0, &a).unwrap();
                    let d = (from_obs.reward - step.reward).abs();
                    assert!(d < 1e-4, "{task:?} {t}: {d}");
                }
                obs32 = step.observation.iter().map(|&x| x as f32).collect();
                if step.terminated {
                    break;
                }
            }
        }
    }

    #[test]
    fn a_heavier_torso_changes_the_dynamics_and_unknown_bodies_are_errors() {
        let mut a = Locomotion::new(Task::Hopper).unwrap();
        let mut b = Locomotion::new(Task::Hopper).unwrap();
        b.scale_body_mass("torso", 1.02).unwrap();
        assert!(b.scale_body_mass("no-such-body", 1.0).is_err());
        assert!(b.scale_body_mass("torso", 0.0).is_err());
        a.reset(Some(1));
        let (q, v) = (a.qpos().to_vec(), a.qvel().to_vec());
        let act = [0.5, -0.5, 0.25];
        let ra = a.replay_f64(&q, &v, &act).unwrap();
        let rb = b.replay_f64(&q, &v, &act).unwrap();
        let d = (ra.reward - rb.reward).abs();
        assert!(d > 1e-6 && d < 0.1, "{d}");
        assert!(a.sim_state().is_some());
        assert!(a.health_margin() > 0.0 && a.health_margin().is_finite());
    }
}
