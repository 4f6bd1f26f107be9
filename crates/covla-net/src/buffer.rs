//! Receive buffers for whole payloads.
//!
//! A payload is reassembled into one buffer reserved at its declared size. At hundreds of MiB
//! that buffer is fresh memory every round (the allocator maps and unmaps it), so filling it
//! takes a page fault and a page clear per 4 KiB: on the 2-core VM of docs/benchmarks.md
//! about a tenth of a 400 MiB pull's cycles. Linux backs a range with 2 MiB pages when asked
//! (`madvise(MADV_HUGEPAGE)`, honoured when transparent huge pages are `always` or
//! `madvise`, the usual default), which takes 512 times fewer faults. Smaller buffers are
//! left alone: a huge page there would only waste memory.

/// Buffers at least this large are backed by huge pages where the kernel allows.
pub const HUGE_PAGE_MIN_BYTES: usize = 8 << 20;

/// An empty buffer with room for `capacity` bytes, asked to be backed by huge pages when it is
/// at least [`HUGE_PAGE_MIN_BYTES`] (Linux; elsewhere a plain reservation). Untouched
/// capacity stays address space only, as with `Vec::with_capacity`: a peer that declares much
/// and sends little costs at most one huge page more than what it sent.
pub fn payload_buffer(capacity: usize) -> Vec<u8> {
    let mut v = Vec::with_capacity(capacity);
    if capacity >= HUGE_PAGE_MIN_BYTES {
        advise_huge_pages(&mut v);
    }
    v
}

#[cfg(target_os = "linux")]
#[allow(unsafe_code)]
fn advise_huge_pages(v: &mut Vec<u8>) {
    const PAGE: usize = 4096;
    let start = v.as_mut_ptr() as usize;
    let end = start + v.capacity();
    // madvise wants a page-aligned start; round inwards so the range stays inside the buffer.
    let first = start.div_ceil(PAGE) * PAGE;
    let last = end / PAGE * PAGE;
    if last <= first {
        return;
    }
    // SAFETY: [first, last) lies within the Vec's own allocation (rounded inwards), which
    // stays alive and unmoved for the call. MADV_HUGEPAGE is advice only: it changes how the
    // kernel backs pages not yet faulted, never their contents, validity or permissions, so
    // no Rust reference or invariant can observe it. A refusal (EINVAL where THP is off)
    // leaves the mapping as it was, so the return value is deliberately ignored.
    let ptr = v.as_mut_ptr().wrapping_add(first - start).cast::<libc::c_void>();
    let _ = unsafe { libc::madvise(ptr, last - first, libc::MADV_HUGEPAGE) };
}

#[cfg(not(target_os = "linux"))]
fn advise_huge_pages(_v: &mut Vec<u8>) {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reserves_the_capacity_and_holds_what_is_written() {
        for cap in [0, 1, 4095, HUGE_PAGE_MIN_BYTES, HUGE_PAGE_MIN_BYTES + 12_345] {
            let mut v = payload_buffer(cap);
            assert!(v.is_empty() && v.capacity() >= cap, "{cap}");
            let data: Vec<u8> = (0..cap).map(|i| (i % 251) as u8).collect();
            let before = v.as_ptr();
            v.extend_from_slice(&data);
            assert_eq!(v, data, "{cap}");
            if cap > 0 {
                assert_eq!(v.as_ptr(), before, "{cap}: filled without regrowing");
            }
        }
    }
}
