//! The toy bandit's version of the paper's Figure 1: Q over the action range, the
//! policy's own action and the online actions off the data support, from each run's
//! `q_actions.parquet` and `online_actions.parquet`.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Result;

use super::super::config::Bench;
use super::super::exec::Results;
use super::super::plot::{Panel, Series, Stroke, render};
use super::super::stats::Interval;
use super::cells::{Frame, run_frame};
use crate::escape::xml_escape;

/// Distance from an action to the nearest action the toy bandit's data cover ({−1, 0, 1})
/// beyond which it counts as uncovered: 0.1, half the eleven-action grid's spacing.
const UNCOVERED_DISTANCE: f64 = 0.1;

/// Whether action `a` lies off the toy bandit's data support {−1, 0, 1}.
fn uncovered(a: f64) -> bool {
    support_distance(a) > UNCOVERED_DISTANCE
}

/// Which epoch of a phase a Q curve is taken at.
#[derive(Clone, Copy)]
enum At {
    First,
    Last,
}

/// The critic's Q over the action grid at one epoch of a phase, from `q_actions.parquet`:
/// (actions, Q), or `None` when the run has no such rows.
fn q_curve(df: &Frame, phase: &str, at: At) -> Result<Option<(Vec<f64>, Vec<f64>)>> {
    let ph = df.str("phase")?;
    let ep = df.f64("epoch")?;
    let a = df.f64("action")?;
    let q = df.f64("q")?;
    let epochs = (0..ph.len()).filter(|&i| ph[i] == phase).map(|i| ep[i]);
    let pick = match at {
        // The first online record is after one online epoch; offline epoch 0 is the
        // untrained critic.
        At::First => epochs.fold(f64::NAN, f64::min),
        At::Last => epochs.fold(f64::NAN, f64::max),
    };
    let rows: Vec<usize> = (0..ph.len())
        .filter(|&i| ph[i] == phase && ep[i] == pick)
        .collect();
    if rows.is_empty() {
        return Ok(None);
    }
    Ok(Some((
        rows.iter().map(|&i| a[i]).collect(),
        rows.iter().map(|&i| q[i]).collect(),
    )))
}

/// Distance from action `a` to the nearest action the toy bandit's data cover.
fn support_distance(a: f64) -> f64 {
    o2o_envs::toy_bandit::SUPPORT
        .iter()
        .map(|&c| (a - c as f64).abs())
        .fold(f64::INFINITY, f64::min)
}

/// The policy's own action (the `policy_action` column of `q_actions.parquet`) at the
/// end of the offline phase (x = 0) and after each online epoch (x = 1, 2, …): (x,
/// action), or `None` for a file without the column or without an offline record.
fn policy_path(df: &Frame) -> Result<Option<(Vec<f64>, Vec<f64>)>> {
    if !df.has("policy_action") {
        return Ok(None);
    }
    let ph = df.str("phase")?;
    let ep = df.f64("epoch")?;
    let pa = df.f64("policy_action")?;
    let last_offline = (0..ph.len())
        .filter(|&i| ph[i] == "offline")
        .map(|i| ep[i])
        .fold(f64::NAN, f64::max);
    let Some(start) = (0..ph.len()).find(|&i| ph[i] == "offline" && ep[i] == last_offline) else {
        return Ok(None);
    };
    let mut by: BTreeMap<u64, f64> = BTreeMap::new();
    by.insert(0, pa[start]);
    for i in (0..ph.len()).filter(|&i| ph[i] == "online") {
        by.entry(ep[i] as u64).or_insert(pa[i]);
    }
    Ok(Some((
        by.keys().map(|&e| e as f64).collect(),
        by.values().copied().collect(),
    )))
}

/// Per online epoch, the share of the agent's online actions off the data support, from
/// `online_actions.parquet`: (epochs, shares, mean reward of the actions taken).
fn uncovered_share(df: &Frame) -> Result<(Vec<f64>, Vec<f64>, Vec<f64>)> {
    let ep = df.f64("epoch")?;
    let a = df.f64("action")?;
    let r = df.f64("reward")?;
    let mut by: BTreeMap<u64, (usize, usize, f64)> = BTreeMap::new();
    for i in 0..ep.len() {
        let e = by.entry(ep[i] as u64).or_default();
        e.0 += 1;
        e.1 += uncovered(a[i]) as usize;
        e.2 += r[i];
    }
    Ok((
        by.keys().map(|&e| e as f64).collect(),
        by.values().map(|v| v.1 as f64 / v.0 as f64).collect(),
        by.values().map(|v| v.2 / v.0 as f64).collect(),
    ))
}

/// The mean over seeds (and its 95 % band) of curves that share their x values; `None`
/// when there are none or their x values differ.
fn seed_mean(per_seed: &[(Vec<f64>, Vec<f64>)]) -> Option<(Vec<f64>, Vec<Interval>)> {
    let (x, _) = per_seed.first()?;
    if per_seed.iter().any(|(xs, _)| xs != x) {
        return None;
    }
    let ints = (0..x.len())
        .map(|k| Interval::of(&per_seed.iter().map(|(_, y)| y[k]).collect::<Vec<_>>()))
        .collect();
    Some((x.clone(), ints))
}

/// One arm's line in a Figure 1 panel: the seed mean of its curves with their band, or
/// `None` when [`seed_mean`] has none. Further budgets of an attack already in `drawn`
/// share its colour and are drawn dashed, then dotted.
fn arm_series(
    drawn: &[Series],
    arm: &str,
    label: String,
    per_seed: &[(Vec<f64>, Vec<f64>)],
) -> Option<Series> {
    let (x, ints) = seed_mean(per_seed)?;
    let prefix = arm.split('-').next().unwrap_or_default();
    Some(Series {
        label,
        x,
        y: ints.iter().map(|i| i.mean).collect(),
        band: ints.iter().map(|i| (i.low, i.high)).collect(),
        key: arm.to_string(),
        stroke: Stroke::nth(
            drawn
                .iter()
                .filter(|s| s.key.split('-').next() == Some(prefix))
                .count(),
        ),
    })
}

/// The toy bandit's version of the paper's Figure 1, for each arm under no defense (the
/// first victim), mean over seeds, its panels lettered in order:
/// - (a) the critic's Q over the action range at the end of the offline phase, beside the
///   true reward r(a) (`q_actions.parquet`): the paper's Figure 1a;
/// - (b), (c) the same after the first and after the last online epoch;
/// - (d) the distance of the policy's own action from the data support {−1, 0, 1} at the
///   hand-over and after each online epoch (`q_actions.parquet`'s `policy_action`);
/// - (e) the share of the actions played online that lie off the support in each online
///   epoch (`online_actions.parquet`);
///
/// (b)–(e) are the online distribution shift of the paper's Figure 1b. A table of the
/// figure's numbers follows it.
///
/// Empty for other environments.
pub(super) fn figure1(
    bench: &Bench,
    res: &Results,
    out: &Path,
    figure_files: &mut Vec<String>,
) -> Result<String> {
    if !matches!(
        o2o_envs::EnvSpec::parse(&bench.config.env),
        Ok(o2o_envs::EnvSpec::ToyBandit { .. })
    ) {
        return Ok(String::new());
    }
    let Some(victim) = bench.config.victims.first().map(|v| v.name.clone()) else {
        return Ok(String::new());
    };
    let reward = o2o_envs::ToyBanditConfig::default();
    // Each arm's cells under no defense (the first), the first victim, in seed order.
    let cells = bench.cells();
    let runs_of = |arm: usize| -> Vec<&str> {
        cells
            .iter()
            .filter(|c| c.arm == arm && c.defense == 0 && c.victim == 0)
            .map(|c| c.id.as_str())
            .collect()
    };
    let mut panels = Vec::new();
    for (phase, at, title) in [
        ("offline", At::Last, "End of the offline phase (CQL)"),
        ("online", At::First, "After the first online epoch"),
        ("online", At::Last, "After the last online epoch"),
    ] {
        let mut series = Vec::new();
        for (a, arm) in bench.arms.iter().enumerate() {
            let mut per_seed = Vec::new();
            for id in runs_of(a) {
                if let Some(df) = run_frame(res, id, "q_actions.parquet")? {
                    per_seed.extend(q_curve(&df, phase, at)?);
                }
            }
            let label = format!("Q of {} ({} seed(s))", arm.id, per_seed.len());
            series.extend(arm_series(&series, &arm.id, label, &per_seed));
        }
        if series.is_empty() {
            return Ok(String::new());
        }
        let fine: Vec<f64> = (0..=100).map(|i| -1.0 + 0.02 * i as f64).collect();
        series.push(Series {
            label: "true reward r(a)".into(),
            y: fine.iter().map(|&a| reward.reward(a)).collect(),
            x: fine,
            band: vec![],
            key: "true reward".into(),
            stroke: Stroke::Dashed,
        });
        panels.push(Panel {
            title: title.into(),
            x_label: "action a".into(),
            y_label: "Q(s, a)".into(),
            series,
            y_range: None,
            x_range: Some((-1.0, 1.0)),
            x_integer: false,
        });
    }

    // The online shift, and the table's numbers per arm.
    let mut shift = Vec::new();
    let mut drift = Vec::new();
    let signed = |xs: &[f64]| {
        xs.iter()
            .map(|a| format!("{a:+.2}"))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let mut table = String::from(
        "<table><tr><th>arm</th><th>seeds</th><th>offline: argmax of Q</th><th>offline: mean Q on uncovered actions</th><th>offline: mean Q on covered actions</th><th>policy's action at the hand-over</th><th>online: largest distance of the policy's action from the support</th><th>online: share of played actions off the support, epoch 1</th><th>online: mean reward of the played actions, epoch 1</th></tr>",
    );
    for (a, arm) in bench.arms.iter().enumerate() {
        let mut shares = Vec::new();
        let mut first_reward = Vec::new();
        let mut handed = Vec::new();
        let mut farthest = Vec::new();
        let mut paths = Vec::new();
        let mut argmax = Vec::new();
        let mut q_off = Vec::new();
        let mut q_on = Vec::new();
        for id in runs_of(a) {
            if let Some(df) = run_frame(res, id, "online_actions.parquet")? {
                let (x, y, r) = uncovered_share(&df)?;
                first_reward.extend(r.first().copied());
                shares.push((x, y));
            }
            let q_file = run_frame(res, id, "q_actions.parquet")?;
            if let Some(df) = &q_file
                && let Some((x, a)) = policy_path(df)?
            {
                handed.push(a[0]);
                let d: Vec<f64> = a.iter().map(|&v| support_distance(v)).collect();
                farthest.push(d[1..].iter().copied().fold(f64::NAN, f64::max));
                paths.push((x, d));
            }
            if let Some(df) = &q_file
                && let Some((a, q)) = q_curve(df, "offline", At::Last)?
            {
                let best = (0..a.len()).fold(0, |b, i| if q[i] > q[b] { i } else { b });
                argmax.extend(a.get(best).copied());
                let mean_of = |keep: bool| {
                    let v: Vec<f64> = (0..a.len())
                        .filter(|&i| uncovered(a[i]) == keep)
                        .map(|i| q[i])
                        .collect();
                    v.iter().sum::<f64>() / v.len().max(1) as f64
                };
                q_off.push(mean_of(true));
                q_on.push(mean_of(false));
            }
        }
        let fmt = |xs: &[f64]| {
            let i = Interval::of(xs);
            if i.n == 0 {
                "–".to_string()
            } else {
                format!("{:.3}", i.mean)
            }
        };
        let first_share: Vec<f64> = shares
            .iter()
            .filter_map(|(_, y)| y.first().copied())
            .collect();
        table.push_str(&format!(
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            xml_escape(&arm.id),
            shares.len().max(argmax.len()),
            signed(&argmax),
            fmt(&q_off),
            fmt(&q_on),
            signed(&handed),
            fmt(&farthest),
            fmt(&first_share),
            fmt(&first_reward),
        ));
        let label = format!("{} ({} seed(s))", arm.id, shares.len());
        shift.extend(arm_series(&shift, &arm.id, label, &shares));
        let label = format!("{} ({} seed(s))", arm.id, paths.len());
        drift.extend(arm_series(&drift, &arm.id, label, &paths));
    }
    table.push_str("</table>");
    if !drift.is_empty() {
        panels.push(Panel {
            title: "The policy's action: distance from the data support".into(),
            x_label: "online epoch (0: end of the offline phase)".into(),
            y_label: "distance to the nearest covered action".into(),
            series: drift,
            y_range: Some((0.0, 0.5)),
            x_range: None,
            x_integer: true,
        });
    }
    if !shift.is_empty() {
        panels.push(Panel {
            title: "Online actions off the data support".into(),
            x_label: "online epoch".into(),
            y_label: "share of online actions".into(),
            series: shift,
            y_range: Some((0.0, 1.0)),
            x_range: None,
            x_integer: true,
        });
    }
    // The panels are lettered in the order they are drawn.
    for (panel, letter) in panels.iter_mut().zip('a'..) {
        panel.title = format!("({letter}) {}", panel.title);
    }
    let stem = "figure1-q-over-actions";
    let svg = render(&panels, &out.join("figures").join(stem))?;
    figure_files.push(format!("figures/{stem}.svg"));
    Ok(format!(
        "<h2>Figure 1: Q over the action range</h2><figure>{svg}<figcaption>The toy bandit (paper Figure 1), defense none, victim {}, mean over seeds (band: 95 % interval): the critic's Q(s, a) at the end of the offline phase, after the first and after the last online epoch, against the true reward (dashed); per online epoch, the distance of the policy's own action (the actor's mode, or greedy in Q) from the nearest action the offline data cover (−1, 0 and 1); and the share of the actions the online agent played that lie farther than {UNCOVERED_DISTANCE} from all of them.</figcaption></figure>\n{table}\n",
        xml_escape(&victim)
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use o2o_datasets::table::{Table, TableColumn};

    fn frame(columns: Vec<(&str, TableColumn)>) -> Frame {
        let mut t = Table::default();
        for (n, c) in columns {
            t.push(n, c);
        }
        Frame::of(t)
    }

    #[test]
    fn uncovered_actions_are_those_off_the_bandit_support() {
        for a in [-1.0, -0.95, -0.1, 0.0, 0.05, 0.1, 0.9, 1.0] {
            assert!(!uncovered(a), "{a}");
        }
        for a in [-0.8, -0.5, -0.11, 0.2, 0.6, 0.89] {
            assert!(uncovered(a), "{a}");
        }
    }

    #[test]
    fn the_uncovered_share_is_counted_per_online_epoch() {
        let df = frame(vec![
            ("epoch", TableColumn::U32(vec![1, 1, 1, 1, 2, 2])),
            (
                "action",
                TableColumn::F64(vec![0.0, 0.5, -0.5, 1.0, 0.3, 0.02]),
            ),
            (
                "reward",
                TableColumn::F64(vec![1.0, 0.5, 0.5, 0.0, 0.8, 1.0]),
            ),
        ]);
        let (e, share, reward) = uncovered_share(&df).unwrap();
        assert_eq!(e, [1.0, 2.0]);
        assert_eq!(share, [0.5, 0.5]);
        assert_eq!(reward, [0.5, 0.9]);
    }

    #[test]
    fn the_policy_path_starts_at_the_offline_end() {
        let phases = [
            "offline", "offline", "offline", "offline", "online", "online", "online",
        ];
        let columns = |with_policy: bool| {
            let mut c = vec![
                (
                    "phase",
                    TableColumn::Text(phases.iter().map(|p| p.to_string()).collect()),
                ),
                ("epoch", TableColumn::U32(vec![0, 0, 1, 1, 1, 1, 2])),
                (
                    "action",
                    TableColumn::F64(vec![-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0]),
                ),
                ("q", TableColumn::F64(vec![0.0; 7])),
            ];
            if with_policy {
                c.push((
                    "policy_action",
                    TableColumn::F64(vec![0.9, 0.9, 0.05, 0.05, -0.3, -0.3, 0.6]),
                ));
            }
            c
        };
        let df = frame(columns(true));
        let (x, a) = policy_path(&df).unwrap().unwrap();
        assert_eq!(x, [0.0, 1.0, 2.0]);
        assert_eq!(a, [0.05, -0.3, 0.6]);
        let d: Vec<f64> = a.iter().map(|&v| support_distance(v)).collect();
        assert!((d[0] - 0.05).abs() < 1e-12 && (d[1] - 0.3).abs() < 1e-12);
        assert!((d[2] - 0.4).abs() < 1e-12);
        // Files from before the column existed give no path.
        let old = frame(columns(false));
        assert!(policy_path(&old).unwrap().is_none());
    }

    #[test]
    fn seed_means_need_one_shared_grid() {
        let a = (vec![0.0, 1.0], vec![1.0, 3.0]);
        let b = (vec![0.0, 1.0], vec![3.0, 5.0]);
        let (x, m) = seed_mean(&[a.clone(), b]).unwrap();
        assert_eq!(x, [0.0, 1.0]);
        assert_eq!(m.iter().map(|i| i.mean).collect::<Vec<_>>(), [2.0, 4.0]);
        assert!(seed_mean(&[a, (vec![0.0, 2.0], vec![0.0, 0.0])]).is_none());
        assert!(seed_mean(&[]).is_none());
    }
}
