//! 2-D convolution (zero padding, square stride) as im2col + the AVX-512 SGEMM, forward and
//! backward, parallel over the batch.
//!
//! candle's CPU `conv2d` backward runs `conv_transpose2d` as a per-pixel dot-product loop and its
//! weight gradient as another convolution; at DLP's sizes that made convolution nets 15–17×
//! slower than PyTorch (rust-stack-notes). Here every sample's patches are unfolded into a
//! `[C·k·k, Ho·Wo]` matrix, and the forward pass, the weight gradient and the input gradient are
//! each one matrix product per sample: `y = W·cols`, `dW += dy·colsᵀ`, `dcols = Wᵀ·dy` folded
//! back into `dx`.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Error, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::sync::Mutex;

use crate::cpu::{SendPtr, View, f32_slice, with_f32, written_by};
use crate::sgemm::sgemm;

/// `conv2d(x, w) + b` with zero padding `padding` and stride `stride` (dilation 1, groups 1).
///
/// # Shapes
/// - `x`: `[B, C, H, W]`
/// - `w`: `[O, C, k, k]` (PyTorch's `Conv2d.weight`)
/// - `b`: `[O]`
/// - returns `[B, O, Ho, Wo]`, `Ho = (H + 2·padding − k) / stride + 1`
pub fn conv2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let op = ConvOp { conv: Conv { stride, padding }, cols: Mutex::new(None) };
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    match b {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, op),
        None => x.apply_op2(&w, op),
    }
}

/// The same computation with candle's `conv2d`.
pub fn conv2d_reference(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let y = x.conv2d(w, padding, stride, 1, 1)?;
    match b {
        Some(b) => y.broadcast_add(&b.reshape((1, b.elem_count(), 1, 1))?),
        None => Ok(y),
    }
}

#[derive(Clone, Copy)]
struct Conv {
    stride: usize,
    padding: usize,
}

/// The op: the convolution and the unfolded input of its forward pass, which the backward
/// pass reuses instead of unfolding the input again (the im2col was a fifth of a step).
struct ConvOp {
    conv: Conv,
    cols: Mutex<Option<Vec<f32>>>,
}

impl ConvOp {
    fn keep(&self, cols: Option<Vec<f32>>) -> Result<()> {
        *self.cols.lock().map_err(|_| Error::Msg("conv2d: poisoned cache".into()))? = cols;
        Ok(())
    }

    fn take(&self) -> Result<Option<Vec<f32>>> {
        Ok(self.cols.lock().map_err(|_| Error::Msg("conv2d: poisoned cache".into()))?.take())
    }
}

/// Sizes of one call.
#[derive(Clone, Copy)]
struct Geom {
    b: usize,
    c: usize,
    h: usize,
    w: usize,
    o: usize,
    k: usize,
    s: usize,
    p: usize,
    ho: usize,
    wo: usize,
}

impl Geom {
    fn new(x: &Shape, w: &Shape, bias: Option<&Shape>, op: Conv) -> Result<Self> {
        let (b, c, h, wd) = x.dims4()?;
        let (o, c2, k, k2) = w.dims4()?;
        let bad = |m: String| Err(Error::Msg(format!("conv2d: {m}")));
        if c2 != c || k != k2 || k == 0 {
            return bad(format!("weight {w:?} must be [O, {c}, k, k] for input {x:?}"));
        }
        if op.stride == 0 {
            return bad("stride must be ≥ 1".into());
        }
        if let Some(bs) = bias
            && bs.dims() != [o]
        {
            return bad(format!("bias must be [{o}], got {bs:?}"));
        }
        if h + 2 * op.padding < k || wd + 2 * op.padding < k {
            return bad(format!("kernel {k} larger than the padded input {x:?}"));
        }
        let ho = (h + 2 * op.padding - k) / op.stride + 1;
        let wo = (wd + 2 * op.padding - k) / op.stride + 1;
        Ok(Self { b, c, h, w: wd, o, k, s: op.stride, p: op.padding, ho, wo })
    }

    fn ckk(&self) -> usize {
        self.c * self.k * self.k
    }

    fn hw_out(&self) -> usize {
        self.ho * self.wo
    }

    fn x_len(&self) -> usize {
        self.c * self.h * self.w
    }

    /// Input coordinate of output position `o` and kernel offset `i` along one axis, if inside.
    fn src(&self, o: usize, i: usize, len: usize) -> Option<usize> {
        (o * self.s + i).checked_sub(self.p).filter(|&v| v < len)
    }

    /// Output positions `lo..hi` along one axis whose input coordinate `o·s + i − p` lies in
    /// `0..len`.
    fn valid(&self, i: usize, len: usize, out: usize) -> (usize, usize) {
        let lo = self.p.saturating_sub(i).div_ceil(self.s);
        let hi = if len + self.p > i { ((len + self.p - i - 1) / self.s + 1).min(out) } else { 0 };
        (lo.min(hi), hi)
    }

    /// Unfolds one sample `[C, H, W]` into columns `off .. off + Ho·Wo` of `cols`, a
    /// `[C·k·k, ld]` matrix (a group of samples side by side).
    fn im2col(&self, x: &[f32], cols: &mut [f32], ld: usize, off: usize) {
        let (k, hw) = (self.k, self.hw_out());
        for c in 0..self.c {
            for i in 0..k {
                for j in 0..k {
                    let row = &mut cols[((c * k + i) * k + j) * ld + off..][..hw];
                    let (lo, hi) = self.valid(j, self.w, self.wo);
                    for oy in 0..self.ho {
                        let dst = &mut row[oy * self.wo..(oy + 1) * self.wo];
                        let Some(y) = self.src(oy, i, self.h) else {
                            dst.fill(0.0);
                            continue;
                        };
                        let src = &x[(c * self.h + y) * self.w..][..self.w];
                        dst[..lo].fill(0.0);
                        dst[hi..].fill(0.0);
                        let base = lo * self.s + j - self.p;
                        match self.s {
                            1 => dst[lo..hi].copy_from_slice(&src[base..base + hi - lo]),
                            2 => {
                                for (d, pair) in dst[lo..hi].iter_mut().zip(src[base..].chunks(2)) {
                                    *d = pair[0];
                                }
                            }
                            s => {
                                for (d, v) in
                                    dst[lo..hi].iter_mut().zip(src[base..].iter().step_by(s))
                                {
                                    *d = *v;
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    /// Folds columns `off .. off + Ho·Wo` of `cols [C·k·k, ld]` back into one sample
    /// `[C, H, W]` (adding overlaps); every element of `x` is written.
    fn col2im(&self, cols: &[f32], ld: usize, off: usize, x: &mut [f32]) {
        x.fill(0.0);
        let (k, hw) = (self.k, self.hw_out());
        for c in 0..self.c {
            for i in 0..k {
                for j in 0..k {
                    let row = &cols[((c * k + i) * k + j) * ld + off..][..hw];
                    let (lo, hi) = self.valid(j, self.w, self.wo);
                    for oy in 0..self.ho {
                        let Some(y) = self.src(oy, i, self.h) else { continue };
                        let dst = &mut x[(c * self.h + y) * self.w..][..self.w];
                        let base = lo * self.s + j - self.p;
                        let src = &row[oy * self.wo + lo..oy * self.wo + hi];
                        // The same sums in the same order as the general arm; `step_by` keeps
                        // the compiler from vectorising stride 1 (a sixth of a DLP step).
                        match self.s {
                            1 => {
                                for (d, v) in dst[base..base + src.len()].iter_mut().zip(src) {
                                    *d += v;
                                }
                            }
                            2 => {
                                for (pair, v) in dst[base..].chunks_mut(2).zip(src) {
                                    pair[0] += v;
                                }
                            }
                            s => {
                                for (d, v) in dst[base..].iter_mut().step_by(s).zip(src) {
                                    *d += v;
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    /// Samples per product: small outputs are batched side by side so that every product has
    /// at least ~256 columns (a 4 × 4 output alone fills half a 32-wide panel, and its weight
    /// gradient would be a depth-16 product re-reading dW for every sample).
    fn group(&self) -> usize {
        256usize.div_ceil(self.hw_out().max(1)).clamp(1, self.b.max(1))
    }

    /// Samples `b0..b1` of group `gi` (groups of [`Self::group`] samples).
    fn group_samples(&self, gi: usize) -> (usize, usize) {
        let gs = self.group();
        (gi * gs, self.b.min((gi + 1) * gs))
    }

    /// Unfolds samples `b0..b1` of the batch `x` side by side into `cols [C·k·k, (b1 − b0)·Ho·Wo]`.
    fn im2col_group(&self, x: &[f32], (b0, b1): (usize, usize), cols: &mut [f32]) {
        let (hw, ld) = (self.hw_out(), (b1 - b0) * self.hw_out());
        for bi in b0..b1 {
            self.im2col(&x[bi * self.x_len()..(bi + 1) * self.x_len()], cols, ld, (bi - b0) * hw);
        }
    }
}

/// Largest unfolded input (values) a convolution keeps for its backward pass: 64 MB. Above it
/// (DLP's full-resolution layers at the paper preset: ~1 GB each) the backward pass unfolds
/// again rather than holding every layer's columns at once.
const KEEP_COLS: usize = 16 << 20;

/// `(y, cols)`: the output and, if at most [`KEEP_COLS`] values, every sample's unfolded
/// input, group after group (group `gi` of samples `b0..b1` at `ckk · b0 · hw`, as a
/// `[ckk, (b1 − b0)·hw]` matrix).
fn forward(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    g: Geom,
    keep_limit: usize,
) -> (Vec<f32>, Option<Vec<f32>>) {
    let (ckk, hw) = (g.ckk(), g.hw_out());
    let gs = g.group();
    let groups = g.b.div_ceil(gs);
    // Fewer groups than threads: parallelise inside the products instead.
    let inner = groups < rayon::current_num_threads();
    let y_len = g.o * hw;
    let keep = ckk * g.b * hw <= keep_limit;
    let mut y = Vec::new();
    let mut kept = Vec::new();
    // One group: unfold (into the kept columns or a buffer of the task), multiply, scatter.
    // SAFETY (of the callers below): every group unfolds its samples whole into its columns,
    // and writes their outputs whole (the product with accumulate = false, directly or
    // through `yg`); groups touch disjoint parts of both.
    let run = |gi: usize,
               cp: Option<SendPtr>,
               yp: SendPtr,
               own: &mut Vec<f32>,
               yg: &mut Vec<f32>| unsafe {
        let (b0, b1) = g.group_samples(gi);
        let ld = (b1 - b0) * hw;
        let cols = match cp {
            Some(cp) => std::slice::from_raw_parts_mut(cp.at(ckk * b0 * hw), ckk * ld),
            None => {
                own.resize(ckk * ld, 0.0);
                &mut own[..ckk * ld]
            }
        };
        g.im2col_group(x, (b0, b1), cols);
        // One sample: straight into y; a group: through `yg [O, ld]`.
        let direct = b1 - b0 == 1;
        let dst = if direct {
            yp.at(b0 * y_len)
        } else {
            yg.resize(g.o * ld, 0.0);
            yg.as_mut_ptr()
        };
        // W is o × ckk, cols ckk × ld, dst o × ld.
        sgemm(
            g.o,
            ld,
            ckk,
            View::rows(w.as_ptr(), ckk),
            View::rows(cols.as_ptr(), ld),
            dst,
            ld,
            false,
            inner,
        );
        for bi in b0..b1 {
            let yb = std::slice::from_raw_parts_mut(yp.at(bi * y_len), y_len);
            if !direct {
                for (oc, row) in yb.chunks_exact_mut(hw).enumerate() {
                    row.copy_from_slice(&yg[oc * ld + (bi - b0) * hw..][..hw]);
                }
            }
            if let Some(bias) = bias {
                for (row, b) in yb.chunks_exact_mut(hw).zip(bias) {
                    row.iter_mut().for_each(|v| *v += b);
                }
            }
        }
    };
    let all = |cp: Option<SendPtr>, yp: SendPtr| {
        (0..groups).into_par_iter().for_each_init(
            || (Vec::new(), Vec::new()),
            |(own, yg): &mut (Vec<f32>, Vec<f32>), gi| run(gi, cp, yp, own, yg),
        );
    };
    // SAFETY: see `run`.
    unsafe {
        if keep {
            kept = written_by(ckk * g.b * hw, |cp| {
                y = written_by(g.b * y_len, |yp| {
                    all(Some(SendPtr::from_raw(cp)), SendPtr::from_raw(yp))
                });
            });
        } else {
            y = written_by(g.b * y_len, |yp| all(None, SendPtr::from_raw(yp)));
        }
    }
    (y, keep.then_some(kept))
}

/// Per-task partial sums of the backward pass.
struct Partial {
    dw: Vec<f32>,
    db: Vec<f32>,
}

/// The gradients; `cached` is the forward pass's `cols` (unfolded again if `None`), used up.
fn backward(
    x: &[f32],
    w: &[f32],
    dy: &[f32],
    g: Geom,
    with_bias: bool,
    cached: Option<Vec<f32>>,
) -> (Vec<f32>, Vec<f32>, Option<Vec<f32>>) {
    let (ckk, hw) = (g.ckk(), g.hw_out());
    let gs = g.group();
    let groups = g.b.div_ceil(gs);
    let y_len = g.o * hw;
    // Groups of samples in fixed contiguous runs per task: each task accumulates its groups
    // in order, and the tasks' partial sums are added in task order, so the weight and bias
    // gradients do not depend on how rayon schedules the tasks.
    let tasks = groups.min(8);
    let per = groups.div_ceil(tasks.max(1)).max(1);
    let inner = tasks < rayon::current_num_threads();
    let mut dw_db = None;
    let have_cols = cached.as_ref().is_some_and(|c| c.len() == ckk * g.b * hw);
    let mut all_cols = match cached {
        Some(c) if have_cols => c,
        _ => Vec::new(),
    };
    let cp = SendPtr::new(&mut all_cols);
    // SAFETY: every sample's dx is written whole by `col2im`.
    let dx = unsafe {
        written_by(g.b * g.x_len(), |dx| {
            let dx = SendPtr::from_raw(dx);
            let parts: Vec<Partial> = (0..groups.div_ceil(per))
                .into_par_iter()
                .map(|ti| {
                    let mut pt = Partial { dw: vec![0f32; g.o * ckk], db: vec![0f32; g.o] };
                    let (mut own, mut dyg) = (Vec::new(), Vec::new());
                    for gi in ti * per..groups.min((ti + 1) * per) {
                        let (b0, b1) = g.group_samples(gi);
                        let ld = (b1 - b0) * hw;
                        // The group's columns from the forward pass (this task's part of the
                        // cache only), or unfolded again.
                        let cols: &mut [f32] = if have_cols {
                            std::slice::from_raw_parts_mut(cp.at(ckk * b0 * hw), ckk * ld)
                        } else {
                            own.resize(ckk * ld, 0.0);
                            g.im2col_group(x, (b0, b1), &mut own[..ckk * ld]);
                            &mut own[..ckk * ld]
                        };
                        // dy of the group as [O, ld] (one sample: in place).
                        let dyp = if b1 - b0 == 1 {
                            dy[b0 * y_len..].as_ptr()
                        } else {
                            dyg.resize(g.o * ld, 0.0);
                            for bi in b0..b1 {
                                let dyb = &dy[bi * y_len..(bi + 1) * y_len];
                                for (oc, row) in dyb.chunks_exact(hw).enumerate() {
                                    dyg[oc * ld + (bi - b0) * hw..][..hw].copy_from_slice(row);
                                }
                            }
                            dyg.as_ptr()
                        };
                        // dW += dy_g·colsᵀ (o × ckk, depth ld); then dcols = Wᵀ·dy_g (ckk × ld)
                        // into cols.
                        sgemm(
                            g.o,
                            ckk,
                            ld,
                            View::rows(dyp, ld),
                            View::transposed(cols.as_ptr(), ld),
                            pt.dw.as_mut_ptr(),
                            ckk,
                            true,
                            inner,
                        );
                        sgemm(
                            ckk,
                            ld,
                            g.o,
                            View::transposed(w.as_ptr(), ckk),
                            View::rows(dyp, ld),
                            cols.as_mut_ptr(),
                            ld,
                            false,
                            inner,
                        );
                        for bi in b0..b1 {
                            // SAFETY: sample bi's slice of dx is written by this task only.
                            let dxb =
                                std::slice::from_raw_parts_mut(dx.at(bi * g.x_len()), g.x_len());
                            g.col2im(cols, ld, (bi - b0) * hw, dxb);
                            if with_bias {
                                let dyb = &dy[bi * y_len..(bi + 1) * y_len];
                                for (d, row) in pt.db.iter_mut().zip(dyb.chunks_exact(hw)) {
                                    *d += row.iter().sum::<f32>();
                                }
                            }
                        }
                    }
                    pt
                })
                .collect();
            dw_db = parts.into_iter().reduce(|mut a, b| {
                a.dw.iter_mut().zip(&b.dw).for_each(|(x, y)| *x += y);
                a.db.iter_mut().zip(&b.db).for_each(|(x, y)| *x += y);
                a
            });
        })
    };
    let (dw, db) = match dw_db {
        Some(p) => (p.dw, p.db),
        None => (vec![0f32; g.o * ckk], vec![0f32; g.o]),
    };
    (dx, dw, with_bias.then_some(db))
}

fn grads(
    op: &ConvOp,
    x: &Tensor,
    w: &Tensor,
    grad: &Tensor,
    with_bias: bool,
) -> Result<(Tensor, Tensor, Option<Tensor>)> {
    let g = Geom::new(x.shape(), w.shape(), None, op.conv)?;
    let cached = op.take()?;
    let (dx, dw, db) = with_f32(x, "conv2d x", |xs| {
        with_f32(w, "conv2d weight", |ws| {
            with_f32(grad, "conv2d gradient", |dy| Ok(backward(xs, ws, dy, g, with_bias, cached)))
        })
    })?;
    let dev = x.device();
    let db = db.map(|db| Tensor::from_vec(db, g.o, dev)).transpose()?;
    Ok((Tensor::from_vec(dx, x.shape(), dev)?, Tensor::from_vec(dw, w.shape(), dev)?, db))
}

impl CustomOp2 for ConvOp {
    fn name(&self) -> &'static str {
        "ec-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = Geom::new(l1.shape(), l2.shape(), None, self.conv)?;
        let (y, cols) = forward(
            f32_slice(s1, l1, "conv2d x")?,
            f32_slice(s2, l2, "conv2d weight")?,
            None,
            g,
            KEEP_COLS,
        );
        self.keep(cols)?;
        Ok((CpuStorage::F32(y), Shape::from((g.b, g.o, g.ho, g.wo))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = grads(self, x, w, grad, false)?;
        Ok((Some(dx), Some(dw)))
    }
}

impl CustomOp3 for ConvOp {
    fn name(&self) -> &'static str {
        "ec-conv2d-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = Geom::new(l1.shape(), l2.shape(), Some(l3.shape()), self.conv)?;
        let (y, cols) = forward(
            f32_slice(s1, l1, "conv2d x")?,
            f32_slice(s2, l2, "conv2d weight")?,
            Some(f32_slice(s3, l3, "conv2d bias")?),
            g,
            KEEP_COLS,
        );
        self.keep(cols)?;
        Ok((CpuStorage::F32(y), Shape::from((g.b, g.o, g.ho, g.wo))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, db) = grads(self, x, w, grad, true)?;
        Ok((Some(dx), Some(dw), db))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{assert_close, uniform};
    use candle_core::Var;

    #[test]
    fn unfolding_again_in_the_backward_pass_gives_the_same_gradients() -> Result<()> {
        let (x, w, b) = (uniform(&[6, 2, 8, 8], 1)?, uniform(&[3, 2, 3, 3], 2)?, uniform(&[3], 3)?);
        let g = Geom::new(x.shape(), w.shape(), Some(b.shape()), Conv { stride: 1, padding: 1 })?;
        let (xs, ws, bs) = (
            x.flatten_all()?.to_vec1::<f32>()?,
            w.flatten_all()?.to_vec1::<f32>()?,
            b.to_vec1::<f32>()?,
        );
        let dy = uniform(&[6, 3, 8, 8], 4)?.flatten_all()?.to_vec1::<f32>()?;
        let (y_kept, kept) = forward(&xs, &ws, Some(&bs), g, usize::MAX);
        let (y_lean, none) = forward(&xs, &ws, Some(&bs), g, 0);
        assert!(kept.is_some() && none.is_none());
        assert_eq!(y_kept, y_lean);
        let a = backward(&xs, &ws, &dy, g, true, kept);
        let b = backward(&xs, &ws, &dy, g, true, None);
        assert_eq!((a.0, a.1, a.2), (b.0, b.1, b.2));
        Ok(())
    }

    #[test]
    fn matches_candle_conv2d_in_values_and_gradients() -> Result<()> {
        // (B, C, H, W, O, k, stride, padding). Strided cases keep (H + 2p − k) divisible by the
        // stride: otherwise candle's own conv2d backward fails (its transposed convolution
        // loses the remainder row: "shape mismatch in add").
        for (b, c, h, w, o, k, s, p) in [
            (2, 3, 9, 11, 4, 3, 2, 1),
            (3, 2, 7, 7, 5, 3, 1, 0),
            (1, 4, 6, 5, 3, 1, 1, 0),
            (2, 1, 8, 8, 2, 4, 2, 1),
            // 8 × 8 outputs: groups of 4 samples, the last one partial.
            (6, 2, 8, 8, 3, 3, 1, 1),
        ] {
            let x = Var::from_tensor(&uniform(&[b, c, h, w], 1)?)?;
            let wt = Var::from_tensor(&uniform(&[o, c, k, k], 2)?)?;
            let bias = Var::from_tensor(&uniform(&[o], 3)?)?;
            for with_bias in [true, false] {
                let run = |fused: bool| -> Result<Vec<Tensor>> {
                    let bb = with_bias.then_some(bias.as_tensor());
                    let y = if fused {
                        conv2d(&x, &wt, bb, s, p)?
                    } else {
                        conv2d_reference(&x, &wt, bb, s, p)?
                    };
                    let gw = uniform(y.dims(), 4)?;
                    let grads = (&y * &gw)?.sum_all()?.backward()?;
                    let mut out = vec![y];
                    for v in [&x, &wt] {
                        out.push(grads.get(v.as_tensor()).expect("gradient").clone());
                    }
                    if with_bias {
                        out.push(grads.get(bias.as_tensor()).expect("bias gradient").clone());
                    }
                    Ok(out)
                };
                for (n, (a, r)) in run(true)?.iter().zip(&run(false)?).enumerate() {
                    assert_close(a, r, 1e-5, &format!("conv2d output {n} (y, dx, dW, db)"))?;
                }
            }
        }
        Ok(())
    }

    #[test]
    fn gradients_match_finite_differences_where_candle_cannot_go() -> Result<()> {
        // W = 8, k = 3, stride 2, padding 1: (8 + 2 − 3) is odd, the case candle rejects.
        let (x0, w0) = (uniform(&[1, 2, 5, 8], 7)?, uniform(&[3, 2, 3, 3], 8)?);
        let g = uniform(&[1, 3, 3, 4], 9)?;
        let f = |x: &Tensor, w: &Tensor| -> Result<f64> {
            Ok(f64::from((conv2d(x, w, None, 2, 1)? * &g)?.sum_all()?.to_scalar::<f32>()?))
        };
        let (x, w) = (Var::from_tensor(&x0)?, Var::from_tensor(&w0)?);
        let grads = (conv2d(&x, &w, None, 2, 1)? * &g)?.sum_all()?.backward()?;
        for (v, base, is_x) in [(&x, &x0, true), (&w, &w0, false)] {
            let an = grads.get(v.as_tensor()).expect("gradient").flatten_all()?.to_vec1::<f32>()?;
            let flat = base.flatten_all()?.to_vec1::<f32>()?;
            for i in (0..flat.len()).step_by(5) {
                let h = 1e-2f32;
                let bump = |d: f32| -> Result<Tensor> {
                    let mut v = flat.clone();
                    v[i] += d;
                    Tensor::from_vec(v, base.dims(), base.device())
                };
                let (p, m) = (bump(h)?, bump(-h)?);
                let fd = if is_x {
                    (f(&p, &w0)? - f(&m, &w0)?) / (2.0 * f64::from(h))
                } else {
                    (f(&x0, &p)? - f(&x0, &m)?) / (2.0 * f64::from(h))
                };
                assert!((fd - f64::from(an[i])).abs() < 1e-3, "element {i}: {fd} vs {}", an[i]);
            }
        }
        Ok(())
    }

    #[test]
    fn gradients_are_bitwise_reproducible() -> Result<()> {
        // The weight gradient sums over samples: the order of that sum must not depend on
        // scheduling (it did with rayon's fold).
        let x = Var::from_tensor(&uniform(&[13, 3, 9, 9], 1)?)?;
        let w = Var::from_tensor(&uniform(&[8, 3, 3, 3], 2)?)?;
        let b = Var::from_tensor(&uniform(&[8], 3)?)?;
        let run = || -> Result<Vec<Vec<f32>>> {
            let y = conv2d(&x, &w, Some(&b), 2, 1)?;
            let grads = y.sqr()?.sum_all()?.backward()?;
            [&w, &b]
                .iter()
                .map(|v| grads.get(v.as_tensor()).expect("gradient").flatten_all()?.to_vec1())
                .collect()
        };
        let first = run()?;
        for _ in 0..8 {
            assert!(run()? == first, "conv2d gradients changed between identical calls");
        }
        Ok(())
    }

    #[test]
    fn names_bad_shapes() -> Result<()> {
        let x = uniform(&[1, 3, 8, 8], 0)?;
        let err = conv2d(&x, &uniform(&[4, 2, 3, 3], 0)?, None, 1, 0).expect_err("channels");
        assert!(err.to_string().contains("[O, 3, k, k]"), "{err}");
        let err = conv2d(&x, &uniform(&[4, 3, 3, 3], 0)?, None, 0, 0).expect_err("stride");
        assert!(err.to_string().contains("stride"), "{err}");
        Ok(())
    }
}
