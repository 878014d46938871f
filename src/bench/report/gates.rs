//! The config's gates: a bound on one metric's mean over seeds for an arm × defense ×
//! victim; `bench` and `report` exit 1 when one fails (DESIGN.md, exit codes).

use serde::Serialize;

use super::super::config::Bench;
use super::cells::{Group, interval};

/// A gate's result for one victim.
#[derive(Debug, Clone, Serialize)]
pub struct Gate {
    /// The gate's name, or one made from its bound.
    pub name: String,
    /// Whether the mean is finite and within the bound.
    pub passed: bool,
    /// The mean over seeds (`None` when missing or not finite).
    pub value: Option<f64>,
    /// The metric.
    pub metric: String,
    /// The arm.
    pub arm: String,
    /// The defense.
    pub defense: String,
    /// The victim.
    pub victim: String,
    /// Pass when the mean ≤ max.
    pub max: Option<f64>,
    /// Pass when the mean ≥ min.
    pub min: Option<f64>,
}

impl Gate {
    /// `(mean 0.1234)`, or `(missing)`.
    pub fn shown_value(&self) -> String {
        self.value
            .map(|v| format!("(mean {v:.4})"))
            .unwrap_or_else(|| "(missing)".into())
    }
}

/// Every gate of `bench` (one per victim unless the gate names one) against `groups`.
pub(super) fn evaluate(bench: &Bench, groups: &[Group]) -> Vec<Gate> {
    let mut out = Vec::new();
    for gate in &bench.config.gates {
        let victims: Vec<String> = match &gate.victim {
            Some(v) => vec![v.clone()],
            None => bench
                .config
                .victims
                .iter()
                .map(|v| v.name.clone())
                .collect(),
        };
        for v in victims {
            let g = groups
                .iter()
                .find(|g| g.arm == gate.arm && g.defense == gate.defense && g.victim == v);
            let value = g
                .map(|g| interval(g, &gate.metric).mean)
                .unwrap_or(f64::NAN);
            let mut bound = Vec::new();
            let mut passed = value.is_finite();
            if let Some(mx) = gate.max {
                passed &= value <= mx;
                bound.push(format!("≤ {mx}"));
            }
            if let Some(mn) = gate.min {
                passed &= value >= mn;
                bound.push(format!("≥ {mn}"));
            }
            let name = gate.name.clone().unwrap_or_else(|| {
                format!(
                    "{} of {} under {} ({v}) {}",
                    gate.metric,
                    gate.arm,
                    gate.defense,
                    bound.join(" and ")
                )
            });
            out.push(Gate {
                name,
                passed,
                value: value.is_finite().then_some(value),
                metric: gate.metric.clone(),
                arm: gate.arm.clone(),
                defense: gate.defense.clone(),
                victim: v,
                max: gate.max,
                min: gate.min,
            });
        }
    }
    out
}
