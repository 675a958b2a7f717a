//! Adam's update as three in-place passes (first moment, second moment, parameter), parallel
//! over chunks, where the composed candle ops take ten passes and allocate a tensor each.
//!
//! The arithmetic follows the composed version op for op (candle's `x * c` and `x / c` are
//! affine maps in f32, `x / c` multiplying by the f32 reciprocal), so both give the same
//! parameters up to the last bit on the same machine (tested).

use candle_core::{CpuStorage, Error, InplaceOp2, InplaceOp3, Layout, Result, Tensor};
use rayon::prelude::*;

/// Hyper-parameters of one Adam step (PyTorch's Adam without weight decay).
#[derive(Debug, Clone, Copy)]
pub struct AdamStep {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// The step number, from 1 (for the bias corrections).
    pub t: usize,
}

/// Elements per rayon task.
const CHUNK: usize = 1 << 14;

/// Updates `param`, `m` and `v` in place with the gradient `g` (all the same shape, f32 CPU,
/// contiguous; `m` and `v` must not share storage with anything else).
pub fn adam_step(param: &Tensor, m: &Tensor, v: &Tensor, g: &Tensor, s: AdamStep) -> Result<()> {
    let g = g.contiguous()?;
    for (name, t) in [("m", m), ("v", v), ("gradient", &g)] {
        if t.shape() != param.shape() {
            return Err(Error::Msg(format!(
                "adam: {name} has shape {:?}, the parameter {:?}",
                t.shape(),
                param.shape()
            )));
        }
    }
    m.inplace_op2(&g, &Moment { beta: s.beta1, square: false })?;
    v.inplace_op2(&g, &Moment { beta: s.beta2, square: true })?;
    let bc1 = 1.0 - s.beta1.powi(s.t as i32);
    let bc2 = 1.0 - s.beta2.powi(s.t as i32);
    param.inplace_op3(m, v, &Apply { lr: s.lr, inv_bc1: 1.0 / bc1, inv_bc2: 1.0 / bc2, eps: s.eps })
}

fn slice_mut<'a>(s: &'a mut CpuStorage, l: &Layout, what: &str) -> Result<&'a mut [f32]> {
    let CpuStorage::F32(v) = s else {
        return Err(Error::Msg(format!("adam: {what} must be f32")));
    };
    let (a, b) = l
        .contiguous_offsets()
        .ok_or_else(|| Error::Msg(format!("adam: {what} must be contiguous")))?;
    Ok(&mut v[a..b])
}

/// `x ← β·x + (1 − β)·g` (or `g²`).
struct Moment {
    beta: f64,
    square: bool,
}

impl InplaceOp2 for Moment {
    fn name(&self) -> &'static str {
        "ec-adam-moment"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let x = slice_mut(s1, l1, "moment")?;
        let g = crate::cpu::f32_slice(s2, l2, "adam gradient")?;
        let (b, c) = (self.beta as f32, (1.0 - self.beta) as f32);
        let square = self.square;
        x.par_chunks_mut(CHUNK).zip(g.par_chunks(CHUNK)).for_each(|(x, g)| {
            for (x, g) in x.iter_mut().zip(g) {
                let g = if square { g * g } else { *g };
                *x = *x * b + g * c;
            }
        });
        Ok(())
    }
}

/// `p ← p − lr · (m / bc1) / (√(v / bc2) + eps)`.
struct Apply {
    lr: f64,
    inv_bc1: f64,
    inv_bc2: f64,
    eps: f64,
}

impl InplaceOp3 for Apply {
    fn name(&self) -> &'static str {
        "ec-adam-apply"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        let p = slice_mut(s1, l1, "parameter")?;
        let m = crate::cpu::f32_slice(s2, l2, "adam m")?;
        let v = crate::cpu::f32_slice(s3, l3, "adam v")?;
        let (lr, i1, i2, eps) =
            (self.lr as f32, self.inv_bc1 as f32, self.inv_bc2 as f32, self.eps as f32);
        p.par_chunks_mut(CHUNK).zip(m.par_chunks(CHUNK)).zip(v.par_chunks(CHUNK)).for_each(
            |((p, m), v)| {
                for ((p, m), v) in p.iter_mut().zip(m).zip(v) {
                    let update = (m * i1) / ((v * i2).sqrt() + eps);
                    *p -= update * lr;
                }
            },
        );
        Ok(())
    }
}

/// The same step composed from candle ops (returns the new parameter, m and v).
pub fn adam_step_reference(
    param: &Tensor,
    m: &Tensor,
    v: &Tensor,
    g: &Tensor,
    s: AdamStep,
) -> Result<(Tensor, Tensor, Tensor)> {
    let bc1 = 1.0 - s.beta1.powi(s.t as i32);
    let bc2 = 1.0 - s.beta2.powi(s.t as i32);
    let m = ((m * s.beta1)? + (g * (1.0 - s.beta1))?)?;
    let v = ((v * s.beta2)? + (g.sqr()? * (1.0 - s.beta2))?)?;
    let update = ((&m / bc1)? / ((&v / bc2)?.sqrt()? + s.eps)?)?;
    Ok(((param - (update * s.lr)?)?, m, v))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::uniform;

    #[test]
    fn matches_the_composed_update_over_several_steps() -> Result<()> {
        let p0 = uniform(&[37, 513], 1)?;
        let (p, m, v) = (p0.copy()?, p0.zeros_like()?, p0.zeros_like()?);
        let (mut pr, mut mr, mut vr) = (p0.copy()?, p0.zeros_like()?, p0.zeros_like()?);
        for t in 1..=4 {
            let g = (uniform(&[37, 513], 10 + t as u64)? * 0.1)?;
            let s = AdamStep { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, t };
            adam_step(&p, &m, &v, &g, s)?;
            (pr, mr, vr) = adam_step_reference(&pr, &mr, &vr, &g, s)?;
        }
        for (a, b, what) in [(&p, &pr, "param"), (&m, &mr, "m"), (&v, &vr, "v")] {
            let d = (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
            assert!(d <= 1e-7, "{what} differs by {d}");
        }
        let moved = (&p - &p0)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(moved > 1e-4, "the parameter moved by {moved}");
        Ok(())
    }

    #[test]
    fn rejects_mismatched_shapes() -> Result<()> {
        let p = uniform(&[3, 4], 0)?;
        let err = adam_step(
            &p,
            &p.zeros_like()?,
            &p.zeros_like()?,
            &uniform(&[4, 3], 0)?,
            AdamStep { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, t: 1 },
        )
        .expect_err("shape");
        assert!(err.to_string().contains("gradient has shape"), "{err}");
        Ok(())
    }
}
