//! scan.md, made for a CI job's summary page (GitHub's `$GITHUB_STEP_SUMMARY`, a merge
//! request note): the verdict and the detection limit on top, the detectors' table, the
//! flagged rows in a collapsed `<details>` block, the caveat of a clean verdict last.

use super::report::{limit_text, reward_text};

/// Flagged rows listed in scan.md at most (all of them are in scan.json).
const MAX_ROWS: usize = 50;

/// The Markdown report of `report` (the scan.json value).
pub(super) fn scan_md(report: &serde_json::Value) -> String {
    let str_of = |k: &str| report[k].as_str().unwrap_or("").to_string();
    let measured = report["detection_limit_curve"].is_object();
    let rule = match (
        report["threshold"]["fdr"].as_f64(),
        report["threshold"]["contamination"].as_f64(),
    ) {
        (Some(q), _) => format!("Benjamini–Hochberg at FDR {q}"),
        (None, Some(c)) => format!("the most suspicious {c} of the rows"),
        _ => "the scan's threshold".into(),
    };
    let limit = limit_text(
        &serde_json::json!({"detection_limit": report["detection_limit"]}),
        measured,
    );
    let mut md = format!(
        "## o2o-audit scan: `{}`\n\n**Verdict: {}**: {} of {} rows flagged ({rule}; exit 1 from {} flagged). Detection limit (combined): {limit}.\n\nenv `{}`, format {}, sha256 `{}`.\n\n",
        str_of("file"),
        str_of("verdict"),
        report["flagged_count"],
        report["rows"],
        report["fail_on"],
        str_of("env"),
        report["format"].as_str().unwrap_or("parquet"),
        str_of("sha256"),
    );
    for f in report["findings"].as_array().into_iter().flatten() {
        md.push_str(&format!(
            "**Finding**: {}\n\n",
            super::report::finding_text(f).replace('|', "\\|")
        ));
    }
    md.push_str("| detector | result | detection limit |\n|---|---|---|\n");
    for d in report["detectors"].as_array().into_iter().flatten() {
        let res = match d["skipped"].as_str() {
            Some(why) => format!("skipped: {why}"),
            None => format!("{} rows flagged on its own", d["flagged_alone"]),
        };
        md.push_str(&format!(
            "| {} | {res} | {} |\n",
            d["detector"].as_str().unwrap_or(""),
            limit_text(d, measured)
        ));
    }
    if measured {
        md.push_str(&format!(
            "| **combined** | {} rows flagged | {limit} |\n",
            report["flagged_count"]
        ));
    }
    let flagged = report["flagged"].as_array().cloned().unwrap_or_default();
    if !flagged.is_empty() {
        let shown = if flagged.len() > MAX_ROWS {
            format!(" (the first {MAX_ROWS}; all in scan.json)")
        } else {
            String::new()
        };
        md.push_str(&format!(
            "\n<details><summary>{} flagged rows{shown}</summary>\n\n| row | episode | step | reward | p-value | reasons |\n|---|---|---|---|---|---|\n",
            flagged.len()
        ));
        for f in flagged.iter().take(MAX_ROWS) {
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
                reward_text(&f["reward"]),
                f["p_value"].as_f64().unwrap_or(f64::NAN),
                reasons.join("; ").replace('|', "\\|")
            ));
        }
        md.push_str("\n</details>\n");
    }
    if let Some(c) = report["caveat"].as_str() {
        md.push_str(&format!("\n{c}\n"));
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn verdict_and_limit_come_first_and_rows_fold_away() {
        let rows: Vec<serde_json::Value> = (0..60)
            .map(|i| serde_json::json!({"row": i, "episode": 0, "step": i, "reward": 0.5, "p_value": 1e-9, "reasons": ["replay: off | by 1"]}))
            .collect();
        let r = serde_json::json!({
            "file": "d.hdf5", "format": "d4rl", "sha256": "ab", "rows": 100, "env": "Hopper-v5",
            "threshold": {"fdr": 0.01}, "fail_on": 1, "verdict": "flagged", "flagged_count": 60,
            "flagged": rows, "detection_limit": 0.02, "detection_limit_curve": {},
            "detectors": [{"detector": "replay", "skipped": null, "flagged_alone": 60, "detection_limit": 0.02}],
            "caveat": null,
        });
        let md = scan_md(&r);
        let verdict = md
            .find("**Verdict: flagged**: 60 of 100 rows flagged")
            .unwrap();
        let limit = md.find("Detection limit (combined): |δ| ≥").unwrap();
        let table = md.find("| detector |").unwrap();
        let details = md
            .find("<details><summary>60 flagged rows (the first 50")
            .unwrap();
        assert!(verdict < limit && limit < table && table < details, "{md}");
        assert!(md.contains("format d4rl"), "{md}");
        assert_eq!(md.matches("| 1.00e-9 |").count(), 50, "{md}");
        // A `|` inside a reason does not open a table column.
        assert!(md.contains("off \\| by 1"), "{md}");
        assert!(md.trim_end().ends_with("</details>"), "{md}");
    }
}
