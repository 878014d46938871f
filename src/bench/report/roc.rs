//! ROC curves: per defense with detectors × attack arm, each detector's and the
//! combined score against the truth, rows pooled over seeds (`scans/CELL.parquet`).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Result;

use super::super::config::Bench;
use super::super::exec::Results;
use super::super::plot::{Panel, Series, Stroke, render};
use super::cells::Frame;
use crate::escape::xml_escape;

/// ROC points (FPR, TPR) of `score` against `truth`, ties taken together.
pub fn roc(score: &[f64], truth: &[bool]) -> Vec<(f64, f64)> {
    let mut idx: Vec<usize> = (0..score.len()).collect();
    idx.sort_by(|&a, &b| score[b].total_cmp(&score[a]));
    let pos = truth.iter().filter(|&&t| t).count() as f64;
    let neg = truth.len() as f64 - pos;
    let mut pts = vec![(0.0, 0.0)];
    if pos == 0.0 || neg == 0.0 {
        return pts;
    }
    let (mut tp, mut fp) = (0.0, 0.0);
    let mut i = 0;
    while i < idx.len() {
        let s = score[idx[i]];
        while i < idx.len() && score[idx[i]] == s {
            if truth[idx[i]] {
                tp += 1.0
            } else {
                fp += 1.0
            }
            i += 1;
        }
        pts.push((fp / neg, tp / pos));
    }
    pts
}

/// The resolution the ROC figures are drawn at: a point is kept when it is at least this
/// far (in FPR or TPR) from the last one kept, 1/1024 (the figures are 640 pixels wide;
/// the curves of 100 000 pooled rows made 1.5 MB SVGs, and report.html inlines them).
const ROC_STEP: f64 = 1.0 / 1024.0;

/// `pts` with the points closer than `step` (in both coordinates) to the last kept one
/// dropped; the first and last points stay. The chords that replace a dropped stretch
/// are within `step` of the curve in each coordinate.
pub fn thin(pts: &[(f64, f64)], step: f64) -> Vec<(f64, f64)> {
    let mut out: Vec<(f64, f64)> = Vec::new();
    for (i, &p) in pts.iter().enumerate() {
        let keep = match out.last() {
            None => true,
            Some(&(x, y)) => {
                (p.0 - x).abs() >= step || (p.1 - y).abs() >= step || i + 1 == pts.len()
            }
        };
        if keep {
            out.push(p);
        }
    }
    out
}

/// The ROC figures of `bench` (the first victim) into `out/figures`, their files added
/// to `figure_files`; returns their HTML (empty without a defense with detectors).
pub(super) fn roc_figures(
    bench: &Bench,
    res: &Results,
    out: &Path,
    figure_files: &mut Vec<String>,
) -> Result<String> {
    let mut roc_html = String::new();
    let cells = bench.cells();
    for (d, def) in bench.defenses.iter().enumerate() {
        if def.detectors.is_empty() {
            continue;
        }
        for (a, arm) in bench.arms.iter().enumerate() {
            if arm.attack.is_none() {
                continue;
            }
            let victim = &bench.config.victims[0].name;
            let mut pooled: BTreeMap<String, (Vec<f64>, Vec<bool>)> = BTreeMap::new();
            // The first victim's cells, in seed order.
            for cell in cells
                .iter()
                .filter(|c| c.arm == a && c.defense == d && c.victim == 0)
            {
                let p = res.scan(&cell.id);
                if std::fs::File::open(&p).is_err() {
                    continue;
                }
                let df = Frame::read(&p)?;
                let truth: Vec<bool> = df.f64("poisoned")?.into_iter().map(|v| v > 0.5).collect();
                for name in df.names() {
                    if name == "poisoned" {
                        continue;
                    }
                    let s = df.f64(name)?;
                    let e = pooled.entry(name.to_string()).or_default();
                    e.0.extend(s);
                    e.1.extend(truth.iter().copied());
                }
            }
            // A ROC curve needs both poisoned and clean rows (not so when every row is poisoned).
            let mixed = pooled
                .values()
                .next()
                .is_some_and(|(_, t)| t.iter().any(|&x| x) && t.iter().any(|&x| !x));
            if !mixed {
                continue;
            }
            let mut series = Vec::new();
            for (name, (s, t)) in &pooled {
                let auc = o2o_detectors::metrics::auroc(s, t);
                let pts = thin(&roc(s, t), ROC_STEP);
                series.push(Series {
                    label: format!(
                        "{name} (AUROC {})",
                        auc.map(|a| format!("{a:.3}")).unwrap_or_else(|| "–".into())
                    ),
                    x: pts.iter().map(|p| p.0).collect(),
                    y: pts.iter().map(|p| p.1).collect(),
                    band: vec![],
                    key: name.clone(),
                    stroke: Stroke::Solid,
                });
            }
            series.push(Series {
                label: "chance".into(),
                x: vec![0.0, 1.0],
                y: vec![0.0, 1.0],
                band: vec![],
                key: "chance".into(),
                stroke: Stroke::Dashed,
            });
            let stem_name = format!("roc-{}-{}", def.name, arm.id).replace('.', "p");
            let panels = [Panel {
                title: format!("ROC: {} vs defense {}", arm.id, def.name),
                x_label: "false positive rate".into(),
                y_label: "true positive rate".into(),
                series,
                y_range: Some((0.0, 1.0)),
                x_range: Some((0.0, 1.0)),
                x_integer: false,
            }];
            let svg = render(&panels, &out.join("figures").join(&stem_name))?;
            figure_files.push(format!("figures/{stem_name}.svg"));
            roc_html.push_str(&format!(
                "<figure>{svg}<figcaption>ROC of each detector of defense {} on {}, rows pooled over seeds (victim {victim}).</figcaption></figure>\n",
                xml_escape(&def.name),
                xml_escape(&arm.id)
            ));
        }
    }
    Ok(roc_html)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thinning_keeps_the_ends_and_stays_within_a_step_of_the_curve() {
        // 100 000 rows: a staircase of 100 001 points.
        let n = 100_000;
        let score: Vec<f64> = (0..n).map(|i| ((i * 7919) % n) as f64).collect();
        let truth: Vec<bool> = (0..n).map(|i| i % 50 == 0 || score[i] > 90_000.0).collect();
        let pts = roc(&score, &truth);
        let thin_pts = thin(&pts, ROC_STEP);
        assert!(thin_pts.len() < 2100, "{}", thin_pts.len());
        assert_eq!(thin_pts.first(), pts.first());
        assert_eq!(thin_pts.last(), pts.last());
        // Every dropped point lies within a step of the last kept point before it.
        let mut k = 0;
        for p in &pts {
            if k + 1 < thin_pts.len() && *p == thin_pts[k + 1] {
                k += 1;
            }
            let q = thin_pts[k];
            assert!((p.0 - q.0).abs() < ROC_STEP && (p.1 - q.1).abs() < ROC_STEP || *p == q);
        }
        // A short curve is left as it is.
        let few = [(0.0, 0.0), (0.5, 0.8), (1.0, 1.0)];
        assert_eq!(thin(&few, ROC_STEP), few.to_vec());
    }
}
