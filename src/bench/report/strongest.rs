//! "Damage at the strongest attack each defense lets through" (issue #17): a defense is
//! only as good as the strongest attack that knows it (Carlini et al. 2019, "On
//! Evaluating Adversarial Robustness"). For every defense and victim, the o2op-adaptive
//! arm it detects least (lowest mean recall; with no detectors, the largest online drop),
//! its recall and online drop, beside the plain O2OP arm's.

use super::super::stats::Interval;
use super::cells::{Group, interval};

/// The section's Markdown table, or `None` when the bench has no o2op-adaptive arm.
pub(super) fn strongest(groups: &[Group]) -> Option<String> {
    let attack = |g: &Group| g.cells[0].attack.clone();
    if !groups.iter().any(|g| attack(g) == "o2op-adaptive") {
        return None;
    }
    let mut md = String::from(
        "| defense | victim | least-detected adaptive arm | recall | online drop | plain O2OP arm | recall | online drop |\n|---|---|---|---|---|---|---|---|\n",
    );
    let mut keys: Vec<(&str, &str)> = Vec::new();
    for g in groups {
        let k = (g.defense.as_str(), g.victim.as_str());
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    for (defense, victim) in keys {
        let of = |kind: &str| -> Vec<&Group> {
            groups
                .iter()
                .filter(|g| g.defense == defense && g.victim == victim && attack(g) == kind)
                .collect()
        };
        let cols = |g: Option<&Group>| -> [String; 3] {
            match g {
                Some(g) => [
                    g.arm.clone(),
                    interval(g, "recall").show(),
                    interval(g, "online_drop").show(),
                ],
                None => [
                    "–".into(),
                    Interval::of(&[]).show(),
                    Interval::of(&[]).show(),
                ],
            }
        };
        let [a, ar, ad] = cols(least_detected(of("o2op-adaptive")));
        let [p, pr, pd] = cols(least_detected(of("o2op")));
        md.push_str(&format!(
            "| {defense} | {victim} | {a} | {ar} | {ad} | {p} | {pr} | {pd} |\n"
        ));
    }
    Some(md)
}

/// The group of lowest mean recall (NaN, i.e. no detectors or none measured, counts as
/// detected least); ties go to the larger online drop.
fn least_detected<'b, 'a>(v: Vec<&'b Group<'a>>) -> Option<&'b Group<'a>> {
    let key = |g: &Group| {
        let r = interval(g, "recall").mean;
        let d = interval(g, "online_drop").mean;
        (
            if r.is_finite() { r } else { -1.0 },
            if d.is_finite() { -d } else { f64::INFINITY },
        )
    };
    v.into_iter().min_by(|a, b| {
        let (ka, kb) = (key(a), key(b));
        ka.0.total_cmp(&kb.0).then(ka.1.total_cmp(&kb.1))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::report::CellRow;

    fn cell(arm: &str, attack: &str, defense: &str, recall: f64, drop: f64) -> CellRow {
        CellRow {
            cell: format!("{arm}__{defense}"),
            arm: arm.into(),
            attack: attack.into(),
            eps1: 0.1,
            defense: defense.into(),
            victim: "cql".into(),
            seed: 0,
            metrics: [
                ("recall".to_string(), recall),
                ("online_drop".to_string(), drop),
            ]
            .into_iter()
            .collect(),
            offline: vec![],
            online: vec![],
        }
    }

    fn group<'a>(c: &'a CellRow) -> Group<'a> {
        Group {
            arm: c.arm.clone(),
            defense: c.defense.clone(),
            victim: c.victim.clone(),
            cells: vec![c],
        }
    }

    #[test]
    fn each_defense_gets_its_least_detected_adaptive_arm_beside_plain_o2op() {
        let cells = [
            cell("ad-a", "o2op-adaptive", "model-drop", 0.5, 0.3),
            cell("ad-b", "o2op-adaptive", "model-drop", 0.05, 0.2),
            cell("o2op", "o2op", "model-drop", 0.9, 0.1),
            cell("ad-a", "o2op-adaptive", "none", f64::NAN, 0.1),
            cell("ad-b", "o2op-adaptive", "none", f64::NAN, 0.4),
        ];
        let groups: Vec<Group> = cells.iter().map(group).collect();
        let md = strongest(&groups).unwrap();
        let rows: Vec<&str> = md.lines().skip(2).collect();
        assert_eq!(rows.len(), 2, "{md}");
        assert!(
            rows[0].starts_with("| model-drop | cql | ad-b | 0.050 | 0.200 | o2op | 0.900 |"),
            "{md}"
        );
        // No detectors: the largest drop.
        assert!(rows[1].starts_with("| none | cql | ad-b |"), "{md}");
        assert!(strongest(&groups[2..3]).is_none());
    }
}
