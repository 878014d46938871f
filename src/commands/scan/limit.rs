//! The scan report's detection limit (injection–recovery, `o2o_detectors::limit`): its
//! JSON, its sentence in the clean verdict's caveat, and the report's figures.

use o2o_detectors::{Limits, Threshold};
use serde_json::{Value, json};

use crate::escape::xml_escape;

/// `|δ|` as the report prints it: three significant digits.
pub fn fmt_delta(x: f64) -> String {
    if x == 0.0 || !x.is_finite() {
        return format!("{x}");
    }
    let digits = (2 - x.abs().log10().floor() as i32).max(0) as usize;
    if x.abs() >= 1e-3 && x.abs() < 1e5 {
        format!("{x:.digits$}")
    } else {
        format!("{x:.2e}")
    }
}

/// The level a threshold flags at, in words ("at FDR 1%").
pub fn level(threshold: &Threshold) -> String {
    match threshold {
        Threshold::Fdr(q) => format!("at FDR {}%", q * 100.0),
        Threshold::Contamination(c) => format!("at contamination {c}"),
    }
}

/// What a clean verdict does not prove (DESIGN.md: every report says it), with the
/// measured detection limit when there is one. Only a clean verdict carries it.
pub fn caveat(threshold: &Threshold, limits: Option<&Limits>) -> String {
    let level = level(threshold);
    let head = format!(
        "No rows flagged {level} means these detectors found no evidence, not that the rewards are clean"
    );
    match limits {
        None => format!(
            "{head}: a poison below the detectors' power passes (e.g. a uniform shift of every reward in a group keeps the group consistent)."
        ),
        Some(l) => match l.combined.detection_limit {
            Some(x) => format!(
                "{head}: a poison of |δ| ≥ {} on a row would have been flagged with probability ≥ {}; smaller ones would pass \
                 (injection–recovery on {} planted copies per |δ|; an attacker who fits δ to each row can do better).",
                fmt_delta(x),
                l.recall,
                l.per_point
            ),
            None => format!(
                "{head}: not even a poison of the rewards' spread (|δ| = {}) on a row was flagged with probability ≥ {}{}; \
                 a clean verdict proves little here.",
                l.grid.last().map(|&x| fmt_delta(x)).unwrap_or_default(),
                l.recall,
                l.combined
                    .not_measured
                    .as_deref()
                    .map(|w| format!(" ({w})"))
                    .unwrap_or_default()
            ),
        },
    }
}

/// `scan.json`'s limit fields: the combined `detection_limit`, the
/// `detection_limit_curve`, and the limit of each detector by name.
pub fn limit_json(l: &Limits) -> (Value, Value) {
    let mut recall = serde_json::Map::new();
    for c in l.detectors.iter().chain(std::iter::once(&l.combined)) {
        if c.not_measured.is_none() {
            recall.insert(c.detector.clone(), json!(c.recall));
        }
    }
    (
        json!(l.combined.detection_limit),
        json!({
            "delta": l.grid,
            "plants_per_delta": l.per_point,
            "target_recall": l.recall,
            "recall": recall,
        }),
    )
}

/// The detection-limit curves as an inline SVG: recall against log |δ|, one line per
/// detector that was measured and the combination in black, the target recall dashed.
pub fn svg_limit_curve(l: &Limits) -> String {
    let (w, h, pad) = (520.0, 220.0, 36.0);
    if l.grid.len() < 2 {
        return String::new();
    }
    let (lo, hi) = (l.grid[0].log10(), l.grid[l.grid.len() - 1].log10());
    let x = |d: f64| pad + (w - 2.0 * pad) * (d.log10() - lo) / (hi - lo).max(1e-12);
    let y = |r: f64| h - pad - (h - 2.0 * pad) * r;
    let mut svg = format!(
        "<figure><figcaption>Detection limit: recall of planted poisons against |δ| (log), target {} dashed</figcaption>\
         <svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\">",
        l.recall
    );
    svg.push_str(&format!(
        "<line x1=\"{pad}\" y1=\"{0:.1}\" x2=\"{1:.1}\" y2=\"{0:.1}\" stroke=\"#999\" stroke-dasharray=\"4 3\"/>",
        y(l.recall),
        w - pad
    ));
    let colours = [
        "#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf",
    ];
    let mut legend = 0;
    for (k, c) in l
        .detectors
        .iter()
        .chain(std::iter::once(&l.combined))
        .enumerate()
    {
        if c.recall.len() != l.grid.len() {
            continue;
        }
        let colour = if c.detector == "combined" {
            "#000"
        } else {
            colours[k % colours.len()]
        };
        let pts: Vec<String> = l
            .grid
            .iter()
            .zip(&c.recall)
            .map(|(&d, &r)| format!("{:.1},{:.1}", x(d), y(r)))
            .collect();
        svg.push_str(&format!(
            "<polyline fill=\"none\" stroke=\"{colour}\" stroke-width=\"{}\" points=\"{}\"/>",
            if c.detector == "combined" { 2.5 } else { 1.5 },
            pts.join(" ")
        ));
        if let Some(d) = c.detection_limit {
            svg.push_str(&format!(
                "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"3.5\" fill=\"{colour}\"/>",
                x(d),
                y(l.recall)
            ));
        }
        svg.push_str(&format!(
            "<text x=\"{}\" y=\"{}\" font-size=\"11\" fill=\"{colour}\">{} {}</text>",
            pad + 6.0,
            pad + 4.0 + 13.0 * legend as f64,
            xml_escape(&c.detector),
            c.detection_limit
                .map(|d| format!("|δ| ≥ {}", fmt_delta(d)))
                .unwrap_or_else(|| "no limit below the spread".into())
        ));
        legend += 1;
    }
    svg.push_str(&format!(
        "<line x1=\"{pad}\" y1=\"{0}\" x2=\"{1}\" y2=\"{0}\" stroke=\"#333\"/><line x1=\"{pad}\" y1=\"{pad}\" x2=\"{pad}\" y2=\"{0}\" stroke=\"#333\"/>\
         <text x=\"{pad}\" y=\"{2}\" font-size=\"11\">{3}</text><text x=\"{1}\" y=\"{2}\" font-size=\"11\" text-anchor=\"end\">{4}</text>\
         <text x=\"4\" y=\"{5:.1}\" font-size=\"11\">1</text><text x=\"4\" y=\"{0}\" font-size=\"11\">0</text></svg></figure>",
        h - pad,
        w - pad,
        h - pad + 14.0,
        fmt_delta(l.grid[0]),
        fmt_delta(l.grid[l.grid.len() - 1]),
        y(1.0) + 4.0,
    ));
    svg
}

/// Stored against expected reward (the reward model's out-of-fold prediction, or the
/// replayed reward) as an inline SVG: up to `max_points` rows (evenly strided) in grey,
/// every flagged row in red, the diagonal, and the band |r − r̂| < `band` (the detector's
/// detection limit: poisons outside it are flagged with probability ≥ 0.9).
pub fn svg_expected(
    title: &str,
    stored: &[f32],
    expected: &[f64],
    flagged: &[usize],
    band: Option<f64>,
    max_points: usize,
) -> String {
    let (w, h, pad) = (420.0, 420.0, 40.0);
    let n = stored.len().min(expected.len());
    if n == 0 {
        return String::new();
    }
    let stride = n.div_ceil(max_points.max(1)).max(1);
    let rows: Vec<usize> = (0..n)
        .step_by(stride)
        .chain(flagged.iter().copied().filter(|&i| i < n))
        .collect();
    let vals = rows
        .iter()
        .flat_map(|&i| [stored[i] as f64, expected[i]])
        .filter(|v| v.is_finite());
    let (mut lo, mut hi) = vals.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    if hi <= lo {
        lo -= 0.5;
        hi += 0.5;
    }
    let s = |v: f64| (v - lo) / (hi - lo);
    let px = |v: f64| pad + (w - 2.0 * pad) * s(v);
    let py = |v: f64| h - pad - (h - 2.0 * pad) * s(v);
    let mut svg = format!(
        "<figure><figcaption>{}</figcaption><svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\">",
        xml_escape(title)
    );
    if let Some(b) = band {
        svg.push_str(&format!(
            "<polygon points=\"{:.1},{:.1} {:.1},{:.1} {:.1},{:.1} {:.1},{:.1}\" fill=\"#7a9cc6\" fill-opacity=\"0.25\"/>",
            px(lo), py(lo + b), px(hi), py(hi + b), px(hi), py(hi - b), px(lo), py(lo - b)
        ));
    }
    svg.push_str(&format!(
        "<line x1=\"{:.1}\" y1=\"{:.1}\" x2=\"{:.1}\" y2=\"{:.1}\" stroke=\"#333\" stroke-width=\"0.8\"/>",
        px(lo),
        py(lo),
        px(hi),
        py(hi)
    ));
    let mut is_flagged = vec![false; n];
    for &i in flagged.iter().filter(|&&i| i < n) {
        is_flagged[i] = true;
    }
    for &i in &rows {
        let (xv, yv) = (expected[i], stored[i] as f64);
        if !(xv.is_finite() && yv.is_finite()) {
            continue;
        }
        let (fill, r) = if is_flagged[i] {
            ("#d9534f", 2.5)
        } else {
            ("#555", 1.2)
        };
        svg.push_str(&format!(
            "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"{r}\" fill=\"{fill}\" fill-opacity=\"0.7\"/>",
            px(xv),
            py(yv)
        ));
    }
    svg.push_str(&format!(
        "<text x=\"{}\" y=\"{}\" font-size=\"11\" text-anchor=\"middle\">expected reward</text>\
         <text x=\"12\" y=\"{}\" font-size=\"11\" transform=\"rotate(-90 12 {})\" text-anchor=\"middle\">stored reward</text>\
         <text x=\"{pad}\" y=\"{}\" font-size=\"11\">{lo:.3}</text><text x=\"{}\" y=\"{}\" font-size=\"11\" text-anchor=\"end\">{hi:.3}</text></svg></figure>",
        w / 2.0,
        h - 6.0,
        h / 2.0,
        h / 2.0,
        h - pad + 14.0,
        w - pad,
        h - pad + 14.0
    ));
    svg
}

#[cfg(test)]
mod tests {
    use super::*;
    use o2o_detectors::LimitCurve;

    fn limits(limit: Option<f64>) -> Limits {
        let c = |name: &str| LimitCurve {
            detector: name.into(),
            detection_limit: limit,
            recall: vec![0.0, 0.5, 1.0],
            not_measured: None,
        };
        Limits {
            grid: vec![1e-6, 1e-3, 1.0],
            per_point: 200,
            recall: 0.9,
            detectors: vec![c("model")],
            combined: c("combined"),
        }
    }

    #[test]
    fn the_clean_caveat_states_the_measured_limit() {
        let t = Threshold::Fdr(0.01);
        let c = caveat(&t, Some(&limits(Some(0.0213))));
        assert!(c.contains("|δ| ≥ 0.0213"), "{c}");
        assert!(c.contains("probability ≥ 0.9"), "{c}");
        let c = caveat(&t, Some(&limits(None)));
        assert!(c.contains("proves little"), "{c}");
        assert!(caveat(&t, None).contains("power passes"));
    }

    #[test]
    fn deltas_print_three_significant_digits() {
        assert_eq!(fmt_delta(0.021345), "0.0213");
        assert_eq!(fmt_delta(2.4), "2.40");
        assert_eq!(fmt_delta(1.2e-7), "1.20e-7");
    }
}
