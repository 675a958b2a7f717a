//! Fused element-wise ops of the transformer blocks: bias + exact GELU, and the gated residual
//! `x + gate ⊙ y` of AdaLN. Each is one parallel pass forward and one backward, where the
//! composed candle ops take three to six mostly single-threaded passes.

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, Error, Layout, Result, Shape, Tensor,
};
use rayon::prelude::*;

use crate::cpu::{ROWS_PER_TASK, SendPtr, f32_slice, with_f32, written_by};
use crate::math;
use crate::norm::Groups;

const FRAC_1_SQRT_2: f32 = std::f32::consts::FRAC_1_SQRT_2;
/// 1/√(2π)
const INV_SQRT_2PI: f32 = 0.398_942_3;

/// Exact (erf) GELU, as `candle`'s `gelu_erf` and PyTorch's `GELU()`.
#[inline(always)]
fn gelu(u: f32) -> f32 {
    0.5 * u * (1.0 + math::erf(u * FRAC_1_SQRT_2))
}

/// d gelu / du = Φ(u) + u·φ(u).
#[inline(always)]
fn gelu_grad(u: f32) -> f32 {
    0.5 * (1.0 + math::erf(u * FRAC_1_SQRT_2)) + u * INV_SQRT_2PI * math::exp(-0.5 * u * u)
}

/// `y = gelu(z + bias)` row by row (`bias.len()` columns).
fn gelu_rows(z: &[f32], bias: &[f32], y: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if crate::sgemm::has_avx512() {
        // SAFETY: AVX-512 detected.
        return unsafe { wide::gelu_rows(z, bias, y) };
    }
    #[cfg(target_arch = "x86_64")]
    if math::has_avx2_fma() {
        // SAFETY: AVX2 and FMA detected.
        return unsafe { wide::gelu_rows_x8(z, bias, y) };
    }
    gelu_rows_scalar(z, bias, y);
}

/// [`gelu_rows`] without vector units (and the 8-lane version's row tails).
fn gelu_rows_scalar(z: &[f32], bias: &[f32], y: &mut [f32]) {
    let f = bias.len();
    for (y, z) in y.chunks_exact_mut(f).zip(z.chunks_exact(f)) {
        for ((y, z), b) in y.iter_mut().zip(z).zip(bias) {
            *y = gelu(z + b);
        }
    }
}

/// `dz = dy · gelu'(z + bias)` row by row, `acc += dz` summed over rows.
fn gelu_grad_rows(z: &[f32], bias: &[f32], dy: &[f32], dz: &mut [f32], acc: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if crate::sgemm::has_avx512() {
        // SAFETY: AVX-512 detected.
        return unsafe { wide::gelu_grad_rows(z, bias, dy, dz, acc) };
    }
    #[cfg(target_arch = "x86_64")]
    if math::has_avx2_fma() {
        // SAFETY: AVX2 and FMA detected.
        return unsafe { wide::gelu_grad_rows_x8(z, bias, dy, dz, acc) };
    }
    gelu_grad_rows_scalar(z, bias, dy, dz, acc);
}

/// [`gelu_grad_rows`] without vector units (and the 8-lane version's row tails).
fn gelu_grad_rows_scalar(z: &[f32], bias: &[f32], dy: &[f32], dz: &mut [f32], acc: &mut [f32]) {
    let f = bias.len();
    for ((dz, z), dy) in dz.chunks_exact_mut(f).zip(z.chunks_exact(f)).zip(dy.chunks_exact(f)) {
        for ((((dz, z), dy), b), acc) in dz.iter_mut().zip(z).zip(dy).zip(bias).zip(acc.iter_mut())
        {
            *dz = dy * gelu_grad(z + b);
            *acc += *dz;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod wide {
    use crate::math::{x8, x16};
    use std::arch::x86_64::*;

    use x16::lanes as mask;

    /// [`gelu_rows`] on 8 lanes; each row's last `f % 8` columns take the scalar version.
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn gelu_rows_x8(z: &[f32], bias: &[f32], y: &mut [f32]) {
        let f = bias.len();
        let full = f - f % 8;
        for (y, z) in y.chunks_exact_mut(f).zip(z.chunks_exact(f)) {
            for j in (0..full).step_by(8) {
                // SAFETY: j + 8 ≤ full ≤ f, inside the rows.
                unsafe {
                    let u = _mm256_add_ps(
                        _mm256_loadu_ps(z.as_ptr().add(j)),
                        _mm256_loadu_ps(bias.as_ptr().add(j)),
                    );
                    _mm256_storeu_ps(y.as_mut_ptr().add(j), x8::gelu_and_grad(u).0);
                }
            }
            if full < f {
                super::gelu_rows_scalar(&z[full..], &bias[full..], &mut y[full..]);
            }
        }
    }

    /// [`gelu_grad_rows`] on 8 lanes, with the same scalar tails.
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn gelu_grad_rows_x8(
        z: &[f32],
        bias: &[f32],
        dy: &[f32],
        dz: &mut [f32],
        acc: &mut [f32],
    ) {
        let f = bias.len();
        let full = f - f % 8;
        for ((dz, z), dy) in dz.chunks_exact_mut(f).zip(z.chunks_exact(f)).zip(dy.chunks_exact(f)) {
            for j in (0..full).step_by(8) {
                // SAFETY: j + 8 ≤ full ≤ f, inside the rows and `acc` (f long).
                unsafe {
                    let u = _mm256_add_ps(
                        _mm256_loadu_ps(z.as_ptr().add(j)),
                        _mm256_loadu_ps(bias.as_ptr().add(j)),
                    );
                    let g =
                        _mm256_mul_ps(_mm256_loadu_ps(dy.as_ptr().add(j)), x8::gelu_and_grad(u).1);
                    _mm256_storeu_ps(dz.as_mut_ptr().add(j), g);
                    let a = acc.as_mut_ptr().add(j);
                    _mm256_storeu_ps(a, _mm256_add_ps(_mm256_loadu_ps(a), g));
                }
            }
            let tail = full..f;
            if tail.is_empty() {
                continue;
            }
            super::gelu_grad_rows_scalar(
                &z[tail.clone()],
                &bias[tail.clone()],
                &dy[tail.clone()],
                &mut dz[tail.clone()],
                &mut acc[tail],
            );
        }
    }

    #[target_feature(enable = "avx512f")]
    pub(super) fn gelu_rows(z: &[f32], bias: &[f32], y: &mut [f32]) {
        let f = bias.len();
        for (y, z) in y.chunks_exact_mut(f).zip(z.chunks_exact(f)) {
            for j in (0..f).step_by(16) {
                let m = mask(f, j);
                // SAFETY: masked lanes stay inside the rows of f elements.
                unsafe {
                    let u = _mm512_add_ps(
                        _mm512_maskz_loadu_ps(m, z.as_ptr().add(j)),
                        _mm512_maskz_loadu_ps(m, bias.as_ptr().add(j)),
                    );
                    _mm512_mask_storeu_ps(y.as_mut_ptr().add(j), m, x16::gelu_and_grad(u).0);
                }
            }
        }
    }

    #[target_feature(enable = "avx512f")]
    pub(super) fn gelu_grad_rows(
        z: &[f32],
        bias: &[f32],
        dy: &[f32],
        dz: &mut [f32],
        acc: &mut [f32],
    ) {
        let f = bias.len();
        for ((dz, z), dy) in dz.chunks_exact_mut(f).zip(z.chunks_exact(f)).zip(dy.chunks_exact(f)) {
            for j in (0..f).step_by(16) {
                let m = mask(f, j);
                // SAFETY: as above.
                unsafe {
                    let u = _mm512_add_ps(
                        _mm512_maskz_loadu_ps(m, z.as_ptr().add(j)),
                        _mm512_maskz_loadu_ps(m, bias.as_ptr().add(j)),
                    );
                    let g = _mm512_mul_ps(
                        _mm512_maskz_loadu_ps(m, dy.as_ptr().add(j)),
                        x16::gelu_and_grad(u).1,
                    );
                    _mm512_mask_storeu_ps(dz.as_mut_ptr().add(j), m, g);
                    let a = acc.as_mut_ptr().add(j);
                    _mm512_mask_storeu_ps(a, m, _mm512_add_ps(_mm512_maskz_loadu_ps(m, a), g));
                }
            }
        }
    }
}

/// `gelu_erf(z + bias)`.
///
/// # Shapes
/// - `z`: `[.., F]`
/// - `bias`: `[F]`
/// - returns the shape of `z`
pub fn bias_gelu(z: &Tensor, bias: &Tensor) -> Result<Tensor> {
    z.apply_op2(bias, BiasGelu)
}

/// The same computation composed from candle ops.
pub fn bias_gelu_reference(z: &Tensor, bias: &Tensor) -> Result<Tensor> {
    z.broadcast_add(bias)?.gelu_erf()
}

struct BiasGelu;

fn features(op: &str, z: &Shape, bias: &Shape) -> Result<usize> {
    let f = z.dims().last().copied().unwrap_or(0);
    if bias.dims() != [f] || f == 0 {
        return Err(Error::Msg(format!("{op}: bias must be [{f}] for input {z:?}, got {bias:?}")));
    }
    Ok(f)
}

impl CustomOp2 for BiasGelu {
    fn name(&self) -> &'static str {
        "ec-bias-gelu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let f = features("bias_gelu", l1.shape(), l2.shape())?;
        let z = f32_slice(s1, l1, "bias_gelu z")?;
        let bias = f32_slice(s2, l2, "bias_gelu bias")?;
        let mut out = vec![0f32; z.len()];
        out.par_chunks_mut(f * ROWS_PER_TASK)
            .zip(z.par_chunks(f * ROWS_PER_TASK))
            .for_each(|(y, z)| gelu_rows(z, bias, y));
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        z: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let f = features("bias_gelu", z.shape(), bias.shape())?;
        let mut dz = vec![0f32; z.elem_count()];
        let dbias = with_f32(z, "bias_gelu z", |zs| {
            with_f32(bias, "bias_gelu bias", |b| {
                with_f32(grad, "bias_gelu gradient", |dy| {
                    // Partial bias sums over fixed row chunks, added in chunk order: the
                    // result does not depend on how rayon schedules the chunks.
                    let rows = dy.len() / f;
                    let per = rows.div_ceil(64).max(ROWS_PER_TASK) * f;
                    let partials: Vec<Vec<f32>> = dz
                        .par_chunks_mut(per)
                        .zip(zs.par_chunks(per))
                        .zip(dy.par_chunks(per))
                        .map(|((dz, z), dy)| {
                            let mut acc = vec![0f32; f];
                            gelu_grad_rows(z, b, dy, dz, &mut acc);
                            acc
                        })
                        .collect();
                    Ok(partials.into_iter().fold(vec![0f32; f], add_into))
                })
            })
        })?;
        let dev = z.device();
        Ok((Some(Tensor::from_vec(dz, z.shape(), dev)?), Some(Tensor::from_vec(dbias, f, dev)?)))
    }
}

fn add_into(mut a: Vec<f32>, b: Vec<f32>) -> Vec<f32> {
    a.iter_mut().zip(&b).for_each(|(a, b)| *a += b);
    a
}

/// `x + gate ⊙ y`, the gate given per (sample, step) and broadcast over the N tokens.
///
/// # Shapes
/// - `x`, `y`: `[B, N, H, D]`
/// - `gate`: `[B, H, D]`
/// - returns `[B, N, H, D]`
pub fn gated_residual(x: &Tensor, y: &Tensor, gate: &Tensor) -> Result<Tensor> {
    x.apply_op3(y, gate, GatedResidual)
}

/// The same computation composed from candle ops.
pub fn gated_residual_reference(x: &Tensor, y: &Tensor, gate: &Tensor) -> Result<Tensor> {
    y.broadcast_mul(&gate.unsqueeze(1)?)? + x
}

struct GatedResidual;

impl CustomOp3 for GatedResidual {
    fn name(&self) -> &'static str {
        "ec-gated-residual"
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
        if l1.shape() != l2.shape() {
            return Err(Error::Msg(format!(
                "gated_residual: x {:?} and y {:?} must have the same shape",
                l1.shape(),
                l2.shape()
            )));
        }
        let gr = Groups::of("gated_residual", l1.shape(), &[l3.shape()])?;
        let x = f32_slice(s1, l1, "gated_residual x")?;
        let y = f32_slice(s2, l2, "gated_residual y")?;
        let gate = f32_slice(s3, l3, "gated_residual gate")?;
        let d = gr.d;
        let rows_per_step = gr.n * gr.h;
        let rows = x.len() / d.max(1);
        // SAFETY: the tasks' row chunks partition 0..rows and each writes all d values of
        // its rows.
        let out = unsafe {
            written_by(x.len(), |op| {
                let op = SendPtr::from_raw(op);
                (0..rows.div_ceil(ROWS_PER_TASK)).into_par_iter().for_each(|c| {
                    for r in c * ROWS_PER_TASK..((c + 1) * ROWS_PER_TASK).min(rows) {
                        let g = (r / rows_per_step) * gr.h + r % gr.h;
                        let (xr, yr) = (&x[r * d..(r + 1) * d], &y[r * d..(r + 1) * d]);
                        let gt = &gate[g * d..(g + 1) * d];
                        // SAFETY: row r of the output, written by this task only.
                        let o = std::slice::from_raw_parts_mut(op.at(r * d), d);
                        for i in 0..d {
                            o[i] = xr[i] + gt[i] * yr[i];
                        }
                    }
                });
            })
        };
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        y: &Tensor,
        gate: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let gr = Groups::of("gated_residual", y.shape(), &[gate.shape()])?;
        let d = gr.d;
        let mut dy = vec![0f32; y.elem_count()];
        let mut dgate = vec![0f32; gr.count() * d];
        let dy_ptr = SendPtr::new(&mut dy);
        with_f32(y, "gated_residual y", |ys| {
            with_f32(gate, "gated_residual gate", |gate| {
                with_f32(grad, "gated_residual gradient", |dz| {
                    dgate.par_chunks_mut(d).enumerate().for_each(|(g, dg)| {
                        let gt = &gate[g * d..(g + 1) * d];
                        for r in gr.rows(g) {
                            let (yr, dzr) = (&ys[r * d..(r + 1) * d], &dz[r * d..(r + 1) * d]);
                            // SAFETY: row r belongs to group g only.
                            let dyr =
                                unsafe { std::slice::from_raw_parts_mut(dy_ptr.at(r * d), d) };
                            for i in 0..d {
                                dyr[i] = dzr[i] * gt[i];
                                dg[i] += dzr[i] * yr[i];
                            }
                        }
                    });
                    Ok(())
                })
            })
        })?;
        let dev = y.device();
        Ok((
            Some(grad.clone()),
            Some(Tensor::from_vec(dy, y.shape(), dev)?),
            Some(Tensor::from_vec(dgate, (gr.b, gr.h, d), dev)?),
        ))
    }
}

/// `max(x, 0)`, one parallel pass each way (candle's `relu` runs single-threaded, and its
/// backward pass is a comparison, a cast and a product).
pub fn relu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Relu)
}

/// The same with candle's `relu`.
pub fn relu_reference(x: &Tensor) -> Result<Tensor> {
    x.relu()
}

struct Relu;

/// Elements per rayon task of [`relu`].
const RELU_CHUNK: usize = 1 << 14;

impl CustomOp1 for Relu {
    fn name(&self) -> &'static str {
        "ec-relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "relu x")?;
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(RELU_CHUNK).zip(x.par_chunks(RELU_CHUNK)).for_each(|(o, x)| {
            o.iter_mut().zip(x).for_each(|(o, &v)| *o = v.max(0.0));
        });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        // The gradient passes where the output is positive (x > 0), as candle's relu.
        let dx = with_f32(res, "relu output", |y| {
            with_f32(grad, "relu gradient", |dy| {
                let mut dx = vec![0f32; y.len()];
                dx.par_chunks_mut(RELU_CHUNK)
                    .zip(y.par_chunks(RELU_CHUNK).zip(dy.par_chunks(RELU_CHUNK)))
                    .for_each(|(d, (y, g))| {
                        d.iter_mut()
                            .zip(y.iter().zip(g))
                            .for_each(|(d, (&y, &g))| *d = if y > 0.0 { g } else { 0.0 });
                    });
                Ok(dx)
            })
        })?;
        Ok(Some(Tensor::from_vec(dx, res.shape(), res.device())?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{assert_close, uniform};
    use candle_core::Var;

    #[test]
    fn relu_matches_candle_in_values_and_gradients() -> Result<()> {
        let x = candle_core::Var::from_tensor(&uniform(&[3, 70_000], 5)?)?;
        let g = uniform(&[3, 70_000], 6)?;
        let run = |fused: bool| -> Result<(Tensor, Tensor)> {
            let y = if fused { relu(&x)? } else { relu_reference(&x)? };
            let grads = (&y * &g)?.sum_all()?.backward()?;
            Ok((y, grads.get(x.as_tensor()).expect("gradient").clone()))
        };
        let ((y1, d1), (y2, d2)) = (run(true)?, run(false)?);
        assert_eq!(y1.flatten_all()?.to_vec1::<f32>()?, y2.flatten_all()?.to_vec1::<f32>()?);
        assert_eq!(d1.flatten_all()?.to_vec1::<f32>()?, d2.flatten_all()?.to_vec1::<f32>()?);
        Ok(())
    }

    #[test]
    fn gelu_matches_known_values() {
        // PyTorch: F.gelu(torch.tensor([-3., -1., 0., 0.5, 2.])).
        let want = [-0.004_049_7f32, -0.158_655_25, 0.0, 0.345_731_14, 1.954_5];
        for (u, w) in [-3f32, -1., 0., 0.5, 2.].iter().zip(want) {
            assert!((gelu(*u) - w).abs() < 1e-5, "gelu({u}) = {} vs {w}", gelu(*u));
        }
        // The derivative against a central difference.
        for u in [-2.5f32, -0.3, 0.0, 0.7, 3.1] {
            let h = 1e-3;
            let fd = (f64::from(gelu(u + h)) - f64::from(gelu(u - h))) / (2.0 * f64::from(h));
            assert!((f64::from(gelu_grad(u)) - fd).abs() < 1e-3, "gelu'({u})");
        }
    }

    #[test]
    fn bias_gelu_matches_the_composed_reference() -> Result<()> {
        for dims in [vec![3usize, 5, 7], vec![40, 33], vec![1, 1]] {
            let f = *dims.last().expect("dims");
            let z = Var::from_tensor(&(uniform(&dims, 1)? * 3.0)?)?;
            let bias = Var::from_tensor(&uniform(&[f], 2)?)?;
            let w = uniform(&dims, 3)?;
            let run = |fused: bool| -> Result<Vec<Tensor>> {
                let y = if fused { bias_gelu(&z, &bias)? } else { bias_gelu_reference(&z, &bias)? };
                let grads = (&y * &w)?.sum_all()?.backward()?;
                Ok(vec![
                    y,
                    grads.get(z.as_tensor()).expect("dz").clone(),
                    grads.get(bias.as_tensor()).expect("dbias").clone(),
                ])
            };
            for (k, (a, r)) in run(true)?.iter().zip(&run(false)?).enumerate() {
                assert_close(a, r, 1e-5, &format!("bias_gelu output {k} (y, dz, dbias)"))?;
            }
        }
        Ok(())
    }

    #[test]
    fn bias_gelu_gradients_are_bitwise_reproducible() -> Result<()> {
        let z = Var::from_tensor(&uniform(&[3000, 40], 1)?)?;
        let bias = Var::from_tensor(&uniform(&[40], 2)?)?;
        let run = || -> Result<Vec<f32>> {
            let grads = bias_gelu(&z, &bias)?.sqr()?.sum_all()?.backward()?;
            grads.get(bias.as_tensor()).expect("dbias").to_vec1()
        };
        let first = run()?;
        for _ in 0..8 {
            assert!(run()? == first, "bias gradient changed between identical calls");
        }
        Ok(())
    }

    #[test]
    fn gated_residual_matches_the_composed_reference() -> Result<()> {
        for (b, n, h, d) in [(2, 3, 4, 8), (1, 1, 1, 1), (3, 9, 5, 6)] {
            let x = Var::from_tensor(&uniform(&[b, n, h, d], 1)?)?;
            let y = Var::from_tensor(&uniform(&[b, n, h, d], 2)?)?;
            let gate = Var::from_tensor(&uniform(&[b, h, d], 3)?)?;
            let w = uniform(&[b, n, h, d], 4)?;
            let run = |fused: bool| -> Result<Vec<Tensor>> {
                let z = if fused {
                    gated_residual(&x, &y, &gate)?
                } else {
                    gated_residual_reference(&x, &y, &gate)?
                };
                let grads = (&z * &w)?.sum_all()?.backward()?;
                let mut out = vec![z];
                for v in [&x, &y, &gate] {
                    out.push(grads.get(v.as_tensor()).expect("gradient").clone());
                }
                Ok(out)
            };
            for (k, (a, r)) in run(true)?.iter().zip(&run(false)?).enumerate() {
                assert_close(a, r, 1e-6, &format!("gated_residual output {k}"))?;
            }
        }
        Ok(())
    }

    #[test]
    fn shape_errors_name_the_expected_shape() -> Result<()> {
        let z = uniform(&[2, 3], 0)?;
        let err = bias_gelu(&z, &uniform(&[2], 0)?).expect_err("bias of the wrong width");
        assert!(err.to_string().contains("bias must be [3]"), "{err}");
        let x = uniform(&[1, 2, 3, 4], 0)?;
        let err = gated_residual(&x, &x, &uniform(&[1, 2, 4], 0)?).expect_err("gate shape");
        assert!(err.to_string().contains("[1, 3, 4]"), "{err}");
        Ok(())
    }
}
