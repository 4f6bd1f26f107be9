//! FLoRA's stacking, FlexLoRA's SVD redistribution and SoRA's gate threshold and pruning.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::needless_range_loop)] // test helpers outside #[test] fns; index loops mirror the formulas

use std::collections::BTreeMap;

use covla_fed::admm::{AdmmMode, CoVlaConfig, CoVlaServer, soft_threshold};
use covla_fed::linalg::Mat;
use covla_fed::lora::{FlexLoraServer, FloraServer, LoraStrategyConfig, modules, prune, stack};
use covla_fed::{ClientInfo, Data, ParamSet, Role, ServerStrategy, Upload};
use proptest::prelude::*;
use rand::{Rng, SeedableRng, rngs::StdRng};

fn rand_mat(rows: usize, cols: usize, rng: &mut StdRng) -> Mat {
    Mat::from_vec(rows, cols, (0..rows * cols).map(|_| rng.random_range(-1.0..1.0)).collect())
        .unwrap()
}

fn adapter(key: &str, a: &Mat, b: &Mat, gate: Option<&[f64]>) -> ParamSet {
    let mut p = ParamSet::new();
    p.insert(
        format!("{key}.lora_A.weight"),
        vec![a.rows, a.cols],
        Role::LoraA,
        Data::F64(a.data.clone()),
    )
    .unwrap();
    p.insert(
        format!("{key}.lora_B.weight"),
        vec![b.rows, b.cols],
        Role::LoraB,
        Data::F64(b.data.clone()),
    )
    .unwrap();
    if let Some(g) = gate {
        p.insert(format!("{key}.lora_gate"), vec![g.len()], Role::SoraGate, Data::F64(g.to_vec()))
            .unwrap();
    }
    p
}

fn upload(params: ParamSet, n: u64) -> Upload {
    Upload { round: 0, params, num_samples: n, metrics: BTreeMap::new() }
}

fn weighted_sum_of_products(f: &[(Mat, Mat, f64)]) -> Mat {
    let (m, n) = (f[0].1.rows, f[0].0.cols);
    f.iter().fold(Mat::zeros(m, n), |acc, (a, b, w)| acc.add_scaled(*w, &b.matmul(a).unwrap()))
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn flora_stack_equals_weighted_sum_of_products(
        seed in 0u64..1000, m in 1usize..9, n in 1usize..9, ranks in prop::collection::vec(1usize..5, 1..5)
    ) {
        let mut rng = StdRng::seed_from_u64(seed);
        let f: Vec<(Mat, Mat, f64)> = ranks.iter().map(|&r| (rand_mat(r, n, &mut rng), rand_mat(m, r, &mut rng), rng.random_range(0.0..2.0))).collect();
        let (a, b) = stack(&f).unwrap();
        prop_assert_eq!(a.rows, ranks.iter().sum::<usize>());
        let diff = b.matmul(&a).unwrap().add_scaled(-1.0, &weighted_sum_of_products(&f)).frobenius();
        prop_assert!(diff < 1e-12, "diff {}", diff);
    }

    #[test]
    fn soft_threshold_zeroes_exactly_inside(v in -10.0f64..10.0, tau in 0.0f64..5.0) {
        let s = soft_threshold(v, tau);
        if v.abs() <= tau { prop_assert_eq!(s, 0.0); } else {
            prop_assert_eq!(s.signum(), v.signum());
            prop_assert!((s.abs() - (v.abs() - tau)).abs() < 1e-12);
        }
    }

    #[test]
    fn pruning_preserves_the_gated_product(seed in 0u64..1000, r in 1usize..7, m in 1usize..6, n in 1usize..6) {
        let mut rng = StdRng::seed_from_u64(seed);
        let a = rand_mat(r, n, &mut rng);
        let b = rand_mat(m, r, &mut rng);
        let g: Vec<f64> = (0..r).map(|_| if rng.random_bool(0.5) { 0.0 } else { rng.random_range(-2.0..2.0) }).collect();
        let p = adapter("l", &a, &b, Some(&g));
        let pruned = prune(&p).unwrap();
        let kept = g.iter().filter(|x| **x != 0.0).count();
        prop_assert_eq!(pruned.ranks["l"], kept);
        let mods = modules(&pruned.params).unwrap();
        prop_assert_eq!(mods[0].rank, kept);
        prop_assert!(!mods[0].gated);
        let mut bg = b.clone();
        for row in 0..m { for j in 0..r { bg.set(row, j, b.at(row, j) * g[j]); } }
        let want = bg.matmul(&a).unwrap();
        let a2 = Mat::from_vec(kept, n, pruned.params.get("l.lora_A.weight").unwrap().to_f64_vec()).unwrap();
        let b2 = Mat::from_vec(m, kept, pruned.params.get("l.lora_B.weight").unwrap().to_f64_vec()).unwrap();
        let got = if kept == 0 { Mat::zeros(m, n) } else { b2.matmul(&a2).unwrap() };
        prop_assert!(got.add_scaled(-1.0, &want).frobenius() < 1e-12);
        prop_assert_eq!(pruned.numel_after, kept * (m + n));
    }
}

#[test]
fn flora_merges_the_weighted_products_into_the_base() {
    let mut rng = StdRng::seed_from_u64(1);
    let (m, n, alpha) = (5, 4, 8.0);
    let ranks = [2usize, 3, 1];
    let w0 = rand_mat(m, n, &mut rng);
    let mut init = adapter("layer", &rand_mat(3, n, &mut rng), &Mat::zeros(m, 3), None);
    init.insert("layer.weight", vec![m, n], Role::Frozen, Data::F64(w0.data.clone())).unwrap();
    init.insert("head", vec![2], Role::Full, Data::F64(vec![0.0, 0.0])).unwrap();
    let clients: Vec<ClientInfo> =
        [10u64, 30, 60].iter().map(|&n| ClientInfo { num_samples: n }).collect();
    let cfg = LoraStrategyConfig { lora_alpha: alpha, ranks: ranks.to_vec(), seed: 0 };
    let mut server = FloraServer::new(cfg, &init, clients).unwrap();
    let bc = server.broadcast(1).unwrap();
    assert!(
        bc.params.get("layer.weight").is_some() && bc.params.get("layer.lora_A.weight").is_none()
    );
    let mut ups = Vec::new();
    let mut factors = Vec::new();
    for (i, &r) in ranks.iter().enumerate() {
        let (a, b) = (rand_mat(r, n, &mut rng), rand_mat(m, r, &mut rng));
        let mut p = adapter("layer", &a, &b, None);
        p.insert("head", vec![2], Role::Full, Data::F64(vec![i as f64, 1.0])).unwrap();
        let ns = [10.0, 30.0, 60.0][i];
        factors.push((a, b, ns / 100.0 * alpha / r as f64));
        ups.push((i, upload(p, ns as u64)));
    }
    let report = server.aggregate(ups).unwrap();
    assert_eq!(report.metrics["stacked_rank"], 6.0);
    let merged =
        Mat::from_vec(m, n, server.global().get("layer.weight").unwrap().to_f64_vec()).unwrap();
    let want = w0.add_scaled(1.0, &weighted_sum_of_products(&factors));
    assert!(merged.add_scaled(-1.0, &want).frobenius() < 1e-12);
    let head = server.global().get("head").unwrap().to_f64_vec();
    assert!((head[0] - (0.3 + 1.2)).abs() < 1e-12 && (head[1] - 1.0).abs() < 1e-12, "{head:?}");
}

#[test]
fn flexlora_gives_each_client_the_best_rank_r_approximation() {
    let mut rng = StdRng::seed_from_u64(2);
    let (m, n, alpha) = (7, 6, 16.0);
    let ranks = vec![4usize, 2, 3];
    let init = adapter("l", &rand_mat(4, n, &mut rng), &Mat::zeros(m, 4), None);
    let clients: Vec<ClientInfo> =
        [1u64, 1, 2].iter().map(|&n| ClientInfo { num_samples: n }).collect();
    let cfg = LoraStrategyConfig { lora_alpha: alpha, ranks: ranks.clone(), seed: 0 };
    let mut server = FlexLoraServer::new(cfg, &init, clients).unwrap();
    // Round 0 hands out the initial adapter cut to each rank.
    let b0 = server.broadcast(1).unwrap();
    assert_eq!(b0.params.get("l.lora_A.weight").unwrap().shape(), &[2, n]);
    let mut ups = Vec::new();
    let mut factors = Vec::new();
    for (i, &r) in ranks.iter().enumerate() {
        let (a, b) = (rand_mat(r, n, &mut rng), rand_mat(m, r, &mut rng));
        let p = [0.25, 0.25, 0.5][i];
        factors.push((a.clone(), b.clone(), p * alpha / r as f64));
        ups.push((i, upload(adapter("l", &a, &b, None), [1, 1, 2][i])));
    }
    server.aggregate(ups).unwrap();
    let wg = weighted_sum_of_products(&factors);
    assert!(server.dense().unwrap()[0].add_scaled(-1.0, &wg).frobenius() < 1e-12);
    let sv = wg.svd().unwrap().s;
    for (client, &r) in ranks.iter().enumerate() {
        let bc = server.broadcast(client).unwrap();
        let a =
            Mat::from_vec(r, n, bc.params.get("l.lora_A.weight").unwrap().to_f64_vec()).unwrap();
        let b =
            Mat::from_vec(m, r, bc.params.get("l.lora_B.weight").unwrap().to_f64_vec()).unwrap();
        let approx = b.matmul(&a).unwrap().add_scaled(0.0, &wg);
        let approx =
            Mat { data: approx.data.iter().map(|x| x * alpha / r as f64).collect(), ..approx };
        let resid = approx.add_scaled(-1.0, &wg).frobenius().powi(2);
        let tail: f64 = sv[r..].iter().map(|s| s * s).sum();
        assert!(
            (resid - tail).abs() < 1e-9 * (1.0 + tail),
            "rank {r}: residual {resid} vs tail {tail}"
        );
    }
}

#[test]
fn sora_server_thresholds_gates_by_lambda_over_n_rho() {
    let (n_clients, rho, lambda) = (4usize, 0.5, 0.6);
    let tau = lambda / (n_clients as f64 * rho);
    let a = Mat::zeros(3, 2);
    let b = Mat::zeros(2, 3);
    let init = adapter("l", &a, &b, Some(&[0.0, 0.0, 0.0]));
    let cfg = CoVlaConfig { rho, gate_lambda: lambda, mode: AdmmMode::Sora, ..Default::default() };
    let clients = vec![ClientInfo { num_samples: 1 }; n_clients];
    let mut server = CoVlaServer::new(cfg, init.clone(), clients).unwrap();
    // Client gate contributions whose means are 0.2 (inside τ = 0.3), 0.3 (on the edge), -1.0.
    let gates = [[0.1, 0.3, -1.0], [0.3, 0.3, -1.0], [0.2, 0.3, -1.0], [0.2, 0.3, -1.0]];
    let ups = gates
        .iter()
        .enumerate()
        .map(|(i, g)| (i, upload(adapter("l", &a, &b, Some(g)), 1)))
        .collect();
    let report = server.aggregate(ups).unwrap();
    let z = server.global().get("l.lora_gate").unwrap().to_f64_vec();
    assert_eq!(z[0], 0.0);
    assert_eq!(z[1], 0.0);
    assert!((z[2] - (-1.0 + tau)).abs() < 1e-12, "{z:?}");
    assert_eq!(report.metrics["gates_zero"], 2.0);
    // The mode needs gates to exist.
    let no_gates = adapter("l", &a, &b, None);
    let err = CoVlaServer::new(cfg, no_gates, vec![ClientInfo { num_samples: 1 }]).unwrap_err();
    assert!(err.to_string().contains("SoRA gates"), "{err}");
}

/// A strategy that calls its broadcast shared must give every client the same message (the
/// runtime then encodes it once for all of them); FlexLoRA's per-rank factors and Co-VLA's
/// sample-weighted loss scale over unequal clients are not shared.
#[test]
fn shared_broadcasts_are_the_same_message_for_every_client() {
    let mut rng = StdRng::seed_from_u64(3);
    let n = 4;
    let mut init = adapter("l", &rand_mat(2, n, &mut rng), &Mat::zeros(5, 2), None);
    init.insert("head", vec![2], Role::Full, Data::F64(vec![0.5, -1.0])).unwrap();
    init.insert("l.weight", vec![5, n], Role::Frozen, Data::F64(rand_mat(5, n, &mut rng).data))
        .unwrap();
    let unequal: Vec<ClientInfo> =
        [10u64, 30, 60].iter().map(|&n| ClientInfo { num_samples: n }).collect();
    let equal = vec![ClientInfo { num_samples: 7 }; 3];
    let lora = LoraStrategyConfig { lora_alpha: 8.0, ranks: vec![2, 1, 2], seed: 0 };
    let weighted = CoVlaConfig { sample_weighted: true, ..CoVlaConfig::default() };
    let servers: Vec<(&str, Box<dyn ServerStrategy>, bool)> = vec![
        (
            "co_vla",
            Box::new(
                CoVlaServer::new(CoVlaConfig::default(), init.clone(), unequal.clone()).unwrap(),
            ),
            true,
        ),
        (
            "co_vla weighted, equal",
            Box::new(CoVlaServer::new(weighted, init.clone(), equal).unwrap()),
            true,
        ),
        (
            "co_vla weighted, unequal",
            Box::new(CoVlaServer::new(weighted, init.clone(), unequal.clone()).unwrap()),
            false,
        ),
        ("flora", Box::new(FloraServer::new(lora.clone(), &init, unequal.clone()).unwrap()), true),
        ("flexlora", Box::new(FlexLoraServer::new(lora, &init, unequal.clone()).unwrap()), false),
    ];
    for (name, server, shared) in servers {
        assert_eq!(server.broadcast_is_shared(), shared, "{name}");
        let all: Vec<_> = (0..3).map(|i| server.broadcast(i).unwrap()).collect();
        let same =
            all.iter().all(|b| b.params == all[0].params && b.loss_scale == all[0].loss_scale);
        assert_eq!(same, shared, "{name}: broadcasts {}", if same { "equal" } else { "differ" });
    }
}

/// FlexLoRA aggregated from the exact weighted mean of its clients' dense products (what
/// secure aggregation reveals) is FlexLoRA aggregated from their factors; a "mean" that
/// differs between survivors, or has another layout, is refused before anything changes.
#[test]
fn flexlora_from_the_mean_of_its_products_equals_flexlora_from_factors() {
    use covla_fed::SecureSum;
    let mut rng = StdRng::seed_from_u64(5);
    let (m, n, alpha) = (5, 4, 8.0);
    let ranks = vec![3usize, 1, 2];
    let init = adapter("l", &rand_mat(3, n, &mut rng), &Mat::zeros(m, 3), None);
    let clients: Vec<ClientInfo> =
        [3u64, 1, 2].iter().map(|&n| ClientInfo { num_samples: n }).collect();
    let cfg = LoraStrategyConfig { lora_alpha: alpha, ranks: ranks.clone(), seed: 0 };
    let ups: Vec<(usize, Upload)> = ranks
        .iter()
        .enumerate()
        .map(|(i, &r)| {
            let p = adapter("l", &rand_mat(r, n, &mut rng), &rand_mat(m, r, &mut rng), None);
            (i, upload(p, [3, 1, 2][i]))
        })
        .collect();
    let mut plain = FlexLoraServer::new(cfg.clone(), &init, clients.clone()).unwrap();
    plain.aggregate(ups.clone()).unwrap();
    let mut summed = FlexLoraServer::new(cfg, &init, clients).unwrap();
    let form = summed.secure_sum();
    let reference = form.reference(&summed.global()).unwrap();
    assert!(reference.to_flat_f64().iter().all(|v| *v == 0.0), "products start from zero");
    let mut mean = vec![0.0; reference.numel()];
    for (i, u) in &ups {
        for (a, v) in
            mean.iter_mut().zip(form.flat_summand(&u.params, &reference.spec(), *i).unwrap())
        {
            *a += v * u.num_samples as f64 / 6.0;
        }
    }
    let mean = reference.with_flat_f64(&mean).unwrap();
    let as_upload = |i: usize, p: &ParamSet| (i, upload(p.clone(), 1));
    // Another layout (the factors themselves), or two different means, are refused.
    assert!(summed.aggregate_summed(vec![as_upload(0, &ups[0].1.params)]).is_err());
    let other = reference.with_flat_f64(&vec![0.5; reference.numel()]).unwrap();
    let e = summed.aggregate_summed(vec![as_upload(0, &mean), as_upload(1, &other)]).unwrap_err();
    assert!(e.to_string().contains("one mean"), "{e}");
    assert_eq!(summed.round(), 0, "a refused round changes nothing");
    summed.aggregate_summed((0..3).map(|i| as_upload(i, &mean)).collect()).unwrap();
    let d = plain.dense().unwrap()[0].add_scaled(-1.0, &summed.dense().unwrap()[0]).frobenius();
    assert!(d < 1e-12, "{d}");
    for c in 0..3 {
        let (a, b) = (plain.broadcast(c).unwrap().params, summed.broadcast(c).unwrap().params);
        let worst = a
            .to_flat_f64()
            .iter()
            .zip(b.to_flat_f64())
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-9, "client {c}: {worst}");
    }
    assert_eq!(SecureSum::Difference.reference(&init).unwrap(), init);
}
