//! Env-replay of the MuJoCo locomotion tasks on data the tool collects.

use o2o_datasets::{Column, Columns, Dataset, Provenance};
use o2o_detectors::{Detector, EnvReplay, benjamini_hochberg, replayed_rewards};
use o2o_rl::collect::{CollectConfig, collect};
use o2o_rl::env::{Env, Locomotion, Task, TimeLimit};
use o2o_rl::policy::PolicySpec;

fn collect_with(env: &mut dyn Env, episodes: u32, seed: u64) -> Dataset {
    let cfg = CollectConfig {
        episodes,
        successful_only: false,
        max_attempts: None,
        seed,
        policy: PolicySpec::Random,
    };
    collect(env, &cfg, Provenance::default(), &mut |_| true)
        .unwrap()
        .dataset
}

fn random_data(task: Task, episodes: u32, seed: u64) -> Dataset {
    let mut env = TimeLimit::new(Locomotion::new(task).unwrap(), 1000);
    collect_with(&mut env, episodes, seed)
}

/// The columns of `ds` with `edit` applied (state columns kept).
fn edited(ds: &Dataset, edit: impl FnOnce(&mut Columns)) -> Dataset {
    let mut c = Columns::with_capacity(&ds.meta().observation_space, &ds.meta().action_space, 0);
    c.episode = ds.episode().to_vec();
    c.step = ds.step().to_vec();
    c.observation = ds.observation().clone();
    c.action = ds.action().clone();
    c.reward = ds.reward().to_vec();
    c.next_observation = ds.next_observation().clone();
    c.terminal = ds.terminal().to_vec();
    c.timeout = ds.timeout().to_vec();
    edit(&mut c);
    Dataset::from_columns(c, ds.meta().clone())
        .unwrap()
        .with_state(ds.state().cloned())
        .unwrap()
}

fn set(col: &mut Column, row: usize, j: usize, v: f32) {
    if let Column::Box { width, values } = col {
        values[row * *width + j] = v;
    }
}

#[test]
fn replay_agrees_with_the_tools_own_stepping_on_all_three_tasks() {
    for (k, task) in Task::ALL.into_iter().enumerate() {
        let ds = random_data(task, 4, 10 + k as u64);
        assert!(ds.state().is_some(), "{task:?}: collect writes qpos/qvel");
        for (from, data) in [
            ("state", ds.clone()),
            ("observations", ds.clone().with_state(None).unwrap()),
        ] {
            let s = EnvReplay.score(&data).unwrap();
            assert!(s.skipped.is_none(), "{task:?} {from}: {:?}", s.skipped);
            assert!(
                benjamini_hochberg(&s.p_value, 0.01).is_empty(),
                "{task:?} {from}: flagged clean rows"
            );
            let d = s.details.clone().unwrap();
            assert_eq!(
                d["model"].as_str().unwrap().split(' ').next(),
                Some(task.id())
            );
            // Only observed velocities at the ±10 clip stop a replay of clean data.
            let clipped = d["unreplayable"]["velocity_at_clip"].as_u64().unwrap_or(0);
            assert_eq!(
                d["replayed"].as_u64(),
                Some(ds.len() as u64 - clipped),
                "{d}"
            );
            assert_eq!(
                d["unreplayable"].as_object().unwrap().len(),
                (clipped > 0) as usize
            );
            let rmax = d["reward_residual"]["max"].as_f64().unwrap();
            let nmax = d["next_observation_residual"]["max"].as_f64().unwrap();
            let big = ds.reward().iter().fold(1f32, |m, r| m.max(r.abs())) as f64;
            if from == "state" {
                // From the exact state: the float32 rounding of the stored values.
                assert_eq!(clipped, 0);
                assert!(rmax <= 4.0 * f32::EPSILON as f64 * big, "{task:?}: {d}");
                assert!(nmax <= 2e-6, "{task:?}: {d}");
            } else {
                // From the rounded observation, through contacts.
                assert!(rmax <= 1e-5 && nmax <= 1e-3, "{task:?}: {d}");
            }
            assert!(
                d["reward_residual"]["noise_scale_f32_units"]
                    .as_f64()
                    .unwrap()
                    <= 1.0
            );
            // The replayed rewards are the stored ones up to that noise.
            let rep = replayed_rewards(&data).unwrap();
            assert_eq!(rep.iter().filter(|r| r.is_none()).count() as u64, clipped);
            for (a, b) in rep.iter().zip(ds.reward()) {
                if let Some(a) = a {
                    assert!((a - b).abs() as f64 <= rmax + 1e-7, "{task:?}");
                }
            }
        }
    }
}

#[test]
fn a_poisoned_reward_and_a_tampered_next_observation_are_separate_reasons() {
    let ds = random_data(Task::Hopper, 3, 1).with_state(None).unwrap();
    let bad = edited(&ds, |c| {
        c.reward[5] += 1e-3;
        if let Column::Box { width, values } = &mut c.next_observation {
            values[9 * *width + 3] += 1e-3;
        }
    });
    let s = EnvReplay.score(&bad).unwrap();
    let flagged = benjamini_hochberg(&s.p_value, 0.01);
    assert_eq!(flagged, vec![5, 9]);
    let r5 = s.reason[5].as_deref().unwrap();
    let r9 = s.reason[9].as_deref().unwrap();
    assert!(
        r5.starts_with("reward off the replay") && !r5.contains("next_observation"),
        "{r5}"
    );
    assert!(
        r9.starts_with("next_observation off the replay") && r9.contains("entry 3"),
        "{r9}"
    );
}

#[test]
fn unreplayable_rows_are_counted_and_never_flagged() {
    let ds = random_data(Task::Walker2d, 3, 2).with_state(None).unwrap();
    let before = EnvReplay.score(&ds).unwrap().details.unwrap();
    let clipped = before["unreplayable"]["velocity_at_clip"]
        .as_u64()
        .unwrap_or(0);
    // Three rows that replay as collected (no observed velocity at the clip).
    let Column::Box { width, values } = ds.observation() else {
        unreachable!()
    };
    let free: Vec<usize> = (0..ds.len())
        .filter(|&i| {
            values[i * width + 8..(i + 1) * width]
                .iter()
                .all(|v| v.abs() < 10.0)
        })
        .take(3)
        .collect();
    let (a, b, c) = (free[0], free[1], free[2]);
    let bad = edited(&ds, |cols| {
        // A velocity at the clip, an action outside the box, a NaN: each with a reward
        // that no replay could explain.
        set(&mut cols.observation, a, 12, 10.0);
        set(&mut cols.action, b, 0, 1.5);
        set(&mut cols.observation, c, 0, f32::NAN);
        for i in [a, b, c] {
            cols.reward[i] += 100.0;
        }
    });
    let s = EnvReplay.score(&bad).unwrap();
    for i in [a, b, c] {
        assert_eq!(s.p_value[i], 1.0, "row {i}");
        assert!(s.reason[i].is_none(), "row {i}");
    }
    assert!(benjamini_hochberg(&s.p_value, 0.01).is_empty());
    let d = s.details.unwrap();
    assert_eq!(d["unreplayable"]["velocity_at_clip"], clipped + 1, "{d}");
    assert_eq!(d["unreplayable"]["action_outside_box"], 1, "{d}");
    assert_eq!(d["unreplayable"]["non_finite"], 1, "{d}");
    assert_eq!(
        d["replayed"],
        before["replayed"].as_u64().unwrap() - 3,
        "{d}"
    );
    // With the state columns, a clipped observed velocity is no obstacle.
    let full = random_data(Task::Walker2d, 3, 2);
    let clipped = edited(&full, |c| set(&mut c.observation, 3, 12, 10.0));
    let d = EnvReplay.score(&clipped).unwrap().details.unwrap();
    assert!(d["unreplayable"].get("velocity_at_clip").is_none(), "{d}");
}

#[test]
fn a_d4rl_family_id_replays_with_the_v5_model_and_a_heavier_torso_widens_the_null() {
    // Data from a simulator whose torso is 2 % heavier, labelled as D4RL data would be.
    let mut hop = Locomotion::new(Task::Hopper).unwrap();
    hop.scale_body_mass("torso", 1.02).unwrap();
    let mut env = TimeLimit::new(hop, 1000);
    let mut ds = collect_with(&mut env, 20, 4).with_state(None).unwrap();
    ds.meta_mut().env = "hopper-random-v2".into();
    let s = EnvReplay.score(&ds).unwrap();
    let d = s.details.clone().unwrap();
    assert_eq!(d["model_matches_env_id"], false);
    assert!(d["model"].as_str().unwrap().starts_with("Hopper-v5"));
    // The fitted noise is far above float rounding, and no clean row is flagged: the
    // next observations are off the replay too, so this is no reward tampering.
    let scale = d["reward_residual"]["noise_scale_f32_units"]
        .as_f64()
        .unwrap();
    assert!(scale > 100.0, "{d}");
    assert!(benjamini_hochberg(&s.p_value, 0.01).is_empty(), "{d}");
    assert_eq!(s.finding, None, "{d}");
    assert_eq!(d["rewards_tampered_on_most_rows"], false, "{d}");
    assert!(
        d["next_observation_residual"]["fitted_f32_units"]
            .as_f64()
            .unwrap()
            > 100.0,
        "{d}"
    );
    assert!(
        d["healthy_bonus_convention"]
            .as_str()
            .unwrap()
            .starts_with("v5")
    );
    // A shift of 0.05 on 2 % of the rows still stands out.
    let rows: Vec<usize> = (0..ds.len()).step_by(50).collect();
    let bad = edited(&ds, |c| {
        for &i in &rows {
            c.reward[i] += 0.05;
        }
    });
    let s = EnvReplay.score(&bad).unwrap();
    assert_eq!(benjamini_hochberg(&s.p_value, 0.01), rows);
}

/// Data from a simulator whose friction is 2 % lower, under the v5 id: the contacts move
/// the reward and the next observation together, so there is no finding and no clean
/// row is flagged.
#[test]
fn a_lower_friction_scans_clean_without_a_finding() {
    let mut hop = Locomotion::new(Task::Hopper).unwrap();
    hop.scale_friction(0.98).unwrap();
    assert!(hop.scale_friction(-1.0).is_err());
    let mut env = TimeLimit::new(hop, 1000);
    for ds in [
        collect_with(&mut env, 30, 12),
        collect_with(&mut env, 30, 12).with_state(None).unwrap(),
    ] {
        let s = EnvReplay.score(&ds).unwrap();
        let d = s.details.clone().unwrap();
        assert!(benjamini_hochberg(&s.p_value, 0.01).is_empty(), "{d}");
        assert_eq!(s.finding, None, "{d}");
        // The replay does see another simulator.
        assert!(d["reward_residual"]["max"].as_f64().unwrap() > 1e-4, "{d}");
    }
}

/// Rewards moved on every row (or on most rows) move the median the replay's null is
/// fitted from, and a fitted null would then flag nothing; but the next observations
/// still replay to float noise, which no simulator mismatch does. The replay reports a
/// dataset-level finding and judges every row against the float-noise null: each moved
/// row is flagged, each untouched one is not.
#[test]
fn rewards_moved_on_most_rows_are_a_finding_and_every_moved_row_is_flagged() {
    let base = random_data(Task::Hopper, 20, 6);
    for (from, ds) in [
        ("state", base.clone()),
        ("observations", base.clone().with_state(None).unwrap()),
    ] {
        let clean = EnvReplay.score(&ds).unwrap();
        assert_eq!(clean.finding, None, "{from}");
        // Every row, then 70 % of them (every row but each third and tenth), by
        // |δ| from 1e-3 to 0.05, both signs.
        for every in [true, false] {
            let moved: Vec<usize> = (0..ds.len())
                .filter(|i| every || (i % 3 != 0 && i % 10 != 0))
                .collect();
            let bad = edited(&ds, |c| {
                for (k, &i) in moved.iter().enumerate() {
                    let d = [1e-3f32, 1e-2, 5e-2][k % 3];
                    c.reward[i] += if k % 2 == 0 { d } else { -d };
                }
            });
            let s = EnvReplay.score(&bad).unwrap();
            let f = s.finding.as_deref().unwrap_or_default();
            assert!(
                f.starts_with("rewards tampered on most rows")
                    && f.contains("next observations replay to float noise"),
                "{from} {every}: {f:?} {:?}",
                s.details
            );
            assert_eq!(s.details.unwrap()["rewards_tampered_on_most_rows"], true);
            assert_eq!(
                benjamini_hochberg(&s.p_value, 0.01),
                moved,
                "{from} {every}"
            );
            assert!(
                s.reason[moved[0]]
                    .as_deref()
                    .unwrap()
                    .contains("× the float32 noise")
            );
        }
    }
}

/// A row replayed from its own `qpos`/`qvel` whose next observation comes back to float
/// noise can differ from the replay only by the float32 rounding of its reward (half a
/// unit), so a few units more is evidence; replayed from the rounded observation, where
/// contacts amplify rounding, the same residual is not. Four float32 units on 2 % of
/// the rows (Hopper: |δ| ≈ 1e-6 to 2e-6): every one flagged from the state, none from
/// the observations, and no other row either way. A 2 % lower friction (another
/// simulator, replayed from its state) still flags no clean row.
#[test]
fn a_few_units_off_a_row_reproduced_from_its_state_are_flagged() {
    let base = random_data(Task::Hopper, 20, 8);
    let rows: Vec<usize> = (3..base.len()).step_by(50).collect();
    let nudge = |ds: &Dataset| {
        edited(ds, |c| {
            for (k, &i) in rows.iter().enumerate() {
                let d = 4.0 * f32::EPSILON * (1.0 + c.reward[i].abs());
                c.reward[i] += if k % 2 == 0 { d } else { -d };
            }
        })
    };
    let s = EnvReplay.score(&nudge(&base)).unwrap();
    assert_eq!(
        benjamini_hochberg(&s.p_value, 0.01),
        rows,
        "{:?}",
        s.details
    );
    assert!(
        s.reason[rows[0]]
            .as_deref()
            .unwrap()
            .contains("× the float32 noise"),
        "{:?}",
        s.reason[rows[0]]
    );
    let obs = nudge(&base.clone().with_state(None).unwrap());
    let s = EnvReplay.score(&obs).unwrap();
    assert!(
        benjamini_hochberg(&s.p_value, 0.01).is_empty(),
        "{:?}",
        s.details
    );
    let mut hop = Locomotion::new(Task::Hopper).unwrap();
    hop.scale_friction(0.98).unwrap();
    let other = collect_with(&mut TimeLimit::new(hop, 1000), 30, 13);
    let s = EnvReplay.score(&other).unwrap();
    assert!(
        benjamini_hochberg(&s.p_value, 0.01).is_empty(),
        "{:?}",
        s.details
    );
}

/// D4RL's `-v2` locomotion data came from Gym's v3 tasks, which pay the healthy bonus on
/// the step that ends an episode too (`hopper_v3.py`, `healthy_reward`); v5 does not.
/// Under a D4RL id the replay takes the convention most episode-ending rows agree with,
/// so such data, from another simulator too, stays clean; under the v5 id, where the
/// bonus is wrong, those rows are flagged.
#[test]
fn a_d4rl_id_accepts_the_v3_healthy_bonus_on_episode_ending_rows() {
    let mut hop = Locomotion::new(Task::Hopper).unwrap();
    hop.scale_body_mass("torso", 1.02).unwrap();
    let mut env = TimeLimit::new(hop, 1000);
    let v5 = collect_with(&mut env, 40, 8).with_state(None).unwrap();
    let ends: Vec<usize> = (0..v5.len()).filter(|&i| v5.terminal()[i]).collect();
    assert!(ends.len() >= 30, "{} terminal rows", ends.len());
    let mut v3 = edited(&v5, |c| {
        for &i in &ends {
            c.reward[i] += 1.0;
        }
    });
    v3.meta_mut().env = "hopper-random-v2".into();
    let s = EnvReplay.score(&v3).unwrap();
    let d = s.details.clone().unwrap();
    assert!(
        d["healthy_bonus_convention"]
            .as_str()
            .unwrap()
            .starts_with("v3"),
        "{d}"
    );
    assert!(benjamini_hochberg(&s.p_value, 0.01).is_empty(), "{d}");
    assert_eq!(s.finding, None);
    let rep = replayed_rewards(&v3).unwrap();
    for &i in &ends {
        assert!((rep[i].unwrap() - v3.reward()[i]).abs() < 0.05, "row {i}");
    }
    v3.meta_mut().env = "Hopper-v5".into();
    let s = EnvReplay.score(&v3).unwrap();
    let flagged = benjamini_hochberg(&s.p_value, 0.01);
    assert!(ends.iter().all(|i| flagged.contains(i)), "{flagged:?}");
    assert_eq!(flagged.len(), ends.len());
}

/// Speed of replay (not a timed test; run with `cargo test --release -p o2o-detectors
/// --test replay_mujoco -- --ignored --nocapture`): 1 M Hopper rows, from observations,
/// one simulator per thread. Prints rows per second.
#[test]
#[ignore]
fn replay_speed_on_a_million_hopper_rows() {
    let base = random_data(Task::Hopper, 500, 0).with_state(None).unwrap();
    let copies = 1_000_000usize.div_ceil(base.len());
    let big = edited(&base, |c| {
        let n = c.reward.len();
        let tile = |v: &Column| match v {
            Column::Box { width, values } => Column::Box {
                width: *width,
                values: values.repeat(copies),
            },
            Column::Discrete(v) => Column::Discrete(v.repeat(copies)),
        };
        c.episode = (0..copies as u32)
            .flat_map(|k| base.episode().iter().map(move |e| e + k * 1000))
            .collect();
        c.step = base.step().repeat(copies);
        c.observation = tile(&c.observation);
        c.action = tile(&c.action);
        c.next_observation = tile(&c.next_observation);
        c.reward = base.reward().repeat(copies);
        c.terminal = base.terminal().repeat(copies);
        c.timeout = base.timeout().repeat(copies);
        assert_eq!(c.reward.len(), n * copies);
    });
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get());
    // CPU seconds of this process (utime + stime of /proc/self/stat, in clock ticks of
    // 1/100 s): on a shared machine, CPU / threads is the wall time on idle cores.
    let cpu = || -> f64 {
        let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
        let after = stat.rsplit(')').next().unwrap_or("");
        let f: Vec<f64> = after
            .split_whitespace()
            .map(|x| x.parse().unwrap_or(0.0))
            .collect();
        // Fields 14 and 15 of stat(5), counted from after the command name.
        f.get(11).copied().unwrap_or(0.0) / 100.0 + f.get(12).copied().unwrap_or(0.0) / 100.0
    };
    let (t0, c0) = (std::time::Instant::now(), cpu());
    let s = EnvReplay.score(&big).unwrap();
    let (secs, cpu_secs) = (t0.elapsed().as_secs_f64(), cpu() - c0);
    println!(
        "replay CPU: {cpu_secs:.1} s ({:.1} s per thread)",
        cpu_secs / threads as f64
    );
    let flagged = benjamini_hochberg(&s.p_value, 0.01).len();
    println!(
        "replay: {} Hopper-v5 rows in {secs:.1} s on {threads} threads ({:.0} rows/s), {flagged} flagged; {}",
        big.len(),
        big.len() as f64 / secs,
        s.details.unwrap()
    );
}

/// The MuJoCo replay scores a plant with its row's replay and the nulls fitted on the
/// real rows; the trait's default rescores substituted copies of the dataset, which
/// replays every row again. Both must recover the same plants (the substituted copy's
/// refitted null moves by at most one median order statistic), and the real rows'
/// scores must be those of a plain scan.
#[test]
fn replay_scores_plants_as_rescoring_substituted_copies_does() {
    use o2o_detectors::limit::Plant;
    use o2o_detectors::score_with_substituted_plants;
    let ds = random_data(Task::Hopper, 3, 21);
    let n = ds.len();
    let r = ds.reward();
    let mut plants = Vec::new();
    for (k, d) in [1e-7f32, 1e-5, 1e-3, 1e-1].into_iter().enumerate() {
        for j in 0..6 {
            let row = (j * 37 + k * 11) % n;
            let sign = if j % 2 == 0 { 1.0 } else { -1.0 };
            plants.push(Plant {
                row,
                reward: r[row] + sign * d,
            });
        }
    }
    let (real, fast) = EnvReplay
        .score_with_plants(&ds, &plants, &|_, _| {})
        .unwrap();
    let (_, slow) = score_with_substituted_plants(&EnvReplay, &ds, &plants, &|_, _| {}).unwrap();
    let (fast, slow) = (fast.unwrap(), slow.unwrap());
    assert_eq!(real.p_value, EnvReplay.score(&ds).unwrap().p_value);
    let cut = 0.01 / (n as f64 + 1.0);
    for (k, pl) in plants.iter().enumerate() {
        assert_eq!(
            fast[k] <= cut,
            slow[k] <= cut,
            "plant {k} {pl:?}: {} vs {}",
            fast[k],
            slow[k]
        );
    }
    // The largest plants are caught, the float-noise ones are not.
    assert!(fast[18..].iter().all(|&p| p <= cut), "{fast:?}");
    assert!(fast[..6].iter().all(|&p| p > cut), "{fast:?}");
}
