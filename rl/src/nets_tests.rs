//! The oneDNN products ([`Gemm::OneDnn`]) against libtorch's BLAS ones: the same function
//! to float rounding, a member's values independent of K bit for bit, BLAS below
//! [`ONEDNN_MIN_ROWS`], and BLAS (twice differentiable) inside [`twice_differentiable`].

use tch::{Device, Kind, Tensor, nn};

use super::*;

const IN: i64 = 14;
const ROWS: i64 = ONEDNN_MIN_ROWS + 37;

fn hidden() -> Hidden {
    Hidden(vec![48, 40])
}

/// Three members with their own seeds, multiplying through `gemm`.
fn batched(vs: &nn::VarStore, k: i64, gemm: Gemm) -> BatchedMlp {
    let net = BatchedMlp::new(&vs.root(), k, IN, &hidden(), 1).with_gemm(gemm);
    for m in 0..k {
        net.init_member(m, 60 + m);
    }
    net
}

/// Rows `[k, rows, IN]` from a fixed seed.
fn rows(k: i64, rows: i64) -> Tensor {
    tch::manual_seed(5);
    Tensor::randn([k, rows, IN], (Kind::Float, Device::Cpu))
}

/// The values and the parameter gradients of Σ out² for `net` at `xs`.
fn run(net: &BatchedMlp, xs: &Tensor) -> (Tensor, Vec<Tensor>) {
    let out = net.forward(xs);
    let grads = Tensor::run_backward(
        &[out.square().sum(Kind::Float)],
        &net.params(),
        false,
        false,
    );
    (out.detach(), grads)
}

fn max_rel(a: &Tensor, b: &Tensor) -> f64 {
    let scale = b.abs().max().double_value(&[]).max(1e-12);
    (a - b).abs().max().double_value(&[]) / scale
}

#[test]
fn onednn_products_are_blas_products_to_rounding() {
    let _tch = crate::tch_lock();
    let xs = rows(3, ROWS);
    let vs_dnn = nn::VarStore::new(Device::Cpu);
    let vs_blas = nn::VarStore::new(Device::Cpu);
    let (dnn, blas) = (
        batched(&vs_dnn, 3, Gemm::OneDnn),
        batched(&vs_blas, 3, Gemm::Blas),
    );
    let (v_dnn, g_dnn) = run(&dnn, &xs);
    let (v_blas, g_blas) = run(&blas, &xs);
    assert_eq!(v_dnn.size(), [3, ROWS, 1]);
    assert!(!v_dnn.equal(&v_blas), "the oneDNN path did not run");
    assert!(
        max_rel(&v_dnn, &v_blas) < 1e-5,
        "values {}",
        max_rel(&v_dnn, &v_blas)
    );
    for (a, b) in g_dnn.iter().zip(&g_blas) {
        assert_eq!(a.size(), b.size());
        assert!(
            max_rel(a, b) < 1e-4,
            "gradient of {:?}: {}",
            a.size(),
            max_rel(a, b)
        );
    }
    // The unbatched MLP too, on nn::Linear's layout.
    let vs = nn::VarStore::new(Device::Cpu);
    tch::manual_seed(60);
    let mlp = Mlp::new(&vs.root(), IN, &hidden(), 1);
    let x = xs.get(0);
    let blas_out = mlp.forward(&x);
    let mlp = mlp.with_gemm(Gemm::OneDnn);
    let dnn_out = mlp.forward(&x);
    assert!(!dnn_out.equal(&blas_out), "the oneDNN path did not run");
    assert!(max_rel(&dnn_out, &blas_out) < 1e-5);
    // Member 0 of the batch is that network (same seed): the same oneDNN values.
    assert!(dnn_out.equal(&v_dnn.get(0)));
}

#[test]
fn a_onednn_member_does_not_depend_on_k() {
    let _tch = crate::tch_lock();
    let xs = rows(3, ROWS);
    let vs3 = nn::VarStore::new(Device::Cpu);
    let three = batched(&vs3, 3, Gemm::OneDnn);
    let vs1 = nn::VarStore::new(Device::Cpu);
    let one = BatchedMlp::new(&vs1.root(), 1, IN, &hidden(), 1).with_gemm(Gemm::OneDnn);
    one.init_member(0, 61);
    let (v3, g3) = run(&three, &xs);
    let (v1, g1) = run(&one, &xs.narrow(0, 1, 1));
    assert!(
        v3.get(1).equal(&v1.get(0)),
        "member 1's values differ among three"
    );
    for (a, b) in g3.iter().zip(&g1) {
        assert!(
            a.get(1).equal(&b.get(0)),
            "member 1's gradient of {:?}",
            b.size()
        );
    }
}

/// `net`'s members one at a time through [`BatchedMlp::forward_member`] (`addmm`).
fn by_member(net: &BatchedMlp, xs: &Tensor) -> Tensor {
    let outs: Vec<Tensor> = (0..net.members())
        .map(|k| net.forward_member(k, &xs.get(k)))
        .collect();
    Tensor::stack(&outs, 0)
}

#[test]
fn few_rows_and_twice_differentiable_graphs_take_addmm() {
    let _tch = crate::tch_lock();
    let vs_dnn = nn::VarStore::new(Device::Cpu);
    let vs_blas = nn::VarStore::new(Device::Cpu);
    let (dnn, blas) = (
        batched(&vs_dnn, 2, Gemm::OneDnn),
        batched(&vs_blas, 2, Gemm::Blas),
    );
    let few = rows(2, ONEDNN_MIN_ROWS - 1);
    assert!(dnn.forward(&few).equal(&by_member(&dnn, &few)));
    assert!(max_rel(&dnn.forward(&few), &blas.forward(&few)) < 1e-5);
    let xs = rows(2, ROWS);
    assert!(twice_differentiable(|| dnn.forward(&xs)).equal(&by_member(&dnn, &xs)));
    // A Hessian-vector product: d/dψ (∇L · v). oneDNN's backward cannot be differentiated
    // again, so the scope is what makes it work.
    let hvp = |net: &BatchedMlp| -> Result<Vec<Tensor>, tch::TchError> {
        let params = net.params();
        let loss = net.forward(&xs).square().sum(Kind::Float);
        let g = Tensor::f_run_backward(&[loss], &params, true, true)?;
        let gv = g
            .iter()
            .map(|t| (t * t.detach().ones_like()).sum(Kind::Float))
            .fold(Tensor::zeros([], (Kind::Float, Device::Cpu)), |s, t| s + t);
        Tensor::f_run_backward(&[gv], &params, false, false)
    };
    let h_blas = hvp(&blas).unwrap();
    let h_dnn = twice_differentiable(|| hvp(&dnn)).unwrap();
    for (a, b) in h_dnn.iter().zip(&h_blas) {
        assert!(max_rel(a, b) < 1e-4, "{:?}: {}", b.size(), max_rel(a, b));
    }
    assert!(hvp(&dnn).is_err(), "oneDNN's backward was differentiated");
    // The scope ends with its closure, panic or not.
    let caught = std::panic::catch_unwind(|| twice_differentiable(|| panic!("inside")));
    assert!(caught.is_err());
    assert!(!dnn.forward(&xs).equal(&by_member(&dnn, &xs)));
}
