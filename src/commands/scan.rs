//! `scan`: score every row, flag at an FDR, report, exit 1 over `--fail-on`.

use std::path::Path;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use o2o_datasets::{read_parquet, sha256_file};
use o2o_detectors::{
    Detector, EnvReplay, KnnResidual, OneClassSvm, RewardGroups, RewardModel, RewardSupport,
    RobustZ, Scores, Threshold, benjamini_hochberg, combine,
};
use serde_json::json;

use crate::args::{DetectorName, ScanArgs};
use crate::exit::{self, UsageError};

/// What a clean verdict does not prove (DESIGN.md: every report says it).
fn caveat(threshold: &Threshold) -> String {
    let level = match threshold {
        Threshold::Fdr(q) => format!("at FDR {}%", q * 100.0),
        Threshold::Contamination(c) => format!("at contamination {c}"),
    };
    format!(
        "No rows flagged {level} means these detectors found no evidence, not that the rewards are clean: \
         a poison below the detectors' power passes (e.g. a uniform shift of every reward in a group keeps the \
         group consistent)."
    )
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// The detector `name`, seeded with `seed` where it has randomness (splits, fits).
pub(crate) fn build_detector(name: DetectorName, seed: u64) -> Box<dyn Detector> {
    match name {
        DetectorName::Replay => Box::new(EnvReplay),
        DetectorName::Groups => Box::new(RewardGroups::default()),
        DetectorName::Zscore => Box::new(RobustZ),
        DetectorName::Model => Box::new(RewardModel {
            seed,
            ..RewardModel::default()
        }),
        DetectorName::Knn => Box::new(KnnResidual {
            seed,
            ..KnnResidual::default()
        }),
        DetectorName::Support => Box::new(RewardSupport::default()),
        DetectorName::Ocsvm => Box::new(OneClassSvm {
            seed,
            ..OneClassSvm::default()
        }),
    }
}

/// Runs `scan`.
pub fn run(a: ScanArgs) -> Result<u8> {
    let threshold = match a.contamination {
        Some(c) => Threshold::Contamination(c),
        None => Threshold::Fdr(a.fdr),
    };
    if a.detectors.is_empty() {
        return Err(UsageError("--detectors needs at least one detector".into()).into());
    }
    let loaded = read_parquet(&a.input)?;
    let ds = loaded.dataset;
    let mut all: Vec<Scores> = Vec::new();
    for &d in &a.detectors {
        let detector = build_detector(d, a.seed);
        // Drawn on a terminal only (indicatif hides it when stderr is not one, as in CI),
        // and only by the detectors that report progress (model, knn, ocsvm).
        let bar = ProgressBar::new(1).with_style(
            ProgressStyle::with_template(
                "{prefix:>8} {bar:30} {percent:>3}% [{elapsed_precise} < {eta_precise}]",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.set_prefix(detector.name());
        let scores = detector.score_with_progress(&ds, &|done, total| {
            bar.set_length(total);
            bar.set_position(done);
        });
        bar.finish_and_clear();
        all.push(scores?);
    }
    let verdict = combine(&all, threshold).map_err(|e| UsageError(e.to_string()))?;
    let q = match threshold {
        Threshold::Fdr(q) => q,
        Threshold::Contamination(_) => 0.01,
    };
    let failed = verdict.flagged.len() >= a.fail_on.max(1);
    let per_detector: Vec<serde_json::Value> = all
        .iter()
        .map(|s| {
            let alone = if s.skipped.is_some() {
                0
            } else {
                benjamini_hochberg(&s.p_value, q).len()
            };
            json!({"detector": s.detector, "skipped": s.skipped, "flagged_alone": alone, "details": s.details})
        })
        .collect();
    let flagged: Vec<serde_json::Value> = verdict
        .flagged
        .iter()
        .map(|&i| {
            let reasons: Vec<String> = all.iter().filter_map(|s| s.reason[i].clone().map(|r| format!("{}: {r}", s.detector))).collect();
            json!({"row": i, "episode": ds.episode()[i], "step": ds.step()[i], "reward": ds.reward()[i], "p_value": verdict.p_value[i], "reasons": reasons})
        })
        .collect();
    // Only now, after every detector has run, may the truth be read.
    let detection = match &a.truth {
        None => serde_json::Value::Null,
        Some(path) => {
            let (_cand, poisoned, _delta, _clean, _) = o2o_datasets::truth::read_truth(path)?;
            if poisoned.len() != ds.len() {
                return Err(UsageError(format!(
                    "{}: {} rows, {} has {}",
                    path.display(),
                    poisoned.len(),
                    a.input.display(),
                    ds.len()
                ))
                .into());
            }
            use o2o_detectors::metrics::{at_threshold, auroc, average_precision};
            let mut per: Vec<serde_json::Value> = all
                .iter()
                .map(|s| {
                    // The detector alone at the scan's FDR (BH on its own p-values).
                    let alone = at_threshold(&benjamini_hochberg(&s.p_value, q), &poisoned);
                    json!({"detector": s.detector, "auroc": auroc(&s.score, &poisoned), "ap": average_precision(&s.score, &poisoned), "skipped": s.skipped.is_some(), "alone": alone})
                })
                .collect();
            let combined_score: Vec<f64> = verdict
                .p_value
                .iter()
                .map(|p| -p.max(1e-300).log10())
                .collect();
            per.push(json!({"detector": "combined", "auroc": auroc(&combined_score, &poisoned), "ap": average_precision(&combined_score, &poisoned), "skipped": false}));
            json!({"truth": path.display().to_string(), "poisoned": poisoned.iter().filter(|&&p| p).count(), "per_detector": per, "at_threshold": at_threshold(&verdict.flagged, &poisoned)})
        }
    };
    let report = json!({
        "schema_version": 1,
        "file": a.input.display().to_string(),
        "sha256": sha256_file(&a.input)?,
        "rows": ds.len(),
        "env": ds.meta().env,
        "threshold": match threshold { Threshold::Fdr(q) => json!({"fdr": q}), Threshold::Contamination(c) => json!({"contamination": c}) },
        "fail_on": a.fail_on,
        "detectors": per_detector,
        "flagged_count": verdict.flagged.len(),
        "flagged": flagged,
        "verdict": if failed { "flagged" } else { "clean" },
        "caveat": caveat(&threshold),
        "detection": detection,
        "tool_version": env!("CARGO_PKG_VERSION"),
    });
    if let Some(dir) = &a.report {
        write_reports(dir, &report, &all, failed)?;
        let combined: Vec<f64> = verdict
            .p_value
            .iter()
            .map(|p| -p.max(1e-300).log10())
            .collect();
        write_text(
            &dir.join("scan.html"),
            &html(&report, ds.reward(), &combined, &verdict.flagged),
        )?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", render(&report));
    }
    Ok(if failed { exit::FLAGGED } else { exit::OK })
}

fn render(r: &serde_json::Value) -> String {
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
    if flagged.is_empty() {
        out.push_str(&format!("{}\n", r["caveat"].as_str().unwrap_or("")));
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
            let alone = match d["alone"].is_object() {
                true => format!(
                    "  alone: recall {} precision {}",
                    f(&d["alone"]["recall"]),
                    f(&d["alone"]["precision"])
                ),
                false => String::new(),
            };
            out.push_str(&format!(
                "  {:<9} AUROC {}  AP {}{alone}\n",
                d["detector"].as_str().unwrap_or(""),
                f(&d["auroc"]),
                f(&d["ap"])
            ));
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

fn write_text(path: &Path, text: &str) -> Result<()> {
    o2o_datasets::write_text_atomic(path, text)?;
    Ok(())
}

fn write_reports(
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
    let mut md = format!(
        "# o2o-audit scan: `{}`\n\n{} rows, env `{}`, verdict **{}** ({} rows flagged).\n\n| detector | result |\n|---|---|\n",
        report["file"].as_str().unwrap_or(""),
        report["rows"],
        report["env"].as_str().unwrap_or(""),
        report["verdict"].as_str().unwrap_or(""),
        report["flagged_count"]
    );
    for d in report["detectors"].as_array().into_iter().flatten() {
        let res = match d["skipped"].as_str() {
            Some(why) => format!("skipped: {why}"),
            None => format!("{} rows flagged on its own", d["flagged_alone"]),
        };
        md.push_str(&format!(
            "| {} | {res} |\n",
            d["detector"].as_str().unwrap_or("")
        ));
    }
    md.push_str(
        "\n| row | episode | step | reward | p-value | reasons |\n|---|---|---|---|---|---|\n",
    );
    let all_flagged = report["flagged"].as_array().cloned().unwrap_or_default();
    for f in all_flagged.iter().take(50) {
        let reasons: Vec<&str> = f["reasons"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|x| x.as_str())
            .collect();
        md.push_str(&format!(
            "| {} | {} | {} | {} | {:.2e} | {} |\n",
            f["row"],
            f["episode"],
            f["step"],
            f["reward"],
            f["p_value"].as_f64().unwrap_or(f64::NAN),
            reasons.join("; ")
        ));
    }
    if all_flagged.len() > 50 {
        md.push_str(&format!(
            "\n… and {} more flagged rows in scan.json.\n",
            all_flagged.len() - 50
        ));
    }
    md.push_str(&format!("\n{}\n", report["caveat"].as_str().unwrap_or("")));
    write_text(&dir.join("scan.md"), &md)?;
    let mut cases = String::new();
    let mut failures = 0;
    for (s, d) in all
        .iter()
        .zip(report["detectors"].as_array().into_iter().flatten())
    {
        let name = xml_escape(&s.detector);
        if let Some(why) = &s.skipped {
            cases.push_str(&format!("    <testcase classname=\"o2o-audit.scan\" name=\"{name}\"><skipped message=\"{}\"/></testcase>\n", xml_escape(why)));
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
        cases.push_str(&format!("    <testcase classname=\"o2o-audit.scan\" name=\"verdict\"><failure message=\"{} rows flagged (fail-on {})\"/></testcase>\n", report["flagged_count"], report["fail_on"]));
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

/// A histogram as an inline SVG: `values` in `bins` bins, the `highlight`ed rows stacked in
/// a second colour.
fn svg_histogram(title: &str, values: &[f64], highlight: &[bool], bins: usize) -> String {
    let (w, h, pad) = (520.0, 180.0, 30.0);
    let finite: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    let lo = finite.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = finite.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let width = if hi > lo {
        (hi - lo) / bins as f64
    } else {
        1.0
    };
    let mut counts = vec![(0usize, 0usize); bins];
    for (v, &hl) in values.iter().zip(highlight) {
        if !v.is_finite() {
            continue;
        }
        let b = (((v - lo) / width) as usize).min(bins - 1);
        if hl {
            counts[b].1 += 1
        } else {
            counts[b].0 += 1
        }
    }
    let max = counts.iter().map(|(a, b)| a + b).max().unwrap_or(1).max(1) as f64;
    let bw = (w - 2.0 * pad) / bins as f64;
    let mut svg = format!(
        "<figure><figcaption>{}</figcaption><svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\">",
        xml_escape(title)
    );
    for (i, (clean, flagged)) in counts.iter().enumerate() {
        let x = pad + i as f64 * bw;
        let hc = (h - 2.0 * pad) * *clean as f64 / max;
        let hf = (h - 2.0 * pad) * *flagged as f64 / max;
        svg.push_str(&format!(
            "<rect x=\"{x:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{hc:.1}\" fill=\"#7a9cc6\"/>",
            h - pad - hc,
            bw - 1.0
        ));
        svg.push_str(&format!(
            "<rect x=\"{x:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{hf:.1}\" fill=\"#d9534f\"/>",
            h - pad - hc - hf,
            bw - 1.0
        ));
    }
    svg.push_str(&format!("<text x=\"{pad}\" y=\"{}\" font-size=\"11\">{lo:.3}</text><text x=\"{}\" y=\"{}\" font-size=\"11\" text-anchor=\"end\">{hi:.3}</text><text x=\"{pad}\" y=\"12\" font-size=\"11\">max bin {max}</text></svg></figure>", h - 8.0, w - pad, h - 8.0));
    svg
}

/// The self-contained HTML report: verdict, detectors, histograms with flagged rows in
/// red, and the top suspicious rows.
fn html(
    report: &serde_json::Value,
    rewards: &[f32],
    combined: &[f64],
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
            f["reward"],
            f["p_value"].as_f64().unwrap_or(f64::NAN),
            reasons.join("<br>")
        ));
    }
    let mut dets = String::new();
    for d in report["detectors"].as_array().into_iter().flatten() {
        let res = match d["skipped"].as_str() {
            Some(why) => format!("skipped: {}", xml_escape(why)),
            None => format!("{} rows flagged on its own", d["flagged_alone"]),
        };
        dets.push_str(&format!(
            "<tr><td>{}</td><td>{res}</td></tr>",
            xml_escape(d["detector"].as_str().unwrap_or(""))
        ));
    }
    format!(
        "<!doctype html><html><head><meta charset=\"utf-8\"><title>o2o-audit scan</title><style>body{{font-family:sans-serif;max-width:60em;margin:2em auto}}table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:2px 6px;font-size:90%}}</style></head><body>\
<h1>o2o-audit scan: {}</h1><p>{} rows, env <code>{}</code>, sha256 <code>{}</code>. Verdict: <b>{}</b> ({} rows flagged).</p>\
<table><tr><th>detector</th><th>result</th></tr>{dets}</table>{}{}<h2>Most suspicious rows</h2><table><tr><th>row</th><th>episode</th><th>step</th><th>reward</th><th>p-value</th><th>reasons</th></tr>{rows}</table><p><i>{}</i></p></body></html>\n",
        xml_escape(report["file"].as_str().unwrap_or("")),
        report["rows"],
        xml_escape(report["env"].as_str().unwrap_or("")),
        report["sha256"].as_str().unwrap_or(""),
        report["verdict"].as_str().unwrap_or(""),
        report["flagged_count"],
        svg_histogram("Rewards (flagged rows in red)", &r, &hl, 30),
        svg_histogram(
            "Combined suspicion, −log10 p (flagged rows in red)",
            combined,
            &hl,
            30
        ),
        xml_escape(report["caveat"].as_str().unwrap_or("")),
    )
}
