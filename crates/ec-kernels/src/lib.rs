//! Fused CPU kernels for training and sampling: candle custom ops with hand-written backward
//! passes, parallel with rayon.
//!
//! Stock candle 0.11 spends most of a transformer training step in single-threaded element-wise
//! and broadcast ops and their backward passes, and in batched small matmuls that get slower on
//! two threads (rust-stack-notes). Each kernel here replaces a chain of such ops with one pass
//! each way. Every kernel has a `*_reference` twin composed from candle ops; the tests hold the
//! values and gradients of the two together.
//!
//! [`seeded_var_builder`] (reproducible initialisation, candle's CPU RNG cannot be seeded) lives
//! here too: the denoiser and DLP both build on it.
//!
//! All kernels take f32 tensors on the CPU; [`supported`] says whether a tensor qualifies (the
//! callers fall back to the reference ops otherwise, e.g. for f64 checks or a GPU device).

mod adam;
mod alloc;
mod attention;
pub mod checkpoint;
mod conv;
mod cpu;
mod group_norm;
mod linear;
mod math;
mod norm;
mod pad;
mod pointwise;
mod seeded;
mod sgemm;
#[cfg(test)]
mod test_util;

pub use adam::{AdamStep, adam_step, adam_step_reference};
pub use alloc::retain_freed_memory;
pub use attention::{attention, attention_reference};
pub use conv::{conv2d, conv2d_reference};
pub use group_norm::{group_norm, group_norm_reference};
pub use linear::{PackedLinear, linear, linear_reference};
pub use norm::{ln_modulate, ln_modulate_reference};
pub use pad::{pad_replicate, pad_replicate_reference};
pub use pointwise::{
    bias_gelu, bias_gelu_reference, gated_residual, gated_residual_reference, relu, relu_reference,
};
pub use seeded::seeded_var_builder;

/// Whether the fused kernels can run on `t` (f32 on the CPU).
pub fn supported(t: &candle_core::Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == candle_core::DType::F32
}

/// Which implementation of the hot ops a model (the denoiser, DLP) runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Kernels {
    /// The fused kernels of this crate where they apply (f32 on the CPU), the composed ops
    /// elsewhere.
    #[default]
    Fused,
    /// Only ops composed from candle primitives: the reference the fused kernels are checked
    /// against, and what runs on other devices and dtypes.
    Reference,
}

impl Kernels {
    /// Whether the fused kernels run on `x`.
    pub fn fused_for(self, x: &candle_core::Tensor) -> bool {
        self == Kernels::Fused && supported(x)
    }
}

/// Runs `f` on a thread of rayon's pool (directly if already on one), with the pool's other
/// threads kept awake until `f` returns.
///
/// The kernels' parallel regions are short (tens of microseconds at batch 1) and the serial
/// stretches between them longer than rayon's idle threads spin before sleeping (33 yields):
/// they slept and were woken some 18 times per transformer layer, and the futex round trips
/// were a tenth of sampling. Here the calling thread works on pool thread `W` while every
/// other pool thread runs a spinner that steals and runs work the moment it appears (as an
/// OpenMP runtime's threads spin between regions). Wrap whole steps (a training step, a
/// sampling loop) in it. The first call also tunes malloc ([`retain_freed_memory`]).
pub fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    use std::sync::atomic::{AtomicBool, Ordering};
    retain_freed_memory();
    if rayon::current_thread_index().is_some() {
        return f();
    }
    /// Ends the spinners when `f` returns or unwinds.
    struct Done<'a>(&'a AtomicBool);
    impl Drop for Done<'_> {
        fn drop(&mut self) {
            self.0.store(true, Ordering::Release);
        }
    }
    let done = AtomicBool::new(false);
    rayon::scope(|s| {
        let owner = rayon::current_thread_index();
        for _ in 1..rayon::current_num_threads() {
            let done = &done;
            s.spawn(move |_| {
                // A spinner popped by the thread running `f` (while it waits inside a join)
                // must return at once: spinning there would wait for `f`, below it on the stack.
                if rayon::current_thread_index() == owner {
                    return;
                }
                while !done.load(Ordering::Acquire) {
                    if !matches!(rayon::yield_now(), Some(rayon::Yield::Executed)) {
                        std::hint::spin_loop();
                    }
                }
            });
        }
        let _done = Done(&done);
        f()
    })
}
