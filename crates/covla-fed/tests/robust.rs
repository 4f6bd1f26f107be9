//! Robust aggregation on ten heterogeneous quadratic clients, one of them Byzantine (it uploads
//! 1e6 in every coordinate whatever it is sent): the plain mean is dragged away, each robust
//! rule stays near the honest answer; without an attacker, clipping keeps Co-VLA's exact fixed
//! point and the estimate rules move it by the measured amounts printed here.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use covla_fed::admm::CoVlaConfig;
use covla_fed::convex::{LocalSolver, QuadraticProblem, global_vector, relative_distance};
use covla_fed::robust::{RobustRule, RobustServer};
use covla_fed::sim::Federation;
use covla_fed::{
    ClientInfo, DType, Data, LocalJob, LocalReport, LocalTrainer, ParamSet, Role, StrategyConfig,
    TrainError,
};

const N: usize = 10;
const D: usize = 20;

/// Ignores what it is sent and always reports 1e6 everywhere.
struct Byzantine;

impl LocalTrainer for Byzantine {
    fn load(&mut self, _: &ParamSet) -> Result<(), TrainError> {
        Ok(())
    }
    fn params(&self) -> Result<ParamSet, TrainError> {
        let mut p = ParamSet::new();
        p.insert("x", vec![D], Role::Full, Data::F64(vec![1e6; D]))?;
        Ok(p)
    }
    fn train(&mut self, _: &LocalJob<'_>) -> Result<LocalReport, TrainError> {
        Ok(LocalReport { steps: 1, mean_loss: 0.0 })
    }
    fn reset_optimizer(&mut self) {}
    fn num_samples(&self) -> u64 {
        100
    }
}

fn as_set(v: &[f64]) -> ParamSet {
    let mut p = ParamSet::new();
    p.insert("x", vec![v.len()], Role::Full, Data::F64(v.to_vec())).unwrap();
    p
}

/// z after `rounds` rounds of `cfg` behind `rule`, client 9 Byzantine when `attack`.
fn run(cfg: &StrategyConfig, rule: RobustRule, attack: bool, rounds: usize) -> Vec<f64> {
    let p = QuadraticProblem::random(N, D, 7, true);
    let mut trainers = p.trainers(LocalSolver::Exact, DType::F64);
    if attack {
        trainers[N - 1] = Box::new(Byzantine);
    }
    let infos: Vec<ClientInfo> =
        trainers.iter().map(|t| ClientInfo { num_samples: t.num_samples() }).collect();
    let init = p.init(DType::F64);
    let server = RobustServer::wrap(cfg.server(&init, &infos).unwrap(), rule).unwrap();
    let clients = (0..N).map(|i| cfg.client(i).unwrap()).collect();
    let mut fed = Federation { server, clients, trainers };
    for _ in 0..rounds {
        fed.full_round(1).unwrap();
    }
    global_vector(&fed).unwrap()
}

fn dist(z: &[f64], target: &[f64]) -> f64 {
    relative_distance(&as_set(z), target).unwrap()
}

/// The honest clients' answer: Co-VLA's minimiser of the nine honest losses; FedAvg with exact
/// local solves, the mean of the nine local minimisers.
fn honest(cfg: &StrategyConfig) -> Vec<f64> {
    let p = QuadraticProblem::random(N, D, 7, true);
    let honest = QuadraticProblem {
        clients: p.clients[..N - 1].to_vec(),
        samples: p.samples[..N - 1].to_vec(),
    };
    match cfg {
        StrategyConfig::CoVla(_) => honest.minimizer(&honest.uniform_weights()).unwrap(),
        _ => {
            let mut m = vec![0.0; D];
            for q in &honest.clients {
                for (a, b) in m.iter_mut().zip(&q.c) {
                    *a += b / (N - 1) as f64;
                }
            }
            m
        }
    }
}

fn rules() -> Vec<RobustRule> {
    vec![
        RobustRule::Clip { radius: 10.0 },
        RobustRule::TrimmedMean { beta: 0.1 },
        RobustRule::Median,
        RobustRule::Krum { byzantine: 1 },
    ]
}

#[test]
fn one_byzantine_of_ten_is_contained_by_every_rule() {
    let co_vla = StrategyConfig::CoVla(CoVlaConfig { rho: 1.0, ..Default::default() });
    let fedavg = StrategyConfig::FedAvg { persist_optimizer: false };
    for cfg in [co_vla, fedavg] {
        let target = honest(&cfg);
        let plain = dist(&run(&cfg, RobustRule::None, true, 200), &target);
        println!("{}: plain mean under attack: relative distance {plain:.3e}", cfg.name());
        assert!(plain > 1e3, "{}: the attack should drag the plain mean away", cfg.name());
        for rule in rules() {
            let attacked = run(&cfg, rule, true, 200);
            let d = dist(&attacked, &target);
            // The attack's own effect: against the same rule over ten honest clients.
            let shift = dist(&attacked, &run(&cfg, rule, false, 200));
            println!(
                "{} + {}: relative distance {d:.3e} to the honest answer, {shift:.3e} to the rule's answer without the attacker",
                cfg.name(),
                rule.name()
            );
            // The rule's own bias on heterogeneous clients shows in `d`; the attacker's effect
            // is `shift`, against 1e5-1e6 for the plain mean. Krum returns one honest client's
            // model, so an attacker that changes which one moves it by the clients' spread.
            let bound = if matches!(rule, RobustRule::Krum { .. }) { 3.0 } else { 1.0 };
            assert!(
                d < 3.0 && shift < bound,
                "{} + {}: {d:.3e} / {shift:.3e}",
                cfg.name(),
                rule.name()
            );
        }
    }
}

#[test]
fn without_an_attacker_clipping_keeps_the_admm_fixed_point() {
    let cfg = StrategyConfig::CoVla(CoVlaConfig { rho: 1.0, ..Default::default() });
    let p = QuadraticProblem::random(N, D, 7, true);
    let x_star = p.minimizer(&p.uniform_weights()).unwrap();
    let plain = dist(&run(&cfg, RobustRule::None, false, 400), &x_star);
    let clipped = dist(&run(&cfg, RobustRule::Clip { radius: 1e3 }, false, 400), &x_star);
    assert!(plain < 1e-6 && clipped < 1e-6, "plain {plain:e}, clipped {clipped:e}");
    // The estimate rules converge to their own robust stationary point (where the median or
    // trimmed mean of the client gradients vanishes), not to x*: on these heterogeneous
    // clients it lies well away from x*.
    for rule in [RobustRule::TrimmedMean { beta: 0.1 }, RobustRule::Median] {
        let a = run(&cfg, rule, false, 400);
        let b = run(&cfg, rule, false, 800);
        let d = dist(&a, &x_star);
        println!("co_vla + {} without attack: relative distance {d:.3e} to x*", rule.name());
        assert!(d.is_finite() && d > 1e-2, "{}: {d:e}", rule.name());
        assert!(dist(&a, &b) < 1e-6, "{}: not at a fixed point after 400 rounds", rule.name());
    }
}

#[test]
fn rules_validate_and_refuse_what_they_cannot_do() {
    assert!(RobustRule::Clip { radius: 0.0 }.validate().is_err());
    assert!(RobustRule::TrimmedMean { beta: 0.5 }.validate().is_err());
}

/// Krum with fewer than f + 3 uploads cannot choose (a deployment's round where clients missed
/// the deadline): the round falls back to the coordinate-wise median and says so, instead of
/// ending the run; the median of two is their mean. Before, such a round was an error, which
/// ended `covla server`.
#[test]
fn rounds_with_too_few_uploads_fall_back_instead_of_failing() {
    let cfg = StrategyConfig::FedAvg { persist_optimizer: false };
    let p = QuadraticProblem::random(3, 4, 1, true);
    let infos: Vec<ClientInfo> = (0..3).map(|_| ClientInfo { num_samples: 100 }).collect();
    let run = |rule: RobustRule, who: &[usize]| {
        let server =
            RobustServer::wrap(cfg.server(&p.init(DType::F64), &infos).unwrap(), rule).unwrap();
        let clients = (0..3).map(|i| cfg.client(i).unwrap()).collect();
        let mut fed =
            Federation { server, clients, trainers: p.trainers(LocalSolver::Exact, DType::F64) };
        let report = fed.round(who, 1).unwrap();
        (fed.server.global().to_flat_f64(), report.metrics)
    };
    let (krum, m) = run(RobustRule::Krum { byzantine: 1 }, &[0, 1, 2]);
    assert_eq!(m["robust_fallback_median"], 1.0, "{m:?}");
    let (median, m) = run(RobustRule::Median, &[0, 1, 2]);
    assert_eq!(m["robust_fallback_median"], 0.0, "{m:?}");
    assert_eq!(krum, median);
    let (two, _) = run(RobustRule::Median, &[0, 2]);
    let (mean, _) = run(RobustRule::None, &[0, 2]);
    assert!(dist(&two, &mean) < 1e-12, "the median of two is their mean");
    let (one, _) = run(RobustRule::Krum { byzantine: 2 }, &[1]);
    assert!(one.iter().all(|x| x.is_finite()));
}
