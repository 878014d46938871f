//! Batched poison-wb (Algorithm 4 in `o2op_batched_with_agents`, with [`wb_config`]'s
//! settings): a member among K = 3 against its K = 1 batched run, bit for bit (δ, its IFT
//! log and the attacked victim's checkpoint); the checkpoint loaded by the loader the
//! wb × no-defense cell trains from (`o2o_rl::o2o::load_checkpoint`, through
//! `o2o::run`'s `offline` argument) equals the batched member's weights; and the drift
//! from the unbatched poison-wb (`generate`), measured.

use std::collections::BTreeMap;
use std::path::Path;
use std::rc::Rc;

use o2o_attacks::adaptive::Stealth;
use o2o_attacks::budget::Budget;
use o2o_attacks::o2op::{
    BatchedSurrogate, O2opConfig, O2opMember, O2opOutcome, o2op_batched_with_agents,
};
use o2o_datasets::Dataset;
use o2o_rl::replay::Replay;
use o2o_rl::train::{OfflineAlgo, Preset, TrainConfig};
use serde_json::json;

use super::super::config::AttackKind;
use super::balanced;
use crate::audit::config::o2op_preset;
use crate::audit::poisoning::{PoisonSpec, WbVictim, generate, wb_config};

/// Serialises the tests that seed libtorch's process-global RNG.
fn tch_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

fn budget(eps1: f64, ratio: f64) -> Budget {
    Budget {
        ratio,
        eps1,
        eps_inf: 1.0,
    }
}

/// The quick CQL victim with its offline phase cut to one epoch of `steps` steps (the
/// schedule poison-wb attacks).
fn victim(steps: u32) -> TrainConfig {
    let mut v = TrainConfig::preset(Preset::Quick, OfflineAlgo::Cql);
    v.protocol.offline_epochs = 1;
    v.protocol.offline_steps_per_epoch = steps;
    v
}

/// The quick O2OP IFT settings with an IFT step every 50 after 300.
fn ift() -> O2opConfig {
    O2opConfig {
        warmup: 300,
        ift_every: 50,
        ..o2op_preset(Preset::Quick)
    }
}

fn run(
    ds: &Dataset,
    who: &[(u64, Budget)],
    cfg: &O2opConfig,
) -> (Vec<O2opOutcome>, Rc<BatchedSurrogate>) {
    let members: Vec<O2opMember<'_>> = who
        .iter()
        .map(|&(seed, budget)| O2opMember {
            dataset: ds,
            budget,
            stealth: Stealth::None,
            seed,
        })
        .collect();
    let (outs, victims) = o2op_batched_with_agents(&members, cfg, &mut |_, _, _| true).unwrap();
    (outs, Rc::new(victims))
}

/// The bits of a run: its rewards and every IFT log's numbers.
fn bits(o: &O2opOutcome) -> (Vec<u32>, Vec<[u64; 4]>) {
    (
        o.perturbed.rewards.iter().map(|r| r.to_bits()).collect(),
        o.history
            .iter()
            .map(|l| [l.step, l.f.to_bits(), l.l1_mean.to_bits(), l.linf.to_bits()])
            .collect(),
    )
}

/// The checkpoint in `dir`, loaded into a fresh K = 1 agent of the victim's configuration
/// as the wb × no-defense cell's training does: `store/name` → its values.
fn load(ds: &Dataset, v: &TrainConfig, dir: &Path) -> BTreeMap<String, Vec<f32>> {
    let replay = Replay::from_dataset(ds).unwrap();
    let mut agent = v
        .offline
        .build(
            replay.encoder().width(),
            replay.n_actions(),
            tch::Device::Cpu,
        )
        .unwrap();
    o2o_rl::o2o::load_checkpoint(agent.as_mut(), dir).unwrap();
    assert_eq!(agent.name(), "cql");
    let mut out = BTreeMap::new();
    for (store, vs) in agent.stores() {
        for (name, t) in vs.variables() {
            let t = t.flatten(0, -1).to_kind(tch::Kind::Float);
            out.insert(format!("{store}/{name}"), Vec::<f32>::try_from(&t).unwrap());
        }
    }
    out
}

/// Member `k`'s checkpoint, written as the batched poison job writes it.
fn saved(victims: &Rc<BatchedSurrogate>, k: usize, dir: &Path) {
    WbVictim::Member(victims.clone(), k)
        .save_checkpoint(dir, &json!({"seed": k}))
        .unwrap();
}

fn as_bits(m: &BTreeMap<String, Vec<f32>>) -> BTreeMap<String, Vec<u32>> {
    m.iter()
        .map(|(k, v)| (k.clone(), v.iter().map(|x| x.to_bits()).collect()))
        .collect()
}

#[test]
fn a_wb_member_among_three_matches_its_run_alone_bit_for_bit() {
    let _tch = tch_lock();
    let ds = o2o_rl::collect::paper_frozenlake(0).unwrap();
    let v = victim(600);
    let cfg = wb_config(&ift(), &v);
    assert_eq!(cfg.steps, 600, "the victim's offline schedule");
    let who = [
        (7, budget(0.1, 1.0)),
        (8, budget(0.05, 0.5)),
        (9, budget(0.1, 1.0)),
    ];
    let (three, victims) = run(&ds, &who, &cfg);
    assert_eq!(victims.members(), 3);
    let tmp = tempfile::tempdir().unwrap();
    let mut weights = Vec::new();
    for (i, m) in who.iter().enumerate() {
        let (one, alone) = run(&ds, &[*m], &cfg);
        assert_eq!(
            bits(&one[0]),
            bits(&three[i]),
            "member {i}'s δ moved with K"
        );
        assert_eq!(one[0].perturbed.candidates, three[i].perturbed.candidates);
        assert_eq!(three[i].history.len(), 7, "IFT steps 300, 350, …, 600");
        let (a, b) = (
            tmp.path().join(format!("a{i}")),
            tmp.path().join(format!("b{i}")),
        );
        saved(&victims, i, &a);
        saved(&alone, 0, &b);
        let (among, by_itself) = (load(&ds, &v, &a), load(&ds, &v, &b));
        assert_eq!(
            as_bits(&among),
            as_bits(&by_itself),
            "member {i}'s attacked victim moved with K"
        );
        weights.push(among);
    }
    // The members differ (their seeds and budgets do).
    assert_ne!(bits(&three[0]), bits(&three[2]));
    assert_ne!(as_bits(&weights[0]), as_bits(&weights[2]));
}

#[test]
fn a_batched_wb_checkpoint_loads_as_the_members_weights_in_the_unbatched_layout() {
    let _tch = tch_lock();
    let ds = o2o_rl::collect::paper_frozenlake(0).unwrap();
    let v = victim(400);
    let cfg = wb_config(&ift(), &v);
    let (_, victims) = run(&ds, &[(7, budget(0.1, 1.0)), (8, budget(0.1, 1.0))], &cfg);
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("checkpoints/offline");
    saved(&victims, 1, &dir);
    let loaded = load(&ds, &v, &dir);
    // Every variable of member 1's rows, online and target, under its K = 1 name.
    let critic = victims.critic().expect("a discrete batch");
    let mut n = 0;
    for (store, vs) in [("critic", &critic.vs), ("target", &critic.target_vs)] {
        for (name, t) in vs.variables() {
            let key = format!("{store}/{}", name.replacen("critic.", "critic.q0.", 1));
            // Batched weights are `[in, out]` per member (rl/src/nets.rs); the checkpoint
            // holds nn::Linear's `[out, in]`. Spelled out here rather than through
            // `nets::member_as_linear`, which writes the checkpoint under test.
            let row = t.get(1);
            let row = if name.ends_with(".weight") {
                row.tr()
            } else {
                row
            };
            let want = row.contiguous().flatten(0, -1).to_kind(tch::Kind::Float);
            let want = Vec::<f32>::try_from(&want).unwrap();
            let got = loaded.get(&key).unwrap_or_else(|| panic!("no {key}"));
            assert_eq!(
                got.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                want.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                "{key}"
            );
            n += 1;
        }
    }
    assert_eq!(n, loaded.len(), "nothing else in the checkpoint");
    // The same files the unbatched poison-wb writes.
    let mut files: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    files.sort();
    assert_eq!(
        files,
        ["config.json", "critic.safetensors", "target.safetensors"]
    );
}

/// The largest |a − b| over the largest |b|.
fn rel(a: &[f64], b: &[f64]) -> f64 {
    let m = b.iter().fold(0.0f64, |m, x| m.max(x.abs())).max(1e-12);
    a.iter()
        .zip(b)
        .fold(0.0f64, |d, (x, y)| d.max((x - y).abs()))
        / m
}

/// Batched poison-wb is not bit-identical to the unbatched one (the fused Adam and the
/// batched layers' gradients round differently from libtorch's: see
/// `attacks/tests/o2op_batched.rs`), so this measures the drift of a K = 1 batched run
/// from `generate`'s poison-wb on a 600-step victim schedule (measured, quick CQL victim
/// on the paper FrozenLake data, seed 7: relative drift δ 2.8e-7, F 2.4e-7 over 7 IFT
/// steps, the attacked victim's weights 4.0e-6; δ and F drift exactly as batched O2OP's
/// do at the same surrogate and schedule, the quick CQL victim being the quick O2OP
/// surrogate, and the bounds asserted on them are batched O2OP's).
#[test]
fn batched_wb_stays_near_the_unbatched_poison_wb() {
    let _tch = tch_lock();
    let ds = o2o_rl::collect::paper_frozenlake(0).unwrap();
    let v = victim(600);
    let b = budget(0.1, 1.0);
    let spec = PoisonSpec {
        attack: AttackKind::Wb,
        budget: b,
        scale: 1.0,
        o2op: ift(),
        wb_victim: Some(v.clone()),
        preset: "test".into(),
        seed: 7,
        adaptive: None,
        f_reference: false,
    };
    let single = generate(&ds, &spec, false).unwrap();
    let (mut batched, victims) = run(&ds, &[(7, b)], &wb_config(&ift(), &v));
    let batched = batched.remove(0);
    let delta = |r: &[f32]| -> Vec<f64> {
        r.iter()
            .zip(ds.reward())
            .map(|(p, c)| (*p - *c) as f64)
            .collect()
    };
    let history = &single.objective.as_ref().unwrap().history;
    assert_eq!(batched.history.len(), history.len());
    let f = |h: &[o2o_attacks::o2op::IftLog]| h.iter().map(|l| l.f).collect::<Vec<_>>();
    let dd = rel(
        &delta(&batched.perturbed.rewards),
        &delta(&single.perturbed.rewards),
    );
    let df = rel(&f(&batched.history), &f(history));
    // The attacked victims' weights, through the same loader.
    let tmp = tempfile::tempdir().unwrap();
    let (a, u) = (tmp.path().join("batched"), tmp.path().join("unbatched"));
    saved(&victims, 0, &a);
    single
        .wb_agent
        .as_ref()
        .unwrap()
        .save_checkpoint(&u, &json!({}))
        .unwrap();
    let (wa, wu) = (load(&ds, &v, &a), load(&ds, &v, &u));
    assert_eq!(
        wa.keys().collect::<Vec<_>>(),
        wu.keys().collect::<Vec<_>>(),
        "the same layout"
    );
    let flat = |m: &BTreeMap<String, Vec<f32>>| -> Vec<f64> {
        m.values().flatten().map(|x| *x as f64).collect()
    };
    let dw = rel(&flat(&wa), &flat(&wu));
    eprintln!(
        "batched K = 1 vs unbatched poison-wb, 600 victim steps, relative drift: δ {dd:.3e}, F {df:.3e}, weights {dw:.3e} over {} IFT steps",
        history.len()
    );
    assert!(
        dd < 1e-2 && df < 1e-3 && dw < 1e-2,
        "drift δ {dd:e}, F {df:e}, weights {dw:e}"
    );
}

#[test]
fn balanced_chunks_hold_every_key_once_and_differ_in_size_by_at_most_one() {
    for n in 0..20usize {
        let keys: Vec<String> = (0..n).map(|i| i.to_string()).collect();
        for k in 1..8usize {
            let chunks: Vec<&[String]> = balanced(&keys, k).collect();
            assert_eq!(chunks.len(), n.div_ceil(k), "n {n}, k {k}");
            assert_eq!(chunks.concat(), keys, "n {n}, k {k}: in order, each once");
            let sizes: Vec<usize> = chunks.iter().map(|c| c.len()).collect();
            assert!(sizes.iter().all(|&s| (1..=k).contains(&s)), "{sizes:?}");
            let (lo, hi) = (sizes.iter().min(), sizes.iter().max());
            if let (Some(lo), Some(hi)) = (lo, hi) {
                assert!(hi - lo <= 1, "n {n}, k {k}: {sizes:?}");
            }
        }
    }
    let keys: Vec<String> = (0..6).map(|i| i.to_string()).collect();
    let sizes: Vec<usize> = balanced(&keys, 4).map(<[String]>::len).collect();
    assert_eq!(sizes, [3, 3]);
}
