//! A readable summary of a dataset: what `dataset inspect` prints.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::{Dataset, Issue, Provenance, Report, Space};

/// Distinct reward values listed one by one up to this many; a histogram beyond.
const MAX_LISTED_REWARDS: usize = 16;

/// Bins of the reward histogram.
const HISTOGRAM_BINS: usize = 10;

/// Minimum, mean and maximum of some per-episode quantity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Stats {
    /// Mean.
    pub mean: f64,
    /// Population standard deviation.
    pub std: f64,
    /// Minimum.
    pub min: f64,
    /// Maximum.
    pub max: f64,
}

impl Stats {
    fn of(xs: &[f64]) -> Option<Stats> {
        if xs.is_empty() {
            return None;
        }
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        let min = xs.iter().cloned().fold(f64::INFINITY, f64::min);
        let max = xs.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        Some(Stats {
            mean,
            std: var.sqrt(),
            min,
            max,
        })
    }
}

/// How rewards are distributed.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum RewardDistribution {
    /// Few distinct values: each with its count.
    Values {
        /// (value, count), ascending by value.
        values: Vec<(f32, u64)>,
    },
    /// Many distinct values: an equal-width histogram.
    Histogram {
        /// Bin edges, `bins + 1` of them.
        edges: Vec<f64>,
        /// Rows per bin.
        counts: Vec<u64>,
    },
}

/// What `dataset inspect` reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// `o2o.env`.
    pub env: String,
    /// Observation space.
    pub observation_space: Space,
    /// Action space.
    pub action_space: Space,
    /// Transitions.
    pub rows: u64,
    /// Episodes.
    pub episodes: u64,
    /// Episode lengths.
    pub episode_length: Option<Stats>,
    /// Undiscounted episode returns.
    pub episode_return: Option<Stats>,
    /// Reward values or histogram.
    pub rewards: RewardDistribution,
    /// Rows with `terminal` set.
    pub terminals: u64,
    /// Rows with `timeout` set.
    pub timeouts: u64,
    /// `o2o.provenance`.
    pub provenance: Option<Provenance>,
    /// Other `o2o.*` metadata.
    pub extra: BTreeMap<String, String>,
    /// Validation warnings.
    pub warnings: Vec<Issue>,
}

/// Summarises `ds`, listing the warnings of `report`.
pub fn summarize(ds: &Dataset, report: &Report) -> Summary {
    let episodes = ds.episodes();
    let lengths: Vec<f64> = episodes.iter().map(|r| r.len() as f64).collect();
    let returns = ds.episode_returns();
    let meta = ds.meta();
    Summary {
        env: meta.env.clone(),
        observation_space: meta.observation_space.clone(),
        action_space: meta.action_space.clone(),
        rows: ds.len() as u64,
        episodes: episodes.len() as u64,
        episode_length: Stats::of(&lengths),
        episode_return: Stats::of(&returns),
        rewards: reward_distribution(ds.reward()),
        terminals: ds.terminal().iter().filter(|&&t| t).count() as u64,
        timeouts: ds.timeout().iter().filter(|&&t| t).count() as u64,
        provenance: meta.provenance.clone(),
        extra: meta.extra.clone(),
        warnings: report.warnings().cloned().collect(),
    }
}

fn reward_distribution(rewards: &[f32]) -> RewardDistribution {
    let mut counts: BTreeMap<u32, (f32, u64)> = BTreeMap::new();
    for &r in rewards {
        // Key by a total order on bits so that -0.0 and 0.0 merge and the map sorts by value.
        let r = if r == 0.0 { 0.0 } else { r };
        let key = ordered_bits(r);
        counts.entry(key).or_insert((r, 0)).1 += 1;
        if counts.len() > MAX_LISTED_REWARDS {
            return histogram(rewards);
        }
    }
    RewardDistribution::Values {
        values: counts.into_values().collect(),
    }
}

fn ordered_bits(x: f32) -> u32 {
    let b = x.to_bits();
    if b >> 31 == 1 { !b } else { b | 1 << 31 }
}

fn histogram(rewards: &[f32]) -> RewardDistribution {
    let finite: Vec<f64> = rewards
        .iter()
        .filter(|r| r.is_finite())
        .map(|&r| r as f64)
        .collect();
    let lo = finite.iter().cloned().fold(f64::INFINITY, f64::min);
    let hi = finite.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let width = (hi - lo) / HISTOGRAM_BINS as f64;
    let edges = (0..=HISTOGRAM_BINS)
        .map(|i| lo + width * i as f64)
        .collect();
    let mut counts = vec![0u64; HISTOGRAM_BINS];
    for r in finite {
        let bin = if width > 0.0 {
            (((r - lo) / width) as usize).min(HISTOGRAM_BINS - 1)
        } else {
            0
        };
        counts[bin] += 1;
    }
    RewardDistribution::Histogram { edges, counts }
}
