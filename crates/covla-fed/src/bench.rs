//! Memory-bandwidth benchmark of the federated arithmetic against a plain parallel memory copy
//! measured in the same run (bytes read plus bytes written, both sides).

use std::time::Instant;

use covla_params::{DType, Data, ParamSet, Role, ops};

use crate::admm::{CoVlaConfig, CoVlaServer};
use crate::{ClientInfo, FedError, ServerStrategy, Upload};

/// One measured pass.
#[derive(Debug, Clone)]
pub struct Measurement {
    /// What was measured.
    pub name: String,
    /// Bytes read plus bytes written per pass.
    pub bytes: u64,
    /// Median wall time over the repeats, seconds.
    pub seconds: f64,
}

impl Measurement {
    /// GB/s (10⁹ bytes per second).
    pub fn gbps(&self) -> f64 {
        self.bytes as f64 / self.seconds / 1e9
    }
}

/// Results of [`aggregate`]; the first entry is the memcpy baseline.
#[derive(Debug, Clone)]
pub struct Report {
    /// Parameters per client.
    pub params: usize,
    /// Clients.
    pub clients: usize,
    /// Threads.
    pub threads: usize,
    /// Baseline first, then the federated passes.
    pub rows: Vec<Measurement>,
}

fn make_set(numel: usize, tensors: usize, fill: f32) -> Result<ParamSet, FedError> {
    let mut p = ParamSet::new();
    let per = numel.div_ceil(tensors.max(1));
    let mut left = numel;
    let mut i = 0;
    while left > 0 {
        let n = per.min(left);
        // Distinct values per element so nothing is trivially compressible or zero pages.
        let v: Vec<f32> = (0..n).map(|k| fill + (k % 1021) as f32 * 1e-3).collect();
        p.insert(format!("layer{i:04}.weight"), vec![n], Role::Full, Data::F32(v))?;
        left -= n;
        i += 1;
    }
    Ok(p)
}

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() { f64::NAN } else { v[v.len() / 2] }
}

fn parallel_copy(dst: &mut [f32], src: &[f32], threads: usize) {
    let chunk = src.len().div_ceil(threads.max(1)).max(1);
    std::thread::scope(|s| {
        for (d, c) in dst.chunks_mut(chunk).zip(src.chunks(chunk)) {
            s.spawn(move || d.copy_from_slice(c));
        }
    });
}

/// Aggregates `clients` sets of `params` f32 parameters (split into 64 tensors), compared with a
/// parallel copy of one set. `threads` 0 means one per core.
pub fn aggregate(
    params: usize,
    clients: usize,
    threads: usize,
    repeats: usize,
) -> Result<Report, FedError> {
    ops::set_threads(threads);
    let threads = ops::threads();
    let bytes = 4 * params as u64;
    let inputs: Vec<ParamSet> =
        (0..clients).map(|i| make_set(params, 64, i as f32)).collect::<Result<_, _>>()?;
    let mut rows = Vec::new();

    // Memory bandwidth on a shared machine drifts from second to second, so the baseline and
    // the passes are timed back to back within each repeat and the medians are compared.
    let src: Vec<f32> = (0..params).map(|k| (k % 1021) as f32).collect();
    let mut dst = vec![0f32; params];
    let mut out = inputs[0].zeros_like(Some(DType::F32));
    let refs: Vec<&ParamSet> = inputs.iter().collect();
    let w = vec![1.0 / clients as f64; clients];
    let relax_ops = (clients >= 3).then(|| (&inputs[0], &inputs[1], &inputs[2]));
    let mut xhat = inputs[0].zeros_like(Some(DType::F32));
    let mut s = inputs[0].zeros_like(Some(DType::F32));
    let mut times: [Vec<f64>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    // One untimed round first: it faults in the output pages.
    for rep in 0..=repeats.max(1) {
        let t0 = Instant::now();
        parallel_copy(&mut dst, &src, threads);
        let t1 = Instant::now();
        ops::weighted_sum(&mut out, &refs, &w)?;
        let t2 = Instant::now();
        if let Some((x, z, u)) = relax_ops {
            ops::fused(
                "co_vla.relax",
                &[x, z, u],
                &mut [&mut xhat],
                &mut [&mut s],
                &crate::admm::Relax { alpha: 1.8 },
            )?;
        }
        let t3 = Instant::now();
        if rep > 0 {
            times[0].push((t1 - t0).as_secs_f64());
            times[1].push((t2 - t1).as_secs_f64());
            times[2].push((t3 - t2).as_secs_f64());
        }
    }
    rows.push(Measurement {
        name: "memcpy (baseline)".into(),
        bytes: 2 * bytes,
        seconds: median(&times[0]),
    });
    rows.push(Measurement {
        name: format!("mean of {clients} clients (fused kernel)"),
        bytes: (clients as u64 + 1) * bytes,
        seconds: median(&times[1]),
    });
    if relax_ops.is_some() {
        rows.push(Measurement {
            name: "co_vla client relax + upload (fused)".into(),
            bytes: 6 * bytes,
            seconds: median(&times[2]),
        });
    }

    // The whole server round: validation (layout, finiteness) plus the stale-rule mean.
    {
        let infos = vec![ClientInfo { num_samples: 1 }; clients];
        let cfg = CoVlaConfig::default();
        let mut server = CoVlaServer::new(cfg, inputs[0].clone(), infos)?;
        // Cloning the uploads stands in for receiving them; only the aggregation is timed.
        let mut agg = Vec::new();
        for _ in 0..repeats.max(1) {
            let round = server.round();
            let ups: Vec<(usize, Upload)> = inputs
                .iter()
                .enumerate()
                .map(|(i, p)| {
                    (
                        i,
                        Upload {
                            round,
                            params: p.clone(),
                            num_samples: 1,
                            metrics: Default::default(),
                        },
                    )
                })
                .collect();
            let start = Instant::now();
            server.aggregate(ups)?;
            agg.push(start.elapsed().as_secs_f64());
        }
        rows.push(Measurement {
            name: format!("co_vla server round, {clients} uploads (validate + mean)"),
            bytes: (clients as u64 + 1) * bytes,
            seconds: median(&agg),
        });
    }
    ops::set_threads(0);
    Ok(Report { params, clients, threads, rows })
}
