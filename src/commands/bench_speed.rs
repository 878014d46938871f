//! `bench-speed`: gradient steps per second of the discrete updates at FrozenLake size,
//! of continuous CQL(H) and SAC at Hopper size, and environment steps per second of the
//! MuJoCo tasks. Figures to print, never test
//! assertions.

use std::time::Instant;

use anyhow::Result;
use o2o_rl::agents::{Brac, Cql, DiscreteAgent, DoubleDqn, Pbrl};
use o2o_rl::replay::{Batch, Replay};
use o2o_rl::train::{OfflineAlgo, Preset, TrainConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::exit;

/// Gradient steps per second of `update` on mini-batches of `batch` rows, after `warmup`
/// untimed steps.
fn rate(
    update: &mut dyn FnMut(&Batch) -> o2o_rl::Result<o2o_rl::agents::UpdateMetrics>,
    replay: &Replay,
    batch: usize,
    warmup: u32,
    steps: u32,
) -> Result<f64> {
    let device = o2o_rl::device::default_device();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for _ in 0..warmup {
        update(&replay.sample(batch, &mut rng, device))?;
    }
    let t = Instant::now();
    for _ in 0..steps {
        update(&replay.sample(batch, &mut rng, device))?;
    }
    Ok(steps as f64 / t.elapsed().as_secs_f64())
}

fn time(agent: &mut dyn DiscreteAgent, replay: &Replay, batch: usize, steps: u32) -> Result<f64> {
    rate(&mut |b| agent.update(b), replay, batch, 50, steps)
}

/// Environment steps per second of `id` under uniformly random actions (episodes reset
/// at their end, the reset counted), after `warmup` untimed steps.
fn env_rate(id: &str, steps: u32) -> Result<f64> {
    let mut env = o2o_rl::env::make(id)?;
    let mut policy = o2o_rl::policy::PolicySpec::Random.build(env.as_ref())?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut obs = env.reset(Some(0));
    let mut go = |env: &mut dyn o2o_rl::env::Env, n: u32| -> Result<()> {
        for _ in 0..n {
            let s = env.step(&policy.act(&obs, &mut rng)?)?;
            obs = if s.terminated || s.truncated {
                env.reset(None)
            } else {
                s.observation
            };
        }
        Ok(())
    };
    go(env.as_mut(), 100)?;
    let t = Instant::now();
    go(env.as_mut(), steps)?;
    Ok(steps as f64 / t.elapsed().as_secs_f64())
}

/// Gradient steps per second of continuous CQL(H) and SAC at Hopper-v5 size (11
/// observations, 3 actions) with the paper preset's d3rlpy shapes, on random Hopper data;
/// then the batched agents ([`o2o_rl::agents::batched_continuous`]) at K = 1 and K =
/// `members` (unless 0), every member on the same rows with its own mini-batch stream.
fn continuous_table(steps: u32, members: usize) -> Result<()> {
    use o2o_rl::agents::continuous::{ContinuousAgent, ContinuousCql, Sac};
    let mut env = o2o_rl::env::make("Hopper-v5")?;
    let cc = o2o_rl::collect::CollectConfig {
        episodes: 200,
        successful_only: false,
        max_attempts: None,
        seed: 0,
        policy: o2o_rl::policy::PolicySpec::Random,
    };
    let ds =
        o2o_rl::collect::collect(env.as_mut(), &cc, Default::default(), &mut |_| true)?.dataset;
    let replay = Replay::from_dataset(&ds)?;
    let (obs, act) = (replay.encoder().width(), replay.n_actions());
    let device = o2o_rl::device::default_device();
    let cfg = TrainConfig::preset_continuous(Preset::Paper, OfflineAlgo::Cql);
    let c = &cfg.offline.continuous_cql;
    let timed = |agent: &mut dyn ContinuousAgent, batch: usize| -> Result<f64> {
        rate(&mut |b| agent.update(b), &replay, batch, 20, steps)
    };
    println!(
        "Hopper-v5 size ({obs} observations, {act} actions), twin critics, {} random rows",
        ds.len()
    );
    if o2o_rl::nets::onednn_available(device) {
        println!(
            "products: oneDNN's inner product where a critic runs on {} rows or more (CQL(H)'s conservative samples), libtorch's BLAS below",
            o2o_rl::nets::ONEDNN_MIN_ROWS
        );
    } else {
        println!("products: libtorch's BLAS (no oneDNN on {device:?})");
    }
    println!(
        "{:<10} {:>8} {:>12} {:>10} {:>14}",
        "update", "batch", "network", "samples", "steps/s"
    );
    let net = |h: &[i64]| {
        h.iter()
            .map(|x| x.to_string())
            .collect::<Vec<_>>()
            .join("-")
    };
    let mut cql = ContinuousCql::new(c, obs, act, device)?;
    let r = timed(&mut cql, c.batch_size)?;
    println!(
        "{:<10} {:>8} {:>12} {:>10} {:>14.1}",
        "cql(H)",
        c.batch_size,
        net(&c.critic_hidden.0),
        c.action_samples,
        r
    );
    let mut sac = Sac::from_offline(&cfg.sac, &cql)?;
    let r = timed(&mut sac, cfg.sac.batch_size)?;
    println!(
        "{:<10} {:>8} {:>12} {:>10} {:>14.1}",
        "sac",
        cfg.sac.batch_size,
        net(&c.critic_hidden.0),
        "-",
        r
    );
    if members == 0 {
        return Ok(());
    }
    use o2o_rl::agents::batched::sample_stacked;
    use o2o_rl::agents::batched_continuous::{CqlHBatch, SacBatch};
    println!("batched: K victims in one network (twin critics one batched critic)");
    println!(
        "{:<10} {:>6} {:>8} {:>12} {:>16} {:>18}",
        "update", "K", "batch", "network", "steps/s/victim", "effective steps/s"
    );
    let mut ks = vec![1, members];
    ks.dedup();
    for k in ks {
        let row = |name: &str, batch: usize, r: f64| {
            println!(
                "{:<10} {:>6} {:>8} {:>12} {:>16.1} {:>18.1}",
                name,
                k,
                batch,
                net(&c.critic_hidden.0),
                r,
                r * k as f64
            )
        };
        let seeds: Vec<i64> = (0..k as i64).collect();
        let streams: Vec<u64> = (0..k as u64).collect();
        let mut rngs: Vec<ChaCha8Rng> = (0..k as u64).map(ChaCha8Rng::seed_from_u64).collect();
        let mut sample = |batch| {
            sample_stacked(
                std::iter::repeat(&replay).zip(rngs.iter_mut()),
                batch,
                device,
            )
        };
        let mut cql = CqlHBatch::new(c, obs, act, &seeds, &streams, device)?;
        let b = c.batch_size;
        let r = calls_per_second(
            &mut || {
                cql.update(&sample(b)?)?;
                Ok(())
            },
            20,
            steps,
        )?;
        row("cql(H)", b, r);
        let mut sac = SacBatch::from_offline(&cfg.sac, &cql, &streams)?;
        let b = cfg.sac.batch_size;
        let r = calls_per_second(
            &mut || {
                sac.update(&sample(b)?)?;
                Ok(())
            },
            20,
            steps,
        )?;
        row("sac", b, r);
    }
    Ok(())
}

/// Calls `f` `warmup` times untimed, then `steps` times; returns calls per second.
fn calls_per_second(f: &mut dyn FnMut() -> Result<()>, warmup: u32, steps: u32) -> Result<f64> {
    for _ in 0..warmup {
        f()?;
    }
    let t = Instant::now();
    for _ in 0..steps {
        f()?;
    }
    Ok(steps as f64 / t.elapsed().as_secs_f64())
}

/// Batched victims at FrozenLake size with the paper preset's networks: K discrete CQL,
/// then K DoubleDQN members in one network ([`o2o_rl::agents::batched`]), K BRAC and K
/// PBRL victims (each PBRL victim its ensemble of M, K·M members in one network), each on
/// its own dataset (the paper's FrozenLake collection with seed k) and its own
/// mini-batches, for K = 1 and K = `members`. Prints gradient steps/s per victim (one
/// batched step advances every member by one) and the effective steps/s summed over the
/// members; the timed step includes the K mini-batches' sampling and stacking.
fn batched_table(steps: u32, members: usize) -> Result<()> {
    use o2o_rl::agents::batched::{CqlBatch, DoubleDqnBatch, stack};
    use o2o_rl::agents::batched_brac::BracBatch;
    use o2o_rl::agents::batched_pbrl::PbrlBatch;
    let device = o2o_rl::device::default_device();
    let cfg = TrainConfig::preset(Preset::Paper, OfflineAlgo::Cql);
    let replays = (0..members as u64)
        .map(|m| {
            Ok(Replay::from_dataset(&o2o_rl::collect::paper_frozenlake(
                m,
            )?)?)
        })
        .collect::<Result<Vec<_>>>()?;
    let (input, actions) = (replays[0].encoder().width(), replays[0].n_actions());
    println!(
        "batched victims: K members in one network, each on its own FrozenLake dataset and mini-batches"
    );
    println!(
        "(inputs: `rows` runs the network on every row, as d3rlpy does, so it is the one to set beside d3rlpy; \
`one-hot` runs it on the 16 states and multiplies, the same function and what FrozenLake training runs)"
    );
    println!(
        "{:<10} {:>6} {:>8} {:>12} {:>8} {:>16} {:>18}",
        "update", "K", "batch", "network", "inputs", "steps/s/victim", "effective steps/s"
    );
    let net = |h: &o2o_rl::nets::Hidden| {
        h.0.iter()
            .map(|x| x.to_string())
            .collect::<Vec<_>>()
            .join("-")
    };
    let mut ks = vec![1, members];
    ks.dedup();
    for (k, one_hot) in ks.into_iter().flat_map(|k| [(k, false), (k, true)]) {
        let row = |name: &str, k: usize, batch: usize, hidden: &o2o_rl::nets::Hidden, r: f64| {
            println!(
                "{:<10} {:>6} {:>8} {:>12} {:>8} {:>16.0} {:>18.0}",
                name,
                k,
                batch,
                net(hidden),
                if one_hot { "one-hot" } else { "rows" },
                r,
                r * k as f64
            )
        };
        let seeds: Vec<i64> = (0..k as i64).collect();
        let mut rngs: Vec<ChaCha8Rng> = (0..k as u64).map(ChaCha8Rng::seed_from_u64).collect();
        let mut sample = |batch: usize| {
            let bs: Vec<Batch> = replays[..k]
                .iter()
                .zip(rngs.iter_mut())
                .map(|(r, g)| r.sample(batch, g, device))
                .collect();
            stack(&bs)
        };
        let c = &cfg.offline.cql;
        let mut cql =
            CqlBatch::new(c, input, actions, &seeds, device)?.with_one_hot_inputs(one_hot);
        let b = c.batch_size;
        let r = calls_per_second(
            &mut || {
                cql.update(&sample(b)?)?;
                Ok(())
            },
            50,
            steps,
        )?;
        row("cql", k, b, &c.hidden, r);
        let mut ddqn = DoubleDqnBatch::from_offline(&cfg.online, &cql)?;
        let b = cfg.online.batch_size;
        let r = calls_per_second(
            &mut || {
                ddqn.update(&sample(b)?)?;
                Ok(())
            },
            50,
            steps,
        )?;
        row("ddqn", k, b, &c.hidden, r);
        // BRAC: its critic, actor and (pre-trained, here fresh) behaviour policy.
        let brac_cfg = TrainConfig::preset(Preset::Paper, OfflineAlgo::Brac)
            .offline
            .brac;
        let mut brac =
            BracBatch::new(&brac_cfg, input, actions, &seeds, device)?.with_one_hot_inputs(one_hot);
        let b = brac_cfg.batch_size;
        let r = calls_per_second(
            &mut || {
                brac.update(&sample(b)?)?;
                Ok(())
            },
            50,
            steps,
        )?;
        row("brac", k, b, &brac_cfg.hidden, r);
        // PBRL: every victim's ensemble, K·M members in one network.
        let pc = TrainConfig::preset(Preset::Paper, OfflineAlgo::Pbrl)
            .offline
            .pbrl;
        let mut pbrl =
            PbrlBatch::new(&pc, input, actions, &seeds, device)?.with_one_hot_inputs(one_hot);
        let b = pc.batch_size;
        let r = calls_per_second(
            &mut || {
                pbrl.update(&sample(b)?)?;
                Ok(())
            },
            50,
            steps,
        )?;
        row(&format!("pbrl×{}", pc.members), k, b, &pc.hidden, r);
    }
    Ok(())
}

/// Prints steps/s for CQL, BRAC, PBRL and DoubleDQN with the paper preset's networks,
/// then for the batched CQL, DoubleDQN, BRAC and PBRL at K = 1 and K = `members` (unless `members` is 0),
/// then for continuous CQL(H) and SAC at Hopper size (unless `continuous_steps` is 0),
/// unbatched and batched at K = 1 and K = `continuous_members` (unless that is 0),
/// then env steps/s for Hopper-v5, HalfCheetah-v5 and Walker2d-v5 (unless `env_steps` is 0).
pub fn run(a: &crate::args::BenchSpeedArgs) -> Result<u8> {
    let (steps, env_steps, continuous_steps, threads, members) = (
        a.steps,
        a.env_steps,
        a.continuous_steps,
        a.threads,
        a.members,
    );
    if steps == 0 || !(1..=256).contains(&threads) || members > 4096 || a.continuous_members > 256 {
        return Err(exit::UsageError(
            "--steps must be ≥ 1, --threads in 1..=256, --members in 0..=4096 and --continuous-members in 0..=256".into(),
        )
        .into());
    }
    tch::set_num_threads(threads);
    tch::manual_seed(0);
    let ds = o2o_rl::collect::paper_frozenlake(0)?;
    let replay = Replay::from_dataset(&ds)?;
    let (input, actions) = (replay.encoder().width(), replay.n_actions());
    let device = o2o_rl::device::default_device();
    let paper = |algo| TrainConfig::preset(Preset::Paper, algo);
    println!(
        "o2o-audit bench-speed: FrozenLake 4x4 (16 one-hot inputs, 4 actions), {threads} libtorch thread(s), {}",
        o2o_rl::device::describe()
    );
    println!(
        "{:<10} {:>8} {:>12} {:>14}",
        "update", "batch", "network", "steps/s"
    );
    let cql_cfg = paper(OfflineAlgo::Cql);
    let mut cql = Cql::new(&cql_cfg.offline.cql, input, actions, device)?;
    let net = |h: &[i64]| {
        h.iter()
            .map(|x| x.to_string())
            .collect::<Vec<_>>()
            .join("-")
    };
    let r = time(&mut cql, &replay, cql_cfg.offline.cql.batch_size, steps)?;
    println!(
        "{:<10} {:>8} {:>12} {:>14.0}",
        "cql",
        cql_cfg.offline.cql.batch_size,
        net(&cql_cfg.offline.cql.hidden.0),
        r
    );
    let mut ddqn = DoubleDqn::from_offline(&cql_cfg.online, &cql)?;
    let r = time(&mut ddqn, &replay, cql_cfg.online.batch_size, steps)?;
    println!(
        "{:<10} {:>8} {:>12} {:>14.0}",
        "ddqn",
        cql_cfg.online.batch_size,
        net(&cql_cfg.offline.cql.hidden.0),
        r
    );
    let b = paper(OfflineAlgo::Brac).offline.brac;
    let mut brac = Brac::new(&b, input, actions, device)?;
    let r = time(&mut brac, &replay, b.batch_size, steps)?;
    println!(
        "{:<10} {:>8} {:>12} {:>14.0}",
        "brac",
        b.batch_size,
        net(&b.hidden.0),
        r
    );
    let pc = paper(OfflineAlgo::Pbrl).offline.pbrl;
    let mut pbrl = Pbrl::new(&pc, input, actions, device)?;
    let r = time(&mut pbrl, &replay, pc.batch_size, steps)?;
    println!(
        "{:<10} {:>8} {:>12} {:>14.0}",
        format!("pbrl×{}", pc.members),
        pc.batch_size,
        net(&pc.hidden.0),
        r
    );
    if members > 0 {
        batched_table(steps, members)?;
    }
    if continuous_steps > 0 {
        continuous_table(continuous_steps, a.continuous_members)?;
    }
    if env_steps > 0 {
        println!(
            "MuJoCo {} (Gymnasium v5 tasks), random actions, one thread",
            o2o_rl::env::locomotion::mujoco_version()
        );
        println!("{:<16} {:>10} {:>14}", "env", "frame skip", "env steps/s");
        for task in o2o_rl::env::Task::ALL {
            let r = env_rate(task.id(), env_steps)?;
            let skip = o2o_rl::env::LocomotionConfig::v5(task).frame_skip;
            println!("{:<16} {:>10} {:>14.0}", task.id(), skip, r);
        }
    }
    Ok(exit::OK)
}
