//! The reference's scalar case (N = 2, a = (1, 10), c = (0, 1), K = 100, η = 0.05), reproduced
//! through the real strategy halves to 5 digits.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::needless_range_loop)] // test helpers outside #[test] fns; index loops mirror the formulas

use covla_fed::StrategyConfig;
use covla_fed::admm::{CoVlaConfig, WarmStart};
use covla_fed::convex::{LocalSolver, QuadraticProblem, run};
use covla_fed::optim::OptimizerConfig;

const GD: LocalSolver = LocalSolver::Steps(OptimizerConfig::Sgd {
    lr: 0.05,
    momentum: 0.0,
    nesterov: false,
    weight_decay: 0.0,
});

fn last(
    p: &QuadraticProblem,
    cfg: &StrategyConfig,
    solver: LocalSolver,
    rounds: usize,
    k: usize,
) -> f64 {
    run(p, cfg, solver, rounds, k, 1.0, 0).unwrap().last().unwrap()[0]
}

fn admm(rho: f64, alpha: f64) -> StrategyConfig {
    StrategyConfig::CoVla(CoVlaConfig {
        rho,
        alpha,
        warm_start: WarmStart::Consensus,
        ..Default::default()
    })
}

fn close(got: f64, want: f64) {
    assert!((got - want).abs() < 5e-7, "got {got:.7}, table says {want:.7}");
}

#[test]
fn fixed_points_of_fedavg_diloco_fedprox() {
    let p = QuadraticProblem::scalar_oracle();
    let w = p.uniform_weights();
    close(p.minimizer(&w).unwrap()[0], 0.9090909);
    close(p.fedavg_fixed_point(0.05, 100, &w).unwrap()[0], 0.5014845);
    close(last(&p, &StrategyConfig::FedAvg { persist_optimizer: false }, GD, 200, 100), 0.5014845);
    let diloco = StrategyConfig::DiLoCo { outer_lr: 0.7, outer_momentum: 0.9 };
    close(last(&p, &diloco, GD, 500, 100), 0.5014845);
    close(p.fedprox_fixed_point(1.0, &w).unwrap()[0], 0.6451613);
    let fedprox = StrategyConfig::FedProx { mu: 1.0, persist_optimizer: false };
    close(last(&p, &fedprox, LocalSolver::Exact, 200, 1), 0.6451613);
}

#[test]
fn admm_exact_table() {
    let p = QuadraticProblem::scalar_oracle();
    let table = [
        (1.0, 1.0, [0.908203, 0.909091, 0.909091]),
        (1.0, 1.8, [0.909091, 0.909091, 0.909091]),
        (0.1, 1.0, [0.669719, 0.907176, 0.909091]),
        (0.1, 1.8, [0.741228, 0.909070, 0.909091]),
        (1e-4, 1.0, [0.500225, 0.502244, 0.521892]),
        (1e-4, 1.8, [0.446784, 0.504030, 0.538560]),
    ];
    for (rho, alpha, want) in table {
        let z = run(&p, &admm(rho, alpha), LocalSolver::Exact, 1000, 1, 1.0, 0).unwrap();
        for (r, w) in [10, 100, 1000].into_iter().zip(want) {
            let got = z[r - 1][0];
            assert!((got - w).abs() < 5e-7, "rho {rho}, alpha {alpha}, R {r}: {got:.6} vs {w:.6}");
        }
    }
}

#[test]
fn admm_inexact_reaches_the_minimiser() {
    let p = QuadraticProblem::scalar_oracle();
    close(last(&p, &admm(1.0, 1.8), GD, 300, 100), 0.9090909);
    close(last(&p, &admm(1.0, 1.8), GD, 3000, 5), 0.9090909);
}
