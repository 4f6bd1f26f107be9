//! Hostile or broken uploads never change server state; state saved and restored continues the
//! run bit-exactly; random problems converge (property tests).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::needless_range_loop)] // test helpers outside #[test] fns; index loops mirror the formulas

use std::collections::BTreeMap;

use covla_fed::admm::{CoVlaConfig, WarmStart};
use covla_fed::convex::{LocalSolver, QuadraticProblem, relative_distance, run};
use covla_fed::optim::OptimizerConfig;
use covla_fed::sim::Federation;
use covla_fed::{DType, Data, FedError, ParamSet, Role, StrategyConfig, StrategyState, Upload};
use proptest::prelude::*;

fn fed(cfg: &StrategyConfig, p: &QuadraticProblem) -> Federation {
    Federation::new(cfg, &p.init(DType::F64), p.trainers(LocalSolver::Exact, DType::F64)).unwrap()
}

fn co_vla() -> StrategyConfig {
    StrategyConfig::CoVla(CoVlaConfig { rho: 1.0, ..Default::default() })
}

fn x(v: Vec<f64>) -> ParamSet {
    let mut p = ParamSet::new();
    p.insert("x", vec![v.len()], Role::Full, Data::F64(v)).unwrap();
    p
}

fn up(params: ParamSet, round: u64) -> Upload {
    Upload { round, params, num_samples: 1, metrics: BTreeMap::new() }
}

#[test]
fn bad_uploads_are_rejected_and_change_nothing() {
    let p = QuadraticProblem::random(3, 4, 1, true);
    let fedprox = StrategyConfig::FedProx { mu: 0.1, persist_optimizer: false };
    for cfg in [co_vla(), StrategyConfig::FedAvg { persist_optimizer: false }, fedprox] {
        let mut f = fed(&cfg, &p);
        f.full_round(1).unwrap();
        let before = f.server.state().unwrap();
        let good = || x(vec![0.5; 4]);
        let mut wrong_name = ParamSet::new();
        wrong_name.insert("y", vec![4], Role::Full, Data::F64(vec![0.0; 4])).unwrap();
        let mut nan = good();
        nan.get_mut("x").unwrap().set_data("x", Data::F64(vec![0.0, f64::NAN, 0.0, 0.0])).unwrap();
        let mut bad_metric = up(good(), 1);
        bad_metric.metrics.insert("train_loss".into(), f64::INFINITY);
        let cases: Vec<(Vec<(usize, Upload)>, &str)> = vec![
            (vec![(0, up(wrong_name, 1))], "missing `x`"),
            (vec![(0, up(x(vec![0.5; 5]), 1))], "has shape [5], expected [4]"),
            (vec![(0, up(good().cast(DType::F32), 1))], "dtype F32, expected F64"),
            (vec![(1, up(nan, 1))], "non-finite"),
            (vec![(0, up(good(), 0))], "for round 0, the server is at round 1"),
            (vec![(7, up(good(), 1))], "unknown client"),
            (vec![(0, up(good(), 1)), (0, up(good(), 1))], "second upload"),
            (vec![(2, bad_metric)], "metric `train_loss` is not finite"),
            (vec![(0, up(good(), 1)), (1, up(x(vec![1.0; 3]), 1))], "client 1"),
            (vec![], "at least one upload"),
            (vec![(0, Upload { num_samples: 1_000_000_000_000_000, ..up(good(), 1) })], "claims"),
            (vec![(1, Upload { num_samples: u64::MAX, ..up(good(), 1) })], "declared"),
        ];
        for (ups, want) in cases {
            let err = f.server.aggregate(ups).unwrap_err();
            assert!(err.to_string().contains(want), "{}: expected `{want}` in `{err}`", cfg.name());
            assert_eq!(
                f.server.state().unwrap(),
                before,
                "{}: state changed on `{want}`",
                cfg.name()
            );
        }
        if let FedError::Rejected { .. } =
            f.server.aggregate(vec![(0, up(x(vec![0.5; 5]), 1))]).unwrap_err()
        {
        } else {
            panic!("layout errors are rejections");
        }
        // Still works afterwards.
        f.full_round(1).unwrap();
    }
}

fn continue_from_checkpoint(cfg: &StrategyConfig, solver: LocalSolver) {
    let p = QuadraticProblem::random(4, 5, 9, false);
    let trainers = || p.trainers(solver, DType::F64);
    let mut straight = Federation::new(cfg, &p.init(DType::F64), trainers()).unwrap();
    let mut rng = covla_fed::sim::rng(3);
    let plan: Vec<Vec<usize>> =
        (0..20).map(|_| covla_fed::sim::sample_participants(4, 0.5, &mut rng)).collect();
    for who in &plan {
        straight.round(who, 3).unwrap();
    }
    let mut first = Federation::new(cfg, &p.init(DType::F64), trainers()).unwrap();
    for who in &plan[..9] {
        first.round(who, 3).unwrap();
    }
    // Save through safetensors bytes, as a checkpoint would.
    let through_bytes = |st: StrategyState| {
        let (set, meta) = st.flatten().unwrap();
        let bytes = covla_params::st::to_bytes(&set, &meta);
        let (set, meta) = covla_params::st::from_bytes(&bytes, Default::default()).unwrap();
        StrategyState::unflatten(&set, &meta).unwrap()
    };
    let server_state = through_bytes(first.server.state().unwrap());
    let client_states: Vec<StrategyState> =
        first.clients.iter().map(|c| through_bytes(c.state().unwrap())).collect();
    let trainer_params: Vec<ParamSet> =
        first.trainers.iter().map(|t| t.params().unwrap()).collect();
    drop(first);
    let mut resumed = Federation::new(cfg, &p.init(DType::F64), trainers()).unwrap();
    resumed.server.restore(&server_state).unwrap();
    for ((c, st), (t, x)) in resumed
        .clients
        .iter_mut()
        .zip(&client_states)
        .zip(resumed.trainers.iter_mut().zip(&trainer_params))
    {
        c.restore(st).unwrap();
        t.load(x).unwrap();
    }
    for who in &plan[9..] {
        resumed.round(who, 3).unwrap();
    }
    assert_eq!(resumed.server.state().unwrap(), straight.server.state().unwrap(), "{}", cfg.name());
}

#[test]
fn resumed_runs_are_bit_exact() {
    let gd = LocalSolver::Steps(OptimizerConfig::gd(0.05));
    continue_from_checkpoint(&co_vla(), gd);
    continue_from_checkpoint(&StrategyConfig::DiLoCo { outer_lr: 0.7, outer_momentum: 0.9 }, gd);
    continue_from_checkpoint(
        &StrategyConfig::FedAdam { server_lr: 0.1, beta1: 0.9, beta2: 0.99, tau: 1e-3 },
        gd,
    );
    continue_from_checkpoint(
        &StrategyConfig::FedAvgM { server_lr: 1.0, momentum: 0.9 },
        LocalSolver::Exact,
    );
}

#[test]
fn configs_are_validated() {
    let p = QuadraticProblem::random(2, 2, 1, true);
    let bad = [
        (
            StrategyConfig::CoVla(CoVlaConfig { rho: 0.0, ..Default::default() }),
            "rho must be positive",
        ),
        (
            StrategyConfig::CoVla(CoVlaConfig { alpha: 2.0, ..Default::default() }),
            "alpha must lie in (0, 2)",
        ),
        (StrategyConfig::Centralized, "got 2 clients"),
        (StrategyConfig::FedProx { mu: -1.0, persist_optimizer: false }, "mu must be >= 0"),
        (StrategyConfig::DiLoCo { outer_lr: 0.7, outer_momentum: 1.5 }, "out of range"),
    ];
    for (cfg, want) in bad {
        let err =
            Federation::new(&cfg, &p.init(DType::F64), p.trainers(LocalSolver::Exact, DType::F64))
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
        assert!(err.contains(want), "{}: `{err}`", cfg.name());
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(12))]

    #[test]
    fn admm_reaches_the_minimiser_of_random_problems(seed in 0u64..10_000, n in 2usize..6, d in 1usize..6, alpha in 0.8f64..1.9) {
        let p = QuadraticProblem::random(n, d, seed, false);
        let x_star = p.minimizer(&p.uniform_weights()).unwrap();
        let cfg = StrategyConfig::CoVla(CoVlaConfig { rho: 1.0, alpha, warm_start: WarmStart::Local, ..Default::default() });
        let z = run(&p, &cfg, LocalSolver::Exact, 1500, 1, 1.0, seed).unwrap();
        let dist = relative_distance(&x(z.last().unwrap().clone()), &x_star).unwrap();
        prop_assert!(dist < 1e-6, "distance {:e}", dist);
    }
}

/// The Co-VLA server checks values inside its aggregation pass: every variant must still name
/// the client with a NaN or infinity, leave its state untouched, and aggregate exactly next.
#[test]
fn co_vla_finds_nonfinite_uploads_inside_the_mean_in_every_variant() {
    use covla_fed::admm::{AdmmMode, CoVlaServer, Participation};
    use covla_fed::{ClientInfo, ServerStrategy};
    let set = |dt: DType, a: [f64; 3], g: [f64; 2]| {
        let mut p = ParamSet::new();
        p.insert("l.lora_A", vec![3], Role::LoraA, Data::from_f64(dt, &a)).unwrap();
        p.insert("l.lora_B", vec![3], Role::LoraB, Data::from_f64(dt, &a)).unwrap();
        p.insert("l.lora_gate", vec![2], Role::SoraGate, Data::from_f64(dt, &g)).unwrap();
        p
    };
    for dt in [DType::F32, DType::F64] {
        for participation in [Participation::Stale, Participation::Fedadmm] {
            for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                // A NaN gate would be soft-thresholded to 0 if the check came after the threshold.
                for in_gate in [false, true] {
                    let cfg = CoVlaConfig {
                        rho: 1.0,
                        mode: AdmmMode::Sora,
                        gate_lambda: 0.5,
                        participation,
                        ..Default::default()
                    };
                    let init = set(dt, [0.0; 3], [1.0, 1.0]);
                    let infos = vec![ClientInfo { num_samples: 1 }; 3];
                    let mut server = CoVlaServer::new(cfg, init, infos).unwrap();
                    let good = || set(dt, [1.0, 2.0, 3.0], [2.0, 0.1]);
                    let poisoned = if in_gate {
                        set(dt, [1.0, 2.0, 3.0], [2.0, bad])
                    } else {
                        set(dt, [1.0, bad, 3.0], [2.0, 0.1])
                    };
                    let before = server.state().unwrap();
                    let err = server
                        .aggregate(vec![(0, up(good(), 0)), (2, up(poisoned, 0))])
                        .unwrap_err();
                    let what = format!("{dt} {participation:?} {bad} gate={in_gate}");
                    match &err {
                        FedError::Rejected { client: 2, reason } => {
                            let tensor = if in_gate { "l.lora_gate" } else { "l.lora_A" };
                            assert!(reason.contains(tensor), "{what}: {reason}");
                        }
                        e => panic!("{what}: expected client 2 rejected, got {e}"),
                    }
                    assert_eq!(server.state().unwrap(), before, "{what}: state changed");
                    // The same round then succeeds without the poisoned upload.
                    server.aggregate(vec![(0, up(good(), 0)), (1, up(good(), 0))]).unwrap();
                    let z = server.global();
                    let a = z.get("l.lora_A").unwrap().to_f64_vec();
                    let g = z.get("l.lora_gate").unwrap().to_f64_vec();
                    // Stale: (2·good + x⁰)/3. FedADMM: z + mean of the two increments.
                    let (want_a, gate_mean) = match participation {
                        Participation::Stale => (2.0 / 3.0, [5.0 / 3.0, 1.2 / 3.0]),
                        Participation::Fedadmm => (1.0, [3.0, 1.1]),
                    };
                    // τ = λ/(Nρ) = 1/6 shrinks the gates towards 0.
                    let tau = 0.5 / 3.0;
                    for (k, &v) in a.iter().enumerate() {
                        let want = want_a * (k + 1) as f64;
                        assert!((v - want).abs() < 1e-6, "{what}: A[{k}] = {v}, want {want}");
                    }
                    for (k, &v) in g.iter().enumerate() {
                        let want = f64::max(gate_mean[k] - tau, 0.0);
                        assert!((v - want).abs() < 1e-6, "{what}: gate[{k}] = {v}, want {want}");
                    }
                }
            }
        }
    }
}

#[test]
fn co_vla_refuses_a_nonfinite_initial_model() {
    use covla_fed::ClientInfo;
    use covla_fed::admm::CoVlaServer;
    let init = x(vec![0.0, f64::INFINITY]);
    let err = CoVlaServer::new(CoVlaConfig::default(), init, vec![ClientInfo { num_samples: 1 }])
        .unwrap_err()
        .to_string();
    assert!(err.contains("initial model") && err.contains("`x`"), "{err}");
}

/// A trainer whose `train` fails while `fail` is set, touching nothing.
struct Flaky {
    inner: Box<dyn covla_fed::LocalTrainer>,
    fail: bool,
}

impl covla_fed::LocalTrainer for Flaky {
    fn load(&mut self, p: &ParamSet) -> Result<(), covla_fed::TrainError> {
        self.inner.load(p)
    }
    fn params(&self) -> Result<ParamSet, covla_fed::TrainError> {
        self.inner.params()
    }
    fn train(
        &mut self,
        job: &covla_fed::LocalJob<'_>,
    ) -> Result<covla_fed::LocalReport, covla_fed::TrainError> {
        if self.fail {
            return Err("the data loader died".into());
        }
        self.inner.train(job)
    }
    fn reset_optimizer(&mut self) {
        self.inner.reset_optimizer();
    }
    fn num_samples(&self) -> u64 {
        self.inner.num_samples()
    }
}

#[test]
fn a_co_vla_client_whose_training_fails_keeps_its_duals_and_relaxed_iterate() {
    let p = QuadraticProblem::random(2, 3, 7, true);
    let cfg = StrategyConfig::CoVla(CoVlaConfig { rho: 1.0, alpha: 1.6, ..Default::default() });
    let bc = |round: u64, v: f64| covla_fed::Broadcast {
        round,
        params: x(vec![v; p.dim()]),
        loss_scale: 1.0,
    };
    let trainer =
        || Flaky { inner: p.trainers(LocalSolver::Exact, DType::F64).remove(0), fail: false };
    let (mut a, mut ta) = (cfg.client(0).unwrap(), trainer());
    a.run_round(&bc(0, 0.0), &mut ta, 1).unwrap();
    let saved = a.state().unwrap();
    assert!(saved.sets.contains_key("dual") && saved.sets.contains_key("xhat"));
    // Round 1 fails on a; its state is exactly what it was after round 0.
    ta.fail = true;
    let e = a.run_round(&bc(1, 0.5), &mut ta, 1).unwrap_err();
    assert!(e.to_string().contains("loader"), "{e}");
    assert_eq!(a.state().unwrap(), saved);
    // Retried, it uploads what a client restored from that state uploads.
    ta.fail = false;
    let ua = a.run_round(&bc(1, 0.5), &mut ta, 1).unwrap();
    let mut b = cfg.client(0).unwrap();
    b.restore(&saved).unwrap();
    let mut tb_ref = trainer();
    tb_ref
        .inner
        .load(&{
            // b's local iterate is a's after round 0 (warm start from the local iterate).
            let mut t0 = trainer();
            let mut c = cfg.client(0).unwrap();
            c.run_round(&bc(0, 0.0), &mut t0, 1).unwrap();
            t0.inner.params().unwrap()
        })
        .unwrap();
    let ub = b.run_round(&bc(1, 0.5), &mut tb_ref, 1).unwrap();
    assert_eq!(ua.params, ub.params);
    assert_eq!(a.state().unwrap(), b.state().unwrap());
}

/// A revoked client's last contribution left Co-VLA's stale mean for the rest of the run (and
/// stayed in every checkpoint). Retired, it leaves both: the next round's z is the mean of the
/// remaining clients' contributions alone, its upload is refused, and a restored server
/// remembers the retirement. FedAvg keeps nothing per client, so it has nothing to purge.
#[test]
fn a_retired_client_leaves_the_co_vla_mean_and_the_state() {
    let p = QuadraticProblem::random(3, 4, 1, true);
    let mut f = fed(&co_vla(), &p);
    f.full_round(1).unwrap();
    assert!(f.server.state().unwrap().sets.contains_key("contrib00002"));
    assert!(f.server.retire(2).unwrap());
    assert!(!f.server.retire(2).unwrap(), "retired twice");
    let st = f.server.state().unwrap();
    assert!(!st.sets.contains_key("contrib00002"), "the contribution stayed in the state");
    let (a, b) = (vec![0.25, 0.5, -1.0, 2.0], vec![0.75, -0.5, 1.0, 0.0]);
    let e = f.server.aggregate(vec![(2, up(x(a.clone()), 1))]).unwrap_err().to_string();
    assert!(e.contains("retired"), "{e}");
    f.server.aggregate(vec![(0, up(x(a.clone()), 1)), (1, up(x(b.clone()), 1))]).unwrap();
    let z = f.server.global().to_flat_f64();
    let mean: Vec<f64> = a.iter().zip(&b).map(|(u, v)| 0.5 * (u + v)).collect();
    assert!(z.iter().zip(&mean).all(|(u, v)| (u - v).abs() < 1e-12), "{z:?} vs {mean:?}");
    // A restored server has the retirement too.
    let mut g = fed(&co_vla(), &p);
    g.server.restore(&f.server.state().unwrap()).unwrap();
    assert!(!g.server.retire(2).unwrap(), "the retirement was not restored");
    let mut h = fed(&StrategyConfig::FedAvg { persist_optimizer: false }, &p);
    assert!(!h.server.retire(1).unwrap());
    assert!(h.server.retire(9).is_err());
}
