//! The injection–recovery detection limit and the calibrated reward-model null.

use o2o_datasets::{Column, Columns, Dataset, Metadata, Space};
use o2o_detectors::limit::{limits, plant};
use o2o_detectors::{
    Detector, LimitConfig, Limits, RewardGroups, RewardModel, RewardSupport, Threshold, combine,
};
use rand::{Rng, SeedableRng};

/// Smooth locomotion-like data: r = 2Δs₀ + s′₁ − 0.1‖a‖² (+1 healthy bonus off the falls,
/// every `len`-th row) plus uniform noise of half-width `noise`; `poison` rows get +δ.
fn noisy(n: usize, noise: f32, poison: &[(usize, f32)], len: usize) -> Dataset {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let (mut obs, mut act, mut next, mut rew) = (vec![], vec![], vec![], vec![]);
    for i in 0..n {
        let s: Vec<f32> = (0..3).map(|_| rng.random_range(-1.0..1.0)).collect();
        let a: Vec<f32> = (0..2).map(|_| rng.random_range(-1.0..1.0)).collect();
        let s2 = vec![
            s[0] + 0.1 * a[0],
            s[1] + 0.1 * a[1],
            s[2] + 0.1 * (a[0] + a[1]),
        ];
        let mut r = 2.0 * (s2[0] - s[0]) + s2[1] - 0.1 * (a[0] * a[0] + a[1] * a[1]);
        if i % len != len - 1 {
            r += 1.0;
        }
        if noise > 0.0 {
            r += rng.random_range(-noise..noise);
        }
        for &(p, d) in poison {
            if p == i {
                r += d;
            }
        }
        obs.extend(s);
        act.extend(a);
        next.extend(s2);
        rew.push(r);
    }
    let c = Columns {
        episode: (0..n).map(|i| (i / len) as u32).collect(),
        step: (0..n).map(|i| (i % len) as u32).collect(),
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
        terminal: (0..n).map(|i| i % len == len - 1).collect(),
        timeout: vec![false; n],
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

fn measure(ds: &Dataset, dets: &[Box<dyn Detector>], cfg: &LimitConfig) -> (Limits, Vec<usize>) {
    let inj = plant(ds, cfg).unwrap();
    let (mut scores, mut planted) = (vec![], vec![]);
    for d in dets {
        let (s, p) = d.score_with_plants(ds, &inj.plants, &|_, _| {}).unwrap();
        scores.push(s);
        planted.push(p);
    }
    let threshold = Threshold::Fdr(0.01);
    let verdict = combine(&scores, threshold).unwrap();
    let l = limits(
        &scores,
        &planted,
        &verdict.p_value,
        threshold,
        &inj,
        cfg.recall,
    )
    .unwrap();
    (l, verdict.flagged)
}

#[test]
fn the_detection_limit_grows_with_the_noise_and_is_deterministic_for_a_seed() {
    let dets: Vec<Box<dyn Detector>> = vec![Box::new(RewardModel::default())];
    let cfg = LimitConfig::default();
    let mut last = 0.0;
    for noise in [0.001f32, 0.01, 0.1] {
        let ds = noisy(3000, noise, &[], 20);
        let (l, flagged) = measure(&ds, &dets, &cfg);
        assert!(
            flagged.is_empty(),
            "noise {noise}: clean rows flagged {flagged:?}"
        );
        let limit = l
            .combined
            .detection_limit
            .expect("a limit below the spread");
        assert!(
            limit > last,
            "noise {noise}: limit {limit} not above the previous {last}"
        );
        // A poison of the noise's size is not caught; one of 50× it is.
        assert!(limit > noise as f64, "noise {noise}: limit {limit}");
        assert!(limit < 50.0 * noise as f64, "noise {noise}: limit {limit}");
        // The curve is a recall per grid value, rising to 1 at the spread.
        assert_eq!(l.combined.recall.len(), l.grid.len());
        assert_eq!(*l.combined.recall.last().unwrap(), 1.0);
        assert_eq!(l.detectors[0].detection_limit, Some(limit));
        last = limit;
        // Same seed, same limit and curve, bit for bit; another seed, other rows.
        let (again, _) = measure(&ds, &dets, &cfg);
        assert_eq!(again, l);
    }
    let ds = noisy(3000, 0.01, &[], 20);
    let a = plant(&ds, &cfg).unwrap();
    let b = plant(&ds, &LimitConfig { seed: 1, ..cfg }).unwrap();
    assert_eq!(a.grid, b.grid);
    assert_ne!(a.plants, b.plants);
}

#[test]
fn planted_rows_never_change_the_real_rows_scores_or_flags() {
    let poison = [(30usize, 0.5f32), (555, -0.4), (1207, 0.3)];
    let ds = noisy(2000, 0.01, &poison, 20);
    let dets: Vec<Box<dyn Detector>> = vec![
        Box::new(RewardModel::default()),
        Box::new(RewardGroups::default()),
        Box::new(RewardSupport::default()),
    ];
    let (_, flagged) = measure(&ds, &dets, &LimitConfig::default());
    let plain: Vec<_> = dets.iter().map(|d| d.score(&ds).unwrap()).collect();
    assert_eq!(
        combine(&plain, Threshold::Fdr(0.01)).unwrap().flagged,
        flagged
    );
    assert_eq!(flagged, vec![30, 555, 1207]);
    for d in &dets {
        let inj = plant(&ds, &LimitConfig::default()).unwrap();
        let (s, _) = d.score_with_plants(&ds, &inj.plants, &|_, _| {}).unwrap();
        assert_eq!(s, d.score(&ds).unwrap(), "{}", d.name());
    }
}

/// The default rescoring (plants in place of their rows) agrees with the reward model's
/// own plant scoring where both apply: a large plant is caught by both, a tiny one by
/// neither.
#[test]
fn substituted_rescoring_and_skipped_detectors() {
    let ds = noisy(2000, 0.01, &[], 20);
    let cfg = LimitConfig::default();
    let dets: Vec<Box<dyn Detector>> = vec![Box::new(RewardGroups::default())];
    let (l, _) = measure(&ds, &dets, &cfg);
    // groups needs discrete data: skipped, no curve, no combined limit.
    assert!(
        l.detectors[0]
            .not_measured
            .as_deref()
            .unwrap()
            .starts_with("skipped")
    );
    assert!(l.combined.detection_limit.is_none());
    let inj = plant(&ds, &cfg).unwrap();
    let m = RewardModel::default();
    let (_, own) = m.score_with_plants(&ds, &inj.plants, &|_, _| {}).unwrap();
    let own = own.unwrap();
    let sub = o2o_detectors::limit::rescore_substituted(&m, &ds, &inj.plants[..400]).unwrap();
    let big = inj.plants.len() - 1;
    assert!(own[big] < 1e-10);
    assert!(own[0] > 0.01 && sub[0] > 0.01);
}
