//! K-batched members against K = 1 runs, and against the unbatched agents.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Tensor};

use super::*;
use crate::agents::{Cql, DiscreteAgent, DoubleDqn};
use crate::replay::Replay;
use crate::train::{OfflineAlgo, Preset, TrainConfig};

/// Member `m`'s own dataset (FrozenLake paper data collected with seed `m`), torch seed and
/// mini-batch stream.
struct Member {
    replay: Replay,
    seed: i64,
    rng: ChaCha8Rng,
}

fn member(m: u64) -> Member {
    Member {
        replay: Replay::from_dataset(&crate::collect::paper_frozenlake(m).unwrap()).unwrap(),
        seed: 100 + m as i64,
        rng: ChaCha8Rng::seed_from_u64(1000 + m),
    }
}

fn cfg() -> TrainConfig {
    let mut c = TrainConfig::preset(Preset::Quick, OfflineAlgo::Cql);
    c.offline.cql.hidden = crate::nets::Hidden(vec![64, 64]);
    c
}

/// Curves: `[member][step]` (total, td, regulariser) bits over `offline` CQL steps then
/// `online` DoubleDQN steps, and each member's final online weights.
type Curves = Vec<Vec<[u64; 3]>>;

fn run_batched(ids: &[u64], offline: usize, online: usize) -> (Curves, Vec<Vec<Tensor>>) {
    run_batched_with(ids, offline, online, false)
}

/// [`run_batched`] with the inputs declared one-hot or not.
fn run_batched_with(
    ids: &[u64],
    offline: usize,
    online: usize,
    one_hot: bool,
) -> (Curves, Vec<Vec<Tensor>>) {
    let cfg = cfg();
    let mut members: Vec<Member> = ids.iter().map(|&m| member(m)).collect();
    let (input, na) = (
        members[0].replay.encoder().width(),
        members[0].replay.n_actions(),
    );
    let seeds: Vec<i64> = members.iter().map(|m| m.seed).collect();
    let mut cql = CqlBatch::new(&cfg.offline.cql, input, na, &seeds, Device::Cpu)
        .unwrap()
        .with_one_hot_inputs(one_hot);
    let mut curves: Curves = vec![Vec::new(); ids.len()];
    let mut record = |ms: Vec<crate::agents::UpdateMetrics>| {
        for (c, m) in curves.iter_mut().zip(ms) {
            c.push([
                m.loss.to_bits(),
                m.td_loss.to_bits(),
                m.regularizer.to_bits(),
            ]);
        }
    };
    let batch = |members: &mut [Member], size: usize| {
        let bs: Vec<_> = members
            .iter_mut()
            .map(|m| m.replay.sample(size, &mut m.rng, Device::Cpu))
            .collect();
        stack(&bs).unwrap()
    };
    for _ in 0..offline {
        let b = batch(&mut members, cfg.offline.cql.batch_size);
        record(cql.update(&b).unwrap());
    }
    let mut ddqn = DoubleDqnBatch::from_offline(&cfg.online, &cql).unwrap();
    for _ in 0..online {
        let b = batch(&mut members, cfg.online.batch_size);
        record(ddqn.update(&b).unwrap());
    }
    let mut vars: Vec<(String, Tensor)> = ddqn.critic().vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let weights = (0..ids.len() as i64)
        .map(|k| vars.iter().map(|(_, t)| t.get(k).copy()).collect())
        .collect();
    (curves, weights)
}

#[test]
fn a_member_among_three_matches_its_run_alone_bit_for_bit() {
    // With the row-wise forward and with the one-hot basis tables.
    let _tch = crate::tch_lock();
    tch::set_num_threads(1);
    for one_hot in [false, true] {
        let (curves3, weights3) = run_batched_with(&[0, 1, 2], 60, 40, one_hot);
        for (i, m) in [0u64, 1, 2].into_iter().enumerate() {
            let (curves1, weights1) = run_batched_with(&[m], 60, 40, one_hot);
            assert_eq!(curves1[0], curves3[i], "member {m}'s curve moved with K");
            assert!(
                weights1[0]
                    .iter()
                    .zip(&weights3[i])
                    .all(|(a, b)| a.equal(b)),
                "member {m}'s weights moved with K"
            );
        }
        // The members differ from one another (their seeds and data do).
        assert_ne!(curves3[0], curves3[1]);
    }
}

#[test]
fn one_hot_inputs_train_as_the_row_forward_to_rounding() {
    // The basis table (`BatchedCritic::with_one_hot_inputs`) computes the same function
    // on 16 rows instead of 32: the first step's loss agrees to float rounding, and over
    // 100 CQL then DoubleDQN steps the curves part by rounding only (the backward sums a
    // state's rows before its product).
    let _tch = crate::tch_lock();
    tch::set_num_threads(1);
    let (rows, _) = run_batched_with(&[1, 2], 60, 40, false);
    let (table, _) = run_batched_with(&[1, 2], 60, 40, true);
    let rel = |a: u64, b: u64| {
        let (x, y) = (f64::from_bits(a), f64::from_bits(b));
        (x - y).abs() / x.abs().max(1e-12)
    };
    for k in 0..2 {
        let first = rel(rows[k][0][0], table[k][0][0]);
        assert!(first < 1e-6, "member {k}: first loss {first:.3e} apart");
        let drift = rows[k]
            .iter()
            .zip(&table[k])
            .map(|(a, b)| rel(a[0], b[0]))
            .fold(0.0f64, f64::max);
        eprintln!(
            "member {k}: one-hot table vs row forward, max relative loss drift {drift:.3e} over 100 steps"
        );
        assert!(drift < 1e-3, "member {k}: drift {drift}");
    }
}

#[test]
fn a_batched_member_stays_within_rounding_of_the_unbatched_agents() {
    // The batched K = 1 run against Cql then DoubleDqn (nn::Linear layers) with the same
    // torch seed, data and mini-batches: not bit-identical (measured: they part after a
    // dozen steps), so this measures the drift.
    let _tch = crate::tch_lock();
    tch::set_num_threads(1);
    let (curves, _) = run_batched(&[1], 60, 40);
    let cfg = cfg();
    let mut m = member(1);
    let (input, na) = (m.replay.encoder().width(), m.replay.n_actions());
    tch::manual_seed(m.seed);
    let mut cql = Cql::new(&cfg.offline.cql, input, na, Device::Cpu).unwrap();
    let mut got = Vec::new();
    for _ in 0..60 {
        let r = cql.update(
            &m.replay
                .sample(cfg.offline.cql.batch_size, &mut m.rng, Device::Cpu),
        );
        let r = r.unwrap();
        got.push([
            r.loss.to_bits(),
            r.td_loss.to_bits(),
            r.regularizer.to_bits(),
        ]);
    }
    let mut ddqn = DoubleDqn::from_offline(&cfg.online, &cql).unwrap();
    for _ in 0..40 {
        let b = m
            .replay
            .sample(cfg.online.batch_size, &mut m.rng, Device::Cpu);
        let r = ddqn.update(&b).unwrap();
        got.push([
            r.loss.to_bits(),
            r.td_loss.to_bits(),
            r.regularizer.to_bits(),
        ]);
    }
    // The same start and forward; then float rounding: baddbmm's backward computes the
    // weight gradient as xᵀ·g ([in, out]) where nn::Linear computes gᵀ·x ([out, in]), and
    // for the 4-wide output layer the two gemm shapes round differently (checked with
    // PyTorch: forward and hidden-layer gradients agree bit for bit, that one does not).
    assert_eq!(
        got[0], curves[0][0],
        "the first step (same init, same forward) differs"
    );
    let drift = got
        .iter()
        .zip(&curves[0])
        .map(|(a, b)| {
            let (x, y) = (f64::from_bits(a[0]), f64::from_bits(b[0]));
            (x - y).abs() / x.abs().max(1e-12)
        })
        .fold(0.0f64, f64::max);
    eprintln!("batched vs unbatched K = 1: max relative loss drift {drift:.3e} over 100 steps");
    assert!(drift < 1e-3, "drift {drift}");
}

#[test]
fn stacking_refuses_uneven_batches() {
    let _tch = crate::tch_lock();
    let mut m = member(0);
    let a = m.replay.sample(4, &mut m.rng, Device::Cpu);
    let b = m.replay.sample(5, &mut m.rng, Device::Cpu);
    assert!(stack(&[a, b]).is_err());
    assert!(stack(&[]).is_err());
}

#[test]
fn fused_adam_follows_libtorchs_adam_and_polyak_to_rounding() {
    // An independent reference: libtorch's C++ Adam (tch's nn::Adam, defaults) and the
    // Polyak formula ψ̄·(1 − τ) + τ·ψ as tensor ops, on the same quadratic loss.
    use super::super::batched_adam::{Follow, FusedAdam};
    use tch::nn::OptimizerConfig;
    let _tch = crate::tch_lock();
    tch::manual_seed(7);
    let centre = Tensor::randn([3, 17], (tch::Kind::Float, Device::Cpu));
    let scale = Tensor::rand([3, 17], (tch::Kind::Float, Device::Cpu)) * 4.0;
    let loss = |p: &Tensor| ((p - &centre).square() * &scale).sum(tch::Kind::Float);
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let p_ref = vs.root().zeros("p", &[3, 17]);
    let mut opt = tch::nn::Adam::default().build(&vs, 1e-2).unwrap();
    let vs2 = tch::nn::VarStore::new(Device::Cpu);
    let p = vs2.root().zeros("p", &[3, 17]);
    let (t_ref, t) = (
        Tensor::zeros([3, 17], (tch::Kind::Float, Device::Cpu)),
        p_ref.zeros_like(),
    );
    let mut fused = FusedAdam::new(&[&p], 1e-2);
    let tau = 0.05;
    let mut worst = 0.0f64;
    for _ in 0..200 {
        opt.backward_step(&loss(&p_ref));
        tch::no_grad(|| {
            t_ref
                .shallow_clone()
                .copy_(&(&t_ref * (1.0 - tau) + &p_ref * tau))
        });
        let g = Tensor::run_backward(&[loss(&p)], &[&p], false, false);
        fused
            .step(&[&p], &g, &[&t], Follow::Polyak(tau as f32))
            .unwrap();
        let rel = |a: &Tensor, b: &Tensor| {
            ((a - b).abs().max().double_value(&[])) / b.abs().max().double_value(&[]).max(1e-12)
        };
        worst = worst.max(rel(&p, &p_ref)).max(rel(&t, &t_ref));
    }
    eprintln!("fused Adam vs libtorch Adam: max relative difference {worst:.3e} over 200 steps");
    assert!(worst < 1e-5, "fused Adam drifted {worst:e} from libtorch's");
    // It moved towards the centre (the update has the right sign and size).
    assert!(loss(&p).double_value(&[]) < 0.5 * loss(&Tensor::zeros_like(&p)).double_value(&[]));
}

#[cfg(target_arch = "x86_64")]
#[test]
fn fused_adam_flushes_subnormal_moments_without_moving_the_weights() {
    // Two optimisers on the same weights: one whose moments were driven into f32's
    // subnormal range (a gradient of 1e-36 once, then zeros: 0.1·g = 1e-37, and m ← 0.9·m
    // passes below 2^-126 ≈ 1.18e-38 after ~22 steps), one that never saw a gradient.
    use super::super::batched_adam::{Follow, FusedAdam};
    let _tch = crate::tch_lock();
    let opts = (tch::Kind::Float, Device::Cpu);
    let (p, q) = (
        Tensor::full([64], 0.25, opts),
        Tensor::full([64], 0.25, opts),
    );
    let (tp, tq) = (p.copy(), q.copy());
    let mut a = FusedAdam::new(&[&p], 1e-3);
    let mut b = FusedAdam::new(&[&q], 1e-3);
    let zero = vec![Tensor::zeros([64], opts)];
    a.step(
        &[&p],
        &[Tensor::full([64], 1e-36, opts)],
        &[&tp],
        Follow::Polyak(0.005),
    )
    .unwrap();
    b.step(&[&q], &zero, &[&tq], Follow::Polyak(0.005)).unwrap();
    for _ in 0..60 {
        a.step(&[&p], &zero, &[&tp], Follow::Polyak(0.005)).unwrap();
        b.step(&[&q], &zero, &[&tq], Follow::Polyak(0.005)).unwrap();
    }
    // The first moment reached exactly zero instead of lingering as a subnormal (0.9^60
    // times 1e-37 is ~1.8e-40 unflushed) ...
    let m = a.moments().0[0].abs().max().double_value(&[]);
    assert_eq!(m, 0.0, "first moment {m:e} was not flushed");
    // ... and the weights and targets are bit for bit those of the optimiser that never
    // saw the tiny gradient (its effect on ψ is far below ψ's rounding).
    assert!(p.equal(&q) && tp.equal(&tq));
    // The caller's floating-point mode is restored: subnormals exist again here.
    let tiny = std::hint::black_box(1e-38f32) * 0.5;
    assert!(tiny > 0.0, "FTZ leaked out of the fused pass");
}

#[test]
fn batched_weight_gradients_come_back_contiguous() {
    // BatchedMlp stores each weight as `[K, in, out]` and feeds it to `baddbmm` untransposed,
    // so autograd's gradients are contiguous and the fused Adam reads them in place. (With
    // `[K, out, in]` weights used as `w.transpose(1, 2)` they came back as transposed views,
    // and libtorch's `contiguous()` copied them element by element: ≈ 12 % of a demo.)
    use crate::nets::BatchedMlp;
    let _tch = crate::tch_lock();
    let opts = (tch::Kind::Float, Device::Cpu);
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let net = BatchedMlp::new(
        &(vs.root() / "n"),
        3,
        16,
        &crate::nets::Hidden(vec![70, 33]),
        4,
    );
    for k in 0..3 {
        net.init_members(k, 1, 20 + k);
    }
    let params = net.params();
    let loss = net
        .forward(&Tensor::randn([3, 9, 16], opts))
        .square()
        .sum(tch::Kind::Float);
    let grads = Tensor::run_backward(&[loss], &params, false, false);
    for (p, g) in params.iter().zip(&grads) {
        assert_eq!(p.size(), g.size());
        assert!(
            g.is_contiguous(),
            "a gradient of shape {:?} is a strided view",
            g.size()
        );
        assert!(
            g.abs().max().double_value(&[]) > 0.0,
            "a zero gradient of {:?}",
            g.size()
        );
    }
    // Member 1's weights are the K = 1 network's, transposed: [in, out] per member.
    let w0 = params[0].get(1);
    assert_eq!(w0.size(), vec![16, 70]);
}

#[test]
fn the_basis_table_is_the_forward_at_one_hot_rows() {
    // Row s of the table is the network at e_s; rows times the table is the forward of
    // one-hot rows, values and gradients, to float rounding. Layer 0 runs no product, so a
    // network without hidden layers gives the same bits.
    let _tch = crate::tch_lock();
    let vs = nn::VarStore::new(Device::Cpu);
    let net = BatchedMlp::new(&vs.root(), 3, 16, &Hidden(vec![32, 32]), 4);
    for k in 0..3 {
        net.init_member(k, 40 + k);
    }
    let states = Tensor::from_slice(
        &(0..3 * 40)
            .map(|i| (i * 7 + i / 5) % 16)
            .collect::<Vec<i64>>(),
    )
    .view([3, 40]);
    let x = states.one_hot(16).to_kind(Kind::Float);
    let rows = net.forward(&x);
    let table = net.forward_inputs(&x, true);
    assert_eq!(net.basis_table().size(), [3, 16, 4]);
    let scale = rows.abs().max().double_value(&[]);
    let d = (&rows - &table).abs().max().double_value(&[]);
    assert!(d <= 1e-6 * scale, "values {d} apart (scale {scale})");
    // Not one-hot, or no more rows than states: the row forward itself.
    assert!(net.forward_inputs(&x, false).equal(&rows));
    let few = x.narrow(1, 0, 16);
    assert!(net.forward_inputs(&few, true).equal(&net.forward(&few)));
    let params = net.params();
    let g_rows = Tensor::run_backward(&[rows.square().sum(Kind::Float)], &params, false, false);
    let g_table = Tensor::run_backward(&[table.square().sum(Kind::Float)], &params, false, false);
    for (a, b) in g_rows.iter().zip(&g_table) {
        let scale = a.abs().max().double_value(&[]).max(1e-12);
        let d = (a - b).abs().max().double_value(&[]);
        assert!(d <= 1e-5 * scale, "gradients {d} apart (scale {scale})");
    }
    let lin = BatchedMlp::new(&(vs.root() / "lin"), 2, 16, &Hidden(vec![]), 4);
    lin.init_member(0, 1);
    lin.init_member(1, 2);
    let x2 = x.narrow(0, 0, 2);
    assert!(
        lin.forward_inputs(&x2, true).equal(&lin.forward(&x2)),
        "layer 0 alone must be exact"
    );
}
