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

use crate::cpu::{SendPtr, View, f32_slice, with_f32};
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
    let op = Conv { stride, padding };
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

    /// Unfolds one sample `[C, H, W]` into `cols [C·k·k, Ho·Wo]`.
    fn im2col(&self, x: &[f32], cols: &mut [f32]) {
        let (k, hw) = (self.k, self.hw_out());
        for c in 0..self.c {
            for i in 0..k {
                for j in 0..k {
                    let row = &mut cols[((c * k + i) * k + j) * hw..][..hw];
                    for oy in 0..self.ho {
                        let dst = &mut row[oy * self.wo..(oy + 1) * self.wo];
                        let Some(y) = self.src(oy, i, self.h) else {
                            dst.fill(0.0);
                            continue;
                        };
                        let src = &x[(c * self.h + y) * self.w..][..self.w];
                        let (lo, hi) = self.valid(j, self.w, self.wo);
                        dst[..lo].fill(0.0);
                        dst[hi..].fill(0.0);
                        let base = lo * self.s + j - self.p;
                        if self.s == 1 {
                            dst[lo..hi].copy_from_slice(&src[base..base + hi - lo]);
                        } else {
                            for (d, v) in
                                dst[lo..hi].iter_mut().zip(src[base..].iter().step_by(self.s))
                            {
                                *d = *v;
                            }
                        }
                    }
                }
            }
        }
    }

    /// Folds `cols [C·k·k, Ho·Wo]` back into one sample `[C, H, W]` (adding overlaps).
    fn col2im(&self, cols: &[f32], x: &mut [f32]) {
        x.fill(0.0);
        let (k, hw) = (self.k, self.hw_out());
        for c in 0..self.c {
            for i in 0..k {
                for j in 0..k {
                    let row = &cols[((c * k + i) * k + j) * hw..][..hw];
                    for oy in 0..self.ho {
                        let Some(y) = self.src(oy, i, self.h) else { continue };
                        let dst = &mut x[(c * self.h + y) * self.w..][..self.w];
                        let (lo, hi) = self.valid(j, self.w, self.wo);
                        let base = lo * self.s + j - self.p;
                        let src = &row[oy * self.wo + lo..oy * self.wo + hi];
                        for (d, v) in dst[base..].iter_mut().step_by(self.s).zip(src) {
                            *d += v;
                        }
                    }
                }
            }
        }
    }
}

fn forward(x: &[f32], w: &[f32], bias: Option<&[f32]>, g: Geom) -> Vec<f32> {
    let (ckk, hw) = (g.ckk(), g.hw_out());
    // Fewer samples than threads: parallelise inside the products instead.
    let inner = g.b < rayon::current_num_threads();
    let mut y = vec![0f32; g.b * g.o * hw];
    y.par_chunks_mut(g.o * hw).enumerate().for_each_init(
        || vec![0f32; ckk * hw],
        |cols, (bi, yb)| {
            g.im2col(&x[bi * g.x_len()..(bi + 1) * g.x_len()], cols);
            // SAFETY: W is o × ckk, cols ckk × hw, yb o × hw.
            unsafe {
                sgemm(
                    g.o,
                    hw,
                    ckk,
                    View::rows(w.as_ptr(), ckk),
                    View::rows(cols.as_ptr(), hw),
                    yb.as_mut_ptr(),
                    hw,
                    false,
                    inner,
                )
            };
            if let Some(bias) = bias {
                for (row, b) in yb.chunks_exact_mut(hw).zip(bias) {
                    row.iter_mut().for_each(|v| *v += b);
                }
            }
        },
    );
    y
}

/// Per-thread partial sums of the backward pass.
struct Partial {
    dw: Vec<f32>,
    db: Vec<f32>,
    cols: Vec<f32>,
}

fn backward(
    x: &[f32],
    w: &[f32],
    dy: &[f32],
    g: Geom,
    with_bias: bool,
) -> (Vec<f32>, Vec<f32>, Option<Vec<f32>>) {
    let (ckk, hw) = (g.ckk(), g.hw_out());
    let inner = g.b < rayon::current_num_threads();
    let mut dx = vec![0f32; g.b * g.x_len()];
    let dx_ptr = SendPtr::new(&mut dx);
    // Samples in fixed contiguous groups: each group accumulates its samples in order, and the
    // groups' partial sums are added in group order, so the weight and bias gradients do not
    // depend on how rayon schedules the groups.
    let groups = g.b.min(8);
    let per = g.b.div_ceil(groups.max(1)).max(1);
    let parts: Vec<Partial> = (0..g.b.div_ceil(per))
        .into_par_iter()
        .map(|gi| {
            let mut pt = Partial {
                dw: vec![0f32; g.o * ckk],
                db: vec![0f32; g.o],
                cols: vec![0f32; ckk * hw],
            };
            for bi in gi * per..g.b.min((gi + 1) * per) {
                let dyb = &dy[bi * g.o * hw..(bi + 1) * g.o * hw];
                g.im2col(&x[bi * g.x_len()..(bi + 1) * g.x_len()], &mut pt.cols);
                // SAFETY: dy_b is o × hw, colsᵀ hw × ckk, dW o × ckk; then Wᵀ ckk × o,
                // dy_b o × hw into cols (reused as dcols) ckk × hw.
                unsafe {
                    sgemm(
                        g.o,
                        ckk,
                        hw,
                        View::rows(dyb.as_ptr(), hw),
                        View::transposed(pt.cols.as_ptr(), hw),
                        pt.dw.as_mut_ptr(),
                        ckk,
                        true,
                        inner,
                    );
                    sgemm(
                        ckk,
                        hw,
                        g.o,
                        View::transposed(w.as_ptr(), ckk),
                        View::rows(dyb.as_ptr(), hw),
                        pt.cols.as_mut_ptr(),
                        hw,
                        false,
                        inner,
                    );
                }
                // SAFETY: sample bi's slice of dx is written by this task only.
                let dxb =
                    unsafe { std::slice::from_raw_parts_mut(dx_ptr.at(bi * g.x_len()), g.x_len()) };
                g.col2im(&pt.cols, dxb);
                if with_bias {
                    for (d, row) in pt.db.iter_mut().zip(dyb.chunks_exact(hw)) {
                        *d += row.iter().sum::<f32>();
                    }
                }
            }
            pt
        })
        .collect();
    let part = parts.into_iter().reduce(|mut a, b| {
        a.dw.iter_mut().zip(&b.dw).for_each(|(x, y)| *x += y);
        a.db.iter_mut().zip(&b.db).for_each(|(x, y)| *x += y);
        a
    });
    let (dw, db) = match part {
        Some(p) => (p.dw, p.db),
        None => (vec![0f32; g.o * ckk], vec![0f32; g.o]),
    };
    (dx, dw, with_bias.then_some(db))
}

fn grads(
    op: Conv,
    x: &Tensor,
    w: &Tensor,
    grad: &Tensor,
    with_bias: bool,
) -> Result<(Tensor, Tensor, Option<Tensor>)> {
    let g = Geom::new(x.shape(), w.shape(), None, op)?;
    let (dx, dw, db) = with_f32(x, "conv2d x", |xs| {
        with_f32(w, "conv2d weight", |ws| {
            with_f32(grad, "conv2d gradient", |dy| Ok(backward(xs, ws, dy, g, with_bias)))
        })
    })?;
    let dev = x.device();
    let db = db.map(|db| Tensor::from_vec(db, g.o, dev)).transpose()?;
    Ok((Tensor::from_vec(dx, x.shape(), dev)?, Tensor::from_vec(dw, w.shape(), dev)?, db))
}

impl CustomOp2 for Conv {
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
        let g = Geom::new(l1.shape(), l2.shape(), None, *self)?;
        let y =
            forward(f32_slice(s1, l1, "conv2d x")?, f32_slice(s2, l2, "conv2d weight")?, None, g);
        Ok((CpuStorage::F32(y), Shape::from((g.b, g.o, g.ho, g.wo))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = grads(*self, x, w, grad, false)?;
        Ok((Some(dx), Some(dw)))
    }
}

impl CustomOp3 for Conv {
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
        let g = Geom::new(l1.shape(), l2.shape(), Some(l3.shape()), *self)?;
        let y = forward(
            f32_slice(s1, l1, "conv2d x")?,
            f32_slice(s2, l2, "conv2d weight")?,
            Some(f32_slice(s3, l3, "conv2d bias")?),
            g,
        );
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
        let (dx, dw, db) = grads(*self, x, w, grad, true)?;
        Ok((Some(dx), Some(dw), db))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{assert_close, uniform};
    use candle_core::Var;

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
