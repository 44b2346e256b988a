//! glibc's allocator tuned for training steps.
//!
//! A candle training step allocates and frees hundreds of tensors of 0.1-20 MB. glibc's default
//! serves many of them from fresh `mmap`ed pages and returns them on free, so a step pays page
//! faults and page zeroing for them. Keeping blocks of up to 32 MB in the heap and never
//! trimming it removes most of that cost (12-24% of a student's training step, measured with
//! `cargo run --release -p tasktokens-model --example train_step -- 512 40` with and without
//! the equivalent `MALLOC_*` variables), at the price of the process keeping its peak heap.

/// Keeps freed blocks up to 32 MB in the process heap (glibc's `M_MMAP_THRESHOLD`) and the heap
/// untrimmed (`M_TRIM_THRESHOLD`), unless the user set either through glibc's
/// `MALLOC_MMAP_THRESHOLD_` / `MALLOC_TRIM_THRESHOLD_` variables. Does nothing off glibc.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let set_by_user = ["MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"]
            .iter()
            .any(|v| std::env::var_os(v).is_some());
        if !set_by_user {
            // SAFETY: `mallopt` only changes allocator parameters; both values are in range
            // (glibc accepts mmap thresholds up to 32 MB on 64-bit targets).
            unsafe {
                libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
                libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
            }
        }
    }
}
