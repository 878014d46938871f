//! D4RL's flat layout (one array per key, one row per transition) turned into our
//! episodes: shared by the HDF5 and the `.npz` importers.

use std::path::Path;

use crate::import::notes::Notes;
use crate::{Column, Columns, DatasetError, Result};

/// A row-major 2-D float array: `rows × width` values.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Matrix {
    /// Values per row.
    pub width: usize,
    /// Scalar shape of one row (`[11]`; `[3, 4]` for an image-like row).
    pub row_shape: Vec<usize>,
    /// The values.
    pub values: Vec<f32>,
}

impl Matrix {
    pub fn rows(&self) -> usize {
        self.values.len() / self.width.max(1)
    }
    fn row(&self, i: usize) -> &[f32] {
        &self.values[i * self.width..(i + 1) * self.width]
    }
}

/// The D4RL keys, read and type-checked but not yet checked against each other.
#[derive(Debug, Clone)]
pub(crate) struct Flat {
    pub observations: Matrix,
    pub actions: Matrix,
    pub rewards: Vec<f32>,
    pub terminals: Vec<bool>,
    /// Absent in some D4RL files (the `-v0` replay datasets, D4RL #162).
    pub timeouts: Option<Vec<bool>>,
    /// Absent in some D4RL files (antmaze, `-v0`).
    pub next_observations: Option<Matrix>,
}

/// The columns built from a [`Flat`], and the row of the source each comes from.
#[derive(Debug)]
pub(crate) struct Assembled {
    pub columns: Columns,
    /// The source row of each row of `columns`.
    pub source_rows: Vec<usize>,
    pub obs_shape: Vec<usize>,
    pub act_shape: Vec<usize>,
}

/// Checks the keys against each other and builds episodes.
///
/// Episodes end at `terminals | timeouts` (D4RL's convention, also d3rlpy's and
/// CORL's). Without `timeouts`, a timeout is derived every `time_limit` steps of an
/// episode, as D4RL's `qlearning_dataset` does with `env._max_episode_steps`; without a
/// known limit there are none. Without `next_observations`, they are the next row's
/// observation inside the episode; the last row of an episode that ends by a timeout
/// (or by the end of the file) has no next observation and is dropped, and the row
/// before it becomes the episode's last, with `timeout` set (d3rlpy and CORL drop it
/// too); a terminal row is kept with an all-zero next observation, as d3rlpy's
/// transition picker does (it is never bootstrapped from).
pub(crate) fn assemble(
    f: Flat,
    time_limit: Option<u32>,
    path: &Path,
    notes: &mut Notes,
) -> Result<Assembled> {
    let n = f.observations.rows();
    let lens = [
        ("actions", f.actions.rows()),
        ("rewards", f.rewards.len()),
        ("terminals", f.terminals.len()),
        ("timeouts", f.timeouts.as_ref().map_or(n, Vec::len)),
        (
            "next_observations",
            f.next_observations.as_ref().map_or(n, Matrix::rows),
        ),
    ];
    for (key, len) in lens {
        if len != n {
            return Err(DatasetError::source(
                path,
                key,
                format!(
                    "has {len} rows but `observations` has {n}; every key needs one row per transition"
                ),
            ));
        }
    }
    if let Some(next) = &f.next_observations
        && next.row_shape != f.observations.row_shape
    {
        return Err(DatasetError::source(
            path,
            "next_observations",
            format!(
                "rows of shape {:?} but `observations` rows have shape {:?}",
                next.row_shape, f.observations.row_shape
            ),
        ));
    }
    if u32::try_from(n).is_err() {
        return Err(DatasetError::source(
            path,
            "observations",
            format!("{n} rows; at most {} are supported", u32::MAX),
        ));
    }
    let bad: Vec<usize> = (0..n).filter(|&i| !f.rewards[i].is_finite()).collect();
    if let Some(&first) = bad.first() {
        return Err(DatasetError::source(
            path,
            "rewards",
            format!(
                "{} NaN or infinite value{} (first at row {first}); rewards must be finite",
                bad.len(),
                if bad.len() == 1 { "" } else { "s" }
            ),
        ));
    }

    let timeouts = match f.timeouts {
        Some(t) => t,
        None => derive_timeouts(&f.terminals, time_limit, notes),
    };
    let both = (0..n).filter(|&i| f.terminals[i] && timeouts[i]).count();
    if both > 0 {
        notes.note(format!(
            "{both} rows have both `terminals` and `timeouts` set (d3rlpy #463); kept as terminal"
        ));
    }

    let width = f.observations.width;
    let obs_shape = f.observations.row_shape.clone();
    let act_shape = f.actions.row_shape.clone();
    let mut columns = Columns {
        episode: Vec::with_capacity(n),
        step: Vec::with_capacity(n),
        observation: Column::Box {
            width,
            values: Vec::new(),
        },
        action: Column::Box {
            width: f.actions.width,
            values: Vec::new(),
        },
        reward: Vec::with_capacity(n),
        next_observation: Column::Box {
            width,
            values: Vec::new(),
        },
        terminal: Vec::with_capacity(n),
        timeout: Vec::with_capacity(n),
    };

    let mut source_rows = Vec::with_capacity(n);
    match f.next_observations {
        Some(next) => {
            // Every row is kept as it is: the arrays move into the columns.
            let mut episode = 0u32;
            let mut step = 0u32;
            source_rows.extend(0..n);
            for (&term, &tout) in f.terminals.iter().zip(&timeouts) {
                columns.episode.push(episode);
                columns.step.push(step);
                step += 1;
                if term || tout {
                    episode += 1;
                    step = 0;
                }
            }
            if n > 0 && !(f.terminals[n - 1] || timeouts[n - 1]) {
                notes.note(format!(
                    "the last episode ({step} rows) ends with the file, without terminal or timeout"
                ));
            }
            columns.observation = Column::Box {
                width,
                values: f.observations.values,
            };
            columns.action = Column::Box {
                width: f.actions.width,
                values: f.actions.values,
            };
            columns.next_observation = Column::Box {
                width,
                values: next.values,
            };
            columns.reward = f.rewards;
            columns.terminal = f.terminals;
            columns.timeout = timeouts;
        }
        None => {
            let mut obs = Vec::with_capacity(f.observations.values.len());
            let mut next = Vec::with_capacity(f.observations.values.len());
            let mut act = Vec::with_capacity(f.actions.values.len());
            let zeros = vec![0.0f32; width];
            let (mut episode, mut dropped, mut zero_next) = (0u32, 0usize, 0usize);
            let mut start = 0;
            while start < n {
                let mut end = start; // inclusive
                while end + 1 < n && !(f.terminals[end] || timeouts[end]) {
                    end += 1;
                }
                let terminal_end = f.terminals[end];
                let last_kept = if terminal_end {
                    Some(end)
                } else {
                    end.checked_sub(1)
                };
                if let Some(last) = last_kept.filter(|&l| l >= start) {
                    for i in start..=last {
                        source_rows.push(i);
                        columns.episode.push(episode);
                        columns.step.push((i - start) as u32);
                        obs.extend_from_slice(f.observations.row(i));
                        act.extend_from_slice(f.actions.row(i));
                        columns.reward.push(f.rewards[i]);
                        if i < end {
                            next.extend_from_slice(f.observations.row(i + 1));
                        } else {
                            next.extend_from_slice(&zeros);
                            zero_next += 1;
                        }
                        columns.terminal.push(i == end && terminal_end);
                        columns.timeout.push(i == last && !terminal_end);
                    }
                    episode += 1;
                }
                if !terminal_end {
                    dropped += 1;
                }
                start = end + 1;
            }
            notes.derive(format!(
                "`next_observations` absent: derived from the next row inside each episode; \
                 {dropped} last rows of episodes ending by timeout or end of file dropped (no next \
                 observation; d3rlpy and CORL drop them too), the row before each marked timeout; \
                 {zero_next} terminal rows got an all-zero next observation (d3rlpy's convention)"
            ));
            notes.rows_dropped = dropped as u64;
            columns.observation = Column::Box { width, values: obs };
            columns.action = Column::Box {
                width: f.actions.width,
                values: act,
            };
            columns.next_observation = Column::Box {
                width,
                values: next,
            };
        }
    }
    Ok(Assembled {
        columns,
        source_rows,
        obs_shape,
        act_shape,
    })
}

/// Timeouts every `time_limit` steps since the last episode end, as D4RL's
/// `qlearning_dataset` derives them for files without `timeouts`.
fn derive_timeouts(terminals: &[bool], time_limit: Option<u32>, notes: &mut Notes) -> Vec<bool> {
    let mut out = vec![false; terminals.len()];
    let Some(limit) = time_limit.filter(|&l| l > 0) else {
        notes.warn(
            "timeout",
            0,
            vec![],
            "the source has no `timeouts` and the env's time limit is unknown: episodes end only \
             at terminals, so truncated episodes run together (cf. D4RL #162); give the env id"
                .to_string(),
        );
        return out;
    };
    let mut step = 0u32;
    let mut rows = Vec::new();
    for (i, &t) in terminals.iter().enumerate() {
        step += 1;
        if t {
            step = 0;
        } else if step == limit {
            out[i] = true;
            rows.push(i as u64);
            step = 0;
        }
    }
    let count = rows.len() as u64;
    rows.truncate(crate::validate::FIRST_ROWS);
    notes.warn(
        "timeout",
        count,
        rows,
        format!(
            "the source has no `timeouts` (cf. D4RL #162): derived one every {limit} steps without a \
             terminal, as D4RL's qlearning_dataset does (rows are source rows)"
        ),
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat(n: usize, terminals: &[usize], timeouts: Option<&[usize]>, next: bool) -> Flat {
        let obs: Vec<f32> = (0..n * 2).map(|x| x as f32).collect();
        let set = |idx: &[usize]| {
            let mut v = vec![false; n];
            for &i in idx {
                v[i] = true;
            }
            v
        };
        Flat {
            observations: Matrix {
                width: 2,
                row_shape: vec![2],
                values: obs.clone(),
            },
            actions: Matrix {
                width: 1,
                row_shape: vec![1],
                values: (0..n).map(|x| x as f32).collect(),
            },
            rewards: (0..n).map(|x| x as f32 * 0.5).collect(),
            terminals: set(terminals),
            timeouts: timeouts.map(set),
            next_observations: next.then(|| Matrix {
                width: 2,
                row_shape: vec![2],
                values: obs.iter().map(|x| x + 2.0).collect(),
            }),
        }
    }

    #[test]
    fn with_next_observations_every_row_is_kept_and_episodes_split_at_terminal_or_timeout() {
        let mut notes = Notes::default();
        let a = assemble(
            flat(6, &[1], Some(&[3]), true),
            None,
            Path::new("x"),
            &mut notes,
        )
        .unwrap();
        assert_eq!(a.columns.episode, vec![0, 0, 1, 1, 2, 2]);
        assert_eq!(a.columns.step, vec![0, 1, 0, 1, 0, 1]);
        assert_eq!(a.columns.reward.len(), 6);
        assert!(notes.notes.iter().any(|n| n.contains("ends with the file")));
    }

    #[test]
    fn without_next_observations_timeout_rows_are_dropped_and_terminal_rows_kept() {
        // rows 0 1 | 2 3 4 | 5 6 ; terminal at 1, timeout at 4, file ends at 6
        let mut notes = Notes::default();
        let a = assemble(
            flat(7, &[1], Some(&[4]), false),
            None,
            Path::new("x"),
            &mut notes,
        )
        .unwrap();
        let c = &a.columns;
        assert_eq!(c.episode, vec![0, 0, 1, 1, 2]);
        assert_eq!(c.reward, vec![0.0, 0.5, 1.0, 1.5, 2.5]);
        assert_eq!(c.terminal, vec![false, true, false, false, false]);
        assert_eq!(c.timeout, vec![false, false, false, true, true]);
        let Column::Box { values, .. } = &c.next_observation else {
            panic!()
        };
        // row 0 → obs of row 1; row 1 terminal → zeros; row 2 → row 3; row 3 → row 4.
        assert_eq!(&values[..4], &[2.0, 3.0, 0.0, 0.0]);
        assert_eq!(&values[4..8], &[6.0, 7.0, 8.0, 9.0]);
        assert_eq!(notes.rows_dropped, 2);
    }

    #[test]
    fn missing_timeouts_are_derived_at_the_time_limit() {
        let mut notes = Notes::default();
        let a = assemble(
            flat(7, &[1], None, true),
            Some(2),
            Path::new("x"),
            &mut notes,
        )
        .unwrap();
        // terminal at 1; then 2 3 → timeout at 3; 4 5 → timeout at 5; 6 runs off.
        assert_eq!(
            a.columns.timeout,
            vec![false, false, false, true, false, true, false]
        );
        let w = &notes.findings[0];
        assert_eq!((w.count, w.rows.clone()), (2, vec![3, 5]));
    }

    #[test]
    fn mismatched_lengths_and_nan_rewards_name_the_key() {
        let mut f = flat(4, &[], None, true);
        f.actions.values.pop();
        let e = assemble(f, None, Path::new("d.hdf5"), &mut Notes::default()).unwrap_err();
        assert!(
            e.to_string()
                .contains("`actions`: has 3 rows but `observations` has 4"),
            "{e}"
        );
        let mut f = flat(4, &[], None, true);
        f.rewards[2] = f32::NAN;
        let e = assemble(f, None, Path::new("d.hdf5"), &mut Notes::default()).unwrap_err();
        assert!(
            e.to_string()
                .contains("`rewards`: 1 NaN or infinite value (first at row 2)"),
            "{e}"
        );
    }
}
