//! One step replayed from a recorded state, for env-replay detection: the outcome
//! depends on the state, the action and the model only, never on earlier steps.
//!
//! These tasks are invariant under translation along x, the coordinate their
//! observations leave out: the floor is an infinite plane and the forward reward uses
//! only Δx over the step (`hopper_v5.py`, `half_cheetah_v5.py`, `walker2d_v5.py`,
//! `step`: `x_velocity = (x_position_after − x_position_before) / self.dt`). So a row
//! replays from `qpos = [0, observation positions]`, `qvel = observation velocities`.

use super::{Locomotion, RawStep};
use crate::{Result, RlError};

impl Locomotion {
    /// Gymnasium's `set_state(qpos, qvel)` followed by `step(action)`, with the
    /// constraint solver's warm start (`qacc_warmstart`, the previous step's
    /// acceleration) zeroed first, so the result does not depend on what this
    /// environment stepped before. `action` is not checked against the control range
    /// (the caller decides what an out-of-box action means).
    pub fn replay_f64(&mut self, qpos: &[f64], qvel: &[f64], action: &[f64]) -> Result<RawStep> {
        let (nq, nv) = (self.init_qpos.len(), self.init_qvel.len());
        if qpos.len() != nq || qvel.len() != nv {
            return Err(RlError::Config(format!(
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
        // `mj_forward` would change nothing but the time taken.
        self.step_f64(action)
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
            return Err(RlError::Config(format!(
                "{}: a mass factor must be finite and positive, got {factor}",
                self.task.id()
            )));
        }
        let id = self
            .data
            .model()
            .name_to_id(mujoco_rs::prelude::MjtObjBase::mjOBJ_BODY, body)
            .ok_or_else(|| {
                RlError::Config(format!("{}: no body named {body:?}", self.task.id()))
            })?;
        // SAFETY: only a mass changes; every size, index and address table of the model
        // stays as it was, as `model_mut` requires.
        unsafe {
            self.data.model_mut().body_mass_mut()[id] *= factor;
        }
        self.data.set_const();
        Ok(())
    }
}
