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
    for cfg in [co_vla(), StrategyConfig::FedAvg { persist_optimizer: false }] {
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
