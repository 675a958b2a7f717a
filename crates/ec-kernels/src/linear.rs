//! `x·Wᵀ + b` as one custom op on the AVX-512 kernel, forward and backward.
//!
//! candle's `Linear` on a 3-D or 4-D input broadcasts the weight and runs a batched matmul, and
//! its bias add and the bias gradient are separate passes; here the leading axes fold into the
//! rows of one product, and the backward pass computes `dx = dy·W`, `dW = dyᵀ·x` (split over
//! rows across threads when W is small) and `db = Σ dy` directly.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Error, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::cpu::{View, f32_slice, with_f32, written_by};
use crate::sgemm::{Epilogue, prepack_transposed, sgemm, sgemm_prepacked};
use std::sync::Arc;

/// `x·Wᵀ (+ b)` over the last axis.
///
/// # Shapes
/// - `x`: `[.., I]`
/// - `w`: `[O, I]` (PyTorch's `nn.Linear.weight`)
/// - `b`: `[O]`
/// - returns `[.., O]`
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    match b {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, LinearOp),
        None => x.apply_op2(&w, LinearOp),
    }
}

/// A Linear layer's weight packed once for inference: `forward` is [`linear`] without the
/// per-call packing of `Wᵀ` (a tenth of sampling at batch 1) and **without a backward pass**
/// (no gradient flows through it, to the input or the weight). For weights that no longer
/// change, e.g. a loaded policy.
#[derive(Debug, Clone)]
pub struct PackedLinear {
    w: Tensor,
    b: Option<Tensor>,
    /// `None` without the AVX-512 kernel (`linear` then).
    packed: Option<Arc<Packed>>,
}

/// `Wᵀ` packed for the kernel and the bias values.
#[derive(Debug)]
struct Packed {
    wt: Vec<f32>,
    bias: Option<Vec<f32>>,
}

impl PackedLinear {
    /// Packs `w [O, I]` (and keeps `b [O]`), f32 on the CPU.
    pub fn new(w: &Tensor, b: Option<&Tensor>) -> Result<Self> {
        let (o, i) = w.dims2()?;
        if let Some(b) = b {
            sizes(&Shape::from((1, i)), w.shape(), Some(b.shape()))?;
        }
        let wv = w.flatten_all()?.to_vec1::<f32>()?;
        let packed = match prepack_transposed(&wv, o, i) {
            Some(wt) => {
                Some(Arc::new(Packed { wt, bias: b.map(|b| b.to_vec1::<f32>()).transpose()? }))
            }
            None => None,
        };
        Ok(Self { w: w.clone(), b: b.cloned(), packed })
    }

    /// `x·Wᵀ (+ b)` over the last axis, as [`linear`].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match &self.packed {
            None => linear(x, &self.w, self.b.as_ref()),
            Some(p) => {
                let epilogue = p.bias.as_deref().map_or(Epilogue::None, Epilogue::Bias);
                self.packed_forward(p, x, epilogue)
            }
        }
    }

    /// `gelu(x·Wᵀ + b)` (exact GELU), as [`crate::bias_gelu`] of [`linear`] without the bias;
    /// with the kernel, the bias and GELU are applied to each tile before it is stored.
    pub fn forward_gelu(&self, x: &Tensor) -> Result<Tensor> {
        let b = self
            .b
            .as_ref()
            .ok_or_else(|| Error::Msg("packed linear: forward_gelu needs a bias".into()))?;
        match &self.packed {
            None => crate::bias_gelu(&linear(x, &self.w, None)?, b),
            Some(p) => {
                let bias = p.bias.as_deref().unwrap_or_default();
                self.packed_forward(p, x, Epilogue::BiasGelu(bias))
            }
        }
    }

    fn packed_forward(&self, p: &Packed, x: &Tensor, epilogue: Epilogue) -> Result<Tensor> {
        let (r, i, o) = sizes(x.shape(), self.w.shape(), self.b.as_ref().map(|b| b.shape()))?;
        let x = x.contiguous()?;
        let y = with_f32(&x, "packed linear input", |xs| {
            // SAFETY: x is r × i; the packed Wᵀ is i × o; y is r × o, written whole; a bias
            // has o values (checked by `new`).
            Ok(unsafe {
                written_by(r * o, |y| {
                    let a = View::rows(xs.as_ptr(), i);
                    sgemm_prepacked(r, o, i, a, &p.wt, y, o, true, epilogue)
                })
            })
        })?;
        Tensor::from_vec(y, out_shape(x.shape(), o), x.device())
    }
}

/// The same computation composed from candle ops.
pub fn linear_reference(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let (last, lead) = x.dims().split_last().ok_or_else(|| Error::Msg("linear: rank 0".into()))?;
    let rows: usize = lead.iter().product();
    let y = x.reshape((rows, *last))?.matmul(&w.t()?)?;
    let y = match b {
        Some(b) => y.broadcast_add(b)?,
        None => y,
    };
    let mut dims = lead.to_vec();
    dims.push(w.dim(0)?);
    y.reshape(dims)
}

struct LinearOp;

/// `(rows, in, out)` of a call, checked.
fn sizes(x: &Shape, w: &Shape, b: Option<&Shape>) -> Result<(usize, usize, usize)> {
    let (o, i) = w.dims2()?;
    let last = x.dims().last().copied();
    if last != Some(i) {
        return Err(Error::Msg(format!(
            "linear: input {x:?} must end in the weight's input width {i} (weight {w:?})"
        )));
    }
    if let Some(b) = b
        && b.dims() != [o]
    {
        return Err(Error::Msg(format!("linear: bias must be [{o}], got {b:?}")));
    }
    Ok((x.elem_count() / i.max(1), i, o))
}

fn out_shape(x: &Shape, o: usize) -> Shape {
    let mut dims = x.dims().to_vec();
    if let Some(last) = dims.last_mut() {
        *last = o;
    }
    Shape::from(dims)
}

fn forward(x: &[f32], w: &[f32], b: Option<&[f32]>, (r, i, o): (usize, usize, usize)) -> Vec<f32> {
    // SAFETY: x is r × i, w is o × i (so wᵀ is i × o), y is r × o and written whole by the
    // non-accumulating product.
    let mut y = unsafe {
        written_by(r * o, |y| {
            sgemm(
                r,
                o,
                i,
                View::rows(x.as_ptr(), i),
                View::transposed(w.as_ptr(), i),
                y,
                o,
                false,
                true,
            )
        })
    };
    if let Some(b) = b {
        add_bias(&mut y, b);
    }
    y
}

/// `y[r, :] += b` for every row of `y` (rows of `b.len()` values), in parallel.
fn add_bias(y: &mut [f32], b: &[f32]) {
    let o = b.len();
    y.par_chunks_mut(o * 64).for_each(|rows| {
        for row in rows.chunks_exact_mut(o) {
            row.iter_mut().zip(b).for_each(|(v, b)| *v += b);
        }
    });
}

/// `(dx, dW, db)` for `dy`.
fn backward(
    x: &[f32],
    w: &[f32],
    dy: &[f32],
    (r, i, o): (usize, usize, usize),
    with_bias: bool,
) -> (Vec<f32>, Vec<f32>, Option<Vec<f32>>) {
    // SAFETY: dy is r × o, w is o × i, dx is r × i and written whole.
    let dx = unsafe {
        written_by(r * i, |dx| {
            sgemm(
                r,
                i,
                o,
                View::rows(dy.as_ptr(), o),
                View::rows(w.as_ptr(), i),
                dx,
                i,
                false,
                true,
            )
        })
    };
    // dW = dyᵀ·x: W is small and the depth (rows) long, so every thread takes a slice of rows
    // and the partial products are summed.
    let threads = rayon::current_num_threads().max(1);
    let chunk = r.div_ceil(threads).max(1);
    let partial = |lo: usize| -> (Vec<f32>, Option<Vec<f32>>) {
        let hi = r.min(lo + chunk);
        // SAFETY: rows lo..hi of dy (o columns) and of x (i columns); dw is o × i and written
        // whole.
        let dw = unsafe {
            written_by(o * i, |dw| {
                sgemm(
                    o,
                    i,
                    hi - lo,
                    View::transposed(dy[lo * o..].as_ptr(), o),
                    View::rows(x[lo * i..].as_ptr(), i),
                    dw,
                    i,
                    false,
                    false,
                )
            })
        };
        let db = with_bias.then(|| {
            let mut db = vec![0f32; o];
            for row in dy[lo * o..hi * o].chunks_exact(o) {
                db.iter_mut().zip(row).for_each(|(a, g)| *a += g);
            }
            db
        });
        (dw, db)
    };
    let parts: Vec<_> =
        (0..r).step_by(chunk).collect::<Vec<_>>().into_par_iter().map(partial).collect();
    let mut parts = parts.into_iter();
    let (mut dw, mut db) =
        parts.next().unwrap_or_else(|| (vec![0f32; o * i], with_bias.then(|| vec![0f32; o])));
    for (pw, pb) in parts {
        dw.iter_mut().zip(&pw).for_each(|(a, b)| *a += b);
        if let (Some(db), Some(pb)) = (db.as_mut(), pb) {
            db.iter_mut().zip(&pb).for_each(|(a, b)| *a += b);
        }
    }
    (dx, dw, db)
}

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        "ec-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let dims = sizes(l1.shape(), l2.shape(), None)?;
        let y = forward(
            f32_slice(s1, l1, "linear x")?,
            f32_slice(s2, l2, "linear weight")?,
            None,
            dims,
        );
        Ok((CpuStorage::F32(y), out_shape(l1.shape(), dims.2)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dims = sizes(x.shape(), w.shape(), None)?;
        let (dx, dw, _) = grads(x, w, grad, dims, false)?;
        Ok((Some(dx), Some(dw)))
    }
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "ec-linear-bias"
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
        let dims = sizes(l1.shape(), l2.shape(), Some(l3.shape()))?;
        let y = forward(
            f32_slice(s1, l1, "linear x")?,
            f32_slice(s2, l2, "linear weight")?,
            Some(f32_slice(s3, l3, "linear bias")?),
            dims,
        );
        Ok((CpuStorage::F32(y), out_shape(l1.shape(), dims.2)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dims = sizes(x.shape(), w.shape(), Some(b.shape()))?;
        let (dx, dw, db) = grads(x, w, grad, dims, true)?;
        Ok((Some(dx), Some(dw), db))
    }
}

fn grads(
    x: &Tensor,
    w: &Tensor,
    grad: &Tensor,
    dims: (usize, usize, usize),
    with_bias: bool,
) -> Result<(Tensor, Tensor, Option<Tensor>)> {
    let (dx, dw, db) = with_f32(x, "linear x", |xs| {
        with_f32(w, "linear weight", |ws| {
            with_f32(grad, "linear gradient", |dy| Ok(backward(xs, ws, dy, dims, with_bias)))
        })
    })?;
    let dev = x.device();
    let db = db.map(|db| Tensor::from_vec(db, dims.2, dev)).transpose()?;
    Ok((Tensor::from_vec(dx, x.shape(), dev)?, Tensor::from_vec(dw, w.shape(), dev)?, db))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{assert_close, uniform};
    use candle_core::Var;

    #[test]
    fn packed_weights_give_the_same_values_as_linear() -> Result<()> {
        // Full and partial 32-column panels, depths across K blocks and not a multiple of 16.
        for (lead, i, o) in
            [(vec![3usize, 5], 7usize, 9usize), (vec![245], 256, 768), (vec![13], 300, 70)]
        {
            let mut xd = lead.clone();
            xd.push(i);
            let x = uniform(&xd, 11)?;
            let w = uniform(&[o, i], 12)?;
            let b = uniform(&[o], 13)?;
            for bias in [Some(&b), None] {
                let want = linear(&x, &w, bias)?;
                let got = PackedLinear::new(&w, bias)?.forward(&x)?;
                assert_eq!(got.dims(), want.dims());
                // The same products in the same order: identical.
                assert_eq!(
                    got.flatten_all()?.to_vec1::<f32>()?,
                    want.flatten_all()?.to_vec1::<f32>()?
                );
            }
            // Bias and GELU in the epilogue: the same as the separate fused op, bit for bit.
            let want = crate::bias_gelu(&linear(&x, &w, None)?, &b)?;
            let got = PackedLinear::new(&w, Some(&b))?.forward_gelu(&x)?;
            assert_eq!(got.flatten_all()?.to_vec1::<f32>()?, want.flatten_all()?.to_vec1::<f32>()?);
        }
        assert!(PackedLinear::new(&uniform(&[4, 3], 1)?, Some(&uniform(&[5], 2)?)).is_err());
        assert!(
            PackedLinear::new(&uniform(&[4, 3], 1)?, None)?
                .forward_gelu(&uniform(&[2, 3], 1)?)
                .is_err()
        );
        Ok(())
    }

    #[test]
    fn matches_the_composed_reference_in_values_and_gradients() -> Result<()> {
        for (lead, i, o) in
            [(vec![3usize, 5], 7usize, 9usize), (vec![130], 64, 96), (vec![2, 2, 2], 1, 33)]
        {
            let mut xd = lead.clone();
            xd.push(i);
            let x = Var::from_tensor(&uniform(&xd, 1)?)?;
            let w = Var::from_tensor(&uniform(&[o, i], 2)?)?;
            let b = Var::from_tensor(&uniform(&[o], 3)?)?;
            let mut yd = lead.clone();
            yd.push(o);
            let g = uniform(&yd, 4)?;
            for with_bias in [true, false] {
                let run = |fused: bool| -> Result<Vec<Tensor>> {
                    let bias = with_bias.then_some(b.as_tensor());
                    let y =
                        if fused { linear(&x, &w, bias)? } else { linear_reference(&x, &w, bias)? };
                    let grads = (&y * &g)?.sum_all()?.backward()?;
                    let mut out = vec![y];
                    for v in [&x, &w] {
                        out.push(grads.get(v.as_tensor()).expect("gradient").clone());
                    }
                    if with_bias {
                        out.push(grads.get(b.as_tensor()).expect("bias gradient").clone());
                    }
                    Ok(out)
                };
                for (k, (a, r)) in run(true)?.iter().zip(&run(false)?).enumerate() {
                    assert_close(
                        a,
                        r,
                        1e-5,
                        &format!("linear output {k} (y, dx, dW, db), bias {with_bias}"),
                    )?;
                }
            }
        }
        Ok(())
    }

    #[test]
    fn names_the_width_mismatch() -> Result<()> {
        let err = linear(&uniform(&[2, 3], 0)?, &uniform(&[4, 5], 0)?, None).expect_err("3 vs 5");
        assert!(err.to_string().contains("input width 5"), "{err}");
        Ok(())
    }
}
