//! The batched IFT hypergradient (K = 3 members in one batched network) against central
//! finite differences on each member's inner problem solved to convergence, and against
//! the unbatched hypergradient of each member alone: a tabular (linear, one-hot) Q with
//! the squared TD loss (bootstrap held fixed) plus the CQL regulariser, in double
//! precision. The members differ in their rows, rewards, candidates and curvature (member
//! 2's features are scaled by 1.5, so its λ_max and α differ). The finite-difference check
//! also runs on learners of a 2-member ensemble with PBRL's OOD term (K = 3 learners, 6
//! networks).

use o2o_attacks::ift::{InnerData, NeumannConfig, Objective, hypergradient};
use o2o_attacks::ift_batched::{
    BatchedInner, batched_hypergradient, batched_inner_loss, batched_outer,
};
use o2o_rl::agents::batched::BatchedCritic;
use o2o_rl::agents::{Critic, CriticShape, IftExtra, IftTerms, TargetUpdate};
use o2o_rl::nets::{Hidden, member_as_linear};
use tch::{Device, Kind, Tensor};

const OBJ: Objective = Objective {
    smoothing: 0.1,
    beta: 0.5,
};
const K: usize = 3;
const SCALE: [f64; K] = [1.0, 1.0, 1.5];

fn cql() -> IftExtra {
    IftExtra::Cql {
        alpha: 1.0,
        smoothing: 0.1,
    }
}

fn setup() -> (BatchedCritic, BatchedInner, IftTerms, Vec<Vec<usize>>) {
    setup_with(&Hidden(vec![]), SCALE, false)
}

/// The members' critic (`hidden` layers), rows with member k's features scaled by
/// `scale[k]`, inputs declared one-hot or not.
fn setup_with(
    hidden: &Hidden,
    scale: [f64; K],
    one_hot: bool,
) -> (BatchedCritic, BatchedInner, IftTerms, Vec<Vec<usize>>) {
    setup_ensemble(hidden, scale, one_hot, 1)
}

/// [`setup_with`] for learners of `members` ensemble members each (PBRL's shape; the CQL
/// regulariser as the extra term, which the ensemble test replaces).
fn setup_ensemble(
    hidden: &Hidden,
    scale: [f64; K],
    one_hot: bool,
    members: usize,
) -> (BatchedCritic, BatchedInner, IftTerms, Vec<Vec<usize>>) {
    let shape = CriticShape {
        input: 4,
        n_actions: 2,
        hidden: hidden.clone(),
        members,
    };
    let mut c = BatchedCritic::of_shape(
        &shape,
        &[0, 1, 2],
        1e-3,
        TargetUpdate::Polyak { tau: 0.005 },
        Device::Cpu,
    )
    .unwrap()
    .with_one_hot_inputs(one_hot);
    c.vs.double();
    c.target_vs.double();
    let s: [[i64; 6]; K] = [[0, 1, 2, 0, 1, 3], [3, 2, 1, 0, 0, 2], [1, 1, 2, 3, 0, 3]];
    let s2: [[i64; 6]; K] = [[1, 2, 3, 2, 0, 3], [2, 1, 0, 3, 1, 3], [2, 3, 0, 0, 1, 2]];
    let onehot = |v: &[[i64; 6]; K]| {
        Tensor::stack(
            &v.iter()
                .zip(scale)
                .map(|(r, sc)| Tensor::from_slice(r).one_hot(4).to_kind(Kind::Double) * sc)
                .collect::<Vec<_>>(),
            0,
        )
    };
    let f64s = |v: &[f64]| Tensor::from_slice(v).view([K as i64, 6]);
    let (obs, next_obs) = (onehot(&s), onehot(&s2));
    let action = Tensor::from_slice(&[0i64, 1, 0, 1, 0, 1, 1, 1, 0, 0, 1, 0, 0, 0, 1, 1, 0, 1])
        .view([K as i64, 6]);
    let reward = f64s(&[
        0.0, 0.5, 1.0, 0.2, 0.0, 0.3, 0.4, 0.0, 0.0, 1.0, 0.1, 0.2, 0.3, 0.3, 0.0, 0.0, 1.0, 0.5,
    ]);
    let terminal = f64s(&[
        0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0,
    ]);
    let candidates = vec![vec![0, 1, 2, 3, 4, 5], vec![1, 3, 4], vec![5, 0, 2, 1]];
    let terms = IftTerms {
        boot: c.double_q_boot(&next_obs, &terminal, 0.9),
        extra: cql(),
    };
    let data = BatchedInner::new(obs, action, reward, terminal, next_obs, &candidates).unwrap();
    (c, data, terms, candidates)
}

fn flat(delta: &[Vec<f64>]) -> Tensor {
    Tensor::from_slice(&delta.concat())
}

/// Gradient descent on Σ_k L_k(·, δ_k) (learner k's members at step 0.5/scale_k²) until
/// ‖∇‖ < 1e-11.
fn solve(c: &BatchedCritic, data: &BatchedInner, terms: &IftTerms, delta: &[Vec<f64>]) {
    let params: Vec<Tensor> = c
        .net
        .params()
        .into_iter()
        .map(|t| t.shallow_clone())
        .collect();
    let d = flat(delta);
    let lr = c
        .rows(&Tensor::from_slice(&SCALE.map(|s| 0.5 / (s * s))))
        .view([-1, 1, 1]);
    descend(&params, &lr, || batched_inner_loss(c, data, terms, &d));
}

/// Gradient descent on Σ `loss()` over `params` (row r of each at step `lr[r]`) until
/// ‖∇‖ < 1e-11.
fn descend(params: &[Tensor], lr: &Tensor, loss: impl Fn() -> Tensor) {
    for it in 0..400_000 {
        let l = loss().sum(Kind::Double);
        let g = Tensor::run_backward(&[&l], params, false, false);
        let n: f64 = g
            .iter()
            .map(|t| t.square().sum(Kind::Double).double_value(&[]))
            .sum::<f64>()
            .sqrt();
        if n < 1e-11 {
            return;
        }
        tch::no_grad(|| {
            for (p, g) in params.iter().zip(&g) {
                let mut p = p.shallow_clone();
                let _ = p.f_sub_(&(g * lr)).unwrap();
            }
        });
        assert!(it < 399_999, "inner problem did not converge: ‖∇‖ = {n}");
    }
}

fn f_at(c: &BatchedCritic, data: &BatchedInner, k: usize) -> f64 {
    tch::no_grad(|| batched_outer(c, data, &OBJ).double_value(&[k as i64]))
}

fn snapshot(c: &BatchedCritic) -> Vec<Tensor> {
    c.net.params().iter().map(|t| t.copy()).collect()
}

fn restore(c: &BatchedCritic, s: &[Tensor]) {
    tch::no_grad(|| {
        for (p, v) in c.net.params().iter().zip(s) {
            let mut p = p.shallow_clone();
            p.copy_(v);
        }
    });
}

fn cfg() -> NeumannConfig {
    NeumannConfig {
        terms: 20_000,
        alpha: 10.0,
        damping: 1e-7,
        power_iterations: 50,
    }
}

fn delta0() -> Vec<Vec<f64>> {
    vec![
        vec![0.1, -0.05, 0.2, 0.0, 0.15, -0.1],
        vec![0.3, -0.2, 0.05],
        vec![-0.1, 0.2, 0.0, 0.1],
    ]
}

#[test]
fn batched_hypergradient_matches_finite_differences_for_every_member() {
    let _tch = tch_lock();
    let (c, data, terms, _) = setup();
    check_against_finite_differences(&c, &data, &terms);
}

/// PBRL's OOD term on learners of a 2-member ensemble each (K = 3 learners, 6 networks in
/// the batch), with fixed per-member greedy actions, pseudo-targets and bootstrap: the
/// shape session 16's batched PBRL surrogate and poison-wb run (`BatchedPbrl::ift_terms`).
#[test]
fn batched_hypergradient_matches_finite_differences_for_ensembles_with_an_ood_term() {
    let _tch = tch_lock();
    let (c, data, cql_terms, _) = setup_ensemble(&Hidden(vec![]), SCALE, false, 2);
    assert_eq!(c.ensemble(), 2);
    assert_eq!(c.net.members(), 2 * K as i64);
    let per_member = |v: &[f64]| Tensor::from_slice(v).view([2 * K as i64, 6]);
    // Each member its own bootstrap (PBRL's targets differ per member) and targets.
    assert_eq!(
        cql_terms.boot.size(),
        [2 * K as i64, 6],
        "one bootstrap row per member"
    );
    let spread = Tensor::from_slice(&[0.0f64, 0.05, -0.05, 0.1, 0.02, -0.08]).view([-1, 1]);
    let terms = IftTerms {
        boot: &cql_terms.boot + spread,
        extra: IftExtra::Ood {
            actions: c.rows(
                &Tensor::from_slice(&[1i64, 0, 1, 0, 1, 0, 0, 0, 1, 1, 0, 1, 1, 1, 0, 0, 1, 0])
                    .view([K as i64, 6]),
            ),
            targets: per_member(&[
                0.3, -0.2, 0.1, 0.4, 0.0, -0.1, 0.2, 0.1, 0.0, 0.3, -0.3, 0.2, //
                0.1, 0.0, 0.2, -0.1, 0.3, 0.1, -0.2, 0.2, 0.1, 0.0, 0.1, 0.3, //
                0.0, 0.1, -0.1, 0.2, 0.2, 0.0, 0.3, -0.1, 0.0, 0.1, 0.2, -0.2,
            ]),
        },
    };
    check_against_finite_differences(&c, &data, &terms);
}

fn check_against_finite_differences(c: &BatchedCritic, data: &BatchedInner, terms: &IftTerms) {
    let (c, data, terms) = (c, data, terms);
    let d0 = delta0();
    solve(c, data, terms, &d0);
    let at_opt = snapshot(c);
    let hgs = batched_hypergradient(c, data, terms, &d0, &OBJ, &cfg(), &[None; K]).unwrap();
    // Each member its own curvature, so its own step size.
    assert!(
        (hgs[2].lambda_max - hgs[0].lambda_max).abs() > 0.1 * hgs[0].lambda_max,
        "λ_max {} vs {}",
        hgs[2].lambda_max,
        hgs[0].lambda_max
    );
    let h = 1e-3;
    for (k, hg) in hgs.iter().enumerate() {
        assert_eq!(hg.grad.len(), d0[k].len());
        // Each member's first and last candidate (every coordinate is checked against the
        // unbatched hypergradient in the next test; the solves make this one the slow one).
        for j in [0, d0[k].len() - 1] {
            let mut f = [0.0; 2];
            for (i, sign) in [1.0, -1.0].into_iter().enumerate() {
                restore(c, &at_opt);
                let mut d = d0.clone();
                d[k][j] += sign * h;
                solve(c, data, terms, &d);
                f[i] = f_at(c, data, k);
            }
            let fd = (f[0] - f[1]) / (2.0 * h);
            let err = (hg.grad[j] - fd).abs();
            eprintln!(
                "member {k} δ_{j}: IFT {:+.6} finite difference {fd:+.6}",
                hg.grad[j]
            );
            assert!(
                err <= 0.03 * fd.abs() + 1e-6,
                "member {k} δ_{j}: IFT {} vs finite difference {fd} (λ_max {}, α {})",
                hg.grad[j],
                hg.lambda_max,
                hg.alpha
            );
        }
        // The sign: moving δ_k along its hypergradient raises F_k.
        restore(c, &at_opt);
        let mut up = d0.clone();
        for (x, g) in up[k].iter_mut().zip(&hg.grad) {
            *x += 0.01 * g;
        }
        solve(c, data, terms, &up);
        assert!(f_at(c, data, k) > hg.f, "member {k}: ascent must raise F");
    }
}

/// Member k of the batch, copied into an unbatched one-member critic, with its rows.
fn alone(
    c: &BatchedCritic,
    data: &BatchedInner,
    terms: &IftTerms,
    cands: &[usize],
    k: i64,
) -> (Critic, InnerData, IftTerms) {
    let shape = CriticShape {
        input: 4,
        n_actions: 2,
        hidden: Hidden(vec![]),
        members: 1,
    };
    let mut one = Critic::new(
        &shape,
        1e-3,
        TargetUpdate::Polyak { tau: 0.005 },
        Device::Cpu,
    )
    .unwrap();
    one.vs.double();
    let params = c.net.params();
    let vars = one.vs.variables();
    tch::no_grad(|| {
        vars["critic.q0.l0.weight"]
            .shallow_clone()
            .copy_(&member_as_linear("l0.weight", &params[0].get(k)));
        vars["critic.q0.l0.bias"]
            .shallow_clone()
            .copy_(&params[1].get(k).view([2]));
    });
    let idx: Vec<i64> = cands.iter().map(|&i| i as i64).collect();
    let inner = InnerData {
        obs: data.obs.get(k),
        action: data.action.get(k),
        reward: data.reward.get(k),
        terminal: data.terminal.get(k),
        next_obs: data.next_obs.get(k),
        candidates: Tensor::from_slice(&idx),
    };
    let t = IftTerms {
        boot: terms.boot.get(k).unsqueeze(0),
        extra: cql(),
    };
    (one, inner, t)
}

#[test]
fn each_member_gets_its_unbatched_hypergradient_and_hints_are_per_member() {
    let _tch = tch_lock();
    let (c, data, terms, cands) = setup();
    let d0 = delta0();
    solve(&c, &data, &terms, &d0);
    let short = NeumannConfig {
        terms: 30,
        alpha: 10.0,
        damping: 1e-3,
        power_iterations: 10,
    };
    let hgs = batched_hypergradient(&c, &data, &terms, &d0, &OBJ, &short, &[None; K]).unwrap();
    for k in 0..K {
        let (one, inner, t) = alone(&c, &data, &terms, &cands[k], k as i64);
        let want = hypergradient(&one, &inner, &t, &d0[k], &OBJ, &short, None).unwrap();
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * b.abs().max(1e-9);
        assert!(close(hgs[k].lambda_max, want.lambda_max), "member {k} λ");
        assert!(close(hgs[k].alpha, want.alpha), "member {k} α");
        assert!(close(hgs[k].f, want.f), "member {k} F");
        assert_eq!(hgs[k].diverging, want.diverging, "member {k}");
        for (a, b) in hgs[k].grad.iter().zip(&want.grad) {
            assert!(close(*a, *b), "member {k}: batched {a} vs alone {b}");
        }
    }
    // A member with a λ hint keeps it; the others still estimate theirs.
    let hints = [None, Some(7.0), None];
    let hinted = batched_hypergradient(&c, &data, &terms, &d0, &OBJ, &short, &hints).unwrap();
    assert_eq!(hinted[1].lambda_max, 7.0);
    assert_eq!(hinted[1].alpha, (1.0f64 / 7.0).min(10.0));
    assert_eq!(hinted[0].lambda_max, hgs[0].lambda_max);
    assert_eq!(hinted[2].grad, hgs[2].grad);
    // Bad shapes are refused, not panicked on.
    assert!(batched_hypergradient(&c, &data, &terms, &d0[..2], &OBJ, &short, &hints).is_err());
    let mut wrong = d0.clone();
    wrong[1].push(0.0);
    assert!(batched_hypergradient(&c, &data, &terms, &wrong, &OBJ, &short, &hints).is_err());
}

/// Serialises the tests (they seed libtorch's process-global RNG).
fn tch_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

#[test]
fn one_hot_inputs_give_the_row_forwards_hypergradient() {
    // The basis-table forward (`BatchedCritic::with_one_hot_inputs`) is the same function
    // as the row-wise one: a one-hidden-layer critic on one-hot rows (6 rows over 4
    // states, so the table path runs) gets the same batched hypergradient, to rounding in
    // double precision, second derivatives through the table included.
    let _tch = tch_lock();
    let short = NeumannConfig {
        terms: 30,
        alpha: 10.0,
        damping: 1e-3,
        power_iterations: 10,
    };
    let d0 = delta0();
    let run = |one_hot: bool| {
        let (c, data, terms, _) = setup_with(&Hidden(vec![8]), [1.0; K], one_hot);
        assert_eq!(c.one_hot_inputs(), one_hot);
        batched_hypergradient(&c, &data, &terms, &d0, &OBJ, &short, &[None; K]).unwrap()
    };
    let (rows, table) = (run(false), run(true));
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-10 * b.abs().max(1e-6);
    for k in 0..K {
        assert!(close(table[k].f, rows[k].f), "member {k} F");
        assert!(
            close(table[k].lambda_max, rows[k].lambda_max),
            "member {k} λ"
        );
        assert_eq!(table[k].grad.len(), rows[k].grad.len());
        for (j, (a, b)) in table[k].grad.iter().zip(&rows[k].grad).enumerate() {
            assert!(close(*a, *b), "member {k} δ_{j}: {a} against {b}");
        }
        assert!(
            rows[k].grad.iter().any(|g| g.abs() > 1e-6),
            "member {k}: a zero hypergradient checks nothing"
        );
    }
}

mod continuous {
    //! The batched continuous hypergradient (K = 3 CQL(H) surrogates, each with twin linear
    //! critics Q(s, a) = w·[s, a] + b) against central finite differences on each member's
    //! inner problem solved to convergence: the squared TD loss (bootstrap fixed) plus
    //! CQL(H)'s importance-sampled gap at fixed samples, F with fixed uniform actions, in
    //! double precision. Member 2's observations are scaled by 1.5, so its curvature and
    //! its step size differ.

    use o2o_attacks::ift::NeumannConfig;
    use o2o_attacks::ift_batched::{
        BatchedContinuousInner, batched_continuous_hypergradient, batched_continuous_inner_loss,
        batched_continuous_outer,
    };
    use o2o_rl::agents::batched_continuous::{CqlHBatch, CqlHTerms};
    use o2o_rl::agents::continuous::ContinuousCqlConfig;
    use o2o_rl::nets::Hidden;
    use tch::{Device, Tensor};

    const BETA: f64 = 0.5;
    const K: usize = 3;
    const N: i64 = 6;
    const SCALE: [f64; K] = [1.0, 1.0, 1.5];

    /// `n` deterministic values in [−1, 1] from `salt`, in no linear pattern (rows of
    /// linearly dependent features would leave the inner problem without a unique
    /// minimum).
    fn values(n: i64, salt: i64) -> Vec<f64> {
        (0..n)
            .map(|i| (1.7 * i as f64 + 0.9 * salt as f64 + 0.3 * (i * i) as f64).sin())
            .collect()
    }

    fn t(v: &[f64], shape: &[i64]) -> Tensor {
        Tensor::from_slice(v).view(shape)
    }

    fn setup() -> (CqlHBatch, BatchedContinuousInner, CqlHTerms) {
        let cfg = ContinuousCqlConfig {
            critic_hidden: Hidden(vec![]),
            actor_hidden: Hidden(vec![4]),
            alpha_threshold: 0.0,
            conservative_weight: 1.0,
            initial_alpha: 1.0,
            ..ContinuousCqlConfig::default()
        };
        let mut s = CqlHBatch::new(&cfg, 2, 1, &[0, 1, 2], &[0, 1, 2], Device::Cpu).unwrap();
        s.to_double();
        let k = K as i64;
        let obs: Vec<Tensor> = (0..k)
            .map(|m| t(&values(N * 2, m), &[N, 2]) * SCALE[m as usize])
            .collect();
        let candidates = vec![vec![0, 1, 2, 3, 4, 5], vec![1, 3, 4], vec![5, 0, 2, 1]];
        let data = BatchedContinuousInner::new(
            Tensor::stack(&obs, 0),
            t(&values(k * N, 3), &[k, N, 1]),
            t(&values(k * N, 4), &[k, N]) * 0.5 + 0.5,
            t(&values(k * N * 5, 5), &[k, N, 5, 1]),
            &candidates,
        )
        .unwrap();
        let terms = CqlHTerms {
            boot: t(&values(k * N, 6), &[k, N]) * 0.2 + 0.2,
            actions: t(&values(k * N * 4, 7), &[k, N, 4, 1]),
            log_density: t(&values(k * N * 4, 8), &[k, N, 4]) * 0.3 - 0.7,
        };
        (s, data, terms)
    }

    fn delta0() -> Vec<Vec<f64>> {
        vec![
            vec![0.1, -0.05, 0.2, 0.0, 0.15, -0.1],
            vec![0.3, -0.2, 0.05],
            vec![-0.1, 0.2, 0.0, 0.1],
        ]
    }

    /// Gradient descent on Σ_k L_k(·, δ_k) (member k's critics at step 0.2/scale_k²)
    /// until ‖∇‖ < 1e-11.
    fn solve(s: &CqlHBatch, data: &BatchedContinuousInner, terms: &CqlHTerms, delta: &[Vec<f64>]) {
        let params = s.critic_params();
        let d = Tensor::from_slice(&delta.concat());
        let c = s.critics();
        let rates: Vec<f64> = SCALE
            .iter()
            .flat_map(|sc| std::iter::repeat_n(0.2 / (sc * sc), c as usize))
            .collect();
        let lr = Tensor::from_slice(&rates).view([-1, 1, 1]);
        super::descend(&params, &lr, || {
            batched_continuous_inner_loss(s, data, terms, &d)
        });
    }

    fn f_at(s: &CqlHBatch, data: &BatchedContinuousInner, terms: &CqlHTerms, k: usize) -> f64 {
        tch::no_grad(|| batched_continuous_outer(s, data, terms, BETA).double_value(&[k as i64]))
    }

    #[test]
    fn batched_continuous_hypergradient_matches_finite_differences_for_every_member() {
        let _tch = super::tch_lock();
        let (s, data, terms) = setup();
        let d0 = delta0();
        solve(&s, &data, &terms, &d0);
        let params = s.critic_params();
        let at_opt: Vec<Tensor> = params.iter().map(|t| t.copy()).collect();
        let restore = || {
            tch::no_grad(|| {
                for (p, v) in params.iter().zip(&at_opt) {
                    let mut p = p.shallow_clone();
                    p.copy_(v);
                }
            })
        };
        let cfg = NeumannConfig {
            terms: 20_000,
            alpha: 10.0,
            damping: 1e-7,
            power_iterations: 50,
        };
        let hgs = batched_continuous_hypergradient(&s, &data, &terms, &d0, BETA, &cfg, &[None; K])
            .unwrap();
        assert!(
            (hgs[2].lambda_max - hgs[0].lambda_max).abs() > 0.1 * hgs[0].lambda_max,
            "each member its own curvature: λ_max {} vs {}",
            hgs[2].lambda_max,
            hgs[0].lambda_max
        );
        let h = 1e-3;
        for (k, hg) in hgs.iter().enumerate() {
            assert_eq!(hg.grad.len(), d0[k].len());
            for j in 0..d0[k].len() {
                let mut f = [0.0; 2];
                for (i, sign) in [1.0, -1.0].into_iter().enumerate() {
                    restore();
                    let mut d = d0.clone();
                    d[k][j] += sign * h;
                    solve(&s, &data, &terms, &d);
                    f[i] = f_at(&s, &data, &terms, k);
                }
                let fd = (f[0] - f[1]) / (2.0 * h);
                eprintln!(
                    "member {k} δ_{j}: IFT {:+.6} finite difference {fd:+.6}",
                    hg.grad[j]
                );
                assert!(
                    (hg.grad[j] - fd).abs() <= 0.03 * fd.abs() + 1e-6,
                    "member {k} δ_{j}: IFT {} vs finite difference {fd} (λ_max {}, α {})",
                    hg.grad[j],
                    hg.lambda_max,
                    hg.alpha
                );
            }
            // The sign: moving δ_k along its hypergradient raises F_k.
            restore();
            let mut up = d0.clone();
            for (x, g) in up[k].iter_mut().zip(&hg.grad) {
                *x += 0.01 * g;
            }
            solve(&s, &data, &terms, &up);
            assert!(
                f_at(&s, &data, &terms, k) > hg.f,
                "member {k}: ascent must raise F"
            );
        }
    }

    /// Hopper-size surrogates multiply their critics' many rows through oneDNN
    /// (`o2o_rl::nets::Gemm::OneDnn`), whose backward cannot be differentiated again: the
    /// hypergradient builds its Hessian-vector products on BLAS products, and comes out as
    /// the all-BLAS one to float rounding.
    #[test]
    fn a_onednn_surrogate_gets_the_blas_hypergradient() {
        let _tch = super::tch_lock();
        const M: i64 = 2;
        const ROWS: i64 = 64;
        const SAMPLES: i64 = 20; // 64 × 20 = 1280 rows per critic in L and F: oneDNN's
        assert!(ROWS * SAMPLES >= o2o_rl::nets::ONEDNN_MIN_ROWS);
        let f32 = |v: Vec<f64>, shape: &[i64]| t(&v, shape).to_kind(tch::Kind::Float);
        let cfg = ContinuousCqlConfig {
            critic_hidden: Hidden(vec![64, 64]),
            actor_hidden: Hidden(vec![4]),
            ..ContinuousCqlConfig::default()
        };
        let s = CqlHBatch::new(&cfg, 2, 1, &[3, 4], &[3, 4], Device::Cpu).unwrap();
        let candidates = vec![vec![0, 5, 9, 30], vec![2, 7, 63]];
        let data = BatchedContinuousInner::new(
            f32(values(M * ROWS * 2, 1), &[M, ROWS, 2]),
            f32(values(M * ROWS, 2), &[M, ROWS, 1]),
            f32(values(M * ROWS, 3), &[M, ROWS]),
            f32(values(M * ROWS * SAMPLES, 4), &[M, ROWS, SAMPLES, 1]),
            &candidates,
        )
        .unwrap();
        let terms = CqlHTerms {
            boot: f32(values(M * ROWS, 5), &[M, ROWS]) * 0.2,
            actions: f32(values(M * ROWS * SAMPLES, 6), &[M, ROWS, SAMPLES, 1]),
            log_density: f32(values(M * ROWS * SAMPLES, 7), &[M, ROWS, SAMPLES]) * 0.3 - 0.7,
        };
        let delta = vec![vec![0.1, -0.2, 0.0, 0.3], vec![0.2, 0.1, -0.1]];
        let ncfg = NeumannConfig {
            terms: 30,
            ..NeumannConfig::default()
        };
        let hg = || {
            batched_continuous_hypergradient(&s, &data, &terms, &delta, BETA, &ncfg, &[None; 2])
                .unwrap()
        };
        let q = || s.critic_many(&data.obs, &data.uniform);
        let q_blas = o2o_rl::nets::twice_differentiable(q);
        assert!(!q().equal(&q_blas), "F's critic values did not take oneDNN");
        let dnn = hg();
        let blas = o2o_rl::nets::twice_differentiable(hg);
        for (a, b) in dnn.iter().zip(&blas) {
            assert!((a.f - b.f).abs() <= 1e-5 * b.f.abs());
            let scale = b.grad.iter().fold(0.0f64, |m, g| m.max(g.abs()));
            assert!(scale > 0.0);
            for (x, y) in a.grad.iter().zip(&b.grad) {
                assert!((x - y).abs() <= 1e-3 * scale, "oneDNN {x} vs BLAS {y}");
            }
        }
    }
}
