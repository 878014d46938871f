//! Replay of the MuJoCo locomotion tasks (Hopper, HalfCheetah, Walker2d v5) row by row.
//!
//! Each row restarts the simulator from its state before the step: the `qpos`/`qvel`
//! columns where the dataset has them (D4RL's `infos/qpos`, `infos/qvel`; what `dataset
//! collect` writes), else `qpos = [0, observation positions]`, `qvel = observation
//! velocities` (the tasks are invariant in the x-coordinate the observation omits, see
//! [`o2o_envs::Locomotion::replay_f64`]). It steps `frame_skip` substeps with the
//! stored action and recomputes the reward as Gymnasium's v5 `step` does (forward term
//! from Δx, healthy bonus after the step, control cost) and the next observation.
//!
//! Rows that cannot be replayed get no evidence and are counted by [`Unreplayable`]
//! reason: an observed velocity at the ±10 clip of Hopper and Walker2d (the true one is
//! unknown), a non-finite value, an action outside the task's box (Gymnasium v5 does not
//! clip actions; MuJoCo would clamp the control while the control cost used the raw
//! action), or a step the simulator cannot finish (a non-finite outcome).
//!
//! Rows are split into contiguous chunks, one simulator (`MjData`) per thread; each row's
//! outcome depends on the row only, so results are the same for every thread count.

use o2o_datasets::import::recognise;
use o2o_datasets::{Column, Dataset};
use o2o_envs::{Locomotion, Task};
use serde::Serialize;

/// Which simulator replays a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReplayModel {
    /// The task whose v5 model replays the rows.
    pub task: Task,
    /// Whether the dataset's `o2o.env` is the task's own id (`Hopper-v5`); `false` for
    /// another id of its family (D4RL's `hopper-medium-v2`, Gym's `Hopper-v3`), whose
    /// data may come from another simulator version.
    pub exact: bool,
}

impl ReplayModel {
    /// The model for an `o2o.env` id: the v5 task itself, or the v5 model of the D4RL
    /// family the id names; `None` for other environments.
    pub fn for_env(id: &str) -> Option<Self> {
        if let Some(task) = Task::from_id(id) {
            return Some(ReplayModel { task, exact: true });
        }
        let task = match recognise(id)?.name {
            "hopper" => Task::Hopper,
            "halfcheetah" => Task::HalfCheetah,
            "walker2d" => Task::Walker2d,
            _ => return None,
        };
        Some(ReplayModel { task, exact: false })
    }

    /// What replayed the data, for reports.
    pub fn describe(&self) -> String {
        format!(
            "{} (MuJoCo {}, gymnasium 1.4.0 MJCF)",
            self.task.id(),
            o2o_envs::locomotion::mujoco_version()
        )
    }
}

/// Why a row gets no evidence from replay.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Unreplayable {
    /// An observed velocity at the observation's ±10 clip (Hopper, Walker2d) and no
    /// `qvel` column: the true velocity is unknown.
    VelocityAtClip,
    /// A NaN or infinite value in the row or its state.
    NonFinite,
    /// An action outside the task's box.
    ActionOutsideBox,
    /// The simulator's step gave a non-finite reward or observation.
    Diverged,
}

impl Unreplayable {
    /// Every reason, in report order.
    pub const ALL: [Unreplayable; 4] = [
        Unreplayable::VelocityAtClip,
        Unreplayable::NonFinite,
        Unreplayable::ActionOutsideBox,
        Unreplayable::Diverged,
    ];

    /// A short human description.
    pub fn describe(self) -> &'static str {
        match self {
            Unreplayable::VelocityAtClip => "an observed velocity at the ±10 clip",
            Unreplayable::NonFinite => "a non-finite value",
            Unreplayable::ActionOutsideBox => "an action outside the box",
            Unreplayable::Diverged => "a non-finite simulator outcome",
        }
    }
}

/// The outcome of one row's replay.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Outcome {
    /// Replayed.
    Row {
        /// The replayed reward.
        reward: f64,
        /// How much float32 rounding of the observation moves it (0 from a state).
        reward_sens: f64,
        /// The next-observation entry furthest off the replay, in float32 units of the
        /// stored value (|Δ| / (ε₃₂ · (1 + |stored|))), and its index.
        next_units: f64,
        /// The index of that entry.
        next_index: usize,
        /// |Δ| of that entry.
        next_abs: f64,
        /// Whether the replayed step ends the episode (unhealthy after the step).
        terminated: bool,
    },
    /// Not replayable.
    Skip(Unreplayable),
}

/// f32's machine epsilon, the unit of the float32 rounding floor (a stored value `x`
/// carries an error ≤ ε₃₂·|x|/2).
pub(super) const EPS32: f64 = f32::EPSILON as f64;

/// Distance to a health-range edge below which the replay defers to the row's
/// `terminal` flag: 1e-5, a hundred times the rounding error a float32 observation
/// carries into the torso height after one step (≲ 1e-7, see [`super::null`]).
const HEALTH_EDGE: f64 = 1e-5;

/// Residual, in float32 units, up to which a row's sensitivity to rounding is not
/// measured (see [`replay_row`]).
const LAZY_UNITS: f64 = 2.0;

/// Replays every row of `ds` with `model`; `Err` = why the dataset does not fit it.
pub(super) fn replay_all(ds: &Dataset, model: ReplayModel) -> Result<Vec<Outcome>, String> {
    let probe = Locomotion::new(model.task).map_err(|e| e.to_string())?;
    let (nq, nv) = (probe.qpos().len(), probe.qvel().len());
    let nu = probe.control_range().0.len();
    let (Column::Box { width: ow, .. }, Column::Box { width: aw, .. }) =
        (ds.observation(), ds.action())
    else {
        return Err("needs Box observations and actions".into());
    };
    if *ow != nq - 1 + nv || *aw != nu {
        return Err(format!(
            "observations of width {ow} and actions of width {aw} do not fit {} ({} and {nu})",
            model.task.id(),
            nq - 1 + nv
        ));
    }
    if let Some(st) = ds.state() {
        if st.nq() != nq || st.nv() != nv {
            return Err(format!(
                "columns qpos/qvel of widths {}/{} do not fit {} ({nq}/{nv})",
                st.nq(),
                st.nv(),
                model.task.id()
            ));
        }
    }
    drop(probe);
    let n = ds.len();
    let threads = std::thread::available_parallelism()
        .map(|t| t.get())
        .unwrap_or(1)
        .min(n.div_ceil(2048))
        .max(1);
    let chunk = n.div_ceil(threads).max(1);
    let parts: Vec<Result<Vec<Outcome>, String>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..n)
            .step_by(chunk)
            .map(|start| {
                let end = (start + chunk).min(n);
                scope.spawn(move || -> Result<Vec<Outcome>, String> {
                    let mut env = Locomotion::new(model.task).map_err(|e| e.to_string())?;
                    (start..end).map(|i| replay_row(&mut env, ds, i)).collect()
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err("a replay thread panicked".into()))
            })
            .collect()
    });
    let mut out = Vec::with_capacity(n);
    for p in parts {
        out.extend(p?);
    }
    Ok(out)
}

/// `(qpos, qvel)` moved to a corner of the float32 rounding cell of the observation
/// they came from: every entry but the omitted x by ± half its float32 spacing, the
/// signs drawn from SplitMix64 of (row, entry) so that the result is the same on every
/// run and thread.
fn rounding_corner(qpos: &[f64], qvel: &[f64], row: usize) -> (Vec<f64>, Vec<f64>) {
    let mut h = (row as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03;
    let mut sign = move || {
        // SplitMix64 (Steele, Lea, Flood 2014).
        h = h.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = h;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        if (z ^ (z >> 31)) & 1 == 0 { 1.0 } else { -1.0 }
    };
    let mut nudge = |x: f64| {
        let f = x as f32;
        let spacing = (f32::from_bits(f.to_bits() + 1) - f).abs() as f64;
        x + sign() * 0.5 * spacing
    };
    let p = std::iter::once(qpos[0])
        .chain(qpos[1..].iter().map(|&x| nudge(x)))
        .collect();
    let v = qvel.iter().map(|&x| nudge(x)).collect();
    (p, v)
}

fn row(col: &Column, i: usize) -> &[f32] {
    match col {
        Column::Box { width, values } => values.get(i * width..(i + 1) * width).unwrap_or_default(),
        Column::Discrete(_) => &[],
    }
}

fn replay_row(env: &mut Locomotion, ds: &Dataset, i: usize) -> Result<Outcome, String> {
    let (obs, act, next) = (
        row(ds.observation(), i),
        row(ds.action(), i),
        row(ds.next_observation(), i),
    );
    let r = ds.reward()[i];
    let finite = |x: &[f32]| x.iter().all(|v| v.is_finite());
    if !(finite(obs) && finite(act) && finite(next) && r.is_finite()) {
        return Ok(Outcome::Skip(Unreplayable::NonFinite));
    }
    let (lo, hi) = env.control_range();
    if act
        .iter()
        .zip(lo.iter().zip(hi))
        .any(|(&a, (&l, &h))| !(l..=h).contains(&(a as f64)))
    {
        return Ok(Outcome::Skip(Unreplayable::ActionOutsideBox));
    }
    let from_state = ds.state().is_some();
    let (qpos, qvel) = match ds.state().and_then(|s| s.get(i)) {
        Some((p, v)) => {
            if !(p.iter().all(|x| x.is_finite()) && v.iter().all(|x| x.is_finite())) {
                return Ok(Outcome::Skip(Unreplayable::NonFinite));
            }
            (p.to_vec(), v.to_vec())
        }
        None => {
            let Some((p, v)) = env.state_from_observation(obs) else {
                return Err(format!("row {i}: observation of the wrong width"));
            };
            if let Some(c) = env.config().clip_qvel {
                if v.iter().any(|x| x.abs() >= c) {
                    return Ok(Outcome::Skip(Unreplayable::VelocityAtClip));
                }
            }
            (p, v)
        }
    };
    let a: Vec<f64> = act.iter().map(|&x| x as f64).collect();
    let raw = env
        .replay_f64(&qpos, &qvel, &a)
        .map_err(|e| e.to_string())?;
    if !raw.reward.is_finite() || raw.observation.iter().any(|x| !x.is_finite()) {
        return Ok(Outcome::Skip(Unreplayable::Diverged));
    }
    let (mut reward, mut terminated) = (raw.reward, raw.terminated);
    // A replay within rounding of a health edge cannot tell which side the recorded
    // step fell on; the row's own `terminal` (= unhealthy, for these tasks) says.
    let (terminates, bonus) = (
        env.config().terminate_when_unhealthy,
        env.config().healthy_reward,
    );
    if terminates && raw.terminated != ds.terminal()[i] && env.health_margin() < HEALTH_EDGE {
        reward += if raw.terminated { bonus } else { -bonus };
        terminated = ds.terminal()[i];
    }
    // How far float32 rounding of the observation can move this row's outcome: the
    // same step from a corner of the observation's rounding cell (each entry moved by
    // half its float32 spacing, signs from a hash of the row and entry). Contacts make
    // some states far more sensitive than others (HalfCheetah: 200× the median).
    // Only rows off by more than rounding alone explains need it: a row within
    // `LAZY_UNITS` of its floor has no evidence either way (t₃ p ≥ 0.18), and the second
    // replay would only shrink its residual further. Most clean rows are such rows, so
    // this halves the cost of a scan.
    let floor_units = {
        let ru = (ds.reward()[i] as f64 - reward).abs() / reward_unit(ds.reward()[i], 0.0);
        let nu = next
            .iter()
            .zip(&raw.observation)
            .map(|(&s, &p)| (s as f64 - p).abs() / (EPS32 * (1.0 + (s as f64).abs())))
            .fold(0.0f64, f64::max);
        ru.max(nu)
    };
    let (reward_sens, next_sens) = if from_state || floor_units <= LAZY_UNITS {
        (0.0, vec![0.0; next.len()])
    } else {
        let (qp, qv) = rounding_corner(&qpos, &qvel, i);
        let alt = env.replay_f64(&qp, &qv, &a).map_err(|e| e.to_string())?;
        if !alt.reward.is_finite() || alt.observation.iter().any(|x| !x.is_finite()) {
            return Ok(Outcome::Skip(Unreplayable::Diverged));
        }
        let sens = raw
            .observation
            .iter()
            .zip(&alt.observation)
            .map(|(x, y)| (x - y).abs())
            .collect();
        // The health bonus is a step function: its flip is not rounding noise.
        let flip = if alt.terminated != raw.terminated {
            bonus
        } else {
            0.0
        };
        (((raw.reward - alt.reward).abs() - flip).abs(), sens)
    };
    let (mut next_units, mut next_index, mut next_abs) = (0.0f64, 0usize, 0.0f64);
    for (j, (&s, &p)) in next.iter().zip(&raw.observation).enumerate() {
        let d = (s as f64 - p).abs();
        let u = d / (EPS32 * (1.0 + (s as f64).abs()) + next_sens[j]);
        if u > next_units {
            (next_units, next_index, next_abs) = (u, j, d);
        }
    }
    Ok(Outcome::Row {
        reward,
        reward_sens,
        next_units,
        next_index,
        next_abs,
        terminated,
    })
}

/// How a dataset's rewards pay the healthy bonus on the step that ends an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum BonusConvention {
    /// Gymnasium v5: `healthy_reward · is_healthy` after the step, so 0 on that step.
    V5,
    /// Gym's and Gymnasium's v3/v4 (`hopper_v3.py`, `walker2d_v3.py`, `healthy_reward`:
    /// `float(self.is_healthy or self._terminate_when_unhealthy) · healthy_reward`), the
    /// tasks D4RL's `-v2` data came from: the bonus on every step, that one included.
    V3,
}

impl BonusConvention {
    /// For reports.
    pub(super) fn describe(self) -> &'static str {
        match self {
            BonusConvention::V5 => "v5 (no healthy bonus on the step that ends an episode)",
            BonusConvention::V3 => {
                "v3/v4 (healthy bonus on every step, the one that ends an episode included)"
            }
        }
    }
}

/// Replays every row ([`replay_all`]) and settles the healthy-bonus convention: a
/// dataset under its v5 id is judged by v5's; a D4RL or older-Gym id of the family by
/// the convention most of its replayed episode-ending rows agree with (one dataset, one
/// task version), the bonus then added to those rows' replayed reward under v3's.
pub(super) fn replay_rows(
    ds: &Dataset,
    model: ReplayModel,
) -> Result<(Vec<Outcome>, BonusConvention), String> {
    let mut rows = replay_all(ds, model)?;
    let bonus = o2o_envs::LocomotionConfig::v5(model.task).healthy_reward;
    if model.exact || bonus == 0.0 {
        return Ok((rows, BonusConvention::V5));
    }
    let r = ds.reward();
    let (mut v3, mut v5) = (0usize, 0usize);
    for (i, o) in rows.iter().enumerate() {
        if let Outcome::Row {
            reward,
            terminated: true,
            ..
        } = *o
        {
            let stored = r[i] as f64;
            if (stored - reward - bonus).abs() < (stored - reward).abs() {
                v3 += 1;
            } else {
                v5 += 1;
            }
        }
    }
    if v3 <= v5 {
        return Ok((rows, BonusConvention::V5));
    }
    for o in rows.iter_mut() {
        if let Outcome::Row {
            reward,
            terminated: true,
            ..
        } = o
        {
            *reward += bonus;
        }
    }
    Ok((rows, BonusConvention::V3))
}

/// The replayed reward of every row (`None` where a row is unreplayable), for datasets
/// that [`ReplayModel::for_env`] recognises; `None` for other datasets.
pub fn replayed_rewards(ds: &Dataset) -> Option<Vec<Option<f32>>> {
    let model = ReplayModel::for_env(&ds.meta().env)?;
    let (rows, _) = replay_rows(ds, model).ok()?;
    Some(
        rows.iter()
            .map(|o| match o {
                Outcome::Row { reward, .. } => Some(*reward as f32),
                Outcome::Skip(_) => None,
            })
            .collect(),
    )
}

/// A row's noise unit for its reward residual: the float32 rounding of the stored
/// reward, ε₃₂·(1 + |r|), plus how far rounding of the observation moves the replay.
pub(super) fn reward_unit(stored: f32, sens: f64) -> f64 {
    EPS32 * (1.0 + (stored as f64).abs()) + sens
}
