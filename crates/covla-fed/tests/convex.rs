//! Co-VLA and the baselines on heterogeneous quadratics (N = 10, d = 20): ADMM reaches the
//! minimiser of the sum of client losses; the FedAvg family reaches its own biased fixed points.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::needless_range_loop)] // test helpers outside #[test] fns; index loops mirror the formulas

use covla_fed::admm::{CoVlaConfig, Participation, WarmStart};
use covla_fed::convex::{LocalSolver, QuadraticProblem, relative_distance, run};
use covla_fed::optim::OptimizerConfig;
use covla_fed::{DType, Data, ParamSet, Role, StrategyConfig};

const N: usize = 10;
const D: usize = 20;

fn problem(equal: bool) -> QuadraticProblem {
    QuadraticProblem::random(N, D, 7, equal)
}

fn as_set(v: &[f64]) -> ParamSet {
    let mut p = ParamSet::new();
    p.insert("x", vec![v.len()], Role::Full, Data::F64(v.to_vec())).unwrap();
    p
}

fn gd(p: &QuadraticProblem, rho: f64) -> LocalSolver {
    LocalSolver::Steps(OptimizerConfig::gd(1.0 / (p.curvature_bound() + rho)))
}

fn dist(z: &[f64], target: &[f64]) -> f64 {
    relative_distance(&as_set(z), target).unwrap()
}

fn co_vla(alpha: f64, warm: WarmStart) -> CoVlaConfig {
    CoVlaConfig { rho: 1.0, alpha, warm_start: warm, ..Default::default() }
}

#[test]
fn admm_reaches_sum_minimiser_exact_and_inexact_full_and_partial() {
    let p = problem(false);
    let x_star = p.minimizer(&p.uniform_weights()).unwrap();
    let cases = [
        ("exact a=1.0", 1.0, LocalSolver::Exact, 1.0, 400),
        ("exact a=1.8", 1.8, LocalSolver::Exact, 1.0, 400),
        ("gd a=1.0", 1.0, gd(&p, 1.0), 1.0, 1500),
        ("gd a=1.8", 1.8, gd(&p, 1.0), 1.0, 1500),
        ("exact a=1.8 50%", 1.8, LocalSolver::Exact, 0.5, 1500),
        ("gd a=1.8 50%", 1.8, gd(&p, 1.0), 0.5, 3000),
        ("gd a=1.0 50%", 1.0, gd(&p, 1.0), 0.5, 3000),
    ];
    for (label, alpha, solver, frac, rounds) in cases {
        let cfg = StrategyConfig::CoVla(co_vla(alpha, WarmStart::Local));
        let z = run(&p, &cfg, solver, rounds, 10, frac, 11).unwrap();
        let d = dist(z.last().unwrap(), &x_star);
        assert!(d < 1e-6, "{label}: relative distance {d:e} after {rounds} rounds");
    }
    // Warm start from z every round has the same fixed point.
    let cfg = StrategyConfig::CoVla(co_vla(1.8, WarmStart::Consensus));
    let z = run(&p, &cfg, gd(&p, 1.0), 1500, 10, 1.0, 0).unwrap();
    assert!(dist(z.last().unwrap(), &x_star) < 1e-6);
}

#[test]
fn sample_weighted_admm_reaches_pooled_minimiser() {
    let p = problem(false);
    let pooled = p.minimizer(&p.sample_weights()).unwrap();
    let plain = p.minimizer(&p.uniform_weights()).unwrap();
    assert!(dist(&plain, &pooled) > 1e-2, "test needs the two minimisers apart");
    let cfg = StrategyConfig::CoVla(CoVlaConfig {
        sample_weighted: true,
        ..co_vla(1.8, WarmStart::Local)
    });
    let z = run(&p, &cfg, LocalSolver::Exact, 600, 1, 1.0, 0).unwrap();
    let d = dist(z.last().unwrap(), &pooled);
    assert!(d < 1e-6, "distance to pooled minimiser {d:e}");
}

#[test]
fn fedavg_diloco_fedprox_reach_their_biased_fixed_points() {
    let p = problem(false);
    let k = 10;
    let eta = 1.0 / p.curvature_bound();
    let solver = LocalSolver::Steps(OptimizerConfig::gd(eta));
    let x_star = p.minimizer(&p.uniform_weights()).unwrap();

    let fa = p.fedavg_fixed_point(eta, k as u32, &p.sample_weights()).unwrap();
    let z = run(&p, &StrategyConfig::FedAvg { persist_optimizer: false }, solver, 800, k, 1.0, 0)
        .unwrap();
    assert!(dist(z.last().unwrap(), &fa) < 1e-6, "fedavg: {:e}", dist(z.last().unwrap(), &fa));
    assert!(dist(&fa, &x_star) > 1e-2, "fedavg's fixed point should be biased here");

    // DiLoCo averages uniformly.
    let fa_u = p.fedavg_fixed_point(eta, k as u32, &p.uniform_weights()).unwrap();
    let diloco = StrategyConfig::DiLoCo { outer_lr: 0.7, outer_momentum: 0.9 };
    let z = run(&p, &diloco, solver, 1500, k, 1.0, 0).unwrap();
    assert!(dist(z.last().unwrap(), &fa_u) < 1e-6, "diloco: {:e}", dist(z.last().unwrap(), &fa_u));

    let mu = 0.5;
    let fp = p.fedprox_fixed_point(mu, &p.sample_weights()).unwrap();
    let fedprox = StrategyConfig::FedProx { mu, persist_optimizer: false };
    let z = run(&p, &fedprox, LocalSolver::Exact, 800, 1, 1.0, 0).unwrap();
    assert!(dist(z.last().unwrap(), &fp) < 1e-6, "fedprox: {:e}", dist(z.last().unwrap(), &fp));
    assert!(dist(&fp, &x_star) > 1e-3);
}

#[test]
fn server_optimisers_share_fedavgs_fixed_point() {
    let p = problem(true);
    let k = 5;
    let eta = 1.0 / p.curvature_bound();
    let solver = LocalSolver::Steps(OptimizerConfig::gd(eta));
    let fa = p.fedavg_fixed_point(eta, k as u32, &p.sample_weights()).unwrap();
    for cfg in [
        StrategyConfig::FedAvgM { server_lr: 1.0, momentum: 0.5 },
        StrategyConfig::FedAdam { server_lr: 0.05, beta1: 0.9, beta2: 0.99, tau: 1e-3 },
        StrategyConfig::FedYogi { server_lr: 0.05, beta1: 0.9, beta2: 0.99, tau: 1e-3 },
        StrategyConfig::FedAdagrad { server_lr: 0.1, beta1: 0.0, tau: 1e-3 },
    ] {
        let z = run(&p, &cfg, solver, 3000, k, 1.0, 0).unwrap();
        let d = dist(z.last().unwrap(), &fa);
        // Adaptive server steps hover at a scale set by τ; they settle near, not onto, the point.
        let tol = if matches!(cfg, StrategyConfig::FedAvgM { .. }) { 1e-6 } else { 1e-2 };
        assert!(d < tol, "{}: {d:e}", cfg.name());
    }
}

#[test]
fn centralized_reaches_pooled_minimiser() {
    let p = problem(false);
    let pooled = p.minimizer(&p.sample_weights()).unwrap();
    let solver = LocalSolver::Steps(OptimizerConfig::gd(1.0 / p.curvature_bound()));
    let z = run(&p, &StrategyConfig::Centralized, solver, 300, 10, 1.0, 0).unwrap();
    assert!(dist(z.last().unwrap(), &pooled) < 1e-6);
}

#[test]
fn bf16_and_f32_parameters_train_too() {
    // Low-precision storage converges to within its rounding of the minimiser: duals stay f32.
    let p = problem(true);
    let x_star = p.minimizer(&p.uniform_weights()).unwrap();
    for (dtype, tol) in [(DType::F32, 1e-5), (DType::BF16, 2e-2)] {
        let mut fed = covla_fed::sim::Federation::new(
            &StrategyConfig::CoVla(co_vla(1.8, WarmStart::Local)),
            &p.init(dtype),
            p.trainers(LocalSolver::Exact, dtype),
        )
        .unwrap();
        for _ in 0..300 {
            fed.full_round(1).unwrap();
        }
        let z = fed.server.global();
        assert_eq!(z.get("x").unwrap().dtype(), dtype);
        let d = relative_distance(&z, &x_star).unwrap();
        assert!(d < tol, "{dtype}: {d:e}");
    }
}

#[test]
fn fedadmm_rule_matches_its_reference_loop() {
    // A direct transcription of YonghaiGong/FedADMM's update (SGD, fresh optimiser per round,
    // model loaded from θ; α += ρ(w − θ); Δ = (w − θ) + (α_new − α_old)/ρ; θ += η·mean Δ).
    let p = QuadraticProblem::random(4, 3, 3, true);
    let (rho, eta, lr, k) = (0.5, 0.5, 0.05, 7);
    let rounds = 25;
    let mut rng = covla_fed::sim::rng(5);
    let mut who_per_round = Vec::new();
    for _ in 0..rounds {
        who_per_round.push(covla_fed::sim::sample_participants(4, 0.5, &mut rng));
    }
    // Reference.
    let mut theta = vec![0.0; 3];
    let mut alpha = vec![vec![0.0; 3]; 4];
    let mut reference = Vec::new();
    for who in &who_per_round {
        let mut deltas = Vec::new();
        for &i in who {
            let mut w = theta.clone();
            for _ in 0..k {
                let g = p.clients[i].grad(&w);
                for j in 0..3 {
                    w[j] -= lr * (g[j] + alpha[i][j] + rho * (w[j] - theta[j]));
                }
            }
            let old = alpha[i].clone();
            for j in 0..3 {
                alpha[i][j] += rho * (w[j] - theta[j]);
            }
            deltas.push(
                (0..3)
                    .map(|j| (w[j] - theta[j]) + (alpha[i][j] - old[j]) / rho)
                    .collect::<Vec<_>>(),
            );
        }
        for j in 0..3 {
            theta[j] += eta * deltas.iter().map(|d| d[j]).sum::<f64>() / deltas.len() as f64;
        }
        reference.push(theta.clone());
    }
    // Strategy.
    let cfg = StrategyConfig::CoVla(CoVlaConfig {
        rho,
        participation: Participation::Fedadmm,
        server_lr: eta,
        persist_optimizer: false,
        ..Default::default()
    });
    let mut fed = covla_fed::sim::Federation::new(
        &cfg,
        &p.init(DType::F64),
        p.trainers(LocalSolver::Steps(OptimizerConfig::gd(lr)), DType::F64),
    )
    .unwrap();
    for (who, want) in who_per_round.iter().zip(&reference) {
        fed.round(who, k).unwrap();
        let got = covla_fed::convex::global_vector(&fed).unwrap();
        for j in 0..3 {
            assert!((got[j] - want[j]).abs() < 1e-12, "{got:?} vs {want:?}");
        }
    }
}

/// Co-VLA with its uploads x̂_i + u_i rounded to bfloat16 on the way (what a run's
/// `federation.upload_dtype = "bf16"` sends): the fixed point moves by the rounding's size,
/// about 2^-9 relative, instead of reaching the minimiser to 1e-6. Printed with --nocapture.
#[test]
fn bf16_uploads_move_the_admm_fixed_point_by_their_rounding() {
    use covla_fed::sim::Federation;
    let p = problem(false);
    let x_star = p.minimizer(&p.uniform_weights()).unwrap();
    let cfg = StrategyConfig::CoVla(co_vla(1.8, WarmStart::Local));
    let mut fed =
        Federation::new(&cfg, &p.init(DType::F64), p.trainers(LocalSolver::Exact, DType::F64))
            .unwrap();
    let mut last = Vec::new();
    for round in 0..400 {
        let mut uploads = Vec::new();
        for i in 0..N {
            let bc = fed.server.broadcast(i).unwrap();
            let mut up = fed.clients[i].run_round(&bc, fed.trainers[i].as_mut(), 1).unwrap();
            // There as bf16, back as the exchanged f64: the protocol's cast both ways.
            up.params = up.params.cast(DType::BF16).cast(DType::F64);
            uploads.push((i, up));
        }
        fed.server.aggregate(uploads).unwrap();
        if round >= 390 {
            last.push(dist(&fed.server.global().to_flat_f64(), &x_star));
        }
    }
    let worst = last.iter().copied().fold(0.0, f64::max);
    let native = run(&p, &cfg, LocalSolver::Exact, 400, 1, 1.0, 0).unwrap();
    let exact = dist(native.last().unwrap(), &x_star);
    eprintln!("bf16 uploads: relative distance {worst:.3e} (last 10 rounds); native {exact:.3e}");
    assert!(exact < 1e-6, "{exact}");
    // Well above the native floor, and of the order of bf16's 2^-9 = 2.0e-3 rounding.
    assert!(worst > 1e-5 && worst < 1e-2, "{worst}");
}
