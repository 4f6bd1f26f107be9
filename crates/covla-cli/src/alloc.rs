//! The process's allocator: the system allocator, asking Linux for transparent huge pages on
//! blocks of 32 MiB and more (parameter sets, uploads, checkpoints, optimizer state).
//!
//! With THP in `madvise` mode (the usual default), large buffers are backed by 4 KiB pages:
//! filling a fresh 400 MB upload takes about 100 000 page faults and freeing it as many page
//! releases. Measured on the 2-core VM: freeing ten 400 MB buffers took 0.48 s with 4 KiB pages
//! and 0.02 s with huge pages. Small allocations are untouched.
#![allow(unsafe_code)] // a GlobalAlloc is an unsafe trait; each use is argued below

use std::alloc::{GlobalAlloc, Layout, System};

/// [`System`] plus `madvise(MADV_HUGEPAGE)` on large blocks.
pub struct HugePages;

/// Blocks below this size are left as the system allocator made them. (glibc serves blocks of
/// this size and above from their own mappings, never from the shared heap.)
const HUGE_MIN: usize = 32 << 20;

#[cfg(target_os = "linux")]
fn advise(ptr: *mut u8, size: usize) {
    const HUGE_PAGE: usize = 2 << 20;
    if ptr.is_null() || size < HUGE_MIN {
        return;
    }
    let start = (ptr as usize).next_multiple_of(HUGE_PAGE);
    let end = (ptr as usize).saturating_add(size) / HUGE_PAGE * HUGE_PAGE;
    if end > start {
        // SAFETY: [start, end) lies inside the `size`-byte block the system allocator just
        // returned, so it is mapped memory this process owns. MADV_HUGEPAGE only changes how
        // the kernel backs those pages; it never changes their contents or validity, and a
        // failure (for example THP disabled) leaves everything as it was, so the result is
        // ignored.
        unsafe {
            libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE);
        }
    }
}

#[cfg(not(target_os = "linux"))]
fn advise(_ptr: *mut u8, _size: usize) {}

// SAFETY: every method forwards its arguments unchanged to `System`, which upholds the
// GlobalAlloc contract, and returns its result unchanged; `advise` never reads or writes the
// memory and never frees or moves it.
unsafe impl GlobalAlloc for HugePages {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: the caller's guarantees for `alloc` are passed on as they are.
        let p = unsafe { System.alloc(layout) };
        advise(p, layout.size());
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        // SAFETY: as for `alloc`.
        let p = unsafe { System.alloc_zeroed(layout) };
        advise(p, layout.size());
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System` through this allocator with this `layout`.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: `ptr` came from `System` through this allocator with this `layout`; the
        // caller guarantees `new_size` is valid for it.
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        advise(p, new_size);
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn large_and_small_blocks_round_trip_their_contents() {
        for size in [16usize, 4096, HUGE_MIN - 1, HUGE_MIN, HUGE_MIN + 3 * 4096 + 5] {
            let layout = Layout::from_size_align(size, 64).unwrap();
            // SAFETY: non-zero size; the block is written and read within its bounds and
            // freed once with its layout.
            unsafe {
                let p = HugePages.alloc_zeroed(layout);
                assert!(!p.is_null());
                assert_eq!(*p.add(size - 1), 0);
                *p.add(size / 2) = 7;
                let q = HugePages.realloc(p, layout, size * 2);
                assert!(!q.is_null());
                assert_eq!(*q.add(size / 2), 7);
                HugePages.dealloc(q, Layout::from_size_align(size * 2, 64).unwrap());
            }
        }
    }
}
