//! Fused elementwise passes over parameter sets of one layout.
//!
//! Federated arithmetic (averaging, dual updates, relaxation, server optimisers) is memory-bound:
//! what costs is moving bytes, not the few flops per element. [`fused`] therefore walks every
//! operand exactly once, in pieces spread over threads, and hands a [`Kernel`] slices of every
//! operand at once. The kernel is generic over the compute type: f32 when no operand is f64, so
//! f32 data is used in place (no copies) and loops vectorise at full width; bf16 operands are
//! widened block by block in cache-sized buffers. Results do not depend on the thread count.

use std::sync::atomic::{AtomicUsize, Ordering};

use half::bf16;

use crate::{DType, DataMut, DataRef, ParamError, ParamSet, Role};

/// Elements per unit of parallel work.
const PIECE: usize = 1 << 15;
/// Elements per converted block when some operand is not in the compute type.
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

/// The compute type of a fused pass: f32 or f64.
pub trait Float:
    Copy
    + Send
    + Sync
    + PartialOrd
    + std::fmt::Debug
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::ops::Neg<Output = Self>
    + std::ops::AddAssign
    + std::ops::SubAssign
    + std::ops::MulAssign
    + 'static
{
    /// Zero.
    const ZERO: Self;
    /// One.
    const ONE: Self;
    /// From f64 (rounding).
    fn of(v: f64) -> Self;
    /// To f64.
    fn f64(self) -> f64;
    /// Square root.
    fn sqrt(self) -> Self;
    /// Absolute value.
    fn abs(self) -> Self;
    /// Neither NaN nor infinite.
    fn is_finite(self) -> bool;
    #[doc(hidden)]
    fn native(d: DataRef<'_>) -> Option<&[Self]>;
    #[doc(hidden)]
    fn native_mut<'a>(d: &'a mut DataMut<'_>) -> Option<&'a mut [Self]>;
    #[doc(hidden)]
    fn load(d: DataRef<'_>, start: usize, out: &mut [Self]);
    #[doc(hidden)]
    fn store(d: &mut DataMut<'_>, start: usize, src: &[Self]);
}

impl Float for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    fn of(v: f64) -> Self {
        v as f32
    }
    fn f64(self) -> f64 {
        f64::from(self)
    }
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
    fn abs(self) -> Self {
        f32::abs(self)
    }
    fn is_finite(self) -> bool {
        f32::is_finite(self)
    }
    fn native(d: DataRef<'_>) -> Option<&[Self]> {
        match d {
            DataRef::F32(v) => Some(v),
            _ => None,
        }
    }
    fn native_mut<'a>(d: &'a mut DataMut<'_>) -> Option<&'a mut [Self]> {
        match d {
            DataMut::F32(v) => Some(v),
            _ => None,
        }
    }
    fn load(d: DataRef<'_>, start: usize, out: &mut [Self]) {
        let n = out.len();
        match d {
            DataRef::F32(v) => out.copy_from_slice(&v[start..start + n]),
            DataRef::BF16(v) => {
                out.iter_mut().zip(&v[start..start + n]).for_each(|(o, x)| *o = x.to_f32())
            }
            DataRef::F64(v) => {
                out.iter_mut().zip(&v[start..start + n]).for_each(|(o, x)| *o = *x as f32)
            }
        }
    }
    fn store(d: &mut DataMut<'_>, start: usize, src: &[Self]) {
        let n = src.len();
        match d {
            DataMut::F32(v) => v[start..start + n].copy_from_slice(src),
            DataMut::BF16(v) => {
                v[start..start + n].iter_mut().zip(src).for_each(|(o, x)| *o = bf16::from_f32(*x))
            }
            DataMut::F64(v) => {
                v[start..start + n].iter_mut().zip(src).for_each(|(o, x)| *o = f64::from(*x))
            }
        }
    }
}

impl Float for f64 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    fn of(v: f64) -> Self {
        v
    }
    fn f64(self) -> f64 {
        self
    }
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    fn abs(self) -> Self {
        f64::abs(self)
    }
    fn is_finite(self) -> bool {
        f64::is_finite(self)
    }
    fn native(d: DataRef<'_>) -> Option<&[Self]> {
        match d {
            DataRef::F64(v) => Some(v),
            _ => None,
        }
    }
    fn native_mut<'a>(d: &'a mut DataMut<'_>) -> Option<&'a mut [Self]> {
        match d {
            DataMut::F64(v) => Some(v),
            _ => None,
        }
    }
    fn load(d: DataRef<'_>, start: usize, out: &mut [Self]) {
        d.load(start, out);
    }
    fn store(d: &mut DataMut<'_>, start: usize, src: &[Self]) {
        d.store(start, src);
    }
}

/// One block of every operand, in the compute type `T`, handed to a [`Kernel`].
///
/// `reads[o]`, `updates[o]` (read-write) and `writes[o]` all have `len` elements. A write
/// operand's initial contents are unspecified: the kernel must assign every element.
pub struct Block<'b, T> {
    /// Name of the tensor this block belongs to.
    pub name: &'b str,
    /// Role of that tensor.
    pub role: Role,
    /// Elements in every slice.
    pub len: usize,
    /// True when every slice is the operands' own memory (not a conversion buffer).
    pub in_place: bool,
    /// Read-only operands.
    pub reads: Vec<&'b [T]>,
    /// Read-write operands.
    pub updates: Vec<&'b mut [T]>,
    /// Write-only operands.
    pub writes: Vec<&'b mut [T]>,
}

/// The arithmetic of a fused pass, generic over the compute type.
pub trait Kernel: Sync {
    /// Processes one block; the returned values are summed over the pass (for norms).
    fn apply<T: Float>(&self, block: &mut Block<'_, T>) -> f64;
}

struct Job<'a> {
    tensor: usize,
    len: usize,
    reads: Vec<DataRef<'a>>,
    updates: Vec<DataMut<'a>>,
    writes: Vec<DataMut<'a>>,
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

/// Runs `kernel` over every block of the operands, in parallel, and returns the sum of what it
/// returns (summed in a fixed order, so deterministic).
///
/// All operands must list the same tensor names in the same order with the same element counts;
/// dtypes may differ. The compute type is f64 if any operand is f64, else f32. `op` names the
/// pass in errors.
pub fn fused<K: Kernel>(
    op: &'static str,
    reads: &[&ParamSet],
    updates: &mut [&mut ParamSet],
    writes: &mut [&mut ParamSet],
    kernel: &K,
) -> Result<f64, ParamError> {
    let reference: &ParamSet = match (reads.first(), updates.first(), writes.first()) {
        (Some(r), _, _) => r,
        (None, Some(u), _) => u,
        (None, None, Some(w)) => w,
        (None, None, None) => return Ok(0.0),
    };
    let layout: Vec<(String, Role, usize)> =
        reference.iter().map(|(n, t)| (n.to_string(), t.role(), t.numel())).collect();
    let mut wide = false;
    for (kind, p) in reads
        .iter()
        .map(|p| ("read", &**p))
        .chain(updates.iter().map(|p| ("update", &**p)))
        .chain(writes.iter().map(|p| ("write", &**p)))
    {
        if !reference.same_layout(p) {
            return Err(ParamError::Operands {
                op,
                details: format!(
                    "a {kind} operand does not list the reference's {} tensors in the same order \
                     with the same sizes",
                    layout.len()
                ),
            });
        }
        wide |= p.iter().any(|(_, t)| t.dtype() == DType::F64);
    }

    let (nr, nu, nw) = (reads.len(), updates.len(), writes.len());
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
    let mut update_pieces = mut_pieces(updates);
    let mut write_pieces = mut_pieces(writes);

    let mut jobs = Vec::new();
    for (tensor, (_, _, numel)) in layout.iter().enumerate() {
        let mut start = 0;
        while start < *numel {
            let len = PIECE.min(numel - start);
            // Every operand was split with the same piece size over the same sizes, so each
            // iterator yields exactly this piece next.
            jobs.push(Job {
                tensor,
                len,
                reads: read_pieces.iter_mut().filter_map(Iterator::next).collect(),
                updates: update_pieces.iter_mut().filter_map(Iterator::next).collect(),
                writes: write_pieces.iter_mut().filter_map(Iterator::next).collect(),
            });
            start += len;
        }
    }
    let total: usize = layout.iter().map(|l| l.2).sum();
    let n_threads = if total < PARALLEL_MIN { 1 } else { threads().min(jobs.len()).max(1) };
    let counts = (nr, nu, nw);
    let sums = if wide {
        run_all::<f64, K>(&mut jobs, &layout, counts, kernel, n_threads, total)
    } else {
        run_all::<f32, K>(&mut jobs, &layout, counts, kernel, n_threads, total)
    };
    Ok(sums.iter().sum())
}

fn run_all<T: Float, K: Kernel>(
    jobs: &mut [Job<'_>],
    layout: &[(String, Role, usize)],
    counts: (usize, usize, usize),
    kernel: &K,
    n_threads: usize,
    total: usize,
) -> Vec<f64> {
    if n_threads <= 1 {
        return run_jobs::<T, K>(jobs, layout, counts, kernel);
    }
    let per = total.div_ceil(n_threads);
    let mut groups: Vec<&mut [Job<'_>]> = Vec::with_capacity(n_threads);
    let mut rest: &mut [Job<'_>] = jobs;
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
        let handles: Vec<_> = groups
            .into_iter()
            .map(|g| s.spawn(move || run_jobs::<T, K>(g, layout, counts, kernel)))
            .collect();
        // A panicking kernel is a bug in the caller; re-raise it here.
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    })
}

fn run_jobs<T: Float, K: Kernel>(
    jobs: &mut [Job<'_>],
    layout: &[(String, Role, usize)],
    (nr, nu, nw): (usize, usize, usize),
    kernel: &K,
) -> Vec<f64> {
    let mut rb: Vec<Vec<T>> = vec![Vec::new(); nr];
    let mut ub: Vec<Vec<T>> = vec![Vec::new(); nu];
    let mut wb: Vec<Vec<T>> = vec![Vec::new(); nw];
    let mut sums = Vec::with_capacity(jobs.len());
    for job in jobs.iter_mut() {
        let (name, role, _) = &layout[job.tensor];
        let all_native = job.reads.iter().all(|d| T::native(*d).is_some())
            && job.updates.iter_mut().all(|d| T::native_mut(d).is_some())
            && job.writes.iter_mut().all(|d| T::native_mut(d).is_some());
        // In place when every operand is already in the compute type; else small buffers.
        let step = if all_native { job.len } else { BLOCK };
        let mut acc = 0.0;
        let mut off = 0;
        while off < job.len {
            let len = step.min(job.len - off);
            let mut block = Block {
                name,
                role: *role,
                len,
                in_place: all_native,
                reads: Vec::with_capacity(nr),
                updates: Vec::with_capacity(nu),
                writes: Vec::with_capacity(nw),
            };
            for (buf, d) in rb.iter_mut().zip(&job.reads) {
                match T::native(*d) {
                    Some(s) => block.reads.push(&s[off..off + len]),
                    None => {
                        buf.resize(len, T::ZERO);
                        T::load(*d, off, &mut buf[..len]);
                        block.reads.push(&buf[..len]);
                    }
                }
            }
            let mut converted_u = vec![false; nu];
            for ((buf, d), conv) in
                ub.iter_mut().zip(job.updates.iter_mut()).zip(converted_u.iter_mut())
            {
                if T::native_mut(d).is_some() {
                    if let Some(s) = T::native_mut(d) {
                        block.updates.push(&mut s[off..off + len]);
                    }
                } else {
                    buf.resize(len, T::ZERO);
                    let view = match d {
                        DataMut::F32(v) => DataRef::F32(v),
                        DataMut::BF16(v) => DataRef::BF16(v),
                        DataMut::F64(v) => DataRef::F64(v),
                    };
                    T::load(view, off, &mut buf[..len]);
                    block.updates.push(&mut buf[..len]);
                    *conv = true;
                }
            }
            let mut converted_w = vec![false; nw];
            for ((buf, d), conv) in
                wb.iter_mut().zip(job.writes.iter_mut()).zip(converted_w.iter_mut())
            {
                if T::native_mut(d).is_some() {
                    if let Some(s) = T::native_mut(d) {
                        block.writes.push(&mut s[off..off + len]);
                    }
                } else {
                    buf.resize(len, T::ZERO);
                    block.writes.push(&mut buf[..len]);
                    *conv = true;
                }
            }
            acc += kernel.apply(&mut block);
            drop(block);
            for ((buf, d), conv) in ub.iter().zip(job.updates.iter_mut()).zip(&converted_u) {
                if *conv {
                    T::store(d, off, &buf[..len]);
                }
            }
            for ((buf, d), conv) in wb.iter().zip(job.writes.iter_mut()).zip(&converted_w) {
                if *conv {
                    T::store(d, off, &buf[..len]);
                }
            }
            off += len;
        }
        sums.push(acc);
    }
    sums
}

/// Elements per sub-block of [`accumulate`]: short enough that the accumulator stays in L1,
/// long enough that each input is read in runs the hardware prefetchers follow.
const SUB: usize = 128;

/// `out[k] = Σ_i w_i · inputs[i][k]`, every slice `out.len()` long.
///
/// The building block of every mean in a fused kernel. Short sub-blocks interleave the input
/// streams finely while the accumulator stays in L1, and inputs are folded in four at a time to
/// cut the accumulator's traffic; the loops vectorise. The summation order is fixed, so results
/// are deterministic. (Non-temporal stores for `out`, software prefetching and longer
/// sub-blocks were each measured on the 2-core VM and were no faster.)
///
/// # Panics
/// When a slice is shorter than `out` or `weights` is shorter than `inputs`.
pub fn accumulate<T: Float>(out: &mut [T], inputs: &[&[T]], weights: &[T]) {
    let len = out.len();
    let w = &weights[..inputs.len()];
    let mut acc = [T::ZERO; SUB];
    let mut off = 0;
    while off < len {
        let n = SUB.min(len - off);
        let acc = &mut acc[..n];
        acc.fill(T::ZERO);
        let mut i = 0;
        while i + 4 <= inputs.len() {
            let (x0, x1, x2, x3) = (
                &inputs[i][off..off + n],
                &inputs[i + 1][off..off + n],
                &inputs[i + 2][off..off + n],
                &inputs[i + 3][off..off + n],
            );
            let (w0, w1, w2, w3) = (w[i], w[i + 1], w[i + 2], w[i + 3]);
            for k in 0..n {
                acc[k] += w0 * x0[k] + w1 * x1[k] + w2 * x2[k] + w3 * x3[k];
            }
            i += 4;
        }
        for (x, &wi) in inputs[i..].iter().zip(&w[i..]) {
            for (a, &v) in acc.iter_mut().zip(&x[off..off + n]) {
                *a += wi * v;
            }
        }
        out[off..off + n].copy_from_slice(acc);
        off += n;
    }
}

/// Lanes of the reductions below: enough independent chains to hide add latency and fill a
/// vector register.
const LANES: usize = 8;

/// `Σ_k (a_k − b_k)²` in f64 over slices of one length, in a fixed order (deterministic).
///
/// Eight independent f64 accumulators instead of one chain: a single f64 chain costs one add
/// latency per element, which made kernels with a norm compute-bound.
pub fn sum_sq_diff<T: Float>(a: &[T], b: &[T]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut lanes = [0f64; LANES];
    let (ac, bc) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ar, br) = (ac.remainder(), bc.remainder());
    for (x, y) in ac.zip(bc) {
        for j in 0..LANES {
            let d = (x[j] - y[j]).f64();
            lanes[j] += d * d;
        }
    }
    for (j, (&x, &y)) in ar.iter().zip(br).enumerate() {
        let d = (x - y).f64();
        lanes[j] += d * d;
    }
    lanes.iter().sum()
}

/// True when no value is NaN or infinite; one vectorised pass (no early exit).
pub fn all_finite<T: Float>(v: &[T]) -> bool {
    // 0·x is ±0 for finite x and NaN for NaN or ±∞, so the lanes stay finite iff every x is.
    let mut lanes = [T::ZERO; LANES];
    let c = v.chunks_exact(LANES);
    let r = c.remainder();
    for x in c {
        for j in 0..LANES {
            lanes[j] += x[j] * T::ZERO;
        }
    }
    for (j, &x) in r.iter().enumerate() {
        lanes[j] += x * T::ZERO;
    }
    lanes.iter().all(|l| l.is_finite())
}

struct Finite;

impl Kernel for Finite {
    fn apply<T: Float>(&self, b: &mut Block<'_, T>) -> f64 {
        // Sub-blocks of every operand in turn: several streams in flight read faster than one.
        let mut ok = true;
        let mut off = 0;
        while off < b.len {
            let n = SUB.min(b.len - off);
            for r in &b.reads {
                ok &= all_finite(&r[off..off + n]);
            }
            off += n;
        }
        if ok { 0.0 } else { 1.0 }
    }
}

/// Whether every value in `p` is finite: one parallel, vectorised pass.
pub fn is_finite(p: &ParamSet) -> bool {
    // A single set always matches its own layout, so the error arm cannot occur.
    all_sets_finite(&[p]).unwrap_or(false)
}

/// Whether every value in every set is finite: one parallel pass reading all sets side by
/// side (they must share a layout; dtypes may differ).
pub fn all_sets_finite(sets: &[&ParamSet]) -> Result<bool, ParamError> {
    Ok(fused("all_sets_finite", sets, &mut [], &mut [], &Finite)? == 0.0)
}

struct WeightedSum<'a>(&'a [f64]);

impl Kernel for WeightedSum<'_> {
    fn apply<T: Float>(&self, b: &mut Block<'_, T>) -> f64 {
        let w: Vec<T> = self.0.iter().map(|&w| T::of(w)).collect();
        accumulate(&mut *b.writes[0], &b.reads, &w);
        0.0
    }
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
    fused("weighted_sum", inputs, &mut [], &mut [out], &WeightedSum(weights))?;
    Ok(())
}

struct SquaredDistance;

impl Kernel for SquaredDistance {
    fn apply<T: Float>(&self, b: &mut Block<'_, T>) -> f64 {
        sum_sq_diff(b.reads[0], b.reads[1])
    }
}

/// `Σ (a − b)²` over all elements.
pub fn squared_distance(a: &ParamSet, b: &ParamSet) -> Result<f64, ParamError> {
    fused("squared_distance", &[a, b], &mut [], &mut [], &SquaredDistance)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Data;

    fn filled(n: usize, dtype: DType, f: impl Fn(usize) -> f64) -> ParamSet {
        let mut p = ParamSet::new();
        let third = n / 3;
        let a: Vec<f64> = (0..third).map(&f).collect();
        let b: Vec<f64> = (third..n).map(&f).collect();
        p.insert("a", vec![a.len()], Role::Full, Data::from_f64(dtype, &a)).unwrap();
        p.insert("b.lora_gate", vec![b.len()], Role::SoraGate, Data::from_f64(dtype, &b)).unwrap();
        p
    }

    #[test]
    fn weighted_sum_matches_scalar_loop_in_every_dtype_mix_and_thread_count() {
        let n = 300_001; // crosses pieces, blocks and the parallel threshold
        let w = [0.1, 0.2, 0.3, 0.4];
        for (in_dt, out_dt, tol) in [
            (DType::F32, DType::F32, 1e-5),
            (DType::F32, DType::F64, 1e-5),
            (DType::BF16, DType::F32, 1e-5),
            (DType::F64, DType::F64, 1e-12),
            (DType::F32, DType::BF16, 1e-2),
        ] {
            let xs: Vec<ParamSet> =
                (0..4).map(|i| filled(n, in_dt, |k| ((k * (i + 3)) % 97) as f64 * 0.5)).collect();
            let refs: Vec<&ParamSet> = xs.iter().collect();
            let mut outs = Vec::new();
            for t in [1, 2, 3] {
                set_threads(t);
                let mut out = xs[0].zeros_like(Some(out_dt));
                weighted_sum(&mut out, &refs, &w).unwrap();
                outs.push(out);
            }
            set_threads(0);
            assert_eq!(outs[0], outs[1]);
            assert_eq!(outs[0], outs[2]);
            for (name, t) in outs[0].iter() {
                let got = t.to_f64_vec();
                let ins: Vec<Vec<f64>> =
                    xs.iter().map(|x| x.get(name).unwrap().to_f64_vec()).collect();
                for k in (0..got.len()).step_by(997) {
                    let want: f64 = (0..4).map(|i| w[i] * ins[i][k]).sum();
                    assert!(
                        (got[k] - want).abs() <= tol * want.abs().max(1.0),
                        "{in_dt}->{out_dt} {name}[{k}]: {} vs {want}",
                        got[k]
                    );
                }
            }
        }
    }

    struct Flip;
    impl Kernel for Flip {
        fn apply<T: Float>(&self, b: &mut Block<'_, T>) -> f64 {
            let s = if b.role == Role::SoraGate { -T::ONE } else { T::ONE };
            for k in 0..b.len {
                b.updates[0][k] = s * (b.updates[0][k] + b.reads[0][k]);
            }
            b.len as f64
        }
    }

    #[test]
    fn block_sees_role_updates_are_stored_and_sums_add_up() {
        for dt in [DType::BF16, DType::F32, DType::F64] {
            let mut u = filled(1000, dt, |k| (k % 7) as f64);
            let z = filled(1000, DType::F32, |_| 1.0);
            let n = fused("t", &[&z], &mut [&mut u], &mut [], &Flip).unwrap();
            assert_eq!(n, 1000.0);
            assert_eq!(u.get("a").unwrap().data().get(5), Some(6.0));
            assert_eq!(
                u.get("b.lora_gate").unwrap().data().get(0),
                Some(-(f64::from(333 % 7) + 1.0))
            );
            assert_eq!(u.get("a").unwrap().dtype(), dt);
        }
    }

    #[test]
    fn accumulate_matches_a_scalar_loop_for_every_input_count_and_length() {
        // Input counts on both sides of the four-at-a-time fold, lengths across sub-blocks.
        for inputs in 1..=9usize {
            for len in [1usize, 7, SUB - 1, SUB, SUB + 1, 3 * SUB + 5] {
                let xs: Vec<Vec<f64>> = (0..inputs)
                    .map(|i| (0..len).map(|k| ((k * 7 + i * 13) % 29) as f64 - 14.0).collect())
                    .collect();
                let w: Vec<f64> = (0..inputs).map(|i| 0.25 * (i as f64 + 1.0)).collect();
                let refs: Vec<&[f64]> = xs.iter().map(Vec::as_slice).collect();
                let mut out = vec![f64::NAN; len];
                accumulate(&mut out, &refs, &w);
                for k in 0..len {
                    let want: f64 = (0..inputs).map(|i| w[i] * xs[i][k]).sum();
                    assert!((out[k] - want).abs() < 1e-12, "{inputs} inputs, len {len}, [{k}]");
                }
            }
        }
    }

    #[test]
    fn reductions_see_every_element_including_the_tail() {
        for len in [0usize, 1, LANES - 1, LANES, LANES + 1, 1000] {
            let a: Vec<f32> = (0..len).map(|k| k as f32 * 0.5).collect();
            let b: Vec<f32> = (0..len).map(|k| (k % 3) as f32).collect();
            let want: f64 =
                a.iter().zip(&b).map(|(x, y)| (f64::from(*x) - f64::from(*y)).powi(2)).sum();
            assert!((sum_sq_diff(&a, &b) - want).abs() <= 1e-9 * want.max(1.0), "len {len}");
            assert!(all_finite(&a), "len {len}");
            for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
                for at in [0, len / 2, len.saturating_sub(1)] {
                    if len == 0 {
                        continue;
                    }
                    let mut c = a.clone();
                    c[at] = bad;
                    assert!(!all_finite(&c), "len {len}: {bad} at {at} missed");
                }
            }
        }
        // Huge but finite values do not overflow the check (0·x is exact).
        assert!(all_finite(&[f32::MAX; 17]));
    }

    #[test]
    fn parallel_finite_check_finds_one_bad_value_in_any_dtype() {
        for dt in [DType::BF16, DType::F32, DType::F64] {
            let n = 300_001;
            let good = filled(n, dt, |k| (k % 11) as f64);
            assert!(is_finite(&good), "{dt}");
            assert!(good.check_finite().is_ok());
            for at in [0, 123_456, n - 1] {
                let mut v: Vec<f64> = (0..n).map(|k| (k % 11) as f64).collect();
                v[at] = f64::NAN;
                let bad = filled(n, dt, |k| v[k]);
                assert!(!is_finite(&bad), "{dt}: NaN at {at} missed");
                let err = bad.check_finite().unwrap_err().to_string();
                let (name, index) =
                    if at < n / 3 { ("a", at) } else { ("b.lora_gate", at - n / 3) };
                assert!(err.contains(name) && err.contains(&index.to_string()), "{dt}: {err}");
                // Side by side with good sets of another dtype, in any position.
                let other = filled(n, DType::F32, |k| k as f64);
                assert!(all_sets_finite(&[&good, &other]).unwrap());
                assert!(!all_sets_finite(&[&other, &good, &bad]).unwrap(), "{dt}: at {at}");
            }
        }
        let short = filled(10, DType::F32, |k| k as f64);
        let long = filled(11, DType::F32, |k| k as f64);
        assert!(!short.same_layout(&long));
        assert!(all_sets_finite(&[&short, &long]).is_err());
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
