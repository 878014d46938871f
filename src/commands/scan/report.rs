//! `scan`'s reports: the text summary, scan.json, junit.xml and the self-contained
//! scan.html (scan.md: [`super::markdown`]).

use std::path::Path;

use anyhow::{Context, Result};
use o2o_detectors::Scores;

use super::figures::{svg_expected, svg_histogram, svg_limit_curve, svg_residuals};
use super::limit::fmt_delta;
use crate::audit::defense::Scored;

use crate::escape::xml_escape;

/// A reward as `scan.json` holds it (a JSON number, the f32 widened to f64), printed as
/// the f32's shortest representation (`1.5656867`, not `1.5656867027282715`).
pub(super) fn reward_text(v: &serde_json::Value) -> String {
    v.as_f64()
        .map(|x| (x as f32).to_string())
        .unwrap_or_else(|| v.to_string())
}

/// A detector's detection limit as a report cell: `|δ| ≥ X`, or why there is none.
pub(super) fn limit_text(d: &serde_json::Value, measured: bool) -> String {
    match d["detection_limit"].as_f64() {
        Some(x) => format!("|δ| ≥ {}", fmt_delta(x)),
        None if !measured => "not measured (--no-limit)".into(),
        None if d["skipped"].is_string() => "-".into(),
        None => "none below the reward spread".into(),
    }
}

/// A dataset-level finding of `scan.json`'s `findings` as a line: `replay: …`.
pub(super) fn finding_text(f: &serde_json::Value) -> String {
    format!(
        "{}: {}",
        f["detector"].as_str().unwrap_or(""),
        f["finding"].as_str().unwrap_or("")
    )
}

pub(super) fn render(r: &serde_json::Value) -> String {
    let mut out = format!(
        "{}: {} rows, env {}\n",
        r["file"].as_str().unwrap_or(""),
        r["rows"],
        r["env"].as_str().unwrap_or("")
    );
    for d in r["detectors"].as_array().into_iter().flatten() {
        match d["skipped"].as_str() {
            Some(why) => out.push_str(&format!(
                "  {:<8} skipped: {why}\n",
                d["detector"].as_str().unwrap_or("")
            )),
            None => out.push_str(&format!(
                "  {:<8} {} rows flagged on its own\n",
                d["detector"].as_str().unwrap_or(""),
                d["flagged_alone"]
            )),
        }
        out.push_str(&replay_details(&d["details"]));
    }
    let flagged = r["flagged"].as_array().cloned().unwrap_or_default();
    for f in r["findings"].as_array().into_iter().flatten() {
        out.push_str(&format!("finding: {}\n", finding_text(f)));
    }
    out.push_str(&format!(
        "flagged: {} rows ({})\n",
        flagged.len(),
        r["verdict"].as_str().unwrap_or("")
    ));
    for f in flagged.iter().take(20) {
        out.push_str(&format!(
            "  row {} (episode {}, step {}): p = {:.2e}",
            f["row"],
            f["episode"],
            f["step"],
            f["p_value"].as_f64().unwrap_or(f64::NAN)
        ));
        for reason in f["reasons"].as_array().into_iter().flatten() {
            out.push_str(&format!("; {}", reason.as_str().unwrap_or("")));
        }
        out.push('\n');
    }
    if flagged.len() > 20 {
        out.push_str(&format!(
            "  … {} more (see --json or --report)\n",
            flagged.len() - 20
        ));
    }
    if let Some(curve) = r["detection_limit_curve"].as_object() {
        let target = curve
            .get("target_recall")
            .and_then(|v| v.as_f64())
            .unwrap_or(0.9);
        out.push_str(&format!(
            "detection limit (recall ≥ {target} of planted poisons at the scan's threshold): combined {}",
            limit_text(&serde_json::json!({"detection_limit": r["detection_limit"]}), true)
        ));
        for d in r["detectors"].as_array().into_iter().flatten() {
            if d["skipped"].is_null() {
                out.push_str(&format!(
                    "; {} {}",
                    d["detector"].as_str().unwrap_or(""),
                    limit_text(d, true)
                ));
            }
        }
        out.push('\n');
    }
    if let Some(c) = r["caveat"].as_str() {
        out.push_str(&format!("{c}\n"));
    }
    if let Some(per) = r["detection"]["per_detector"].as_array() {
        out.push_str(&format!(
            "detection against {} ({} poisoned rows):\n",
            r["detection"]["truth"].as_str().unwrap_or(""),
            r["detection"]["poisoned"]
        ));
        let f = |v: &serde_json::Value| {
            v.as_f64()
                .map(|x| format!("{x:.3}"))
                .unwrap_or_else(|| "-".into())
        };
        for d in per {
            let name = d["detector"].as_str().unwrap_or("");
            let alone = match d["alone"].is_object() {
                true => format!(
                    "  alone: recall {} precision {}",
                    f(&d["alone"]["recall"]),
                    f(&d["alone"]["precision"])
                ),
                false => String::new(),
            };
            match d["skipped_reason"].as_str() {
                Some(why) => out.push_str(&format!("  {name:<9} skipped ({why})\n")),
                None => out.push_str(&format!(
                    "  {name:<9} AUROC {}  AP {}{alone}\n",
                    f(&d["auroc"]),
                    f(&d["ap"])
                )),
            }
        }
        let t = &r["detection"]["at_threshold"];
        out.push_str(&format!(
            "  flagged rows: precision {}, recall {}, F1 {}, clean rows lost {}\n",
            f(&t["precision"]),
            f(&t["recall"]),
            f(&t["f1"]),
            f(&t["clean_lost"])
        ));
    }
    out
}

/// The lines `replay` adds under its row in the text output: the model that replayed
/// the data, unreplayable rows by reason and the residual quantiles.
fn replay_details(d: &serde_json::Value) -> String {
    let Some(model) = d["model"].as_str() else {
        return String::new();
    };
    let mut out = format!(
        "           replayed by {model} from {}: {} rows",
        d["replayed_from"].as_str().unwrap_or(""),
        d["replayed"]
    );
    let skipped: Vec<String> = d["unreplayable"]
        .as_object()
        .into_iter()
        .flatten()
        .map(|(why, k)| format!("{k} {}", why.replace('_', " ")))
        .collect();
    if skipped.is_empty() {
        out.push_str(", none unreplayable\n");
    } else {
        out.push_str(&format!(
            "; unreplayable (no evidence): {}\n",
            skipped.join(", ")
        ));
    }
    for (key, label) in [
        ("reward_residual", "reward"),
        ("next_observation_residual", "next_observation"),
    ] {
        let q = &d[key];
        if q.is_object() {
            let g = |k: &str| q[k].as_f64().map_or("-".into(), |x| format!("{x:.2e}"));
            out.push_str(&format!(
                "           {label} residual |Δ|: p50 {}  p99 {}  max {}\n",
                g("p50"),
                g("p99"),
                g("max")
            ));
        }
    }
    out
}

pub(super) fn write_text(path: &Path, text: &str) -> Result<()> {
    o2o_datasets::write_text_atomic(path, text)?;
    Ok(())
}

pub(super) fn write_reports(
    dir: &Path,
    report: &serde_json::Value,
    all: &[Scores],
    failed: bool,
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    write_text(
        &dir.join("scan.json"),
        &serde_json::to_string_pretty(report)?,
    )?;
    write_text(&dir.join("scan.md"), &super::markdown::scan_md(report))?;
    let mut cases = String::new();
    let mut failures = 0;
    for (s, d) in all
        .iter()
        .zip(report["detectors"].as_array().into_iter().flatten())
    {
        let name = xml_escape(&s.detector);
        if let Some(why) = &s.skipped {
            cases.push_str(&format!("    <testcase classname=\"o2o-audit.scan\" name=\"{name}\"><skipped message=\"{}\"/></testcase>\n", xml_escape(why)));
        } else if let Some(f) = &s.finding {
            failures += 1;
            cases.push_str(&format!("    <testcase classname=\"o2o-audit.scan\" name=\"{name}\"><failure message=\"{}\"/></testcase>\n", xml_escape(f)));
        } else if d["flagged_alone"].as_u64().unwrap_or(0) > 0 {
            failures += 1;
            cases.push_str(&format!("    <testcase classname=\"o2o-audit.scan\" name=\"{name}\"><failure message=\"{} rows flagged\"/></testcase>\n", d["flagged_alone"]));
        } else {
            cases.push_str(&format!(
                "    <testcase classname=\"o2o-audit.scan\" name=\"{name}\"/>\n"
            ));
        }
    }
    if failed {
        failures += 1;
        let findings = report["findings"].as_array().map_or(0, |f| f.len());
        let and = if findings > 0 {
            format!("; {findings} dataset-level finding(s)")
        } else {
            String::new()
        };
        cases.push_str(&format!("    <testcase classname=\"o2o-audit.scan\" name=\"verdict\"><failure message=\"{} rows flagged (fail-on {}){and}\"/></testcase>\n", report["flagged_count"], report["fail_on"]));
    } else {
        cases.push_str("    <testcase classname=\"o2o-audit.scan\" name=\"verdict\"/>\n");
    }
    let xml = format!(
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<testsuites>\n  <testsuite name=\"o2o-audit scan {}\" tests=\"{}\" failures=\"{failures}\">\n{cases}  </testsuite>\n</testsuites>\n",
        xml_escape(report["file"].as_str().unwrap_or("")),
        all.len() + 1
    );
    write_text(&dir.join("junit.xml"), &xml)?;
    Ok(())
}

/// The self-contained HTML report: verdict, detectors and their detection limits,
/// histograms (log counts) with flagged rows in red, stored against expected reward for the
/// detectors with a model of it (the detection limit as the band) and their residuals on a
/// log axis, the detection-limit curves, and the top suspicious rows.
pub(super) fn html(
    report: &serde_json::Value,
    rewards: &[f32],
    scored: &Scored,
    flagged: &[usize],
) -> String {
    let mut hl = vec![false; rewards.len()];
    for &i in flagged {
        hl[i] = true;
    }
    let r: Vec<f64> = rewards.iter().map(|&x| x as f64).collect();
    let mut rows = String::new();
    for f in report["flagged"].as_array().into_iter().flatten().take(50) {
        let reasons: Vec<String> = f["reasons"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|x| x.as_str())
            .map(xml_escape)
            .collect();
        rows.push_str(&format!(
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.2e}</td><td>{}</td></tr>",
            f["row"],
            f["episode"],
            f["step"],
            reward_text(&f["reward"]),
            f["p_value"].as_f64().unwrap_or(f64::NAN),
            reasons.join("<br>")
        ));
    }
    let measured = report["detection_limit_curve"].is_object();
    let mut dets = String::new();
    for d in report["detectors"].as_array().into_iter().flatten() {
        let res = match d["skipped"].as_str() {
            Some(why) => format!("skipped: {}", xml_escape(why)),
            None => format!("{} rows flagged on its own", d["flagged_alone"]),
        };
        dets.push_str(&format!(
            "<tr><td>{}</td><td>{res}</td><td>{}</td></tr>",
            xml_escape(d["detector"].as_str().unwrap_or("")),
            xml_escape(&limit_text(d, measured))
        ));
    }
    if measured {
        dets.push_str(&format!(
            "<tr><td><b>combined</b></td><td>{} rows flagged</td><td>{}</td></tr>",
            report["flagged_count"],
            xml_escape(&limit_text(
                &serde_json::json!({"detection_limit": report["detection_limit"]}),
                true
            ))
        ));
    }
    let mut figures = svg_histogram("Rewards (flagged rows in red)", &r, &hl, 30);
    figures.push_str(&svg_histogram(
        "Combined suspicion, −log10 p (flagged rows in red)",
        &scored.combined,
        &hl,
        30,
    ));
    for s in scored.scores.iter().filter(|s| s.skipped.is_none()) {
        let Some(expected) = &s.expected else {
            continue;
        };
        let band = scored.limits.as_ref().and_then(|l| {
            l.detectors
                .iter()
                .find(|c| c.detector == s.detector)
                .and_then(|c| c.detection_limit)
        });
        // A replay's expected reward is the environment's own: say so.
        let what = if s.detector == "replay" {
            "replayed"
        } else {
            "expected"
        };
        let title = format!(
            "{}: stored against {what} reward (4000 rows evenly strided, flagged rows in red{})",
            s.detector,
            band.map(|b| format!(
                "; band |r − r̂| < {}: poisons outside it are flagged with probability ≥ 0.9",
                fmt_delta(b)
            ))
            .unwrap_or_default()
        );
        figures.push_str(&svg_expected(
            &title,
            &format!("{what} reward"),
            rewards,
            expected,
            flagged,
            band,
            4000,
        ));
        // On a log axis: a replay's clean rows at float32 rounding, its poisons decades up.
        figures.push_str(&svg_residuals(
            &format!(
                "{}: |stored − {what} reward| (log axis; flagged rows in red, detection limit dashed)",
                s.detector
            ),
            &format!("|stored − {what} reward|"),
            rewards,
            expected,
            flagged,
            band,
            40,
        ));
    }
    if let Some(l) = &scored.limits {
        figures.push_str(&svg_limit_curve(l));
    }
    let mut caveat: String = report["findings"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|f| format!("<p><b>Finding</b>: {}</p>", xml_escape(&finding_text(f))))
        .collect();
    if let Some(c) = report["caveat"].as_str() {
        caveat.push_str(&format!("<p><i>{}</i></p>", xml_escape(c)));
    }
    format!(
        "<!doctype html><html><head><meta charset=\"utf-8\"><title>o2o-audit scan</title><style>body{{font-family:sans-serif;max-width:60em;margin:2em auto}}table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:2px 6px;font-size:90%}}figure{{display:inline-block;margin:0.5em}}</style></head><body>\
<h1>o2o-audit scan: {}</h1><p>{} rows, env <code>{}</code>, sha256 <code>{}</code>. Verdict: <b>{}</b> ({} rows flagged).</p>{caveat}\
<table><tr><th>detector</th><th>result</th><th>detection limit</th></tr>{dets}</table>{figures}<h2>Most suspicious rows</h2><table><tr><th>row</th><th>episode</th><th>step</th><th>reward</th><th>p-value</th><th>reasons</th></tr>{rows}</table></body></html>\n",
        xml_escape(report["file"].as_str().unwrap_or("")),
        report["rows"],
        xml_escape(report["env"].as_str().unwrap_or("")),
        report["sha256"].as_str().unwrap_or(""),
        report["verdict"].as_str().unwrap_or(""),
        report["flagged_count"],
    )
}
