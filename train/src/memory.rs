//! The C heap's policy for the trainer's allocation pattern.
//!
//! Every minibatch allocates and frees the same few-megabyte tensors
//! (activations, gradients, gathered images). glibc serves a block above its
//! mmap threshold with a fresh `mmap` and unmaps it on free, so the next
//! minibatch faults every page in again (and the kernel zeroes it): in `perf`
//! of a DAgger iteration the page-fault path was most of the trainer's 15.7%
//! kernel time (research/0050). [`keep_freed_memory`] raises the threshold to
//! glibc's maximum and keeps freed memory in the heap, so those blocks are
//! reused. What is computed is unchanged: only where the bytes live.

/// Blocks up to this size come from the heap, not from their own `mmap`: the
/// ceiling glibc's dynamic threshold would grow to on 64-bit
/// (`DEFAULT_MMAP_THRESHOLD_MAX`), above the trainer's largest minibatch
/// tensors (a 128-image batch of 64x64 RGB floats is 6 MiB).
pub const MMAP_THRESHOLD: i32 = 32 << 20;
/// Freed memory at the top of a heap is returned to the system only past this.
pub const TRIM_THRESHOLD: i32 = 1 << 30;

/// Raises the mmap threshold and the trim threshold of the C heap (used by
/// libtorch) for this process. Returns whether glibc accepted both; elsewhere
/// (not glibc) nothing is changed and it returns false.
pub fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only sets allocator parameters; it is called before
        // the trainer's threads start.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Blocks that glibc serves with their own mmap, now.
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn mmapped_blocks() -> usize {
        // SAFETY: mallinfo2 only reads the allocator's counters.
        unsafe { libc::mallinfo2().hblks }
    }

    /// The check below in a process of its own: the allocator's counters are
    /// the whole process's, and the other tests allocate beside it.
    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn a_minibatch_sized_block_comes_from_the_heap() {
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["memory::tests::heap_check_alone", "--exact", "--ignored"])
            .args(["--test-threads=1", "--nocapture"])
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success() && stdout.contains("1 passed"),
            "{stdout}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }

    #[test]
    #[ignore = "run alone, in its own process, by a_minibatch_sized_block_comes_from_the_heap"]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn heap_check_alone() {
        assert!(keep_freed_memory());
        // SAFETY: a plain malloc/free pair of a block this test owns; the pages
        // are written so that they are really in use.
        unsafe {
            let before = mmapped_blocks();
            let n = 16 << 20; // 16 MiB: mmapped under glibc's default policy
            let p = libc::malloc(n) as *mut u8;
            assert!(!p.is_null());
            std::ptr::write_bytes(p, 1, n);
            assert_eq!(mmapped_blocks(), before, "a 16 MiB block was mmapped");
            libc::free(p as *mut libc::c_void);
            // above the threshold a block still gets its own mapping
            let big = (MMAP_THRESHOLD as usize) * 2;
            let q = libc::malloc(big);
            assert!(!q.is_null());
            assert_eq!(
                mmapped_blocks(),
                before + 1,
                "a 64 MiB block was not mmapped"
            );
            libc::free(q);
            assert_eq!(mmapped_blocks(), before);
        }
    }
}
