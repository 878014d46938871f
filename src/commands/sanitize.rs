//! `sanitize`: apply a remedy to the rows a scan flagged.

use anyhow::{Context, Result};
use o2o_datasets::truth::read_truth;
use o2o_datasets::{Dataset, Source, read_parquet, sha256_file, write_parquet};
use o2o_detectors::remedy::{drop_rows, reference_rewards, replace_rewards, shift_rewards};
use serde_json::json;

use crate::args::{RemedyName, SanitizeArgs};
use crate::exit::{self, UsageError};

/// Runs `sanitize`.
pub fn run(a: SanitizeArgs, command_line: &[String]) -> Result<u8> {
    if a.output == a.input {
        return Err(UsageError(format!(
            "-o {} would overwrite the input",
            a.output.display()
        ))
        .into());
    }
    if a.oracle_truth.is_some() && a.remedy != RemedyName::Shift {
        return Err(UsageError("--oracle-truth only applies to --remedy shift".into()).into());
    }
    let ds = read_parquet(&a.input)?.dataset;
    let text = std::fs::read_to_string(&a.scan)
        .map_err(|e| UsageError(format!("{}: {e}", a.scan.display())))?;
    let scan: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| UsageError(format!("{}: not a scan report: {e}", a.scan.display())))?;
    let sha = sha256_file(&a.input)?;
    if scan["sha256"].as_str() != Some(sha.as_str()) {
        return Err(UsageError(format!(
            "{} was made from another file than {} (sha256 differs)",
            a.scan.display(),
            a.input.display()
        ))
        .into());
    }
    let mut flagged: Vec<usize> = scan["flagged"]
        .as_array()
        .ok_or_else(|| UsageError(format!("{}: no `flagged` list", a.scan.display())))?
        .iter()
        .map(|f| {
            f["row"]
                .as_u64()
                .map(|r| r as usize)
                .filter(|&r| r < ds.len())
        })
        .collect::<Option<Vec<_>>>()
        .ok_or_else(|| {
            UsageError(format!(
                "{}: a flagged row is not a row of {}",
                a.scan.display(),
                a.input.display()
            ))
        })?;
    flagged.sort_unstable();
    flagged.dedup();
    let oracle = match &a.oracle_truth {
        Some(t) => {
            let (cand, _p, delta, _c, _) = read_truth(t)?;
            if cand.len() != ds.len() {
                return Err(UsageError(format!(
                    "{}: {} rows, the dataset has {}",
                    t.display(),
                    cand.len(),
                    ds.len()
                ))
                .into());
            }
            Some((cand, delta))
        }
        None => None,
    };
    let (out, detail) = apply_remedy(&ds, &flagged, a.remedy, oracle.as_ref())?;
    let mut out = out;
    let mut prov = crate::commands::provenance(command_line);
    prov.source = Some(Source {
        path: a.input.display().to_string(),
        sha256: sha,
        format: "o2o-parquet".into(),
    });
    prov.config = json!({"remedy": format!("{:?}", a.remedy).to_lowercase(), "scan": a.scan.display().to_string(), "flagged": flagged.len(), "detail": detail});
    out.meta_mut().provenance = Some(prov);
    write_parquet(&out, &a.output).with_context(|| format!("writing {}", a.output.display()))?;
    eprintln!(
        "wrote {}: {} flagged rows remedied by {:?} ({detail}), {} rows",
        a.output.display(),
        flagged.len(),
        a.remedy,
        out.len()
    );
    Ok(exit::OK)
}

/// Applies `remedy` to the `flagged` rows (sorted, unique) of `ds`. `oracle` = the truth's
/// (candidate, delta) columns for the oracle shift (paper 6.5 (ii): the mean δ over the
/// candidates). Returns the remedied dataset and what was done.
pub(crate) fn apply_remedy(
    ds: &Dataset,
    flagged: &[usize],
    remedy: RemedyName,
    oracle: Option<&(Vec<bool>, Vec<f32>)>,
) -> Result<(Dataset, serde_json::Value)> {
    Ok(match remedy {
        RemedyName::Drop => (drop_rows(ds, flagged)?, json!({"dropped": flagged.len()})),
        RemedyName::Model => {
            let refs = reference_rewards(ds, flagged);
            (
                replace_rewards(ds, flagged, &refs).map_err(|e| UsageError(e.to_string()))?,
                json!({"replaced": flagged.len()}),
            )
        }
        RemedyName::Shift => {
            let (mean, source) = match oracle {
                Some((cand, delta)) => {
                    let c: Vec<usize> = (0..cand.len()).filter(|&i| cand[i]).collect();
                    let m = c.iter().map(|&i| delta[i] as f64).sum::<f64>() / c.len().max(1) as f64;
                    (m, "oracle truth")
                }
                None => {
                    let refs = reference_rewards(ds, flagged);
                    let diffs: Vec<f64> = flagged
                        .iter()
                        .filter_map(|&i| refs[i].map(|r| ds.reward()[i] as f64 - r as f64))
                        .collect();
                    if diffs.is_empty() && !flagged.is_empty() {
                        return Err(UsageError("no reference rewards to estimate the mean poison from; use --oracle-truth or --remedy drop".into()).into());
                    }
                    (
                        diffs.iter().sum::<f64>() / diffs.len().max(1) as f64,
                        "estimated against the reference rewards",
                    )
                }
            };
            (
                shift_rewards(ds, flagged, mean)?,
                json!({"shift": mean, "shift_source": source}),
            )
        }
    })
}
