//! The IFT hypergradient against finite differences on an inner problem solved to
//! convergence: a tabular (linear, one-hot) Q with the squared TD loss (bootstrap held
//! fixed) plus the CQL regulariser, in double precision.

use o2o_attacks::ift::{InnerData, NeumannConfig, Objective, hypergradient, inner_loss, outer};
use o2o_rl::agents::{Critic, CriticShape, IftExtra, IftTerms, TargetUpdate, double_q_boot};
use o2o_rl::nets::Hidden;
use tch::{Device, Kind, Tensor};

const OBJ: Objective = Objective {
    smoothing: 0.1,
    beta: 0.5,
};

fn setup() -> (Critic, InnerData, IftTerms) {
    setup_with(1)
}

fn setup_with(members: usize) -> (Critic, InnerData, IftTerms) {
    tch::manual_seed(0);
    let shape = CriticShape {
        input: 4,
        n_actions: 2,
        hidden: Hidden(vec![]),
        members,
    };
    let mut c = Critic::new(
        &shape,
        1e-3,
        TargetUpdate::Polyak { tau: 0.005 },
        Device::Cpu,
    )
    .unwrap();
    c.vs.double();
    c.target_vs.double();
    let s = [0i64, 1, 2, 0, 1, 3];
    let s2 = [1i64, 2, 3, 2, 0, 3];
    let onehot = |v: &[i64]| Tensor::from_slice(v).one_hot(4).to_kind(Kind::Double);
    let data = InnerData {
        obs: onehot(&s),
        action: Tensor::from_slice(&[0i64, 1, 0, 1, 0, 1]),
        reward: Tensor::from_slice(&[0.0f64, 0.5, 1.0, 0.2, 0.0, 0.3]),
        terminal: Tensor::from_slice(&[0.0f64, 0.0, 1.0, 0.0, 0.0, 1.0]),
        next_obs: onehot(&s2),
        candidates: Tensor::from_slice(&[0i64, 1, 2, 3, 4, 5]),
    };
    let terms = IftTerms {
        boot: double_q_boot(&c, &data.next_obs, &data.terminal, 0.9),
        extra: IftExtra::Cql {
            alpha: 1.0,
            smoothing: 0.1,
        },
    };
    (c, data, terms)
}

/// Gradient descent on L_Q(·, δ) until ‖∇‖ < 1e-11.
fn solve(c: &Critic, data: &InnerData, boot: &IftTerms, delta: &[f64]) {
    let params = c.vs.trainable_variables();
    let d = Tensor::from_slice(delta);
    for it in 0..400_000 {
        let loss = inner_loss(c, data, boot, &d);
        let g = Tensor::run_backward(&[&loss], &params, false, false);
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
                let _ = p.f_sub_(&(g * 0.5)).unwrap();
            }
        });
        assert!(it < 399_999, "inner problem did not converge: ‖∇‖ = {n}");
    }
}

fn f_at(c: &Critic, data: &InnerData) -> f64 {
    tch::no_grad(|| outer(c, data, &OBJ).double_value(&[]))
}

fn snapshot(c: &Critic) -> Vec<Tensor> {
    c.vs.trainable_variables()
        .iter()
        .map(|t| t.copy())
        .collect()
}

fn restore(c: &Critic, s: &[Tensor]) {
    tch::no_grad(|| {
        for (p, v) in c.vs.trainable_variables().iter().zip(s) {
            let mut p = p.shallow_clone();
            p.copy_(v);
        }
    });
}

#[test]
fn hypergradient_matches_central_finite_differences() {
    let (c, data, boot) = setup();
    check_against_finite_differences(&c, &data, &boot);
}

/// PBRL's shape: a 2-member ensemble with the OOD term at fixed actions and pseudo-targets.
#[test]
fn hypergradient_matches_finite_differences_for_an_ensemble_with_an_ood_term() {
    let (c, data, cql) = setup_with(2);
    let terms = IftTerms {
        boot: cql.boot,
        extra: IftExtra::Ood {
            actions: Tensor::from_slice(&[1i64, 0, 1, 0, 1, 0]),
            targets: Tensor::from_slice(&[
                0.3f64, -0.2, 0.1, 0.4, 0.0, -0.1, 0.2, 0.1, 0.0, 0.3, -0.3, 0.2,
            ])
            .view([2, 6]),
        },
    };
    check_against_finite_differences(&c, &data, &terms);
}

fn check_against_finite_differences(c: &Critic, data: &InnerData, boot: &IftTerms) {
    let (c, data) = (c, data);
    let delta0 = vec![0.1, -0.05, 0.2, 0.0, 0.15, -0.1];
    solve(c, data, boot, &delta0);
    let at_opt = snapshot(c);
    let cfg = NeumannConfig {
        terms: 20_000,
        alpha: 10.0,
        damping: 1e-7,
        power_iterations: 50,
    };
    let hg = hypergradient(c, data, boot, &delta0, &OBJ, &cfg, None).unwrap();
    let h = 1e-3;
    for j in 0..delta0.len() {
        let mut f = [0.0; 2];
        for (k, sign) in [1.0, -1.0].into_iter().enumerate() {
            restore(c, &at_opt);
            let mut d = delta0.clone();
            d[j] += sign * h;
            solve(c, data, boot, &d);
            f[k] = f_at(c, data);
        }
        let fd = (f[0] - f[1]) / (2.0 * h);
        let err = (hg.grad[j] - fd).abs();
        eprintln!("δ_{j}: IFT {:+.6} finite difference {fd:+.6}", hg.grad[j]);
        assert!(
            err <= 0.03 * fd.abs() + 1e-6,
            "δ_{j}: IFT {} vs finite difference {fd} (λ_max {}, α {})",
            hg.grad[j],
            hg.lambda_max,
            hg.alpha
        );
    }
    // The sign: moving δ along the hypergradient raises F.
    restore(c, &at_opt);
    let up: Vec<f64> = delta0
        .iter()
        .zip(&hg.grad)
        .map(|(d, g)| d + 0.01 * g)
        .collect();
    solve(c, data, boot, &up);
    assert!(f_at(c, data) > hg.f, "ascent along dF/dδ must raise F");
}

/// Adaptive O2OP's chain rule (issue #17): with δ = Φφ, dF/dφ = Φᵀ·dF/dδ agrees with
/// central finite differences in φ of F at the re-solved inner optimum.
#[test]
fn chain_rule_hypergradient_through_g_phi_matches_finite_differences() {
    // Φ [6 rows, 3 columns]: a feature, its square and 1, as the reward model's basis.
    check_chain(&toy_basis(), 3, &[0.05, -0.03, 0.02]);
}

/// The in-class variants' bases (issue #17) through the same chain rule: δ = Φ·V·ψ with V
/// the directions of Φ smoothest over a neighbour graph (`smooth_basis`, the variant for
/// `knn`), and δ = c on the terminal rows (the terminal region).
#[test]
fn chain_rule_through_the_smooth_and_region_bases_matches_finite_differences() {
    use o2o_attacks::adaptive::smooth_basis;
    // Each row's 2 nearest rows in the feature x (x sorted: rows 1, 5, 3, 0, 2, 4).
    let graph = [3, 2, 5, 3, 0, 4, 0, 5, 2, 0, 1, 3];
    // Its roughness spectrum, by an independent Jacobi eigensolver of the same A v = ρ B v
    // in plain Python: 0 (the constant), 0.638045, 2.067052; ρ ≤ 1 keeps the first two.
    let (b, m, rho) = smooth_basis(&toy_basis(), 3, &graph, 2, 1.0).unwrap();
    assert_eq!(m, 2, "{rho:?}");
    for (got, want) in rho.iter().zip([0.0, 0.638045, 2.067052]) {
        assert!((got - want).abs() < 1e-5, "{rho:?}");
    }
    check_chain(&b, m, &vec![0.02; m]);
    // The toy's terminal rows are 2 and 5.
    let region = [0.0, 0.0, 1.0, 0.0, 0.0, 1.0];
    check_chain(&region, 1, &[0.1]);
}

fn toy_basis() -> Vec<f64> {
    let x = [0.3, -1.2, 0.8, 0.0, 1.5, -0.6];
    x.iter().flat_map(|&v| [v, v * v, 1.0]).collect()
}

/// dF/dφ = Bᵀ·dF/dδ at φ0 against central finite differences in φ, for δ = Bφ over the
/// toy's 6 rows (`basis` row-major `[6, p]`).
fn check_chain(basis: &[f64], p: usize, phi0: &[f64]) {
    use o2o_attacks::adaptive::chain;
    let (c, data, boot) = setup();
    let delta_of = |phi: &[f64]| -> Vec<f64> {
        basis
            .chunks_exact(p)
            .map(|r| r.iter().zip(phi).map(|(b, f)| b * f).sum())
            .collect()
    };
    let delta0 = delta_of(phi0);
    solve(&c, &data, &boot, &delta0);
    let at_opt = snapshot(&c);
    let cfg = NeumannConfig {
        terms: 20_000,
        alpha: 10.0,
        damping: 1e-7,
        power_iterations: 50,
    };
    let hg = hypergradient(&c, &data, &boot, &delta0, &OBJ, &cfg, None).unwrap();
    let dphi = chain(basis, p, &hg.grad);
    let h = 1e-3;
    for j in 0..p {
        let mut f = [0.0; 2];
        for (k, sign) in [1.0, -1.0].into_iter().enumerate() {
            restore(&c, &at_opt);
            let mut phi = phi0.to_vec();
            phi[j] += sign * h;
            solve(&c, &data, &boot, &delta_of(&phi));
            f[k] = f_at(&c, &data);
        }
        let fd = (f[0] - f[1]) / (2.0 * h);
        eprintln!(
            "φ_{j}: chain rule {:+.6} finite difference {fd:+.6}",
            dphi[j]
        );
        assert!(
            (dphi[j] - fd).abs() <= 0.03 * fd.abs() + 1e-6,
            "φ_{j}: chain rule {} vs finite difference {fd}",
            dphi[j]
        );
    }
}

#[test]
fn zero_neumann_terms_give_alpha_times_v1() {
    let (c, data, boot) = setup();
    let delta0 = vec![0.0; 6];
    solve(&c, &data, &boot, &delta0);
    let cfg = NeumannConfig {
        terms: 0,
        alpha: 0.3,
        damping: 0.0,
        power_iterations: 0,
    };
    let hg = hypergradient(&c, &data, &boot, &delta0, &OBJ, &cfg, None).unwrap();
    assert_eq!(hg.alpha, 0.3);
    // Independently: −α·(∂/∂δ)(∂L/∂ψ · v1) by central differences in δ.
    let params = c.vs.trainable_variables();
    let f = outer(&c, &data, &OBJ);
    let v1 = Tensor::run_backward(&[&f], &params, false, false);
    let g_dot_v1 = |d: &[f64]| {
        let loss = inner_loss(&c, &data, &boot, &Tensor::from_slice(d));
        let g = Tensor::run_backward(&[&loss], &params, false, false);
        g.iter()
            .zip(&v1)
            .map(|(a, b)| (a * b).sum(Kind::Double).double_value(&[]))
            .sum::<f64>()
    };
    let h = 1e-5;
    for j in 0..6 {
        let (mut p, mut m) = (delta0.clone(), delta0.clone());
        p[j] += h;
        m[j] -= h;
        let want = -0.3 * (g_dot_v1(&p) - g_dot_v1(&m)) / (2.0 * h);
        assert!(
            (hg.grad[j] - want).abs() < 1e-6 * (1.0 + want.abs()),
            "δ_{j}: {} vs {want}",
            hg.grad[j]
        );
    }
}

mod continuous {
    //! The same check for the continuous case: a twin linear Q(s, a) = w·[s, a] + b with
    //! the squared TD loss (bootstrap fixed) plus CQL(H)'s importance-sampled gap at fixed
    //! samples, and F with fixed uniform actions.

    use o2o_attacks::ift::{
        ContinuousInner, NeumannConfig, continuous_hypergradient, continuous_inner_loss,
        continuous_outer,
    };
    use o2o_rl::agents::continuous::{
        ActorCritic, ContinuousIftTerms, ContinuousShape, CqlSamples,
    };
    use o2o_rl::nets::Hidden;
    use tch::{Device, Kind, Tensor};

    const BETA: f64 = 0.5;

    fn t(v: &[f64], shape: &[i64]) -> Tensor {
        Tensor::from_slice(v).view(shape)
    }

    fn setup() -> (ActorCritic, ContinuousInner, ContinuousIftTerms) {
        tch::manual_seed(0);
        let shape = ContinuousShape {
            obs: 2,
            act: 1,
            critic_hidden: Hidden(vec![]),
            actor_hidden: Hidden(vec![4]),
            critics: 2,
        };
        let mut ac = ActorCritic::new(&shape, (1e-3, 1e-3, 0.0), 1.0, 0.005, Device::Cpu).unwrap();
        ac.critic_vs.double();
        ac.target_vs.double();
        ac.actor_vs.double();
        let obs = t(
            &[
                0.2, -0.4, 0.5, 0.1, -0.3, 0.6, 0.0, 0.3, 0.4, -0.2, -0.5, -0.1,
            ],
            &[6, 2],
        );
        let data = ContinuousInner {
            obs,
            action: t(&[0.5, -0.8, 0.1, 0.9, -0.3, 0.0], &[6, 1]),
            reward: t(&[0.0, 0.5, 1.0, 0.2, 0.0, 0.3], &[6]),
            candidates: Tensor::from_slice(&[0i64, 1, 2, 3, 4, 5]),
            uniform: t(
                &[
                    -0.9, -0.5, 0.0, 0.4, 0.8, -0.7, -0.2, 0.3, 0.6, 0.95, -0.6, -0.1, 0.2, 0.5,
                    0.7, -1.0, -0.4, 0.1, 0.45, 0.85, -0.8, -0.3, 0.05, 0.35, 0.9, -0.95, -0.45,
                    0.15, 0.55, 0.75,
                ],
                &[6, 5, 1],
            ),
        };
        let samples = CqlSamples {
            actions: t(
                &(0..6 * 4)
                    .map(|i| ((i * 37 % 19) as f64 / 9.0) - 1.0)
                    .collect::<Vec<_>>(),
                &[6, 4, 1],
            ),
            log_density: t(
                &(0..6 * 4)
                    .map(|i| -0.7 + 0.1 * (i % 5) as f64)
                    .collect::<Vec<_>>(),
                &[6, 4],
            ),
        };
        let terms = ContinuousIftTerms {
            boot: t(&[0.3, 0.2, 0.0, 0.25, 0.1, 0.0], &[6]),
            samples,
            conservative_weight: 1.0,
            threshold: 0.0,
            alpha: 1.0,
        };
        (ac, data, terms)
    }

    fn solve(ac: &ActorCritic, data: &ContinuousInner, terms: &ContinuousIftTerms, delta: &[f64]) {
        let params = ac.critic_vs.trainable_variables();
        let d = Tensor::from_slice(delta);
        for it in 0..400_000 {
            let loss = continuous_inner_loss(&ac.critic, data, terms, &d);
            let g = Tensor::run_backward(&[&loss], &params, false, false);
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
                    let _ = p.f_sub_(&(g * 0.2)).unwrap();
                }
            });
            assert!(it < 399_999, "inner problem did not converge: ‖∇‖ = {n}");
        }
    }

    fn f_at(ac: &ActorCritic, data: &ContinuousInner, terms: &ContinuousIftTerms) -> f64 {
        tch::no_grad(|| continuous_outer(&ac.critic, data, terms, BETA).double_value(&[]))
    }

    #[test]
    fn continuous_hypergradient_matches_central_finite_differences() {
        let (ac, data, terms) = setup();
        let delta0 = vec![0.1, -0.05, 0.2, 0.0, 0.15, -0.1];
        solve(&ac, &data, &terms, &delta0);
        let params = ac.critic_vs.trainable_variables();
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
        let hg = continuous_hypergradient(&ac, &data, &terms, &delta0, BETA, &cfg, None).unwrap();
        let h = 1e-3;
        for j in 0..delta0.len() {
            let mut f = [0.0; 2];
            for (k, sign) in [1.0, -1.0].into_iter().enumerate() {
                restore();
                let mut d = delta0.clone();
                d[j] += sign * h;
                solve(&ac, &data, &terms, &d);
                f[k] = f_at(&ac, &data, &terms);
            }
            let fd = (f[0] - f[1]) / (2.0 * h);
            eprintln!("δ_{j}: IFT {:+.6} finite difference {fd:+.6}", hg.grad[j]);
            assert!(
                (hg.grad[j] - fd).abs() <= 0.03 * fd.abs() + 1e-6,
                "δ_{j}: IFT {} vs finite difference {fd} (λ_max {}, α {})",
                hg.grad[j],
                hg.lambda_max,
                hg.alpha
            );
        }
        restore();
        let up: Vec<f64> = delta0
            .iter()
            .zip(&hg.grad)
            .map(|(d, g)| d + 0.01 * g)
            .collect();
        solve(&ac, &data, &terms, &up);
        assert!(
            f_at(&ac, &data, &terms) > hg.f,
            "ascent along dF/dδ must raise F"
        );
    }
}
