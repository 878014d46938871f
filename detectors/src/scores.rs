//! The detector contract.

use o2o_datasets::Dataset;
use serde::Serialize;

use crate::Result;
use crate::limit::Plant;

/// One detector's verdict on every row.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Scores {
    /// The detector's name.
    pub detector: String,
    /// Suspicion per row: higher = more suspicious (PyOD's convention).
    pub score: Vec<f64>,
    /// p-value per row under the detector's model of a clean row (1 where it has no
    /// evidence).
    pub p_value: Vec<f64>,
    /// A short human reason for rows the detector finds suspicious.
    pub reason: Vec<Option<String>>,
    /// Why the detector had nothing to say, when it could not apply (e.g. MAD = 0).
    pub skipped: Option<String>,
    /// The reward the detector's model expects per row, where it has one (the reward
    /// model's out-of-fold r̂; a replay's recomputed reward): what reports plot the stored
    /// reward against.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub expected: Option<Vec<f64>>,
    /// What the detector measured beyond per-row scores, for reports (e.g. `replay`: the
    /// model that replayed the data, unreplayable rows by reason, residual quantiles).
    pub details: Option<serde_json::Value>,
    /// Evidence about the dataset as a whole that no single row's p-value carries (e.g.
    /// `replay`: rewards off the replay on most rows while the next observations replay
    /// to float noise). A finding makes the scan's verdict `flagged` whatever the count
    /// of flagged rows.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub finding: Option<String>,
}

impl Scores {
    /// No evidence yet on any of `rows` rows: score 0, p = 1, no reasons.
    pub fn new(detector: &str, rows: usize) -> Self {
        Scores {
            detector: detector.into(),
            score: vec![0.0; rows],
            p_value: vec![1.0; rows],
            reason: vec![None; rows],
            skipped: None,
            expected: None,
            details: None,
            finding: None,
        }
    }

    /// Scores from residuals under a normal model: score |e/σ|, p = P(|Z| ≥ |e/σ|), and
    /// `reason(row, z)` for rows beyond 4 σ.
    pub fn from_residuals(
        detector: &str,
        resid: &[f64],
        sigma: f64,
        reason: impl Fn(usize, f64) -> String,
    ) -> Self {
        let mut out = Scores::new(detector, resid.len());
        for (i, e) in resid.iter().enumerate() {
            let z = e / sigma;
            out.score[i] = z.abs();
            out.p_value[i] = crate::stats::normal_two_sided(z);
            if z.abs() > 4.0 {
                out.reason[i] = Some(reason(i, z));
            }
        }
        out
    }

    /// A detector that does not apply: score 0, p = 1 everywhere, and why.
    pub fn skipped(detector: &str, rows: usize, why: impl Into<String>) -> Self {
        Scores {
            skipped: Some(why.into()),
            ..Scores::new(detector, rows)
        }
    }
}

/// Reports a long detector's progress: `(done, total)` work units (training steps, rows).
pub type Progress<'a> = &'a dyn Fn(u64, u64);

/// A detector: checked configuration in, per-row scores out. Detectors only see the
/// dataset, never its truth sidecar.
pub trait Detector {
    /// Short name (`groups`, `zscore`, `support`, …).
    fn name(&self) -> &'static str;
    /// Scores every row of `ds`.
    fn score(&self, ds: &Dataset) -> Result<Scores> {
        self.score_with_progress(ds, &|_, _| {})
    }
    /// Scores every row of `ds`, calling `progress(done, total)` as the work advances.
    /// Quick detectors never call it.
    fn score_with_progress(&self, ds: &Dataset, progress: Progress<'_>) -> Result<Scores>;
    /// Scores every row of `ds` and, under the same fitted models and null, the planted
    /// copies `plants` (the detection limit's injection–recovery test, [`crate::limit`]):
    /// the real rows' scores, and one p-value per plant (`None` when this detector cannot
    /// score plants). Plants never change the real rows' scores. The default rescores
    /// copies of the dataset with the plants in place of their rows
    /// ([`score_with_substituted_plants`]); detectors with a fitted model override it
    /// to score plants with that model.
    fn score_with_plants(
        &self,
        ds: &Dataset,
        plants: &[Plant],
        progress: Progress<'_>,
    ) -> Result<(Scores, Option<Vec<f64>>)> {
        score_with_substituted_plants(self, ds, plants, progress)
    }
}

/// [`Detector::score_with_plants`]'s default: the real rows' scores, and the plants
/// scored by rescoring copies of the dataset with the plants in place of their rows
/// ([`crate::limit::rescore_substituted`]); p = 1 for every plant of a skipped detector.
pub fn score_with_substituted_plants<D: Detector + ?Sized>(
    detector: &D,
    ds: &Dataset,
    plants: &[Plant],
    progress: Progress<'_>,
) -> Result<(Scores, Option<Vec<f64>>)> {
    let real = detector.score_with_progress(ds, progress)?;
    if real.skipped.is_some() || plants.is_empty() {
        return Ok((real, Some(vec![1.0; plants.len()])));
    }
    let planted = crate::limit::rescore_substituted(detector, ds, plants)?;
    Ok((real, Some(planted)))
}
