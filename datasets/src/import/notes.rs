//! What an import kept, ignored and derived: printed by `dataset import`, stored in the
//! metadata key `o2o.import`, and re-listed by `dataset validate`.

use serde::{Deserialize, Serialize};

use crate::{Issue, Severity};

/// Metadata key of the import notes (JSON of [`Notes`]).
pub const KEY_IMPORT: &str = "o2o.import";

/// The record of one import.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Notes {
    /// `d4rl`, `minari` or `npz`.
    pub format: String,
    /// Rows (transitions) in the source.
    pub rows_in_source: u64,
    /// Source rows that have no counterpart in the dataset (see `derived`).
    pub rows_dropped: u64,
    /// Source keys that were not imported (`infos/qpos`, `metadata/algorithm`, ...).
    pub ignored: Vec<String>,
    /// Fields computed rather than copied, and how.
    pub derived: Vec<String>,
    /// Other facts about the source (defects that the content keeps and `validate` finds
    /// again, the env recognised, ...).
    pub notes: Vec<String>,
    /// Defects of the source that the imported content no longer shows (e.g. timeouts
    /// that had to be derived): `validate` lists them as warnings.
    pub findings: Vec<Issue>,
}

impl Notes {
    pub(crate) fn new(format: &str) -> Self {
        Notes {
            format: format.to_string(),
            ..Default::default()
        }
    }
    pub(crate) fn note(&mut self, s: String) {
        self.notes.push(s);
    }
    pub(crate) fn derive(&mut self, s: String) {
        self.derived.push(s);
    }
    pub(crate) fn ignore(&mut self, key: String) {
        self.ignored.push(key);
    }
    pub(crate) fn warn(&mut self, column: &str, count: u64, rows: Vec<u64>, message: String) {
        self.findings.push(Issue {
            severity: Severity::Warning,
            column: column.to_string(),
            count,
            rows,
            message,
        });
    }

    /// The JSON stored under [`KEY_IMPORT`].
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }
}
