//! Fused multi-head self-attention (no mask, no bias), forward and backward.
//!
//! Stock candle runs attention as a batched matmul, a softmax and another batched matmul, each
//! over `[B, heads, T, T]`, and its batched small matmuls are slower on two threads than on one.
//! Here one rayon task per (sample, head) does the whole head with single-threaded `gemm` calls
//! on strided views of the packed `qkv` input: no head split, no transposes, no copies. The
//! softmax probabilities are kept from the forward pass for the backward pass.

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp1, Error, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::cpu::{SendPtr, View, f32_slice, with_f32, written_by};
use crate::math;
use crate::sgemm::{Epilogue, prepack, sgemm, sgemm_prepacked};

/// `softmax(q·kᵀ/√hd)·v` for every head.
///
/// # Shapes
/// - `qkv`: `[B, T, 3·D]`, the query, key and value projections side by side (`[q | k | v]`),
///   each `D = heads · hd` wide with head `h` in columns `h·hd .. (h+1)·hd`; f32 on the CPU
/// - returns `[B, T, D]` with the heads side by side in the same order
///
/// When `qkv` is not tracked for gradients (sampling), no probabilities are kept: each head
/// runs in blocks of [`ROW_BLOCK`] query rows whose scores stay in L1.
pub fn attention(qkv: &Tensor, heads: usize) -> Result<Tensor> {
    qkv.apply_op1(Attention { heads, keep_probs: qkv.track_op(), probs: Mutex::new(None) })
}

/// Query rows per block of the inference path: 24 rows of a few hundred scores fit in L1.
const ROW_BLOCK: usize = 24;

struct Attention {
    heads: usize,
    /// Keep the probabilities for a backward pass (the input is tracked).
    keep_probs: bool,
    /// `[B, heads, T, T]` softmax probabilities of the forward pass.
    probs: Mutex<Option<Vec<f32>>>,
}

/// Sizes of one call.
#[derive(Clone, Copy)]
struct Dims {
    b: usize,
    t: usize,
    d: usize,
    heads: usize,
    hd: usize,
}

impl Dims {
    fn of(shape: &Shape, heads: usize) -> Result<Self> {
        let (b, t, d3) = shape.dims3()?;
        if heads == 0 || d3 % 3 != 0 || (d3 / 3) % heads != 0 {
            return Err(Error::Msg(format!(
                "attention: qkv must be [B, T, 3·D] with D divisible by heads = {heads}, got {shape:?}"
            )));
        }
        let d = d3 / 3;
        Ok(Self { b, t, d, heads, hd: d / heads })
    }

    fn scale(&self) -> f32 {
        1.0 / (self.hd as f32).sqrt()
    }

    /// Offsets of head `h`'s q, k and v columns in sample `bi` of `qkv`.
    fn qkv_offsets(&self, bi: usize, h: usize) -> [usize; 3] {
        let base = bi * self.t * 3 * self.d + h * self.hd;
        [base, base + self.d, base + 2 * self.d]
    }

    /// Offset of head `h`'s columns in sample `bi` of the output.
    fn out_offset(&self, bi: usize, h: usize) -> usize {
        bi * self.t * self.d + h * self.hd
    }
}

/// `dst (+)= beta · lhs · rhs`, single-threaded (the callers run one task per head).
///
/// # Safety
/// As [`sgemm`].
#[allow(clippy::too_many_arguments)]
unsafe fn mm(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    lhs: View,
    rhs: View,
    beta: f32,
) {
    // SAFETY: forwarded.
    unsafe { sgemm(m, n, k, lhs, rhs, dst, dst_rs, accumulate, false) };
    if beta != 1.0 {
        for r in 0..m {
            // SAFETY: row r of dst has n elements.
            let row = unsafe { std::slice::from_raw_parts_mut(dst.add(r * dst_rs), n) };
            row.iter_mut().for_each(|v| *v *= beta);
        }
    }
}

/// In-place `softmax(scale · row)` of each `t`-long row (`scale > 0`; folding the scale in here
/// saves a pass over the scores).
fn softmax_rows(p: &mut [f32], t: usize, scale: f32) {
    let mut inv = vec![0f32; p.len() / t.max(1)];
    exp_rows(p, t, scale, &mut inv);
    for (row, inv) in p.chunks_exact_mut(t).zip(&inv) {
        row.iter_mut().for_each(|v| *v *= inv);
    }
}

/// In place, `row ← exp(scale · (row − max(row)))` for each `t`-long row, and `inv[r]` the
/// reciprocal of row r's sum: the softmax is `inv[r] · row` (`scale > 0`).
fn exp_rows(p: &mut [f32], t: usize, scale: f32, inv: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if crate::sgemm::has_avx512() {
        // SAFETY: AVX-512 detected.
        return unsafe { exp_rows_x16(p, t, scale, inv) };
    }
    #[cfg(target_arch = "x86_64")]
    if math::has_avx2_fma() {
        // SAFETY: AVX2 and FMA detected.
        return unsafe { exp_rows_x8(p, t, scale, inv) };
    }
    for (row, inv) in p.chunks_exact_mut(t).zip(inv) {
        let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        row.iter_mut().for_each(|v| *v = math::exp((*v - max) * scale));
        *inv = 1.0 / row.iter().sum::<f32>();
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn exp_rows_x16(p: &mut [f32], t: usize, scale: f32, inv: &mut [f32]) {
    use std::arch::x86_64::*;
    let mask = |j: usize| math::x16::lanes(t, j);
    for (row, inv) in p.chunks_exact_mut(t).zip(inv) {
        let ptr = row.as_mut_ptr();
        // SAFETY: masked lanes stay inside the row of t elements.
        unsafe {
            let mut mx = _mm512_set1_ps(f32::NEG_INFINITY);
            for j in (0..t).step_by(16) {
                let v =
                    _mm512_mask_loadu_ps(_mm512_set1_ps(f32::NEG_INFINITY), mask(j), ptr.add(j));
                mx = _mm512_max_ps(mx, v);
            }
            let mx = _mm512_set1_ps(_mm512_reduce_max_ps(mx));
            let sc = _mm512_set1_ps(scale);
            let mut sum = _mm512_setzero_ps();
            for j in (0..t).step_by(16) {
                let m = mask(j);
                let x = _mm512_mul_ps(_mm512_sub_ps(_mm512_maskz_loadu_ps(m, ptr.add(j)), mx), sc);
                let e = _mm512_maskz_mov_ps(m, math::x16::exp(x));
                sum = _mm512_add_ps(sum, e);
                _mm512_mask_storeu_ps(ptr.add(j), m, e);
            }
            *inv = 1.0 / _mm512_reduce_add_ps(sum);
        }
    }
}

/// [`exp_rows`] on 8 AVX2 lanes; each row's last `t % 8` entries take the scalar `exp`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn exp_rows_x8(p: &mut [f32], t: usize, scale: f32, inv: &mut [f32]) {
    use std::arch::x86_64::*;
    let full = t - t % 8;
    for (row, inv) in p.chunks_exact_mut(t).zip(inv) {
        let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let ptr = row.as_mut_ptr();
        // SAFETY: j + 8 ≤ full ≤ t, inside the row.
        let lanes = unsafe {
            let (mx, sc) = (_mm256_set1_ps(max), _mm256_set1_ps(scale));
            let mut sum = _mm256_setzero_ps();
            for j in (0..full).step_by(8) {
                let x = _mm256_mul_ps(_mm256_sub_ps(_mm256_loadu_ps(ptr.add(j)), mx), sc);
                let e = math::x8::exp(x);
                sum = _mm256_add_ps(sum, e);
                _mm256_storeu_ps(ptr.add(j), e);
            }
            let mut s = [0f32; 8];
            _mm256_storeu_ps(s.as_mut_ptr(), sum);
            s.iter().sum::<f32>()
        };
        let tail: f32 = row[full..]
            .iter_mut()
            .map(|v| {
                *v = math::exp((*v - max) * scale);
                *v
            })
            .sum();
        *inv = 1.0 / (lanes + tail);
    }
}

/// The forward pass without the probabilities (nothing to differentiate): per head, Kᵀ and V
/// are packed once, then each block of [`ROW_BLOCK`] query rows gets its scores, softmax and
/// output while the scores are in L1. `None` without AVX-512 (the caller's path runs instead).
fn forward_blocked(x: &[f32], dm: Dims) -> Option<Vec<f32>> {
    if !crate::sgemm::has_avx512() {
        return None;
    }
    let Dims { b, t, d, heads, hd } = dm;
    let task = |bufs: &mut [Vec<f32>; 3], u: usize, out: SendPtr| {
        let [kt, vp, scores] = bufs;
        let mut inv = [0f32; ROW_BLOCK];
        let (bi, h) = (u / heads, u % heads);
        let [q, k, v] = dm.qkv_offsets(bi, h);
        let o = dm.out_offset(bi, h);
        // SAFETY (all views): head h of sample bi inside `x`, `t` rows of `3·d`.
        let kt_view = View::transposed(unsafe { x.as_ptr().add(k) }, 3 * d);
        let v_view = View::rows(unsafe { x.as_ptr().add(v) }, 3 * d);
        // AVX-512 was checked above, so both pack.
        let packed = prepack(kt_view, hd, t, kt, false) && prepack(v_view, t, hd, vp, false);
        debug_assert!(packed);
        scores.resize(ROW_BLOCK * t, 0.0);
        for r0 in (0..t).step_by(ROW_BLOCK) {
            let rows = ROW_BLOCK.min(t - r0);
            let blk = &mut scores[..rows * t];
            // SAFETY: rows r0.. of head h's queries; the scores buffer holds rows × t; this
            // task alone writes head h's hd columns of sample bi's output rows (stride d).
            unsafe {
                let qv = View::rows(x.as_ptr().add(q + r0 * 3 * d), 3 * d);
                sgemm_prepacked(rows, t, hd, qv, kt, blk.as_mut_ptr(), t, false, Epilogue::None);
                // Unnormalised: each output row is scaled by its 1/sum instead (hd values
                // rather than t).
                exp_rows(blk, t, dm.scale(), &mut inv);
                let pv = View::rows(blk.as_ptr(), t);
                let o = out.at(o + r0 * d);
                sgemm_prepacked(rows, hd, t, pv, vp, o, d, false, Epilogue::RowScale(&inv));
            }
        }
    };
    // SAFETY: every (sample, head) task writes its head's columns of every output row.
    let out = unsafe {
        written_by(b * t * d, |op| {
            let op = SendPtr::from_raw(op);
            (0..b * heads).into_par_iter().for_each_init(
                || [Vec::new(), Vec::new(), Vec::new()],
                |bufs, u| task(bufs, u, op),
            );
        })
    };
    Some(out)
}

impl CustomOp1 for Attention {
    fn name(&self) -> &'static str {
        "ec-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let dm = Dims::of(l.shape(), self.heads)?;
        let x = f32_slice(s, l, "attention qkv")?;
        if !self.keep_probs
            && let Some(out) = forward_blocked(x, dm)
        {
            return Ok((CpuStorage::F32(out), Shape::from((dm.b, dm.t, dm.d))));
        }
        let Dims { b, t, d, heads, hd } = dm;
        // Neither buffer is zeroed: every head of every sample writes its t × t scores and its
        // hd columns of every output row (accumulate = false) before anything reads them.
        let run = |u: usize, p_ptr: SendPtr, out_ptr: SendPtr| {
            let (bi, h) = (u / heads, u % heads);
            let [q, k, v] = dm.qkv_offsets(bi, h);
            let p = p_ptr.at(u * t * t);
            // SAFETY: the views address head h of sample bi inside `x` and task u's t × t
            // block of the scores; each task writes only its own head's columns of `out`.
            unsafe {
                mm(
                    t,
                    t,
                    hd,
                    p,
                    t,
                    false,
                    View::rows(x.as_ptr().add(q), 3 * d),
                    View::transposed(x.as_ptr().add(k), 3 * d),
                    1.0,
                );
                // The block is initialised now.
                softmax_rows(std::slice::from_raw_parts_mut(p, t * t), t, dm.scale());
                mm(
                    t,
                    hd,
                    t,
                    out_ptr.at(dm.out_offset(bi, h)),
                    d,
                    false,
                    View::rows(p, t),
                    View::rows(x.as_ptr().add(v), 3 * d),
                    1.0,
                );
            }
        };
        let mut out = Vec::new();
        // SAFETY: as said above, every element of both buffers is written before it is read.
        let probs = unsafe {
            written_by(b * heads * t * t, |pp| {
                out = written_by(b * t * d, |op| {
                    let (pp, op) = (SendPtr::from_raw(pp), SendPtr::from_raw(op));
                    (0..b * heads).into_par_iter().for_each(|u| run(u, pp, op));
                });
            })
        };
        *self.probs.lock().map_err(|_| Error::Msg("attention: poisoned cache".into()))? =
            Some(probs);
        Ok((CpuStorage::F32(out), Shape::from((b, t, d))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let dm = Dims::of(arg.shape(), self.heads)?;
        let Dims { b, t, d, heads, hd } = dm;
        let guard =
            self.probs.lock().map_err(|_| Error::Msg("attention: poisoned cache".into()))?;
        let probs = guard
            .as_ref()
            .ok_or_else(|| Error::Msg("attention: backward without a forward pass".into()))?;
        let mut dqkv = vec![0f32; b * t * 3 * d];
        let dst = SendPtr::new(&mut dqkv);
        with_f32(arg, "attention qkv", |x| {
            with_f32(grad, "attention output gradient", |dout| {
                (0..b * heads).into_par_iter().for_each_init(
                    || vec![0f32; t * t],
                    |dp, u| {
                        let (bi, h) = (u / heads, u % heads);
                        let [q, k, v] = dm.qkv_offsets(bi, h);
                        let p = &probs[u * t * t..(u + 1) * t * t];
                        let go = View::rows(dout[dm.out_offset(bi, h)..].as_ptr(), d);
                        // SAFETY: views address head h of sample bi; every task writes only
                        // its own head's q, k and v columns of `dqkv`, and its own `dp`.
                        unsafe {
                            // dV = Pᵀ·dO
                            mm(
                                t,
                                hd,
                                t,
                                dst.at(v),
                                3 * d,
                                false,
                                View::transposed(p.as_ptr(), t),
                                go,
                                1.0,
                            );
                            // dP = dO·Vᵀ
                            mm(
                                t,
                                t,
                                hd,
                                dp.as_mut_ptr(),
                                t,
                                false,
                                go,
                                View::transposed(x.as_ptr().add(v), 3 * d),
                                1.0,
                            );
                        }
                        // dS = P ⊙ (dP − rowsum(P ⊙ dP))
                        for (dp_row, p_row) in dp.chunks_exact_mut(t).zip(p.chunks_exact(t)) {
                            let dot: f32 = dp_row.iter().zip(p_row).map(|(a, b)| a * b).sum();
                            dp_row.iter_mut().zip(p_row).for_each(|(g, p)| *g = p * (*g - dot));
                        }
                        // SAFETY: as above.
                        unsafe {
                            // dQ = scale · dS·K
                            mm(
                                t,
                                hd,
                                t,
                                dst.at(q),
                                3 * d,
                                false,
                                View::rows(dp.as_ptr(), t),
                                View::rows(x.as_ptr().add(k), 3 * d),
                                dm.scale(),
                            );
                            // dK = scale · dSᵀ·Q
                            mm(
                                t,
                                hd,
                                t,
                                dst.at(k),
                                3 * d,
                                false,
                                View::transposed(dp.as_ptr(), t),
                                View::rows(x.as_ptr().add(q), 3 * d),
                                dm.scale(),
                            );
                        }
                    },
                );
                Ok(())
            })
        })?;
        Ok(Some(Tensor::from_vec(dqkv, arg.shape(), arg.device())?))
    }
}

/// The same computation composed from candle ops (the reference the kernel is tested against).
pub fn attention_reference(qkv: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, t, d3) = qkv.dims3()?;
    let d = d3 / 3;
    let hd = d / heads;
    let split = |i: usize| -> Result<Tensor> {
        qkv.narrow(2, i * d, d)?.reshape((b, t, heads, hd))?.transpose(1, 2)?.contiguous()
    };
    let q = (split(0)? * (1.0 / (hd as f64).sqrt()))?;
    let (k, v) = (split(1)?, split(2)?);
    let scores = q.matmul(&k.t()?)?;
    let p = candle_core::Tensor::exp(&scores.broadcast_sub(&scores.max_keepdim(3)?)?)?;
    let p = p.broadcast_div(&p.sum_keepdim(3)?)?;
    p.matmul(&v)?.transpose(1, 2)?.reshape((b, t, d))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{assert_close, grads_of, uniform};

    #[test]
    fn matches_the_composed_reference_in_values_and_gradients() -> Result<()> {
        for (b, t, heads, hd) in [(2, 7, 2, 4), (3, 13, 4, 8), (1, 1, 1, 3)] {
            let qkv = uniform(&[b, t, 3 * heads * hd], 1)?;
            let w = uniform(&[b, t, heads * hd], 2)?;
            let (y, g) = grads_of(&qkv, |x| attention(x, heads), &w)?;
            let (y_ref, g_ref) = grads_of(&qkv, |x| attention_reference(x, heads), &w)?;
            assert_close(&y, &y_ref, 1e-6, "attention values")?;
            assert_close(&g, &g_ref, 1e-5, "attention qkv gradient")?;
        }
        Ok(())
    }

    #[test]
    fn the_untracked_blocked_path_matches_the_reference() -> Result<()> {
        // Row counts below, at and across ROW_BLOCK, head widths below and above one panel.
        for (b, t, heads, hd) in [(1, 5, 2, 4), (2, 24, 4, 8), (1, 61, 8, 32), (2, 49, 1, 40)] {
            let qkv = (uniform(&[b, t, 3 * heads * hd], 3)? * 3.0)?;
            assert!(!qkv.track_op());
            let y = attention(&qkv, heads)?;
            assert_close(&y, &attention_reference(&qkv, heads)?, 1e-5, "blocked attention")?;
        }
        Ok(())
    }

    #[test]
    fn rejects_a_width_not_divisible_into_heads() -> Result<()> {
        let qkv = uniform(&[1, 2, 9], 0)?;
        let err = attention(&qkv, 2).expect_err("3 is not divisible by 2");
        assert!(err.to_string().contains("divisible by heads"), "{err}");
        Ok(())
    }
}
