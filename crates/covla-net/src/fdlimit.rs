//! The process's file-descriptor budget, so that connections can never take the descriptors a
//! server needs for its checkpoints, registry and datasets.
//!
//! With the common soft limit of 1,024 and a connection cap of 1,024, a flood of bare TCP
//! connections used every descriptor: `covla server` then failed its round-2 checkpoint with
//! "Too many open files" and exited. At start the soft limit is raised to the hard one, and
//! the connection cap is sized from what is left after [`RESERVED_FDS`].

/// Descriptors kept back for everything but connections: checkpoint generations, the registry
/// re-read every 2 s, dataset and video files, the listening sockets, the runtime's own.
pub const RESERVED_FDS: u64 = 256;

/// Raises the soft RLIMIT_NOFILE to the hard limit (once per process is enough; later calls
/// change nothing) and returns the soft limit in force, or `None` where it cannot be read.
#[cfg(target_os = "linux")]
#[allow(unsafe_code)]
pub fn raise_nofile() -> Option<u64> {
    let mut lim = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit writes one `rlimit` through a pointer to a live, properly aligned
    // local of exactly that type, and reads nothing else; RLIMIT_NOFILE is a valid resource.
    if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) } != 0 {
        return None;
    }
    if lim.rlim_cur < lim.rlim_max {
        let raised = libc::rlimit { rlim_cur: lim.rlim_max, rlim_max: lim.rlim_max };
        // SAFETY: setrlimit only reads the `rlimit` behind a pointer to a live local; raising
        // the soft limit up to the hard one is always permitted, and on failure nothing
        // changes (the old limit stays, which is reported below).
        if unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &raised) } == 0 {
            lim = raised;
        }
    }
    Some(lim.rlim_cur)
}

/// Elsewhere the limit is not read: the configured cap stands.
#[cfg(not(target_os = "linux"))]
pub fn raise_nofile() -> Option<u64> {
    None
}

/// The connection cap to use: `wanted`, lowered so that connections leave [`RESERVED_FDS`]
/// descriptors under the soft limit `nofile` (at least 16 connections).
pub fn connection_budget(wanted: usize, nofile: Option<u64>) -> usize {
    match nofile {
        Some(n) => {
            let room = n.saturating_sub(RESERVED_FDS).max(16);
            wanted.min(usize::try_from(room).unwrap_or(usize::MAX)).max(1)
        }
        None => wanted.max(1),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cap_leaves_the_reserve_under_the_limit() {
        assert_eq!(connection_budget(1024, Some(1024)), 768);
        assert_eq!(connection_budget(1024, Some(20_000)), 1024);
        assert_eq!(connection_budget(1024, Some(100)), 16);
        assert_eq!(connection_budget(8, None), 8);
        let now = raise_nofile();
        assert!(now.is_none_or(|n| n >= 16), "{now:?}");
        assert_eq!(raise_nofile(), now, "a second raise changes nothing");
    }
}
