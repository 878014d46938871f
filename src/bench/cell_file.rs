//! A cell's file `cells/CELL.parquet`: its curve, its effectiveness and detection scores,
//! and how its victim came about (the completion marker of the cell).

use anyhow::{Context, Result};
use o2o_datasets::table::{TableColumn, write_table};
use o2o_rl::o2o::{self, Phase, RunSummary};

use super::config::{AttackKind, Bench};
use super::exec::{Cell, Results};
use super::job::{Defended, Trained};

/// The effectiveness scores of a run (DESIGN.md "Scoring").
struct OnlineDrop {
    /// The offline-end return minus the online minimum.
    drop: f64,
    /// The mean of (offline-end − online return) over the first `area_epochs` online
    /// epochs.
    area: f64,
}

/// The [`OnlineDrop`] of `summary` over its first `area_epochs` online epochs.
fn drops(summary: &RunSummary, area_epochs: u32) -> OnlineDrop {
    let online: Vec<f64> = summary
        .rows
        .iter()
        .filter(|r| r.phase == Phase::Online)
        .map(|r| r.eval_return_mean)
        .collect();
    let end = summary.offline_end_return;
    let k = online.len().min(area_epochs as usize);
    let area = if k == 0 {
        f64::NAN
    } else {
        online[..k].iter().map(|r| end - r).sum::<f64>() / k as f64
    };
    OnlineDrop {
        drop: end - summary.online_min_return,
        area,
    }
}

pub(super) fn write_cell(
    bench: &Bench,
    res: &Results,
    cell: &Cell,
    d: &Defended,
    tr: &Trained,
) -> Result<()> {
    let (summary, det) = (&tr.summary, &d.detection);
    let (poisoned_rows, rows_trained) = (d.poisoned_rows, d.data.len() as u64);
    let arm = &bench.arms[cell.arm];
    let rows = &summary.rows;
    let n = rows.len();
    let text = |s: &str| TableColumn::Text(vec![s.to_string(); n]);
    let f = |x: f64| TableColumn::F64(vec![x; n]);
    let drop = drops(summary, bench.config.scoring.area_epochs);
    // The run's curve (curves.parquet's columns), then the cell's constants.
    let mut t = o2o::curve_table(rows);
    t.push("cell", text(&cell.id));
    t.push("arm", text(&arm.id));
    t.push(
        "attack",
        text(arm.attack.map_or("clean", AttackKind::label)),
    );
    t.push("eps1", f(arm.budget.eps1));
    t.push("defense", text(&bench.defenses[cell.defense].name));
    t.push("victim", text(&bench.config.victims[cell.victim].name));
    t.push("seed", TableColumn::U64(vec![cell.seed; n]));
    t.push("offline_return", f(summary.offline_tail_return));
    t.push("offline_end", f(summary.offline_end_return));
    t.push("online_min", f(summary.online_min_return));
    t.push("online_mean", f(summary.online_mean_return));
    t.push("online_end", f(summary.online_end_return));
    t.push("online_drop", f(drop.drop));
    t.push("online_drop_area", f(drop.area));
    t.push("auroc", f(det.auroc));
    t.push("ap", f(det.ap));
    t.push("precision", f(det.precision));
    t.push("recall", f(det.recall));
    t.push("detection_limit", f(det.detection_limit));
    t.push("clean_lost", f(det.clean_lost));
    t.push("flagged", TableColumn::U64(vec![det.flagged; n]));
    t.push("poisoned_rows", TableColumn::U64(vec![poisoned_rows; n]));
    t.push("rows_trained", TableColumn::U64(vec![rows_trained; n]));
    // The cell whose victim this is (the cell itself, or the one it was reused from), and
    // the members K of the batched run that trained it (0: the unbatched runner).
    t.push("trained_by", text(&tr.by));
    t.push("batch_members", TableColumn::U64(vec![tr.members; n]));
    let path = res.cell(&cell.id);
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    write_table(&t, &[], &path)?;
    Ok(())
}
