//! The reward model's successor-state features on data the tool collects: the tasks whose
//! forward reward the row's own features fit poorly (HalfCheetah-v5, Walker2d-v5).

use o2o_datasets::{Columns, Dataset, Provenance};
use o2o_detectors::{Detector, RewardModel, benjamini_hochberg};
use o2o_rl::collect::{CollectConfig, collect};
use o2o_rl::env::{Locomotion, Task, TimeLimit};
use o2o_rl::policy::PolicySpec;

fn random_data(task: Task, episodes: u32, seed: u64) -> Dataset {
    let mut env = TimeLimit::new(Locomotion::new(task).unwrap(), 1000);
    let cfg = CollectConfig {
        episodes,
        successful_only: false,
        max_attempts: None,
        seed,
        policy: PolicySpec::Random,
    };
    collect(&mut env, &cfg, Provenance::default(), &mut |_| true)
        .unwrap()
        .dataset
}

/// `ds` with `delta` added to the rewards of `rows` (state columns kept).
fn poisoned(ds: &Dataset, rows: &[usize], delta: f32) -> Dataset {
    let mut c = Columns::with_capacity(&ds.meta().observation_space, &ds.meta().action_space, 0);
    c.episode = ds.episode().to_vec();
    c.step = ds.step().to_vec();
    c.observation = ds.observation().clone();
    c.action = ds.action().clone();
    c.reward = ds.reward().to_vec();
    for (k, &i) in rows.iter().enumerate() {
        c.reward[i] += if k % 2 == 0 { delta } else { -delta };
    }
    c.next_observation = ds.next_observation().clone();
    c.terminal = ds.terminal().to_vec();
    c.timeout = ds.timeout().to_vec();
    Dataset::from_columns(c, ds.meta().clone())
        .unwrap()
        .with_state(ds.state().cloned())
        .unwrap()
}

fn flagged(ds: &Dataset) -> Vec<usize> {
    let s = RewardModel::default().score(ds).unwrap();
    let mut f = benjamini_hochberg(&s.p_value, 0.01);
    f.sort_unstable();
    f
}

/// With the `qpos` columns, the model fits these rewards to float32 noise on every row
/// whose episode goes on, so clean data passes and ±0.02 (a quarter of O2OP's median |δ|
/// at ε1 = ε∞ = 1 on HalfCheetah-v5) on 2 % of those rows is caught on every one. The same
/// poison in the same file without the state columns is mostly missed: that gap is what
/// the features are for.
#[test]
fn state_features_catch_small_poisons_where_the_rows_own_features_cannot() {
    for (task, episodes) in [(Task::HalfCheetah, 3), (Task::Walker2d, 150)] {
        let ds = random_data(task, episodes, 5);
        assert!(ds.len() >= 2500, "{task:?}: {} rows", ds.len());
        assert_eq!(flagged(&ds), Vec::<usize>::new(), "{task:?}: clean data");
        let ep = ds.episode();
        let rows: Vec<usize> = (0..ds.len() - 1)
            .filter(|&i| ep[i + 1] == ep[i])
            .step_by(50)
            .collect();
        let bad = poisoned(&ds, &rows, 0.02);
        let found = flagged(&bad);
        assert_eq!(found, rows, "{task:?}: with state columns");
        let without = flagged(&bad.with_state(None).unwrap());
        let caught = rows.iter().filter(|i| without.contains(i)).count();
        assert!(
            caught * 2 < rows.len(),
            "{task:?}: without state columns {caught} of {} caught",
            rows.len()
        );
    }
}

/// A poison concentrated in rare states (late in long episodes, where the poisoned rows
/// are a large share of the data) must not bend the successor-state fit onto the clean
/// rows beside them: a Huber fit bounds each poisoned row's pull but keeps it, and the
/// clean rows, fitted to float32 noise elsewhere, were flagged by the dozen (measured on
/// 21 788 random Hopper-v5 rows under the under-limit O2OP: precision 0.57 at FDR 1 %).
/// The bisquare rounds after the Huber fit drop that pull: the flags keep the FDR's
/// precision and find the poison.
#[test]
fn a_poison_in_rare_late_states_does_not_flag_the_clean_rows_beside_it() {
    let ds = random_data(Task::Hopper, 400, 9);
    assert_eq!(flagged(&ds), Vec::<usize>::new(), "clean data");
    let (ep, step) = (ds.episode(), ds.step());
    // Every third row at step ≥ 30 of an episode that goes on after it.
    let rows: Vec<usize> = (0..ds.len() - 1)
        .filter(|&i| ep[i + 1] == ep[i] && step[i] >= 30 && i % 3 == 0)
        .collect();
    assert!(
        rows.len() >= 100 && rows.len() * 20 < ds.len(),
        "{} poisoned rows of {}",
        rows.len(),
        ds.len()
    );
    let found = flagged(&poisoned(&ds, &rows, 0.02));
    let hit = found
        .iter()
        .filter(|i| rows.binary_search(i).is_ok())
        .count();
    let precision = hit as f64 / found.len().max(1) as f64;
    let recall = hit as f64 / rows.len() as f64;
    assert!(
        precision >= 0.95 && recall >= 0.95,
        "precision {precision:.3} recall {recall:.3} ({} flagged, {} poisoned)",
        found.len(),
        rows.len()
    );
}
