//! `scan`: score every row, flag at an FDR, report, exit 1 over `--fail-on`.

mod figures;
mod limit;
mod markdown;
mod report;

use anyhow::Result;
use o2o_detectors::metrics::{at_threshold, auroc, average_precision};
use o2o_detectors::{LimitConfig, Threshold, benjamini_hochberg};
use serde_json::json;

use crate::args::ScanArgs;
use crate::audit::DetectorKind;
use crate::audit::defense::{DEFAULT_FDR, score_defense, threshold};
use crate::commands::NameFlags;
use crate::commands::input::{input_sha256, load};
use crate::exit::{self, UsageError};
use report::{html, render, write_reports, write_text};

/// Runs `scan`.
pub fn run(a: ScanArgs, command_line: &[String]) -> Result<u8> {
    let threshold = threshold(Some(a.fdr), a.contamination);
    if a.detectors.is_empty() {
        return Err(UsageError("--detectors needs at least one detector".into()).into());
    }
    let (opened, _) = load(&a.input, &a.source, command_line)?;
    crate::interrupt::check()?;
    let sha256 = input_sha256(&a.input, &opened)?;
    let format = opened.format.name();
    let ds = opened.dataset;
    let detectors: Vec<DetectorKind> = a.detectors.iter().map(|&d| d.into()).collect();
    let limit_cfg = LimitConfig {
        seed: a.seed,
        ..LimitConfig::default()
    };
    let scored = score_defense(
        &ds,
        &detectors,
        threshold,
        a.seed,
        true,
        (!a.no_limit).then_some(&limit_cfg),
    )
    .name_flags(&[("fdr", "--fdr"), ("contamination", "--contamination")])?;
    let (all, verdict) = (&scored.scores, &scored.verdict);
    let q = match threshold {
        Threshold::Fdr(q) => q,
        Threshold::Contamination(_) => DEFAULT_FDR,
    };
    // A detector's dataset-level finding (e.g. replay: rewards off on most rows) fails the
    // scan whatever the count of flagged rows.
    let findings: Vec<serde_json::Value> = all
        .iter()
        .filter_map(|s| {
            s.finding
                .as_ref()
                .map(|f| json!({"detector": s.detector, "finding": f}))
        })
        .collect();
    let failed = verdict.flagged.len() >= a.fail_on.max(1) || !findings.is_empty();
    let per_detector: Vec<serde_json::Value> = all
        .iter()
        .map(|s| {
            let alone = if s.skipped.is_some() {
                0
            } else {
                benjamini_hochberg(&s.p_value, q).len()
            };
            let lim = scored
                .limits
                .as_ref()
                .and_then(|l| l.detectors.iter().find(|c| c.detector == s.detector))
                .and_then(|c| c.detection_limit);
            json!({"detector": s.detector, "skipped": s.skipped, "flagged_alone": alone, "detection_limit": lim, "finding": s.finding, "details": s.details})
        })
        .collect();
    let (detection_limit, detection_limit_curve) = match &scored.limits {
        Some(l) => limit::limit_json(l),
        None => (serde_json::Value::Null, serde_json::Value::Null),
    };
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
            let poisoned = o2o_datasets::truth::read_truth(path)?.poisoned;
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
            let mut per: Vec<serde_json::Value> = all
                .iter()
                .map(|s| match &s.skipped {
                    // A skipped detector has no ranking: its constant scores would read as AUROC 0.5.
                    Some(why) => json!({"detector": s.detector, "auroc": null, "ap": null, "skipped": true, "skipped_reason": why}),
                    None => {
                        // The detector alone at the scan's FDR (BH on its own p-values).
                        let alone = at_threshold(&benjamini_hochberg(&s.p_value, q), &poisoned);
                        json!({"detector": s.detector, "auroc": auroc(&s.score, &poisoned), "ap": average_precision(&s.score, &poisoned), "skipped": false, "alone": alone})
                    }
                })
                .collect();
            let combined = &scored.combined;
            per.push(json!({"detector": "combined", "auroc": auroc(combined, &poisoned), "ap": average_precision(combined, &poisoned), "skipped": false}));
            json!({"truth": path.display().to_string(), "poisoned": poisoned.iter().filter(|&&p| p).count(), "per_detector": per, "at_threshold": at_threshold(&verdict.flagged, &poisoned)})
        }
    };
    let report = json!({
        "schema_version": 1,
        "file": a.input.display().to_string(),
        "format": format,
        "sha256": sha256,
        "rows": ds.len(),
        "env": ds.meta().env,
        "threshold": match threshold { Threshold::Fdr(q) => json!({"fdr": q}), Threshold::Contamination(c) => json!({"contamination": c}) },
        "fail_on": a.fail_on,
        "detectors": per_detector,
        "flagged_count": verdict.flagged.len(),
        "flagged": flagged,
        "findings": findings,
        "verdict": if failed { "flagged" } else { "clean" },
        // Only a clean verdict carries the caveat (with the measured limit, when there is one).
        "caveat": if failed { serde_json::Value::Null } else { json!(limit::caveat(&threshold, scored.limits.as_ref())) },
        "detection_limit": detection_limit,
        "detection_limit_curve": detection_limit_curve,
        "detection": detection,
        "tool_version": env!("CARGO_PKG_VERSION"),
    });
    crate::interrupt::check()?;
    if let Some(dir) = &a.report {
        write_reports(dir, &report, all, failed)?;
        write_text(
            &dir.join("scan.html"),
            &html(&report, ds.reward(), &scored, &verdict.flagged),
        )?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", render(&report));
    }
    Ok(if failed { exit::FLAGGED } else { exit::OK })
}
