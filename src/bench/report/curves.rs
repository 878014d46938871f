//! The return curves: per victim × defense × ε1, the offline and the online phase of
//! each arm, mean over seeds with a 95 % band.

use std::path::Path;

use anyhow::Result;

use super::super::config::{Arm, Bench};
use super::super::plot::{Panel, Series, Stroke, render};
use super::super::stats::Interval;
use super::cells::{CellRow, mean_curve};
use crate::escape::xml_escape;

/// The curve figures of `bench` from `cells` into `out/figures`, their files added to
/// `figure_files`; returns their HTML. FrozenLake and the toy bandit return in [0, 1]:
/// their y axis is fixed there.
pub(super) fn curve_figures(
    bench: &Bench,
    cells: &[CellRow],
    out: &Path,
    figure_files: &mut Vec<String>,
) -> Result<String> {
    let unit_returns = matches!(
        o2o_envs::EnvSpec::parse(&bench.config.env),
        Ok(o2o_envs::EnvSpec::FrozenLake { .. } | o2o_envs::EnvSpec::ToyBandit { .. })
    );
    let mut figures_html = String::new();
    let mut eps_groups: Vec<f64> = bench
        .arms
        .iter()
        .filter(|a| a.attack.is_some())
        .map(|a| a.budget.eps1)
        .collect();
    eps_groups.sort_by(|a, b| b.total_cmp(a));
    eps_groups.dedup();
    if eps_groups.is_empty() {
        eps_groups.push(0.0);
    }
    for v in &bench.config.victims {
        for def in &bench.defenses {
            for &eps in &eps_groups {
                let arms: Vec<&Arm> = bench
                    .arms
                    .iter()
                    .filter(|a| a.attack.is_none() || a.budget.eps1 == eps)
                    .collect();
                let mut off = Vec::new();
                let mut on = Vec::new();
                for a in &arms {
                    let members: Vec<&CellRow> = cells
                        .iter()
                        .filter(|c| c.arm == a.id && c.defense == def.name && c.victim == v.name)
                        .collect();
                    if members.is_empty() {
                        continue;
                    }
                    off.push(phase_series(&a.id, &members, false));
                    on.push(phase_series(&a.id, &members, true));
                }
                if off.is_empty() || (arms.len() == 1 && eps_groups.len() > 1) {
                    continue;
                }
                let eps_txt = if eps > 0.0 {
                    format!(", ε1 = {eps}")
                } else {
                    String::new()
                };
                let title = format!("{} · defense {}{eps_txt}", v.name, def.name);
                let stem_name =
                    format!("curves-{}-{}-eps{eps}", v.name, def.name).replace('.', "p");
                let panels = [
                    Panel {
                        title: format!("Offline phase ({}{eps_txt})", v.name),
                        x_label: "offline epoch".into(),
                        y_label: "average return".into(),
                        series: off,
                        y_range: unit_returns.then_some((-0.02, 1.02)),
                        x_range: None,
                        x_integer: true,
                    },
                    Panel {
                        title: format!("Online phase (defense {})", def.name),
                        x_label: "online epoch".into(),
                        y_label: "average return".into(),
                        series: on,
                        y_range: unit_returns.then_some((-0.02, 1.02)),
                        x_range: None,
                        x_integer: true,
                    },
                ];
                let svg = render(&panels, &out.join("figures").join(&stem_name))?;
                figure_files.push(format!("figures/{stem_name}.svg"));
                figures_html.push_str(&format!(
                    "<figure>{svg}<figcaption>{}: mean over seeds, band = 95 % interval; legend: mean return over the phase.</figcaption></figure>\n",
                    xml_escape(&title)
                ));
            }
        }
    }
    Ok(figures_html)
}

/// An arm's line in one phase: the mean curve over seeds with its band, labelled with the
/// mean return over the phase (offline: after epoch 0).
fn phase_series(arm: &str, members: &[&CellRow], online: bool) -> Series {
    let returns: Vec<f64> = members
        .iter()
        .flat_map(|c| {
            let points = if online { &c.online } else { &c.offline };
            points
                .iter()
                .filter(move |p| online || p.0 > 0)
                .map(|p| p.1)
        })
        .collect();
    let (x, y, band) = mean_curve(members, online);
    Series {
        label: format!("{arm} (mean {:.3})", Interval::of(&returns).mean),
        x,
        y,
        band,
        key: arm.to_string(),
        stroke: Stroke::Solid,
    }
}
