//! Secure aggregation end to end in one process: the sum is exact to the stated quantisation
//! error, a masked upload looks uniform and uncorrelated with its plaintext, up to n − t
//! dropouts are recovered, more fail cleanly and a retried round succeeds.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;

use covla_secagg::{Client, FixedPoint, SecAggError, Server, Unmasking};

/// Deterministic test entropy (a real client draws it from the OS).
fn entropy(id: usize, round: u64) -> [u8; 96] {
    let mut e = [0u8; 96];
    let mut x = 0x9E37_79B9_7F4A_7C15u64 ^ ((id as u64) << 32) ^ round;
    for b in e.iter_mut() {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        *b = (x >> 24) as u8;
    }
    e
}

fn inputs(n: usize, d: usize) -> Vec<Vec<f32>> {
    (0..n)
        .map(|i| {
            // Scaled off the 2^-24 grid so that encoding rounds.
            (0..d)
                .map(|k| ((((i * 7919 + k * 104_729) % 2001) as f32 / 1000.0) - 1.0) * 0.731)
                .collect()
        })
        .collect()
}

/// One round: clients in `drop_before_upload` vanish after sharing; `answering` (default:
/// every survivor) answer the unmasking.
fn run_protocol(
    xs: &[Vec<f32>],
    t: usize,
    r: u64,
    fp: &FixedPoint,
    drop_before_upload: &[usize],
    answering: Option<&[usize]>,
) -> (Result<Vec<f64>, SecAggError>, BTreeMap<usize, Vec<u32>>) {
    let n = xs.len();
    let mut clients: Vec<Client> =
        (0..n).map(|i| Client::new(i, n, t, r, &entropy(i, r)).unwrap()).collect();
    let keys: BTreeMap<_, _> =
        clients.iter().enumerate().map(|(i, c)| (i, c.advertise())).collect();
    let mut relay = Vec::new();
    for c in &mut clients {
        relay.extend(c.share(&keys).unwrap());
    }
    for c in &mut clients {
        c.receive(&relay).unwrap();
    }
    let survivors: Vec<usize> = (0..n).filter(|i| !drop_before_upload.contains(i)).collect();
    let masked: BTreeMap<usize, Vec<u32>> =
        survivors.iter().map(|&i| (i, clients[i].masked_input(&xs[i], fp).unwrap())).collect();
    let who = answering.map_or_else(|| survivors.clone(), <[usize]>::to_vec);
    let answers: BTreeMap<usize, Unmasking> =
        who.iter().map(|&j| (j, clients[j].unmask(&survivors))).collect();
    let server = Server::new(t, r, keys).unwrap();
    (server.aggregate(&masked, &answers, fp), masked)
}

/// [`run_protocol`] with the encoding for the inputs' clients and range 1.
/// The decoded sum (or why not), the masked uploads, the encoding.
type Outcome = (Result<Vec<f64>, SecAggError>, BTreeMap<usize, Vec<u32>>, FixedPoint);

fn round(
    xs: &[Vec<f32>],
    t: usize,
    r: u64,
    drop_before_upload: &[usize],
    answering: Option<&[usize]>,
) -> Outcome {
    let fp = FixedPoint::for_clients(xs.len(), 1.0).unwrap();
    let (sum, masked) = run_protocol(xs, t, r, &fp, drop_before_upload, answering);
    (sum, masked, fp)
}

fn plain_sum(xs: &[Vec<f32>], who: &[usize]) -> Vec<f64> {
    let d = xs[0].len();
    (0..d).map(|k| who.iter().map(|&i| f64::from(xs[i][k])).sum()).collect()
}

#[test]
fn the_sum_is_exact_to_the_stated_quantisation_error() {
    let xs = inputs(5, 1000);
    let (sum, _, fp) = round(&xs, 3, 1, &[], None);
    let sum = sum.unwrap();
    let want = plain_sum(&xs, &[0, 1, 2, 3, 4]);
    let worst = sum.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    println!(
        "5 clients, {} fractional bits: worst error {worst:.3e} (bound {:.3e})",
        fp.bits,
        5.0 * fp.step_error()
    );
    assert!(worst <= 5.0 * fp.step_error(), "{worst}");
}

#[test]
fn a_masked_upload_is_uniform_and_uncorrelated_with_its_plaintext() {
    let d = 100_000;
    let xs = inputs(4, d);
    let (_, masked, fp) = round(&xs, 2, 9, &[], None);
    let y: Vec<f64> = masked[&0].iter().map(|&v| f64::from(v) / 2f64.powi(32)).collect();
    let x: Vec<f64> = xs[0].iter().map(|&v| fp.decode(fp_encode(&fp, v))).collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (my, mx) = (mean(&y), mean(&x));
    let cov: f64 = y.iter().zip(&x).map(|(a, b)| (a - my) * (b - mx)).sum::<f64>();
    let vy: f64 = y.iter().map(|a| (a - my) * (a - my)).sum();
    let vx: f64 = x.iter().map(|b| (b - mx) * (b - mx)).sum();
    let corr = cov / (vy * vx).sqrt();
    // Uniform on [0, 1): mean 1/2, variance 1/12; correlation at the 1/sqrt(d) noise floor.
    println!(
        "masked upload: mean {my:.4}, variance {:.5}, correlation with the plaintext {corr:.2e}",
        vy / d as f64
    );
    assert!((my - 0.5).abs() < 0.005 && (vy / d as f64 - 1.0 / 12.0).abs() < 0.002);
    assert!(corr.abs() < 4.0 / (d as f64).sqrt(), "{corr}");
    // Bit balance of the raw words.
    let ones: u64 = masked[&0].iter().map(|v| u64::from(v.count_ones())).sum();
    let frac = ones as f64 / (32.0 * d as f64);
    assert!((frac - 0.5).abs() < 0.001, "{frac}");
}

/// What a client encodes, through the public decode (the encoding is private to the crate).
fn fp_encode(fp: &FixedPoint, v: f32) -> u32 {
    let s = 2f64.powi(fp.bits as i32);
    ((f64::from(v.clamp(-fp.range, fp.range)) * s).round() as i64) as i32 as u32
}

#[test]
fn up_to_n_minus_t_dropouts_are_recovered() {
    let xs = inputs(6, 200);
    for dropped in [vec![5], vec![0, 3], vec![1, 2, 4]] {
        let (sum, _, fp) = round(&xs, 3, 2, &dropped, None);
        let survivors: Vec<usize> = (0..6).filter(|i| !dropped.contains(i)).collect();
        let want = plain_sum(&xs, &survivors);
        let worst = sum.unwrap().iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(worst <= 6.0 * fp.step_error(), "dropped {dropped:?}: {worst}");
    }
}

#[test]
fn below_the_threshold_the_round_fails_cleanly_and_a_retry_succeeds() {
    let xs = inputs(6, 50);
    // Four dropouts leave two survivors for a threshold of three.
    let (sum, _, _) = round(&xs, 3, 3, &[0, 1, 2, 3], None);
    match sum {
        Err(SecAggError::BelowThreshold { got: 2, threshold: 3 }) => {}
        other => panic!("expected a below-threshold error, got {other:?}"),
    }
    // Survivors that do not all answer the unmasking: the same clean failure.
    let (sum, _, _) = round(&xs, 3, 3, &[0], Some(&[1, 2]));
    assert!(matches!(sum, Err(SecAggError::BelowThreshold { .. })));
    // The retried round (fresh keys, the next round number) with everyone back succeeds.
    let (sum, _, fp) = round(&xs, 3, 4, &[], None);
    let want = plain_sum(&xs, &[0, 1, 2, 3, 4, 5]);
    let worst = sum.unwrap().iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    assert!(worst <= 6.0 * fp.step_error());
}

#[test]
fn bad_settings_and_messages_are_refused() {
    assert!(Client::new(3, 3, 2, 0, &entropy(0, 0)).is_err());
    assert!(Client::new(0, 3, 1, 0, &entropy(0, 0)).is_err());
    assert!(FixedPoint::for_clients(0, 1.0).is_err());
    assert!(FixedPoint::for_clients(10, f32::NAN).is_err());
    let mut c = Client::new(0, 2, 2, 0, &entropy(0, 0)).unwrap();
    let bad = covla_secagg::EncryptedShare { from: 1, to: 0, ciphertext: vec![0; 3] };
    assert!(c.receive(&[bad]).is_err());
}

/// Co-VLA's mean through the protocol on the convex check (`rule::wrap`): each round the
/// uploads' differences from z are masked, summed by the server and decoded, and every upload
/// becomes z + that mean. z reaches the optimum to the quantisation floor.
#[test]
fn co_vla_through_secure_aggregation_reaches_the_optimum_to_the_quantisation_floor() {
    use covla_fed::convex::{LocalSolver, QuadraticProblem, global_vector, relative_distance};
    let (n, d) = (5, 8);
    let p = QuadraticProblem::random(n, d, 7, true);
    let x_star = p.minimizer(&p.uniform_weights()).unwrap();
    let cfg = covla_fed::StrategyConfig::CoVla(covla_fed::admm::CoVlaConfig {
        rho: 1.0,
        ..Default::default()
    });
    let infos: Vec<covla_fed::ClientInfo> =
        p.samples.iter().map(|&s| covla_fed::ClientInfo { num_samples: s }).collect();
    let inner = cfg.server(&p.init(covla_fed::DType::F64), &infos).unwrap();
    let config = covla_secagg::rule::SecAggConfig {
        seed: 1,
        ..covla_secagg::rule::SecAggConfig::with_range(64.0)
    };
    let server = Box::new(covla_secagg::rule::wrap(inner, config).unwrap());
    let clients = (0..n).map(|i| cfg.client(i).unwrap()).collect();
    let trainers = p.trainers(LocalSolver::Exact, covla_fed::DType::F64);
    let mut fed = covla_fed::sim::Federation { server, clients, trainers };
    let mut bits = 0.0;
    for _ in 0..300 {
        bits = fed.full_round(1).unwrap().metrics["secagg_bits"];
    }
    let z = global_vector(&fed).unwrap();
    let mut zs = covla_fed::ParamSet::new();
    zs.insert("x", vec![d], covla_fed::Role::Full, covla_fed::Data::F64(z)).unwrap();
    let dist = relative_distance(&zs, &x_star).unwrap();
    let floor = 2f64.powi(-(bits as i32) - 1);
    println!(
        "Co-VLA through SecAgg ({bits} bits): relative distance {dist:.3e} to x*, step {floor:.1e}"
    );
    // The uploads are f32 and each round's mean carries at most half a step of rounding.
    assert!(dist < 1e-5, "{dist:e}");
}

/// SecAgg+'s sparse graph: 20 clients each masking with 6 neighbours give the same sum, and
/// dropped clients are recovered by their neighbours; a client sharing to a non-neighbour is
/// refused.
#[test]
fn a_sparse_graph_sums_exactly_and_recovers_dropouts_from_neighbours() {
    let (n, degree, t) = (20usize, 6usize, 4usize);
    assert_eq!(covla_secagg::neighbours(0, n, degree), vec![0, 1, 2, 3, 17, 18, 19]);
    assert_eq!(covla_secagg::neighbours(3, 5, 6), vec![0, 1, 2, 3, 4]);
    let xs = inputs(n, 300);
    let fp = FixedPoint::for_clients(n, 1.0).unwrap();
    let entropy: Vec<[u8; 96]> = (0..n).map(|i| entropy(i, 5)).collect();
    let ring = covla_secagg::Graph::ring(n, degree);
    for dropped in [vec![], vec![4], vec![0, 10, 11]] {
        let out = covla_secagg::local_round(&xs, &entropy, t, &ring, 5, &fp, &dropped).unwrap();
        let survivors: Vec<usize> = (0..n).filter(|i| !dropped.contains(i)).collect();
        let want = plain_sum(&xs, &survivors);
        let worst = out.sum.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(worst <= n as f64 * fp.step_error(), "dropped {dropped:?}: {worst}");
    }
    // Four neighbours of client 0 gone (its neighbourhood keeps 3 < t shares of b_0): fails.
    let gone = vec![1, 2, 18, 19];
    let out = covla_secagg::local_round(&xs, &entropy, t, &ring, 5, &fp, &gone);
    assert!(matches!(out, Err(SecAggError::BelowThreshold { .. })), "{out:?}");
    let mut c = Client::sparse(0, n, t, 5, &entropy[0], degree).unwrap();
    let keys: BTreeMap<_, _> = (0..n)
        .map(|i| (i, Client::sparse(i, n, t, 5, &entropy[i], degree).unwrap().advertise()))
        .collect();
    c.share(&keys).unwrap();
    let far = covla_secagg::EncryptedShare { from: 9, to: 0, ciphertext: vec![0; 66] };
    assert!(c.receive(&[far]).unwrap_err().to_string().contains("not a neighbour"));
}

/// SecAgg+'s random graph: each round's permutation keeps every neighbourhood at degree + 1
/// and symmetric, differs between seeds, and the sum stays exact with dropouts.
#[test]
fn a_random_graph_is_regular_symmetric_fresh_per_round_and_sums_exactly() {
    use covla_secagg::Graph;
    let (n, degree, t) = (20usize, 6usize, 4usize);
    let a = Graph::random(n, degree, 5);
    for i in 0..n {
        let ni = a.neighbours(i);
        assert_eq!(ni.len(), degree + 1, "client {i}: {ni:?}");
        assert!(ni.contains(&i));
        for &j in &ni {
            assert!(a.neighbours(j).contains(&i), "{j} is {i}'s neighbour, not the reverse");
        }
    }
    assert_ne!(a, Graph::random(n, degree, 6), "two rounds drew the same graph");
    assert_eq!(a, Graph::random(n, degree, 5), "one seed gave two graphs");
    assert_ne!(a.neighbours(0), Graph::ring(n, degree).neighbours(0));
    assert_eq!(Graph::random(5, 6, 1).neighbours(3), vec![0, 1, 2, 3, 4]);
    let xs = inputs(n, 300);
    let fp = FixedPoint::for_clients(n, 1.0).unwrap();
    let entropy: Vec<[u8; 96]> = (0..n).map(|i| entropy(i, 5)).collect();
    for dropped in [vec![], vec![4], vec![0, 10, 11]] {
        let out = covla_secagg::local_round(&xs, &entropy, t, &a, 5, &fp, &dropped).unwrap();
        let survivors: Vec<usize> = (0..n).filter(|i| !dropped.contains(i)).collect();
        let want = plain_sum(&xs, &survivors);
        let worst = out.sum.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(worst <= n as f64 * fp.step_error(), "dropped {dropped:?}: {worst}");
    }
}

/// Distributed DP inside the protocol (`rule::wrap_private`): each client clips its difference
/// from z to C and adds N(0, σ²C²/t); the round's mean then carries noise of standard deviation
/// σC·√(n/t)/n per coordinate (any t survivors' shares already reach σC), and an upload far
/// from z moves the mean by at most C/n.
#[test]
fn distributed_dp_noise_shares_sum_to_the_mechanisms_noise() {
    use covla_fed::{ClientInfo, DType, Data, ParamSet, Role, Upload};
    let (n, d, t) = (5usize, 20_000usize, 3usize);
    let (clip, sigma) = (2.0, 1.5);
    let mut z = ParamSet::new();
    z.insert("w", vec![d], Role::Full, Data::from_f64(DType::F32, &vec![0.25; d])).unwrap();
    let infos = vec![ClientInfo { num_samples: 10 }; n];
    let inner =
        covla_fed::StrategyConfig::FedAvg { persist_optimizer: false }.server(&z, &infos).unwrap();
    let dp = covla_fed::privacy::DpConfig {
        clip_norm: clip,
        noise_multiplier: sigma,
        delta: 1e-5,
        max_epsilon: None,
        seed: 3,
    };
    let config = covla_secagg::rule::SecAggConfig {
        range: 16.0,
        threshold: Some(t),
        degree: None,
        seed: 1,
        graph: Default::default(),
    };
    let mut server = covla_secagg::rule::wrap_private(inner, config, Some((dp, 1.0))).unwrap();
    // Client 0 uploads z + 100 on every coordinate (norm 100·√d, clipped to C); the others z.
    let uploads: Vec<(usize, Upload)> = (0..n)
        .map(|i| {
            let v = if i == 0 { 100.25 } else { 0.25 };
            let mut p = ParamSet::new();
            p.insert("w", vec![d], Role::Full, Data::from_f64(DType::F32, &vec![v; d])).unwrap();
            (i, Upload { round: 0, params: p, num_samples: 10, metrics: Default::default() })
        })
        .collect();
    let report = covla_fed::ServerStrategy::aggregate(&mut server, uploads).unwrap();
    assert_eq!(report.metrics["dp_clipped_fraction"], 1.0 / n as f64);
    let eps = report.metrics["dp_epsilon"];
    let want_eps = covla_fed::privacy::Accountant::new(1.0, sigma).epsilon(1, 1e-5);
    assert_eq!(eps, want_eps);
    let g = covla_fed::ServerStrategy::global(&server).to_flat_f64();
    let shift: Vec<f64> = g.iter().map(|v| v - 0.25).collect();
    let mean = shift.iter().sum::<f64>() / d as f64;
    let var = shift.iter().map(|s| (s - mean).powi(2)).sum::<f64>() / (d - 1) as f64;
    let want_std = sigma * clip * (n as f64 / t as f64).sqrt() / n as f64;
    // The clipped upload moves every coordinate by C/√d/n.
    let want_mean = clip / (d as f64).sqrt() / n as f64;
    println!(
        "mean shift {mean:.5} (want {want_mean:.5}), std {:.5} (want {want_std:.5})",
        var.sqrt()
    );
    assert!((var.sqrt() / want_std - 1.0).abs() < 0.03, "std {} vs {want_std}", var.sqrt());
    assert!((mean - want_mean).abs() < 4.0 * want_std / (d as f64).sqrt(), "{mean} vs {want_mean}");
}

/// The share ciphertexts are authenticated, and what the server rebuilds is checked against
/// the keys phase's commitments: a share altered in the relay is refused by its recipient, and
/// an altered unmasking answer fails the round instead of corrupting the sum.
#[test]
fn altered_shares_and_unmasking_answers_are_detected() {
    let (n, t) = (4usize, 2usize);
    let xs = inputs(n, 50);
    let fp = FixedPoint::for_clients(n, 1.0).unwrap();
    let mut cs: Vec<Client> =
        (0..n).map(|i| Client::new(i, n, t, 3, &entropy(i, 3)).unwrap()).collect();
    let keys: BTreeMap<_, _> = cs.iter().enumerate().map(|(i, c)| (i, c.advertise())).collect();
    let mut relay = Vec::new();
    for c in &mut cs {
        relay.extend(c.share(&keys).unwrap());
    }
    let mut altered = relay.clone();
    let k = altered.iter().position(|s| s.to == 0).unwrap();
    altered[k].ciphertext[5] ^= 1;
    let e = cs[0].receive(&altered).unwrap_err().to_string();
    assert!(e.contains("fails authentication"), "{e}");
    for c in &mut cs {
        c.receive(&relay).unwrap();
    }
    // Client 3 drops; survivors answer, one of them with a flipped bit in a share.
    let survivors = [0usize, 1, 2];
    let masked: BTreeMap<usize, Vec<u32>> =
        survivors.iter().map(|&i| (i, cs[i].masked_input(&xs[i], &fp).unwrap())).collect();
    let server = Server::new(t, 3, keys).unwrap();
    let honest: BTreeMap<usize, Unmasking> =
        survivors.iter().map(|&j| (j, cs[j].unmask(&survivors))).collect();
    assert!(server.aggregate(&masked, &honest, &fp).is_ok());
    for which in ["b", "s"] {
        let mut answers = honest.clone();
        let a = answers.get_mut(&1).unwrap();
        let share = if which == "b" {
            a.b_shares.get_mut(&0).unwrap()
        } else {
            a.s_shares.get_mut(&3).unwrap()
        };
        share[7] ^= 1;
        let e = server.aggregate(&masked, &answers, &fp).unwrap_err().to_string();
        assert!(e.contains("do not rebuild"), "{which}: {e}");
    }
}

/// FedAvg's sample-weighted mean through the protocol: each client encodes w_i·d_i with
/// w_i = n_i·m/Σn, and the server divides the decoded sum by Σ w_i; the global model is the
/// plain FedAvg's to the quantisation error.
#[test]
fn fedavg_weighted_mean_through_secure_aggregation_matches_plain_fedavg() {
    use covla_fed::{ClientInfo, DType, Data, ParamSet, Role, ServerStrategy, Upload};
    let (n, d) = (4usize, 64usize);
    let samples = [10u64, 30, 5, 55];
    let mut z = ParamSet::new();
    z.insert("w", vec![d], Role::Full, Data::from_f64(DType::F32, &vec![0.5; d])).unwrap();
    let infos: Vec<ClientInfo> = samples.iter().map(|&s| ClientInfo { num_samples: s }).collect();
    let fedavg = covla_fed::StrategyConfig::FedAvg { persist_optimizer: false };
    let uploads: Vec<(usize, Upload)> = (0..n)
        .map(|i| {
            let v: Vec<f64> = (0..d).map(|k| 0.5 + ((i * 13 + k * 7) % 17) as f64 / 40.0).collect();
            let mut p = ParamSet::new();
            p.insert("w", vec![d], Role::Full, Data::from_f64(DType::F32, &v)).unwrap();
            (
                i,
                Upload {
                    round: 0,
                    params: p,
                    num_samples: samples[i],
                    metrics: Default::default(),
                },
            )
        })
        .collect();
    let mut plain = fedavg.server(&z, &infos).unwrap();
    plain.aggregate(uploads.clone()).unwrap();
    let config = covla_secagg::rule::SecAggConfig {
        seed: 1,
        ..covla_secagg::rule::SecAggConfig::with_range(1.0)
    };
    let mut secure = covla_secagg::rule::wrap(fedavg.server(&z, &infos).unwrap(), config).unwrap();
    assert!(secure.weights_by_samples());
    secure.aggregate(uploads).unwrap();
    let fp = FixedPoint::for_clients(n, 1.0).unwrap();
    let (a, b) = (plain.global().to_flat_f64(), secure.global().to_flat_f64());
    let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
    // Half a step per client's weighted value, plus the f32 rounding of the result.
    assert!(worst < n as f64 * fp.step_error() + 1e-7, "{worst}");
    // The unweighted mean is far from the weighted one here.
    let unweighted: f64 = (0..n).map(|i| ((i * 13) % 17) as f64 / 40.0).sum::<f64>() / n as f64;
    assert!((b[0] - 0.5 - unweighted).abs() > 1e-3);
}

/// FlexLoRA's clients of ranks 4, 2 and 3 mask their dense products s·B·A (and the full
/// tensors), which no mean of factors could give; the server's SVD runs on the decoded
/// weighted sum, equal to plain FlexLoRA's to the stated quantisation error.
#[test]
fn flexlora_through_secure_aggregation_sums_the_products_of_every_rank() {
    use covla_fed::lora::{FlexLoraServer, LoraStrategyConfig, PRODUCT_SUFFIX};
    use covla_fed::{ClientInfo, DType, Data, ParamSet, Role, SecureSum, ServerStrategy, Upload};
    let (m, k, alpha) = (6usize, 5usize, 8.0);
    let ranks = vec![4usize, 2, 3];
    let samples = [10u64, 30, 20];
    let value = |i: usize, j: usize, salt: usize| ((i * 31 + j * 17 + salt * 7) % 23) as f64 / 60.0;
    let adapter = |rank: usize, i: usize, bias: f64| {
        let mut p = ParamSet::new();
        let a: Vec<f64> = (0..rank * k).map(|j| value(i, j, 1) - 0.2).collect();
        let b: Vec<f64> = (0..m * rank).map(|j| value(i, j, 2) - 0.2).collect();
        p.insert("l.lora_A.weight", vec![rank, k], Role::LoraA, Data::from_f64(DType::F32, &a))
            .unwrap();
        p.insert("l.lora_B.weight", vec![m, rank], Role::LoraB, Data::from_f64(DType::F32, &b))
            .unwrap();
        p.insert("norm", vec![m], Role::Full, Data::from_f64(DType::F32, &vec![bias; m])).unwrap();
        p
    };
    let init = adapter(4, 9, 1.0);
    let infos: Vec<ClientInfo> = samples.iter().map(|&s| ClientInfo { num_samples: s }).collect();
    let cfg = LoraStrategyConfig { lora_alpha: alpha, ranks: ranks.clone(), seed: 0 };
    let flex = covla_fed::StrategyConfig::FlexLora(cfg.clone());
    let uploads: Vec<(usize, Upload)> = ranks
        .iter()
        .enumerate()
        .map(|(i, &r)| {
            let up = adapter(r, i, 1.0 + 0.1 * i as f64);
            (
                i,
                Upload {
                    round: 0,
                    params: up,
                    num_samples: samples[i],
                    metrics: Default::default(),
                },
            )
        })
        .collect();
    let mut plain = FlexLoraServer::new(cfg.clone(), &init, infos.clone()).unwrap();
    assert_eq!(plain.secure_sum(), flex.secure_sum(), "client and server sum the same form");
    assert_eq!(plain.secure_sum(), SecureSum::LoraProducts { alpha });
    plain.aggregate(uploads.clone()).unwrap();
    let config = covla_secagg::rule::SecAggConfig {
        seed: 3,
        ..covla_secagg::rule::SecAggConfig::with_range(1.0)
    };
    let mut secure = covla_secagg::rule::wrap(flex.server(&init, &infos).unwrap(), config).unwrap();
    let report = secure.aggregate(uploads.clone()).unwrap();
    assert!(report.metrics["svd_energy_kept"] > 0.0);
    let fp = FixedPoint::for_clients(ranks.len(), 1.0).unwrap();
    let (p, q) = (plain.state().unwrap(), secure.state().unwrap());
    for set in ["dense", "full"] {
        let (a, b) = (p.sets[set].to_flat_f64(), q.sets[set].to_flat_f64());
        let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        // Half a step per client's weighted value, plus the f32 roundings of the full
        // tensors (values near 1.1: an ulp is 1.2e-7).
        assert!(worst < ranks.len() as f64 * fp.step_error() + 2.5e-7, "{set}: {worst}");
        assert!(a.iter().any(|x| *x != 0.0), "{set} is all zeros");
    }
    // The mean of the factors (what summing the uploads as they are would give) is not
    // even defined across ranks; the products' sum is, and it is the weighted one.
    let summand = SecureSum::LoraProducts { alpha }.summand(&uploads[1].1.params).unwrap();
    let prod = summand.get(&format!("l{PRODUCT_SUFFIX}")).unwrap();
    assert_eq!(prod.shape(), &[m, k]);
    // A secure mean's rule cannot sit behind another upload rule.
    let robust = covla_fed::robust::RobustServer::wrap(
        flex.server(&init, &infos).unwrap(),
        covla_fed::robust::RobustRule::Median,
    )
    .unwrap();
    let mut summed = covla_fed::SummedServer::new(robust).unwrap();
    let mean = uploads.iter().map(|(i, _)| (*i, secure_mean_of(&uploads, alpha))).collect();
    let e = summed.aggregate(mean).unwrap_err().to_string();
    assert!(e.contains("reveals only their mean"), "{e}");
}

/// The exact weighted mean of `uploads`' FlexLoRA summands, as every survivor's upload.
fn secure_mean_of(uploads: &[(usize, covla_fed::Upload)], alpha: f64) -> covla_fed::Upload {
    let form = covla_fed::SecureSum::LoraProducts { alpha };
    let reference = form.reference(&uploads[0].1.params).unwrap();
    let total: f64 = uploads.iter().map(|(_, u)| u.num_samples as f64).sum();
    let mut mean = vec![0.0; reference.numel()];
    for (i, u) in uploads {
        let x = form.flat_summand(&u.params, &reference.spec(), *i).unwrap();
        for (m, v) in mean.iter_mut().zip(x) {
            *m += v * u.num_samples as f64 / total;
        }
    }
    covla_fed::Upload {
        round: 0,
        params: reference.with_flat_f64(&mean).unwrap(),
        num_samples: 1,
        metrics: Default::default(),
    }
}
