//! Successor-state features of the reward model: the displacement of the recorded
//! simulator state over a row's step, for datasets that carry the state columns
//! (`qpos`, D4RL's `infos/qpos`; what `dataset collect` writes).
//!
//! Why: a locomotion reward pays the displacement of a coordinate the observation leaves
//! out. Gymnasium 1.4.0's `HalfCheetah-v5` and `Walker2d-v5` (`half_cheetah_v5.py`,
//! `walker2d_v5.py`, `step`) pay `x_velocity = (qpos[0] after − qpos[0] before) / dt`,
//! the x-velocity averaged over the `frame_skip` substeps, and the observation holds
//! `qpos[1:]` and `qvel` only. The endpoint velocities v, v′ of the row tell the mean of
//! the substeps in between only through the dynamics inside the step (contacts), which no
//! smooth function of (s, a, s′) of the row carries well: measured on 50 random
//! HalfCheetah-v5 episodes (dt = 0.05, 5 Euler substeps), the linear map on [x, x²]
//! leaves a median |e| of 0.9 % of the reward spread and a 99 % quantile of 7 %; a full
//! quadratic, or a 64-64 MLP on what the linear map leaves, only halves them. The state
//! before the *next* row of the episode is the state after this row's step, so
//! Δqpos = qpos(next row) − qpos(row) holds every coordinate's displacement, the one the
//! reward pays included, and the linear map on [x, Δqpos] and their squares fits the three
//! MuJoCo rewards to float32 storage noise (median |e| 2e-9 of the spread on Hopper,
//! Walker2d and HalfCheetah random data, measured with numpy least squares). Nothing here
//! names a task: it is one feature family for any dataset that records its state.
//!
//! A row has a successor when the next row of the file has the same episode and the next
//! step, its observation equals this row's next observation (bit for bit), and every
//! displacement is finite. The last row of an episode has none; the reward model scores
//! those rows with the features of the row alone.

use o2o_datasets::{Column, Dataset};

/// For the rows with a successor (ascending), the reward model's features `x` (`d` per
/// row, the rows of the whole dataset) followed by Δqpos standardised over those rows:
/// `(rows, features, width)`. `None` when the dataset has no state columns, a Discrete
/// observation, or no row with a successor.
pub(crate) fn with_displacement(
    ds: &Dataset,
    x: &[f32],
    d: usize,
) -> Option<(Vec<usize>, Vec<f32>, usize)> {
    let state = ds.state()?;
    let Column::Box { width, values: obs } = ds.observation() else {
        return None;
    };
    let Column::Box { values: next, .. } = ds.next_observation() else {
        return None;
    };
    let (w, nq) = (*width, state.nq());
    let (ep, step, qpos) = (ds.episode(), ds.step(), state.qpos());
    let n = ds.len();
    let mut rows = Vec::new();
    let mut delta: Vec<f64> = Vec::new();
    for i in 0..n.saturating_sub(1) {
        let j = i + 1;
        let continues = ep[j] == ep[i]
            && step[i].checked_add(1) == Some(step[j])
            && obs[j * w..(j + 1) * w] == next[i * w..(i + 1) * w];
        if !continues {
            continue;
        }
        let dq: Vec<f64> = (0..nq)
            .map(|k| qpos[j * nq + k] - qpos[i * nq + k])
            .collect();
        if dq.iter().all(|v| v.is_finite()) {
            rows.push(i);
            delta.extend(dq);
        }
    }
    if rows.is_empty() {
        return None;
    }
    let m = rows.len();
    let wd = d + nq;
    let mut out = vec![0f32; m * wd];
    for (r, &i) in rows.iter().enumerate() {
        out[r * wd..r * wd + d].copy_from_slice(&x[i * d..(i + 1) * d]);
    }
    for k in 0..nq {
        let col = || delta.iter().skip(k).step_by(nq);
        let mean = col().sum::<f64>() / m as f64;
        let sd = (col().map(|v| (v - mean).powi(2)).sum::<f64>() / m as f64).sqrt();
        for (r, v) in col().enumerate() {
            out[r * wd + d + k] = if sd > 0.0 {
                ((v - mean) / sd) as f32
            } else {
                0.0
            };
        }
    }
    Some((rows, out, wd))
}
