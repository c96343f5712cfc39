//! Allocator tuning for processes that move multi-megabyte messages.
//!
//! glibc serves allocations above `M_MMAP_THRESHOLD` (128 KiB, adapting up to 32 MiB)
//! with fresh `mmap`s and returns them with `munmap` on free, so every 16 MB cloud buffer
//! is page-faulted in again: ~4,000 faults, ~10 ms, more than the copy itself. Raising
//! the threshold keeps such buffers in the heap, where the next message of the same size
//! reuses already-mapped pages. The trim threshold is raised with it so that freeing one
//! cloud does not hand the pages straight back.

use std::sync::Once;

static TUNE: Once = Once::new();

/// Idempotent; called when a graph context is built.
pub fn tune_for_large_messages() {
    TUNE.call_once(|| {
        #[cfg(all(target_os = "linux", target_env = "gnu"))]
        // SAFETY: mallopt only changes glibc malloc parameters; it is called once, before
        // this process moves messages, and has no memory-safety preconditions.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
            libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        }
    });
}
