//! The `replay` detector's scores for a MuJoCo dataset: every row's residuals against
//! its replay ([`super::mujoco`]) judged by the nulls fitted on the dataset
//! ([`super::null`]), with the dataset-level finding of rewards tampered on most rows,
//! the details reports show, and the planted copies of the detection limit.

use o2o_datasets::Dataset;

use super::mujoco::{
    BonusConvention, Outcome, ReplayModel, Unreplayable, replay_rows, reward_unit,
};
use super::null::{self, Null};
use crate::limit::{Plant, score_plants};
use crate::stats::quantile;
use crate::{Result, Scores};

/// The detector's scores for a MuJoCo dataset.
pub(super) fn score(name: &str, ds: &Dataset, model: ReplayModel) -> Result<Scores> {
    Ok(score_fitted(name, ds, model)?.0)
}

/// The scores of a MuJoCo dataset and, under the same replay and fitted nulls, the
/// planted copies `plants` (the detection limit, [`crate::limit`]). A plant copies its
/// row's transition with another reward, so its replay is its row's: only the reward
/// residual changes, and nothing is simulated twice. Unreplayable rows give their plants
/// no evidence (p = 1), as they give the rows themselves.
pub(super) fn score_with_plants(
    name: &str,
    ds: &Dataset,
    model: ReplayModel,
    plants: &[Plant],
) -> Result<(Scores, Vec<f64>)> {
    let (real, fitted) = score_fitted(name, ds, model)?;
    let Some((rows, reward_null, next_null)) = fitted else {
        return Ok((real, vec![1.0; plants.len()]));
    };
    let from_state = ds.state().is_some();
    let p = score_plants(name, rows.len(), plants, |pl| match rows[pl.row] {
        Outcome::Row {
            reward,
            reward_sens,
            next_units,
            ..
        } => {
            let ru = (pl.reward as f64 - reward).abs() / reward_unit(pl.reward, reward_sens);
            let pr = reward_null.reward_p_value(ru, null::reproduced(from_state, next_units));
            (2.0 * pr.min(next_null.p_value(next_units))).min(1.0)
        }
        Outcome::Skip(_) => 1.0,
    })?;
    Ok((real, p))
}

/// What [`score_fitted`] keeps for plants: every row's outcome and the two fitted nulls.
type Fitted = (Vec<Outcome>, Null, Null);

fn score_fitted(name: &str, ds: &Dataset, model: ReplayModel) -> Result<(Scores, Option<Fitted>)> {
    let n = ds.len();
    let (rows, convention) = match replay_rows(ds, model) {
        Ok(rows) => rows,
        Err(why) => return Ok((Scores::skipped(name, n, why), None)),
    };
    let r = ds.reward();
    // Residuals of the replayed rows, in float32 units of the stored value.
    let mut reward_units = Vec::with_capacity(n);
    let mut next_units = Vec::with_capacity(n);
    let mut reward_abs = Vec::with_capacity(n);
    let mut next_abs = Vec::with_capacity(n);
    let mut skipped = [0usize; Unreplayable::ALL.len()];
    for (i, o) in rows.iter().enumerate() {
        match *o {
            Outcome::Row {
                reward,
                reward_sens,
                next_units: nu,
                next_abs: na,
                ..
            } => {
                let d = (r[i] as f64 - reward).abs();
                reward_abs.push(d);
                reward_units.push(d / reward_unit(r[i], reward_sens));
                next_units.push(nu);
                next_abs.push(na);
            }
            Outcome::Skip(why) => skipped[why as usize] += 1,
        }
    }
    let replayed = reward_units.len();
    let summary = Summary {
        model,
        convention,
        skipped: &skipped,
        replayed,
    };
    if replayed == 0 {
        let mut s = Scores::skipped(name, n, "no row could be replayed");
        s.details = Some(details(ds, &summary, None, None, &[], &[]));
        return Ok((s, None));
    }
    let fitted_reward = null::fit(&reward_units);
    let next_null = null::fit(&next_units);
    // Most rows' rewards off while the next observations replay to float noise: a
    // finding about the dataset, and every row judged against the float-noise null.
    let tampered = null::tampering(fitted_reward, next_null);
    let reward_null = if tampered {
        null::float_noise_null(fitted_reward, next_null)
    } else {
        fitted_reward
    };
    let from_state = ds.state().is_some();
    let mut out = Scores::new(name, n);
    if tampered {
        out.finding = Some(format!(
            "rewards tampered on most rows: the reward residual's median |Δ| {:.2e} is {:.1e} × the float32 noise while next observations replay to float noise (median |Δ| {:.2e}, {:.2} noise units) under {task}, so the data are {task}'s and their rewards are not (tampered, or computed by another reward function); every row is judged against the float32 noise",
            quantile(&reward_abs, 0.5),
            fitted_reward.fitted / reward_null.scale,
            quantile(&next_abs, 0.5),
            next_null.fitted,
            task = model.task.id()
        ));
    }
    // The replayed reward, what reports plot the stored one against (NaN: unreplayable).
    out.expected = Some(
        rows.iter()
            .map(|o| match o {
                Outcome::Row { reward, .. } => *reward,
                Outcome::Skip(_) => f64::NAN,
            })
            .collect(),
    );
    for (i, o) in rows.iter().enumerate() {
        let Outcome::Row {
            reward,
            reward_sens,
            next_units: nu,
            next_index,
            next_abs: na,
            ..
        } = *o
        else {
            continue;
        };
        let d = r[i] as f64 - reward;
        let ru = d.abs() / reward_unit(r[i], reward_sens);
        let reproduced = null::reproduced(from_state, nu);
        let (pr, ps) = (
            reward_null.reward_p_value(ru, reproduced),
            next_null.p_value(nu),
        );
        // Bonferroni over the row's two tests.
        let p = (2.0 * pr.min(ps)).min(1.0);
        out.p_value[i] = p;
        out.score[i] = -p.max(1e-300).log10();
        let mut why = Vec::new();
        if pr < null::REASON_P {
            why.push(format!(
                "reward off the replay: stored {} where {} replays {} (|Δ| {:.3e}, {:.3e} × the {} noise)",
                r[i],
                model.task.id(),
                reward as f32,
                d.abs(),
                ru / reward_null.scale,
                if tampered || reward_null.rounding_tail(reproduced) {
                    "float32"
                } else {
                    "fitted"
                }
            ));
        }
        if ps < null::REASON_P {
            why.push(format!(
                "next_observation off the replay: entry {next_index} differs by {na:.3e} ({:.3e} × the fitted noise)",
                nu / next_null.scale
            ));
        }
        if !why.is_empty() {
            out.reason[i] = Some(why.join("; "));
        }
    }
    out.details = Some(details(
        ds,
        &summary,
        Some((reward_null, tampered)),
        Some(next_null),
        &reward_abs,
        &next_abs,
    ));
    Ok((out, Some((rows, reward_null, next_null))))
}

/// What [`details`] says of every replay, whatever its residuals.
struct Summary<'a> {
    model: ReplayModel,
    convention: BonusConvention,
    skipped: &'a [usize],
    replayed: usize,
}

fn details(
    ds: &Dataset,
    summary: &Summary<'_>,
    reward_null: Option<(Null, bool)>,
    next_null: Option<Null>,
    reward_abs: &[f64],
    next_abs: &[f64],
) -> serde_json::Value {
    let Summary {
        model,
        convention,
        skipped,
        replayed,
    } = *summary;
    let unreplayable: serde_json::Map<String, serde_json::Value> = Unreplayable::ALL
        .iter()
        .zip(skipped)
        .filter(|(_, k)| **k > 0)
        .map(|(why, k)| {
            (
                serde_json::to_value(why)
                    .ok()
                    .and_then(|v| v.as_str().map(String::from))
                    .unwrap_or_default(),
                serde_json::json!(k),
            )
        })
        .collect();
    let reward_q = null::quantiles(reward_abs, reward_null.map(|(n, _)| n));
    let next_q = null::quantiles(next_abs, next_null);
    serde_json::json!({
        "model": model.describe(),
        "model_matches_env_id": model.exact,
        "healthy_bonus_convention": convention.describe(),
        "rewards_tampered_on_most_rows": reward_null.map(|(_, t)| t),
        "replayed_from": if ds.state().is_some() { "qpos/qvel columns" } else { "observations (x = 0)" },
        "replayed": replayed,
        "unreplayable": unreplayable,
        "reward_residual": reward_q,
        "next_observation_residual": next_q,
    })
}
