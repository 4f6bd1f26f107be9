//! Memory-bandwidth benchmark of the federated arithmetic against a plain parallel memory copy
//! measured in the same run (bytes read plus bytes written, both sides).

use std::time::Instant;

use covla_params::{DType, Data, DataMut, ParamSet, Role, ops};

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
    /// Median over the repeats of this pass's bandwidth divided by the baseline's in the same
    /// repeat (1 for the baseline itself).
    pub ratio: f64,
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
    /// Repeats timed.
    pub repeats: usize,
    /// Baseline first, then the federated passes.
    pub rows: Vec<Measurement>,
}

/// One tensor of `numel` f32 values: each memcpy of the baseline is then one large call, which
/// takes glibc's non-temporal path (copies of many small tensors are slower and would flatter
/// the ratio).
fn make_set(numel: usize, fill: f32) -> Result<ParamSet, FedError> {
    let mut p = ParamSet::new();
    // Distinct values per element so nothing is trivially compressible or zero pages.
    let v: Vec<f32> = (0..numel).map(|k| fill + (k % 1021) as f32 * 1e-3).collect();
    p.insert("layer.weight", vec![numel], Role::Full, Data::F32(v))?;
    Ok(p)
}

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() { f64::NAN } else { v[v.len() / 2] }
}

/// `dst ← src` tensor by tensor, each split over `threads` (plain `copy_from_slice`, i.e.
/// memcpy).
fn parallel_copy(dst: &mut ParamSet, src: &ParamSet, threads: usize) {
    for ((_, d), (_, s)) in dst.iter_mut().zip(src.iter()) {
        if let (DataMut::F32(d), Data::F32(s)) = (d.data_mut(), s.data()) {
            let chunk = s.len().div_ceil(threads.max(1)).max(1);
            std::thread::scope(|sc| {
                for (d, c) in d.chunks_mut(chunk).zip(s.chunks(chunk)) {
                    sc.spawn(move || d.copy_from_slice(c));
                }
            });
        }
    }
}

/// Aggregates `clients` sets of `params` f32 parameters (one tensor each), compared with a
/// parallel memcpy of every client's set into the same output. `threads` 0 means one per core.
///
/// The baseline copies the very buffers the mean reads and writes, so both see the same
/// physical pages: on a VM, copies between two other buffers were measured anywhere between
/// 10 and 26 GB/s from one process to the next. Each repeat times the baseline and every pass
/// back to back, and ratios are taken within a repeat before the median, so drift in the
/// machine's bandwidth between repeats cancels.
pub fn aggregate(
    params: usize,
    clients: usize,
    threads: usize,
    repeats: usize,
) -> Result<Report, FedError> {
    ops::set_threads(threads);
    let threads = ops::threads();
    let repeats = repeats.max(1);
    let bytes = 4 * params as u64;
    let inputs: Vec<ParamSet> =
        (0..clients).map(|i| make_set(params, i as f32)).collect::<Result<_, _>>()?;
    let mut out = inputs[0].zeros_like(Some(DType::F32));
    let refs: Vec<&ParamSet> = inputs.iter().collect();
    let w = vec![1.0 / clients as f64; clients];
    let relax_ops = (clients >= 3).then(|| (&inputs[0], &inputs[1], &inputs[2]));
    let mut xhat = inputs[0].zeros_like(Some(DType::F32));
    let mut s = inputs[0].zeros_like(Some(DType::F32));
    let infos = vec![ClientInfo { num_samples: 1 }; clients];
    let mut server = CoVlaServer::new(CoVlaConfig::default(), inputs[0].clone(), infos)?;

    let mut passes: Vec<(String, u64)> = vec![
        ("memcpy of every client's set into the output (baseline)".into(), 2 * clients as u64),
        (format!("mean of {clients} clients (fused kernel)"), clients as u64 + 1),
        (format!("finiteness check of {clients} uploads, one pass (reads only)"), clients as u64),
    ];
    if relax_ops.is_some() {
        passes.push(("co_vla client relax + upload (fused)".into(), 5));
    }
    passes.push((
        format!("co_vla server round, {clients} uploads (validate + mean)"),
        clients as u64 + 1,
    ));
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); passes.len()];
    // One untimed round first: it faults in the output pages and warms the server's buffers.
    for rep in 0..=repeats {
        let mut t = Vec::with_capacity(passes.len());
        let start = Instant::now();
        for input in &inputs {
            parallel_copy(&mut out, input, threads);
        }
        t.push(start.elapsed().as_secs_f64());
        let start = Instant::now();
        ops::weighted_sum(&mut out, &refs, &w)?;
        t.push(start.elapsed().as_secs_f64());
        let start = Instant::now();
        let finite = ops::all_sets_finite(&refs)?;
        t.push(start.elapsed().as_secs_f64());
        if !finite {
            return Err(FedError::Protocol("benchmark inputs are not finite".into()));
        }
        if let Some((x, z, u)) = relax_ops {
            let start = Instant::now();
            ops::fused(
                "co_vla.relax",
                &[x, z, u],
                &mut [],
                &mut [&mut xhat, &mut s],
                &crate::admm::Relax { alpha: 1.8 },
            )?;
            t.push(start.elapsed().as_secs_f64());
        }
        // Cloning the uploads stands in for receiving them (on every core: faulting in fresh
        // pages is slow); only the aggregation is timed.
        let round = server.round();
        let copies: Vec<ParamSet> = std::thread::scope(|sc| {
            let per = inputs.len().div_ceil(threads.max(1)).max(1);
            let handles: Vec<_> =
                inputs.chunks(per).map(|c| sc.spawn(move || c.to_vec())).collect();
            handles
                .into_iter()
                .flat_map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
                .collect()
        });
        let ups: Vec<(usize, Upload)> = copies
            .into_iter()
            .enumerate()
            .map(|(i, params)| {
                (i, Upload { round, params, num_samples: 1, metrics: Default::default() })
            })
            .collect();
        let start = Instant::now();
        server.aggregate(ups)?;
        t.push(start.elapsed().as_secs_f64());
        // The replaced contributions are freed in the background while clients would train;
        // that must not overlap the next repeat's timings.
        server.wait_reclaimed();
        if rep > 0 {
            for (all, one) in times.iter_mut().zip(t) {
                all.push(one);
            }
        }
    }
    ops::set_threads(0);
    let base_bytes = passes[0].1 as f64;
    let rows = passes
        .into_iter()
        .zip(&times)
        .map(|((name, units), ts)| {
            // Bandwidth ratio within one repeat: (units / t) / (base_units / t_base).
            let ratios: Vec<f64> = ts
                .iter()
                .zip(&times[0])
                .map(|(t, tb)| units as f64 / t / (base_bytes / tb))
                .collect();
            Measurement { name, bytes: units * bytes, seconds: median(ts), ratio: median(&ratios) }
        })
        .collect();
    Ok(Report { params, clients, threads, repeats, rows })
}
