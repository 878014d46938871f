//! Content rules of the dataset format, checked on every read and before every write.
//!
//! Hard errors make a dataset unusable (a NaN reward poisons every Q-value it touches);
//! warnings are defects that real datasets have and users should know about (D4RL's
//! `next_observations` that disagree with the next row, D4RL #86; rows that are both
//! terminal and timeout, d3rlpy #463).

use std::collections::HashMap;
use std::fmt;

use serde::{Deserialize, Serialize};

use crate::{Column, Dataset, DatasetError, Space};

/// How many offending rows an [`Issue`] lists.
pub const FIRST_ROWS: usize = 5;

/// Whether an issue makes the dataset unusable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Severity {
    /// The dataset is refused.
    Error,
    /// Reported by `inspect` and `validate`; the dataset is still read.
    Warning,
}

/// One rule broken by one or more rows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Issue {
    /// Error or warning.
    pub severity: Severity,
    /// The column concerned.
    pub column: String,
    /// How many rows break the rule.
    pub count: u64,
    /// The first offending rows (0-based), at most [`FIRST_ROWS`].
    pub rows: Vec<u64>,
    /// What is wrong and what was expected.
    pub message: String,
}

impl fmt::Display for Issue {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "column `{}`: {}", self.column, self.message)?;
        if !self.rows.is_empty() {
            let rows: Vec<String> = self.rows.iter().map(|r| r.to_string()).collect();
            let more = if self.count as usize > self.rows.len() {
                ", …"
            } else {
                ""
            };
            write!(
                f,
                " ({} row{}; first: {}{more})",
                self.count,
                plural(self.count),
                rows.join(", ")
            )?;
        }
        Ok(())
    }
}

fn plural(n: u64) -> &'static str {
    if n == 1 { "" } else { "s" }
}

/// The outcome of [`validate`].
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Report {
    /// Every broken rule, errors first.
    pub issues: Vec<Issue>,
}

impl Report {
    /// The hard errors.
    pub fn errors(&self) -> impl Iterator<Item = &Issue> {
        self.issues.iter().filter(|i| i.severity == Severity::Error)
    }
    /// The warnings.
    pub fn warnings(&self) -> impl Iterator<Item = &Issue> {
        self.issues
            .iter()
            .filter(|i| i.severity == Severity::Warning)
    }
    /// Whether there is no hard error.
    pub fn is_valid(&self) -> bool {
        self.errors().next().is_none()
    }

    /// `Ok(self)` without hard errors, else [`DatasetError::Invalid`] listing them for `path`.
    pub fn into_result(self, path: &std::path::Path) -> Result<Self, DatasetError> {
        if self.is_valid() {
            return Ok(self);
        }
        Err(DatasetError::Invalid {
            path: path.to_path_buf(),
            issues: self
                .issues
                .into_iter()
                .filter(|i| i.severity == Severity::Error)
                .collect(),
        })
    }
}

/// Collects the rows breaking one rule.
struct Rule {
    severity: Severity,
    column: &'static str,
    message: String,
    count: u64,
    rows: Vec<u64>,
}

impl Rule {
    fn new(severity: Severity, column: &'static str, message: impl Into<String>) -> Self {
        Rule {
            severity,
            column,
            message: message.into(),
            count: 0,
            rows: Vec::new(),
        }
    }
    fn hit(&mut self, row: usize) {
        self.count += 1;
        if self.rows.len() < FIRST_ROWS {
            self.rows.push(row as u64);
        }
    }
    fn finish(self, out: &mut Vec<Issue>) {
        if self.count > 0 {
            out.push(Issue {
                severity: self.severity,
                column: self.column.to_string(),
                count: self.count,
                rows: self.rows,
                message: self.message,
            });
        }
    }
}

/// Checks every content rule of the format on `ds`.
pub fn validate(ds: &Dataset) -> Report {
    let mut issues = Vec::new();
    let meta = ds.meta();
    check_values(
        ds.observation(),
        &meta.observation_space,
        "observation",
        &mut issues,
    );
    check_values(
        ds.next_observation(),
        &meta.observation_space,
        "next_observation",
        &mut issues,
    );
    check_values(ds.action(), &meta.action_space, "action", &mut issues);

    let mut reward = Rule::new(
        Severity::Error,
        "reward",
        "reward is NaN or infinite; rewards must be finite",
    );
    for (i, r) in ds.reward().iter().enumerate() {
        if !r.is_finite() {
            reward.hit(i);
        }
    }
    reward.finish(&mut issues);

    if let Some(st) = ds.state() {
        for (name, width, values) in [("qpos", st.nq(), st.qpos()), ("qvel", st.nv(), st.qvel())] {
            let mut rule = Rule::new(
                Severity::Warning,
                name,
                "NaN or infinite state entry; env-replay gives this row no evidence",
            );
            for (i, row) in values.chunks_exact(width.max(1)).enumerate() {
                if row.iter().any(|x| !x.is_finite()) {
                    rule.hit(i);
                }
            }
            rule.finish(&mut issues);
        }
    }

    check_episodes(ds, &mut issues);
    check_time_limit(ds, &mut issues);
    import_findings(ds, &mut issues);

    if ds.is_empty() {
        issues.push(Issue {
            severity: Severity::Warning,
            column: "episode".into(),
            count: 0,
            rows: vec![],
            message: "the dataset has no rows".into(),
        });
    }
    issues.sort_by_key(|i| i.severity == Severity::Warning);
    Report { issues }
}

fn check_values(col: &Column, space: &Space, name: &'static str, out: &mut Vec<Issue>) {
    match (col, space) {
        (Column::Discrete(v), Space::Discrete { n, start }) => {
            let end = start.saturating_add_unsigned(*n);
            let mut rule = Rule::new(
                Severity::Error,
                name,
                format!("value outside the space {space}: expected an integer in [{start}, {end})"),
            );
            for (i, x) in v.iter().enumerate() {
                if *x < *start || *x >= end {
                    rule.hit(i);
                }
            }
            rule.finish(out);
        }
        (Column::Box { width, values }, Space::Box { low, high, .. })
            if *width == space.width() =>
        {
            let mut finite = Rule::new(
                Severity::Error,
                name,
                "NaN or infinite entry; values must be finite",
            );
            let mut bounds = Rule::new(
                Severity::Warning,
                name,
                format!("entry outside the bounds of the space {space}"),
            );
            for (i, row) in values.chunks_exact(*width).enumerate() {
                if row.iter().any(|x| !x.is_finite()) {
                    finite.hit(i);
                } else if row
                    .iter()
                    .zip(low.iter().zip(high))
                    .any(|(x, (l, h))| x < l || x > h)
                {
                    bounds.hit(i);
                }
            }
            finite.finish(out);
            bounds.finish(out);
        }
        _ => out.push(Issue {
            severity: Severity::Error,
            column: name.into(),
            count: col.len() as u64,
            rows: vec![],
            message: format!(
                "a column of width {} cannot hold the space {space}",
                col.width()
            ),
        }),
    }
}

fn check_episodes(ds: &Dataset, out: &mut Vec<Issue>) {
    let (ep, step) = (ds.episode(), ds.step());
    let (term, tout) = (ds.terminal(), ds.timeout());
    let mut split = Rule::new(
        Severity::Error,
        "episode",
        "episode id reappears after other episodes; each episode's rows must be contiguous",
    );
    let mut first_step = Rule::new(Severity::Error, "step", "episode does not start at step 0");
    let mut gap = Rule::new(
        Severity::Error,
        "step",
        "step is not the previous row's step + 1 within its episode",
    );
    let mut early_end = Rule::new(
        Severity::Error,
        "terminal",
        "terminal or timeout set on a row that is not its episode's last",
    );
    let mut both = Rule::new(
        Severity::Warning,
        "timeout",
        "terminal and timeout both set (a known D4RL defect, d3rlpy #463); treated as terminal",
    );
    let mut chain = Rule::new(
        Severity::Warning,
        "next_observation",
        "next_observation differs from the next row's observation inside an episode (cf. D4RL #86)",
    );
    let mut seen: HashMap<u32, usize> = HashMap::new();
    for i in 0..ds.len() {
        let starts = i == 0 || ep[i] != ep[i - 1];
        if starts {
            if seen.insert(ep[i], i).is_some() {
                split.hit(i);
            }
            if step[i] != 0 {
                first_step.hit(i);
            }
        } else {
            if step[i - 1].checked_add(1) != Some(step[i]) {
                gap.hit(i);
            }
            if term[i - 1] || tout[i - 1] {
                early_end.hit(i - 1);
            }
            if !rows_chain(ds, i - 1) {
                chain.hit(i - 1);
            }
        }
        if term[i] && tout[i] {
            both.hit(i);
        }
    }
    for rule in [split, first_step, gap, early_end, both, chain] {
        rule.finish(out);
    }
}

/// Episodes longer than the env's time limit (`o2o.max_episode_steps`, recorded on
/// import for the D4RL locomotion families) are missing a timeout (D4RL #162: replay
/// datasets whose truncations were never flagged).
fn check_time_limit(ds: &Dataset, out: &mut Vec<Issue>) {
    let Some(limit) = ds
        .meta()
        .extra
        .get(crate::import::family::KEY_MAX_EPISODE_STEPS)
        .and_then(|v| v.parse::<usize>().ok())
        .filter(|&l| l > 0)
    else {
        return;
    };
    let mut rule = Rule::new(
        Severity::Warning,
        "timeout",
        format!(
            "episode runs past the env's time limit of {limit} steps without a timeout: timeouts are \
             missing (cf. D4RL #162); rows listed are each such episode's step {limit}"
        ),
    );
    for r in ds.episodes() {
        if r.len() > limit {
            rule.hit(r.start + limit);
        }
    }
    rule.finish(out);
}

/// Defects the import found in the source that the content no longer shows (e.g.
/// timeouts it had to derive), kept in `o2o.import`.
fn import_findings(ds: &Dataset, out: &mut Vec<Issue>) {
    let Some(json) = ds.meta().extra.get(crate::import::KEY_IMPORT) else {
        return;
    };
    match serde_json::from_str::<crate::import::Notes>(json) {
        Ok(notes) => out.extend(notes.findings.into_iter().map(|mut i| {
            i.severity = Severity::Warning;
            i.message = format!("import: {}", i.message);
            i
        })),
        Err(e) => out.push(Issue {
            severity: Severity::Warning,
            column: "episode".into(),
            count: 0,
            rows: vec![],
            message: format!(
                "metadata `{}` is not readable: {e}",
                crate::import::KEY_IMPORT
            ),
        }),
    }
}

/// Whether row `i`'s next observation is row `i + 1`'s observation.
fn rows_chain(ds: &Dataset, i: usize) -> bool {
    match (ds.next_observation().get(i), ds.observation().get(i + 1)) {
        (Some(a), Some(b)) => match (a, b) {
            (crate::ValueRef::Discrete(a), crate::ValueRef::Discrete(b)) => a == b,
            (crate::ValueRef::Box(a), crate::ValueRef::Box(b)) => a == b,
            _ => false,
        },
        _ => true,
    }
}
