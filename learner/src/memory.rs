//! Keeps the memory of freed tensors in the process for the next update.
//!
//! libtorch allocates every activation, gradient and temporary of an update with the C
//! library's `malloc` and frees it a few milliseconds later. With glibc's defaults most of those
//! megabyte-sized blocks go back to the kernel when freed (blocks above the mmap threshold are
//! unmapped, a heap top above the trim threshold is released), so the next update takes them
//! again one page fault per 4 KiB page: 5 000–7 000 faults per batch-128 update
//! (`learner/tests/freed_memory_is_reused.rs`), and 33–37 instead of 43–53 updates/s in the
//! learner benchmark on the 2-core VM of `BENCHMARKS.md`. [`keep_freed_memory`] raises both
//! thresholds once at start-up so the blocks are reused instead; the process then holds on to
//! its peak working set (tens of MB for the paper's networks).
//!
//! The same settings can be given to any glibc program without code, as
//! [`GLIBC_TUNABLES`] (the learner benchmark gives them to its Stable-Baselines3 peer to show
//! the share of the difference they make).

/// Blocks up to this size come from the heap, never their own mapping (glibc's ceiling).
pub const MMAP_THRESHOLD: i32 = 32 << 20;
/// Free memory at the top of a heap is released only above this.
pub const TRIM_THRESHOLD: i32 = 1 << 30;
/// Extra memory taken each time a heap grows, so growth is rare.
pub const TOP_PAD: i32 = 64 << 20;

/// [`keep_freed_memory`]'s settings in glibc's environment form, for other processes.
pub const GLIBC_TUNABLES: &str = "glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=1073741824:glibc.malloc.top_pad=67108864";

/// Applies the thresholds to this process's allocator (glibc on Linux; elsewhere nothing to do).
/// Call it once at start-up, before other threads are started (glibc marks `mallopt`
/// MT-Unsafe). Returns whether every setting was accepted.
pub fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        [(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD), (libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD), (libc::M_TOP_PAD, TOP_PAD)].into_iter().all(|(param, value)| {
            // SAFETY: mallopt only changes allocator parameters; a value out of range is refused
            // (0 returned). Callers run it before starting threads, as documented above.
            #[allow(unsafe_code)]
            let accepted = unsafe { libc::mallopt(param, value) };
            accepted == 1
        })
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_environment_form_says_the_same() {
        assert_eq!(
            GLIBC_TUNABLES,
            format!("glibc.malloc.mmap_threshold={MMAP_THRESHOLD}:glibc.malloc.trim_threshold={TRIM_THRESHOLD}:glibc.malloc.top_pad={TOP_PAD}")
        );
    }
}
