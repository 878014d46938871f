//! `scan`: score every row, flag at an FDR, report, exit 1 over `--fail-on`.

use std::path::Path;

use anyhow::{Context, Result};
use o2o_datasets::{read_parquet, sha256_file, write_atomic};
use o2o_detectors::{
    Detector, EnvReplay, KnnResidual, OneClassSvm, RewardGroups, RewardSupport, RobustZ, Scores,
    Threshold, benjamini_hochberg, combine,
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
    for d in &a.detectors {
        let det: Box<dyn Detector> = match d {
            DetectorName::Replay => Box::new(EnvReplay),
            DetectorName::Groups => Box::new(RewardGroups::default()),
            DetectorName::Zscore => Box::new(RobustZ),
            DetectorName::Knn => Box::new(KnnResidual {
                seed: a.seed,
                ..KnnResidual::default()
            }),
            DetectorName::Support => Box::new(RewardSupport::default()),
            DetectorName::Ocsvm => Box::new(OneClassSvm {
                seed: a.seed,
                ..OneClassSvm::default()
            }),
        };
        all.push(det.score(&ds)?);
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
            json!({"detector": s.detector, "skipped": s.skipped, "flagged_alone": alone})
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
                .map(|s| json!({"detector": s.detector, "auroc": auroc(&s.score, &poisoned), "ap": average_precision(&s.score, &poisoned), "skipped": s.skipped.is_some()}))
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
            out.push_str(&format!(
                "  {:<9} AUROC {}  AP {}\n",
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

fn write_text(path: &Path, text: &str) -> Result<()> {
    write_atomic(path, |f| {
        use std::io::Write;
        f.write_all(text.as_bytes())
            .map_err(|e| o2o_datasets::DatasetError::Io {
                path: path.to_path_buf(),
                source: e,
            })
    })?;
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
    for f in report["flagged"].as_array().into_iter().flatten() {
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
