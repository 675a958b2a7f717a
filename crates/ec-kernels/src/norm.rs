//! LayerNorm (no affine parameters) fused with AdaLN modulation, forward and backward.
//!
//! The denoiser's tokens are `[B, N, H, D]` (N tokens at each of H horizon steps) and every
//! block modulates them with a scale and shift per (sample, step): `[B, H, D]`. Composed from
//! candle ops this is eight broadcast ops and as many single-threaded backward passes; here it is
//! one pass over the rows each way, parallel over the (sample, step) groups.

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp3, Error, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::cpu::{ROWS_PER_TASK, SendPtr, f32_slice, with_f32, written_by};

/// Mean and biased variance of `x`, summed in 16 interleaved lanes (vectorised; the order is
/// fixed, so the result is deterministic).
fn mean_var(x: &[f32]) -> (f32, f32) {
    fn lanes_sum(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
        let mut acc = [0f32; 16];
        let chunks = x.chunks_exact(16);
        let rest = chunks.remainder();
        for c in chunks {
            for (a, v) in acc.iter_mut().zip(c) {
                *a += f(*v);
            }
        }
        acc.iter().sum::<f32>() + rest.iter().map(|v| f(*v)).sum::<f32>()
    }
    let n = x.len().max(1) as f32;
    let mean = lanes_sum(x, |v| v) / n;
    let var = lanes_sum(x, |v| (v - mean) * (v - mean)) / n;
    (mean, var)
}

/// `LN(x)·(1 + scale) + shift`, LN over the last axis with the biased variance and `eps`.
///
/// # Shapes
/// - `x`: `[B, N, H, D]`
/// - `scale`, `shift`: `[B, H, D]`, broadcast over N
/// - returns `[B, N, H, D]`
pub fn ln_modulate(x: &Tensor, scale: &Tensor, shift: &Tensor, eps: f32) -> Result<Tensor> {
    x.apply_op3(scale, shift, LnModulate { eps, stats: Mutex::new(None) })
}

/// The same computation composed from candle ops.
pub fn ln_modulate_reference(
    x: &Tensor,
    scale: &Tensor,
    shift: &Tensor,
    eps: f32,
) -> Result<Tensor> {
    let mean = x.mean_keepdim(3)?;
    let centred = x.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim(3)?;
    let normed = centred.broadcast_div(&(var + f64::from(eps))?.sqrt()?)?;
    normed.broadcast_mul(&(scale + 1.0)?.unsqueeze(1)?)?.broadcast_add(&shift.unsqueeze(1)?)
}

struct LnModulate {
    eps: f32,
    /// Per row: mean and 1/σ of the forward pass.
    stats: Mutex<Option<Vec<[f32; 2]>>>,
}

/// `[B, N, H, D]` token rows against `[B, H, D]` groups.
#[derive(Clone, Copy)]
pub(crate) struct Groups {
    pub b: usize,
    pub n: usize,
    pub h: usize,
    pub d: usize,
}

impl Groups {
    pub(crate) fn of(op: &str, x: &Shape, per_group: &[&Shape]) -> Result<Self> {
        let (b, n, h, d) = x.dims4()?;
        for s in per_group {
            if s.dims() != [b, h, d] {
                return Err(Error::Msg(format!(
                    "{op}: expected per-(sample, step) tensors of shape [{b}, {h}, {d}] for x \
                     {x:?}, got {s:?}"
                )));
            }
        }
        Ok(Self { b, n, h, d })
    }

    pub(crate) fn count(&self) -> usize {
        self.b * self.h
    }

    /// Row indices of group `g = b·H + h`: `(b·N + n)·H + h` for n in 0..N.
    pub(crate) fn rows(&self, g: usize) -> impl Iterator<Item = usize> + use<> {
        let (bi, hi, n, h) = (g / self.h, g % self.h, self.n, self.h);
        (0..n).map(move |ni| (bi * n + ni) * h + hi)
    }
}

fn lock<T>(m: &Mutex<T>) -> Result<std::sync::MutexGuard<'_, T>> {
    m.lock().map_err(|_| Error::Msg("poisoned kernel cache".into()))
}

impl CustomOp3 for LnModulate {
    fn name(&self) -> &'static str {
        "ec-ln-modulate"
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
        let gr = Groups::of("ln_modulate", l1.shape(), &[l2.shape(), l3.shape()])?;
        let x = f32_slice(s1, l1, "ln_modulate x")?;
        let scale = f32_slice(s2, l2, "ln_modulate scale")?;
        let shift = f32_slice(s3, l3, "ln_modulate shift")?;
        let d = gr.d;
        let rows_per_step = gr.n * gr.h;
        let rows = x.len() / d.max(1);
        let mut stats = vec![[0f32; 2]; rows];
        // SAFETY: every task writes all d values of each of its rows (chunks of ROWS_PER_TASK
        // rows partition 0..rows).
        let out = unsafe {
            written_by(x.len(), |op| {
                let op = SendPtr::from_raw(op);
                stats.par_chunks_mut(ROWS_PER_TASK).enumerate().for_each(|(c, st)| {
                    for (k, st) in st.iter_mut().enumerate() {
                        let r = c * ROWS_PER_TASK + k;
                        let g = (r / rows_per_step) * gr.h + r % gr.h;
                        let xr = &x[r * d..(r + 1) * d];
                        let (mean, var) = mean_var(xr);
                        let rstd = 1.0 / (var + self.eps).sqrt();
                        let (sc, sh) = (&scale[g * d..(g + 1) * d], &shift[g * d..(g + 1) * d]);
                        // SAFETY: row r of the output, d values, written by this task only.
                        let y = std::slice::from_raw_parts_mut(op.at(r * d), d);
                        for i in 0..d {
                            y[i] = (xr[i] - mean) * rstd * (1.0 + sc[i]) + sh[i];
                        }
                        *st = [mean, rstd];
                    }
                });
            })
        };
        *lock(&self.stats)? = Some(stats);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        scale: &Tensor,
        _shift: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let gr = Groups::of("ln_modulate", x.shape(), &[scale.shape()])?;
        let stats = lock(&self.stats)?;
        let stats = stats
            .as_ref()
            .ok_or_else(|| Error::Msg("ln_modulate: backward without a forward pass".into()))?;
        let d = gr.d;
        let mut dx = vec![0f32; x.elem_count()];
        let mut dscale = vec![0f32; gr.count() * d];
        let mut dshift = vec![0f32; gr.count() * d];
        let dx_ptr = SendPtr::new(&mut dx);
        with_f32(x, "ln_modulate x", |x| {
            with_f32(scale, "ln_modulate scale", |scale| {
                with_f32(grad, "ln_modulate gradient", |dy| {
                    dscale
                        .par_chunks_mut(d)
                        .zip(dshift.par_chunks_mut(d))
                        .enumerate()
                        .for_each_init(
                            || vec![0f32; 2 * d],
                            |buf, (g, (dsc, dsh))| {
                                let sc = &scale[g * d..(g + 1) * d];
                                let (xhat, gx) = buf.split_at_mut(d);
                                for r in gr.rows(g) {
                                    let [mean, rstd] = stats[r];
                                    let (xr, dyr) =
                                        (&x[r * d..(r + 1) * d], &dy[r * d..(r + 1) * d]);
                                    let (mut sum_g, mut sum_gx) = (0f32, 0f32);
                                    for i in 0..d {
                                        xhat[i] = (xr[i] - mean) * rstd;
                                        gx[i] = dyr[i] * (1.0 + sc[i]);
                                        dsc[i] += dyr[i] * xhat[i];
                                        dsh[i] += dyr[i];
                                        sum_g += gx[i];
                                        sum_gx += gx[i] * xhat[i];
                                    }
                                    let (mg, mgx) = (sum_g / d as f32, sum_gx / d as f32);
                                    // SAFETY: row r belongs to group g only; each task writes the
                                    // rows of its own group.
                                    let dxr = unsafe {
                                        std::slice::from_raw_parts_mut(dx_ptr.at(r * d), d)
                                    };
                                    for i in 0..d {
                                        dxr[i] = rstd * (gx[i] - mg - xhat[i] * mgx);
                                    }
                                }
                            },
                        );
                    Ok(())
                })
            })
        })?;
        let dev = x.device();
        let per_group = (gr.b, gr.h, d);
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), dev)?),
            Some(Tensor::from_vec(dscale, per_group, dev)?),
            Some(Tensor::from_vec(dshift, per_group, dev)?),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{assert_close, uniform};
    use candle_core::{Device, Var};

    #[test]
    fn matches_the_composed_reference_in_values_and_gradients() -> Result<()> {
        for (b, n, h, d) in [(2, 3, 4, 8), (1, 1, 1, 5), (3, 7, 5, 16)] {
            let x = Var::from_tensor(&(uniform(&[b, n, h, d], 1)? * 3.0)?)?;
            let scale = Var::from_tensor(&uniform(&[b, h, d], 2)?)?;
            let shift = Var::from_tensor(&uniform(&[b, h, d], 3)?)?;
            let w = uniform(&[b, n, h, d], 4)?;
            let run = |f: &dyn Fn() -> Result<Tensor>| -> Result<Vec<Tensor>> {
                let y = f()?;
                let grads = (&y * &w)?.sum_all()?.backward()?;
                let mut out = vec![y];
                for v in [&x, &scale, &shift] {
                    out.push(grads.get(v.as_tensor()).expect("gradient").clone());
                }
                Ok(out)
            };
            let fused = run(&|| ln_modulate(&x, &scale, &shift, 1e-6))?;
            let reference = run(&|| ln_modulate_reference(&x, &scale, &shift, 1e-6))?;
            for (k, (a, r)) in fused.iter().zip(&reference).enumerate() {
                assert_close(a, r, 2e-5, &format!("output {k} (y, dx, dscale, dshift)"))?;
            }
        }
        Ok(())
    }

    #[test]
    fn a_constant_row_stays_finite() -> Result<()> {
        let x = Tensor::ones((1, 2, 1, 4), candle_core::DType::F32, &Device::Cpu)?;
        let z = Tensor::zeros((1, 1, 4), candle_core::DType::F32, &Device::Cpu)?;
        let y = ln_modulate(&x, &z, &z, 1e-6)?.flatten_all()?.to_vec1::<f32>()?;
        assert!(y.iter().all(|v| *v == 0.0), "{y:?}");
        Ok(())
    }

    #[test]
    fn names_the_shape_mismatch() -> Result<()> {
        let x = uniform(&[2, 3, 4, 8], 0)?;
        let bad = uniform(&[2, 3, 8], 0)?;
        let err = ln_modulate(&x, &bad, &bad, 1e-6).expect_err("H mismatch");
        assert!(err.to_string().contains("[2, 4, 8]"), "{err}");
        Ok(())
    }
}
