//! Access to candle's CPU storage, strided matrix views, and a raw pointer that
//! rayon tasks may share when they write disjoint parts of one buffer.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, Error, Layout, Result, Storage, Tensor};

/// The contiguous f32 data of a CPU storage seen through `layout`.
pub(crate) fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        return Err(Error::Msg(format!("{what}: expected f32, got {:?}", s.dtype())));
    };
    let (a, b) = l
        .contiguous_offsets()
        .ok_or_else(|| Error::Msg(format!("{what}: expected a contiguous tensor")))?;
    Ok(&v[a..b])
}

/// Runs `f` on the contiguous f32 data of `t` (copied first if `t` is strided).
pub(crate) fn with_f32<R>(
    t: &Tensor,
    what: &str,
    f: impl FnOnce(&[f32]) -> Result<R>,
) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(s) => f(f32_slice(s, layout, what)?),
        _ => Err(Error::Msg(format!("{what}: the fused kernels run on the CPU only"))),
    }
}

/// Rows per rayon task of the row-parallel kernels (`ln_modulate`, `gated_residual`,
/// `bias_gelu`): a task of one 256-wide row cost more to schedule than to run.
pub(crate) const ROWS_PER_TASK: usize = 16;

/// A raw pointer rayon tasks can share. Every task must write a part of the buffer no other
/// task touches; the buffer must outlive the parallel region.
#[derive(Clone, Copy)]
pub(crate) struct SendPtr(*mut f32);

// SAFETY: the pointer is only dereferenced for disjoint writes inside a parallel region that
// the owning buffer outlives (see the type's contract).
unsafe impl Send for SendPtr {}
// SAFETY: as above.
unsafe impl Sync for SendPtr {}

impl SendPtr {
    pub(crate) fn new(v: &mut [f32]) -> Self {
        Self(v.as_mut_ptr())
    }

    /// A pointer into a buffer being filled (e.g. inside [`written_by`]).
    pub(crate) fn from_raw(p: *mut f32) -> Self {
        Self(p)
    }

    /// The pointer `offset` elements further. A method (not field access), so that closures
    /// capture the whole `SendPtr` and not its non-`Send` field.
    pub(crate) fn at(self, offset: usize) -> *mut f32 {
        // SAFETY: callers stay inside the buffer the pointer came from.
        unsafe { self.0.add(offset) }
    }
}

/// A matrix view: base pointer and row / column strides in elements.
#[derive(Clone, Copy)]
pub(crate) struct View {
    pub ptr: *const f32,
    pub rs: usize,
    pub cs: usize,
}

// SAFETY: a view is only read through, while the buffer it points into outlives the parallel
// region and nobody writes it.
unsafe impl Send for View {}
// SAFETY: as above.
unsafe impl Sync for View {}

impl View {
    pub(crate) fn rows(ptr: *const f32, rs: usize) -> Self {
        Self { ptr, rs, cs: 1 }
    }

    /// The transpose of a row-major view with row stride `rs`.
    pub(crate) fn transposed(ptr: *const f32, rs: usize) -> Self {
        Self { ptr, rs: 1, cs: rs }
    }
}

/// A vector of `n` values that `fill` initialises through the raw pointer it is given, without
/// zeroing it first (zeroing outputs was a tenth of a training step).
///
/// # Safety
/// `fill` must write every one of the `n` elements (e.g. an [`crate::sgemm::sgemm`] call with
/// `accumulate == false` over the whole buffer) and must not read any before writing it.
pub(crate) unsafe fn written_by(n: usize, fill: impl FnOnce(*mut f32)) -> Vec<f32> {
    let mut v = Vec::with_capacity(n);
    fill(v.as_mut_ptr());
    // SAFETY: the caller's contract: all n elements are initialised.
    unsafe { v.set_len(n) };
    v
}
