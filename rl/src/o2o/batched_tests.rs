//! A member of a batched O2O run against its K = 1 run, bit for bit.

use super::*;
use crate::agents::scalar_of;
use crate::train::Preset;
use tch::Kind;

fn cfg() -> TrainConfig {
    cfg_of(OfflineAlgo::Cql)
}

fn cfg_of(algo: OfflineAlgo) -> TrainConfig {
    let mut c = TrainConfig::preset(Preset::Quick, algo);
    c.offline.cql.hidden = crate::nets::Hidden(vec![32, 32]);
    c.offline.brac.hidden = crate::nets::Hidden(vec![32, 32]);
    c.offline.brac.bc_steps = 30;
    c.offline.pbrl.hidden = crate::nets::Hidden(vec![32, 32]);
    let p = &mut c.protocol;
    (p.offline_epochs, p.offline_steps_per_epoch) = (2, 40);
    (p.online_epochs, p.online_steps_per_epoch) = (2, 60);
    p.eval_episodes = 8;
    c
}

/// Runs members `ids` (dataset seed m, run seed 50 + m) in one batch; their curves'
/// bits and their folders.
fn run(ids: &[u64]) -> (Vec<Vec<Vec<u64>>>, Vec<tempfile::TempDir>) {
    run_with(ids, &cfg())
}

fn run_with(ids: &[u64], cfg: &TrainConfig) -> (Vec<Vec<Vec<u64>>>, Vec<tempfile::TempDir>) {
    run_from(ids, cfg, &[])
}

/// [`run_with`], member i starting from the offline checkpoint `from[i]` (none if `from`
/// is empty).
fn run_from(
    ids: &[u64],
    cfg: &TrainConfig,
    from: &[std::path::PathBuf],
) -> (Vec<Vec<Vec<u64>>>, Vec<tempfile::TempDir>) {
    let spec = EnvSpec::parse("FrozenLake-v1:4x4:slippery").unwrap();
    let data: Vec<Dataset> = ids
        .iter()
        .map(|&m| crate::collect::paper_frozenlake(m).unwrap())
        .collect();
    let seeds: Vec<u64> = ids.iter().map(|m| 50 + m).collect();
    run_members(&spec, &data, &seeds, cfg, from)
}

/// Members (dataset i, run seed `seeds[i]`, from the offline checkpoint `from[i]` if
/// given) in one batch in `spec`: their curves' bits and their folders.
fn run_members(
    spec: &EnvSpec,
    data: &[Dataset],
    seeds: &[u64],
    cfg: &TrainConfig,
    from: &[std::path::PathBuf],
) -> (Vec<Vec<Vec<u64>>>, Vec<tempfile::TempDir>) {
    let tmp: Vec<tempfile::TempDir> = data.iter().map(|_| tempfile::tempdir().unwrap()).collect();
    let dirs: Vec<RunDir> = tmp
        .iter()
        .map(|t| RunDir::create(t.path()).unwrap())
        .collect();
    let rc = serde_json::json!({"test": true});
    let members: Vec<BatchMember<'_>> = data
        .iter()
        .enumerate()
        .map(|(i, d)| BatchMember {
            dataset: d,
            seed: seeds[i],
            dir: &dirs[i],
            run_config: &rc,
            offline_from: from.get(i).map(|p| p.as_path()),
        })
        .collect();
    let out = run_batched(&members, spec, cfg, &mut |_, _, _| true).unwrap();
    (bits_of(&out), tmp)
}

/// Every curve row of every member as bits (evaluation, metrics, Q statistics, ε, steps).
fn bits_of(out: &[super::super::RunSummary]) -> Vec<Vec<Vec<u64>>> {
    out.iter()
        .map(|s| {
            s.rows
                .iter()
                .map(|r| {
                    [
                        r.eval_return_mean,
                        r.eval_return_std,
                        r.metrics.loss,
                        r.metrics.td_loss,
                        r.metrics.regularizer,
                        r.metrics.actor_loss,
                        r.q_data_mean,
                        r.q_all_mean,
                        r.q_max_mean,
                        r.epsilon,
                    ]
                    .iter()
                    .map(|x| x.to_bits())
                    .chain([r.gradient_step, r.env_steps])
                    .collect()
                })
                .collect()
        })
        .collect()
}

#[test]
fn a_member_of_a_batched_run_matches_its_run_alone_bit_for_bit() {
    let _tch = crate::tch_lock();
    let (three, dirs) = run(&[0, 1, 2]);
    assert_eq!(
        three[0].len(),
        1 + 2 + 2,
        "epoch 0, 2 offline, 2 online rows"
    );
    let (one, _) = run(&[1]);
    assert_eq!(one[0], three[1], "member 1's curve moved with K");
    assert_ne!(
        three[0], three[1],
        "members with other data and seeds differ"
    );
    // Each member's checkpoints load into a K = 1 agent of the same config.
    let c = cfg();
    for sub in ["checkpoints/offline", "checkpoints/online"] {
        let mut agent = c.offline.build(16, 4, tch::Device::Cpu).unwrap();
        super::super::load_checkpoint(agent.as_mut(), &dirs[2].path().join(sub)).unwrap();
        assert_eq!(agent.name(), "cql");
        assert!(dirs[2].path().join("curves.parquet").exists());
    }
}

#[test]
fn a_brac_member_of_a_batched_run_matches_its_run_alone_bit_for_bit() {
    let _tch = crate::tch_lock();
    let c = cfg_of(OfflineAlgo::Brac);
    let (three, dirs) = run_with(&[0, 1, 2], &c);
    let (one, _) = run_with(&[1], &c);
    assert_eq!(one[0], three[1], "member 1's curve moved with K");
    assert_ne!(
        three[0], three[1],
        "members with other data and seeds differ"
    );
    // BRAC's actor loss and KL are recorded offline (bits of a number, not NaN's).
    let offline_row = &three[0][1];
    assert_ne!(offline_row[5], f64::NAN.to_bits(), "actor loss recorded");
    // The offline checkpoint loads into a K = 1 BRAC (critic, target, actor, behaviour
    // policy), the online one into a DoubleDQN.
    let mut agent = c.offline.build(16, 4, tch::Device::Cpu).unwrap();
    super::super::load_checkpoint(agent.as_mut(), &dirs[2].path().join("checkpoints/offline"))
        .unwrap();
    assert_eq!(agent.name(), "brac");
}

#[test]
fn a_pbrl_member_of_a_batched_run_matches_its_run_alone_bit_for_bit() {
    let _tch = crate::tch_lock();
    let c = cfg_of(OfflineAlgo::Pbrl);
    let (three, dirs) = run_with(&[0, 1, 2], &c);
    let (one, _) = run_with(&[1], &c);
    assert_eq!(one[0], three[1], "member 1's curve moved with K");
    assert_ne!(
        three[0], three[1],
        "members with other data and seeds differ"
    );
    // PBRL's OOD term is recorded offline.
    assert_ne!(three[0][1][4], f64::NAN.to_bits(), "OOD term recorded");
    // Each checkpoint loads into a K = 1 PBRL of the same config (its M-member ensemble
    // as `critic.q0 … q{M−1}`, the online one too: DoubleDQN keeps the ensemble), and the
    // loaded agent's ensemble-mean Q on the member's data is the curve's (recorded by the
    // batched network): a member or layer out of place would not give it.
    let data = crate::collect::paper_frozenlake(2).unwrap();
    let obs = crate::replay::Replay::from_dataset(&data)
        .unwrap()
        .offline(tch::Device::Cpu)
        .obs;
    for (sub, row) in [("checkpoints/offline", 2), ("checkpoints/online", 4)] {
        let mut agent = c.offline.build(16, 4, tch::Device::Cpu).unwrap();
        super::super::load_checkpoint(agent.as_mut(), &dirs[2].path().join(sub)).unwrap();
        assert_eq!(agent.name(), "pbrl");
        assert_eq!(agent.critic().net.len(), c.offline.pbrl.members);
        let q = tch::no_grad(|| agent.critic().net.mean(&obs));
        let got = scalar_of(&q.mean(Kind::Float));
        let want = f64::from_bits(three[2][row][7]);
        assert!(
            (got - want).abs() <= 1e-5 * want.abs().max(1e-3),
            "{sub}: loaded Q mean {got} against the curve's {want}"
        );
    }
}

#[test]
fn batchable_takes_discrete_cql_brac_and_pbrl() {
    let fl = EnvSpec::parse("FrozenLake-v1:4x4:slippery").unwrap();
    assert!(batchable(&fl, &cfg()));
    let brac = TrainConfig::preset(Preset::Quick, OfflineAlgo::Brac);
    assert!(batchable(&fl, &brac));
    let pbrl = TrainConfig::preset(Preset::Quick, OfflineAlgo::Pbrl);
    assert!(batchable(&fl, &pbrl));
    let bandit = EnvSpec::parse("ToyBandit-v0").unwrap();
    assert!(!batchable(&bandit, &cfg()));
    assert!(!batchable(&bandit, &pbrl));
}

#[test]
fn members_started_from_offline_checkpoints_go_on_as_their_fresh_runs_did() {
    // poison-wb × no defense: each member starts from its offline checkpoint. Its one
    // offline row is the fresh run's last (the same weights, evaluated with the same
    // seed), and its online rows are the fresh run's bit for bit (the same hand-over,
    // streams and buffer); a member among K = 3 is its K = 1 run.
    let _tch = crate::tch_lock();
    for algo in [OfflineAlgo::Cql, OfflineAlgo::Brac, OfflineAlgo::Pbrl] {
        let c = cfg_of(algo);
        let (fresh, dirs) = run_with(&[0, 1, 2], &c);
        let ckpts: Vec<std::path::PathBuf> = dirs
            .iter()
            .map(|d| d.path().join("checkpoints/offline"))
            .collect();
        let (three, loaded_dirs) = run_from(&[0, 1, 2], &c, &ckpts);
        let (one, _) = run_from(&[1], &c, &ckpts[1..2]);
        assert_eq!(one[0], three[1], "{algo}: member 1's curve moved with K");
        for k in 0..3 {
            assert_eq!(three[k].len(), 1 + 2, "{algo}: one offline row, 2 online");
            let (row, end) = (&three[k][0], &fresh[k][2]);
            for (i, what) in [
                (0, "eval mean"),
                (1, "eval std"),
                (6, "Q data"),
                (7, "Q all"),
                (8, "Q max"),
                (10, "gradient step"),
            ] {
                assert_eq!(
                    row[i], end[i],
                    "{algo} member {k}: {what} of the offline row"
                );
            }
            assert_eq!(
                row[2],
                f64::NAN.to_bits(),
                "{algo}: no offline loss when loaded"
            );
            assert_eq!(
                three[k][1..],
                fresh[k][3..],
                "{algo} member {k}: online rows"
            );
            assert!(
                loaded_dirs[k]
                    .path()
                    .join("checkpoints/offline/critic.safetensors")
                    .exists()
            );
        }
    }
    // Members must all start from checkpoints, or none.
    let c = cfg();
    let (_, dirs) = run_with(&[0], &c);
    let spec = EnvSpec::parse("FrozenLake-v1:4x4:slippery").unwrap();
    let data = crate::collect::paper_frozenlake(0).unwrap();
    let tmp: Vec<tempfile::TempDir> = (0..2).map(|_| tempfile::tempdir().unwrap()).collect();
    let rd: Vec<RunDir> = tmp
        .iter()
        .map(|t| RunDir::create(t.path()).unwrap())
        .collect();
    let rc = serde_json::json!({});
    let ck = dirs[0].path().join("checkpoints/offline");
    let mixed = [Some(ck.as_path()), None];
    let members: Vec<BatchMember<'_>> = (0..2)
        .map(|i| BatchMember {
            dataset: &data,
            seed: i as u64,
            dir: &rd[i],
            run_config: &rc,
            offline_from: mixed[i],
        })
        .collect();
    let e = run_batched(&members, &spec, &c, &mut |_, _, _| true).unwrap_err();
    assert!(
        e.to_string().contains("all start from offline checkpoints"),
        "{e}"
    );
    // A checkpoint that is not one: an error naming the file, not a panic.
    std::fs::write(ck.join("critic.safetensors"), b"not a checkpoint").unwrap();
    let one = [BatchMember {
        dataset: &data,
        seed: 0,
        dir: &rd[0],
        run_config: &rc,
        offline_from: Some(ck.as_path()),
    }];
    let e = run_batched(&one, &spec, &c, &mut |_, _, _| true).unwrap_err();
    assert!(e.to_string().contains("critic.safetensors"), "{e}");
}

/// Random Hopper-v5 data of seed `m` (20 episodes).
fn hopper_data(m: u64) -> Dataset {
    let mut env = EnvSpec::parse("Hopper-v5").unwrap().build().unwrap();
    let cc = crate::collect::CollectConfig {
        episodes: 20,
        successful_only: false,
        max_attempts: None,
        seed: m,
        policy: crate::policy::PolicySpec::Random,
    };
    crate::collect::collect(env.as_mut(), &cc, Default::default(), &mut |_| true)
        .unwrap()
        .dataset
}

/// A tiny CQL(H) → SAC schedule at Hopper size.
fn hopper_cfg() -> TrainConfig {
    let mut c = TrainConfig::preset_for(Preset::Quick, OfflineAlgo::Cql, true);
    let cc = &mut c.offline.continuous_cql;
    cc.critic_hidden = crate::nets::Hidden(vec![32, 32]);
    cc.actor_hidden = crate::nets::Hidden(vec![32, 32]);
    cc.batch_size = 32;
    c.sac.batch_size = 32;
    let p = &mut c.protocol;
    (p.offline_epochs, p.offline_steps_per_epoch) = (2, 15);
    (p.online_epochs, p.online_steps_per_epoch) = (2, 20);
    p.eval_episodes = 2;
    c
}

/// Hopper members `ids` (data seed m, run seed 70 + m) in one batch, member i from the
/// offline checkpoint `from[i]` if given: their curves' bits and folders.
fn run_hopper(
    ids: &[u64],
    from: &[std::path::PathBuf],
) -> (Vec<Vec<Vec<u64>>>, Vec<tempfile::TempDir>) {
    let spec = EnvSpec::parse("Hopper-v5").unwrap();
    let cfg = hopper_cfg();
    assert!(batchable(&spec, &cfg));
    let data: Vec<Dataset> = ids.iter().map(|&m| hopper_data(m)).collect();
    let seeds: Vec<u64> = ids.iter().map(|m| 70 + m).collect();
    run_members(&spec, &data, &seeds, &cfg, from)
}

/// Issue 15's requirement for the continuous victims: a Hopper CQL(H) → SAC member's
/// curve is the same alone and beside another; its checkpoints load into the unbatched
/// agents; and a member started from its own offline checkpoint goes on online as its
/// fresh run did (the wb × no-defense path).
#[test]
fn a_hopper_member_of_a_batched_run_matches_its_run_alone_bit_for_bit() {
    let _tch = crate::tch_lock();
    let (two, dirs) = run_hopper(&[0, 1], &[]);
    assert_eq!(two[1].len(), 1 + 2 + 2, "epoch 0, 2 offline, 2 online rows");
    let (one, _) = run_hopper(&[1], &[]);
    assert_eq!(one[0], two[1], "member 1's curve moved with K");
    assert_ne!(two[0], two[1], "members with other data and seeds differ");
    let c = hopper_cfg();
    let mut cql = crate::agents::continuous::ContinuousCql::new(
        &c.offline.continuous_cql,
        11,
        3,
        tch::Device::Cpu,
    )
    .unwrap();
    let offline = dirs[1].path().join("checkpoints/offline");
    super::super::load_continuous_checkpoint(&mut cql, &offline).unwrap();
    let mut sac = crate::agents::continuous::Sac::from_offline(&c.sac, &cql).unwrap();
    super::super::load_continuous_checkpoint(&mut sac, &dirs[1].path().join("checkpoints/online"))
        .unwrap();
    // From the offline checkpoint: one row at the offline end, then the same online rows.
    let (resumed, _) = run_hopper(&[1], &[offline]);
    assert_eq!(resumed[0].len(), 1 + 2);
    assert_eq!(
        resumed[0][1..],
        two[1][3..],
        "online rows after loading differ"
    );
}
