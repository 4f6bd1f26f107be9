//! Client-level DP on the convex problems and on hand-made uploads: without noise and with a
//! clip above the duals Co-VLA keeps its exact optimum; a clip below them moves the fixed
//! point by the amounts printed here; the noise has the stated spread, is seeded, and a
//! round past the ε budget is refused without changing anything.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;

use covla_fed::admm::CoVlaConfig;
use covla_fed::convex::{LocalSolver, QuadraticProblem, global_vector, relative_distance};
use covla_fed::privacy::{DpConfig, DpServer};
use covla_fed::sim::Federation;
use covla_fed::{ClientInfo, DType, Data, ParamSet, Role, ServerStrategy, StrategyConfig, Upload};

const N: usize = 10;
const D: usize = 20;

fn dp(clip_norm: f64, noise_multiplier: f64) -> DpConfig {
    DpConfig { clip_norm, noise_multiplier, delta: 1e-5, max_epsilon: None, seed: 3 }
}

/// z after `rounds` rounds of Co-VLA (ρ = 1) behind `dp`, and the last round's mean
/// ‖s_i − z‖.
fn co_vla(dp: DpConfig, rounds: usize) -> (Vec<f64>, f64) {
    let cfg = StrategyConfig::CoVla(CoVlaConfig { rho: 1.0, ..Default::default() });
    let p = QuadraticProblem::random(N, D, 7, true);
    let trainers = p.trainers(LocalSolver::Exact, DType::F64);
    let infos: Vec<ClientInfo> = p.samples.iter().map(|&s| ClientInfo { num_samples: s }).collect();
    let server =
        Box::new(DpServer::new(cfg.server(&p.init(DType::F64), &infos).unwrap(), dp, 1.0).unwrap());
    let clients = (0..N).map(|i| cfg.client(i).unwrap()).collect();
    let mut fed = Federation { server, clients, trainers };
    let mut norm = 0.0;
    for _ in 0..rounds {
        norm = fed.full_round(1).unwrap().metrics["dp_mean_update_norm"];
    }
    (global_vector(&fed).unwrap(), norm)
}

fn x_star() -> Vec<f64> {
    let p = QuadraticProblem::random(N, D, 7, true);
    p.minimizer(&p.uniform_weights()).unwrap()
}

fn dist(z: &[f64], target: &[f64]) -> f64 {
    let mut p = ParamSet::new();
    p.insert("x", vec![z.len()], Role::Full, Data::F64(z.to_vec())).unwrap();
    relative_distance(&p, target).unwrap()
}

#[test]
fn a_clip_above_the_duals_keeps_the_admm_optimum_and_one_below_moves_it() {
    let target = x_star();
    let (z, dual_norm) = co_vla(dp(1e3, 0.0), 400);
    let d = dist(&z, &target);
    println!("clip 1e3, no noise: relative distance {d:.3e} to x*, mean |s_i - z| {dual_norm:.4}");
    assert!(d < 1e-6, "{d:e}");
    // At the fixed point s_i − z is the scaled dual u_i; clipping below its size biases z.
    for frac in [0.5, 0.1] {
        let c = frac * dual_norm;
        let (a, _) = co_vla(dp(c, 0.0), 400);
        let (b, _) = co_vla(dp(c, 0.0), 800);
        let moved = dist(&a, &target);
        println!("clip {c:.4} ({frac} x the duals): relative distance {moved:.3e} to x*");
        assert!(moved > 1e-3 && moved.is_finite(), "{frac}: {moved:e}");
        assert!(dist(&a, &b) < 1e-6, "{frac}: no fixed point after 400 rounds");
    }
    // With noise (clip just above the duals) the iterate wanders around x* at a distance
    // that grows with σC/N.
    let c = 1.5 * dual_norm;
    let mut last = 0.0;
    for sigma in [0.01, 0.1, 1.0] {
        let (z, _) = co_vla(dp(c, sigma), 200);
        let d = dist(&z, &target);
        let eps = covla_fed::privacy::Accountant::new(1.0, sigma).epsilon(200, 1e-5);
        println!("clip {c:.2}, sigma {sigma}: relative distance {d:.3e} to x*, epsilon {eps:.3e}");
        assert!(d > last && d.is_finite(), "sigma {sigma}: {d:e}");
        last = d;
    }
}

/// A FedAvg server over `n` clients of a `dim`-vector at zero, behind `dp`.
fn fedavg_dp(n: usize, dim: usize, dp: DpConfig) -> DpServer {
    let mut init = ParamSet::new();
    init.insert("x", vec![dim], Role::Full, Data::F32(vec![0.0; dim])).unwrap();
    let infos = vec![ClientInfo { num_samples: 1000 }; n];
    let server = StrategyConfig::FedAvg { persist_optimizer: false }.server(&init, &infos).unwrap();
    DpServer::new(server, dp, 1.0).unwrap()
}

fn upload(round: u64, values: Vec<f32>, samples: u64) -> Upload {
    let mut p = ParamSet::new();
    let n = values.len();
    p.insert("x", vec![n], Role::Full, Data::F32(values)).unwrap();
    Upload { round, params: p, num_samples: samples, metrics: BTreeMap::new() }
}

fn values(p: &ParamSet) -> Vec<f64> {
    p.iter().flat_map(|(_, t)| t.data().to_f64_vec()).collect()
}

#[test]
fn the_noise_has_the_stated_spread_and_the_seed_fixes_it() {
    let (n, dim, sigma, c) = (10usize, 200_000usize, 1.5, 2.0);
    let round = |seed: u64| {
        let mut s = fedavg_dp(n, dim, DpConfig { seed, ..dp(c, sigma) });
        let ups = (0..n).map(|i| (i, upload(0, vec![0.0; dim], 100))).collect();
        let r = s.aggregate(ups).unwrap();
        (values(&s.global()), r.metrics["dp_epsilon"])
    };
    let (g, eps) = round(3);
    let mean = g.iter().sum::<f64>() / dim as f64;
    let sd = (g.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / dim as f64).sqrt();
    // The mean of n uploads carries the sum's N(0, σ²C²) divided by n.
    let want = sigma * c / n as f64;
    println!("noise sd {sd:.5} (stated {want:.5}), mean {mean:.2e}, epsilon {eps:.3}");
    assert!((sd / want - 1.0).abs() < 0.02, "{sd} vs {want}");
    assert!(mean.abs() < 5.0 * want / (dim as f64).sqrt());
    assert_eq!(round(3).0, g);
    assert_ne!(round(4).0, g);
    assert!(eps > 0.0 && eps.is_finite());
}

#[test]
fn clipping_bounds_each_client_and_weights_are_equal() {
    let mut s = fedavg_dp(2, 4, dp(1.0, 0.0));
    // Client 0 moves by 10 in one coordinate with 9x the samples; client 1 stays at zero.
    let ups =
        vec![(0, upload(0, vec![10.0, 0.0, 0.0, 0.0], 900)), (1, upload(0, vec![0.0; 4], 100))];
    let r = s.aggregate(ups).unwrap();
    // Clipped to norm 1, then the plain mean of two: 0.5 (the sample-weighted mean would give 9).
    assert_eq!(values(&s.global()), vec![0.5, 0.0, 0.0, 0.0]);
    assert_eq!(r.metrics["dp_clipped_fraction"], 0.5);
}

#[test]
fn a_round_past_the_budget_is_refused_and_changes_nothing() {
    let cfg = DpConfig { max_epsilon: Some(2.0), ..dp(1.0, 1.0) };
    let mut s = fedavg_dp(3, 4, cfg);
    // σ = 1 with everyone taking part: one round already costs ε > 2 at δ = 1e-5.
    assert!(s.epsilon(1) > 2.0);
    let before = s.state().unwrap();
    let ups = (0..3).map(|i| (i, upload(0, vec![1.0; 4], 100))).collect();
    let e = s.aggregate(ups).unwrap_err().to_string();
    assert!(e.contains("privacy budget") && e.contains("max_epsilon 2"), "{e}");
    assert_eq!(s.state().unwrap(), before);
    // A hostile upload is refused before any clipping.
    let mut s = fedavg_dp(2, 4, dp(1.0, 1.0));
    let bad = vec![(0, upload(0, vec![f32::NAN; 4], 100)), (1, upload(0, vec![0.0; 4], 100))];
    assert!(s.aggregate(bad).is_err());
}

/// The accountant against an independent implementation: Google's `dp-accounting` (its
/// `RdpAccountant` over `PoissonSampledDpEvent(q, GaussianDpEvent(σ))`, the same integer orders
/// 2..=256), for 96 settings of q, σ, rounds and δ, computed by
/// `scripts/dp_reference/accountant_reference.py` (run by hand, never in CI) and stored in the
/// fixture. Both use Mironov et al.'s integer-order sum and Balle et al.'s conversion, so they
/// agree to rounding (6.4e-13 at worst when the fixture was made); a wrong binomial, a wrong
/// sign in the conversion or a missing order shows as a difference of 1e-3 or more.
#[test]
fn the_accountant_matches_google_dp_accounting() {
    let text = include_str!("fixtures/dp_accounting_reference.json");
    let doc: serde_json::Value = serde_json::from_str(text).unwrap();
    assert_eq!(doc["orders"], "2..=256", "the reference must use covla's orders");
    let cases = doc["cases"].as_array().unwrap();
    assert!(cases.len() >= 90, "{} cases", cases.len());
    let mut worst = (0.0f64, String::new());
    let mut sampled = 0;
    for c in cases {
        let f = |k: &str| c[k].as_f64().unwrap();
        let (q, sigma, delta, want) = (f("q"), f("sigma"), f("delta"), f("epsilon"));
        let rounds = c["rounds"].as_u64().unwrap();
        sampled += usize::from(q < 1.0);
        let got = covla_fed::privacy::Accountant::new(q, sigma).epsilon(rounds, delta);
        let rel = (got - want).abs() / want.abs().max(1e-300);
        if rel > worst.0 {
            worst = (rel, format!("q {q} σ {sigma} rounds {rounds} δ {delta}: {got} vs {want}"));
        }
    }
    assert!(sampled >= 70, "the q < 1 branch must be most of the reference ({sampled})");
    assert!(worst.0 < 1e-9, "worst relative difference {:.3e} at {}", worst.0, worst.1);
}

/// A deployment draws central DP's noise from the OS, so a site that knows the config (every
/// site does) cannot regenerate the noise and subtract it from the broadcast: the same run
/// twice gives two different models, and neither is the seeded run's. The seeded source, for
/// `covla simulate`, repeats bit for bit.
#[test]
fn os_noise_cannot_be_reproduced_from_the_config_and_seeded_noise_repeats() {
    use covla_fed::privacy::NoiseSource;
    let run = |noise: NoiseSource| {
        let cfg = StrategyConfig::CoVla(CoVlaConfig { rho: 1.0, ..Default::default() });
        let p = QuadraticProblem::random(N, D, 7, true);
        let infos: Vec<ClientInfo> =
            p.samples.iter().map(|&s| ClientInfo { num_samples: s }).collect();
        let inner = cfg.server(&p.init(DType::F64), &infos).unwrap();
        let server = Box::new(DpServer::new(inner, dp(1.0, 0.5), 1.0).unwrap().with_noise(noise));
        let clients = (0..N).map(|i| cfg.client(i).unwrap()).collect();
        let mut fed =
            Federation { server, clients, trainers: p.trainers(LocalSolver::Exact, DType::F64) };
        for _ in 0..3 {
            fed.full_round(1).unwrap();
        }
        global_vector(&fed).unwrap()
    };
    let (seeded_a, seeded_b) = (run(NoiseSource::Seeded), run(NoiseSource::Seeded));
    assert_eq!(seeded_a, seeded_b, "the simulation's noise must repeat");
    let (os_a, os_b) = (run(NoiseSource::Os), run(NoiseSource::Os));
    assert_ne!(os_a, os_b, "two deployed runs drew the same noise");
    assert_ne!(os_a, seeded_a, "the deployed noise is the config's seeded stream");
    // Still noise of the stated size: as far from the noiseless run as the seeded one.
    let (clean, _) = co_vla(dp(1.0, 0.0), 3);
    let (d_os, d_seeded) = (dist(&os_a, &clean), dist(&seeded_a, &clean));
    assert!(d_os > 0.2 * d_seeded && d_os < 5.0 * d_seeded, "{d_os} vs {d_seeded}");
}
