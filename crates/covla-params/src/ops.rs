//! Fused elementwise passes over parameter sets of one layout.
//!
//! Federated arithmetic (averaging, dual updates, relaxation, server optimisers) is memory-bound:
//! what costs is moving bytes, not the few flops per element. [`fused`] therefore walks every
//! operand exactly once, in pieces spread over threads, widening each small block to f64 in a
//! cache-resident buffer, running the caller's arithmetic, and narrowing the results back. Mixed
//! dtypes (bf16 weights with f32 duals, say) cost nothing extra, and results do not depend on the
//! thread count.

use std::sync::atomic::{AtomicUsize, Ordering};

use crate::{DataMut, DataRef, ParamError, ParamSet, Role};

/// Elements per unit of parallel work.
const PIECE: usize = 1 << 15;
/// Elements per widened block (small enough that every operand's block stays in cache).
pub const BLOCK: usize = 512;
/// Below this many elements in total, threads cost more than they save.
const PARALLEL_MIN: usize = 1 << 17;

static THREADS: AtomicUsize = AtomicUsize::new(0);

/// Sets the number of threads fused passes use (0: one per available core).
pub fn set_threads(n: usize) {
    THREADS.store(n, Ordering::Relaxed);
}

/// Threads fused passes use now.
pub fn threads() -> usize {
    match THREADS.load(Ordering::Relaxed) {
        0 => std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        n => n,
    }
}

/// One block of every operand, widened to f64, handed to a fused pass's arithmetic.
///
/// `reads[o][..len]` holds read-only operand `o`; `updates[o][..len]` holds the current values of
/// read-write operand `o` and is stored back; `writes[o][..len]` starts at zero and is stored back.
pub struct Block<'b> {
    /// Name of the tensor this block belongs to.
    pub name: &'b str,
    /// Role of that tensor.
    pub role: Role,
    /// Valid elements in every buffer.
    pub len: usize,
    /// Read-only operands.
    pub reads: &'b [Vec<f64>],
    /// Read-write operands.
    pub updates: &'b mut [Vec<f64>],
    /// Write-only operands.
    pub writes: &'b mut [Vec<f64>],
}

fn mut_pieces<'a>(sets: &'a mut [&mut ParamSet]) -> Vec<std::vec::IntoIter<DataMut<'a>>> {
    sets.iter_mut()
        .map(|p| {
            p.entries_mut()
                .iter_mut()
                .flat_map(|(_, t)| t.data_mut().pieces(PIECE))
                .collect::<Vec<_>>()
                .into_iter()
        })
        .collect()
}

struct Job<'a> {
    tensor: usize,
    len: usize,
    reads: Vec<DataRef<'a>>,
    updates: Vec<DataMut<'a>>,
    writes: Vec<DataMut<'a>>,
}

/// Runs `f` over every block of the operands, in parallel, and returns the sum of what `f`
/// returns (for norms and residuals; summed in a fixed order, so deterministic).
///
/// All operands must list the same tensor names in the same order with the same element counts;
/// dtypes may differ. `op` names the pass in errors.
pub fn fused<F>(
    op: &'static str,
    reads: &[&ParamSet],
    updates: &mut [&mut ParamSet],
    writes: &mut [&mut ParamSet],
    f: F,
) -> Result<f64, ParamError>
where
    F: Fn(&mut Block<'_>) -> f64 + Sync,
{
    let reference: &ParamSet = match (reads.first(), updates.first(), writes.first()) {
        (Some(r), _, _) => r,
        (None, Some(u), _) => u,
        (None, None, Some(w)) => w,
        (None, None, None) => return Ok(0.0),
    };
    let layout: Vec<(String, Role, usize)> =
        reference.iter().map(|(n, t)| (n.to_string(), t.role(), t.numel())).collect();
    let same = |p: &ParamSet| {
        p.len() == layout.len()
            && p.iter().zip(&layout).all(|((n, t), (ln, _, le))| n == ln && t.numel() == *le)
    };
    for (kind, ok) in reads
        .iter()
        .map(|p| ("read", same(p)))
        .chain(updates.iter().map(|p| ("update", same(p))))
        .chain(writes.iter().map(|p| ("write", same(p))))
    {
        if !ok {
            return Err(ParamError::Operands {
                op,
                details: format!(
                    "a {kind} operand does not list the reference's {} tensors in the same order \
                     with the same sizes",
                    layout.len()
                ),
            });
        }
    }

    let mut read_pieces: Vec<std::vec::IntoIter<DataRef<'_>>> = reads
        .iter()
        .map(|p| {
            p.entries()
                .iter()
                .flat_map(|(_, t)| t.data().as_ref().pieces(PIECE))
                .collect::<Vec<_>>()
        })
        .map(Vec::into_iter)
        .collect();
    let (nr, nu, nw) = (reads.len(), updates.len(), writes.len());
    let mut update_pieces = mut_pieces(updates);
    let mut write_pieces = mut_pieces(writes);

    let mut jobs = Vec::new();
    for (tensor, (_, _, numel)) in layout.iter().enumerate() {
        let mut start = 0;
        while start < *numel {
            let len = PIECE.min(numel - start);
            // Every operand was split with the same piece size over the same sizes, so each
            // iterator yields exactly this piece next.
            let job = Job {
                tensor,
                len,
                reads: read_pieces.iter_mut().filter_map(Iterator::next).collect(),
                updates: update_pieces.iter_mut().filter_map(Iterator::next).collect(),
                writes: write_pieces.iter_mut().filter_map(Iterator::next).collect(),
            };
            jobs.push(job);
            start += len;
        }
    }

    let total: usize = layout.iter().map(|l| l.2).sum();
    let n_threads = if total < PARALLEL_MIN { 1 } else { threads().min(jobs.len()).max(1) };
    let run = |jobs: &mut [Job<'_>]| -> Vec<f64> {
        let mut rb = vec![vec![0.0; BLOCK]; nr];
        let mut ub = vec![vec![0.0; BLOCK]; nu];
        let mut wb = vec![vec![0.0; BLOCK]; nw];
        let mut sums = Vec::with_capacity(jobs.len());
        for job in jobs.iter_mut() {
            let (name, role, _) = &layout[job.tensor];
            let mut acc = 0.0;
            let mut off = 0;
            while off < job.len {
                let len = BLOCK.min(job.len - off);
                for (b, src) in rb.iter_mut().zip(&job.reads) {
                    src.load(off, &mut b[..len]);
                }
                for (b, src) in ub.iter_mut().zip(&job.updates) {
                    src.load(off, &mut b[..len]);
                }
                for b in wb.iter_mut() {
                    b[..len].fill(0.0);
                }
                let mut block =
                    Block { name, role: *role, len, reads: &rb, updates: &mut ub, writes: &mut wb };
                acc += f(&mut block);
                for (b, dst) in ub.iter().zip(job.updates.iter_mut()) {
                    dst.store(off, &b[..len]);
                }
                for (b, dst) in wb.iter().zip(job.writes.iter_mut()) {
                    dst.store(off, &b[..len]);
                }
                off += len;
            }
            sums.push(acc);
        }
        sums
    };

    let sums: Vec<f64> = if n_threads <= 1 {
        run(&mut jobs)
    } else {
        let per = total.div_ceil(n_threads);
        let mut groups: Vec<&mut [Job<'_>]> = Vec::with_capacity(n_threads);
        let mut rest: &mut [Job<'_>] = &mut jobs;
        while !rest.is_empty() {
            let mut count = 0;
            let mut take = 0;
            while take < rest.len() && (count < per || take == 0) {
                count += rest[take].len;
                take += 1;
            }
            let (head, tail) = rest.split_at_mut(take);
            groups.push(head);
            rest = tail;
        }
        std::thread::scope(|s| {
            let handles: Vec<_> = groups.into_iter().map(|g| s.spawn(|| run(g))).collect();
            // A panicking arithmetic closure is a bug in the caller; re-raise it here.
            handles
                .into_iter()
                .flat_map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
                .collect()
        })
    };
    Ok(sums.iter().sum())
}

/// `out = Σ_i w_i · inputs[i]`, one pass over all inputs.
pub fn weighted_sum(
    out: &mut ParamSet,
    inputs: &[&ParamSet],
    weights: &[f64],
) -> Result<(), ParamError> {
    if inputs.len() != weights.len() {
        return Err(ParamError::Operands {
            op: "weighted_sum",
            details: format!("{} inputs but {} weights", inputs.len(), weights.len()),
        });
    }
    fused("weighted_sum", inputs, &mut [], &mut [out], |b| {
        let acc = &mut b.writes[0][..b.len];
        for (x, &w) in b.reads.iter().zip(weights) {
            for (a, &v) in acc.iter_mut().zip(&x[..b.len]) {
                *a += w * v;
            }
        }
        0.0
    })?;
    Ok(())
}

/// `Σ (a − b)²` over all elements.
pub fn squared_distance(a: &ParamSet, b: &ParamSet) -> Result<f64, ParamError> {
    fused("squared_distance", &[a, b], &mut [], &mut [], |blk| {
        blk.reads[0][..blk.len]
            .iter()
            .zip(&blk.reads[1][..blk.len])
            .map(|(x, y)| (x - y).powi(2))
            .sum()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{DType, Data};

    fn filled(n: usize, dtype: DType, f: impl Fn(usize) -> f64) -> ParamSet {
        let mut p = ParamSet::new();
        let half = n / 3;
        let a: Vec<f64> = (0..half).map(&f).collect();
        let b: Vec<f64> = (half..n).map(&f).collect();
        p.insert("a", vec![a.len()], Role::Full, Data::from_f64(dtype, &a)).unwrap();
        p.insert("b.lora_gate", vec![b.len()], Role::SoraGate, Data::from_f64(dtype, &b)).unwrap();
        p
    }

    #[test]
    fn weighted_sum_matches_scalar_loop_and_is_thread_independent() {
        let n = 300_001; // crosses pieces, blocks and the parallel threshold
        let xs: Vec<ParamSet> =
            (0..4).map(|i| filled(n, DType::F32, |k| ((k * (i + 3)) % 97) as f64 * 0.5)).collect();
        let w = [0.1, 0.2, 0.3, 0.4];
        let refs: Vec<&ParamSet> = xs.iter().collect();
        let mut outs = Vec::new();
        for t in [1, 2, 3] {
            set_threads(t);
            let mut out = xs[0].zeros_like(Some(DType::F64));
            weighted_sum(&mut out, &refs, &w).unwrap();
            outs.push(out);
        }
        set_threads(0);
        assert_eq!(outs[0], outs[1]);
        assert_eq!(outs[0], outs[2]);
        for (name, t) in outs[0].iter() {
            let got = t.to_f64_vec();
            let ins: Vec<Vec<f64>> = xs.iter().map(|x| x.get(name).unwrap().to_f64_vec()).collect();
            for k in (0..got.len()).step_by(997) {
                let want: f64 = (0..4).map(|i| w[i] * ins[i][k]).sum();
                assert!((got[k] - want).abs() < 1e-12, "{name}[{k}]: {} vs {want}", got[k]);
            }
        }
    }

    #[test]
    fn block_sees_role_and_updates_are_stored() {
        let mut u = filled(1000, DType::BF16, |k| (k % 7) as f64);
        let z = filled(1000, DType::F32, |_| 1.0);
        fused("t", &[&z], &mut [&mut u], &mut [], |b| {
            let s = if b.role == Role::SoraGate { -1.0 } else { 1.0 };
            for k in 0..b.len {
                b.updates[0][k] = s * (b.updates[0][k] + b.reads[0][k]);
            }
            0.0
        })
        .unwrap();
        assert_eq!(u.get("a").unwrap().data().get(5), Some(6.0));
        assert_eq!(u.get("b.lora_gate").unwrap().data().get(0), Some(-((333 % 7) as f64 + 1.0)));
    }

    #[test]
    fn mismatched_layouts_are_errors() {
        let a = filled(100, DType::F32, |k| k as f64);
        let b = filled(101, DType::F32, |k| k as f64);
        let err = squared_distance(&a, &b).unwrap_err().to_string();
        assert!(err.contains("squared_distance"), "{err}");
        let err = weighted_sum(&mut a.clone(), &[&a], &[1.0, 2.0]).unwrap_err().to_string();
        assert!(err.contains("1 inputs but 2 weights"), "{err}");
    }
}
