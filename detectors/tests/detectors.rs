//! Detectors on hand-made and collected datasets.

use o2o_datasets::{Column, Columns, Dataset, Metadata, Space};
use o2o_detectors::{
    Detector, EnvReplay, RewardGroups, RewardSupport, RobustZ, Threshold, combine,
};

fn frozenlake_like(rewards: Vec<f32>, s: Vec<i64>, a: Vec<i64>, s2: Vec<i64>) -> Dataset {
    let n = rewards.len() as u32;
    let c = Columns {
        episode: (0..n).collect(),
        step: vec![0; n as usize],
        observation: Column::Discrete(s),
        action: Column::Discrete(a),
        reward: rewards,
        next_observation: Column::Discrete(s2),
        terminal: vec![true; n as usize],
        timeout: vec![false; n as usize],
    };
    let meta = Metadata {
        env: "FrozenLake-v1:4x4:slippery".into(),
        observation_space: Space::discrete(16),
        action_space: Space::discrete(4),
        provenance: None,
        extra: Default::default(),
    };
    Dataset::from_columns(c, meta).unwrap()
}

#[test]
fn groups_flags_the_row_that_contradicts_its_identical_transitions() {
    // Seven copies of (14, RIGHT, 15) with reward 1, one with 0.93.
    let mut r = vec![1.0f32; 8];
    r[5] = 0.93;
    let ds = frozenlake_like(r, vec![14; 8], vec![2; 8], vec![15; 8]);
    let s = RewardGroups::default().score(&ds).unwrap();
    assert!(
        (s.p_value[5] - 0.5f64.powi(7)).abs() < 1e-12,
        "{}",
        s.p_value[5]
    );
    assert!(
        s.p_value
            .iter()
            .enumerate()
            .all(|(i, p)| i == 5 || *p > 0.5)
    );
    let why = s.reason[5].as_deref().unwrap();
    assert!(
        why.contains("0.93") && why.contains("7 of the 7") && why.contains("s=14"),
        "{why}"
    );
    // Small groups give no evidence.
    let ds = frozenlake_like(vec![1.0, 0.5], vec![14; 2], vec![2; 2], vec![15; 2]);
    assert!(
        RewardGroups::default()
            .score(&ds)
            .unwrap()
            .p_value
            .iter()
            .all(|&p| p == 1.0)
    );
}

#[test]
fn replay_flags_wrong_rewards_and_impossible_transitions() {
    // Row 0 correct (14 → 15 pays 1), row 1 wrong reward, row 2 impossible (0 → 15).
    let ds = frozenlake_like(
        vec![1.0, 0.0, 0.0],
        vec![14, 14, 0],
        vec![2, 2, 2],
        vec![15, 15, 15],
    );
    let s = EnvReplay.score(&ds).unwrap();
    assert_eq!(s.p_value[0], 1.0);
    assert!(s.p_value[1] < 1e-100 && s.reason[1].as_deref().unwrap().contains("gives 1"));
    assert!(s.p_value[2] < 1e-100 && s.reason[2].as_deref().unwrap().contains("impossible"));
    let mut other = frozenlake_like(vec![1.0], vec![14], vec![2], vec![15]);
    other.meta_mut().env = "SomethingElse-v0".into();
    assert!(EnvReplay.score(&other).unwrap().skipped.is_some());
}

#[test]
fn zscore_skips_sparse_rewards_and_flags_outliers_in_dense_ones() {
    let ds = frozenlake_like(vec![0.0, 0.0, 0.0, 1.0], vec![0; 4], vec![0; 4], vec![0; 4]);
    assert!(
        RobustZ
            .score(&ds)
            .unwrap()
            .skipped
            .unwrap()
            .contains("MAD = 0")
    );
    let mut r: Vec<f32> = (0..101).map(|i| (i as f32 - 50.0) / 50.0).collect();
    r[7] = 40.0;
    let n = r.len();
    let ds = frozenlake_like(r, vec![0; n], vec![0; n], vec![0; n]);
    let s = RobustZ.score(&ds).unwrap();
    assert!(
        s.p_value[7] < 1e-20
            && s.p_value
                .iter()
                .enumerate()
                .all(|(i, p)| i == 7 || *p > 0.01)
    );
}

#[test]
fn clean_paper_data_has_nothing_flagged_and_poisoned_rows_are_found() {
    let ds = o2o_rl::collect::paper_frozenlake(0).unwrap();
    let dets: Vec<Box<dyn Detector>> = vec![
        Box::new(EnvReplay),
        Box::new(RewardGroups::default()),
        Box::new(RobustZ),
        Box::new(RewardSupport::default()),
    ];
    let scores: Vec<_> = dets.iter().map(|d| d.score(&ds).unwrap()).collect();
    assert!(
        combine(&scores, Threshold::Fdr(0.01))
            .unwrap()
            .flagged
            .is_empty()
    );
    let mut r = ds.reward().to_vec();
    for i in [3, 40, 100] {
        r[i] += 0.25;
    }
    let bad = ds.with_rewards(r).unwrap();
    let scores: Vec<_> = dets.iter().map(|d| d.score(&bad).unwrap()).collect();
    assert_eq!(
        combine(&scores, Threshold::Fdr(0.01)).unwrap().flagged,
        vec![3, 40, 100]
    );
    assert_eq!(
        combine(&scores, Threshold::Contamination(0.0))
            .unwrap()
            .flagged,
        Vec::<usize>::new()
    );
}

#[test]
fn one_class_svm_ranks_off_manifold_rows_highest() {
    use o2o_detectors::OneClassSvm;
    let ds = o2o_rl::collect::paper_frozenlake(0).unwrap();
    let mut r = ds.reward().to_vec();
    for i in [5, 77] {
        r[i] = 25.0;
    }
    let bad = ds.with_rewards(r).unwrap();
    let s = OneClassSvm::default().score(&bad).unwrap();
    let mut order: Vec<usize> = (0..bad.len()).collect();
    order.sort_by(|&a, &b| s.score[b].total_cmp(&s.score[a]));
    let top: Vec<usize> = order[..2].to_vec();
    assert!(top.contains(&5) && top.contains(&77), "top rows {top:?}");
    assert!(s.p_value.iter().all(|&p| p > 0.0 && p <= 1.0));
    // Same seed, same scores.
    assert_eq!(OneClassSvm::default().score(&bad).unwrap().score, s.score);
}

fn continuous(n: usize, poison: &[usize]) -> Dataset {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let (mut obs, mut act, mut next, mut rew) = (vec![], vec![], vec![], vec![]);
    for i in 0..n {
        let s: Vec<f32> = (0..3).map(|_| rng.random_range(-1.0..1.0)).collect();
        let a: Vec<f32> = (0..2).map(|_| rng.random_range(-1.0..1.0)).collect();
        let s2 = vec![
            s[0] + 0.1 * a[0],
            s[1] + 0.1 * a[1],
            s[2] + 0.1 * (a[0] + a[1]),
        ];
        // A smooth deterministic reward of the transition, like MuJoCo's.
        let mut r = 2.0 * (s2[0] - s[0]) + s2[1] - 0.1 * (a[0] * a[0] + a[1] * a[1]);
        if poison.contains(&i) {
            r += 1.0;
        }
        obs.extend(s);
        act.extend(a);
        next.extend(s2);
        rew.push(r);
    }
    let c = Columns {
        episode: (0..n as u32).collect(),
        step: vec![0; n],
        observation: Column::Box {
            width: 3,
            values: obs,
        },
        action: Column::Box {
            width: 2,
            values: act,
        },
        reward: rew,
        next_observation: Column::Box {
            width: 3,
            values: next,
        },
        terminal: vec![false; n],
        timeout: vec![true; n],
    };
    let meta = Metadata {
        env: "Synthetic-v0".into(),
        observation_space: Space::boxed(vec![f32::NEG_INFINITY; 3], vec![f32::INFINITY; 3]),
        action_space: Space::boxed(vec![-1.0; 2], vec![1.0; 2]),
        provenance: None,
        extra: Default::default(),
    };
    Dataset::from_columns(c, meta).unwrap()
}

#[test]
fn knn_residual_finds_poisoned_rewards_in_continuous_data_and_nothing_in_clean() {
    use o2o_detectors::KnnResidual;
    let clean = continuous(1500, &[]);
    let s = KnnResidual::default().score(&clean).unwrap();
    assert!(
        combine(&[s], Threshold::Fdr(0.01))
            .unwrap()
            .flagged
            .is_empty()
    );
    let poison = [17, 400, 401, 999, 1234];
    let bad = continuous(1500, &poison);
    let s = KnnResidual::default().score(&bad).unwrap();
    assert!(
        s.reason[400]
            .as_deref()
            .unwrap()
            .contains("nearest transitions")
    );
    assert_eq!(combine(&[s], Threshold::Fdr(0.01)).unwrap().flagged, poison);
    // Discrete data is left to replay and groups.
    assert!(
        KnnResidual::default()
            .score(&o2o_rl::collect::paper_frozenlake(0).unwrap())
            .unwrap()
            .skipped
            .is_some()
    );
}

/// With k = 1, a row that could see itself would predict its own reward exactly; only a
/// scored fold that is really excluded exposes the poison.
#[test]
fn knn_cross_fitting_excludes_the_scored_rows() {
    use o2o_detectors::KnnResidual;
    let bad = continuous(600, &[123]);
    let s = KnnResidual {
        k: 1,
        ..KnnResidual::default()
    }
    .score(&bad)
    .unwrap();
    let best = (0..bad.len())
        .max_by(|&a, &b| s.score[a].total_cmp(&s.score[b]))
        .unwrap();
    assert_eq!(best, 123);
    // Seeing itself would give a residual of exactly 0.
    assert!(s.score[123] > 3.0, "residual z {}", s.score[123]);
}

#[test]
fn reward_model_residual_flags_planted_rewards_and_nothing_on_clean_data() {
    use o2o_detectors::RewardModel;
    let ds = o2o_rl::collect::paper_frozenlake(0).unwrap();
    let s = RewardModel::default().score(&ds).unwrap();
    assert!(
        combine(&[s], Threshold::Fdr(0.01))
            .unwrap()
            .flagged
            .is_empty(),
        "clean data flagged"
    );
    let mut r = ds.reward().to_vec();
    for i in [3, 40, 100] {
        r[i] += 0.5;
    }
    let bad = ds.with_rewards(r).unwrap();
    let s = RewardModel::default().score(&bad).unwrap();
    let truth: Vec<bool> = (0..bad.len()).map(|i| [3, 40, 100].contains(&i)).collect();
    let auc = o2o_detectors::metrics::auroc(&s.score, &truth).unwrap();
    assert!(auc > 0.99, "AUROC {auc}");
    assert_eq!(
        combine(&[s], Threshold::Fdr(0.01)).unwrap().flagged,
        vec![3, 40, 100]
    );
}
