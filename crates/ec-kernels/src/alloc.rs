//! Keeping freed memory in the process, so that a step's buffers are recycled rather than
//! faulted in afresh.
//!
//! glibc's malloc serves blocks above its mmap threshold (128 KiB at first, raised as such
//! blocks are freed) with fresh mappings, and gives the top of a heap back to the kernel once
//! more than twice that lies free. A sampling step allocates and frees tens of megabytes of
//! activations, so at batch 1 the kernel zeroed and mapped some 8,000 pages per T=5 sample,
//! a tenth of the time (`perf stat -e page-faults`). Raising both thresholds once keeps the
//! pages in the process: the steady state allocates from memory it already holds.

use std::sync::Once;

/// Blocks up to this size come from the heap (glibc's largest allowed mmap threshold on 64-bit).
const MMAP_THRESHOLD: i32 = 32 << 20;
/// Free memory at the top of a heap kept before it is returned to the kernel.
const TRIM_THRESHOLD: i32 = 512 << 20;

/// Set `EC_MALLOC_DEFAULTS=1` to leave glibc's malloc settings alone.
const OPT_OUT_VAR: &str = "EC_MALLOC_DEFAULTS";

static TUNE: Once = Once::new();

/// Raises glibc's mmap and trim thresholds, once per process, unless [`OPT_OUT_VAR`] is set.
/// Called by [`crate::on_pool`], so every training step and sampling loop gets it; a no-op
/// outside glibc targets. The cost is that up to 512 MiB per malloc arena that a step freed
/// stays mapped until the process needs it again.
pub fn retain_freed_memory() {
    TUNE.call_once(|| {
        if std::env::var_os(OPT_OUT_VAR).is_some() {
            return;
        }
        #[cfg(all(target_os = "linux", target_env = "gnu"))]
        // SAFETY: mallopt only changes malloc's parameters; it is thread-safe and these
        // values are within glibc's accepted ranges.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
            libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD);
        }
    });
}
